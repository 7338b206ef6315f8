"""The bus contract: dbc/trfcd.dbc carries every message of DESIGN.md with the ranges and resolutions it names."""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest

DBC = Path(__file__).resolve().parent.parent / "dbc" / "trfcd.dbc"

# message -> (frame id, cycle time ms, {signal: (min, max, max resolution)}) from DESIGN.md
INPUTS = {
    "IMU_Accel": (0x100, {s: (-40, 40, 0.002) for s in ("ax", "ay", "az")}),
    "IMU_Gyro": (0x101, {s: (-5, 5, 0.0002) for s in ("p", "q", "r")}),
    "GNSS_Velocity": (0x102, {s: (-80, 80, 0.005) for s in ("u", "v", "w")}),
    "Wheel_Speed": (0x110, {f"omega_{w}": (0, 400, 0.01) for w in ("fl", "fr", "rl", "rr")}),
    "Steering_Angle": (0x120, {f"delta_{w}": (-1, 1, 0.0001) for w in ("fl", "fr", "rl", "rr")}),
    "Suspension_Deflection": (0x130, {f"hz_{w}": (-0.2, 0.2, 1e-5) for w in ("fl", "fr", "rl", "rr")}),
    "Wheel_Torque": (0x140, {f"torque_{w}": (-3000, 3000, 0.1) for w in ("fl", "fr", "rl", "rr")}),
}
OUTPUTS = {"TRFC_FL": 0x300, "TRFC_FR": 0x301, "TRFC_RL": 0x302, "TRFC_RR": 0x303}
STATUS_TABLE = {0: "INIT", 1: "TDNN", 2: "NLS_FALLBACK", 3: "HOLD_LOW_EXCITATION", 4: "STALE_INPUT", 5: "FAULT"}


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(DBC)


def _fits(sig, lo: float, hi: float, resolution: float) -> None:
    assert sig.scale <= resolution * (1 + 1e-9), f"{sig.name}: resolution {sig.scale} > {resolution}"
    raw_lo = -(2 ** (sig.length - 1)) if sig.is_signed else 0
    raw_hi = 2 ** (sig.length - 1) - 1 if sig.is_signed else 2**sig.length - 1
    assert raw_lo * sig.scale + sig.offset <= lo + 1e-9, f"{sig.name}: cannot reach {lo}"
    assert raw_hi * sig.scale + sig.offset >= hi - 1e-9, f"{sig.name}: cannot reach {hi}"
    assert sig.minimum == pytest.approx(lo) and sig.maximum == pytest.approx(hi), sig.name


@pytest.mark.parametrize("name", list(INPUTS))
def test_input_messages(db, name: str) -> None:
    frame_id, signals = INPUTS[name]
    msg = db.get_message_by_name(name)
    assert msg.frame_id == frame_id and not msg.is_extended_frame and msg.length == 8
    assert msg.cycle_time == 10
    for sig_name, (lo, hi, res) in signals.items():
        sig = msg.get_signal_by_name(sig_name)
        _fits(sig, lo, hi, res)
        assert sig.unit and sig.comment, f"{name}.{sig_name} needs a unit and a comment"
    if "counter" in [s.name for s in msg.signals]:
        assert msg.get_signal_by_name("counter").length == 4


@pytest.mark.parametrize("name", list(OUTPUTS))
def test_output_messages(db, name: str) -> None:
    msg = db.get_message_by_name(name)
    assert msg.frame_id == OUTPUTS[name] and msg.length == 8 and msg.cycle_time > 0
    _fits(msg.get_signal_by_name("mu"), 0, 2, 0.001)
    _fits(msg.get_signal_by_name("mu_nls"), 0, 2, 0.001)
    conf = msg.get_signal_by_name("confidence")
    assert conf.minimum == 0 and conf.maximum == 1
    status = msg.get_signal_by_name("status")
    assert {int(k): str(v) for k, v in status.choices.items()} == STATUS_TABLE
    assert msg.get_signal_by_name("counter").length == 4
    crc = msg.get_signal_by_name("crc")
    assert crc.length == 8 and crc.start == 56, "crc is byte 7, over bytes 0..6"
    assert "0x1D" in msg.comment


def test_status_message(db) -> None:
    msg = db.get_message_by_name("TRFC_Status")
    assert msg.frame_id == 0x310 and msg.cycle_time > 0
    names = {s.name for s in msg.signals}
    assert {"cycle_time", "input_faults", "dropped_cycles", "model_id", "counter", "crc"} <= names


def test_every_message_has_a_cycle_time_and_comment(db) -> None:
    assert len(db.messages) == len(INPUTS) + len(OUTPUTS) + 1
    for msg in db.messages:
        assert msg.cycle_time, msg.name
        assert msg.comment, msg.name


def test_roundtrip_at_the_range_ends(db) -> None:
    for name, (_, signals) in INPUTS.items():
        msg = db.get_message_by_name(name)
        for pick in (0, 1):
            values = {s: rng[pick] for s, rng in signals.items()}
            if "counter" in [s.name for s in msg.signals]:
                values["counter"] = 15
            decoded = msg.decode(msg.encode(values))
            for s, v in values.items():
                assert decoded[s] == pytest.approx(v, abs=msg.get_signal_by_name(s).scale), (name, s)
