"""Tire models (paper eq. 2-4): hand-computed values, limits, signs and the mu derivatives used by the NLS."""

import numpy as np
import pytest

from trfcd.estimation.tires import brush_dfy_dmu, brush_fy, dugoff_dfy_dmu, dugoff_fy, pacejka_fy

C_ALPHA = 45000.0
FZ = 3000.0


def test_dugoff_hand_values():
    # linear region: lambda = 0.8*3000 / (2*45000*tan(0.01)) = 2.6666 >= 1 -> Fy = -C tan(a)
    assert dugoff_fy(0.01, FZ, 0.8, C_ALPHA) == pytest.approx(-45000.0 * np.tan(0.01), rel=1e-12)
    # saturated: a = 0.1, lambda = 2400 / (2*45000*0.10033467) = 0.265778..., f = (2-l) l
    lam = 2400.0 / (2 * 45000.0 * np.tan(0.1))
    expected = -45000.0 * np.tan(0.1) * (2 - lam) * lam
    assert dugoff_fy(0.1, FZ, 0.8, C_ALPHA) == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(
        -2081.07, abs=0.01
    )  # 2400 - 2400^2 / (4 * 4515.06)  # the number worked out by hand


def test_brush_hand_values():
    # a = 0.05: theta = 45000/(3*0.8*3000) = 6.25, sigma = tan(0.05) = 0.0500417, theta*sigma = 0.312760
    ts = 6.25 * np.tan(0.05)
    expected = -3 * 0.8 * 3000 * ts * (1 - ts + ts**2 / 3)
    assert brush_fy(0.05, FZ, 0.8, C_ALPHA) == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(-1621.0, abs=0.05)  # 2251.87 * 0.719846
    # beyond alpha_sl = atan(1/theta) = 0.15878 rad: full sliding at -mu Fz sign(a)
    assert brush_fy(0.2, FZ, 0.8, C_ALPHA) == pytest.approx(-2400.0)
    assert brush_fy(-0.2, FZ, 0.8, C_ALPHA) == pytest.approx(2400.0)


def test_pacejka_eq2_literal():
    B, C, D, E = 10.0, 1.3, 2400.0, -0.5
    a = 0.05
    expected = D * np.sin(C * np.arctan(B * a - E * (B * a - np.arctan(B * a))))
    assert pacejka_fy(a, B, C, D, E) == pytest.approx(expected, rel=1e-12)
    assert pacejka_fy(a, B, C, D, E, 100.0) == pytest.approx(expected + 100.0, rel=1e-12)
    # linear slope B C D; with D = -mu Fz the sign is the trfcd one (force opposes alpha)
    eps = 1e-6
    assert pacejka_fy(eps, B, C, -D, E) / eps == pytest.approx(-B * C * D, rel=1e-6)


@pytest.mark.parametrize("model", [dugoff_fy, brush_fy])
def test_linear_slope_is_c_alpha(model):
    eps = 1e-9  # Brush bends at first order in |alpha| (the |theta sigma| term), so the slope is taken at 0
    for mu in (0.3, 0.8, 1.2):
        for fz in (2000.0, 4400.0):
            slope = (model(eps, fz, mu, C_ALPHA) - model(-eps, fz, mu, C_ALPHA)) / (2 * eps)
            assert slope == pytest.approx(-C_ALPHA, rel=1e-6)


@pytest.mark.parametrize("model", [dugoff_fy, brush_fy])
def test_saturates_at_mu_fz_and_signs(model):
    alpha = np.linspace(-1.2, 1.2, 2001)
    for mu in (0.3, 0.8, 1.2):
        fy = model(alpha, FZ, mu, C_ALPHA)
        assert np.all(np.abs(fy) <= mu * FZ * (1 + 1e-12))  # never above the friction limit
        assert np.all(fy[alpha > 0] < 0) and np.all(fy[alpha < 0] > 0)  # opposes alpha
        np.testing.assert_allclose(fy, -model(-alpha, FZ, mu, C_ALPHA), rtol=1e-12)  # odd
        assert abs(model(1.2, FZ, mu, C_ALPHA)) == pytest.approx(mu * FZ, rel=0.03)
        assert np.all(np.diff(np.abs(fy[alpha > 0])) >= -1e-9)  # monotone towards the limit
    assert dugoff_fy(0.0, FZ, 0.8, C_ALPHA) == 0.0
    assert brush_fy(0.0, FZ, 0.8, C_ALPHA) == 0.0


@pytest.mark.parametrize("model", [dugoff_fy, brush_fy])
def test_vectorised_over_wheels_and_samples(model):
    rng = np.random.default_rng(1)
    alpha = rng.uniform(-0.15, 0.15, (4, 50))
    fz = rng.uniform(2000, 4400, (4, 50))
    mu = np.array([0.3, 0.6, 0.9, 1.2])[:, None]
    out = model(alpha, fz, mu, C_ALPHA)
    assert out.shape == (4, 50)
    for w in range(4):
        for k in (0, 17, 49):
            assert out[w, k] == pytest.approx(float(model(alpha[w, k], fz[w, k], mu[w, 0], C_ALPHA)), rel=1e-14)


@pytest.mark.parametrize(("model", "deriv"), [(dugoff_fy, dugoff_dfy_dmu), (brush_fy, brush_dfy_dmu)])
def test_dfy_dmu_matches_finite_difference(model, deriv):
    rng = np.random.default_rng(2)
    alpha = rng.uniform(-0.2, 0.2, 500)
    fz = rng.uniform(2000, 4400, 500)
    mu = rng.uniform(0.2, 1.5, 500)
    h = 1e-6
    fd = (model(alpha, fz, mu + h, C_ALPHA) - model(alpha, fz, mu - h, C_ALPHA)) / (2 * h)
    np.testing.assert_allclose(deriv(alpha, fz, mu, C_ALPHA), fd, atol=1e-3 * FZ, rtol=1e-5)


def test_dugoff_quadratic_in_mu_when_saturated():
    # the structure the NLS exploits: |Fy| = mu Fz - (mu Fz)^2 / (4 C t) for lambda < 1
    a, fz = 0.12, 3500.0
    t = np.tan(a)
    for mu in (0.3, 0.5, 0.7):
        assert -dugoff_fy(a, fz, mu, C_ALPHA) == pytest.approx(mu * fz - (mu * fz) ** 2 / (4 * C_ALPHA * t))
