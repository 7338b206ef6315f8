"""sim_bridge API: scenarios, frames, truth CSV, CLI errors and reproducibility."""

from __future__ import annotations

import csv
import dataclasses
import subprocess
import sys

import can
import numpy as np
import pytest

from sim_bridge.dbc import INPUT_MESSAGES, load_db
from sim_bridge.frames import TRUTH_COLUMNS, iter_frames, samples, write_truth_csv
from sim_bridge.scenario import list_scenarios, load_scenario, scenario_from_dict
from sim_bridge.simulate import simulate, simulate_batch
from trfcd.errors import ConfigError

PAPER = ("ramp_steer", "constant_steer_case1", "constant_steer_case2")
SHIPPED = (*PAPER, "sine_steer", "double_lane_change", "slalom", "straight_line", "constant_steer_case1_right")


def short(name: str, duration_s: float = 1.0, **changes) -> object:
    return dataclasses.replace(load_scenario(name), duration_s=duration_s, **changes)


def test_shipped_scenarios_load():
    names = list_scenarios()
    for name in SHIPPED:
        assert name in names
        sc = load_scenario(name)
        assert sc.duration_s > 0 and sc.speed_m_s > 0


def test_simresult_shapes_and_clock():
    r = simulate(short("constant_steer_case2", 0.5))
    assert r.n == 50
    assert r.t[0] == pytest.approx(1700000000.0)
    assert np.allclose(np.diff(r.t), 0.01, rtol=0, atol=1e-6)
    for key in ("mu", "fx", "fy", "fz", "alpha"):
        assert r.truth[key].shape == (50, 4)
    for key in ("u", "v", "r", "p", "q", "w"):
        assert r.truth[key].shape == (50,)
    for name in ("ax", "ay", "az", "p", "q", "r", "u", "v", "w", "omega_fl", "delta_rr", "hz_rl", "torque_rr"):
        assert r.signals[name].shape == (50,)


def test_frames_decode_to_signals_with_counters():
    r = simulate(short("constant_steer_case1", 0.2))
    db = load_db()
    frames = list(iter_frames(r))
    assert len(frames) == 7 * r.n
    ids = [db.get_message_by_name(n).frame_id for n in INPUT_MESSAGES]
    assert [f.arbitration_id for f in frames[:7]] == ids
    assert frames[1].timestamp - frames[0].timestamp == pytest.approx(50e-6, abs=1e-6)
    assert frames[7].timestamp - frames[0].timestamp == pytest.approx(0.01, abs=1e-6)
    for k in (0, 5, 17):
        for i, name in enumerate(INPUT_MESSAGES):
            msg = frames[7 * k + i]
            decoded = db.decode_message(msg.arbitration_id, msg.data)
            for sig, val in decoded.items():
                if sig == "counter":
                    assert val == k % 16
                else:
                    assert val == pytest.approx(r.signals[sig][k], abs=1e-9), (name, sig)


def test_samples_match_signals():
    r = simulate(short("sine_steer", 0.3))
    ss = samples(r)
    assert len(ss) == r.n
    assert ss[3].t == r.t[3]
    assert ss[3].accel[2] == r.signals["az"][3]
    assert ss[3].delta[1] == r.signals["delta_fr"][3]
    assert ss[3].stale == 0


def test_truth_csv(tmp_path):
    r = simulate(short("constant_steer_case2", 0.2))
    path = tmp_path / "x_truth.csv"
    write_truth_csv(r, path)
    with path.open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == TRUTH_COLUMNS
    assert len(rows) == r.n + 1
    assert float(rows[1][0]) == pytest.approx(r.t[0])
    assert float(rows[1][TRUTH_COLUMNS.index("fz_fr")]) == pytest.approx(r.truth["fz"][0, 1], rel=1e-5)


def test_same_seed_same_bytes_different_seed_differs():
    sc = short("sine_steer", 2.0)
    a = [bytes(m.data) for m in iter_frames(simulate(sc))]
    b = [bytes(m.data) for m in iter_frames(simulate(sc))]
    c = [bytes(m.data) for m in iter_frames(simulate(dataclasses.replace(sc, seed=sc.seed + 1)))]
    assert a == b
    assert a != c


def test_noise_scale_zero_is_truth_up_to_dbc_resolution():
    r = simulate(short("constant_steer_case1", 0.5, noise_scale=0.0))
    assert np.max(np.abs(r.signals["r"] - r.truth["r"])) <= 0.0001 + 1e-12
    assert np.max(np.abs(r.signals["omega_fl"] - r.truth["omega"][:, 0])) <= 0.005 + 1e-12
    r1 = simulate(short("constant_steer_case1", 0.5, noise_scale=1.0))
    assert np.std(r1.signals["r"] - r1.truth["r"]) > 5e-4


