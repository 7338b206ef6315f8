"""Replay: the same frames give exactly the live estimates; broken lines are skipped and counted; the CLI writes
the DESIGN.md CSV, a candump log of the output frames, the RMS against truth and a plot; --realtime pacing."""

from __future__ import annotations

import asyncio
import csv
import gzip
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from sim_bridge.frames import iter_frames, write_truth_csv
from tests.daemon_helpers import components, run_live, short_drive
from trfcd.cli import main as trfcd_main
from trfcd.config import DEFAULT_DBC_FILE
from trfcd.errors import TrfcdError
from trfcd.io.codec import check_crc
from trfcd.io.outputs import CSV_COLUMNS
from trfcd.replay import iter_log, play_realtime, replay


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    result = short_drive(seconds=4.0, mu=0.7, speed_m_s=12.0, seed=9)
    log = d / "drive.log"
    writer = can.Logger(str(log))
    for m in iter_frames(result):
        m.channel = "vcan0"
        writer.on_message_received(m)
    writer.stop()
    truth = d / "truth.csv"
    write_truth_csv(result, truth)
    return result, log, truth


def _arrays(estimates):
    return {
        k: np.array([getattr(e, k) for e in estimates], dtype=float)
        for k in ("t", "mu", "status", "confidence", "mu_nls", "mu_tdnn", "fy", "fz", "alpha")
    }


async def test_replay_equals_live_on_the_same_frames(recorded):
    result, log, _ = recorded
    frames = list(iter_log(log))  # exactly the logged frames, as a live bus would deliver them
    # the wall-clock timer only matters on a silent bus; a long timeout keeps a loaded CI machine's pauses from
    # closing a cycle early in this comparison (the timer path is tested in test_faults)
    live = await run_live(frames, speed=10.0, silent_timeout_s=2.0)
    off = replay(log, components())
    a, b = _arrays(live.estimates), _arrays(off.estimates)
    assert len(live.estimates) == len(off.estimates) == result.n
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert off.health.cycles == live.daemon.health.cycles


