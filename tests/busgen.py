"""Synthetic input traffic for the daemon tests: trfcd.dbc frames with the simulator's timing, no simulator."""

from __future__ import annotations

from collections.abc import Iterator

import can
import numpy as np

from trfcd.io.codec import INPUT_MESSAGES, load_dbc

T0 = 1_700_000_000.0
ORDER: tuple[str, ...] = tuple(INPUT_MESSAGES)  # the simulator's send order (sim_bridge.dbc)

BASE_VALUES: dict[str, float] = {
    "ax": 0.1, "ay": -2.0, "az": -9.81, "p": 0.01, "q": -0.002, "r": -0.2, "u": 20.0, "v": -0.3, "w": 0.0,
    "omega_fl": 80.0, "omega_fr": 81.0, "omega_rl": 80.5, "omega_rr": 81.5,
    "delta_fl": -0.03, "delta_fr": -0.029, "delta_rl": 0.0, "delta_rr": 0.0,
    "hz_fl": 0.01, "hz_fr": -0.004, "hz_rl": 0.012, "hz_rr": -0.003,
    "torque_fl": 0.0, "torque_fr": 0.0, "torque_rl": 120.0, "torque_rr": 118.0,
}  # fmt: skip


def values_at(k: int) -> dict[str, float]:
    """Smoothly varying, in-range physical values for cycle k."""
    out = dict(BASE_VALUES)
    s = np.sin(0.05 * k)
    for name in out:
        out[name] = out[name] * (1.0 + 0.05 * s)
    return out


class FrameGen:
    """Encodes cycles of input frames at t0 + k*0.01 + i*50e-6, rolling counters +1 per frame."""

    def __init__(self, t0: float = T0) -> None:
        self.db = load_dbc(None)
        self.t0 = t0
        self.counters = dict.fromkeys(ORDER, 0)

    def frame(self, name: str, k: int, values: dict[str, float], dt_s: float = 0.0) -> can.Message:
        msg = self.db.get_message_by_name(name)
        data = {s: values[s] for s in INPUT_MESSAGES[name][1]}
        if any(sig.name == "counter" for sig in msg.signals):
            data["counter"] = self.counters[name]
            self.counters[name] = (self.counters[name] + 1) % 16
        payload = msg.encode(data, strict=False)
        ts = self.t0 + k * 0.01 + ORDER.index(name) * 50e-6 + dt_s
        return can.Message(timestamp=ts, arbitration_id=msg.frame_id, is_extended_id=False, data=payload)

    def cycle(self, k: int, skip: tuple[str, ...] = ()) -> list[can.Message]:
        values = values_at(k)
        return [self.frame(name, k, values) for name in ORDER if name not in skip]

    def cycles(self, n: int, k0: int = 0, skip_at: dict[int, tuple[str, ...]] | None = None) -> Iterator[can.Message]:
        for k in range(k0, k0 + n):
            yield from self.cycle(k, (skip_at or {}).get(k, ()))
