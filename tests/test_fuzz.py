"""Hypothesis fuzz of the input path: random IDs, DLCs, payloads, flags and timestamps.

No exception escapes, and every injected frame is accounted for by exactly the cause the DBC implies.
"""

from __future__ import annotations

import math

import can
import cantools
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.busgen import T0, FrameGen
from trfcd.config import DEFAULT_DBC_FILE
from trfcd.io.codec import InputDecoder, load_dbc
from trfcd.io.cycles import CycleAssembler

DB = cantools.database.load_file(str(DEFAULT_DBC_FILE))
INPUT_IDS = [m.frame_id for m in DB.messages if m.frame_id < 0x300]
IDS = st.one_of(st.sampled_from(INPUT_IDS), st.integers(0, 0x7FF), st.sampled_from([0x300, 0x310]))

frame = st.tuples(
    IDS,
    st.integers(0, 8),  # dlc
    st.binary(min_size=8, max_size=8),
    st.sampled_from(["data", "data", "data", "data", "error", "remote"]),
    st.floats(-0.02, 0.05),  # timestamp step (may go backwards a little)
)


def _expected_cause(msg: can.Message, last_counter: dict[int, int]) -> str | None:
    """What the DBC says about a frame, independently of trfcd's decoder (None = usable)."""
    if msg.is_error_frame:
        return "error_frame"
    if msg.arbitration_id not in INPUT_IDS:
        return "unknown_id"
    if msg.is_remote_frame:
        return "remote_frame"
    m = DB.get_message_by_frame_id(msg.arbitration_id)
    if msg.dlc != m.length:
        return "dlc"
    d = m.decode(bytes(msg.data), decode_choices=False)
    for sig in m.signals:
        v = d[sig.name]
        if not math.isfinite(v):
            return "nan"
        if sig.minimum is not None and v < sig.minimum - 1e-9 * max(1, abs(sig.minimum)):
            return "range"
        if sig.maximum is not None and v > sig.maximum + 1e-9 * max(1, abs(sig.maximum)):
            return "range"
    if "counter" in d:
        prev = last_counter.get(msg.arbitration_id)
        last_counter[msg.arbitration_id] = d["counter"]
        if prev is not None and d["counter"] != (prev + 1) % 16:
            return "counter"
    return None


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frame, min_size=1, max_size=120))
def test_fuzzed_frames_are_counted_by_cause_and_never_raise(frames):
    asm = CycleAssembler(InputDecoder(load_dbc()))
    gen = FrameGen()
    samples = []
    for m in gen.cycles(3):  # some good traffic first
        samples += asm.feed(m)
    expected: dict[str, int] = {}
    last_counter = {0x100: 2, 0x101: 2, 0x102: 2, 0x120: 2}  # FrameGen's counters after 3 cycles
    ts = T0 + 0.03
    top = ts
    last_data: dict[int, bytes] = {}
    for frame_id, dlc, payload, kind, step in frames:
        # within REORDER_S of the latest stamp: a reordering, never a held clock step (tested in test_cycles)
        ts = max(ts + step, top - 0.09)
        top = max(top, ts)
        data = payload[:dlc]
        if kind == "data" and data and last_data.get(frame_id) == data:
            data = data[:-1] + bytes([data[-1] ^ 1])  # no exact repeat: duplicates are tested in test_cycles
        if kind == "data":
            last_data[frame_id] = data
        if kind == "error":
            msg = can.Message(timestamp=ts, is_error_frame=True, arbitration_id=frame_id)
        elif kind == "remote":
            msg = can.Message(timestamp=ts, is_remote_frame=True, arbitration_id=frame_id, dlc=dlc,
                              is_extended_id=False)  # fmt: skip
        else:
            msg = can.Message(timestamp=ts, arbitration_id=frame_id, data=data, is_extended_id=False)
        cause = _expected_cause(msg, last_counter)
        if cause:
            expected[cause] = expected.get(cause, 0) + 1
        samples += asm.feed(msg)  # must not raise
    samples += asm.flush()
    got = {k: v for k, v in asm.health.bad_frames.items() if v}
    assert got == expected
    assert asm.health.frames_in == 21 + len(frames)
    # every cycle is a well-formed Sample on the grid, with finite values
    ks = [round((s.t - T0) / 0.01) for s in samples]
    assert ks == sorted(set(ks))
    for s in samples:
        for arr in (s.accel, s.gyro, s.velocity, s.omega, s.delta, s.hz, s.torque):
            assert all(math.isfinite(x) for x in arr)


_PIPE: dict = {}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frame, min_size=1, max_size=80), st.integers(0, 2**32 - 1))
def test_fuzzed_traffic_through_the_whole_pipeline(frames, seed):
    """Random but decodable traffic through the real estimator and the CAN output: nothing escapes, every
    cycle gives an estimate and its frames, and every frame out is well-formed."""
    from tests.daemon_helpers import components
    from trfcd.io.codec import check_crc
    from trfcd.io.health import Health
    from trfcd.io.outputs import CanOutput
    from trfcd.io.pipeline import Pipeline

    if "comps" not in _PIPE:
        _PIPE["comps"] = components()
    comps = _PIPE["comps"]
    comps.estimator.reset()
    health = Health()
    out: list[can.Message] = []
    estimates = []
    pipe = Pipeline(comps.assembler(health), comps.estimator, [CanOutput(comps.encoder, out.extend, health)], health)
    pipe.on_cycle = lambda est, sample: estimates.append(est)
    gen = FrameGen()
    for m in gen.cycles(5):
        pipe.feed(m)
    ts = T0 + 0.05
    for frame_id, dlc, payload, kind, step in frames:
        ts += step
        if kind == "error":
            msg = can.Message(timestamp=ts, is_error_frame=True, arbitration_id=frame_id)
        else:
            msg = can.Message(timestamp=ts, arbitration_id=frame_id, data=payload[:dlc], is_extended_id=False)
        pipe.feed(msg)
    pipe.flush()
    assert len(estimates) == health.cycles
    assert health.dropped_cycles == 0  # the estimator never raised on in-range values
    assert all(check_crc(f.data) and f.dlc == 8 for f in out)
    assert sum(f.arbitration_id == 0x300 for f in out) == health.cycles
    for e in estimates:
        assert all(0 <= int(s) <= 5 for s in e.status)
        assert all((0.0 <= c <= 1.0) for c in e.confidence)
