"""``trfcd replay LOG [--out est.csv] [--log-out out.log] [--plot fig.png] [--truth truth.csv]``
and ``trfcd replay LOG --realtime --interface X --channel Y``.

Offline, as fast as the machine allows, through the same Pipeline as the live daemon (so the same frames give
exactly the same estimates). candump ``-L`` logs (``.log``, ``.log.gz``) are read line by line: a broken line is
skipped and counted, the first few are reported with their line numbers, and every cycle is kept. Other formats
go through python-can's LogReader. ``--realtime`` plays the log onto a bus paced by its timestamps
(python-can's MessageSync, in a worker thread so the event loop never blocks).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import gzip
import io
import logging
import multiprocessing
import os
import re
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import IO, Any

import can
import numpy as np

from trfcd.argtypes import positive_int
from trfcd.config import DEFAULT_CONFIG_FILE, load_config
from trfcd.errors import TrfcdError
from trfcd.estimation.types import WHEELS, Estimate, Sample, Status
from trfcd.io.codec import sample_from_values, values_from_sample
from trfcd.io.cycles import CycleAssembler
from trfcd.io.health import Health
from trfcd.io.outputs import CandumpWriter, CanOutput, CsvWriter, EstimateRecorder, check_output_paths
from trfcd.io.pipeline import Components, Pipeline, build_components

log = logging.getLogger("trfcd.replay")

MAX_REPORTED_LINES = 5
_CANDUMP_LINE = re.compile(
    r"^\(\d+(?:\.\d+)?\)\s+\S+\s+(?:[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#"
    # the CAN FD flags digit as python-can's reader parses it (int(), decimal: candump writes 0-7, BRS | ESI)
    r"(?:(?:[0-9A-Fa-f]{2}){0,8}|[Rr]\d?|#[0-9](?:[0-9A-Fa-f]{2}){0,64})(?:\s+[RrTt])?$"
)


def _out(text: str = "") -> None:
    """CLI output (this module is a command)."""
    sys.stdout.write(text + "\n")


@dataclass
class LogStats:
    lines: int = 0
    frames: int = 0
    broken: int = 0
    broken_examples: list[tuple[int, str]] = field(default_factory=list)
    aborted: str = ""


class _ValidCandumpLines(io.TextIOBase):
    """A text stream that yields only well-formed candump -L lines, counting the others (python-can's
    CanutilsLogReader stops at the first line it cannot parse; this keeps the rest of the log)."""

    def __init__(self, fh: IO[str], stats: LogStats) -> None:
        self._fh = fh
        self._stats = stats

    def __iter__(self) -> Iterator[str]:  # type: ignore[override]
        stats = self._stats
        match = _CANDUMP_LINE.match
        for lineno, line in enumerate(self._fh, 1):
            stats.lines = lineno
            text = line.strip()
            if not text:
                continue
            if match(text):
                yield text
                continue
            stats.broken += 1
            if len(stats.broken_examples) < MAX_REPORTED_LINES:
                stats.broken_examples.append((lineno, text[:80]))
                log.warning("line %d: not a candump -L frame, skipped: %r", lineno, text[:80])

    def close(self) -> None:
        self._fh.close()
        super().close()


def _check_log(path: Path) -> None:
    """TrfcdError with one line unless `path` is a file to read."""
    if not path.is_file():
        raise TrfcdError(f"{path}: {'is a directory, not a log file' if path.is_dir() else 'log file not found'}")


def _is_candump(path: Path) -> bool:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    return not suffixes or suffixes[-1] in (".log", ".txt", ".candump")


def iter_log(path: str | Path, stats: LogStats | None = None) -> Iterator[can.Message]:
    """Frames of a log file, in file order. candump logs skip broken lines; other formats use can.LogReader."""
    path = Path(path)
    stats = stats if stats is not None else LogStats()
    _check_log(path)
    if _is_candump(path):
        opener = gzip.open if path.suffix.lower() == ".gz" else open
        fh = opener(path, "rt", encoding="ascii", errors="replace")
        reader = can.CanutilsLogReader(_ValidCandumpLines(fh, stats))
        try:
            for msg in reader:
                stats.frames += 1
                yield msg
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            stats.aborted = f"{path}: read error after {stats.frames} frames: {exc}"
            log.warning("%s", stats.aborted)
        finally:
            reader.stop()
        return
    try:
        reader = can.LogReader(str(path))
    except Exception as exc:  # ValueError, OSError, and each reader's own (BLFParseError, struct.error, ...)
        raise TrfcdError(
            f"{path}: cannot read log: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from None
    try:
        for msg in reader:
            stats.frames += 1
            yield msg
    except Exception as exc:  # python-can readers stop at the first broken record
        stats.aborted = f"{path}: unreadable after {stats.frames} frames: {exc}"
        log.warning("%s", stats.aborted)
    finally:
        reader.stop()


@dataclass
class ReplayResult:
    stats: LogStats
    health: Health
    estimates: list[Estimate]
    wall_s: float
    bus_s: float

    @property
    def x_realtime(self) -> float:
        return self.bus_s / self.wall_s if self.wall_s > 0 else float("inf")


READ_BATCH_CYCLES = 128  # cycles per message from the reader process


def reader_process_default() -> bool:
    """Whether `replay` reads the log in a second process by default: with two or more CPUs to run on, and where
    processes can be forked (Linux)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return cpus >= 2 and "fork" in multiprocessing.get_all_start_methods()


