# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""The chain on a simulated car that differs from the data sheet in a modelling detail the estimator is not told.

    .venv/bin/python benchmarks/model_details.py [--details relax_0.05,...] [--model M.npz,...] [--per-scenario]
        [--where car|both|estimator] [--without gnss_velocity,suspension,...]

An independent vehicle model differs from trfcd's simulator in more than its parameters: how far the tire's force
lags its slip angle (the lateral relaxation length; many simulators model none), the unsprung masses, the tire's
vertical stiffness, the steering geometry, where the IMU and GNSS/INS unit sits and how it is turned on the body
(a car's is rarely at its CG; `[mounting]` in the data sheet, trfcd.estimation.mounting). Each detail below
changes the simulated car only (`--where car`); the estimator keeps `configs/vehicle.toml`. The 12 evaluation scenarios of `trfcd evaluate --generalisation` (11 scored) are driven
with it, and the mean front-wheel RMS of the published mu and of NLS-Dugoff is printed, as `trfcd evaluate`
scores them, for each model given (docs/evaluation.md, "Measured at stop 25: modelling details").
"""

from __future__ import annotations

import argparse
import dataclasses
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

# name -> (the data sheet's section, field, value): the simulated car's change (None: the data sheet's car)
DETAILS: dict[str, tuple[str, str, Any] | None] = {
    "nominal": None,
    "relax_0.05": ("tire", "relaxation_length_lat_m", 0.05),
    "relax_0.25": ("tire", "relaxation_length_lat_m", 0.25),
    "relax_0.65": ("tire", "relaxation_length_lat_m", 0.65),
    "relax_0.9": ("tire", "relaxation_length_lat_m", 0.9),
    "unsprung_x1.5": ("wheel", "unsprung_mass", 1.5),
    "tire_kz_x0.6": ("tire", "vertical_stiffness_n_m", 120000.0),
    "parallel_steer": ("steering", "ackermann", 0.0),
    # an IMU + GNSS/INS unit (accelerometer and velocity at the same point) away from the CG, SAE axes (x forward,
    # y right, z down), m: under the rear seat; ahead and right of the CG; in the boot, high
    "unit_rear": ("mounting", "unit_position", (-0.5, 0.0, 0.2)),
    "unit_front_right": ("mounting", "unit_position", (0.8, 0.3, 0.0)),
    "unit_boot_high": ("mounting", "unit_position", (-1.2, 0.0, -0.5)),
    # the unit at the CG but turned on the body: 2 degrees of yaw; 1 of roll and 1 of pitch (roll, pitch, yaw)
    "unit_yaw_2deg": ("mounting", "imu_rotation_deg", (0.0, 0.0, 2.0)),
    "unit_tilt_1deg": ("mounting", "imu_rotation_deg", (1.0, 1.0, 0.0)),
    # both front road-wheel angle sensors reading off their zero (the scenario's [sensors]; the estimator has no
    # setting for it: `--where` does not apply)
    "steer_offset_0.25deg": ("sensors", "steering_offset_rad", (0.0043633, 0.0043633, 0.0, 0.0)),
    "steer_offset_0.5deg": ("sensors", "steering_offset_rad", (0.0087266, 0.0087266, 0.0, 0.0)),
    "steer_offset_1deg": ("sensors", "steering_offset_rad", (0.0174533, 0.0174533, 0.0, 0.0)),
    # the springs and anti-roll bars scaled (the dampers by the square root): the data sheet's wheel rates wrong
    "springs_x0.75": ("suspension", "rates", 0.75),
    "springs_x1.3": ("suspension", "rates", 1.3),
    # the wheels' rolling radius 2 % over the data sheet's (what the speed from the wheel speeds rests on)
    "radius_0.255": ("wheel", "radius_m", 0.255),
}


def _car(detail: str) -> Any:
    from trfcd.params import Mounting, load_vehicle

    v = load_vehicle()
    change = DETAILS[detail]
    if change is None or change[0] == "sensors":
        return v
    section, field, value = change
    if field == "unit_position":
        return dataclasses.replace(v, mounting=Mounting(imu_position_m=value, velocity_position_m=value))
    if field == "imu_rotation_deg":
        return dataclasses.replace(v, mounting=Mounting(imu_rotation_deg=value))
    if field == "rates":
        s = v.suspension
        k, c = value, value**0.5
        sus = dataclasses.replace(
            s,
            spring_front_n_m=s.spring_front_n_m * k,
            spring_rear_n_m=s.spring_rear_n_m * k,
            antiroll_front_n_m=s.antiroll_front_n_m * k,
            antiroll_rear_n_m=s.antiroll_rear_n_m * k,
            damper_front_n_s_m=s.damper_front_n_s_m * c,
            damper_rear_n_s_m=s.damper_rear_n_s_m * c,
        )
        return dataclasses.replace(v, suspension=sus)
    if field == "unsprung_mass":
        w = dataclasses.replace(
            v.wheel,
            unsprung_mass_front_kg=v.wheel.unsprung_mass_front_kg * value,
            unsprung_mass_rear_kg=v.wheel.unsprung_mass_rear_kg * value,
        )
        return dataclasses.replace(v, wheel=w)
    part = dataclasses.replace(getattr(v, section), **{field: value})
    return dataclasses.replace(v, **{section: part})


def _one(job: tuple[str, int, str, str, int]) -> tuple[str, list[float | None], list[float | None]]:
    from sim_bridge.simulate import simulate
    from trfcd.estimation.tdnn import TdnnModel
    from trfcd.evaluate import PAPER_SCENARIOS, _load_scenarios, rms_from_first_active, run_chain
    from trfcd.params import load_vehicle

    detail, index, model_path, where, without = job
    sc = _load_scenarios(list(PAPER_SCENARIOS), generalisation=True)[index]
    change = DETAILS[detail]
    if change is not None and change[0] == "sensors":  # the scenario's sensors, not the car
        sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, **{change[1]: change[2]}))
    sim_car = _car(detail) if where in ("car", "both") else load_vehicle()
    estimator_car = _car(detail) if where in ("estimator", "both") else load_vehicle()
    run = run_chain(sc, simulate(sc, sim_car), TdnnModel.load(model_path), vehicle=estimator_car, without=without)
    published = rms_from_first_active(run.mu_published, run.mu_true, run.status)
    nls = rms_from_first_active(run.mu["nls_dugoff"], run.mu_true, run.status)
    return sc.name, published, nls


def _front(r: list[float | None]) -> float | None:
    return None if r[0] is None else float(np.mean(r[:2]))


def main(argv: list[str] | None = None) -> int:
    from trfcd.argtypes import optional_inputs
    from trfcd.evaluate import PAPER_SCENARIOS, _load_scenarios
    from trfcd.training.export import default_model_path

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--details", default=",".join(DETAILS), help="comma-separated, of: " + ", ".join(DETAILS))
    ap.add_argument("--model", default=str(default_model_path()), help="comma-separated weight files")
    ap.add_argument("--per-scenario", action="store_true")
    ap.add_argument(
        "--where",
        choices=("car", "both", "estimator"),
        default="car",
        help="the detail in the simulated car alone (default); in the estimator's data sheet too, to tell what the "
        "observer's knowledge of it fixes from what the net learned; or in the estimator's alone",
    )
    ap.add_argument(
        "--without",
        type=optional_inputs,
        default=0,
        metavar="INPUT[,INPUT]",
        help="the estimator without these sensors (suspension, gnss_velocity, wheel_speed, torque), as `trfcd "
        "evaluate --without`",
    )
    args = ap.parse_args(argv)
    details = args.details.split(",")
    for d in details:
        if d not in DETAILS:
            ap.error(f"unknown detail {d!r} (known: {', '.join(DETAILS)})")
    models = args.model.split(",")
    n = len(_load_scenarios(list(PAPER_SCENARIOS), generalisation=True))
    jobs = [(d, i, m, args.where, args.without) for m in models for d in details for i in range(n)]
    with ProcessPoolExecutor(2) as ex:  # this machine's two cores
        results = list(ex.map(_one, jobs))
    print("| model | detail | published mu, mean front RMS | NLS-Dugoff |")
    print("|---|---|---|---|")
    rows: dict[tuple[str, str], list[tuple[str, float, float]]] = {}
    for (d, _, m, _, _), (name, pub, nls) in zip(jobs, results):
        f, g = _front(pub), _front(nls)
        if f is not None and g is not None:
            rows.setdefault((m, d), []).append((name, f, g))
    for (m, d), r in rows.items():
        print(f"| {m} | {d} | {np.mean([x[1] for x in r]):.4f} | {np.mean([x[2] for x in r]):.4f} |")
    if args.per_scenario:
        for (m, d), r in rows.items():
            print(f"\n{m}, {d}:")
            for name, f, g in r:
                print(f"  {name:32s} {f:.3f}  (NLS {g:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
