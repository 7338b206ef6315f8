"""The IMU's checks (trfcd.estimation.imu): a hand-built steady turn and a braking run, and the estimator with an
IMU that fails while its frames stay on time."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from trfcd.estimation.imu import CLEAR_S, ImuCheck
from trfcd.estimation.pipeline import Estimator
from trfcd.estimation.types import CYCLE_S, Input, Status
from trfcd.params import load_vehicle, static_wheel_loads_n

VEH = load_vehicle()
BODY = VEH.body
A, B, C = BODY.a_m, BODY.b_m, BODY.half_track_m
RW = VEH.wheel.radius_m
XW = [A, A, -B, -B]
YW = [-C, C, -C, C]
FZ = [static_wheel_loads_n(VEH)[0]] * 2 + [static_wheel_loads_n(VEH)[1]] * 2
GYRO, ACCEL = int(Input.IMU_GYRO), int(Input.IMU_ACCEL)


def wheel_speeds(u: float, v: float, r: float, delta: list[float]) -> list[float]:
    """Free-rolling wheels (no slip) of a rigid body at u, v (m/s), r (rad/s): each hub's speed along its wheel over
    the radius (rad/s)."""
    return [((u - YW[i] * r) * math.cos(d) + (v + XW[i] * r) * math.sin(d)) / RW for i, d in enumerate(delta)]


def feed(
    ic: ImuCheck,
    seconds: float,
    u: float,
    v: float,
    r: float,
    ax: float,
    ay: float,
    *,
    gnss=True,
    wheels=True,
    r_read=None,
    ax_read=None,
    ay_read=None,
    du: float = 0.0,
    dv: float = 0.0,
    gnss_frozen: tuple[float, float] | None = None,
    bias: tuple[float, float] = (0.0, 0.0),
) -> float:
    """Drive the check for `seconds` of a turn at u, v, r with specific forces ax, ay (the accelerometer may read
    other values: *_read); u and v change at du and dv (m/s^2); the GNSS/INS reads (u, v) with a live one's noise, or
    `gnss_frozen` to the bit; `bias` is the observer's specific-force offsets (b_x, b_y). Returns the final u."""
    delta = [0.03, 0.031, 0.0, 0.0]
    cd, sd = [math.cos(d) for d in delta], [math.sin(d) for d in delta]
    for k in range(round(seconds / CYCLE_S)):
        om = wheel_speeds(u, v, r, delta) if wheels else None
        dither = 1e-4 * (k % 2)  # a live GNSS/INS's noise: one that reads the same to the bit is frozen
        ic.update(
            [ax if ax_read is None else ax_read, ay if ay_read is None else ay_read],
            r if r_read is None else r_read,
            0.0,
            0.0,
            9.81,
            (gnss_frozen or (u + dither, v - dither)) if gnss else None,
            om,
            [RW] * 4,
            XW,
            YW,
            cd,
            sd,
            [0.0] * 4,
            FZ,
            True,
            v,
            bias,
            k * CYCLE_S if gnss_frozen else 0.0,  # how long it has read the same (PlanarEKF.track_gnss)
            CYCLE_S,
        )
        u += du * CYCLE_S
        v += dv * CYCLE_S
    return u


# a steady right turn at 20 m/s: a_y = r u, a_x = -r v (u and v steady)
U, V, R = 20.0, 0.2, 0.25
AY, AX = R * U, -R * V


def test_a_sound_turn_passes_and_a_gyro_reading_0_is_found_by_the_wheels():
    ic = ImuCheck(VEH)
    feed(ic, 3.0, U, V, R, AX, AY)
    assert ic.failed == 0 and ic.episodes == 0
    assert ic.wheel_r == pytest.approx(R, abs=1e-6)  # the wheels' kinematics, exactly
    assert ic.yaw_off < 1e-6 and ic.lateral_off < 0.01 and ic.longitudinal_off < 0.01
    feed(ic, 0.6, U, V, R, AX, AY, r_read=0.0)
    assert ic.failed & GYRO and not ic.failed & ACCEL  # the lateral check blames the gyro too: its r is the far one
    feed(ic, CLEAR_S - 0.1, U, V, R, AX, AY)  # right again: believed once right for CLEAR_S
    assert ic.failed
    # (the lateral check's low-pass, ACCEL_TAU_S, takes a second to forget the failure before its CLEAR_S count)
    feed(ic, 2.0, U, V, R, AX, AY)
    assert ic.failed == 0


