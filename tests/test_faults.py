"""Faults on a live daemon: a silent sensor, the bus closed under it, malformed frames, a full transmit queue."""

from __future__ import annotations

import asyncio
import logging
import time

import can
import cantools
import numpy as np
import pytest

from sim_bridge.frames import iter_frames
from tests.daemon_helpers import components, run_live, short_drive
from trfcd.config import DEFAULT_DBC_FILE
from trfcd.estimation.types import Input, Status
from trfcd.io.bus import BusSender
from trfcd.io.health import DaemonState, Health
from trfcd.io.pipeline import Pipeline

DB = cantools.database.load_file(str(DEFAULT_DBC_FILE))
GYRO = 0x101


@pytest.fixture(scope="module")
def drive():
    return short_drive(seconds=4.0, mu=0.8, seed=21)


def _k(t: float, t0: float) -> int:
    return round((t - t0) / 0.01)


async def _run_with_zeros(drive, signals: tuple[str, ...], cycles: range):
    """A live daemon fed `drive` with these signals reading 0 over these cycles, their frames on time."""
    import dataclasses

    sig = {**drive.signals}
    for name in signals:
        sig[name] = np.asarray(sig[name], dtype=float).copy()
        sig[name][cycles.start : cycles.stop] = 0.0
    frames = list(iter_frames(dataclasses.replace(drive, signals=sig)))
    return await run_live(frames, speed=10.0, silent_timeout_s=2.0)


def _status_frames(run, t0: float, cycles) -> list[dict]:
    """The TRFC_Status frames (decoded, raw values) sent in the given cycles."""
    return [
        DB.decode_message(0x310, m.data, decode_choices=False)
        for m in run.by_id(0x310)
        if _k(m.timestamp, t0) in cycles
    ]


async def test_silent_sensor_goes_stale_within_3_cycles_then_recovers(drive):
    t0 = drive.t[0]
    silent = range(150, 200)  # IMU_Gyro silent for 0.5 s
    frames = [m for m in iter_frames(drive) if not (m.arbitration_id == GYRO and _k(m.timestamp, t0) in silent)]
    run = await run_live(frames, speed=10.0, silent_timeout_s=2.0)
    status = {}
    for m in run.by_id(0x300):
        status[_k(m.timestamp, t0)] = DB.decode_message(0x300, m.data, decode_choices=False)["status"]
    stale = [k for k in sorted(status) if status[k] == Status.STALE_INPUT and k < drive.n]
    assert stale[0] <= silent[0] + 2  # the 3rd missed cycle at the latest
    assert stale == list(range(stale[0], silent[-1] + 1))  # held all the way through the outage
    assert all(status[k] != Status.STALE_INPUT for k in range(silent[-1] + 1, drive.n))  # resumes, no restart
    assert status[silent[-1] + 10] in (Status.TDNN, Status.NLS_FALLBACK, Status.HOLD_LOW_EXCITATION)
    # all four wheels, and the status frame names the input
    for e in run.estimates[silent[0] + 2 : silent[-1]]:
        assert list(e.status) == [Status.STALE_INPUT] * 4
    during = [
        DB.decode_message(0x310, m.data, decode_choices=False)
        for m in run.by_id(0x310)
        if _k(m.timestamp, t0) in silent
    ]
    assert [x["input_faults"] for x in during[1:]] == [int(Input.IMU_GYRO)] * (len(during) - 1)
    assert [x["daemon_state"] for x in during[1:]] == [2] * (
        len(during) - 1
    )  # DEGRADED while a required input is stale
    assert run.daemon.health.stale_inputs == 1


@pytest.mark.parametrize(
    ("message", "bit"), [("Suspension_Deflection", Input.SUSPENSION), ("GNSS_Velocity", Input.GNSS_VELOCITY)]
)
async def test_a_silent_suspension_or_gnss_degrades_the_daemon_but_not_the_estimates(drive, message, bit):
    t0 = drive.t[0]
    frame_id = DB.get_message_by_name(message).frame_id
    silent = range(150, 250)  # the suspension potentiometers or the GNSS/INS silent for 1 s mid-drive
    frames = [m for m in iter_frames(drive) if not (m.arbitration_id == frame_id and _k(m.timestamp, t0) in silent)]
    run = await run_live(frames, speed=10.0, silent_timeout_s=2.0)
    # the estimator goes on with quasi-static loads, or the wheel speeds' u: no wheel holds for it, the estimates
    # carry the input's bit
    assert not any(Status.STALE_INPUT in e.status for e in run.estimates)
    out = [k for k, e in enumerate(run.estimates) if e.stale & bit]
    assert out and out[0] <= silent[0] + 2 and out[-1] == silent[-1]
    during = [
        DB.decode_message(0x310, m.data, decode_choices=False)
        for m in run.by_id(0x310)
        if _k(m.timestamp, t0) in silent[3:]
    ]
    assert during and all(x["input_faults"] == int(bit) for x in during)
    assert all(x["daemon_state"] == 2 for x in during)  # DEGRADED: the loads or the velocity are coarser meanwhile
    assert run.daemon.health.stale_inputs == 1


