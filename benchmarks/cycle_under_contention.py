"""The daemon's cycle latency when other processes compete for the CPUs, and what a real-time scheduling policy
does to it (the question behind a missed p99 on a shared machine).

    .venv/bin/python benchmarks/cycle_under_contention.py [--burners 2] [--cycles 2000] [--policies other,fifo]

For each policy, `--burners` CPU-bound processes (a python busy loop each, nice 0, as other users' jobs) run
while the real daemon is fed the bench's recorded drive at real time on the virtual bus (trfcd.bench.
run_daemon_on_bus), then they are stopped. `fifo` puts this process (and the threads it starts: the daemon's loop,
the Notifier thread, the feeder and the receiver) under SCHED_FIFO priority 10, as systemd's
``CPUSchedulingPolicy=fifo`` / ``CPUSchedulingPriority=10`` would (needs CAP_SYS_NICE; the kernel's RT throttling
keeps 5 % of each second for other tasks). Prints, per policy, the machine's CPU pressure (PSI) and the cycle
latency with its legs (frame sent -> dequeued by the loop, dequeued -> frames handed to the bus).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from trfcd import bench

_CHILD = r"""
import asyncio, json, os, sys, time
import numpy as np
from pathlib import Path
from trfcd import bench
policy, log, n = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
if policy == "fifo":
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
sched = bench.make_schedule(log, n, speed=1.0)
p0, t0 = bench.cpu_pressure_us(), time.perf_counter()
run = asyncio.run(bench.run_daemon_on_bus(sched))
p1, t1 = bench.cpu_pressure_us(), time.perf_counter()
out = {"psi_pct": None if p0 is None else round(100 * (p1 - p0) / 1e6 / (t1 - t0), 1),
       "cycle_us": bench.percentiles_us(run.latency_ns()), "legs": run.decomposition(),
       "lost_cycles": run.lost_cycles()}
print(json.dumps(out))
"""


def measure(policy: str, log: Path, cycles: int, burners: int) -> dict:
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(burners)]
    try:
        time.sleep(0.5)
        res = subprocess.run(
            [sys.executable, "-c", _CHILD, policy, str(log), str(cycles)],
            capture_output=True,
            text=True,
            timeout=cycles * 0.01 + 120,
            check=False,
        )
    finally:
        for h in hogs:
            h.kill()
        for h in hogs:
            h.wait()
    if res.returncode != 0:
        return {"error": (res.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--burners", type=int, default=2, help="CPU-bound competitor processes (default 2)")
    p.add_argument("--cycles", type=int, default=2000, help="cycles at real time per policy")
    p.add_argument("--policies", default="other,fifo", help="comma-separated: other (the default), fifo")
    p.add_argument("--log", type=Path, default=None, help="candump log (default: the bench's cached 600 s drive)")
    args = p.parse_args()
    log = args.log or bench.drive_log(bench.DEFAULT_CACHE, 600.0)[0]
    if "fifo" in args.policies and not hasattr(os, "SCHED_FIFO"):
        sys.exit("SCHED_FIFO is not available on this platform")
    for policy in args.policies.split(","):
        r = measure(policy.strip(), log, args.cycles, args.burners)
        if "error" in r:
            sys.stdout.write(f"{policy:6s} failed: {r['error']}\n")
            continue
        c, legs = r["cycle_us"], r.get("legs") or {}
        hop = (legs.get("sent_to_dequeued_us") or {}).get("p99", np.nan)
        dae = (legs.get("dequeued_to_handed_us") or {}).get("p99", np.nan)
        sys.stdout.write(
            f"{policy:6s} {args.burners} burners, CPU pressure {r['psi_pct']} %: cycle p50 {c['p50']:.0f} / p99 "
            f"{c['p99']:.0f} / max {c['max']:.0f} us; p99 legs: sent -> dequeued {hop:.0f} us, dequeued -> handed "
            f"{dae:.0f} us; lost cycles {r['lost_cycles']}\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