def replay(
    path: str | Path,
    components: Components,
    *,
    out_csv: str | Path | None = None,
    log_out: str | Path | None = None,
    keep: bool = True,
    progress: bool = False,
    reader_process: bool | None = None,
) -> ReplayResult:
    """Run the pipeline over a log; returns the estimates (if `keep`) and the counts (`progress`: a tqdm bar).

    reader_process: read, decode and assemble the log's frames into cycles in a second process while this one
    runs the estimator and the sinks (None: `reader_process_default()`). The two stages are a pipeline: each cycle's
    Sample crosses as 27 float64 values, exactly, so the estimates are those of one process (a test), and the
    replay runs at the pace of the estimator alone (trfcd bench's replay figure; the reading is about a quarter of
    the work, benchmarks/profile_hotspots.py replay). The counters of both stages end in the result's health."""
    path = Path(path)
    _check_log(path)
    if reader_process is None:
        reader_process = reader_process_default()
    health = Health()
    sinks: list[Any] = []
    recorder = EstimateRecorder()
    if keep:
        sinks.append(recorder)
    csv_sink = CsvWriter(out_csv) if out_csv else None
    if csv_sink is not None:
        sinks.append(csv_sink)
    writer = CandumpWriter(log_out) if log_out else None
    if writer is not None:
        sinks.append(CanOutput(components.encoder, writer, health, model_id=components.model_id))
    pipeline = Pipeline(components.assembler(health), components.estimator, sinks, health)
    stats = LogStats()
    t0 = time.perf_counter()
    # the reader is forked before this process starts any thread of its own (tqdm's monitor)
    reader = _start_reader(path, pipeline.assembler) if reader_process else None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(unit=" frames", unit_scale=True, desc=path.name, file=sys.stderr)
    try:
        if reader is not None:
            stats = _run_two_stages(path, *reader, pipeline, bar)
        else:
            for n, msg in enumerate(iter_log(path, stats), 1):
                pipeline.feed(msg)
                if bar is not None and n % 5000 == 0:
                    bar.update(5000)
            pipeline.flush()
    finally:
        pipeline.close()
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    wall = time.perf_counter() - t0
    bus_s = health.cycles * 0.01 if health.cycles else 0.0
    return ReplayResult(stats, health, recorder.estimates, wall, bus_s)


def _sample_row(sample: Sample) -> list[float]:
    """A Sample as 27 floats: t, the stale bits (exact in a float64), the 25 values in SIGNAL_NAMES order."""
    return [sample.t, float(sample.stale), *values_from_sample(sample).tolist()]


def _read_stage(path: Path, assembler: CycleAssembler, conn: Connection, parent_end: Connection) -> None:
    """The reader process: log -> frames -> cycles, sent as ("cycles", rows (n, 27), frames read so far), then
    ("end", LogStats, the assembler's Health), or ("error", the one-line message for the user)."""
    # the fork inherited the parent's end of the pipe: closed, so that a parent that dies leaves the pipe without a
    # reader and the next send fails (EPIPE) instead of blocking this process forever
    parent_end.close()
    stats = LogStats()
    rows: list[list[float]] = []
    try:
        for msg in iter_log(path, stats):
            for sample in assembler.feed(msg):
                rows.append(_sample_row(sample))
            if len(rows) >= READ_BATCH_CYCLES:
                conn.send(("cycles", np.array(rows), stats.frames))
                rows = []
        rows.extend(_sample_row(sample) for sample in assembler.flush())
        if rows:
            conn.send(("cycles", np.array(rows), stats.frames))
        conn.send(("end", stats, assembler.health))
    except BaseException as exc:  # the parent reports it; nothing may be left unsaid
        text = str(exc) if isinstance(exc, TrfcdError) else f"{path}: replay reader failed: {type(exc).__name__}: {exc}"
        with contextlib.suppress(OSError):  # the parent is gone: nobody to tell
            conn.send(("error", text))
    finally:
        conn.close()