def test_batch_equals_single():
    scs = [short("constant_steer_case2", 0.3), short("slalom", 0.4)]
    batch = simulate_batch(scs)
    for sc, res in zip(scs, batch):
        single = simulate(sc)
        assert np.array_equal(single.signals["ay"], res.signals["ay"])


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("duration_s = 1.0\nspeed_m_s = 10.0\nbogus = 3\n", "bogus"),
        ("duration_s = 1.0\nspeed_m_s = 'fast'\n", "speed_m_s"),
        ("duration_s = 1.0\nspeed_m_s = 10.0\n[vehicle.body]\nmass_kgg = 1.0\n", "vehicle.body.mass_kgg"),
        ("duration_s = 1.0\nspeed_m_s = 10.0\n[steering]\ntype = 'zigzag'\n", "steering.type"),
        ("duration_s = 1.0\nspeed_m_s = 10.0\n[mu]\nfl = [[0.0, 0.5]]\nxx = 1\n", "mu.xx"),
        ("duration_s = 1.0\nspeed_m_s = 10.0\n[mu]\nall = [[0.0, -0.5]]\n", "mu.all[0]"),
        (
            "duration_s = 1.0\nspeed_m_s = 10.0\n[steering]\ntype = 'ramp'\nstart_s = 2.0\nend_s = 1.0\n",
            "steering.end_s",
        ),
    ],
)
def test_bad_scenario_names_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert str(path) in msg and key in msg and "\n" not in msg


def test_cli_bad_scenario_exits_2_with_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("duration_s = 1.0\nspeed_m_s = 10.0\n[vehicle.body]\nmass_kg = 'heavy'\n")
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.cli", "record", str(path), "--log", str(tmp_path / "x.log")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "bad.toml" in lines[0] and "vehicle.body.mass_kg" in lines[0]


def test_record_writes_candump_log_readable_by_python_can(tmp_path):
    from sim_bridge.cli import main

    log_path, truth_path = tmp_path / "x.log", tmp_path / "x_truth.csv"
    sc_path = tmp_path / "s.toml"
    sc_path.write_text(
        "duration_s = 0.3\nspeed_m_s = 12.0\nseed = 3\n[steering]\ntype = 'constant'\nvalue = -2.0\n[mu]\nall = 0.7\n"
    )
    assert main(["record", str(sc_path), "--log", str(log_path), "--truth", str(truth_path), "-q"]) == 0
    msgs = list(can.CanutilsLogReader(str(log_path)))
    assert len(msgs) == 7 * 30
    assert msgs[0].timestamp == pytest.approx(1700000000.0)
    assert truth_path.read_text().startswith("t,mu_fl,fx_fl")


def test_record_refuses_outputs_it_cannot_write_before_simulating(tmp_path, capsys):
    """--log naming the scenario file, a directory, or a format python-can cannot write: one line, exit 2, the
    scenario file untouched; and a scenario whose settle_s would not fit in memory is refused."""
    from sim_bridge.cli import main

    sc_path = tmp_path / "s.toml"
    text = "duration_s = 0.3\nspeed_m_s = 12.0\n[steering]\ntype = 'constant'\nvalue = -2.0\n[mu]\nall = 0.7\n"
    sc_path.write_text(text)
    for log, word in ((sc_path, "is the scenario"), (tmp_path, "is a directory"), (tmp_path / "x.xyz", "not a log")):
        assert main(["record", str(sc_path), "--log", str(log), "-q"]) == 2
        err = capsys.readouterr().err.strip()
        assert word in err and len(err.splitlines()) == 1
    assert sc_path.read_text() == text
    sc_path.write_text("settle_s = 1e9\n" + text)
    assert main(["record", str(sc_path), "--log", str(tmp_path / "x.log"), "-q"]) == 2
    assert "settle_s: must be in [0, 600]" in capsys.readouterr().err


def test_scenario_from_dict_roundtrip():
    sc = scenario_from_dict(
        {"duration_s": 2.0, "speed_m_s": 15.0, "mu": {"all": 0.6, "fl": [[0.0, 0.6], [1.0, 0.4]]}}, name="x"
    )
    mu = sc.mu_at(np.array([0.0, 0.99, 1.0, 1.5]))
    assert mu[:, 0].tolist() == [0.6, 0.6, 0.4, 0.4]
    assert mu[:, 1].tolist() == [0.6] * 4


def test_record_gz_log(tmp_path):
    from sim_bridge.cli import record

    sc = short("constant_steer_case2", 0.2)
    record(sc, None, tmp_path / "x.log.gz", None, progress=False)
    msgs = list(can.LogReader(str(tmp_path / "x.log.gz")))
    assert [bytes(m.data) for m in msgs] == [bytes(m.data) for m in iter_frames(simulate(sc))]
