"""sim_bridge.bridge.publish onto an in-process virtual bus, and `sim-bridge run`."""

from __future__ import annotations

import asyncio
import dataclasses
import subprocess
import sys
import uuid

import can
import pytest

from sim_bridge.bridge import publish
from sim_bridge.frames import iter_frames
from sim_bridge.scenario import load_scenario
from sim_bridge.simulate import simulate


def _channel() -> str:
    return f"simtest-{uuid.uuid4().hex[:8]}"


async def test_publish_fast_delivers_every_frame_with_bus_timestamps_and_yields():
    sc = dataclasses.replace(load_scenario("constant_steer_case2"), duration_s=0.5)
    result = simulate(sc)
    ch = _channel()
    with (
        can.Bus(interface="virtual", channel=ch, preserve_timestamps=True) as tx,
        can.Bus(interface="virtual", channel=ch) as rx,
    ):
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0)

        task = asyncio.create_task(ticker())
        sent = await publish(result, tx, speed=None)
        task.cancel()
        got = []
        while (msg := rx.recv(timeout=0)) is not None:
            got.append(msg)
    expected = list(iter_frames(result))
    assert sent == len(expected) == len(got)
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in expected]
    assert got[0].timestamp == pytest.approx(expected[0].timestamp)
    assert ticks >= result.n  # the loop ran other tasks between cycles


async def test_publish_paces_by_simulated_time():
    sc = dataclasses.replace(load_scenario("straight_line"), duration_s=0.4)
    result = simulate(sc)
    ch = _channel()
    loop = asyncio.get_running_loop()
    with can.Bus(interface="virtual", channel=ch, preserve_timestamps=True) as tx:
        t0 = loop.time()
        await publish(result, tx, speed=2.0)
        wall = loop.time() - t0
    # 40 cycles, the last sent 0.39 s of bus time after the first: 0.195 s at 2x
    assert 0.17 <= wall <= 0.6


ARGS = ("--speed", "4")


def test_cli_run_on_virtual_bus(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("duration_s = 0.2\nspeed_m_s = 10.0\n[mu]\nall = 0.8\n")
    proc = subprocess.run(
        [sys.executable, "-m", "sim_bridge.cli", "run", str(path), "--interface", "virtual", "--channel", "x", *ARGS],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "sent 140 frames" in proc.stdout


def test_a_car_without_some_sensors_sends_the_rest_at_their_own_stamps(tmp_path):
    from trfcd.estimation.types import Input

    sc = dataclasses.replace(load_scenario("sine_steer"), duration_s=0.2)
    res = simulate(sc)
    full = list(iter_frames(res))
    lacks = int(Input.GNSS_VELOCITY | Input.SUSPENSION)
    part = list(iter_frames(res, without=lacks))
    gone = {0x102, 0x130}  # GNSS_Velocity, Suspension_Deflection
    kept = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in full if m.arbitration_id not in gone]
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in part] == kept and len(part) == 5 * 20
    # the CLI: a candump log of such a car
    log = tmp_path / "s.log"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_bridge.cli",
            "record",
            "sine_steer",
            "--log",
            str(log),
            "--without",
            "gnss_velocity,suspension",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "15000 frames" in proc.stdout
    ids = {m.arbitration_id for m in can.LogReader(str(log))}
    assert ids == {0x100, 0x101, 0x110, 0x120, 0x140}
    bad = subprocess.run(
        [sys.executable, "-m", "sim_bridge.cli", "record", "sine_steer", "--log", str(log), "--without", "steering"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "not an input the estimator can do without" in bad.stderr
