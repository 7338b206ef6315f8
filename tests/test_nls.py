"""NLS friction fit (paper eq. 5): agreement with scipy.optimize.least_squares, exact recovery, the alpha_thres latch."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from trfcd.estimation.nls import NlsEstimator, NlsFitter
from trfcd.estimation.tires import brush_fy, dugoff_fy, pacejka_fy

C = np.array([45000.0, 45000.0, 42000.0, 42000.0])
MODELS = {"dugoff": dugoff_fy, "brush": brush_fy}


def _scipy_best(model, alpha, fy, fz, c):
    """Global least-squares reference: scipy's trust-region fit from several starts, best cost kept."""
    best = None
    for x0 in (0.15, 0.6, 1.5):
        r = least_squares(
            lambda m: MODELS[model](alpha, fz, m[0], c) - fy,
            [x0],
            bounds=(0.05, 2.0),
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
        )
        if best is None or r.cost < best.cost:
            best = r
    return best.x[0], 2.0 * best.cost


def _pacejka_window(rng, n=50, alpha_max=0.15, noise_n=40.0):
    """A window from a Magic-Formula tire (the simulator's kind of truth), drifting slip, noisy force and load."""
    mu = rng.uniform(0.3, 1.2, (4, 1))
    a0 = rng.uniform(0.0, alpha_max, (4, 1)) * rng.choice([-1.0, 1.0], (4, 1))
    alpha = a0 + np.cumsum(rng.normal(0, 0.002, (4, n)), axis=1)
    fz = rng.uniform(2000, 4400, (4, 1)) + rng.normal(0, 40, (4, n))
    B = C[:, None] / (1.3 * mu * fz)
    fy = pacejka_fy(alpha, B, 1.3, -mu * fz, -0.5) + rng.normal(0, noise_n, (4, n))
    return alpha, fy, fz


@pytest.mark.parametrize("model", ["dugoff", "brush"])
def test_agrees_with_scipy_least_squares(model):
    rng = np.random.default_rng(11)
    fitter = NlsFitter(model, C)
    compared = 0
    for _ in range(25):
        alpha, fy, fz = _pacejka_window(rng)
        fit = fitter.fit(alpha, fy, fz)
        j_mine = fitter.objective(fit.mu, alpha, fy, fz)
        for w in range(4):
            mu_ref, j_ref = _scipy_best(model, alpha[w], fy[w], fz[w], C[w])
            # never a worse minimum than scipy's best of four starts
            assert j_mine[w] <= j_ref * (1 + 1e-7)
            if fit.mu_std[w] < 0.2:  # mu identified by the window (saturated samples present)
                compared += 1
                assert abs(fit.mu[w] - mu_ref) < 1e-3 or j_mine[w] < j_ref * (1 - 1e-7)
    assert compared > 40


@pytest.mark.parametrize("model", ["dugoff", "brush"])
def test_simulator_like_windows_match_scipy(model):
    # steady cornering: slip 2..8 deg with sensor-like noise, loads as in a left turn
    rng = np.random.default_rng(5)
    fitter = NlsFitter(model, C)
    compared = 0
    for _ in range(15):
        mu = rng.uniform(0.3, 1.2, (4, 1))
        alpha = rng.uniform(0.035, 0.14, (4, 1)) + rng.normal(0, 0.002, (4, 50))
        fz = np.array([[2500.0], [3600.0], [2300.0], [3300.0]]) + rng.normal(0, 30, (4, 50))
        fy = MODELS[model](alpha, fz, mu, C[:, None]) * rng.uniform(0.95, 1.05) + rng.normal(0, 30, (4, 50))
        fit = fitter.fit(alpha, fy, fz)
        for w in range(4):
            mu_ref, j_ref = _scipy_best(model, alpha[w], fy[w], fz[w], C[w])
            if fit.mu_std[w] < 0.2:  # identified (a window in Dugoff's linear region has a flat J: any mu fits)
                compared += 1
                assert fit.mu[w] == pytest.approx(mu_ref, abs=1e-3)
            else:
                assert fitter.objective(fit.mu, alpha, fy, fz)[w] <= j_ref * (1 + 1e-9)
    assert compared >= 50


