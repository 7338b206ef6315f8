"""The daemon's health counters, shared by the TRFC_Status frame, MQTT `<prefix>/health`, STATUS= and the logs.

Every fault is counted by cause and logged once, then at most once per ``rate_limit_s`` with the count since.
"""

from __future__ import annotations

import enum
import logging
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("trfcd.health")


class DaemonState(enum.IntEnum):
    """TRFC_Status.daemon_state (the DBC's TRFC_DaemonStateTable)."""

    STARTING = 0
    RUNNING = 1
    DEGRADED = 2
    STOPPING = 3


class RateLimitedLog:
    """Logs a fault's first occurrence at WARNING (or `level`), then once per `interval_s` (wall clock) with the
    count since."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._since: Counter[str] = Counter()

    def __call__(self, cause: str, message: str, *args: Any, level: int = logging.WARNING) -> None:
        now = time.monotonic()
        last = self._last.get(cause)
        if last is None:
            self._last[cause] = now
            self.logger.log(
                level, "%s: " + message + " (logged once, then every %.0f s)", cause, *args, self.interval_s
            )
        elif now - last >= self.interval_s:
            n = self._since.pop(cause, 0) + 1
            self._last[cause] = now
            self.logger.log(level, "%s: " + message + " (%d since last report)", cause, *args, n)
        else:
            self._since[cause] += 1


# the Health fields the cycle assembler (trfcd.io.cycles) writes; the others belong to the estimator and the sinks
ASSEMBLER_COUNTS = (
    "cycles",
    "timer_cycles",
    "stale_cycles",
    "stale_inputs",
    "bad_frames",
    "time_jumps",
    "frames_in",
    "input_faults",
)


@dataclass
class Health:
    """Counters since start. bad_frames: by cause (unknown_id, dlc, decode, nan, range, counter, duplicate,
    error_frame, remote_frame, fd_frame, rx_overflow); time_jumps: by direction (backward, forward)."""

    cycles: int = 0
    timer_cycles: int = 0  # cycles closed by the wall-clock timer on a silent bus (live only)
    stale_cycles: int = 0  # cycles with at least one required input stale
    stale_inputs: int = 0  # transitions of an input message into stale
    bad_frames: Counter[str] = field(default_factory=Counter)
    time_jumps: Counter[str] = field(default_factory=Counter)
    frames_in: int = 0
    frames_out: int = 0
    tx_queue_full: int = 0  # send attempts refused by a full transmit queue (retried)
    queue_drops: int = 0  # frames given up after the bounded retries, plus rx overflow drops
    reconnects: int = 0
    bus_errors: int = 0
    dropped_cycles: int = 0  # cycles not processed within one cycle period (late) or whose estimate failed
    late_cycles: int = 0  # of which late: frame in -> frames out took longer than the 10 ms cycle
    tx_bus_down: int = 0  # frames not sent because the bus was down (reconnecting)
    input_faults: int = 0  # current Input mask of stale inputs
    last_cycle_us: float = 0.0  # processing time of the last cycle, frame in to frames out
    state: DaemonState = DaemonState.STARTING
    model_id: int = 0
    bus_down: bool = False  # the CAN bus failed and is being reopened
    # the MQTT publisher's counters (MqttPublisher.counters: mqtt_connected, ...) when MQTT is on, read when the
    # health is reported: shown here, since its own health topic cannot reach a broker that is down
    mqtt_counters: Callable[[], Mapping[str, Any]] | None = None
    # the estimator's straight-running checks of the sensors' zeros (StraightRunning.report), read when reported
    sensor_checks: Callable[[], Mapping[str, Any]] | None = None
    started_monotonic: float = field(default_factory=time.monotonic)

    def count_bad(self, cause: str) -> None:
        self.bad_frames[cause] += 1

    def take_assembler_counts(self, other: Health) -> None:
        """Copy the counters the cycle assembler keeps (frames in, bad frames, cycles, stale inputs, time jumps)
        from `other`: a replay whose frames were read and assembled in another process (trfcd.replay)."""
        for name in ASSEMBLER_COUNTS:
            value = getattr(other, name)
            setattr(self, name, value.copy() if isinstance(value, Counter) else value)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready snapshot (MQTT health topic)."""
        return {
            "state": self.state.name.lower(),
            "uptime_s": round(time.monotonic() - self.started_monotonic, 3),
            "cycles": self.cycles,
            "timer_cycles": self.timer_cycles,
            "stale_cycles": self.stale_cycles,
            "stale_inputs": self.stale_inputs,
            "input_faults": self.input_faults,
            "bad_frames": sum(self.bad_frames.values()),
            "bad_frames_by_cause": dict(self.bad_frames),
            "time_jumps": dict(self.time_jumps),
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "tx_queue_full": self.tx_queue_full,
            "queue_drops": self.queue_drops,
            "reconnects": self.reconnects,
            "bus_errors": self.bus_errors,
            "dropped_cycles": self.dropped_cycles,
            "late_cycles": self.late_cycles,
            "tx_bus_down": self.tx_bus_down,
            "bus_down": self.bus_down,
            "last_cycle_us": round(self.last_cycle_us, 1),
            **(self.mqtt_counters() if self.mqtt_counters is not None else {}),
            **({"sensor_checks": dict(self.sensor_checks())} if self.sensor_checks is not None else {}),
        }

    def summary(self) -> str:
        """One line for STATUS= and the periodic log."""
        line = (
            f"{self.state.name.lower()}: {self.cycles} cycles, stale mask 0x{self.input_faults:02x}, "
            f"{sum(self.bad_frames.values())} bad frames, {self.queue_drops} queue drops, "
            f"{self.bus_errors} bus errors, {self.reconnects} reconnects, {self.dropped_cycles} dropped cycles"
        )
        if self.bus_down:
            line += ", CAN bus down"
        if self.mqtt_counters is not None:
            m = self.mqtt_counters()
            line += (
                f", MQTT {'connected' if m.get('mqtt_connected') else 'not connected'}"
                f" ({m.get('mqtt_connect_failures', 0)} failed connects, {m.get('mqtt_queue_drops', 0)} dropped)"
            )
        return line
