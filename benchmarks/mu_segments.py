"""The TDNN's error per constant-mu segment of a scenario (the whole chain, as `trfcd evaluate` runs it).

Each segment runs from 1 s after a change of the true mu on the front wheels to the next change; per segment it
prints the true mu, the RMS error and the bias of the published TDNN estimate on fl and fr, and how close to
its limit each front tire works there (truth |Fy| / (mu Fz), mean over the segment).

    .venv/bin/python benchmarks/mu_segments.py [SCENARIO] [--model M.npz] [--settle 1.0] [--vehicle CAR.toml]

--vehicle: the car's data sheet, as `trfcd evaluate --vehicle` (the car driven and the estimator's parameters).
"""

from __future__ import annotations

import argparse
import itertools
import sys

import numpy as np

from sim_bridge.scenario import load_scenario
from sim_bridge.simulate import simulate
from trfcd.estimation.tdnn import TdnnModel
from trfcd.evaluate import run_chain
from trfcd.params import load_vehicle
from trfcd.training.export import default_model_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="constant_steer_case1")
    ap.add_argument("--model", default=str(default_model_path()))
    ap.add_argument("--settle", type=float, default=1.0, help="seconds skipped after each change of mu")
    ap.add_argument("--vehicle", help="the car's data sheet (default configs/vehicle.toml)")
    args = ap.parse_args(argv)
    vehicle = load_vehicle(args.vehicle)
    sc = load_scenario(args.scenario)
    res = simulate(sc, vehicle)
    run = run_chain(sc, res, TdnnModel.load(args.model), vehicle=vehicle)
    n = run.t.size
    t, mu, truth = run.t, run.mu["tdnn"][:, :2], run.mu_true[:, :2]
    fy = np.abs(np.asarray(res.truth["fy"], dtype=float)[:n, :2])
    fz = np.asarray(res.truth["fz"], dtype=float)[:n, :2]
    sat = fy / np.maximum(truth * fz, 1.0)
    change = np.flatnonzero((np.diff(truth, axis=0) != 0).any(axis=1)) + 1
    bounds = [0, *change.tolist(), n]
    sys.stdout.write(f"{args.scenario}, TDNN fl / fr, from {args.settle:g} s after each change of mu\n")
    for a, b in itertools.pairwise(bounds):
        m = np.zeros(n, dtype=bool)
        m[a:b] = True
        m &= t >= t[a] + args.settle
        if not m.any():
            continue
        e = mu[m] - truth[m]
        rms = np.sqrt(np.mean(e**2, axis=0))
        bias = e.mean(axis=0)
        s = sat[m].mean(axis=0)
        sys.stdout.write(
            f"  {t[a]:5.1f}-{t[b - 1]:5.1f} s  mu {truth[a, 0]:.2f} / {truth[a, 1]:.2f}: RMS {rms[0]:.3f} / {rms[1]:.3f}, "
            f"bias {bias[0]:+.3f} / {bias[1]:+.3f}, saturation {s[0]:.2f} / {s[1]:.2f}\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