@pytest.mark.parametrize("model", ["dugoff", "brush"])
def test_exact_recovery_noise_free(model):
    rng = np.random.default_rng(7)
    fitter = NlsFitter(model, C)
    mu_true = np.array([0.35, 0.6, 0.9, 1.15])
    alpha = np.linspace(0.01, 0.2, 50)[None, :] * np.array([[1.0], [-1.0], [1.0], [-1.0]])
    fz = rng.uniform(2000, 4400, (4, 50))
    fy = MODELS[model](alpha, fz, mu_true[:, None], C[:, None])
    fit = fitter.fit(alpha, fy, fz)
    np.testing.assert_allclose(fit.mu, mu_true, atol=1e-7)
    np.testing.assert_allclose(fit.residual_rms, 0.0, atol=1e-3)  # N
    assert np.all(fit.n == 50)
    assert np.all(fit.mu_std < 1e-6)


def test_residual_and_std_reported():
    rng = np.random.default_rng(8)
    fitter = NlsFitter("dugoff", C)
    alpha, fy, fz = _pacejka_window(rng, alpha_max=0.12)
    fit = fitter.fit(alpha, fy, fz)
    np.testing.assert_allclose(fit.residual_rms, np.sqrt(fitter.objective(fit.mu, alpha, fy, fz) / 50), rtol=1e-12)
    # a window entirely in Dugoff's linear region does not identify mu
    lin = np.full((4, 50), 0.005)
    fit = fitter.fit(lin, dugoff_fy(lin, 3000.0, 0.8, C[:, None]), np.full((4, 50), 3000.0))
    assert np.all(np.isinf(fit.mu_std))
    assert np.all(fit.mu * 3000.0 >= 2 * C * np.tan(0.005) - 1e-9)  # reported: the smallest mu consistent


def test_bad_samples_are_left_out():
    fitter = NlsFitter("brush", C)
    alpha = np.tile(np.linspace(0.02, 0.15, 50), (4, 1))
    fz = np.full((4, 50), 3000.0)
    fy = brush_fy(alpha, fz, 0.7, C[:, None])
    fy[0, 5] = np.nan
    fz[1, 7] = -10.0
    alpha[2, :] = np.nan
    fit = fitter.fit(alpha, fy, fz)
    assert fit.n.tolist() == [49, 49, 0, 50]
    assert fit.mu[[0, 1, 3]] == pytest.approx(0.7, abs=1e-7)
    assert np.isnan(fit.mu[2])


def test_estimator_latches_at_alpha_thres_and_holds():
    thr = np.deg2rad(1.0)
    est = NlsEstimator(NlsFitter("dugoff", C), thr, mu0=0.5)
    fz = np.full((4, 50), 3000.0)
    small = np.full((4, 50), 0.5 * thr)
    out = est.step(small, dugoff_fy(small, fz, 0.9, C[:, None]), fz, small[:, -1])
    assert np.all(out.mu == 0.5) and not est.active.any()  # mu0 until |alpha| > alpha_thres
    big = np.tile(np.linspace(0.02, 0.15, 50), (4, 1))
    big[2:] = 0.5 * thr  # rear wheels stay below the threshold
    out = est.step(big, dugoff_fy(big, fz, 0.9, C[:, None]), fz, big[:, -1])
    assert est.active.tolist() == [True, True, False, False]
    assert out.mu[:2] == pytest.approx(0.9, abs=1e-6)
    assert np.all(out.mu[2:] == 0.5)
    # excitation lost: the window has nothing above alpha_thres -> the last fit is held
    out = est.step(small, dugoff_fy(small, fz, 0.3, C[:, None]), fz, small[:, -1])
    assert out.mu[:2] == pytest.approx(0.9, abs=1e-6)
    assert not est.fitted.any()
    est.reset()
    assert np.all(est.mu == 0.5) and not est.active.any()