def _start_reader(path: Path, assembler: CycleAssembler) -> tuple[Any, Connection]:
    """The forked reader process (`_read_stage`) and the end of the pipe its cycles come out of.

    The pipe carries multiprocessing's pickles between this process and its own fork, never from a file or
    another program (weights files are never pickles: trfcd.estimation.tdnn)."""
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    reader = ctx.Process(
        target=_read_stage, args=(path, assembler, send, recv), name="trfcd-replay-reader", daemon=True
    )
    reader.start()
    send.close()
    return reader, recv


def _run_two_stages(path: Path, reader: Any, recv: Connection, pipeline: Pipeline, bar: Any) -> LogStats:
    """The estimator and sinks here, on the cycles the reader process sends (see `replay`)."""
    health = pipeline.health
    absent = int(getattr(pipeline.assembler.decoder, "absent", 0))  # the car's missing inputs: no fault
    shown = 0
    try:
        while True:
            try:
                kind, *payload = recv.recv()
            except EOFError:
                raise TrfcdError(f"{path}: the replay's reader process ended without a result") from None
            if kind == "cycles":
                rows, frames = payload
                for row in rows:
                    stale = int(row[1])
                    # as the assembler sets it for its cycle (TRFC_Status reads it): the absent inputs are no fault
                    health.input_faults = stale & ~absent
                    pipeline.step(sample_from_values(float(row[0]), row[2:], stale))
                if bar is not None:
                    bar.update(frames - shown)
                    shown = frames
            elif kind == "end":
                stats, counts = payload
                health.take_assembler_counts(counts)
                return stats
            else:
                raise TrfcdError(payload[0])
    finally:
        recv.close()
        if reader.is_alive():
            reader.terminate()
        reader.join()


