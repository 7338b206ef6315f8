"""Cycle assembly and input gating by bus time (trfcd.io.cycles)."""

from __future__ import annotations

import can
import numpy as np
import pytest

from tests.busgen import ORDER, T0, FrameGen, values_at
from trfcd.estimation.types import Input
from trfcd.io.codec import InputDecoder, load_dbc, values_from_sample
from trfcd.io.cycles import CycleAssembler


def _asm(**kw) -> CycleAssembler:
    return CycleAssembler(InputDecoder(load_dbc()), **kw)


def _run(asm: CycleAssembler, frames) -> list:
    out = []
    for m in frames:
        out.extend(asm.feed(m))
    return out


def test_one_sample_per_cycle_closed_by_its_last_frame():
    gen, asm = FrameGen(), _asm()
    for k in range(30):
        frames = gen.cycle(k)
        for m in frames[:-1]:
            assert asm.feed(m) == []  # incomplete: stays open
        (s,) = asm.feed(frames[-1])  # the cycle's last frame closes it at once
        assert s.t == pytest.approx(T0 + k * 0.01, abs=1e-9)
        assert s.stale == 0
        v = values_at(k)
        assert s.velocity[0] == pytest.approx(v["u"], abs=0.005)
        assert s.delta[0] == pytest.approx(v["delta_fl"], abs=1e-4)
        assert s.torque[3] == pytest.approx(v["torque_rr"], abs=0.1)
    assert asm.health.cycles == 30 and sum(asm.health.bad_frames.values()) == 0


def test_silent_sensor_goes_stale_on_third_missed_cycle_and_recovers():
    gen, asm = FrameGen(), _asm()
    silent = range(10, 60)  # 0.5 s without IMU_Gyro
    out = _run(asm, gen.cycles(80, skip_at={k: ("IMU_Gyro",) for k in silent}))
    assert len(out) == 80
    stale = {round((s.t - T0) / 0.01): s.stale for s in out}
    assert all(stale[k] == 0 for k in range(0, 12))
    assert all(stale[k] == Input.IMU_GYRO for k in range(12, 60))  # 3rd missed cycle (k=12) is stale
    assert all(stale[k] == 0 for k in range(60, 80))  # back at once, no restart
    assert asm.health.stale_inputs == 1
    # the held value is the last one received
    gyro_held = [s.gyro[2] for s in out[12:60]]
    assert np.ptp(gyro_held) == 0.0


def test_never_seen_input_is_stale_and_does_not_hold_cycles():
    gen, asm = FrameGen(), _asm()
    out = _run(asm, gen.cycles(5, skip_at={k: ("Wheel_Torque",) for k in range(5)}))
    assert all(s.stale & Input.TORQUE for s in out)
    # once it counts as stale, the other messages complete a cycle by themselves: Suspension_Deflection closes it
    for k in range(5, 10):
        frames = gen.cycle(k, skip=("Wheel_Torque",))
        assert _run(asm, frames[:-1]) == []
        (s,) = asm.feed(frames[-1])
        assert s.t == pytest.approx(T0 + k * 0.01) and s.stale == Input.TORQUE


def test_whole_bus_gap_gives_filler_cycles_with_aging_stale_mask():
    gen, asm = FrameGen(), _asm()
    out = _run(asm, gen.cycles(10))
    out += _run(asm, gen.cycles(10, k0=30))  # 20 cycles (0.2 s) of a silent bus
    ks = [round((s.t - T0) / 0.01) for s in out]
    assert ks == list(range(40))
    assert all(s.stale == 0 for s in out[:12])
    assert all(s.stale == 0x7F for s in out[12:30])  # everything stale from the 3rd missed cycle
    assert all(s.stale == 0 for s in out[30:])


def test_timer_closes_cycles_on_a_silent_bus():
    gen, asm = FrameGen(), _asm()
    frames = gen.cycle(0) + gen.cycle(1)[:3]  # cycle 1 never completes
    out = _run(asm, frames)
    assert len(out) == 1
    assert asm.close_due(T0 + 0.012) == []  # not yet due
    out = asm.close_due(T0 + 0.1)
    ks = [round((s.t - T0) / 0.01) for s in out]
    assert ks == list(range(1, 9))
    assert out[-1].stale == 0x7F and out[0].stale == 0
    assert asm.health.timer_cycles == 8
    # traffic resumes on the same grid
    after = _run(asm, gen.cycles(3, k0=12))
    assert [round((s.t - T0) / 0.01) for s in after] == [9, 10, 11, 12, 13, 14]


