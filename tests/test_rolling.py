"""Free rolling's radius reader (trfcd.estimation.rolling): a wheel whose speed reads a steady ratio off its hub's."""

from __future__ import annotations

import numpy as np
import pytest

from trfcd.estimation.rolling import MIN_OFF_S, FreeRolling
from trfcd.estimation.types import CYCLE_S
from trfcd.params import load_vehicle, static_wheel_loads_n

VEH = load_vehicle()
RW = VEH.wheel.radius_m
A = VEH.body.a_m
FZ = [static_wheel_loads_n(VEH)[0]] * 2 + [static_wheel_loads_n(VEH)[1]] * 2


def roll(fr: FreeRolling, seconds: float, ratios, torque=(0.0, 0.0, 0.0, 0.0), fz=FZ, u=20.0, seed=0):
    """Straight running at u (m/s), each wheel's speed reading (1 + ratio) times its hub's, with the encoder noise
    of the simulator's (8 % per cycle at 20 m/s); returns the radius scales at the end, and the radii taken last with their cycle (or None)."""
    rng = np.random.default_rng(seed)
    radii, got = [RW] * 4, None
    for k in range(round(seconds / CYCLE_S)):
        omega = [u / RW * (1.0 + q) * (1.0 + 0.08 * rng.standard_normal()) for q in ratios]
        new = fr.update(u, 0.0, 0.0, [0.0] * 4, omega, list(torque), radii, A, CYCLE_S, [], list(fz))
        if new is not None:
            radii, got = new, (new, k)
    return [rr / RW for rr in radii], got


def test_a_wheel_reading_10_percent_high_takes_the_radius_its_speed_reads():
    fr = FreeRolling(VEH)
    scales, got = roll(fr, 6.0, [0.10, 0.0, 0.005, -0.01])
    assert got is not None and fr.taken == [1, 0, 0, 0]
    # taken MIN_OFF_S after the low-pass crossed 3 % (it starts at the first free cycle: at once), to 0.6 %
    assert got[1] * CYCLE_S == pytest.approx(MIN_OFF_S, abs=0.05)
    assert scales[0] == pytest.approx(1.0 / 1.10, rel=0.006) and scales[1:] == [1.0, 1.0, 1.0]


@pytest.mark.parametrize(
    ("what", "torque", "fz"),
    [
        ("a driven wheel the slip control holds at the limit", (0.0, 0.0, 92.0, 0.0), FZ),
        ("a lifted wheel", (0.0, 0.0, 0.0, 0.0), [FZ[0], FZ[1], 0.1 * FZ[2], FZ[3]]),
    ],
)
def test_a_wheel_that_slips_or_is_lifted_is_not_read(what, torque, fz):
    fr = FreeRolling(VEH)
    _, got = roll(fr, 6.0, [0.0, 0.0, 0.17, 0.0], torque=torque, fz=fz)
    assert got is None and fr.taken == [0, 0, 0, 0], what


def test_a_radius_2_percent_off_is_left_to_straight_running():
    fr = FreeRolling(VEH)
    _, got = roll(fr, 10.0, [0.02, -0.02, 0.02, -0.02])
    assert got is None


def test_a_wheel_speed_10_percent_high_mid_drive_is_read_and_the_estimate_recovers():
    """fl's sensor reads 10 % high from 5 s of the sine: read as a slip of 0.1, the fronts read 0.120 (0.055
    sound). Free rolling takes the radius within 3 s and the estimate comes back."""
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.pipeline import Estimator
    from trfcd.evaluate import rms_from_first_active

    res = simulate(load_scenario("sine_steer"))
    smp = samples(res)
    est = Estimator(VEH)
    out, taken_at = [], None
    for k, s in enumerate(smp):
        if k >= 500:
            s = s.without(0)
            s.omega = s.omega.copy()
            s.omega[0] *= 1.1
        out.append(est.step(s))
        if taken_at is None and est.observer.rolling.taken[0]:
            taken_at = k
    assert taken_at is not None and 500 < taken_at < 800
    assert est.sensor_report()["free_rolling_radii_taken"] == [1, 0, 0, 0]
    assert est.observer.planar.rolling_radius_m[0] == pytest.approx(RW / 1.1, rel=0.01)
    mu = np.array([e.mu for e in out])
    status = np.array([e.status for e in out])
    mu_true = np.asarray(res.truth["mu"])[: len(smp)]
    rms = np.mean(rms_from_first_active(mu, mu_true, status)[:2])
    assert rms < 0.07  # 0.061 measured
