"""What-if: the NLS fit at a lower rate than every cycle. How much replay throughput and Estimator.step time would
it buy, and how much would it change the published mu?

    .venv/bin/python benchmarks/whatif_nls_rate.py [--seconds 60] [--every 1,2,5,10] [--log X.log]

Nothing in trfcd is changed: for each rate k the benchmark wraps the estimator's own ``NlsEstimator.step`` so that
it runs on every k-th cycle (then as a global search: the windows moved on by k samples) and returns the previous
result otherwise (so the arbiter sees a fit at most k - 1 cycles old as fresh), then replays the first `--seconds` of the bench's recorded drive through ``trfcd.replay.replay``.
Reported per k: replay x real time (wall), Estimator.step mean CPU us per cycle, and the largest and RMS change
of the published mu, the NLS mu and the confidence against k = 1 (same frames), and the share of wheel-cycles
whose status changed.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from trfcd import bench


def _decimate(nls: Any, every: int) -> None:
    """Make the NLS estimator `nls` (NlsEstimator) step on every `every`-th cycle only: in between it returns its
    last result, still marked fresh (instance attribute; the class is untouched). After a skip the windows have
    moved on by `every` samples, so the real step is told they did not move on by one (no warm start)."""
    real = nls.step
    state: dict[str, Any] = {"n": 0, "last": None}

    def step(alpha_win: Any, fy_win: Any, fz_win: Any, alpha_now: Any, excited: Any = None, shifted: Any = None) -> Any:
        n = state["n"]
        state["n"] = n + 1
        if state["last"] is None or n % every == 0:
            state["last"] = real(
                alpha_win, fy_win, fz_win, alpha_now, excited, shifted=bool(shifted) if every == 1 else False
            )
        return state["last"]

    nls.step = step


class _StepCpu:
    """Wraps Estimator.step to sum its thread CPU time."""

    def __init__(self, est: Any) -> None:
        self.est = est
        self.ns = 0
        self.n = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.est, name)

    def step(self, sample: Any) -> Any:
        t0 = time.thread_time_ns()
        out = self.est.step(sample)
        self.ns += time.thread_time_ns() - t0
        self.n += 1
        return out

    def reset(self) -> None:
        self.est.reset()


def run(log: Path, every: list[int]) -> dict[str, Any]:
    from trfcd.replay import arrays, replay

    out: dict[str, Any] = {}
    base: dict[str, np.ndarray] | None = None
    for k in every:
        _, comp = bench._components()
        _decimate(comp.estimator.nls, k)
        timed = _StepCpu(comp.estimator)
        comp.estimator = timed
        with bench.gc_off():
            res = replay(log, comp, keep=True, reader_process=False)  # as measured before the reader process
        _, mu, status, nls = arrays(res.estimates)
        conf = np.array([e.confidence for e in res.estimates], dtype=float)
        row: dict[str, Any] = {
            "replay_x_realtime": round(res.x_realtime, 2),
            "step_cpu_mean_us": round(timed.ns / max(timed.n, 1) / 1e3, 1),
        }
        cur = {"mu": mu, "mu_nls": nls, "confidence": conf, "status": status}
        if base is None:
            base = cur
        else:
            for key in ("mu", "mu_nls", "confidence"):
                d = np.abs(cur[key] - base[key])
                d = d[np.isfinite(d)]
                row[f"{key}_max_change"] = round(float(d.max()), 4) if d.size else None
                row[f"{key}_rms_change"] = round(float(np.sqrt(np.mean(d**2))), 5) if d.size else None
            row["status_changed_share"] = round(float(np.mean(cur["status"] != base["status"])), 4)
        out[f"every_{k}"] = row
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="seconds of the drive to replay")
    p.add_argument("--every", default="1,2,5,10", help="NLS fit every k-th cycle, comma-separated (1 first)")
    p.add_argument("--log", type=Path, default=None, help="candump log (default: the bench's cached 600 s drive)")
    args = p.parse_args()
    every = [int(x) for x in args.every.split(",")]
    if every[0] != 1:
        every = [1, *every]
    log = args.log or bench.drive_log(bench.DEFAULT_CACHE, 600.0)[0]
    with tempfile.TemporaryDirectory() as tmp:
        short = Path(tmp) / "drive.log"
        n = int(args.seconds * 700)
        with log.open() as src, short.open("w") as dst:
            for i, line in enumerate(src):
                if i >= n:
                    break
                dst.write(line)
        res = run(short, every)
    sys.stdout.write(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
