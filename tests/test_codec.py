"""DBC codec: CRC-8/SAE-J1850, input decoding (numeric only, range/NaN/DLC checks), output frames."""

from __future__ import annotations

import can
import cantools
import numpy as np
import pytest

from tests.busgen import FrameGen, values_at
from trfcd.config import DEFAULT_DBC_FILE
from trfcd.errors import ConfigError
from trfcd.estimation.types import Estimate, Input, Status
from trfcd.io.codec import (
    SIGNAL_INDEX,
    DecodeError,
    InputDecoder,
    OutputEncoder,
    check_crc,
    crc8_sae_j1850,
    load_dbc,
    sample_from_values,
    values_from_sample,
)


def test_crc8_sae_j1850_check_value():
    # the catalogued check value of CRC-8/SAE-J1850 (reveng): "123456789" -> 0x4B
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc8_sae_j1850(b"") == 0x00  # init 0xFF xorout 0xFF
    assert crc8_sae_j1850(b"\x00") == 0x3B


def _estimate(mu=(0.8, 0.9, 1.0, 1.1), status=(1, 2, 3, 4)) -> Estimate:
    z = np.zeros(4)
    return Estimate(
        t=1.0,
        mu=np.array(mu, float),
        status=np.array(status),
        confidence=np.array([0.9, 0.5, 0.0, 1.0]),
        mu_tdnn=np.array(mu, float),
        mu_nls=np.array([0.7, np.nan, 0.3, 1.9]),
        nls_residual=z,
        fx=z,
        fy=z,
        fz=z,
        alpha=z,
        fy_fz=z,
    )


def test_output_frames_decode_with_cantools_and_crc():
    db = cantools.database.load_file(str(DEFAULT_DBC_FILE))
    enc = OutputEncoder(load_dbc())
    for n in range(20):
        frames = enc.encode_wheels(_estimate(), timestamp=5.0)
        assert [f.arbitration_id for f in frames] == [0x300, 0x301, 0x302, 0x303]
        for i, f in enumerate(frames):
            assert f.dlc == 8 and check_crc(f.data)
            d = db.decode_message(f.arbitration_id, f.data, decode_choices=False)
            assert d["counter"] == n % 16
            assert d["mu"] == pytest.approx([0.8, 0.9, 1.0, 1.1][i], abs=0.0005)
            assert d["status"] == [1, 2, 3, 4][i]
            assert d["confidence"] == pytest.approx([0.9, 0.5, 0.0, 1.0][i], abs=0.002)
        # NaN mu_nls is sent as 0 (status/confidence tell it is unusable), in-range values as themselves
        assert db.decode_message(0x301, frames[1].data)["mu_nls"] == 0.0
        assert db.decode_message(0x303, frames[3].data)["mu_nls"] == pytest.approx(1.9, abs=0.0005)
    # values beyond the DBC range are clamped, never wrapped
    frames = enc.encode_wheels(_estimate(mu=(-1.0, 5.0, np.nan, 2.0)))
    assert [db.decode_message(f.arbitration_id, f.data)["mu"] for f in frames] == pytest.approx([0, 2, 0, 2])


def test_status_frame():
    db = cantools.database.load_file(str(DEFAULT_DBC_FILE))
    enc = OutputEncoder()
    f = enc.encode_status(cycle_time_ms=0.37, input_faults=int(Input.IMU_GYRO), dropped_cycles=70000, model_id=3,
                          daemon_state=1)  # fmt: skip
    assert f.arbitration_id == 0x310 and check_crc(f.data)
    d = db.decode_message(0x310, f.data, decode_choices=False)
    assert d["cycle_time"] == pytest.approx(0.37, abs=0.005)
    assert d["input_faults"] == 2 and d["dropped_cycles"] == 70000 % 65536 and d["model_id"] == 3
    assert d["daemon_state"] == 1 and d["counter"] == 0
    assert enc.status_period_s == pytest.approx(0.1) and enc.wheel_period_s == pytest.approx(0.01)
    # a corrupted byte fails the CRC
    bad = bytearray(f.data)
    bad[2] ^= 0x10
    assert not check_crc(bad)


def test_input_decode_roundtrip_numeric():
    gen = FrameGen()
    dec = InputDecoder(load_dbc())
    values = values_at(3)
    vec = np.zeros(len(SIGNAL_INDEX))
    for msg in gen.cycle(3):
        src, vals, counter = dec.decode(msg)
        assert all(isinstance(v, float) for v in vals.values())
        for i, v in vals.items():
            vec[i] = v
        if src.name in ("IMU_Accel", "IMU_Gyro", "GNSS_Velocity", "Steering_Angle"):
            assert counter == 0
        else:
            assert counter is None
    for name, i in SIGNAL_INDEX.items():
        assert vec[i] == pytest.approx(values[name], abs=0.06)  # within one LSB (0.1 N m for torque)
    s = sample_from_values(1.0, vec, 5)
    assert s.stale == 5 and s.accel[2] == pytest.approx(values["az"], abs=0.002)
    np.testing.assert_array_equal(values_from_sample(s), vec)
    assert {f["can_id"] for f in dec.can_filters()} == {0x100, 0x101, 0x102, 0x110, 0x120, 0x130, 0x140}


