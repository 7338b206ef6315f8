# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Slip-angle bias and estimation start on ramp_steer over several noise seeds.

    .venv/bin/python benchmarks/slip_bias.py [--seeds 7,8,9,10,11] [--c-alpha FRONT,REAR]

ramp_steer (road-wheel angle 0 -> -18 deg over 50 s) is simulated with each noise seed and run through the
estimator (observer, eq. 1 slip, 5 Hz filter; TDNN and NLS are not needed for this). Reported per seed: when the
estimated and the true |alpha| of fl and fr first exceed 1 degree (the arbiter's activation), the mean of
|alpha_est| - |alpha_true| from 5 to 15 s per wheel (the linear range, degrees), and the front/rear Fy RMS error
in % of the peak |Fy|. `--c-alpha` replaces the data sheet's Dugoff cornering stiffness (N/rad), e.g.
`--c-alpha 45000,45000` for the value used before the correction documented in configs/vehicle.toml.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from sim_bridge.frames import samples
from sim_bridge.scenario import load_scenario
from sim_bridge.simulate import simulate_batch
from trfcd.estimation.pipeline import Estimator
from trfcd.params import load_vehicle


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="7,8,9,10,11", help="comma-separated noise seeds (7: the shipped scenario)")
    ap.add_argument("--c-alpha", default=None, metavar="FRONT,REAR", help="override C_alpha, N/rad")
    args = ap.parse_args(argv)
    vehicle = load_vehicle()
    if args.c_alpha:
        cf, cr = (float(v) for v in args.c_alpha.split(","))
        est = dataclasses.replace(
            vehicle.estimator, cornering_stiffness_front_n_rad=cf, cornering_stiffness_rear_n_rad=cr
        )
        vehicle = dataclasses.replace(vehicle, estimator=est)
    e = vehicle.estimator
    print(
        f"C_alpha front / rear: {e.cornering_stiffness_front_n_rad:.0f} / {e.cornering_stiffness_rear_n_rad:.0f} N/rad"
    )
    base = load_scenario("ramp_steer")
    seeds = [int(s) for s in args.seeds.split(",")]
    scenarios = [dataclasses.replace(base, seed=s, name=f"ramp_steer@{s}") for s in seeds]
    thr = math.radians(1.0)
    print("| seed | start fl / fr, s (true) | alpha bias 5-15 s, deg fl / fr / rl / rr | Fy RMS % of peak |")
    print("|---|---|---|---|")
    for sc, res in zip(scenarios, simulate_batch(scenarios, progress=False)):
        smp = samples(res)
        rec = Estimator(vehicle, model=False).run(smp)
        n = len(smp)
        t = np.arange(n) * 0.01
        a_true = np.asarray(res.truth["alpha"], dtype=float)[:n]
        fy_true = np.asarray(res.truth["fy"], dtype=float)[:n]
        start = [t[np.argmax(np.abs(rec["alpha"][:, w]) > thr)] for w in range(2)]
        start_true = [t[np.argmax(np.abs(a_true[:, w]) > thr)] for w in range(2)]
        lin = (t > 5.0) & (t < 15.0)
        bias = np.degrees(np.mean(np.abs(rec["alpha"][lin]) - np.abs(a_true[lin]), axis=0))
        fy_pct = 100.0 * np.sqrt(np.mean((rec["fy"] - fy_true) ** 2, axis=0)) / np.abs(fy_true).max(axis=0)
        print(
            f"| {sc.seed} | {start[0]:.2f} / {start[1]:.2f} ({start_true[0]:.2f} / {start_true[1]:.2f}) | "
            + " / ".join(f"{b:+.3f}" for b in bias)
            + " | "
            + " / ".join(f"{p:.1f}" for p in fy_pct)
            + " |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
