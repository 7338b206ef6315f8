# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Can the car's cornering stiffness be read from the bus? A reverse regression on the raw GNSS/INS velocity.

    .venv/bin/python benchmarks/gnss_stiffness.py [--cars sheet,stiff_tire,soft_tire,light]
        [--scenarios ramp_steer,sine_steer,double_lane_change,slalom] [--seeds 11,12] [--max-ratio 0.3]

Per car, manoeuvre and noise seed, and per axle, it fits the slip angle on the axle's force ratio:
alpha = (Fy/Fz) / k + c, least squares. The fit runs over the cycles with |Fy/Fz| < --max-ratio and u > 5 m/s,
after the first 3 s.
- alpha is eq. 1 from the bus's raw GNSS/INS u and v and the gyro's r, with the data sheet's geometry
  (configs/vehicle.toml), the mean of the axle's two wheels.
- Fy/Fz is the observer's axle sum (its axle total comes from the accelerometer, not from its Dugoff prior).
- c absorbs the INS heading error.
- Both go through a 1 Hz low-pass (trfcd.estimation.lowpass).

The slip angle carries the GNSS noise, so it is the regressand. Regressing the force on it instead attenuates the
slope towards zero (stop 21's probe). The same fit from the simulator's true slip angle is printed beside it.
Slopes are over the data sheet tire's K(Fz) / Fz at the static load. The columns relative to the data sheet's car
(`sheet`, on the same manoeuvre and seed) are what a check against a reference drive would read. Cars are files
in benchmarks/cars/ (`sheet` = configs/vehicle.toml). docs/evaluation.md, "Measured at stop 22", has the table.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from sim_bridge.frames import samples
from sim_bridge.scenario import load_scenario
from sim_bridge.simulate import simulate
from trfcd.estimation.lowpass import LowPass
from trfcd.estimation.pipeline import Estimator
from trfcd.estimation.slip import SlipAngles
from trfcd.params import VehicleParams, load_vehicle, static_wheel_loads_n, tire_stiffness_at_load_n_rad

AXLES = ((0, 1), (2, 3))
CUTOFF_HZ = 1.0  # keeps the manoeuvre (<= 0.5 Hz here), drops the GNSS white noise
SETTLE_CYCLES = 300
MIN_SPEED_M_S = 5.0


def k_per_load(vehicle: VehicleParams) -> np.ndarray:
    """The Magic Formula tire's K(Fz) / Fz at the static front and rear wheel loads (1/rad)."""
    z = np.array(static_wheel_loads_n(vehicle))
    return np.array(tire_stiffness_at_load_n_rad(vehicle, z)) / z


def car_file(car: str) -> str | None:
    return None if car == "sheet" else f"benchmarks/cars/{car}.toml"


def reverse_slope(alpha: np.ndarray, ratio: np.ndarray, sel: np.ndarray) -> float:
    """k of alpha = ratio / k + c over the selected cycles (1/rad); nan with fewer than 100 cycles."""
    if sel.sum() < 100:
        return float("nan")
    a = np.stack([ratio[sel], np.ones(int(sel.sum()))], axis=1)
    (inv_k, _c), *_ = np.linalg.lstsq(a, alpha[sel], rcond=None)
    return float(1.0 / inv_k)


def axle_slopes(car: str, scenario: str, seed: int, max_ratio: float) -> dict[str, np.ndarray]:
    """Front and rear slope (over the data sheet's k) from the GNSS slip angle and from the true one."""
    sheet = load_vehicle()
    k_sheet = k_per_load(sheet)
    vehicle = load_vehicle(car_file(car))
    sc = dataclasses.replace(load_scenario(scenario), seed=seed)
    res = simulate(sc, vehicle)
    smp = samples(res)
    f = Estimator(sheet, model=None).features(smp)
    n = f["t"].size
    b = sheet.body
    slip = SlipAngles(b.a_m, b.b_m, b.half_track_m)
    gnss = np.array([slip.step(float(q.velocity[0]), float(q.velocity[1]), float(q.gyro[2]), q.delta) for q in smp[:n]])
    true_alpha = np.asarray(res.truth["alpha"], dtype=float)[:n]
    x = np.concatenate([gnss, f["fy"], f["fz"], true_alpha], axis=1)
    y = LowPass(16, cutoff_hz=CUTOFF_HZ).filter_batch(np.nan_to_num(x))  # the observer's first cycle: nan
    u = np.array([q.velocity[0] for q in smp[:n]])
    out = {"gnss": np.full(2, np.nan), "truth": np.full(2, np.nan)}
    for i, (w0, w1) in enumerate(AXLES):
        ratio = (y[:, 4 + w0] + y[:, 4 + w1]) / np.maximum(y[:, 8 + w0] + y[:, 8 + w1], 1.0)
        sel = (np.abs(ratio) < max_ratio) & (u > MIN_SPEED_M_S) & (np.arange(n) >= SETTLE_CYCLES)
        for key, col in (("gnss", 0), ("truth", 12)):
            alpha = 0.5 * (y[:, col + w0] + y[:, col + w1])
            out[key][i] = -reverse_slope(alpha, ratio, sel) / k_sheet[i]  # SAE: Fy = -C alpha
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cars", default="sheet,stiff_tire,soft_tire,light")
    ap.add_argument("--scenarios", default="ramp_steer,sine_steer,double_lane_change,slalom")
    ap.add_argument("--seeds", default="11,12")
    ap.add_argument("--max-ratio", type=float, default=0.3, help="largest |Fy/Fz| of the axle in the fit")
    args = ap.parse_args(argv)
    cars = args.cars.split(",")
    if "sheet" not in cars:
        cars.insert(0, "sheet")
    print(
        "| manoeuvre | seed | car | true k ratio f / r | GNSS fit f / r | truth fit f / r | GNSS fit over the sheet car's f / r |"
    )
    print("|---|---|---|---|---|---|---|")
    k_sheet = k_per_load(load_vehicle())
    for scenario in args.scenarios.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            ref = None
            for car in cars:
                true = k_per_load(load_vehicle(car_file(car))) / k_sheet
                s = axle_slopes(car, scenario, seed, args.max_ratio)
                ref = s["gnss"] if car == "sheet" else ref
                rel = s["gnss"] / ref
                print(
                    f"| {scenario} | {seed} | {car} | {true[0]:.3f} / {true[1]:.3f} | {s['gnss'][0]:.3f} / "
                    f"{s['gnss'][1]:.3f} | {s['truth'][0]:.3f} / {s['truth'][1]:.3f} | {rel[0]:.3f} / {rel[1]:.3f} |",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
