"""Estimate sinks: TRFC_* CAN frames, the DESIGN.md CSV, and candump logs of the output frames.

A sink has ``on_estimate(est, sample)`` (called once per cycle, synchronously, must not block) and ``close()``.
"""

from __future__ import annotations

import csv
import logging
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any, Protocol

import can

from trfcd.errors import TrfcdError
from trfcd.estimation.types import CYCLE_S, DEGRADING_INPUTS, WHEELS, Estimate, Sample, Status
from trfcd.io.codec import OutputEncoder
from trfcd.io.health import DaemonState, Health

log = logging.getLogger("trfcd.outputs")

CSV_COLUMNS: tuple[str, ...] = (
    "t",
    *tuple(f"{field}_{w}" for w in WHEELS for field in ("mu", "status", "mu_nls", "confidence")),
)


class Sink(Protocol):
    def on_estimate(self, est: Estimate, sample: Sample) -> None: ...

    def close(self) -> None: ...


def status_name(value: int) -> str:
    """The Status name of a value, or the number for a value outside the table."""
    try:
        return Status(int(value)).name
    except ValueError:
        return str(int(value))


_STATUS_NAMES = {int(s): s.name for s in Status}


class CanOutput:
    """Encodes each estimate into TRFC_FL..TRFC_RR (every cycle, i.e. their 10 ms GenMsgCycleTime, or `rate_hz`)
    and TRFC_Status every 100 ms of bus time, and hands them to `transmit` (a BusSender, a log writer...).

    Frames are timestamped with the cycle's bus time; `transmit` may restamp them (a live bus does).
    """

    def __init__(
        self,
        encoder: OutputEncoder,
        transmit: Callable[[list[can.Message]], Any],
        health: Health,
        *,
        rate_hz: float = 0.0,
        model_id: int = 0,
    ) -> None:
        self.encoder = encoder
        self.transmit = transmit
        self.health = health
        self.model_id = model_id
        period = 1.0 / rate_hz if rate_hz > 0 else encoder.wheel_period_s
        self._wheel_every = max(1, round(period / CYCLE_S))
        self._status_every = max(1, round(encoder.status_period_s / CYCLE_S))
        self._n = 0

    def status_frame(self, timestamp: float = 0.0, state: int | None = None) -> can.Message:
        """TRFC_Status from the health counters; RUNNING reads DEGRADED while a required input, the suspension or
        the GNSS/INS velocity is stale (DEGRADING_INPUTS)."""
        h = self.health
        st = int(h.state if state is None else state)
        if st == DaemonState.RUNNING and h.input_faults & DEGRADING_INPUTS:
            st = int(DaemonState.DEGRADED)
        return self.encoder.encode_status(
            cycle_time_ms=h.last_cycle_us / 1000.0,
            input_faults=h.input_faults,
            dropped_cycles=h.dropped_cycles,
            model_id=self.model_id,
            daemon_state=st,
            timestamp=timestamp,
        )

    def frames_for(self, est: Estimate) -> list[can.Message]:
        """The frames this cycle sends (advances the cycle count and the rolling counters)."""
        n = self._n
        self._n += 1
        frames: list[can.Message] = []
        if n % self._wheel_every == 0:
            frames = self.encoder.encode_wheels(est, timestamp=float(est.t))
        if n % self._status_every == 0:
            frames.append(self.status_frame(float(est.t)))
        return frames

    def on_estimate(self, est: Estimate, sample: Sample) -> None:
        frames = self.frames_for(est)
        if frames:
            self.transmit(frames)

    def close(self) -> None:
        pass


def _fmt(x: float, digits: int = 4) -> str:
    x = float(x)
    return f"{x:.{digits}f}" if math.isfinite(x) else "nan"


class CsvWriter:
    """One row per cycle: t, then per wheel mu_w, status_w (its name), mu_nls_w, confidence_w (DESIGN.md)."""

    def __init__(self, path: str | Path | IO[str]) -> None:
        if isinstance(path, str | Path):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            self._fh: IO[str] = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
            self._own = True
        else:
            self._fh, self._own = path, False
        self._w = csv.writer(self._fh)
        self._w.writerow(CSV_COLUMNS)
        self._eol = self._w.dialect.lineterminator
        self.rows = 0

    def on_estimate(self, est: Estimate, sample: Sample) -> None:
        # the same text csv.writer wrote from _fmt / status_name, built from python floats in one join: ~3x
        # cheaper per row (no numpy scalar per field, no Status() per wheel); no field needs csv quoting
        isfinite = math.isfinite
        names = _STATUS_NAMES
        row: list[str] = [f"{float(est.t):.6f}"]
        for mu, st, mn, cf in zip(
            est.mu.tolist(), est.status.tolist(), est.mu_nls.tolist(), est.confidence.tolist(), strict=True
        ):
            row.append(f"{mu:.4f}" if isfinite(mu) else "nan")
            row.append(names.get(st) or status_name(st))
            row.append(f"{mn:.4f}" if isfinite(mn) else "nan")
            row.append(f"{cf:.3f}" if isfinite(cf) else "nan")
        self._fh.write(",".join(row) + self._eol)
        self.rows += 1

    def close(self) -> None:
        if self._own:
            self._fh.close()
        else:
            self._fh.flush()


