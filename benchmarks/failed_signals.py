# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Signals that fail while their frames stay on time: what the estimator makes of them.

    .venv/bin/python benchmarks/failed_signals.py [--only NAME[,NAME...]] [--from-s 5]

Each case drives one scenario with every sensor sound, and again with one signal failed from --from-s on: a wheel
speed reading 0, spiking, or 10 % high; a torque reading a wrong value; the GNSS/INS velocity frozen or reading 0;
front road-wheel angles reading 0, frozen, half or spiking; the IMU's yaw rate or specific forces reading 0, half or
frozen. The values are in the DBC's range and on time, so nothing is stale: the observer's checks
(trfcd/estimation/planar.py, `_implausible_wheels`, `_check_torques`, `_check_gnss`; trfcd/estimation/steering.py;
trfcd/estimation/imu.py) must find them. A suspension sensor failing so is not checked; its cases show what that
costs. It prints the front RMS of the published mu (from each wheel's first active cycle, up to a spin-out) for both
runs, the worst wheel's Fy and Fz RMS errors from a second after the failure, the share of the front wheels' cycles
held (STALE_INPUT) after it, and the episodes each check counted. docs/evaluation.md, "Shipped at stop 29",
"Shipped at stop 30" and "Shipped at stop 31", has the tables.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

SCENARIOS = Path(__file__).resolve().parent / "scenarios"


def _wheel(i: int, value: Callable[[float], float], every: int = 1) -> Callable:
    def fail(s, k: int, first) -> None:
        if k % every == 0:
            s.omega = s.omega.copy()
            s.omega[i] = value(float(s.omega[i]))

    return fail


def _torque(i: int, n_m: float) -> Callable:
    def fail(s, k: int, first) -> None:
        s.torque = s.torque.copy()
        s.torque[i] = n_m

    return fail


def _hz(i: int, value: Callable[[float, float], float]) -> Callable:
    def fail(s, k: int, first) -> None:
        s.hz = s.hz.copy()
        s.hz[i] = value(float(s.hz[i]), float(first.hz[i]))

    return fail


def _steer(wheels: tuple[int, ...], value: Callable[[float, float], float], every: int = 1) -> Callable:
    def fail(s, k: int, first) -> None:
        if k % every == 0:
            s.delta = s.delta.copy()
            for i in wheels:
                s.delta[i] = value(float(s.delta[i]), float(first.delta[i]))

    return fail


def _gnss_v(value: float) -> Callable:
    def fail(s, k: int, first) -> None:
        s.velocity = s.velocity.copy()
        s.velocity[1] = value

    return fail


def _gnss(frozen: bool) -> Callable:
    def fail(s, k: int, first) -> None:
        s.velocity = first.velocity.copy() if frozen else np.zeros(3)

    return fail


def _accel(i: int, value: Callable[[float, float], float]) -> Callable:
    def fail(s, k: int, first) -> None:
        s.accel = s.accel.copy()
        s.accel[i] = value(float(s.accel[i]), float(first.accel[i]))

    return fail


def _gyro_r(value: Callable[[float, float], float]) -> Callable:
    def fail(s, k: int, first) -> None:
        s.gyro = s.gyro.copy()
        s.gyro[2] = value(float(s.gyro[2]), float(first.gyro[2]))

    return fail


def _imu_frozen(s, k: int, first) -> None:
    s.accel = first.accel.copy()
    s.gyro = first.gyro.copy()


# name -> (scenario, what fails, how)
CASES: dict[str, tuple[str, str, Callable]] = {
    "wheel_zero_sine": ("sine_steer", "fl's wheel speed reads 0", _wheel(0, lambda w: 0.0)),
    "wheel_zero_case1": ("constant_steer_case1", "fl's wheel speed reads 0", _wheel(0, lambda w: 0.0)),
    "wheel_spikes_sine": (
        "sine_steer",
        "fl's wheel speed reads 400 rad/s every 97th cycle",
        _wheel(0, lambda w: 400.0, 97),
    ),
    "wheel_high_sine": ("sine_steer", "fl's wheel speed reads 10 % high", _wheel(0, lambda w: 1.1 * w)),
    # from the start, then 70 s of straight running: the radius is read, the reading 10 % high is a wheel 10 % small
    "wheel_high_tunnel_sine": (
        str(SCENARIOS / "tunnel_sine.toml"),
        "fl's wheel speed reads 10 % high from the start",
        _wheel(0, lambda w: 1.1 * w),
    ),
    "wheel_high_tunnel_turn": (
        str(SCENARIOS / "tunnel_turn.toml"),
        "fl's wheel speed reads 10 % high from the start",
        _wheel(0, lambda w: 1.1 * w),
    ),
    # a space-saver spare (7 % smaller: its wheel speed reads 7.5 % high) on a driven wheel, from the start: at cruise
    # its torque is never under free rolling's 30 N m
    "wheel_spare_rl_sine": ("sine_steer", "a spare on rl (7 % small) from the start", _wheel(2, lambda w: 1.075 * w)),
    "wheel_spare_fr_sine": ("sine_steer", "a spare on fr (7 % small) from the start", _wheel(1, lambda w: 1.075 * w)),
    "torque_phantom_sine": ("sine_steer", "fl (undriven) reads 500 N m", _torque(0, 500.0)),
    "torque_high_sine": ("sine_steer", "rl reads 1000 N m", _torque(2, 1000.0)),
    "torque_zero_sine": ("sine_steer", "rl reads 0", _torque(2, 0.0)),
    "torque_neg_slalom": ("slalom", "fr reads -600 N m", _torque(1, -600.0)),
    "torque_high_case1": ("constant_steer_case1", "rr reads 800 N m", _torque(3, 800.0)),
    "torque_zero_case1": ("constant_steer_case1", "rl reads 0", _torque(2, 0.0)),
    "gnss_zero_brake": (str(SCENARIOS / "brake_turn.toml"), "the GNSS/INS reads 0", _gnss(False)),
    "gnss_frozen_brake": (str(SCENARIOS / "brake_turn.toml"), "the GNSS/INS frozen", _gnss(True)),
    "gnss_zero_accel": (str(SCENARIOS / "const_steer_accel.toml"), "the GNSS/INS reads 0", _gnss(False)),
    "gnss_frozen_accel": (str(SCENARIOS / "const_steer_accel.toml"), "the GNSS/INS frozen", _gnss(True)),
    "gnss_zero_sine": ("sine_steer", "the GNSS/INS reads 0", _gnss(False)),
    "gnss_v_zero_sine": ("sine_steer", "the GNSS/INS v reads 0 (not checked)", _gnss_v(0.0)),
    "gnss_v_zero_case1": ("constant_steer_case1", "the GNSS/INS v reads 0 (not checked)", _gnss_v(0.0)),
    "steer_zero_sine": ("sine_steer", "both front angles read 0", _steer((0, 1), lambda d, d0: 0.0)),
    "steer_zero_case1": ("constant_steer_case1", "both front angles read 0", _steer((0, 1), lambda d, d0: 0.0)),
    "steer_frozen_sine": ("sine_steer", "both front angles frozen", _steer((0, 1), lambda d, d0: d0)),
    "steer_frozen_ramp": ("ramp_steer", "both front angles frozen", _steer((0, 1), lambda d, d0: d0)),
    "steer_fl_zero_sine": ("sine_steer", "fl's angle reads 0", _steer((0,), lambda d, d0: 0.0)),
    "steer_fl_zero_case1": ("constant_steer_case1", "fl's angle reads 0", _steer((0,), lambda d, d0: 0.0)),
    "steer_fl_half_case1": ("constant_steer_case1", "fl's angle reads half", _steer((0,), lambda d, d0: 0.5 * d)),
    "steer_spikes_sine": (
        "sine_steer",
        "fl's angle reads 0.5 rad every 97th cycle",
        _steer((0,), lambda d, d0: 0.5, 97),
    ),
    "steer_zero_brake": (
        str(SCENARIOS / "brake_turn.toml"),
        "both front angles read 0",
        _steer((0, 1), lambda d, d0: 0.0),
    ),
    # not checked (docs/evaluation.md, "a suspension sensor failing on time"): what such a fault costs
    "imu_r_zero_sine": ("sine_steer", "the gyro's r reads 0", _gyro_r(lambda r, r0: 0.0)),
    "imu_r_zero_case1": ("constant_steer_case1", "the gyro's r reads 0", _gyro_r(lambda r, r0: 0.0)),
    "imu_r_half_sine": ("sine_steer", "the gyro's r reads half", _gyro_r(lambda r, r0: 0.5 * r)),
    "imu_ay_zero_sine": ("sine_steer", "a_y reads 0", _accel(1, lambda a, a0: 0.0)),
    "imu_ay_zero_case1": ("constant_steer_case1", "a_y reads 0", _accel(1, lambda a, a0: 0.0)),
    "imu_ay_half_sine": ("sine_steer", "a_y reads half", _accel(1, lambda a, a0: 0.5 * a)),
    "imu_ay_frozen_case1": (
        "constant_steer_case1",
        "a_y frozen (not caught: 0.75 m/s^2 off)",
        _accel(1, lambda a, a0: a0),
    ),
    "imu_ax_zero_brake": (str(SCENARIOS / "brake_turn.toml"), "a_x reads 0", _accel(0, lambda a, a0: 0.0)),
    "imu_frozen_sine": ("sine_steer", "the IMU frozen", _imu_frozen),
    "imu_frozen_ramp": ("ramp_steer", "the IMU frozen", _imu_frozen),
    "suspension_zero_sine": ("sine_steer", "fl's deflection reads 0 (not checked)", _hz(0, lambda h, h0: 0.0)),
    "suspension_frozen_sine": ("sine_steer", "fl's deflection frozen (not checked)", _hz(0, lambda h, h0: h0)),
    "suspension_off_sine": ("sine_steer", "fl's deflection 20 mm off (not checked)", _hz(0, lambda h, h0: h + 0.02)),
    "suspension_zero_case1": (
        "constant_steer_case1",
        "fl's deflection reads 0 (not checked)",
        _hz(0, lambda h, h0: 0.0),
    ),
}

FROM_START = {
    "wheel_high_tunnel_sine",
    "wheel_high_tunnel_turn",
    "wheel_spare_rl_sine",
    "wheel_spare_fr_sine",
}  # these fail from 0 s whatever --from-s
# these fail from their own time whatever --from-s: a frozen angle frozen where it is not 0 (the sine's peak, 5.5 s;
# the ramp's -6 deg, past its excitation at 12 s)
FROM_S = {"steer_frozen_sine": 5.5, "steer_frozen_ramp": 16.7}


def _run(job: tuple[str, float]) -> dict:
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.pipeline import Estimator
    from trfcd.estimation.types import Status
    from trfcd.evaluate import rms_from_first_active
    from trfcd.params import load_vehicle
    from trfcd.training.dataset import usable_cycles

    name, from_s = job
    scenario, _, fail = CASES[name]
    res = simulate(load_scenario(Path(scenario) if scenario.endswith(".toml") else scenario))
    smp = samples(res)[: usable_cycles(res.truth)]
    k0 = 0 if name in FROM_START else round(FROM_S.get(name, from_s) / 0.01)
    mu_true = np.asarray(res.truth["mu"], dtype=float)[: len(smp)]
    fy_true = np.asarray(res.truth["fy"], dtype=float)[: len(smp)]
    fz_true = np.asarray(res.truth["fz"], dtype=float)[: len(smp)]
    out: dict = {"name": name}
    for label in ("sound", "failed"):
        run = []
        for k, s in enumerate(smp):
            if label == "failed" and k >= k0:
                s = s.without(0)  # a copy
                fail(s, k, smp[k0])
            run.append(s)
        est = Estimator(load_vehicle())
        rec = est.run(run)
        r = rms_from_first_active(rec["mu"], mu_true, rec["status"])
        fy_err = np.sqrt(np.mean((rec["fy"][k0 + 100 :] - fy_true[k0 + 100 :]) ** 2, axis=0))
        fz_err = np.sqrt(np.mean((rec["fz"][k0 + 100 :] - fz_true[k0 + 100 :]) ** 2, axis=0))
        front = [x for x in r[:2] if x is not None]  # None: never active
        out[label] = (float(np.mean(front)) if front else float("nan"), float(fy_err.max()), float(fz_err.max()))
        out[label + "_report"] = est.sensor_report()
        out[label + "_held"] = float(np.mean(rec["status"][k0:, :2] == int(Status.STALE_INPUT)))
    return out


def main(argv: list[str] | None = None) -> int:
    from trfcd.estimation.pipeline import FAILED_SIGNAL_KEYS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated case names (default: all): " + ", ".join(CASES))
    ap.add_argument(
        "--from-s", type=float, default=5.0, help="the signal fails from this time on, s (0: from the start)"
    )
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(CASES)
    unknown = [n for n in names if n not in CASES]
    if unknown:
        ap.error(f"unknown case(s): {', '.join(unknown)}")
    with ProcessPoolExecutor(2) as ex:  # this machine's two cores; each job builds its own estimators
        results = list(ex.map(_run, [(n, args.from_s) for n in names]))
    print(
        f"signals failed from {args.from_s:g} s on, frames on time; front RMS of the published mu, the worst wheel's "
        "Fy and Fz RMS error (N)"
    )
    print("| case | scenario | what fails | sound | failed | fronts held after the failure | episodes counted |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        scenario, what, _ = CASES[r["name"]]
        rep = r["failed_report"]
        counted = ", ".join(f"{k} {rep[k]}" for k in FAILED_SIGNAL_KEYS if k in rep)
        print(
            f"| {r['name']} | {Path(scenario).stem} | {what} | {r['sound'][0]:.3f}, {r['sound'][1]:.0f} / "
            f"{r['sound'][2]:.0f} N | {r['failed'][0]:.3f}, {r['failed'][1]:.0f} / {r['failed'][2]:.0f} N "
            f"| {100 * r['failed_held']:.0f} % | {counted or 'none'} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
