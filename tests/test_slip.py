"""Slip angles, paper eq. 1: hand values, sign conventions, vectorisation, the low-speed guard."""

import numpy as np
import pytest

from trfcd.estimation.slip import SlipAngles, slip_angles

A, B, C = 1.5, 1.9, 0.9


def test_hand_values_left_turn():
    u, v, r = 20.0, -0.3, -0.25  # left turn: r < 0
    delta = np.array([-0.05, -0.045, 0.0, 0.0])  # left turn: delta < 0
    alpha = slip_angles(u, v, r, delta, A, B, C)
    expected = [
        np.arctan((v + A * r) / (u + C * r)) + 0.05,
        np.arctan((v + A * r) / (u - C * r)) + 0.045,
        np.arctan((v - B * r) / (u + C * r)),
        np.arctan((v - B * r) / (u - C * r)),
    ]
    np.testing.assert_allclose(alpha, expected, rtol=1e-14)
    # (-0.3 - 0.375) / (20 - 0.225) = -0.034134 -> atan = -0.034121, + 0.05 = 0.015879 rad on fl
    assert alpha[0] == pytest.approx(0.015879, abs=1e-6)
    assert alpha[0] > 0 and alpha[1] > 0  # front wheels slip outward of the turn: alpha > 0 in a left turn


def test_mirror_symmetry():
    u, v, r = 15.0, 0.2, 0.3
    delta = np.array([0.04, 0.05, 0.0, 0.0])
    right = slip_angles(u, v, r, delta, A, B, C)
    left = slip_angles(u, -v, -r, -delta[[1, 0, 3, 2]], A, B, C)
    np.testing.assert_allclose(left, -right[[1, 0, 3, 2]], rtol=1e-14)


def test_vectorised_and_streaming_equal():
    rng = np.random.default_rng(0)
    n = 200
    u = rng.uniform(-2, 40, n)
    v = rng.normal(0, 1, n)
    r = rng.normal(0, 0.5, n)
    delta = rng.normal(0, 0.1, (n, 4))
    batch = slip_angles(u, v, r, delta, A, B, C)
    assert batch.shape == (n, 4)
    sa = SlipAngles(A, B, C)
    for k in range(n):
        np.testing.assert_array_equal(sa.step(u[k], v[k], r[k], delta[k]), batch[k])
        np.testing.assert_array_equal(batch[k], slip_angles(u[k], v[k], r[k], delta[k], A, B, C))


def test_low_speed_guard_is_finite_and_bounded():
    delta = np.zeros(4)
    for u in (0.0, 1e-9, -3.0):
        alpha = slip_angles(u, 0.5, 0.2, delta, A, B, C)
        assert np.all(np.isfinite(alpha)) and np.all(np.abs(alpha) < np.pi / 2)
    # the floor is 1 m/s: at u = 0 the denominator is 1 m/s
    assert slip_angles(0.0, 0.5, 0.0, delta, A, B, C)[0] == pytest.approx(np.arctan(0.5))
