# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Slip-angle and Fy/Fz accuracy of the observer on the held-out test scenarios of the training recipe.

    .venv/bin/python benchmarks/slip_accuracy.py [--per-scenario] [--json] [--relaxation-m L]

Every test-split scenario of `trfcd train`'s recipe (never trained on) is simulated and run through the
estimator's feature path (EKF cascade, eq. 1 slip, 5 Hz filter: `Estimator.features`; no TDNN or NLS). Scored
against the simulator's truth through the same 5 Hz filter, front wheels, from the third second on (the
observer's start-up left out): the RMS error of the filtered slip angle (degree) and of Fy/Fz, per scenario, then
over the scenarios grouped by the run's mean mu. Only bus signals enter the estimator; truth only scores.

`--relaxation-m L` gives the estimator's data sheet a lateral relaxation length of L m (the simulated cars keep
the data sheet's 0.45 m): the observer's Fy prior lags with it (docs/evaluation.md, "Measured at stop 25").

To compare with another tree (e.g. the observer before a change), put it first on the path:
`git worktree add /tmp/old REV && PYTHONPATH=/tmp/old .venv/bin/python benchmarks/slip_accuracy.py`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

MU_CLASSES = ((0.0, 0.5), (0.5, 0.8), (0.8, 9.0))
SKIP_CYCLES = 200  # the first 2 s
MIN_CYCLES = SKIP_CYCLES + 1  # at least one scored cycle


def main(argv: list[str] | None = None) -> int:
    from trfcd.estimation.lowpass import LowPass
    from trfcd.estimation.pipeline import Estimator
    from trfcd.params import load_vehicle
    from trfcd.training import dataset as ds

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-scenario", action="store_true", help="print one line per scenario too")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--relaxation-m", type=float, default=None, help="the estimator's lateral relaxation length, m")
    args = ap.parse_args(argv)
    recipe = dataclasses.replace(ds.DatasetRecipe(), **ds.HELD_OUT_NOISE)
    vehicle = load_vehicle()
    if args.relaxation_m is not None:
        vehicle = dataclasses.replace(
            vehicle, tire=dataclasses.replace(vehicle.tire, relaxation_length_lat_m=args.relaxation_m)
        )
    rows = []
    for plan in ds.split_plans(recipe, 2):
        res, smp = ds.simulate_plan(plan, source="benchmark")
        n = len(smp)
        if n < MIN_CYCLES:  # spun out early: too little to score
            continue
        feats = Estimator(vehicle, model=None).features(smp)
        truth = {k: np.asarray(res.truth[k][:n], dtype=float) for k in ("alpha", "fy", "fz", "mu")}
        alpha_t = LowPass(4).filter_batch(truth["alpha"])
        fyfz_t = LowPass(4).filter_batch(truth["fy"]) / LowPass(4).filter_batch(truth["fz"])
        sl = slice(SKIP_CYCLES, n)
        e_alpha = np.rad2deg(feats["alpha"][sl, :2] - alpha_t[sl, :2])
        e_fyfz = feats["fy_fz"][sl, :2] - fyfz_t[sl, :2]
        rows.append(
            {
                "name": plan["name"],
                "kind": plan["kind"],
                "mu_mean": float(truth["mu"][sl].mean()),
                "speed_m_s": float(plan["speed_m_s"]),
                "alpha_rms_deg": float(np.sqrt(np.nanmean(e_alpha**2))),
                "fy_fz_rms": float(np.sqrt(np.nanmean(e_fyfz**2))),
            }
        )
    mu = np.array([r["mu_mean"] for r in rows])
    ea = np.array([r["alpha_rms_deg"] for r in rows])
    ef = np.array([r["fy_fz_rms"] for r in rows])
    classes = {}
    for lo, hi in MU_CLASSES:
        sel = (mu >= lo) & (mu < hi)
        classes[f"mu {lo:g}-{hi:g}"] = {
            "scenarios": int(sel.sum()),
            "alpha_rms_deg": float(np.sqrt(np.mean(ea[sel] ** 2))) if sel.any() else None,
            "fy_fz_rms": float(np.sqrt(np.mean(ef[sel] ** 2))) if sel.any() else None,
        }
    report = {
        "scenarios": len(rows),
        "alpha_rms_deg": float(np.sqrt(np.mean(ea**2))),
        "fy_fz_rms": float(np.sqrt(np.mean(ef**2))),
        "by_mu": classes,
        "per_scenario": rows,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    if args.per_scenario:
        for r in rows:
            print(
                f"{r['name']:30s} {r['kind']:11s} mu {r['mu_mean']:.2f} {r['speed_m_s']:5.1f} m/s  "
                f"alpha {r['alpha_rms_deg']:.3f} deg  Fy/Fz {r['fy_fz_rms']:.4f}"
            )
    print(f"{len(rows)} held-out test scenarios, front wheels, from t = {SKIP_CYCLES / 100:g} s")
    print("| roads | scenarios | slip angle RMS, degree | Fy/Fz RMS |")
    print("|---|---|---|---|")
    for k, c in classes.items():
        print(f"| {k} | {c['scenarios']} | {c['alpha_rms_deg']:.3f} | {c['fy_fz_rms']:.4f} |")
    print(f"| all | {len(rows)} | {report['alpha_rms_deg']:.3f} | {report['fy_fz_rms']:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