def test_sensors_with_arbitrary_phase_and_jitter():
    gen, asm = FrameGen(), _asm()
    rng = np.random.default_rng(1)
    phase = {name: 0.0012 * i for i, name in enumerate(ORDER)}  # spread over 7 ms of the 10 ms cycle
    frames = []
    for k in range(200):
        v = values_at(k)
        for name in ORDER:
            m = gen.frame(name, k, v, dt_s=phase[name] + rng.normal(0, 0.0003))
            frames.append(m)
    frames.sort(key=lambda m: m.timestamp)
    out = _run(asm, frames)
    assert len(out) in (199, 200)
    assert [round((s.t - T0) / 0.01) for s in out] == list(range(len(out)))
    assert all(s.stale == 0 for s in out)


def test_counter_repeat_rejected_and_skip_counted():
    gen, asm = FrameGen(), _asm()
    _run(asm, gen.cycles(5))
    frames = gen.cycle(5)
    gen.counters["IMU_Accel"] = (gen.counters["IMU_Accel"] + 5) % 16  # frames lost: skip
    frames += gen.cycle(6)
    _run(asm, frames)
    assert asm.health.bad_frames["counter"] == 1
    # a frozen sender: the same counter for 10 cycles -> rejected, stale
    out = []
    for k in range(7, 17):
        gen.counters["IMU_Gyro"] = 3
        out += _run(asm, gen.cycle(k))
    assert asm.health.bad_frames["counter"] == 1 + 1 + 9  # the jump to 3, then 9 repeats
    assert out[-1].stale == Input.IMU_GYRO


def test_timestamps_jumping_backward_and_forward_are_rebased():
    gen, asm = FrameGen(), _asm()
    out = _run(asm, gen.cycles(20))
    gen.t0 = T0 - 3600.0  # clock set back by an hour
    out += _run(asm, gen.cycles(10, k0=20))
    gen.t0 = T0 + 86400.0  # and forward by a day
    out += _run(asm, gen.cycles(10, k0=30))
    assert asm.health.time_jumps["backward"] == 1 and asm.health.time_jumps["forward"] == 1
    ks = [round((s.t - T0) / 0.01) for s in out]
    assert ks == list(range(40))  # the cycle grid continues, nothing lost, nothing duplicated
    assert all(s.stale == 0 for s in out)
    # a small reordering (a frame 1 ms early) is clamped, not a jump
    m = gen.cycle(40)
    m[1].timestamp -= 0.001
    _run(asm, m)
    assert asm.health.time_jumps["backward"] == 1


def _differing_cycles(out: list, ref: list) -> list[int]:
    """Indices of the cycles whose signals differ from the clean run's (same count of cycles asserted)."""
    assert [s.t for s in out] == [s.t for s in ref]
    return [
        k for k, (a, b) in enumerate(zip(out, ref)) if not np.allclose(values_from_sample(a), values_from_sample(b))
    ]


@pytest.mark.parametrize("name", ["Wheel_Speed", "Suspension_Deflection", "Wheel_Torque", "IMU_Accel"])
def test_a_duplicated_frame_is_dropped_and_the_grid_holds(name):
    """A gateway repeats one frame (the same bytes, microseconds later). It is counted and dropped, and every cycle
    keeps its own frames: before, a message without a rolling counter ran a cycle late from then on."""
    ref_asm = _asm()
    ref = _run(ref_asm, FrameGen().cycles(60)) + ref_asm.flush()
    frames = list(FrameGen().cycles(60))
    j = 30 * len(ORDER) + ORDER.index(name)
    dup = can.Message(
        arbitration_id=frames[j].arbitration_id,
        data=frames[j].data,
        is_extended_id=frames[j].is_extended_id,
        timestamp=frames[j].timestamp + 20e-6,
    )
    asm = _asm()
    out = _run(asm, [*frames[: j + 1], dup, *frames[j + 1 :]]) + asm.flush()
    assert asm.health.bad_frames == {"duplicate": 1}
    assert _differing_cycles(out, ref) == []


def test_a_late_frame_gives_its_value_to_the_open_cycle_and_the_grid_holds():
    """One frame delivered a cycle late (after the next cycle's first frame). It is a reordering, not a clock
    jump: its own cycle holds the last value, and every later cycle is the clean run's."""
    ref_asm = _asm()
    ref = _run(ref_asm, FrameGen().cycles(60)) + ref_asm.flush()
    frames = list(FrameGen().cycles(60))
    a, b = 30 * len(ORDER) + len(ORDER) - 1, 31 * len(ORDER)  # cycle 30's last frame, cycle 31's first
    frames[a], frames[b] = frames[b], frames[a]
    asm = _asm()
    out = _run(asm, frames) + asm.flush()
    assert dict(asm.health.time_jumps) == {} and dict(asm.health.bad_frames) == {}
    assert set(_differing_cycles(out, ref)) <= {30}  # cycle 30 holds the value of 29 (the same, if it did not change)


