"""Daemon benchmarks: cycle latency on the virtual bus, and replay throughput (the bench engineer folds these into
``trfcd bench``).

cycle latency: a feeder thread plays a simulated drive onto a python-can `virtual` bus at real time; the daemon
(the real trfcd.daemon.Daemon) runs in the asyncio loop of the main thread. For every cycle the latency is from
the moment the cycle-closing frame (the cycle's last input frame) is on the bus (the feeder's send returned: it
sits in the daemon's receive queue), to the moment the daemon has handed that cycle's TRFC_FL..RR frames to its bus (an extra sink after the CAN output records it).
`internal` is the daemon's own figure (reader arrival -> frames sent; what TRFC_Status.cycle_time carries) and
`step` the Estimator.step share of it.

replay: `trfcd.replay.replay` over a candump log of the drive, wall time against bus time.

    .venv/bin/python benchmarks/daemon_latency.py [--seconds 20] [--scenario constant_steer_case1] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np

from sim_bridge.frames import iter_cycles, iter_frames
from sim_bridge.scenario import load_scenario
from sim_bridge.simulate import simulate
from trfcd.config import Config
from trfcd.daemon import Daemon
from trfcd.io.pipeline import build_components
from trfcd.io.sdnotify import SdNotifier
from trfcd.replay import replay


def _stats(us: np.ndarray) -> dict[str, float]:
    if us.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "p50": round(float(np.percentile(us, 50)), 1),
        "p99": round(float(np.percentile(us, 99)), 1),
        "max": round(float(us.max()), 1),
    }


class _TimedEstimator:
    """Wraps Estimator.step to time it (the benchmark's decomposition only)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.step_us: list[float] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def step(self, sample):
        t = time.perf_counter()
        out = self.inner.step(sample)
        self.step_us.append((time.perf_counter() - t) * 1e6)
        return out

    def reset(self) -> None:
        self.inner.reset()


class _SentAt:
    """Sink after the CAN output: when this cycle's TRFC frames have been handed to the bus."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.done: dict[int, float] = {}

    def on_estimate(self, est, sample) -> None:
        self.done[round((est.t - self.t0) / 0.01)] = time.perf_counter()

    def close(self) -> None:
        pass


def _feed(result, channel: str, sent: dict[int, float], speed: float, stop: threading.Event) -> None:
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        start = time.perf_counter()
        for k, frames in enumerate(iter_cycles(result)):
            if stop.is_set():
                break
            delay = start + k * 0.01 / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            for msg in frames[:-1]:
                bus.send(msg)
            bus.send(frames[-1])  # the cycle-closing frame: once send returns it is in the daemon's rx queue
            sent[k] = time.perf_counter()
    finally:
        bus.shutdown()


async def bench_latency(result, speed: float = 1.0) -> dict:
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    comps = build_components(Config())
    timed = _TimedEstimator(comps.estimator)
    comps.estimator = timed
    sink = _SentAt(float(result.t[0]))
    daemon = Daemon(Config(), interface="virtual", channel=channel, components=comps, extra_sinks=[sink],
                    notifier=SdNotifier(None), record_latency=True)  # fmt: skip
    task = asyncio.create_task(daemon.run())
    await daemon.ready.wait()
    sent: dict[int, float] = {}
    stop = threading.Event()
    feeder = threading.Thread(target=_feed, args=(result, channel, sent, speed, stop), daemon=True)
    feeder.start()
    while feeder.is_alive():
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.1)
    daemon.stop()
    await task
    lat = np.array([(sink.done[k] - t) * 1e6 for k, t in sent.items() if k in sink.done and k > 10])
    h = daemon.health
    return {
        "cycle_us": _stats(lat),
        "cycle_internal_us": _stats(np.array(list(daemon.latencies_us))[10:]),
        "step_us": _stats(np.array(timed.step_us[10:])),
        "cycles": len(lat),
        "lost_cycles": int(result.n - len([k for k in sent if k in sink.done])),
        "queue_overflows": int(h.bad_frames.get("rx_overflow", 0)),
        "tx_queue_full": h.tx_queue_full,
    }


def bench_replay(result) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "drive.log"
        writer = can.Logger(str(log))
        for m in iter_frames(result):
            m.channel = "vcan0"
            writer.on_message_received(m)
        writer.stop()
        comps = build_components(Config())
        res = replay(log, comps, keep=False, out_csv=Path(tmp) / "est.csv")
        return {
            "replay_x_realtime": round(res.x_realtime, 2),
            "frames_per_s": round(res.stats.frames / res.wall_s),
            "replay_wall_s": round(res.wall_s, 3),
            "replay_bus_s": round(res.bus_s, 2),
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="constant_steer_case1")
    p.add_argument("--seconds", type=float, default=20.0, help="drive length for the latency run (real time)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    sc = load_scenario(args.scenario)
    sc = dataclasses.replace(sc, duration_s=min(args.seconds, sc.duration_s))
    result = simulate(sc)
    out = asyncio.run(bench_latency(result))
    out.update(bench_replay(simulate(load_scenario(args.scenario))))
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        for k, v in out.items():
            sys.stdout.write(f"{k:>20}: {v}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
