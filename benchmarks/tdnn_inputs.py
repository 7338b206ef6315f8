# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Which TDNN inputs: the paper's two windows against the extra input blocks, like for like.

    .venv/bin/python benchmarks/tdnn_inputs.py [--time-budget 150] [--json]

Every variant uses the same cached features (`trfcd train`'s data set, out/cache/), the same split by scenario,
the same optimiser (trfcd.training.train.train_network: Adam + L-BFGS, seed 0) with the same wall-time cap, and
sign canonicalisation, so the only difference is the input blocks (trfcd.estimation.tdnn.INPUT_BLOCKS). Reported
per variant: the number of inputs, R and mse on the test split (90 scenarios never trained on) and the test mse
of the windows whose tire worked at >= 0.8 of its limit (truth, a diagnostic only). The shipped model's blocks
are the DatasetRecipe default. docs/evaluation.md quotes this table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from trfcd.training import dataset as ds
from trfcd.training.train import TrainConfig, evaluate_fit, fit_by_saturation, train_network

VARIANTS = {
    "paper: Fy/Fz, alpha": ("fy_fz", "alpha"),
    "+ Fz": ("fy_fz", "alpha", "fz"),
    "+ Fz, partner Fy/Fz, partner Fz": ("fy_fz", "alpha", "fz", "fy_fz_partner", "fz_partner"),
    "+ Fz, partner Fy/Fz, partner alpha, partner Fz": (
        "fy_fz",
        "alpha",
        "fz",
        "fy_fz_partner",
        "alpha_partner",
        "fz_partner",
    ),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time-budget", type=float, default=150.0, help="optimiser wall-time cap per variant, s")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    cfg = TrainConfig(time_budget_s=args.time_budget)
    base = ds.DatasetRecipe()
    rows = []
    for label, inputs in VARIANTS.items():
        data = ds.build_dataset(dataclasses.replace(base, inputs=inputs), progress=False)
        data = data.subset(~data.mirrored)  # canonicalised: a mirrored window is its original
        t0 = time.perf_counter()
        net, hist = train_network(
            data.x, data.y, data.split, cfg, data.weight, progress=False, sign_canonical=True, inputs=inputs
        )
        fit = evaluate_fit(net, data)
        sat = fit_by_saturation(net, data).get("identifiable_0.8_and_above", {})
        rows.append(
            {
                "variant": label,
                "inputs": list(inputs),
                "n_in": int(net.w1.shape[1]),
                "test_R": fit["test"]["R"],
                "test_mse": fit["test"]["mse"],
                "test_mse_sat_0.8": sat.get("mse"),
                "train_s": round(time.perf_counter() - t0, 1),
                "stop": hist["stop_reason"],
            }
        )
        if not args.json:
            r = rows[-1]
            print(f"{label}: n_in {r['n_in']}, test R {r['test_R']:.3f}, mse {r['test_mse']:.3e}", flush=True)
    if args.json:
        print(json.dumps({"time_budget_s": args.time_budget, "variants": rows}, indent=2))
        return 0
    print("\n| inputs | n_in | test R | test mse | test mse, windows at >= 0.8 of the limit | optimiser |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['variant']} | {r['n_in']} | {r['test_R']:.3f} | {r['test_mse']:.2e} | "
            f"{r['test_mse_sat_0.8']:.1e} | {r['train_s']:.0f} s, {r['stop']} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