@pytest.mark.parametrize(("shift_s", "live"), [(5.0, True), (5.0, False), (-1.0, False), (3600.0, False)])
def test_one_frame_stamped_off_the_clock_is_dropped_and_adds_no_cycles(shift_s, live):
    """One frame stamped seconds off the bus clock, its neighbours on it (live, received 10 ms after the last; or
    in a log). It is held until the next frame shows the clock did not move, then counted and dropped: before, a
    frame 5 s ahead opened 500 filler cycles (or re-based the clock twice), and one 1 s behind shifted the rest
    of a replay by a second."""
    ref_asm = _asm()
    ref = _run(ref_asm, FrameGen().cycles(40)) + ref_asm.flush()
    frames = list(FrameGen().cycles(40))
    frames[20 * len(ORDER) + 2].timestamp += shift_s
    asm = _asm()
    kw = {"max_forward_s": 0.01 + 0.5} if live else {}
    out = [s for m in frames for s in asm.feed(m, **kw)] + asm.flush()
    assert dict(asm.health.time_jumps) == {} and dict(asm.health.bad_frames) == {"timestamp": 1}
    assert set(_differing_cycles(out, ref)) <= {20}  # cycle 20 holds that message's value of 19


def test_a_clock_jump_is_confirmed_by_the_next_frame_and_loses_none():
    """The whole clock steps (a log spliced from two recordings, an NTP step): the first frame after the step is
    held, the second confirms it, and both are placed: the same values as without the step."""
    ref_asm = _asm()
    ref = _run(ref_asm, FrameGen().cycles(40)) + ref_asm.flush()
    frames = list(FrameGen().cycles(40))
    for m in frames[20 * len(ORDER) :]:
        m.timestamp += 7200.0
    asm = _asm()
    out = _run(asm, frames) + asm.flush()
    assert dict(asm.health.time_jumps) == {"forward": 1} and dict(asm.health.bad_frames) == {}
    assert _differing_cycles(out, ref) == []


def test_error_unknown_remote_and_fd_frames_are_counted():
    gen, asm = FrameGen(), _asm()
    _run(asm, gen.cycles(2))
    asm.feed(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False, timestamp=T0 + 0.02))
    asm.feed(can.Message(arbitration_id=0, is_error_frame=True, timestamp=T0 + 0.02))
    asm.feed(can.Message(arbitration_id=0x100, is_remote_frame=True, is_extended_id=False, dlc=8, timestamp=T0 + 0.02))
    asm.feed(can.Message(arbitration_id=0x100, data=bytes(3), is_extended_id=False, timestamp=T0 + 0.02))
    asm.feed(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False, is_fd=True, timestamp=T0 + 0.02))
    h = asm.health.bad_frames
    assert (h["unknown_id"], h["error_frame"], h["remote_frame"], h["dlc"], h["fd_frame"]) == (1, 1, 1, 1, 1)
    out = _run(asm, gen.cycles(3, k0=2))
    assert [round((s.t - T0) / 0.01) for s in out] == [2, 3, 4]


def test_a_burst_after_a_stall_keeps_every_cycle():
    """Live receive timestamps after the sender (or the whole machine) stalled: the frames of many cycles arrive
    within microseconds, on inputs already stale. Each message's second frame starts the next cycle, so no cycle's
    frames merge into another's."""
    gen, asm = FrameGen(), _asm()
    out = _run(asm, gen.cycles(10))
    burst = list(gen.cycles(30, k0=30))  # 20 cycles (0.2 s) silent, then 30 cycles' frames at once
    t_burst = burst[0].timestamp
    for j, m in enumerate(burst):
        m.timestamp = t_burst + j * 20e-6  # the receiver's clock: 20 us apart
    out += _run(asm, burst)
    out += asm.flush()
    assert asm.health.cycles == len(out)
    assert len(out) == 10 + 20 + 30  # the 10, the 20 silent ones as filler, and each of the 30 burst cycles
    gyro = [s.gyro[2] for s in out[30:]]
    expected = [values_at(k)["r"] for k in range(30, 60)]
    assert gyro == pytest.approx(expected, abs=2e-4)  # the burst's cycles in order, none merged
    # the grid now runs 0.29 s ahead of the frames' clock (0.28 s beyond a cycle's phase): a silent bus is still
    # found 0.1 s after the last frame, as 0.1 s after a cycle in step with its frames
    out = asm.close_due(burst[-1].timestamp + 0.1)
    assert [round((s.t - T0) / 0.01) for s in out] == list(range(60, 67))
    assert out[-1].stale == 0x7F
