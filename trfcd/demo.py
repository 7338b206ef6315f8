"""``trfcd demo [--scenario NAME] [--realtime] [--mqtt URL] [--without INPUT,...]``: the simulator bridge and the daemon on an in-process
virtual bus, a live table per wheel, then the RMS summary and a PNG of mu against truth.

Nothing here is demo-only logic: the daemon is the same Daemon class `trfcd --channel ...` runs, on python-can's
`virtual` interface; the bridge sends sim_bridge.frames.iter_cycles paced like
sim_bridge.bridge.publish (with back-pressure, see _publish). The table reads the estimates the daemon produced
(a sink) and the simulator's truth of the same cycle.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np

from trfcd.argtypes import optional_inputs
from trfcd.config import DEFAULT_CONFIG_FILE, load_config
from trfcd.errors import TrfcdError
from trfcd.estimation.types import WHEELS, Estimate, Sample, Status, input_names
from trfcd.io.outputs import EstimateRecorder

log = logging.getLogger("trfcd.demo")

DEFAULT_SCENARIO = "constant_steer_case1"
DEFAULT_SPEED = 5.0  # x real time: the 50 s scenario in about 10 s


def _out(text: str = "") -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario", default=DEFAULT_SCENARIO, help=f"scenario name or .toml (default {DEFAULT_SCENARIO})"
    )
    parser.add_argument("--realtime", action="store_true", help="run at real time (default: faster)")
    parser.add_argument("--speed", type=float, default=DEFAULT_SPEED, help="x real time when not --realtime")
    parser.add_argument("--mqtt", default=None, help="also publish to MQTT: mqtt://host[:port][/prefix]")
    parser.add_argument("--config", default=None, help="daemon config TOML (default configs/trfcd.toml)")
    parser.add_argument("--png", default=None, help="where to write the figure (default demo-out/<scenario>.png)")
    parser.add_argument("--no-table", action="store_true", help="no live table (for logs)")
    parser.add_argument(
        "--without",
        type=optional_inputs,
        default=0,
        metavar="INPUT[,INPUT]",
        help="a car without these sensors (suspension, gnss_velocity, wheel_speed, torque): their frames not sent, "
        "and the daemon told so ([inputs] absent)",
    )


class LiveTable:
    """A sink that keeps the latest estimate, and a printer for it with the truth of the same cycle."""

    def __init__(self, t_truth: np.ndarray, mu_truth: np.ndarray, tty: bool) -> None:
        self.t_truth = t_truth
        self.mu_truth = mu_truth
        self.latest: Estimate | None = None
        self.tty = tty
        self._lines = 0

    def on_estimate(self, est: Estimate, sample: Sample) -> None:
        self.latest = est

    def close(self) -> None:
        pass

    def render(self, health: Any) -> None:
        est = self.latest
        if est is None:
            return
        k = int(np.clip(round((est.t - self.t_truth[0]) / 0.01), 0, len(self.t_truth) - 1))
        rows = [f"t = {est.t - self.t_truth[0]:6.2f} s   cycles {health.cycles}   stale 0x{health.input_faults:02x}"]
        rows.append(f"{'wheel':<6}{'mu est':>8}{'mu true':>9}{'error':>8}  {'status':<20}{'confidence':>10}")
        for i, w in enumerate(WHEELS):
            try:
                st = Status(int(est.status[i])).name
            except ValueError:
                st = str(int(est.status[i]))
            mu, tru = float(est.mu[i]), float(self.mu_truth[k, i])
            err = f"{mu - tru:+8.3f}" if np.isfinite(mu) else f"{'':>8}"
            rows.append(f"{w:<6}{mu:8.3f}{tru:9.3f}{err}  {st:<20}{float(est.confidence[i]):10.2f}")
        if self.tty and self._lines:
            sys.stdout.write(f"\x1b[{self._lines}F")  # back to the table's first line, redraw in place
        sys.stdout.write("\n".join(r + "\x1b[K" if self.tty else r for r in rows) + "\n")
        sys.stdout.flush()
        self._lines = len(rows)


MAX_BACKLOG_FRAMES = 21  # 3 cycles: the bridge waits for the daemon rather than overflow it on a slow machine


async def _publish(cycles: Any, bus: can.BusABC, speed: float, health: Any) -> int:
    """The simulator bridge, paced by simulated time at `speed` x real time (as sim_bridge.bridge.publish), but
    never more than MAX_BACKLOG_FRAMES ahead of the daemon: on a slow or busy machine the demo slows down instead
    of dropping frames, so its table and RMS show the estimator, not an overloaded demo."""
    loop = asyncio.get_running_loop()
    sent = 0
    wall0 = t_first = None
    for frames in cycles:
        if t_first is None:
            t_first, wall0 = frames[0].timestamp, loop.time()
        lag = 0.0
        while sent - health.frames_in > MAX_BACKLOG_FRAMES:
            await asyncio.sleep(0.001)
            lag += 0.001
        wall0 += lag  # keep the pace from here on rather than catch up in a burst
        await asyncio.sleep(max(0.0, wall0 + (frames[0].timestamp - t_first) / speed - loop.time()))
        for msg in frames:
            bus.send(msg)
            sent += 1
    return sent


async def _demo(args: argparse.Namespace) -> int:
    from sim_bridge.frames import iter_cycles
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.daemon import Daemon

    try:
        scenario = load_scenario(args.scenario)
    except (FileNotFoundError, KeyError) as exc:
        raise TrfcdError(f"unknown scenario {args.scenario!r}: {exc}") from None
    speed = 1.0 if args.realtime else args.speed
    if not speed > 0:
        raise TrfcdError(f"--speed: must be > 0, got {speed}")
    cfg = load_config(args.config)
    if args.without:  # the car has no such sensors, and its daemon's config says so
        absent = tuple(sorted(set(cfg.inputs.absent) | set(input_names(args.without))))
        cfg = dataclasses.replace(cfg, inputs=dataclasses.replace(cfg.inputs, absent=absent))
    config_file = args.config or (DEFAULT_CONFIG_FILE if DEFAULT_CONFIG_FILE.exists() else None)
    _out(f"simulating {scenario.name} ({scenario.duration_s:.0f} s) ...")
    t0 = time.perf_counter()
    result = await asyncio.to_thread(simulate, scenario)
    t_truth = np.asarray(result.t, dtype=float)
    mu_truth = np.asarray(result.truth["mu"], dtype=float)
    _out(f"simulated in {time.perf_counter() - t0:.1f} s; publishing at {speed:g}x real time on a virtual bus")

    channel = f"trfcd-demo-{uuid.uuid4().hex[:8]}"
    recorder = EstimateRecorder()
    table = LiveTable(t_truth, mu_truth, tty=sys.stdout.isatty())
    daemon = Daemon(
        cfg,
        interface="virtual",
        channel=channel,
        config_file=config_file,
        mqtt_url=args.mqtt,
        extra_sinks=[recorder, table],
    )
    if getattr(daemon.components.estimator, "model", True) is None:
        _out("no TDNN model shipped (trfcd/models/tdnn.npz): the NLS cross-check publishes (NLS_FALLBACK)")
    daemon_task = asyncio.create_task(daemon.run(), name="trfcd-daemon")
    await asyncio.wait({daemon_task, asyncio.create_task(daemon.ready.wait())}, return_when=asyncio.FIRST_COMPLETED)
    if daemon_task.done():
        return daemon_task.result()
    bridge_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    stop_table = asyncio.Event()

    async def refresh() -> None:
        while not stop_table.is_set():
            if not args.no_table:
                table.render(daemon.health)
            await asyncio.sleep(0.25)

    refresher = asyncio.create_task(refresh())
    try:
        sent = await _publish(iter_cycles(result, without=args.without), bridge_bus, speed, daemon.health)
        # let the daemon drain what is queued (bounded wait)
        deadline = time.monotonic() + 2.0
        while daemon.health.cycles < result.n and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
    finally:
        stop_table.set()
        await refresher
        daemon.stop()
        code = await daemon_task
        bridge_bus.shutdown()
    if not args.no_table:
        table.render(daemon.health)
    _out(f"\n{sent} frames sent, {daemon.health.cycles} cycles estimated; {daemon.health.summary()}")
    from trfcd.replay import arrays, rms_per_wheel

    # the drive's cycles (after it, the bus is silent and the daemon rightly reports STALE_INPUT)
    t, mu, status, nls = arrays([e for e in recorder.estimates if e.t <= t_truth[-1] + 1e-6])
    rms = rms_per_wheel(t, mu, status, t_truth, mu_truth)
    rms_nls = rms_per_wheel(t, nls, status, t_truth, mu_truth)  # from the same first active cycle (as evaluate)
    _out("RMS mu error from each wheel's first active cycle:")
    _out(f"  {'wheel':<6}{'published':>10}{'NLS':>10}")
    for w in WHEELS:
        a, b = rms[w], rms_nls[w]
        _out(f"  {w:<6}{'n/a' if a is None else f'{a:.4f}':>10}{'n/a' if b is None else f'{b:.4f}':>10}")
    png = Path(args.png) if args.png else Path("demo-out") / f"{scenario.name}.png"
    try:
        from trfcd.plots import plot_mu
    except ImportError as exc:  # matplotlib is the [plot] extra
        _out(f"no figure: {exc} (pip install '.[plot]')")
        return code
    idx = np.clip(np.round((t - t_truth[0]) / 0.01).astype(int), 0, len(t_truth) - 1)
    path = plot_mu(png, t, mu, status, mu_truth[idx], title=f"trfcd demo: {scenario.name}", extra={"NLS": nls})
    _out(f"figure: {os.path.abspath(path)}")
    return code


def run(args: argparse.Namespace) -> int:
    trfcd_log = logging.getLogger("trfcd")
    level = trfcd_log.level
    if not args.verbose:
        # the table is the output; the daemon's INFO lines (and the end-of-drive stale input) would scroll it away
        trfcd_log.setLevel(logging.ERROR)
    try:
        return asyncio.run(_demo(args))
    finally:
        trfcd_log.setLevel(level)  # (a caller in the same process, a test, keeps its logging)
