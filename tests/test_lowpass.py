"""The streaming 5 Hz low-pass: equality with scipy.signal.sosfilt, unit gain, -3 dB at 5 Hz, no start transient."""

import numpy as np
import pytest
import scipy.signal

from trfcd.estimation.lowpass import LowPass, design_sos


@pytest.mark.parametrize("order", [2, 4])
def test_equals_sosfilt_with_zi(order):
    rng = np.random.default_rng(3)
    x = rng.normal(0, 1, (400, 12)) + np.linspace(0, 5, 12)
    lp = LowPass(12, order=order)
    got = lp.filter_batch(x)
    sos = design_sos(order=order)
    zi = scipy.signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    ref, zf = scipy.signal.sosfilt(sos, x, axis=0, zi=zi)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lp.state, zf, rtol=0, atol=1e-12)


def test_state_carries_across_calls():
    rng = np.random.default_rng(4)
    x = rng.normal(0, 1, (300, 3))
    one = LowPass(3).filter_batch(x)
    lp = LowPass(3)
    split = np.vstack([lp.filter_batch(x[:123]), lp.filter_batch(x[123:])])
    np.testing.assert_array_equal(one, split)


def test_no_startup_transient_and_unit_gain():
    lp = LowPass(2)
    c = np.array([3000.0, -0.05])
    for _ in range(200):
        y = lp.step(c)
        np.testing.assert_allclose(y, c, rtol=1e-12)  # constant in -> the same constant out, from sample 0


def test_cutoff_is_5hz():
    sos = design_sos()
    _w, h = scipy.signal.sosfreqz(sos, worN=[0.0, 5.0, 20.0], fs=100.0)
    assert abs(h[0]) == pytest.approx(1.0, abs=1e-12)
    assert 20 * np.log10(abs(h[1])) == pytest.approx(-3.01, abs=0.02)
    assert 20 * np.log10(abs(h[2])) < -20  # strong attenuation of 20 Hz disturbances
    # and the streaming filter really has that response: a 5 Hz sine comes out at ~0.707 amplitude
    t = np.arange(1000) / 100.0
    y = LowPass(1).filter_batch(np.sin(2 * np.pi * 5 * t)[:, None])[500:, 0]
    assert np.max(np.abs(y)) == pytest.approx(1 / np.sqrt(2), abs=0.01)


def test_non_finite_input_holds_and_does_not_poison():
    lp = LowPass(2)
    for _ in range(10):
        lp.step(np.array([1.0, 2.0]))
    y = lp.step(np.array([np.nan, 2.0])).copy()
    assert np.all(np.isfinite(y))
    assert y[0] == pytest.approx(1.0)
    for _ in range(5):
        y = lp.step(np.array([np.inf, 2.0]))
    assert np.all(np.isfinite(lp.state))
    np.testing.assert_allclose(lp.step(np.array([1.0, 2.0])), [1.0, 2.0], rtol=1e-12)
    lp.reset()
    assert not lp.initialised
    np.testing.assert_allclose(lp.step(np.array([7.0, 8.0])), [7.0, 8.0], rtol=1e-12)
