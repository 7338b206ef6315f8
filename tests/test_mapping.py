"""A car with its own DBC (other names, IDs, units, a 20 ms message): mapped onto trfcd's inputs by the config."""

from __future__ import annotations

import math
from pathlib import Path

import can
import numpy as np
import pytest

from tests.busgen import FrameGen, values_at
from trfcd.config import load_config
from trfcd.errors import ConfigError
from trfcd.estimation.types import Input
from trfcd.io.codec import SIGNAL_INDEX, InputDecoder, load_dbc
from trfcd.io.cycles import CycleAssembler
from trfcd.io.health import Health
from trfcd.io.pipeline import build_components

DATA = Path(__file__).parent / "data"
G = 9.80665
RAD = math.pi / 180
RPM = 2 * math.pi / 60


def _car_frames(db, k: int, v: dict[str, float], counter: int) -> list[can.Message]:
    """The other car's bus for trfcd's physical values v, in its own units and conventions."""
    car = {
        "Body_Motion": {"LongAcc_g": v["ax"] / G, "LatAcc_g": v["ay"] / G, "VertAcc_g": v["az"] / G,
                        "MsgCounter": counter},
        "Body_Rates_Deg": {"RollRate": v["p"] / RAD, "PitchRate": v["q"] / RAD, "YawRate": v["r"] / RAD},
        "Ins_Velocity_Kmh": {"VelX": v["u"] * 3.6, "VelY": v["v"] * 3.6, "VelZ": v["w"] * 3.6},
        "WheelRpm": {f"WhlRpm_{w.upper()}": v[f"omega_{w}"] / RPM for w in ("fl", "fr", "rl", "rr")},
        "RoadWheelAngle_Deg": {f"Rwa_{w.upper()}": v[f"delta_{w}"] / RAD for w in ("fl", "fr", "rl", "rr")},
        "Ride_Height_mm": {f"RH_{w.upper()}": (0.002 - v[f"hz_{w}"]) * 1000 for w in ("fl", "fr", "rl", "rr")},
        "Motor_Torques": {f"Tq_{w.upper()}": v[f"torque_{w}"] for w in ("fl", "fr", "rl", "rr")},
    }  # fmt: skip
    out = []
    for i, (name, sigs) in enumerate(car.items()):
        if name == "Motor_Torques" and k % 2:
            continue  # a 20 ms message
        msg = db.get_message_by_name(name)
        out.append(
            can.Message(
                timestamp=1000.0 + k * 0.01 + i * 1e-4,
                arbitration_id=msg.frame_id,
                is_extended_id=False,
                data=msg.encode(sigs),
            )
        )
    # and some traffic trfcd does not use
    out.append(can.Message(timestamp=1000.0 + k * 0.01 + 9e-4, arbitration_id=1792, is_extended_id=False,
                           data=bytes(8)))  # fmt: skip
    return out


def test_config_mapping_decodes_another_car():
    cfg_file = DATA / "other_car_trfcd.toml"
    cfg = load_config(cfg_file)
    comp = build_components(cfg, config_file=cfg_file, estimator=object())
    assert {f["can_id"] for f in comp.decoder.can_filters()} == {1280, 1281, 1282, 1536, 1537, 1538, 1539}
    torque_src = next(s for s in comp.decoder.frames.values() if s.name == "Motor_Torques")
    assert torque_src.period_s == pytest.approx(0.02) and torque_src.inputs == Input.TORQUE
    assert next(s for s in comp.decoder.frames.values() if s.name == "Body_Motion").counter == "MsgCounter"
    asm = comp.assembler(Health())
    db = load_dbc(DATA / "other_car.dbc")

    # the same physical values through trfcd's own DBC, for comparison
    ref_asm = CycleAssembler(InputDecoder(load_dbc()))
    gen = FrameGen()
    samples, ref = [], []
    for k in range(40):
        v = values_at(k)
        for m in _car_frames(db, k, v, counter=k % 16):
            samples += asm.feed(m)
        for m in gen.cycle(k):
            ref += ref_asm.feed(m)
    samples += asm.flush()
    assert len(samples) == len(ref) == 40
    assert asm.health.bad_frames["unknown_id"] == 40 and asm.health.bad_frames["counter"] == 0
    tol = {"accel": 0.002, "gyro": 2e-4, "velocity": 0.005, "omega": 0.011, "delta": 1e-4, "hz": 1e-5}
    for k in range(5, 40):
        s, r = samples[k], ref[k]
        assert s.stale == 0  # the 20 ms torque message is not stale at 3 of its own periods
        for name, atol in tol.items():
            np.testing.assert_allclose(getattr(s, name), getattr(r, name), atol=atol, err_msg=name)
        # the 20 ms torque frame comes after the 10 ms ones have closed cycle k (even): it is held from then on
        np.testing.assert_allclose(s.torque, ref[k - 1 if k % 2 else k - 2].torque, atol=0.2)
    # physical values, e.g. a 0.03 rad left steer and the ride-height sign flip
    assert samples[0].delta[0] == pytest.approx(values_at(0)["delta_fl"], abs=1e-4)
    assert samples[0].hz[0] == pytest.approx(values_at(0)["hz_fl"], abs=1e-5)
    assert set(SIGNAL_INDEX) == set(cfg.inputs.mapping)


def test_mapping_to_missing_signal_names_the_key(tmp_path):
    text = (DATA / "other_car_trfcd.toml").read_text().replace('signal = "YawRate"', 'signal = "Yaw_Rate"')
    (tmp_path / "other_car.dbc").write_text((DATA / "other_car.dbc").read_text())
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=r"inputs\.mapping\.r: signal 'Yaw_Rate'") as e:
        build_components(load_config(f), config_file=f, estimator=object())
    assert str(e.value).startswith(f"{f}: ")  # the line names the config file the key is in
    # without a mapping, trfcd's names are looked up in the car's DBC and are missing there
    g = tmp_path / "d.toml"
    g.write_text('[inputs]\ndbc = "other_car.dbc"\n')
    with pytest.raises(ConfigError, match=r"inputs\.mapping\.ax: message 'IMU_Accel'"):
        build_components(load_config(g), config_file=g, estimator=object())
