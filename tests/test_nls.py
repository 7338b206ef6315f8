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


def test_warm_start_follows_the_global_search_on_a_sliding_window():
    """Per cycle the window moves on by one sample; the warm start must give the global search's mu: in the
    saturated region (mu identifiable) and in the flat one (no sample saturated: J does not depend on mu above
    the largest breakpoint, and both take that breakpoint, the smallest mu consistent with the data)."""
    rng = np.random.default_rng(3)
    n, N = 400, 50
    fitter = NlsFitter("dugoff", C)
    est = NlsEstimator(NlsFitter("dugoff", C), np.deg2rad(1.0), mu0=0.5)
    # first 200 samples: 6-8 deg of slip on a mu = 0.7 road (saturated); then 1.5-2 deg with the force 3 %
    # above the linear tire (no sample saturates at any mu: the flat case)
    t = np.arange(n)
    alpha = np.where(t < 200, np.deg2rad(7.0 + np.sin(t / 15.0)), np.deg2rad(1.75 + 0.25 * np.sin(t / 10.0)))
    alpha = np.tile(alpha, (4, 1)) + rng.normal(0.0, 2e-4, (4, n))
    fz = 3500.0 + rng.normal(0.0, 30.0, (4, n))
    fy = np.where(t < 200, dugoff_fy(alpha, fz, 0.7, C[:, None]), 1.03 * -C[:, None] * np.tan(alpha))
    fy = fy + rng.normal(0.0, 20.0, (4, n))
    flat_warm = 0
    for k in range(N, n + 1):
        aw, yw, zw = alpha[:, k - N : k], fy[:, k - N : k], fz[:, k - N : k]
        warm_before = est.warm_fits
        out = est.step(aw, yw, zw, aw[:, -1], shifted=k > N)
        ref = fitter.fit(aw, yw, zw)
        ident = ref.mu_std < 0.05
        assert out.mu[ident] == pytest.approx(ref.mu[ident], abs=1e-6)
        # where the window cannot tell mu, the global search may still find a basin of J narrower than its grid
        # (a few 1e-4 in mu, mu_std ~ 80 here) that the warm start's grid check does not see
        assert out.mu == pytest.approx(ref.mu, abs=1e-3)
        if k - N >= 200:  # the window holds only the flat phase
            assert np.all(np.isinf(out.mu_std))
            top = (2.0 * C[:, None] * np.abs(np.tan(aw)) / zw).max(axis=1)
            assert out.mu == pytest.approx(top, rel=1e-12)
            flat_warm += est.warm_fits - warm_before
    assert flat_warm > 0.8 * (n + 1 - N - 200)  # the flat windows mostly need no global search
