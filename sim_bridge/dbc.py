"""The bus contract (dbc/trfcd.dbc) as the simulator uses it: message order, signal names, quantisation."""

from __future__ import annotations

import functools

import cantools
import numpy as np

from trfcd import resources
from trfcd.io import codec

DBC_FILE = resources.DBC_FILE

# Fixed order of the input messages within a 10 ms cycle (frame i stamped t0 + k*0.01 + i*50e-6): the order of
# trfcd's own input table, so that the last frame of a cycle (Wheel_Torque) is the one that completes it.
INPUT_MESSAGES: tuple[str, ...] = tuple(codec.INPUT_MESSAGES)
FRAME_SPACING_S = 50e-6
COUNTER_SIGNAL = "counter"


@functools.lru_cache(maxsize=4)
def load_db(path: str | None = None) -> cantools.database.can.Database:
    """Load the DBC (default dbc/trfcd.dbc) with cantools; cached."""
    return cantools.database.load_file(str(path or DBC_FILE))


def input_signal_names(db: cantools.database.can.Database | None = None) -> list[str]:
    """All physical input signal names (no counters), in message order."""
    db = db or load_db()
    names = []
    for msg_name in INPUT_MESSAGES:
        names += [s.name for s in db.get_message_by_name(msg_name).signals if s.name != COUNTER_SIGNAL]
    return names


def quantise(name: str, values: np.ndarray, db: cantools.database.can.Database | None = None) -> np.ndarray:
    """Round a signal to its DBC resolution and clip it to the DBC range (what a decoder will read back)."""
    db = db or load_db()
    for msg_name in INPUT_MESSAGES:
        msg = db.get_message_by_name(msg_name)
        for sig in msg.signals:
            if sig.name == name:
                raw = np.round((np.asarray(values, dtype=float) - sig.offset) / sig.scale)
                lo = (sig.minimum - sig.offset) / sig.scale if sig.minimum is not None else -np.inf
                hi = (sig.maximum - sig.offset) / sig.scale if sig.maximum is not None else np.inf
                raw = np.clip(np.nan_to_num(raw, nan=0.0), np.ceil(lo - 1e-9), np.floor(hi + 1e-9))
                return raw * sig.scale + sig.offset
    raise KeyError(name)
