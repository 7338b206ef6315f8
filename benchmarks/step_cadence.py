"""Estimator.step back to back against Estimator.step at the bus cadence (one call every 10 ms, sleeping between).

The daemon steps once per 10 ms cycle and idles in between; `trfcd bench`'s step figure calls it back to back. On
this machine the same calls take about twice as long at the bus cadence (caches and branch predictors go cold
while the core idles, and a virtual CPU may be descheduled), which is most of the gap between the bench's step
time and the daemon's cycle time. The checker (Estimator.run_checker: the NLS) is timed on its own, as the daemon
runs it after the cycle's frames are out.

    .venv/bin/python benchmarks/step_cadence.py [--scenario slalom] [--cycles 1500] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from trfcd import bench
from trfcd.estimation.pipeline import Estimator


def run(samples: list, vehicle, model, period_s: float) -> dict[str, dict[str, float]]:
    """Percentiles (us) of step (without the checker) and of run_checker, after 200 warm-up cycles."""
    est = Estimator(vehicle, model=model)
    clock = time.perf_counter
    step_us, check_us = [], []
    for s in samples:
        t0 = clock()
        est.step(s)
        t1 = clock()
        est.run_checker()
        t2 = clock()
        step_us.append((t1 - t0) * 1e6)
        check_us.append((t2 - t1) * 1e6)
        if period_s > 0:
            time.sleep(max(period_s - (t2 - t0), 0.0))

    def pct(v: list[float]) -> dict[str, float]:
        a = np.asarray(v[200:])
        return {k: round(float(np.percentile(a, q)), 1) for k, q in (("p50", 50), ("p99", 99))}

    return {"step_us": pct(step_us), "run_checker_us": pct(check_us)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="slalom")
    ap.add_argument("--cycles", type=int, default=1500)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    data = bench.load_data([args.scenario])
    samples = data.samples[0][: args.cycles]  # (one list of samples per scenario)
    model = bench.load_model()
    out = {
        "back_to_back": run(samples, data.vehicle, model, 0.0),
        "every_10_ms": run(samples, data.vehicle, model, 0.01),
        "back_to_back_again": run(samples, data.vehicle, model, 0.0),
    }
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        for name, r in out.items():
            sys.stdout.write(
                f"{name:>20}: step p50 {r['step_us']['p50']:7.1f} / p99 {r['step_us']['p99']:7.1f} us; "
                f"run_checker p50 {r['run_checker_us']['p50']:6.1f} / p99 {r['run_checker_us']['p99']:6.1f} us\n"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
