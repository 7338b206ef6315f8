# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Where the error of a run that brakes or accelerates lies: before, during and after its speed change.

    .venv/bin/python benchmarks/speed_change_phases.py [--model X.npz] [--speed-change-share 0.35] [--split 2]

The test-split scenarios of `trfcd train --speed-change-share S`'s recipe that change speed (never trained on by
the shipped net, whose recipe has none; also held out from a net trained with that share) run through
`Estimator.run`. Per phase (before the change, during it and 0.5 s on, after it), the front wheels' RMS and mean
error of the fused TDNN mu against truth, and the mean |Fx/Fz| the observer reports there (braking: the friction
circle leaves the tire less lateral force at the same mu). Scored from each wheel's first active cycle, as
`trfcd evaluate` scores; a phase shorter than 0.2 s, or cut by a spin-out, is left out. About 1 min.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from trfcd.estimation.pipeline import Estimator
    from trfcd.evaluate import first_active
    from trfcd.params import load_vehicle
    from trfcd.training import dataset as ds
    from trfcd.training.export import default_model_path

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(default_model_path()), help="weights file")
    ap.add_argument("--speed-change-share", type=float, default=0.35)
    ap.add_argument("--split", type=int, default=2, help="0 training, 1 validation, 2 test")
    args = ap.parse_args(argv)
    recipe = dataclasses.replace(ds.DatasetRecipe(), speed_change_share=args.speed_change_share, **ds.HELD_OUT_NOISE)
    vehicle = load_vehicle()
    rows: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    for plan in ds.split_plans(recipe, args.split):
        if not plan.get("speed_change"):
            continue
        res, smp = ds.simulate_plan(plan, source="benchmark")
        n = len(smp)
        if n < 100:  # spun out at once
            continue
        rec = Estimator(vehicle, model=args.model).run(smp)
        t = rec["t"] - rec["t"][0]
        err = rec["mu_tdnn"][:, :2] - np.asarray(res.truth["mu"][:n], dtype=float)[:, :2]
        first = first_active(rec["status"])
        for w in range(2):  # scored from the wheel's first active cycle, as trfcd evaluate scores
            err[: first[w] if first[w] >= 0 else n, w] = np.nan
        fx_fz = np.abs(rec["fx"][:, :2] / np.maximum(rec["fz"][:, :2], 100.0))
        t0, t1 = plan["speed_table"][1][0], plan["speed_table"][2][0]
        phase = np.where(t < t0, 0, np.where(t < t1 + 0.5, 1, 2))
        for k, name in enumerate(("before", "during", "after")):
            m = phase == k
            e = err[m][np.isfinite(err[m])]
            if m.sum() < 20 or e.size == 0:
                continue
            rows.setdefault((plan["speed_change"], name), []).append(
                (float(np.sqrt(np.mean(e**2))), float(np.mean(e)), float(np.nanmean(fx_fz[m])))
            )
    print(f"{args.model}: test scenarios of speed_change_share {args.speed_change_share}, front wheels, fused mu")
    print("| change | phase | scenarios | RMS | mean error | mean abs(Fx/Fz) |")
    print("|---|---|---|---|---|---|")
    for change in ("brake", "accelerate"):
        for name in ("before", "during", "after"):
            v = np.array(rows.get((change, name), []))
            if v.size:
                rms, bias, fx = v.mean(axis=0)
                print(f"| {change} | {name} | {len(v)} | {rms:.3f} | {bias:+.3f} | {fx:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