def read_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """t (N,) and mu (N,4) from a truth CSV (sim-bridge record --truth)."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise TrfcdError(f"{path}: cannot read truth CSV: {exc.strerror or exc}") from None
    try:
        t = np.array([float(r["t"]) for r in rows])
        mu = np.array([[float(r[f"mu_{w}"]) for w in WHEELS] for r in rows])
    except (KeyError, ValueError) as exc:
        raise TrfcdError(f"{path}: not a truth CSV (needs t, mu_fl..mu_rr): {exc}") from None
    return t, mu


ACTIVE = (int(Status.TDNN), int(Status.NLS_FALLBACK))


def rms_per_wheel(est_t: np.ndarray, mu: np.ndarray, status: np.ndarray, truth_t: np.ndarray, truth_mu: np.ndarray):
    """RMS of mu - truth per wheel from the wheel's first active cycle (TDNN or NLS) to the end (DESIGN.md).

    Estimates are matched to the truth row of the same cycle time (nearest, within half a cycle).
    Returns {wheel: rms or None}.
    """
    idx = np.clip(np.searchsorted(truth_t, est_t), 1, max(len(truth_t) - 1, 1))
    left = truth_t[idx - 1] if len(truth_t) > 1 else truth_t[idx]
    idx = np.where(np.abs(est_t - left) <= np.abs(est_t - truth_t[idx]), idx - 1, idx)
    ok = np.abs(truth_t[idx] - est_t) <= 0.005
    out: dict[str, float | None] = {}
    for i, w in enumerate(WHEELS):
        active = np.flatnonzero(np.isin(status[:, i], ACTIVE) & ok)
        if active.size == 0:
            out[w] = None
            continue
        sl = slice(active[0], None)
        err = mu[sl, i] - truth_mu[idx[sl], i]
        err = err[ok[sl] & np.isfinite(err)]
        out[w] = float(np.sqrt(np.mean(err**2))) if err.size else None
    return out


def arrays(estimates: list[Estimate]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """t (N,), mu (N,4), status (N,4), mu_nls (N,4) of a list of estimates."""
    if not estimates:
        z = np.zeros((0, 4))
        return np.zeros(0), z, z.astype(int), z
    t = np.array([e.t for e in estimates])
    mu = np.array([e.mu for e in estimates], dtype=float)
    st = np.array([e.status for e in estimates], dtype=int)
    nls = np.array([e.mu_nls for e in estimates], dtype=float)
    return t, mu, st, nls


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="candump -L log (.log, .log.gz) or another python-can log format")
    parser.add_argument("--out", help="estimates CSV (DESIGN.md columns)")
    parser.add_argument("--log-out", help="write the TRFC_* output frames as a candump log")
    parser.add_argument("--plot", help="PNG of mu (and status) against time")
    parser.add_argument("--truth", help="truth CSV: print the RMS error of mu per wheel")
    parser.add_argument("--config", default=None, help="daemon config TOML (default configs/trfcd.toml)")
    parser.add_argument("--dbc", default=None, help="DBC of the input frames")
    parser.add_argument(
        "--one-process",
        action="store_true",
        help="read the log in this process too (default: in a second process, where there are two CPUs)",
    )
    parser.add_argument("--realtime", action="store_true", help="play the log onto a bus, paced by its timestamps")
    parser.add_argument("--interface", default=None, help="with --realtime: python-can interface")
    parser.add_argument("--channel", default=None, help="with --realtime: python-can channel")
    parser.add_argument("--bitrate", type=positive_int, default=None, help="with --realtime: bit/s")


def _play(path: str, bus: can.BusABC, stats: LogStats, stop: threading.Event | None = None) -> int:
    """Send the log's frames paced by their timestamps (python-can MessageSync); runs in a worker thread, and
    ends at the next frame once `stop` is set."""
    sent = 0
    for msg in can.MessageSync(iter_log(path, stats), timestamps=True, skip=1.0):
        if stop is not None and stop.is_set():
            break
        try:
            bus.send(msg, timeout=0.05)
            sent += 1
        except can.CanError as exc:
            log.warning("send failed after %d frames: %s", sent, exc)
    return sent


async def play_realtime(path: str, bus: can.BusABC) -> tuple[int, LogStats]:
    """Play a log onto `bus` in real time without blocking the event loop. Cancelled (Ctrl-C), the worker thread
    stops at its next frame instead of playing the log to its end."""
    stats = LogStats()
    stop = threading.Event()
    try:
        sent = await asyncio.to_thread(_play, path, bus, stats, stop)
    finally:
        stop.set()
    return sent, stats


def run(args: argparse.Namespace) -> int:
    check_output_paths(
        {"the log": args.log, "--truth": args.truth},
        {"--out": args.out, "--log-out": args.log_out, "--plot": args.plot},
        logs=("--log-out",),
        plots=("--plot",),
    )
    if args.truth and not Path(args.truth).is_file():
        raise TrfcdError(f"--truth {args.truth}: file not found")
    if args.realtime:
        from trfcd.io.bus import open_bus

        _check_log(Path(args.log))
        bus = open_bus(args.interface or "", args.channel or "", args.bitrate or 0)
        try:
            t0 = time.perf_counter()
            sent, stats = asyncio.run(play_realtime(args.log, bus))
        finally:
            bus.shutdown()
        _out(f"played {sent} frames in {time.perf_counter() - t0:.1f} s ({stats.broken} broken lines skipped)")
        return 0
    cfg = load_config(args.config)
    config_file = args.config or (DEFAULT_CONFIG_FILE if DEFAULT_CONFIG_FILE.exists() else None)
    components = build_components(cfg, config_file=config_file, dbc=args.dbc)
    keep = bool(args.plot or args.truth)
    res = replay(
        args.log,
        components,
        out_csv=args.out,
        log_out=args.log_out,
        keep=keep,
        progress=sys.stderr.isatty(),
        reader_process=False if args.one_process else None,
    )
    h, st = res.health, res.stats
    bad = ", ".join(f"{k} {v}" for k, v in sorted(h.bad_frames.items())) or "none"
    _out(
        f"{args.log}: {st.frames} frames, {h.cycles} cycles ({res.bus_s:.1f} s of bus time) in {res.wall_s:.2f} s "
        f"= {res.x_realtime:.0f}x real time"
    )
    _out(f"bad frames: {bad}; stale cycles {h.stale_cycles}; time jumps {dict(h.time_jumps) or 'none'}")
    if st.broken:
        where = ", ".join(f"line {n}" for n, _ in st.broken_examples)
        _out(f"skipped {st.broken} broken log lines (first: {where})")
    if st.aborted:
        _out(f"warning: {st.aborted}")
    elif st.frames == 0:
        _out(f"warning: {args.log}: no frames could be read")
    report = getattr(components.estimator, "sensor_report", None)
    rep = report() if report is not None else {}
    # straight running's checks of the sensors' zeros and the rolling radii (trfcd/estimation/alignment.py)
    if "unit_yaw_deg" in rep:
        flag = ": check [mounting] imu_rotation_deg" if rep["unit_yaw_suspect"] else ""
        _out(
            f"straight running {rep['straight_s']:.0f} s: the unit's yaw not in [mounting] reads "
            f"{rep['unit_yaw_deg']:+.2f} deg (+- {rep['unit_yaw_se_deg']:.2f}){flag}"
        )
    if "steer_zero_deg" in rep:
        (fl, fr), (se_fl, se_fr) = rep["steer_zero_deg"], rep["steer_zero_se_deg"]
        flag = ": check the steering sensors' zeros" if rep["steer_zero_suspect"] else ""
        _out(
            f"straight running {rep['straight_s']:.0f} s: the front road-wheel angles' offsets read {fl:+.3f} / "
            f"{fr:+.3f} deg (+- {se_fl:.3f} / {se_fr:.3f}){flag}"
        )
    if "rolling_radius_m" in rep:
        flag = ": check [wheel] radius_m" if rep["rolling_radius_suspect"] else ""
        _out(
            f"straight running {rep['straight_s']:.0f} s: the wheels roll on radii of "
            + " / ".join(f"{x:.4f}" for x in rep["rolling_radius_m"])
            + f" m{flag}"
        )
    if "wheel_speed_faults" in rep:
        _out(
            "wheel speeds rejected as no wheel's (episodes): "
            + " / ".join(f"{w} {n}" for w, n in zip(WHEELS, rep["wheel_speed_faults"]))
            + ": check the wheel-speed sensors"
        )
    if "gnss_velocity_faults" in rep:
        _out(f"GNSS/INS velocity ignored as contradicting the wheel speeds (episodes): {rep['gnss_velocity_faults']}")
    if "torque_faults" in rep:
        _out(f"wheel torques ignored as contradicting the accelerometer (episodes): {rep['torque_faults']}")
    if "steering_faults" in rep:
        _out(
            "front road-wheel angles rejected as contradicting the front axle's force or each other (episodes): "
            f"{rep['steering_faults']}: check the steering sensors"
        )
    if "steering_jumps" in rep:
        _out(f"road-wheel angle readings held as jumps no rack makes (cycles): {rep['steering_jumps']}")
    if "imu_faults" in rep:
        _out(
            "IMU rejected as contradicting the wheels' yaw rate or the velocity's change (episodes): "
            f"{rep['imu_faults']}: check the IMU"
        )
    if "free_rolling_radii_taken" in rep:
        _out(
            "rolling radii read from free rolling (times): "
            + " / ".join(f"{w} {n}" for w, n in zip(WHEELS, rep["free_rolling_radii_taken"]))
            + ": a spare, another tire size or a wheel-speed sensor's tooth count"
        )
    if args.out:
        _out(f"estimates: {args.out}")
    if args.log_out:
        _out(f"output frames: {args.log_out}")
    t, mu, status, nls = arrays(res.estimates)
    truth_mu = None
    if args.truth:
        tt, tmu = read_truth(args.truth)
        rms = rms_per_wheel(t, mu, status, tt, tmu)
        _out("RMS mu error from each wheel's first active cycle: " + "  ".join(
            f"{w} {'n/a' if v is None else f'{v:.4f}'}" for w, v in rms.items()
        ))  # fmt: skip
        idx = np.clip(np.searchsorted(tt, t - 0.005), 0, len(tt) - 1)
        truth_mu = tmu[idx]
    if args.plot:
        from trfcd.plots import plot_mu

        path = plot_mu(args.plot, t, mu, status, truth_mu, title=Path(args.log).name, extra={"NLS": nls})
        _out(f"plot: {path}")
    return 1 if st.aborted or st.frames == 0 else 0  # what could be read was written; the log was not all there
