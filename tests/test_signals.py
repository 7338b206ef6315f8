"""The real daemon as an OS process: sd_notify sequence, SIGTERM/SIGINT clean exit within 1 s, SIGKILL -> last will.

Transport and observers: tests/opsharness.py (python-can-remote on 127.0.0.1, a mosquitto broker from conftest).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import signal
import time

import cantools
import numpy as np
import pytest

from tests.opsharness import (
    LATE_SHARE_MAX,
    TRFC_IDS,
    TRFC_STATUS_ID,
    Feeder,
    Subscriber,
    check_mu_message,
    retained,
)
from trfcd.config import DEFAULT_DBC_FILE

READY_TIMEOUT_S = 20.0  # imports + model load on a loaded 2-core machine
N_FED = 200  # 2 s: longer than the daemon's first periodic STATUS= (2 s after start)


_DB = cantools.database.load_file(str(DEFAULT_DBC_FILE))


def _decode(arb_id: int, data: bytes) -> dict:
    return _DB.get_message_by_frame_id(arb_id).decode(data, decode_choices=False)


def _decode_status(data: bytes) -> dict:
    return _decode(TRFC_STATUS_ID, data)


async def _wait(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def test_daemon_run_sdnotify_mqtt_sigterm(ops, broker):
    """A normal run: READY, frames in and out, estimates and health on MQTT, then SIGTERM."""
    sig = signal.SIGTERM
    d = ops.daemon(mqtt_url=broker.url + "/ops")
    try:
        t_ready = await asyncio.to_thread(ops.notify.wait_for, "READY=1", READY_TIMEOUT_S)
    except AssertionError:
        raise AssertionError(f"daemon never READY; stderr:\n{d.stderr()[-3000:]}") from None
    async with Subscriber(broker.port, prefix="ops") as sub:
        await _wait(lambda: sub.on("status")[-1:] == [b"online"], 5, "retained online")
        feeder = Feeder(ops.server, n_cycles=N_FED)
        feeder.start()
        await asyncio.to_thread(feeder.join, 10)
        assert feeder.error is None and feeder.cycles_sent == N_FED
        await _wait(lambda: len(ops.listener.of(TRFC_IDS[0])) >= N_FED, 3, "all TRFC_FL frames")
        await asyncio.sleep(0.1)
        n_before_stop = len(ops.listener.frames)
        t_sig = time.monotonic()
        d.signal(sig)
        rc = await asyncio.to_thread(d.wait, 5)
        exit_s = time.monotonic() - t_sig
        await _wait(lambda: sub.on("status")[-1:] == [b"offline"], 2, "offline on MQTT")
        health_msgs = sub.on("health")
        mus = [json.loads(p) for p in sub.on("mu")]

    assert rc == 0, d.stderr()[-2000:]
    print(f"{sig.name}: exit {exit_s * 1e3:.0f} ms after the signal")
    assert exit_s < 1.0, f"exit took {exit_s:.3f} s"
    assert "Traceback" not in d.stderr()

    # sd_notify: READY=1 first, then WATCHDOG=1 (every WATCHDOG_USEC/2 = 0.2 s), STATUS= lines, STOPPING=1 last
    fields = ops.notify.fields()
    assert fields.index("READY=1") == 0
    watchdogs = [t for t, lines in ops.notify.messages if "WATCHDOG=1" in lines]
    assert len(watchdogs) >= 8 and watchdogs[0] > t_ready  # 0.2 s interval
    gaps = [b - a for a, b in itertools.pairwise(watchdogs)]
    assert max(gaps) < 0.4  # never missed the 0.4 s watchdog
    t_stopping = ops.notify.wait_for("STOPPING=1", 0.1)
    periodic = [ln for t, lines in ops.notify.messages if t < t_stopping and "READY=1" not in lines for ln in lines]
    assert any(ln.startswith("STATUS=") and "cycles" in ln for ln in periodic), fields  # a summary while running
    assert t_sig <= t_stopping <= t_sig + 1.0
    assert all(t <= t_stopping for t, lines in ops.notify.messages if "WATCHDOG=1" in lines)

    # the health published at shutdown: every fed cycle assembled, none dropped; after the feed stopped, the
    # wall-clock timer closed the silent cycles. Every cycle sent its four TRFC frames, counters unbroken.
    health = json.loads(health_msgs[-1])
    assert health["state"] == "stopping"
    # Every fed cycle was assembled and sent. A feeder stall over the daemon's 50 ms silence timeout (a loaded
    # 2-core machine) lets the wall-clock timer close a fed cycle early: it still goes out, counted as a timer cycle.
    assert health["cycles"] >= N_FED
    assert N_FED - N_FED // 100 <= health["cycles"] - health["timer_cycles"] <= N_FED
    # none lost: a late cycle (> 10 ms frame in -> frames out on this loaded 2-core machine) is counted apart
    assert health["dropped_cycles"] == health["late_cycles"] <= LATE_SHARE_MAX * N_FED
    assert health["queue_drops"] == 0 and health["bad_frames"] == 0
    for arb in TRFC_IDS:
        frames = [_decode(arb, data) for data in ops.listener.of(arb)]
        assert len(frames) == health["cycles"], arb
        assert all((b["counter"] - a["counter"]) % 16 == 1 for a, b in itertools.pairwise(frames))
    tail = [data for arb, data, _ in ops.listener.frames[n_before_stop:] if arb == TRFC_STATUS_ID]
    assert tail, "no TRFC_Status after the signal"
    assert _decode_status(tail[-1])["daemon_state"] == 3  # STOPPING

    assert await retained(broker.port, "ops/status") == b"offline"

    # <prefix>/mu: one JSON object per 0.1 s of bus time (default 10 Hz), every wheel's fields
    t0 = feeder.gen.t0
    fed = [m for m in mus if m["time"] < t0 + N_FED * 0.01 - 1e-6]
    assert len(fed) == N_FED // 10
    assert fed[0]["time"] == pytest.approx(t0, abs=1e-3)
    assert np.allclose(np.diff([m["time"] for m in mus]), 0.1, atol=1e-3)
    for m in mus:
        check_mu_message(m)
    for key in ("cycles", "stale_inputs", "bad_frames", "queue_drops", "reconnects", "mqtt_queue_drops",
                "mqtt_reconnects"):  # fmt: skip
        assert isinstance(health[key], int), key
    assert health["mqtt_queue_drops"] == 0


async def test_sigkill_publishes_last_will(ops, broker):
    d = ops.daemon(mqtt_url=broker.url + "/kill", config_text="[mqtt]\nkeepalive_s = 5\n")
    await asyncio.to_thread(ops.notify.wait_for, "READY=1", READY_TIMEOUT_S)
    await _wait(lambda: True, 0, "")
    deadline = time.monotonic() + 5
    while await retained(broker.port, "kill/status", timeout_s=0.3) != b"online":
        assert time.monotonic() < deadline, "never online"
    d.signal(signal.SIGKILL)
    await asyncio.to_thread(d.wait, 5)
    t_kill = time.monotonic()
    # no clean stop: the broker notices the closed TCP connection and publishes the will (retained)
    while await retained(broker.port, "kill/status", timeout_s=0.3) != b"offline":
        assert time.monotonic() - t_kill < 5, "no last will after SIGKILL"
    assert "STOPPING=1" not in ops.notify.fields()


async def test_sigint_while_frames_flow(ops):
    """Ctrl-C in a terminal, with traffic still arriving: exit 0 within 1 s, STOPPING=1, no traceback."""
    d = ops.daemon()
    await asyncio.to_thread(ops.notify.wait_for, "READY=1", READY_TIMEOUT_S)
    feeder = Feeder(ops.server, n_cycles=300)
    feeder.start()
    await asyncio.sleep(0.5)
    t_sig = time.monotonic()
    d.signal(signal.SIGINT)
    rc = await asyncio.to_thread(d.wait, 5)
    exit_s = time.monotonic() - t_sig
    feeder.stop_event.set()
    await asyncio.to_thread(feeder.join, 5)
    print(f"SIGINT: exit {exit_s * 1e3:.0f} ms after the signal")
    assert rc == 0 and exit_s < 1.0, (rc, exit_s, d.stderr()[-2000:])
    assert "Traceback" not in d.stderr()
    assert "STOPPING=1" in ops.notify.fields()
    status = [data for arb, data, _ in ops.listener.frames if arb == TRFC_STATUS_ID]
    assert _decode_status(status[-1])["daemon_state"] == 3
