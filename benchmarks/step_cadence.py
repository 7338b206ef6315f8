"""Estimator.step back to back against Estimator.step at the bus cadence (one call every 10 ms, sleeping between).

The daemon steps once per 10 ms cycle and idles in between; `trfcd bench`'s step figure calls it back to back. On
this machine the same calls take about twice as long at the bus cadence (caches and branch predictors go cold
while the core idles, and a virtual CPU may be descheduled), which is most of the gap between the bench's step
time and the daemon's cycle time. The checker (Estimator.run_checker: the NLS) is timed on its own, as the daemon
runs it after the cycle's frames are out (trfcd.bench.measure_step_split).

    .venv/bin/python benchmarks/step_cadence.py [--scenario slalom] [--cycles 1500] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys

from trfcd import bench


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="slalom")
    ap.add_argument("--cycles", type=int, default=1500)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    data = bench.load_data([args.scenario])
    model = bench.load_model()
    out = {
        name: bench.measure_step_split(data, model, args.cycles, period)
        for name, period in (("back_to_back", 0.0), ("every_10_ms", 0.01), ("back_to_back_again", 0.0))
    }
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
        return 0
    for name, r in out.items():
        s, c = r["step_us"], r["run_checker_us"]
        sys.stdout.write(
            f"{name:>20}: step p50 {s['p50']:7.1f} / p99 {s['p99']:7.1f} us; "
            f"run_checker p50 {c['p50']:6.1f} / p99 {c['p99']:6.1f} us\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