async def test_a_wheel_speed_sensor_failing_to_zero_is_rejected_counted_and_shown(drive, caplog):
    import dataclasses

    caplog.set_level(logging.INFO, logger="trfcd.estimation.forces")
    t0 = drive.t[0]
    failed = range(150, 250)  # fl's sensor reads 0 for 1 s mid-turn, its frames still on time: in range, not stale
    omega_fl = np.asarray(drive.signals["omega_fl"], dtype=float).copy()
    omega_fl[failed.start : failed.stop] = 0.0
    broken = dataclasses.replace(drive, signals={**drive.signals, "omega_fl": omega_fl})
    run = await run_live(list(iter_frames(broken)), speed=10.0, silent_timeout_s=2.0)
    clean = await run_live(list(iter_frames(drive)), speed=10.0, silent_timeout_s=2.0)
    bit = int(Input.WHEEL_SPEED)
    flagged = [k for k, e in enumerate(run.estimates) if e.stale & bit]
    assert flagged and flagged[0] <= failed[0] + 2 and flagged[-1] <= failed[-1] + 2 and len(flagged) >= 95
    assert not any(e.stale & bit for e in clean.estimates)  # a healthy sensor is never rejected
    # its spin followed the hub meanwhile: fl's Fy as without the fault (a spin read as 0 is a locked wheel, whose
    # Dugoff prior has no Fy: 1.2 kN off in the sine before the check)
    fy = np.array([e.fy[0] for e in run.estimates[: drive.n]])
    fy_clean = np.array([e.fy[0] for e in clean.estimates[: drive.n]])
    assert np.abs(fy - fy_clean)[failed.start : failed.stop + 50].max() < 100.0
    during = [
        DB.decode_message(0x310, m.data, decode_choices=False)
        for m in run.by_id(0x310)
        if _k(m.timestamp, t0) in failed[3:]
    ]
    # shown in the status frame's input faults, RUNNING: the estimates go on as before
    assert during and all(x["input_faults"] == bit and x["daemon_state"] == 1 for x in during)
    assert run.daemon.health.sensor_checks()["wheel_speed_faults"] == [1, 0, 0, 0]
    said = [r.getMessage() for r in caplog.records if "wheel speed fl" in r.getMessage()]
    assert len(said) >= 2 and "rejected: it reads 0.0 rad/s" in said[0] and "plausible again" in said[1]


async def test_a_gnss_velocity_reading_zero_on_time_is_rejected_and_degrades_the_daemon(drive):
    t0 = drive.t[0]
    failed = range(100, 180)  # the GNSS/INS reads 0 for 0.8 s mid-turn, its frames on time
    run = await _run_with_zeros(drive, ("u", "v", "w"), failed)
    bit = int(Input.GNSS_VELOCITY)
    flagged = [k for k, e in enumerate(run.estimates) if e.stale & bit]
    # caught within 0.1 s; in use again 1.5 s after it reads right (its 10 m/s error fades from the low-pass in
    # 0.5 s, then it must agree for 1 s)
    assert flagged and flagged[0] <= failed[0] + 10 and failed[-1] <= flagged[-1] <= failed[-1] + 160
    assert not any(Status.STALE_INPUT in e.status for e in run.estimates)
    during = _status_frames(run, t0, failed[15:])
    assert during and all(x["input_faults"] == bit and x["daemon_state"] == 2 for x in during)  # DEGRADED
    assert run.daemon.health.sensor_checks()["gnss_velocity_faults"] == 1
    after = run.estimates[failed[-1] + 170 : drive.n]
    assert len(after) > 30 and not any(e.stale & bit for e in after)  # sound again: back in use