def test_broken_lines_are_skipped_counted_and_lose_no_cycle(recorded, tmp_path):
    _, log, _ = recorded
    lines = log.read_text().splitlines()
    junk = [
        "garbage",
        "(1700000000.5) vcan0 12G#00",
        "(17000.0) vcan0 100#0011223",
        "(x) vcan0 100#00",
        "",
        "(1700000000.5) vcan0 100##F",  # FD flags python-can cannot parse: it used to end the whole replay
    ]
    bad_lines = []
    out = []
    for i, line in enumerate(lines):
        out.append(line)
        if i % 500 == 250:
            out.append(junk[(i // 500) % len(junk)])
            if junk[(i // 500) % len(junk)]:
                bad_lines.append(len(out))
    broken = tmp_path / "broken.log.gz"
    with gzip.open(broken, "wt") as fh:
        fh.write("\n".join(out) + "\n")
    clean = replay(log, components())
    res = replay(broken, components())
    assert res.stats.broken == len(bad_lines) > 3
    assert [n for n, _ in res.stats.broken_examples] == bad_lines[:5]
    assert len(res.estimates) == len(clean.estimates)
    for key, arr in _arrays(res.estimates).items():
        np.testing.assert_array_equal(arr, _arrays(clean.estimates)[key], err_msg=key)


def test_the_reader_process_changes_nothing(recorded, tmp_path):
    """A replay read in a second process gives the estimates, output frames and counts of one process, on a log
    with broken lines, foreign IDs, an IMU outage (stale inputs) and a jump in time."""
    _, log, _ = recorded
    out = []
    for i, line in enumerate(log.read_text().splitlines()):
        ts, rest = line.split(" ", 1)
        t = float(ts.strip("()"))
        if 900 <= i < 1300 and " 100#" in rest:
            continue  # about 0.6 s without IMU_Accel
        if i >= 2000:
            t -= 3.0  # the clock jumps back
        out.append(f"({t:.6f}) {rest}")
        if i % 300 == 7:
            out.append(f"({t:.6f}) vcan0 7FF#0011")  # not an input
        if i % 700 == 11:
            out.append("garbage")
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(out) + "\n")
    one = replay(bad, components(), reader_process=False, log_out=tmp_path / "one.log")
    two = replay(bad, components(), reader_process=True, log_out=tmp_path / "two.log")
    assert len(one.estimates) == len(two.estimates) > 0
    for key, arr in _arrays(one.estimates).items():
        np.testing.assert_array_equal(_arrays(two.estimates)[key], arr, err_msg=key)
    assert (tmp_path / "one.log").read_bytes() == (tmp_path / "two.log").read_bytes()  # TRFC_Status included
    h1, h2 = one.health.as_dict(), two.health.as_dict()
    for h in (h1, h2):
        h.pop("uptime_s")
    assert h1 == h2
    assert h1["bad_frames_by_cause"]["unknown_id"] >= 10 and h1["stale_inputs"] >= 1 and h1["time_jumps"]
    assert (one.stats.frames, one.stats.broken, one.stats.broken_examples) == (
        two.stats.frames,
        two.stats.broken,
        two.stats.broken_examples,
    )
    assert one.stats.broken >= 3


def test_a_reader_process_that_dies_is_a_clear_error(recorded, monkeypatch, tmp_path):
    """The reader's failure reaches the caller as one TrfcdError with its cause, not a hang."""
    _, log, _ = recorded
    odd = tmp_path / "drive.xyz"  # a format python-can cannot read: the same one-line message either way
    odd.write_text("hello\n")
    messages = []
    for two in (False, True):
        with pytest.raises(TrfcdError) as err:
            replay(odd, components(), reader_process=two)
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "cannot read log" in messages[0]
    import trfcd.replay as rp

    def broken_iter(path, stats):
        yield from ()
        raise OSError("disk went away")

    monkeypatch.setattr(rp, "iter_log", broken_iter)
    with pytest.raises(TrfcdError, match="disk went away"):
        replay(log, components(), reader_process=True)
    monkeypatch.setattr(rp, "_read_stage", lambda *args: os._exit(3))  # killed without a word
    with pytest.raises(TrfcdError, match="ended without a result"):
        replay(log, components(), reader_process=True)


def test_the_reader_process_ends_when_the_replay_is_killed(recorded, tmp_path):
    """A replay killed outright (SIGTERM, no clean-up) leaves no reader behind blocked on a full pipe."""
    _, log, _ = recorded
    lines = log.read_text().splitlines()
    t_first = float(lines[0].split(" ", 1)[0].strip("()"))
    span = float(lines[-1].split(" ", 1)[0].strip("()")) - t_first + 0.01
    long_log = tmp_path / "long.log"
    with long_log.open("w") as fh:  # the drive 60 times over, end to end: a few seconds of replay
        for k in range(60):
            for line in lines:
                ts, rest = line.split(" ", 1)
                fh.write(f"({float(ts.strip('()')) + k * span:.6f}) {rest}\n")
    proc = subprocess.Popen([sys.executable, "-m", "trfcd", "replay", str(long_log)], stdout=subprocess.DEVNULL)
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    deadline = time.monotonic() + 30
    kids: list[int] = []
    while not kids and time.monotonic() < deadline and proc.poll() is None:
        kids = [int(k) for k in children.read_text().split()] if children.exists() else []
        time.sleep(0.05)
    assert kids, "the replay started no reader process"
    time.sleep(0.5)
    proc.kill()
    proc.wait(10)
    deadline = time.monotonic() + 10
    while not _gone(kids[0]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _gone(kids[0]), "the reader outlived the replay"


def _gone(pid: int) -> bool:
    """The process has exited (no /proc entry, or a zombie waiting for init to reap it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return True
    return state in ("Z", "X")


def test_replay_cli_outputs(recorded, tmp_path, capsys):
    result, log, truth = recorded
    est, out_log, fig = tmp_path / "est.csv", tmp_path / "out.log", tmp_path / "fig.png"
    code = trfcd_main(["replay", str(log), "--out", str(est), "--log-out", str(out_log), "--truth", str(truth),
                       "--plot", str(fig)])  # fmt: skip
    text = capsys.readouterr().out
    assert code == 0
    assert "RMS mu error" in text and "x real time" in text
    with est.open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) - 1 == result.n
    assert float(rows[1][0]) == pytest.approx(result.t[0], abs=1e-6)
    assert {r[2] for r in rows[1:]} <= {"INIT", "TDNN", "NLS_FALLBACK", "HOLD_LOW_EXCITATION", "STALE_INPUT", "FAULT"}
    # the output log: python-can reads it, every frame has a good CRC, cantools decodes it
    frames = list(can.LogReader(str(out_log)))
    assert sum(f.arbitration_id == 0x300 for f in frames) == result.n
    assert sum(f.arbitration_id == 0x310 for f in frames) == result.n // 10
    assert all(check_crc(f.data) for f in frames)
    dec = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(DEFAULT_DBC_FILE)],
        input="\n".join(out_log.read_text().splitlines()[:10]),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert dec.returncode == 0 and "TRFC_FL(" in dec.stdout and "mu:" in dec.stdout
    assert fig.stat().st_size > 10_000


def test_missing_log_is_one_line_error(tmp_path, capsys):
    assert trfcd_main(["replay", str(tmp_path / "nope.log")]) == 2
    assert "log file not found" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--out", "{log}"], "is the log, which this command reads"),
        (["--log-out", "{log}"], "is the log, which this command reads"),
        (["--truth", "{truth}", "--out", "{truth}"], "is --truth, which this command reads"),
        (["--out", "{dir}"], "is a directory"),
        (["--out", "{tmp}/a.csv", "--log-out", "{tmp}/a.csv"], "also given to --out"),
        (["--log-out", "{tmp}/out.xyz"], "not a log format python-can writes"),
        (["--plot", "{tmp}/mu.txt"], "the plot is written as"),
        (["--truth", "{tmp}/none.csv"], "--truth"),
    ],
)
def test_bad_output_paths_are_refused_before_the_replay(recorded, tmp_path, capsys, flags, message):
    """An output that would overwrite an input, or could not be written, is a one-line error before any work,
    and the log is left as it was."""
    _, log, truth = recorded
    before = log.read_bytes()
    (tmp_path / "adir").mkdir()
    args = [f.format(log=log, truth=truth, dir=tmp_path / "adir", tmp=tmp_path) for f in flags]
    assert trfcd_main(["replay", str(log), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert log.read_bytes() == before


async def test_realtime_playback_is_paced_and_does_not_block_the_loop(recorded, tmp_path):
    _, log, _ = recorded
    short = tmp_path / "short.log"
    short.write_text("\n".join(log.read_text().splitlines()[:210]) + "\n")  # 30 cycles = 0.3 s
    rx = can.Bus(interface="virtual", channel="replay-rt")
    tx = can.Bus(interface="virtual", channel="replay-rt")
    ticks = 0

    async def ticker():
        nonlocal ticks
        while True:
            await asyncio.sleep(0.01)
            ticks += 1

    t = asyncio.create_task(ticker())
    t0 = time.perf_counter()
    sent, stats = await play_realtime(str(short), tx)
    wall = time.perf_counter() - t0
    t.cancel()
    got = []
    while (m := rx.recv(0)) is not None:
        got.append(m)
    rx.shutdown()
    tx.shutdown()
    assert sent == len(got) == 210 and stats.broken == 0
    assert 0.27 <= wall < 2.0  # paced by the log's 0.29 s of timestamps
    assert ticks >= 10  # the event loop kept running meanwhile


def test_a_log_that_cannot_be_read_to_its_end_exits_1(recorded, tmp_path, capsys):
    """A truncated .gz keeps the frames before the cut (written to --out), warns, and exits 1; so does a log with no
    frames at all."""
    _, log, _ = recorded
    gz = tmp_path / "cut.log.gz"
    data = gzip.compress(log.read_bytes())
    gz.write_bytes(data[: len(data) // 2])
    out = tmp_path / "est.csv"
    assert trfcd_main(["replay", str(gz), "--out", str(out)]) == 1
    text = capsys.readouterr().out
    assert "warning:" in text and "read error after" in text
    assert sum(1 for _ in out.open()) > 100  # the cycles before the cut were kept
    empty = tmp_path / "empty.log"
    empty.write_text("# nothing here\n")
    assert trfcd_main(["replay", str(empty)]) == 1
    assert "no frames could be read" in capsys.readouterr().out


def test_replay_prints_the_straight_running_checks_it_has(tmp_path, capsys):
    import dataclasses

    from sim_bridge.cli import record
    from sim_bridge.scenario import load_scenario
    from trfcd.estimation.types import Input

    sc = dataclasses.replace(load_scenario("straight_line"), duration_s=62.0, speed_m_s=20.0, seed=3)
    for without, lines in ((0, ("yaw", "offsets", "radii of 0.25")), (int(Input.GNSS_VELOCITY), ("offsets",))):
        log = tmp_path / f"s{without}.log"
        record(sc, None, log, None, progress=False, without=without)
        assert trfcd_main(["replay", str(log)]) == 0
        said = [x for x in capsys.readouterr().out.splitlines() if x.startswith("straight running 60 s")]
        # with the GNSS/INS: the unit's yaw, the steer offsets and the rolling radii; without it the offsets alone
        assert len(said) == len(lines) and all(w in x for w, x in zip(lines, said)), said


def test_replay_prints_the_failed_signals_it_caught(tmp_path, capsys):
    import dataclasses

    import numpy as np

    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(dataclasses.replace(load_scenario("sine_steer"), duration_s=10.0))
    sig = dict(res.signals)
    sig["omega_fl"] = np.where(np.arange(len(sig["omega_fl"])) >= 500, 0.0, sig["omega_fl"])  # fl's sensor: 0
    sig["u"] = np.where(np.arange(len(sig["u"])) >= 700, 0.0, sig["u"])  # and the GNSS/INS u from 7 s on
    assert trfcd_main(["replay", str(_log_of(res, sig, tmp_path / "failed.log"))]) == 0
    said = capsys.readouterr().out
    assert "wheel speeds rejected as no wheel's (episodes): fl 1 / fr 0 / rl 0 / rr 0" in said
    assert "GNSS/INS velocity ignored as contradicting the wheel speeds (episodes): 1" in said
    assert "bad frames: none; stale cycles 0" in said  # in range and on time: nothing the bus layer can see


def test_replay_prints_the_steering_angles_it_rejected_and_the_radii_it_read(tmp_path, capsys):
    import dataclasses

    import numpy as np

    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(dataclasses.replace(load_scenario("sine_steer"), duration_s=10.0))
    sig = dict(res.signals)
    k = np.arange(len(sig["delta_fl"]))
    for name in ("delta_fl", "delta_fr"):  # both front angles read 0 from 5 s on
        sig[name] = np.where(k >= 500, 0.0, sig[name])
    sig["delta_fl"] = np.where(k == 300, 0.5, sig["delta_fl"])  # and fl's spikes to 0.5 rad once, at 3 s
    sig["omega_fr"] = np.asarray(sig["omega_fr"]) * 1.075  # and fr rolls on a spare 7 % small
    assert trfcd_main(["replay", str(_log_of(res, sig, tmp_path / "steer.log"))]) == 0
    said = capsys.readouterr().out
    assert (
        "front road-wheel angles rejected as contradicting the front axle's force or each other (episodes): 1" in said
    )
    assert "road-wheel angle readings held as jumps no rack makes (cycles): 1" in said
    assert "rolling radii read from free rolling (times): fl 0 / fr 1 / rl 0 / rr 0" in said
    assert "bad frames: none; stale cycles 0" in said


def _log_of(res, signals: dict, path):
    """A candump-style log of a simulated drive `res` with its signals replaced by `signals`; returns its path."""
    import dataclasses

    import can

    from sim_bridge.frames import iter_frames

    with can.Logger(str(path)) as out:
        for m in iter_frames(dataclasses.replace(res, signals=signals)):
            out.on_message_received(m)
    return path


def test_replay_prints_the_imu_it_rejected(tmp_path, capsys):
    import dataclasses

    import numpy as np

    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(dataclasses.replace(load_scenario("sine_steer"), duration_s=8.0))
    sig = dict(res.signals)
    sig["ay"] = np.where(np.arange(len(sig["ay"])) >= 500, 0.0, sig["ay"])  # a_y reads 0 from 5 s on
    assert trfcd_main(["replay", str(_log_of(res, sig, tmp_path / "imu.log"))]) == 0
    said = capsys.readouterr().out
    assert "IMU rejected as contradicting the wheels' yaw rate or the velocity's change (episodes): 1" in said
    assert "bad frames: none; stale cycles 0" in said