class CandumpWriter:
    """Writes frames to a candump -L log (``.log``, ``.log.gz``...) with python-can's writers (can.Logger)."""

    def __init__(self, path: str | Path, channel: str = "vcan0") -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.channel = channel
        self._writer = can.Logger(str(path))
        self.frames = 0

    def __call__(self, frames: Iterable[can.Message]) -> None:
        for msg in frames:
            if msg.channel is None:
                msg.channel = self.channel
            self._writer.on_message_received(msg)
            self.frames += 1

    def close(self) -> None:
        self._writer.stop()


class EstimateRecorder:
    """Keeps every estimate in memory (replay plots, demo summary, tests)."""

    def __init__(self) -> None:
        self.estimates: list[Estimate] = []

    def on_estimate(self, est: Estimate, sample: Sample) -> None:
        self.estimates.append(est)

    def close(self) -> None:
        pass


class MqttSink:
    """Adapter for trfcd.io.mqtt.MqttPublisher: submit() never blocks and never touches estimation or CAN."""

    def __init__(self, publisher: Any, health: Health) -> None:
        self.publisher = publisher
        self.health = health

    def on_estimate(self, est: Estimate, sample: Sample) -> None:
        self.publisher.submit(est)
        if self.publisher.health_due():  # (the dict is built only when it goes out, at health_rate_hz)
            self.publisher.submit_health(self.health.as_dict())

    def close(self) -> None:
        pass


PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def check_output_paths(
    inputs: dict[str, str | Path | None],
    outputs: dict[str, str | Path | None],
    *,
    logs: tuple[str, ...] = (),
    plots: tuple[str, ...] = (),
    folders: tuple[str, ...] = (),
) -> None:
    """Before a command's work: each output (flag -> path) is a writable file that is neither one of its inputs
    (what -> path) nor another output, of a kind it can be written as (`logs`: a format python-can writes; `plots`:
    PLOT_SUFFIXES; `folders`: a directory, created). TrfcdError with one line otherwise: a command must never
    write over what it reads, nor fail on its output after all its work. Creates the outputs' folders."""
    from can.io.logger import MESSAGE_WRITERS

    seen: dict[Path, str] = {}
    for flag, value in outputs.items():
        if not value:
            continue
        path = Path(value)
        if flag in folders:
            if path.exists() and not path.is_dir():
                raise TrfcdError(f"{flag} {path}: exists and is not a directory")
            folder = path
        else:
            if path.is_dir():
                raise TrfcdError(f"{flag} {path}: is a directory")
            for what, other in inputs.items():
                if other and Path(other).exists() and path.exists() and path.samefile(other):
                    raise TrfcdError(f"{flag} {path}: is {what}, which this command reads; name another file")
            suffixes = [x.lower() for x in path.suffixes]
            if suffixes and suffixes[-1] == ".gz":
                suffixes = suffixes[:-1]
            if flag in logs and (not suffixes or suffixes[-1] not in MESSAGE_WRITERS):
                known = ", ".join(sorted(MESSAGE_WRITERS))
                raise TrfcdError(f"{flag} {path}: not a log format python-can writes ({known})")
            if flag in plots and path.suffix.lower() not in PLOT_SUFFIXES:
                raise TrfcdError(f"{flag} {path}: the plot is written as {', '.join(PLOT_SUFFIXES)}")
            folder = path.absolute().parent
        key = path.absolute()
        if key in seen:
            raise TrfcdError(f"{flag} {path}: also given to {seen[key]}")
        seen[key] = flag
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise TrfcdError(f"{flag} {path}: cannot create {folder}: {exc.strerror or exc}") from None
        if not os.access(folder, os.W_OK):
            raise TrfcdError(f"{flag} {path}: {folder} is not writable")
