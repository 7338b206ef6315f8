"""Simulator speed benchmark: `python benchmarks/sim_speed.py [--json]` (same as `sim-bridge bench`)."""

from __future__ import annotations

import argparse

from sim_bridge.bench import run_bench

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--batch-s", type=float, default=2000.0)
    args = parser.parse_args()
    print(run_bench(json_out=args.json, batch_s=args.batch_s))  # noqa: T201
