"""The live daemon: ``trfcd [--interface socketcan] --channel vcan0 [--bitrate N] [--config F] [--dbc F] [--mqtt URL]``.

The imperative shell around the shared Pipeline (trfcd.io.pipeline). Frames are read under asyncio through
python-can (a Notifier bound to the loop feeding a bounded reader; kernel filters for the input IDs), each frame
goes through the pipeline at once, and a cycle's TRFC frames are sent from the same call, so the latency from the
cycle-closing frame to the mu frames is one decode + one Estimator.step + four encodes (measured by
benchmarks/daemon_latency.py). Sending never blocks (timeout 0, bounded retries, counted drops).

Liveness uses the wall clock only: a timer task closes cycles no frame closed (a silent bus still gets
STALE_INPUT frames), sends TRFC_Status when no cycle did for 100 ms (a bus silent since start-up), sends
``WATCHDOG=1`` while the frame consumer is alive, and ``STATUS=`` a few times a minute. A failing bus is reopened
with backoff (BusLink). SIGTERM/SIGINT: close the open cycle and send its frames, send TRFC_Status with
daemon_state STOPPING, publish MQTT offline, ``STOPPING=1``, close the bus, exit 0 (well within 1 s).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import gc
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import can

from trfcd.argtypes import positive_int
from trfcd.config import DEFAULT_CONFIG_FILE, Config, load_config
from trfcd.estimation.types import input_names
from trfcd.io.bus import BusLink, BusSender, default_interface, open_bus
from trfcd.io.health import DaemonState, Health
from trfcd.io.outputs import CanOutput, MqttSink
from trfcd.io.pipeline import Components, Pipeline, build_components

log = logging.getLogger("trfcd.daemon")

STATUS_EVERY_S = 15.0  # STATUS= and the INFO summary line
# between two frames, bus time may run ahead by FORWARD_RATE times the wall time plus FORWARD_MARGIN_S before it is a
# clock jump (see _consume): a log played onto the bus faster than real time is not one
FORWARD_RATE = 10.0
FORWARD_MARGIN_S = 0.5
SILENT_TIMEOUT_S = 0.05  # wall time without any frame before the timer closes cycles on bus-time estimates
TIMER_PERIOD_S = 0.01
STATUS_FALLBACK_S = 0.25  # send TRFC_Status from the timer when no cycle sent one for this long
LATE_US = 10_000.0  # a cycle whose frames went out more than one cycle after its closing frame is late
SWITCH_INTERVAL_S = 0.0005  # GIL switch interval while running (see Daemon.run)
# The NLS checker of a cycle runs this long after the cycle's frames are out (Daemon._consume): the loop idles
# meanwhile, so the cycle's other outputs (the MQTT task) and the process's other threads (python-can's Notifier,
# an in-process receiver) take their turn before its 0.1-0.7 ms of work. The next cycle's step runs it first if a
# cycle closes earlier (a burst), with the same results.
CHECKER_DELAY_S = 0.0005


def _quiet_notifier_thread_errors() -> None:
    """python-can's Notifier thread re-raises a bus error after reporting it to the listener (the daemon then
    reconnects); log that as one line instead of a thread traceback on stderr/the journal."""
    previous = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        name = args.thread.name if args.thread is not None else ""
        if name.startswith("Notifier for bus") and isinstance(args.exc_value, can.CanError | OSError):
            log.debug("notifier thread ended: %s", args.exc_value)
            return
        previous(args)

    if getattr(threading.excepthook, "__name__", "") != "hook":
        threading.excepthook = hook


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--interface",
        default=None,
        help="python-can interface (socketcan, virtual, slcan, ...); default: [bus] interface, then python-can's "
        "own config, then socketcan",
    )
    parser.add_argument("--channel", default=None, help="python-can channel (vcan0, can0, ...)")
    parser.add_argument("--bitrate", type=positive_int, default=None, help="bit/s (only for interfaces that set it)")
    parser.add_argument("--config", default=None, help="daemon config TOML (default configs/trfcd.toml)")
    parser.add_argument("--dbc", default=None, help="DBC of the input frames (default [inputs].dbc or dbc/trfcd.dbc)")
    parser.add_argument("--mqtt", default=None, help="mqtt://[user@]host[:port][/prefix] (secrets from the config)")


class Daemon:
    """One live run: bus + pipeline + timers. `run()` returns the exit code when stopped."""

    def __init__(
        self,
        cfg: Config,
        *,
        interface: str = "",
        channel: str = "",
        bitrate: int = 0,
        config_file: str | Path | None = None,
        dbc: str | Path | None = None,
        mqtt_url: str | None = None,
        components: Components | None = None,
        bus_kwargs: dict[str, Any] | None = None,
        bus_factory: Callable[[], can.BusABC] | None = None,
        extra_sinks: Iterable[Any] = (),
        notifier: Any = None,
        silent_timeout_s: float = SILENT_TIMEOUT_S,
        record_latency: bool = False,
    ) -> None:
        self.cfg = cfg
        self.interface = interface or cfg.bus.interface
        self.channel = channel or cfg.bus.channel
        self.bitrate = bitrate or cfg.bus.bitrate
        self.config_file = config_file
        self.health = Health()
        self.components = components or build_components(cfg, config_file=config_file, dbc=dbc)
        self.health.model_id = self.components.model_id
        kwargs = dict(bus_kwargs or {})
        if self.interface == "virtual":
            kwargs.setdefault("preserve_timestamps", True)  # output frames carry the cycle's bus time
        filters = self.components.decoder.can_filters()
        self._bus_factory = bus_factory or (
            lambda: open_bus(self.interface, self.channel, self.bitrate, can_filters=filters, **kwargs)
        )
        self.mqtt_url = mqtt_url
        self.extra_sinks = list(extra_sinks)
        self.notifier = notifier
        self.silent_timeout_s = silent_timeout_s
        self.latencies_us: collections.deque[float] | None = (
            collections.deque(maxlen=200_000) if record_latency else None
        )
        self._stop = asyncio.Event()
        self._checker_due = False  # a run of the pipeline's checker is scheduled (see CHECKER_DELAY_S)
        self.link: BusLink | None = None
        self.pipeline: Pipeline | None = None
        self.can_out: CanOutput | None = None
        self.sender: BusSender | None = None
        self.mqtt: Any = None
        self._last_frame_wall = -math.inf
        self._last_status_wall = -math.inf
        self._consumer_task: asyncio.Task[None] | None = None
        self.ready = asyncio.Event()

    def _loop_exception(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        """A bus read by the loop itself (SocketCAN: add_reader) raises in a loop callback when it fails."""
        exc = context.get("exception")
        from_reader = "_on_message_available" in repr(context.get("handle"))
        if (isinstance(exc, can.CanError) or (from_reader and isinstance(exc, OSError))) and self.link is not None:
            if not self.link.down:
                self.link.fail(exc)
            return
        loop.default_exception_handler(context)

    def stop(self) -> None:
        """Ask the daemon to stop (signal handlers, tests)."""
        self._stop.set()

    # ------------------------------------------------------------------ set-up

    def _build(self, loop: asyncio.AbstractEventLoop) -> None:
        cfg, health = self.cfg, self.health
        self.link = BusLink(
            self._bus_factory,
            health,
            reconnect_initial_s=cfg.bus.reconnect_initial_s,
            reconnect_max_s=cfg.bus.reconnect_max_s,
        )
        self.sender = BusSender(None, health, retries=cfg.bus.tx_retries, rate_limit_s=cfg.logging.rate_limit_s)
        self.sender.on_bus_error = self.link.fail
        self.link.on_change = self._on_bus_change
        sinks: list[Any] = []
        if cfg.outputs.enabled:
            self.can_out = CanOutput(
                self.components.encoder,
                self._transmit,
                health,
                rate_hz=cfg.outputs.rate_hz,
                model_id=self.components.model_id,
            )
            sinks.append(self.can_out)
        if self.mqtt is not None:
            sinks.append(MqttSink(self.mqtt, health))
        sinks.extend(self.extra_sinks)
        self.pipeline = Pipeline(self.components.assembler(health), self.components.estimator, sinks, health)
        health.sensor_checks = getattr(self.components.estimator, "sensor_report", None)

    def _transmit(self, frames: list[can.Message]) -> None:
        assert self.sender is not None
        self.sender.send(frames)
        if frames and frames[-1].arbitration_id == self.components.encoder.status_message.frame_id:
            self._last_status_wall = time.monotonic()

    def _on_bus_change(self, bus: can.BusABC | None) -> None:
        assert self.sender is not None
        self.sender.bus = bus
        self.health.bus_down = bus is None
        if self.health.state is not DaemonState.STOPPING:  # a bus lost while stopping leaves the state STOPPING
            self.health.state = DaemonState.DEGRADED if bus is None else DaemonState.RUNNING
        if bus is not None and self.link is not None and self.link.reader is not None:
            self.link.reader.event.set()

    def _start_mqtt(self) -> None:
        from trfcd.io.mqtt import MqttPublisher, MqttSettings

        settings = MqttSettings.resolve(self.cfg.mqtt, self.mqtt_url, config_file=self.config_file)
        if settings is not None:
            self.mqtt = MqttPublisher(settings)
            self.health.mqtt_counters = self.mqtt.counters
            self.mqtt.start()
            log.info("MQTT publishing to %s", settings.broker)

    # ------------------------------------------------------------------ run

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        _quiet_notifier_thread_errors()
        loop.set_exception_handler(self._loop_exception)
        if self.notifier is None:
            from trfcd.io.sdnotify import SdNotifier

            self.notifier = SdNotifier.from_env(unset=True)
        if self.mqtt_url or self.cfg.mqtt.url:
            self._start_mqtt()
        self._build(loop)
        assert self.link is not None and self.pipeline is not None
        try:
            self.link.open(loop)  # InterfaceError (exit 1, one line) if the bus cannot be opened
        except BaseException:
            if self.mqtt is not None:
                await self.mqtt.stop()
            raise
        self.health.state = DaemonState.RUNNING
        # Latency: a full (generation 2) collection walks every object of the imported stack (numpy, scipy,
        # cantools, python-can): measured 185 ms on this machine, i.e. 18 lost cycles. Everything alive now lives
        # as long as the daemon, so move it out of the collector's sight; cycles then only pay for young objects.
        gc.collect()
        gc.freeze()
        # Buses without a file descriptor (virtual, slcan, remote, ...) are read by python-can's Notifier thread;
        # a frame it received waits for the GIL up to the switch interval (5 ms by default) while the loop
        # computes. 0.5 ms took the p99 latency of the daemon's own path from 2.3 to 0.9 ms
        # (benchmarks/daemon_latency.py). SocketCAN is read in the loop itself (add_reader) and does not care.
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, SWITCH_INTERVAL_S))
        log.info(
            "trfcd running on %s:%s (%d input frames, model id %d)",
            self.interface or default_interface() or "(python-can default)",
            self.channel or "(python-can default)",
            len(self.components.decoder.frames),
            self.components.model_id,
        )
        est = self.components.estimator
        if getattr(est, "mounting", None) is not None:  # an Estimator whose data sheet's unit is off the CG
            mnt = est.vehicle.mounting
            log.info(
                "[mounting]: IMU at %s m, velocity at %s m from the CG, the unit turned %s deg (roll, pitch, yaw); "
                "its signals are turned to the body's axes and moved to the CG",
                list(mnt.imu_position_m),
                list(mnt.velocity_position_m),
                list(mnt.imu_rotation_deg),
            )
        absent = int(getattr(self.components.decoder, "absent", 0))
        if absent:
            log.info(
                "[inputs] absent: %s; the estimator does without them (not counted as stale)",
                ", ".join(input_names(absent)),
            )
        if not getattr(getattr(est, "observer", None), "use_suspension", True):
            log.info(
                '[estimator] wheel_loads = "quasi_static": the loads come from the accelerometer, not the suspension'
            )
        self.notifier.ready(status="running: waiting for frames")
        self.ready.set()
        installed = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self.stop)
                installed.append(sig)
        consumer = loop.create_task(self._consume(), name="trfcd-consume")
        self._consumer_task = consumer
        timer = loop.create_task(self._timer(), name="trfcd-timer")
        try:
            stop_wait = loop.create_task(self._stop.wait())
            done, _ = await asyncio.wait({consumer, timer, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
            for task in (consumer, timer):
                if task in done and task.exception() is not None:
                    log.error("internal task failed: %r", task.exception())
        finally:
            for task in (consumer, timer):
                task.cancel()
            for task in (consumer, timer):
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            await self._shutdown()
            for sig in installed:
                loop.remove_signal_handler(sig)
            sys.setswitchinterval(switch_interval)
            loop.set_exception_handler(None)
        return 0

    async def _consume(self) -> None:
        """Drain the reader: every frame through the pipeline, at once."""
        assert self.link is not None and self.pipeline is not None
        pipeline, health = self.pipeline, self.health
        latencies = self.latencies_us
        last_t_in: float | None = None  # reception time (perf_counter) of the last frame
        while True:
            reader = self.link.reader
            assert reader is not None
            await reader.event.wait()
            reader.event.clear()
            queue = reader.queue
            n = 0
            while queue:
                msg, t_in = queue.popleft()
                self._last_frame_wall = time.monotonic()
                # a frame stamped much further ahead of the last one than the wall clock moved between their
                # receptions is a clock jump (re-based, counted), not a silence to fill with cycles: the timer fills
                # those
                max_forward_s = None if last_t_in is None else FORWARD_RATE * (t_in - last_t_in) + FORWARD_MARGIN_S
                last_t_in = t_in
                if pipeline.feed(msg, max_forward_s):
                    lat_us = (time.perf_counter() - t_in) * 1e6
                    health.last_cycle_us = lat_us
                    if lat_us > LATE_US:
                        health.late_cycles += 1
                        health.dropped_cycles += 1
                    if latencies is not None:
                        latencies.append(lat_us)
                    if not self._checker_due:  # the NLS fit for the next cycle, now that this one's frames are out
                        self._checker_due = True
                        asyncio.get_running_loop().call_later(CHECKER_DELAY_S, self._run_checker)
                n += 1
                if n % 256 == 0:
                    await asyncio.sleep(0)  # a burst must not starve the timer / watchdog

    def _run_checker(self) -> None:
        self._checker_due = False
        if self.pipeline is not None:
            self.pipeline.run_checker()

    async def _timer(self) -> None:
        """Wall-clock liveness: silent-bus cycles, status without traffic, watchdog, STATUS= lines."""
        assert self.pipeline is not None and self.link is not None
        notifier = self.notifier
        wd_interval = getattr(notifier, "watchdog_interval_s", None)
        next_wd = time.monotonic()
        next_status = time.monotonic() + 2.0
        while True:
            await asyncio.sleep(TIMER_PERIOD_S)
            now = time.monotonic()
            silent = now - self._last_frame_wall
            last_ts = self.pipeline.assembler.last_ts
            reader = self.link.reader
            waiting = reader is not None and bool(reader.queue)  # frames received, not yet consumed: not silent
            if last_ts is not None and silent >= self.silent_timeout_s and not waiting:
                self.pipeline.tick(last_ts + silent)
            if self.mqtt is not None and self.mqtt.health_due():  # at health_rate_hz, on a silent bus too
                self.mqtt.submit_health(self.health.as_dict())
            if self.can_out is not None and now - self._last_status_wall >= STATUS_FALLBACK_S:
                # no cycle sent a status frame (due every 100 ms): a bus silent since start-up, or the bus is down
                state = DaemonState.DEGRADED if self.link.down or last_ts is None else self.health.state
                if last_ts is None:
                    self.health.input_faults = 0x7F
                self._transmit([self.can_out.status_frame(time.time(), state=state)])
                # while no cycle sends one, the next goes out at the DBC's period, not after the fallback's wait
                self._last_status_wall = now - STATUS_FALLBACK_S + self.components.encoder.status_period_s
            if wd_interval is not None and now >= next_wd:
                # from the loop itself: a blocked loop or a dead consumer stops it; a silent bus does not
                if self._consumer_task is not None and not self._consumer_task.done():
                    notifier.watchdog()
                next_wd = now + wd_interval
            if now >= next_status:
                summary = self.health.summary()
                notifier.status(summary)
                log.info("%s", summary)
                if self.mqtt is not None:
                    self.mqtt.submit_health(self.health.as_dict(), force=True)
                next_status = now + STATUS_EVERY_S

    async def _shutdown(self) -> None:
        """Last frames, STOPPING status, MQTT offline, STOPPING=1, bus closed."""
        health = self.health
        health.state = DaemonState.STOPPING
        with contextlib.suppress(Exception):
            self.notifier.stopping(status=health.summary())
        if self.pipeline is not None:
            try:
                if self.link is not None and self.link.reader is not None:
                    queue = self.link.reader.queue
                    while queue:
                        self.pipeline.feed(queue.popleft()[0])
                self.pipeline.flush()
                if self.can_out is not None and self.sender is not None:
                    self.sender.send([self.can_out.status_frame(time.time(), state=DaemonState.STOPPING)])
            except Exception as exc:
                log.warning("sending the last frames failed: %s", exc)
            self.pipeline.close()
        if self.mqtt is not None:
            with contextlib.suppress(Exception):
                self.mqtt.submit_health(health.as_dict(), force=True)
                await self.mqtt.stop(timeout_s=0.5)
        if self.link is not None:
            await self.link.close()
        log.info("stopped: %s", health.summary())


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    config_file = args.config or (DEFAULT_CONFIG_FILE if DEFAULT_CONFIG_FILE.exists() else None)
    if args.verbose == 0:
        logging.getLogger().setLevel(cfg.logging.level)
    daemon = Daemon(
        cfg,
        interface=args.interface or "",
        channel=args.channel or "",
        bitrate=args.bitrate or 0,
        config_file=config_file,
        dbc=args.dbc,
        mqtt_url=args.mqtt,
    )
    return asyncio.run(daemon.run())
