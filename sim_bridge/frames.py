"""A SimResult as bus traffic (DBC-encoded can.Messages), as Samples, and as the truth CSV of the contract."""

from __future__ import annotations

import csv
import gzip
from collections.abc import Iterator
from pathlib import Path

import can
import cantools
import numpy as np

from sim_bridge.dbc import COUNTER_SIGNAL, FRAME_SPACING_S, INPUT_MESSAGES, load_db
from sim_bridge.simulate import SimResult
from trfcd.estimation.types import WHEELS, Sample

TRUTH_COLUMNS: tuple[str, ...] = ("t", *(f"{q}_{w}" for w in WHEELS for q in ("mu", "fx", "fy", "fz", "alpha")))


def _message_plan(db: cantools.database.can.Database) -> list[tuple[cantools.database.can.Message, list[str], bool]]:
    plan = []
    for name in INPUT_MESSAGES:
        msg = db.get_message_by_name(name)
        names = [s.name for s in msg.signals if s.name != COUNTER_SIGNAL]
        has_counter = any(s.name == COUNTER_SIGNAL for s in msg.signals)
        plan.append((msg, names, has_counter))
    return plan


def iter_cycles(
    result: SimResult, db: cantools.database.can.Database | None = None, without: int = 0
) -> Iterator[list[can.Message]]:
    """The bus traffic cycle by cycle: for cycle k, the 7 input frames stamped t_k + i * 50 us (fixed order).
    without: Input bits of sensors the car lacks, whose messages are not sent (the others keep their stamps)."""
    from trfcd.io.codec import INPUT_MESSAGES as INPUT_BITS

    db = db or load_db()
    plan = _message_plan(db)
    skip = {i for i, (msg, _, _) in enumerate(plan) if int(INPUT_BITS[msg.name][0]) & without}
    cols = {name: np.asarray(result.signals[name], dtype=float).tolist() for _, names, _ in plan for name in names}
    times = result.t.tolist()
    for k, t in enumerate(times):
        frames = []
        for i, (msg, names, has_counter) in enumerate(plan):
            if i in skip:
                continue
            values = {name: cols[name][k] for name in names}
            if has_counter:
                values[COUNTER_SIGNAL] = k % 16
            data = msg.encode(values, scaling=True, padding=False, strict=False)
            frames.append(
                can.Message(
                    timestamp=t + i * FRAME_SPACING_S,
                    arbitration_id=msg.frame_id,
                    is_extended_id=False,
                    dlc=len(data),
                    data=data,
                )
            )
        yield frames


def tracked_cycles(result: SimResult, desc: str, progress: bool, without: int = 0) -> Iterator[list[can.Message]]:
    """iter_cycles behind a tqdm progress bar of the run's cycles (none when not `progress`)."""
    from tqdm import tqdm

    return iter(
        tqdm(
            iter_cycles(result, without=without),
            total=result.n,
            unit="cycle",
            desc=desc,
            disable=not progress,
            leave=False,
        )
    )


def iter_frames(
    result: SimResult, db: cantools.database.can.Database | None = None, without: int = 0
) -> Iterator[can.Message]:
    """The bus traffic of a SimResult: DBC-encoded can.Messages with bus-clock timestamps, in send order (without:
    as iter_cycles)."""
    for frames in iter_cycles(result, db, without):
        yield from frames


def samples(result: SimResult) -> list[Sample]:
    """The same values as the bus carries, as Sample objects (no CAN encode/decode), stale = 0."""
    s = result.signals
    accel = np.stack([s["ax"], s["ay"], s["az"]], axis=1)
    gyro = np.stack([s["p"], s["q"], s["r"]], axis=1)
    vel = np.stack([s["u"], s["v"], s["w"]], axis=1)
    omega = np.stack([s[f"omega_{w}"] for w in WHEELS], axis=1)
    delta = np.stack([s[f"delta_{w}"] for w in WHEELS], axis=1)
    hz = np.stack([s[f"hz_{w}"] for w in WHEELS], axis=1)
    torque = np.stack([s[f"torque_{w}"] for w in WHEELS], axis=1)
    return [
        Sample(
            t=float(result.t[k]),
            accel=accel[k].copy(),
            gyro=gyro[k].copy(),
            velocity=vel[k].copy(),
            omega=omega[k].copy(),
            delta=delta[k].copy(),
            hz=hz[k].copy(),
            torque=torque[k].copy(),
            stale=0,
        )
        for k in range(result.n)
    ]


def truth_table(result: SimResult) -> np.ndarray:
    """(N, 21) array in TRUTH_COLUMNS order."""
    cols = [result.t]
    for i, _w in enumerate(WHEELS):
        for q in ("mu", "fx", "fy", "fz", "alpha"):
            cols.append(result.truth[q][:, i])
    return np.column_stack(cols)


def write_truth_csv(result: SimResult, path: str | Path) -> None:
    """Write the truth CSV of the contract: t (bus clock, s) and mu_w, fx_w, fy_w, fz_w, alpha_w per wheel (N, rad).

    A path ending in .gz is gzip-compressed.
    """
    path = Path(path)
    table = truth_table(result)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", newline="") as fh:  # type: ignore[operator]
        writer = csv.writer(fh)
        writer.writerow(TRUTH_COLUMNS)
        for row in table:
            writer.writerow([f"{row[0]:.6f}", *(f"{x:.6g}" for x in row[1:])])