async def test_steering_angles_reading_zero_on_time_hold_the_estimate_and_degrade_the_daemon(drive):
    t0 = drive.t[0]
    failed = range(150, 250)  # both front angles read 0 for 1 s mid-turn, their frames on time
    run = await _run_with_zeros(drive, ("delta_fl", "delta_fr"), failed)
    bit = int(Input.STEERING)
    flagged = [k for k, e in enumerate(run.estimates) if e.stale & bit]
    # caught within 0.2 s (the steady turn's front slip has the wrong sign at once, and the check's low-pass is
    # 0.1 s; 0.11 s measured); believed again once right for a second of turning
    assert flagged and flagged[0] <= failed[0] + 20 and failed[-1] + 100 <= flagged[-1] <= failed[-1] + 150
    held = [e for e in run.estimates[flagged[0] : flagged[-1] + 1]]
    assert all((e.status == int(Status.STALE_INPUT)).all() for e in held)  # a required input: every wheel holds
    assert len({float(e.mu[0]) for e in held}) == 1  # one value, the one published a second before
    during = _status_frames(run, t0, failed[15:])
    assert during and all(x["input_faults"] == bit and x["daemon_state"] == 2 for x in during)  # DEGRADED
    assert run.daemon.health.sensor_checks()["steering_faults"] == 1
    after = run.estimates[flagged[-1] + 1 : drive.n]
    assert len(after) > 30 and not any(e.stale & bit for e in after)
    assert all((e.status == int(Status.INIT)).all() for e in after[:45])  # estimating again, from fresh windows


async def test_a_gyro_reading_zero_on_time_holds_the_estimate_and_degrades_the_daemon(drive):
    t0 = drive.t[0]
    failed = range(100, 160)  # the gyro's yaw rate reads 0 for 0.6 s mid-turn, its frames on time
    run = await _run_with_zeros(drive, ("r",), failed)
    bit = int(Input.IMU_GYRO)
    flagged = [k for k, e in enumerate(run.estimates) if e.stale & bit]
    # caught within 0.2 s (the wheels give 0.7 rad/s; the check's low-pass is 0.2 s); believed again once its
    # low-pass has forgotten the failure and it has agreed for a second
    assert flagged and flagged[0] <= failed[0] + 20 and failed[-1] + 100 <= flagged[-1] <= failed[-1] + 200
    held = [e for e in run.estimates[flagged[0] : flagged[-1] + 1]]
    assert all((e.status == int(Status.STALE_INPUT)).all() for e in held)  # a required input: every wheel holds
    during = _status_frames(run, t0, failed[25:])
    assert during and all(x["input_faults"] == bit and x["daemon_state"] == 2 for x in during)  # DEGRADED
    assert run.daemon.health.sensor_checks()["imu_faults"] == 1
    after = run.estimates[flagged[-1] + 1 : drive.n]
    assert len(after) > 30 and not any(e.stale & bit for e in after)
    assert all((e.status == int(Status.INIT)).all() for e in after[:45])  # the observer and windows start over


async def test_a_car_without_gnss_or_suspension_declared_absent_runs_clean(drive):
    from trfcd.config import Config, InputsConfig

    cfg = Config(inputs=InputsConfig(absent=("gnss_velocity", "suspension")))
    gone = {DB.get_message_by_name(n).frame_id for n in ("GNSS_Velocity", "Suspension_Deflection")}
    frames = [m for m in iter_frames(drive) if m.arbitration_id not in gone]  # the car has no such sensors
    run = await run_live(frames, cfg=cfg, speed=10.0, silent_timeout_s=2.0)
    lacks = int(Input.GNSS_VELOCITY | Input.SUSPENSION)
    # the estimator does without them on every cycle, and estimates ...
    assert all(e.stale & lacks == lacks for e in run.estimates)
    assert not any(Status.STALE_INPUT in e.status for e in run.estimates)
    assert any(Status.TDNN in e.status for e in run.estimates)
    # ... but nothing is a fault: no stale input counted, the status frames RUNNING with no input_faults
    assert run.daemon.health.stale_inputs == 0
    status = [DB.decode_message(0x310, m.data, decode_choices=False) for m in run.by_id(0x310)]
    running = [x for x in status if x["daemon_state"] != DaemonState.STOPPING]  # (the last one)
    assert len(running) > 10 and all(x["input_faults"] == 0 and x["daemon_state"] == 1 for x in running)