def test_a_lateral_specific_force_reading_0_is_the_accelerometer_when_the_gyro_agrees_with_the_wheels():
    ic = ImuCheck(VEH)
    feed(ic, 3.0, U, V, R, AX, AY)
    feed(ic, 0.5, U, V, R, AX, AY, ay_read=0.0)
    assert ic.failed == ACCEL and not ic.yaw_check.failed


def test_without_the_wheels_a_lateral_failure_blames_both():
    ic = ImuCheck(VEH)
    feed(ic, 3.0, U, V, R, AX, AY, wheels=False)
    assert ic.failed == 0
    feed(ic, 0.5, U, V, R, AX, AY, wheels=False, ay_read=0.0)
    assert ic.failed == GYRO | ACCEL


def test_a_gyro_reading_half_is_found_only_through_the_kinematics():
    """The wheels' r allows YAW_REL of r (an outer tire under load rolls on a smaller radius): half the yaw rate is
    within it, but a_y - r u then contradicts the GNSS/INS velocity, and the wheels tell which it was."""
    ic = ImuCheck(VEH)
    feed(ic, 3.0, U, V, R, AX, AY)
    feed(ic, 1.0, U, V, R, AX, AY, r_read=0.5 * R)
    assert not ic.yaw_check.failed and ic.failed == GYRO
    ic = ImuCheck(VEH)
    feed(ic, 3.0, U, V, R, AX, AY, gnss=False)
    feed(ic, 1.0, U, V, R, AX, AY, gnss=False, r_read=0.5 * R)
    assert ic.failed == 0  # without the GNSS/INS: not caught (the module's docstring says so)


def test_braking_with_a_longitudinal_specific_force_reading_0_is_found():
    ic = ImuCheck(VEH)
    u = feed(ic, 2.0, U, 0.0, 0.0, -3.0, 0.0, du=-3.0)
    assert ic.failed == 0 and ic.longitudinal_off < 0.1  # the low-pass of du/dt still settling
    feed(ic, 1.0, u, 0.0, 0.0, -3.0, 0.0, du=-3.0, ax_read=0.0)
    assert ic.failed == ACCEL
    # a 10 % grade's worth of difference (gravity's share the vertical stage missed) is not a failure
    ic = ImuCheck(VEH)
    u = feed(ic, 2.0, U, 0.0, 0.0, -3.0, 0.0, du=-3.0, ax_read=-3.0 + 0.9)
    assert ic.failed == 0


def test_a_frozen_gnss_velocity_is_no_reference_and_the_wheels_judge_alone():
    """Braking at 3 m/s^2 with the GNSS/INS frozen (its du/dt 0): a sound accelerometer is not blamed, since the
    wheels' du/dt agrees with it; reading 0 as well, it is."""
    ic = ImuCheck(VEH)
    u = feed(ic, 2.0, U, 0.0, 0.0, -3.0, 0.0, du=-3.0)
    u = feed(ic, 2.0, u, 0.0, 0.0, -3.0, 0.0, du=-3.0, gnss_frozen=(U, 0.0))
    assert ic.failed == 0 and ic.longitudinal_off < 0.3
    feed(ic, 1.0, u, 0.0, 0.0, -3.0, 0.0, du=-3.0, gnss_frozen=(U, 0.0), ax_read=0.0)  # the wheels contradict it
    assert ic.failed == ACCEL


def test_a_frozen_gnss_velocity_is_no_measure_of_the_lateral_motion():
    """v changing at 3 m/s^2 in a turn (a_y = dv/dt + r u): a live GNSS/INS explains it; one frozen to the bit says
    dv/dt = 0, but after GNSS_STUCK_S it is no reference, and a sound accelerometer is not blamed."""
    ic = ImuCheck(VEH)
    feed(ic, 3.0, U, V, R, AX, AY)
    feed(ic, 1.0, U, V, R, AX, AY + 3.0, dv=3.0)
    assert ic.failed == 0 and ic.lateral_off < 0.3
    ic = ImuCheck(VEH)
    feed(ic, 3.0, U, V, R, AX, AY)
    feed(ic, 1.0, U, V, R, AX, AY + 3.0, dv=3.0, gnss_frozen=(U, V))
    assert ic.failed == 0


