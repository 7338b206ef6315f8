"""The front road-wheel angles' checks (trfcd.estimation.steering): the geometry, jumps, a hand-built steady turn, and
the estimator with angles that fail while their frames stay on time."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from trfcd.estimation.pipeline import Estimator
from trfcd.estimation.steering import (
    CLEAR_S,
    JUMP_RAD,
    SteeringCheck,
    ackermann_pair,
)
from trfcd.estimation.types import CYCLE_S, Input, Status
from trfcd.params import load_vehicle, static_wheel_loads_n

VEH = load_vehicle()
BODY = VEH.body
A, B, C = BODY.a_m, BODY.b_m, BODY.half_track_m
L = A + B
M, IZZ = BODY.mass_kg, BODY.izz_kg_m2
CF = 2.0 * VEH.estimator.cornering_stiffness_front_n_rad
CR = 2.0 * VEH.estimator.cornering_stiffness_rear_n_rad
STEER = int(Input.STEERING)
FZ = list(static_wheel_loads_n(VEH)[0:1] * 2 + static_wheel_loads_n(VEH)[1:2] * 2)  # N, at rest


@pytest.mark.parametrize("ackermann", [1.0, 0.5, 0.0])
def test_the_pair_geometry_is_the_simulators(ackermann):
    """Written apart from sim_bridge.scenario.ackermann_split (the simulator's, on arrays): the two agree."""
    from sim_bridge.scenario import ackermann_split

    veh = dataclasses.replace(VEH, steering=dataclasses.replace(VEH.steering, ackermann=ackermann))
    means = np.radians([-18.0, -4.0, -0.3, 0.0, 0.5, 6.0, 20.0])
    fl, fr = ackermann_split(means, veh)
    for m, left, right in zip(means, fl, fr):
        assert ackermann_pair(float(m), L, C, ackermann) == pytest.approx((left, right), abs=1e-12)
    if ackermann == 0.0:
        np.testing.assert_allclose(fl, fr)  # parallel steer


def test_a_jump_no_rack_makes_is_held_a_cycle_and_a_step_is_taken_on_the_next():
    sc = SteeringCheck(VEH)
    d = [0.05, 0.052, 0.0, 0.0]
    assert sc.screen(d) == (d, False)
    spike = [0.5, 0.052, 0.0, 0.0]  # fl reads 0.5 rad for one cycle
    assert sc.screen(spike) == ([0.05, 0.052, 0.0, 0.0], True)
    assert sc.screen(d) == (d, False) and sc.jumps == 1
    step = [0.05 + 2 * JUMP_RAD, 0.052, 0.0, 0.0]  # a step that stays: held once, then taken
    assert sc.screen(step)[0][0] == 0.05
    assert sc.screen(step) == (step, False) and sc.jumps == 2
    ramp = [step[0] + 0.9 * JUMP_RAD, 0.052, 0.0, 0.0]  # fast, but a rack can: taken at once
    assert sc.screen(ramp) == (ramp, False)


def steady_left_turn(u: float = 20.0, ay: float = -5.0):
    """A linear-tire steady left turn at u (m/s), lateral acceleration ay (m/s^2, SAE: < 0 to the left), with the
    data sheet's C_alpha: the GNSS v and the front road-wheel angles (rad) that go with it, and r (rad/s)."""
    r = ay / u
    fy_f, fy_r = M * ay * B / L, M * ay * A / L  # body-y forces; tire Fy = -C tan(alpha) (paper sign)
    alpha_f, alpha_r = math.atan(-fy_f / CF), math.atan(-fy_r / CR)
    v = u * math.tan(alpha_r) + B * r
    fl = math.atan2(v + A * r, u + C * r) - alpha_f  # eq. 1, alpha = atan(vy / vx) - delta
    fr = math.atan2(v + A * r, u - C * r) - alpha_f
    return v, r, fl, fr


def feed(sc: SteeringCheck, seconds: float, fl: float, fr: float, u: float, v: float | None, r: float, ay: float):
    for _ in range(round(seconds / CYCLE_S)):
        sc.update(fl, fr, u, v, r, ay, 0.0, 0.0, M, IZZ, A, CYCLE_S)


def test_a_steady_turn_with_its_own_angles_passes_and_with_angles_read_as_0_fails_both():
    u, ay = 20.0, -5.0
    v, r, fl, fr = steady_left_turn(u, ay)
    assert math.degrees(fl) < -2.0 and math.degrees(fr) < -2.0  # a left turn steers left
    sc = SteeringCheck(VEH)
    feed(sc, 2.0, fl, fr, u, v, r, ay)
    # the force asks for 1/STIFFNESS_MARGIN of the slip the turn has: 2/3 of it short, on the right side
    assert sc.rejected == (False, False) and max(sc.violation_rad) < -math.radians(0.4)
    assert sc.fy_front_n == pytest.approx(M * ay * B / L, rel=1e-6)
    feed(sc, 0.3, 0.0, 0.0, u, v, r, ay)  # both read 0: the front slip has the wrong sign for the force
    assert sc.rejected == (True, True) and sc.held
    # the motion's angles stand in: here the true ones (the turn is linear: its front force is under mu Fz / 2)
    kin = sc.angles([0.0, 0.0, 0.0, 0.0], u, v, r, A, FZ, 1.2)
    assert kin[:2] == pytest.approx([fl, fr], abs=1e-9)
    feed(sc, CLEAR_S - 0.1, fl, fr, u, v, r, ay)  # right again: believed once right for CLEAR_S
    assert sc.held
    feed(sc, 0.5, fl, fr, u, v, r, ay)
    assert not sc.held and sc.rejected == (False, False) and sc.episodes == 2  # each wheel's slip check once


def test_one_angle_read_as_0_is_found_and_its_partner_stands_in():
    u, ay = 20.0, -5.0
    v, r, fl, fr = steady_left_turn(u, ay)
    sc = SteeringCheck(VEH)
    feed(sc, 1.0, fl, fr, u, v, r, ay)
    feed(sc, 0.5, 0.0, fr, u, v, r, ay)
    assert sc.rejected == (True, False) and not sc.held and sc.pair_check.failed
    got = sc.angles([0.0, fr, 0.0, 0.0], u, v, r, A, FZ, 1.2)
    # fl from fr through the geometry: this turn's pair (each wheel at the axle's slip) is an Ackermann pair to 0.06
    # degree, and the two make one to a thousandth of a degree
    assert got[1] == fr and math.degrees(abs(got[0] - fl)) < 0.1
    pair = ackermann_pair(0.5 * (got[0] + fr), L, C, 1.0)
    assert math.degrees(max(abs(pair[0] - got[0]), abs(pair[1] - fr))) < 1e-3


def test_without_the_gnss_a_pair_that_disagrees_rejects_both_and_the_yaw_rate_gives_the_angles():
    u, ay = 20.0, -5.0
    _, r, fl, fr = steady_left_turn(u, ay)
    sc = SteeringCheck(VEH)
    feed(sc, 1.0, fl, fr, u, None, r, ay)
    assert sc.rejected == (False, False)
    feed(sc, 0.5, 0.0, fr, u, None, r, ay)  # nothing tells which: both
    assert sc.held
    kin = sc.angles([0.0, fr, 0.0, 0.0], u, None, r, A, FZ, 1.2)
    # L r / u plus the linear slips' difference, split by the geometry: within 0.05 degree of the turn's angles
    assert math.degrees(max(abs(kin[0] - fl), abs(kin[1] - fr))) < 0.05


# ---- the estimator on the simulator ------------------------------------------------------------------------------
def _run(scenario: str, fail=None, k0: int = 500):
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(load_scenario(scenario))
    smp = samples(res)
    est = Estimator(VEH)
    out = []
    for k, s in enumerate(smp):
        if fail is not None and k >= k0:
            s = dataclasses.replace(s, delta=fail(s.delta.copy(), smp[k0].delta))
        out.append(est.step(s))
    return est, out, np.asarray(res.truth["mu"])[: len(smp)]


@pytest.fixture(scope="module")
def sound_sine():
    return _run("sine_steer")


def test_sound_angles_are_never_rejected(sound_sine):
    est, out, _ = sound_sine
    assert not any(e.stale & STEER for e in out) and "steering_faults" not in est.sensor_report()
    assert not any(Status.STALE_INPUT in e.status for e in out) and est.observer.steering.jumps == 0


def zero(d, d0):
    d[:2] = 0.0
    return d


def frozen(d, d0):
    d[:2] = d0[:2]
    return d


@pytest.mark.parametrize(("fail", "k0"), [(zero, 500), (frozen, 550)])
def test_angles_that_fail_alike_hold_the_estimate_at_what_it_was(sound_sine, fail, k0, caplog):
    """Both front angles read 0 from 5 s (the sine crosses 0 there), or freeze at the sine's peak (5.5 s): believed,
    the fronts read 0.343 and 0.312 (the frozen one on the side of too much slip, that no force contradicts, until
    the steer reverses). Caught, the estimate holds (STALE_INPUT) what it published a second before."""
    caplog.set_level(logging.INFO, logger="trfcd.estimation.forces")
    est, out, mu_true = _run("sine_steer", fail, k0)
    _, sound, _ = sound_sine
    flagged = [k for k, e in enumerate(out) if e.stale & STEER]
    assert flagged and k0 < flagged[0] < k0 + 100 and flagged[-1] == len(out) - 1  # within a second
    held = np.array([e.status for e in out[flagged[0] :]])
    assert (held == int(Status.STALE_INPUT)).all()  # all four wheels: a required input
    mu_held = out[-1].mu
    # what was published a second before the rejection, within 0.1 of the true 0.9 (not the 0.38-0.43 believed)
    assert np.all(np.abs(mu_held - mu_true[-1]) < 0.1)
    assert mu_held == pytest.approx(sound[flagged[0] - 100].mu, abs=0.02)
    assert est.sensor_report()["steering_faults"] == 1
    said = [r.getMessage() for r in caplog.records if "road-wheel angle" in r.getMessage()]
    assert len(said) == 1 and "fl and fr rejected" in said[0] and "holds" in said[0]


def test_one_angle_that_fails_is_replaced_and_the_estimate_goes_on():
    """fl's angle reads 0 from 5 s in case 1's steady turn: believed, the fronts read 0.387 (0.074 sound). The
    slip check finds fl, the pair confirms, and fr's angle through the geometry stands in: no cycle holds."""
    from trfcd.evaluate import rms_from_first_active

    def fl_zero(d, d0):
        d[0] = 0.0
        return d

    est, out, mu_true = _run("constant_steer_case1", fl_zero)
    _, sound, _ = _run("constant_steer_case1")
    flagged = [k for k, e in enumerate(out) if e.stale & STEER]
    assert flagged and flagged[0] < 520 and flagged[-1] == len(out) - 1
    status = np.array([e.status for e in out])
    assert not (status == int(Status.STALE_INPUT)).any()
    mu = np.array([e.mu for e in out])
    rms = np.mean(rms_from_first_active(mu, mu_true, status)[:2])
    rms_sound = np.mean(rms_from_first_active(np.array([e.mu for e in sound]), mu_true, status)[:2])
    assert rms < rms_sound + 0.01  # 0.068 against 0.074
    assert est.observer.steering.rejected == (True, False)
    assert est.sensor_report()["steering_faults"] == 1