async def test_bus_closed_mid_run_reconnects(drive):
    t0 = drive.t[0]

    async def close_bus(daemon):
        await asyncio.sleep(0.25)  # about cycle 100 at 4x
        daemon.link.bus.shutdown()  # the interface goes away under the daemon

    # reconnect backoff 0.2 s: the drive (1 s at 4x) goes on well after the bus is back
    run = await run_live(list(iter_frames(drive)), speed=4.0, during=close_bus, tail_s=0.3)
    h = run.daemon.health
    assert h.reconnects == 1
    assert h.bus_errors >= 1  # the receive side's failure is counted, not only the reopen
    assert not h.bus_down
    ks = [_k(e.t, t0) for e in run.estimates]
    assert ks == list(range(len(ks)))  # no cycle lost or duplicated across the outage
    after = [m for m in run.by_id(0x300) if _k(m.timestamp, t0) > 250 and _k(m.timestamp, t0) < drive.n]
    assert len(after) > 100  # mu frames again after the reconnect
    assert DB.decode_message(0x300, after[-1].data)["status"] != Status.STALE_INPUT
    assert any(_k(m.timestamp, t0) > 250 for m in run.by_id(0x310))  # and the status frame


async def test_malformed_frames_are_counted_and_change_nothing(drive):
    clean = list(iter_frames(drive))
    rng = np.random.default_rng(3)
    junk_frames: list[can.Message] = []
    expected = {"dlc": 0, "unknown_id": 0, "error_frame": 0, "range": 0, "remote_frame": 0}
    mixed = []
    for i, m in enumerate(clean):
        mixed.append(m)
        if i % 37 == 5:
            kind = list(expected)[(i // 37) % len(expected)]
            ts = m.timestamp + 1e-6
            if kind == "dlc":
                j = can.Message(timestamp=ts, arbitration_id=0x101, data=bytes(5), is_extended_id=False)
            elif kind == "unknown_id":
                j = can.Message(timestamp=ts, arbitration_id=int(rng.integers(0x400, 0x7FF)), data=bytes(8),
                                is_extended_id=False)  # fmt: skip
            elif kind == "error_frame":
                j = can.Message(timestamp=ts, is_error_frame=True)
            elif kind == "remote_frame":
                j = can.Message(timestamp=ts, arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False)
            else:  # ax = 60 m/s^2, beyond the DBC's +-40
                data = bytearray(8)
                data[0:2] = (30000).to_bytes(2, "little", signed=True)
                j = can.Message(timestamp=ts, arbitration_id=0x100, data=data, is_extended_id=False)
            expected[kind] += 1
            mixed.append(j)
            junk_frames.append(j)
    run = await run_live(mixed, speed=10.0, silent_timeout_s=2.0)
    got = dict(run.daemon.health.bad_frames)
    # unknown IDs and error frames never reach the daemon: it opens the bus with filters for its input IDs
    # (kernel filters on SocketCAN; python-can applies them itself on the virtual bus). The pipeline's own
    # counting of those is covered by test_fuzz.
    assert got == {k: v for k, v in expected.items() if k not in ("unknown_id", "error_frame")}
    assert run.daemon.health.frames_in == len(clean) + expected["dlc"] + expected["range"] + expected["remote_frame"]
    # the estimates are those of the clean traffic, cycle for cycle
    comps = components()
    ref = []
    pipe = Pipeline(comps.assembler(Health()), comps.estimator, [])
    pipe.on_cycle = lambda est, sample: ref.append(est)
    for m in clean:
        pipe.feed(m)
    live = run.estimates[: len(ref)]
    np.testing.assert_array_equal([e.mu for e in live], [e.mu for e in ref])
    np.testing.assert_array_equal([e.status for e in live], [e.status for e in ref])


def test_full_transmit_queue_is_counted_retried_and_never_blocks():
    tx = can.Bus(interface="virtual", channel="txq")
    slow = can.Bus(interface="virtual", channel="txq", rx_queue_size=3)  # a receiver that does not read
    health = Health()
    sender = BusSender(tx, health, retries=2, pending_max=4)
    frames = [can.Message(arbitration_id=0x300 + i % 4, data=bytes(8), is_extended_id=False) for i in range(20)]
    t = time.perf_counter()
    for i in range(0, 20, 4):
        sender.send(frames[i : i + 4])
    assert time.perf_counter() - t < 0.1  # never waits for the queue
    assert health.frames_out == 3 and health.tx_queue_full > 0
    assert health.queue_drops + sender.pending == 20 - 3
    assert sender.pending <= 4
    for _ in range(3):  # the receiver catches up: the pending frames go out on the next sends
        while slow.recv(0) is not None:
            pass
        sender.send([])
    assert sender.pending == 0 and health.frames_out == 3 + 4
    tx.shutdown()
    slow.shutdown()


def test_a_failing_checker_is_counted_logged_and_resets_the_estimator(drive, caplog):
    """Pipeline.run_checker (the deferred NLS fit the daemon runs after a cycle's frames) handles a failure as a
    failed step: counted in dropped_cycles, logged with its cause, the estimator reset, the next cycles go on."""
    comps = components()
    health = Health()
    pipe = Pipeline(comps.assembler(health), comps.estimator, [])
    out = []
    pipe.on_cycle = lambda est, sample: out.append(est)
    frames = list(iter_frames(drive))
    for m in frames[:700]:
        if pipe.feed(m):
            pipe.run_checker()
    k = 700
    while not pipe.feed(frames[k]):  # one more cycle, its checker not run yet
        k += 1
    n0 = len(out)
    assert n0 > 50 and health.dropped_cycles == 0
    est = comps.estimator
    real = est.nls.step
    est.nls.step = lambda *a, **k: (_ for _ in ()).throw(FloatingPointError("checker broke"))
    assert est._checker_due is not None  # the last cycle's fit is pending
    resets = []
    est_reset = est.reset
    est.reset = lambda: (resets.append(1), est_reset())[1]
    with caplog.at_level("WARNING"):
        pipe.run_checker()
    assert health.dropped_cycles == 1 and resets == [1]
    assert "checker broke" in caplog.text and "run_checker" in caplog.text
    est.nls.step = real
    for m in frames[k + 1 :]:
        if pipe.feed(m):
            pipe.run_checker()
    assert len(out) > n0 + 50 and health.dropped_cycles == 1
    assert np.isfinite(out[-1].mu).all()


async def test_a_bus_that_stays_down_is_logged_once_and_shown_in_the_status_line(caplog):
    """Reopening fails five times: one warning when lost, one while it stays down, one when back; the status
    line says the bus is down meanwhile."""
    import logging

    from trfcd.io.bus import BusLink

    attempts = {"n": 0}

    def factory():
        attempts["n"] += 1
        if 1 < attempts["n"] <= 6:
            raise can.CanInterfaceNotImplementedError("no such interface")
        return can.Bus(interface="virtual", channel="trfcd-test-down", receive_own_messages=False)

    health = Health()
    link = BusLink(factory, health, reconnect_initial_s=0.01, reconnect_max_s=0.02)
    link.on_change = lambda bus: setattr(health, "bus_down", bus is None)
    caplog.set_level(logging.INFO, logger="trfcd")
    link.open(asyncio.get_running_loop())
    link.fail(can.CanOperationError("interface went away"))
    assert health.bus_down and "CAN bus down" in health.summary()
    for _ in range(200):
        await asyncio.sleep(0.01)
        if not link.down:
            break
    assert not link.down and attempts["n"] == 7 and health.reconnects == 1
    assert "CAN bus down" not in health.summary()
    texts = [r.getMessage() for r in caplog.records if r.name.startswith("trfcd")]
    assert sum("still down" in t for t in texts) == 1
    assert sum("reopened" in t and "5 failed attempts" in t for t in texts) == 1
    await link.close()


def test_the_status_line_names_an_unreachable_mqtt_broker():
    h = Health()
    assert "MQTT" not in h.summary()  # MQTT off
    h.mqtt_counters = lambda: {"mqtt_connected": False, "mqtt_connect_failures": 4, "mqtt_queue_drops": 12}
    assert "MQTT not connected (4 failed connects, 12 dropped)" in h.summary()
    assert h.as_dict()["mqtt_connect_failures"] == 4


async def test_a_bus_silent_since_start_up_gets_the_status_frame_at_its_dbc_period():
    """No input at all: TRFC_Status still goes out, DEGRADED with every input faulted, first after the fallback's
    0.25 s and then every 100 ms (its GenMsgCycleTime), not every 0.25 s."""
    run = await run_live([], tail_s=1.25)
    status = [m for m in run.frames if m.arbitration_id == 0x310]
    decoded = [DB.decode_message(0x310, m.data, decode_choices=False) for m in status]
    # 1.25 s: about every 0.1 s (the stop sends one more). The first one seen depends on how long the daemon took to
    # be ready, so the spacing is what is checked: every 0.25 s would give 5 or 6 frames 0.25 s apart
    assert 7 <= len(status) <= 15
    gaps = np.diff([m.timestamp for m in status[:-1]])
    assert np.median(gaps) == pytest.approx(0.1, abs=0.02)
    assert all(d["input_faults"] == 0x7F for d in decoded[:-1])