def test_a_banked_road_the_observer_has_taken_up_is_not_a_failure():
    """Running straight on a 15 % crossfall reads 1.5 m/s^2 of lateral specific force the kinematics do not give:
    over the limit, unless the observer's b_y (which takes up a bank over seconds) is taken out."""
    ic = ImuCheck(VEH)
    feed(ic, 4.0, U, 0.0, 0.0, 0.0, 0.0, ay_read=1.5, bias=(0.0, 1.5))
    assert ic.failed == 0 and ic.lateral_off < 0.05
    ic = ImuCheck(VEH)
    feed(ic, 4.0, U, 0.0, 0.0, 0.0, 0.0, ay_read=1.5)
    assert ic.failed == ACCEL


def test_below_the_speed_nothing_is_judged():
    ic = ImuCheck(VEH)
    feed(ic, 3.0, 3.0, 0.0, 0.3, 0.0, 0.9, r_read=0.0, ay_read=0.0)
    assert ic.failed == 0 and ic.episodes == 0


# ---- the estimator on the simulator ------------------------------------------------------------------------------
def _run(scenario: str, fail=None, k0: int = 500, k1: int | None = None):
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(load_scenario(scenario))
    smp = samples(res)
    est = Estimator(VEH)
    out = []
    for k, s in enumerate(smp):
        if fail is not None and k >= k0 and (k1 is None or k < k1):
            s = fail(s, smp[k0])
        out.append(est.step(s))
    return est, out, np.asarray(res.truth["mu"])[: len(smp)]


@pytest.fixture(scope="module")
def sound_sine():
    return _run("sine_steer")


def test_a_sound_imu_is_never_rejected(sound_sine):
    est, out, _ = sound_sine
    assert not any(e.stale & (GYRO | ACCEL) for e in out) and "imu_faults" not in est.sensor_report()


def r_zero(s, s0):
    return dataclasses.replace(s, gyro=np.array([s.gyro[0], s.gyro[1], 0.0]))


def ay_zero(s, s0):
    return dataclasses.replace(s, accel=np.array([s.accel[0], 0.0, s.accel[2]]))


def frozen(s, s0):
    return dataclasses.replace(s, accel=s0.accel.copy(), gyro=s0.gyro.copy())


@pytest.mark.parametrize(("fail", "bit"), [(r_zero, GYRO), (ay_zero, ACCEL), (frozen, GYRO)])
def test_an_imu_that_fails_holds_the_estimate_at_what_it_was(sound_sine, fail, bit, caplog):
    """From 5 s on the sine, the gyro's r reads 0, or a_y reads 0, or the unit freezes: believed, the fronts read
    0.27, 0.61 and 0.31 (0.055 sound). Caught, the estimate holds (STALE_INPUT) what it published a second before."""
    caplog.set_level(logging.INFO, logger="trfcd.estimation.forces")
    est, out, mu_true = _run("sine_steer", fail)
    _, sound, _ = sound_sine
    flagged = [k for k, e in enumerate(out) if e.stale & (GYRO | ACCEL)]
    assert flagged and 500 < flagged[0] < 600 and flagged[-1] == len(out) - 1  # within a second, and to the end
    assert out[flagged[0]].stale & bit
    held = np.array([e.status for e in out[flagged[0] :]])
    assert (held == int(Status.STALE_INPUT)).all()  # all four wheels: a required input
    assert np.all(np.abs(out[-1].mu - mu_true[-1]) < 0.1)
    assert out[-1].mu == pytest.approx(sound[flagged[0] - 100].mu, abs=0.03)  # (snapshots every 0.1 s)
    assert est.sensor_report()["imu_faults"] == 1
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("IMU ")]
    assert len(said) == 1 and "rejected" in said[0] and "holds" in said[0]


def test_an_imu_sound_again_restarts_the_observer_and_the_estimate_goes_on(sound_sine):
    """The gyro reads 0 from 5 s to 8 s: held, then believed again after CLEAR_S, and the force observer starts over
    from the measurements; the fronts estimate again, and read as the sound run does by the end."""
    est, out, _ = _run("sine_steer", r_zero, 500, 800)
    _, sound, _ = sound_sine
    flagged = [k for k, e in enumerate(out) if e.stale & GYRO]
    assert flagged and flagged[-1] < 800 + round((CLEAR_S + 1.5) / CYCLE_S)  # and the low-pass forgets
    status = np.array([e.status for e in out])
    assert (status[flagged[-1] + 1 :, :2] == int(Status.TDNN)).any()
    assert out[-1].mu[:2] == pytest.approx(sound[-1].mu[:2], abs=0.05)
    assert est.sensor_report()["imu_faults"] == 1 and "steering_faults" not in est.sensor_report()