def test_input_decode_rejects_bad_frames():
    dec = InputDecoder(load_dbc())
    gen = FrameGen()
    good = gen.cycle(0)[0]  # IMU_Accel
    short = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=good.data[:5])
    with pytest.raises(DecodeError) as e:
        dec.decode(short)
    assert e.value.cause == "dlc"
    # ax raw = 30000 -> 60 m/s^2, beyond the DBC range of +-40
    data = bytearray(good.data)
    data[0:2] = (30000).to_bytes(2, "little", signed=True)
    with pytest.raises(DecodeError) as e:
        dec.decode(can.Message(arbitration_id=0x100, is_extended_id=False, data=data))
    assert e.value.cause == "range"
    with pytest.raises(KeyError):
        dec.decode(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))


def test_bad_dbc_and_bad_mapping_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_dbc(tmp_path / "none.dbc")
    broken = tmp_path / "broken.dbc"
    broken.write_text('BO_ 1 X: 8 Y\n SG_ a : 0|99@1+ (1,0) [0|1] "" Y\n')
    with pytest.raises(ConfigError, match=r"broken\.dbc"):
        load_dbc(broken)
    from trfcd.config import SignalMap

    with pytest.raises(ConfigError, match=r"inputs\.mapping\.ax"):
        InputDecoder(load_dbc(), {"ax": SignalMap(message="NoSuch", signal="ax")})
    with pytest.raises(ConfigError, match=r"inputs\.mapping\.bogus"):
        InputDecoder(load_dbc(), {"bogus": SignalMap(message="IMU_Accel", signal="ax")})


def test_status_values_match_dbc_table():
    db = load_dbc()
    choices = db.get_message_by_name("TRFC_FL").get_signal_by_name("status").choices
    assert {int(k): str(v) for k, v in choices.items()} == {s.value: s.name for s in Status}


def test_fast_output_packing_equals_cantools():
    """The hand-written packer gives cantools' bytes for random in-range values (then the CRC byte)."""
    db = load_dbc()
    enc = OutputEncoder(db)
    rng = np.random.default_rng(7)
    for _ in range(200):
        est = _estimate(mu=rng.uniform(0, 2, 4), status=rng.integers(0, 6, 4))
        est.mu_nls[:] = rng.uniform(0, 2, 4)
        est.confidence[:] = rng.uniform(0, 1, 4)
        counters = list(enc._counters[:4])
        for i, f in enumerate(enc.encode_wheels(est)):
            ref = db.get_message_by_frame_id(f.arbitration_id).encode(
                {"mu": est.mu[i], "mu_nls": est.mu_nls[i], "confidence": est.confidence[i],
                 "status": int(est.status[i]), "counter": counters[i], "crc": 0}, strict=False,
            )  # fmt: skip
            assert bytes(f.data[:7]) == ref[:7]
        h = dict(cycle_time_ms=float(rng.uniform(0, 600)), input_faults=int(rng.integers(0, 128)),
                 dropped_cycles=int(rng.integers(0, 65536)), model_id=int(rng.integers(0, 256)),
                 daemon_state=int(rng.integers(0, 4)))  # fmt: skip
        c = enc._counters[4]
        f = enc.encode_status(**h)
        ref = db.get_message_by_name("TRFC_Status").encode(
            {"cycle_time": h["cycle_time_ms"], "input_faults": h["input_faults"], "dropped_cycles": h["dropped_cycles"],
             "model_id": h["model_id"], "counter": c, "daemon_state": h["daemon_state"], "crc": 0}, strict=False,
        )  # fmt: skip
        assert bytes(f.data[:7]) == ref[:7]


def test_fast_input_decoding_equals_cantools():
    """The shift/mask input decoder gives cantools' values bit for bit (random payloads of every input frame)."""
    db = load_dbc()
    dec = InputDecoder(db)
    ref = InputDecoder(db)
    ref._unpack = dict.fromkeys(ref._unpack)  # None: every frame through cantools' Message.decode
    assert all(p is not None for p in dec._unpack.values())
    rng = np.random.default_rng(5)
    compared = 0
    for src in dec.frames.values():
        for _ in range(300):
            data = bytearray(rng.integers(0, 256, src.length, dtype=np.uint8).tobytes())
            msg = can.Message(arbitration_id=src.frame_id, is_extended_id=src.extended, data=data)
            try:
                want = ref.decode(msg)
            except DecodeError as e:
                with pytest.raises(DecodeError) as got:
                    dec.decode(msg)
                assert got.value.cause == e.cause
                continue
            got = dec.decode(msg)
            assert got[0] == want[0] and got[2] == want[2]
            assert got[1] == want[1] and all(isinstance(v, float) for v in got[1].values())
            compared += 1
    assert compared > 300
