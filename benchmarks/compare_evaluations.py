# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Side by side: the front-wheel RMS of several `trfcd evaluate --json` reports, per scenario and on average.

    .venv/bin/trfcd evaluate --generalisation --json > A.json
    .venv/bin/trfcd evaluate --generalisation --json --model B.npz > B.json
    .venv/bin/python benchmarks/compare_evaluations.py A.json B.json [--labels a,b] [--method tdnn]

Per scenario the mean of the fl and fr RMS of the chosen method (the paper scores the front wheels), for the
scenarios every report holds with a scored front wheel; then their mean and the confidence's rank correlation.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def front_rms(report: dict, scenario: str, method: str) -> float | None:
    """The mean of fl and fr RMS of `method` in `scenario`, None when a front wheel was never scored."""
    r = report["scenarios"][scenario]["rms"][method]
    if r["fl"] is None or r["fr"] is None:
        return None
    return (r["fl"] + r["fr"]) / 2.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", nargs="+", type=Path, help="`trfcd evaluate --json` outputs")
    ap.add_argument("--labels", help="column labels, comma-separated (default: the file names)")
    ap.add_argument("--method", default="tdnn", choices=("tdnn", "nls_dugoff", "nls_brush"))
    args = ap.parse_args(argv)
    reports = [json.loads(p.read_text()) for p in args.reports]
    labels = args.labels.split(",") if args.labels else [p.stem for p in args.reports]
    if len(labels) != len(reports):
        ap.error(f"{len(labels)} labels for {len(reports)} reports")
    names = [n for n in reports[0]["scenarios"] if all(n in r["scenarios"] for r in reports)]
    rows = []
    for n in names:
        v = [front_rms(r, n, args.method) for r in reports]
        if all(x is not None for x in v):
            rows.append((n, v))
    width = max(12, *(len(s) for s in labels))
    print(f"| scenario | {' | '.join(f'{s:>{width}}' for s in labels)} |")
    print(f"|---|{'---|' * len(labels)}")
    for n, v in rows:
        print(f"| {n} | {' | '.join(f'{x:>{width}.4f}' for x in v)} |")
    means = [sum(v[i] for _, v in rows) / len(rows) for i in range(len(reports))] if rows else []
    print(f"| mean of {len(rows)} | {' | '.join(f'{m:>{width}.4f}' for m in means)} |")
    rho = [r.get("confidence", {}).get("spearman_conf_vs_abs_error") for r in reports]
    print(f"| confidence Spearman | {' | '.join(f'{x:>{width}.3f}' if x is not None else ' ' * width for x in rho)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
