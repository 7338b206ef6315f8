"""Arbiter: status per wheel (DESIGN.md value table), what is published, and a confidence that means something."""

import numpy as np
import pytest

from trfcd.estimation.arbiter import Arbiter, ArbiterParams
from trfcd.estimation.types import Status

C = np.array([45000.0, 45000.0, 45000.0, 45000.0])
THR = np.deg2rad(1.0)
FZ = np.full(4, 3000.0)


def _arb(**kw):
    return Arbiter(C, THR, 0.5, ArbiterParams(**kw))


def _step(arb, alpha=0.06, mu_tdnn=0.8, mu_nls=0.82, in_domain=True, fresh=True, std=0.01, excited=True):
    arb.step(
        np.broadcast_to(np.asarray(alpha, float), (4,)).copy(),
        FZ,
        np.broadcast_to(np.asarray(excited), (4,)).copy(),
        np.broadcast_to(np.asarray(mu_tdnn, float), (4,)).copy(),
        np.broadcast_to(np.asarray(in_domain), (4,)).copy(),
        np.broadcast_to(np.asarray(mu_nls, float), (4,)).copy(),
        np.broadcast_to(np.asarray(fresh), (4,)).copy(),
        np.broadcast_to(np.asarray(std, float), (4,)).copy(),
    )
    return arb


def test_holds_mu0_until_alpha_thres_then_tdnn():
    arb = _arb()
    _step(arb, alpha=0.5 * THR, excited=False)
    assert np.all(arb.status == Status.HOLD_LOW_EXCITATION)
    assert np.all(arb.mu == 0.5) and np.all(arb.confidence == 0.0)
    # one wheel crosses alpha_thres
    _step(arb, alpha=[2 * THR, 0.5 * THR, 0.5 * THR, 0.5 * THR], excited=[True, False, False, False])
    assert arb.status.tolist() == [Status.TDNN, *[Status.HOLD_LOW_EXCITATION] * 3]
    assert arb.mu[0] == 0.8 and np.all(arb.mu[1:] == 0.5)
    assert 0 < arb.confidence[0] <= 1 and np.all(arb.confidence[1:] == 0)


def test_excitation_lost_holds_last_value_with_decaying_confidence():
    arb = _arb(hold_tau_s=1.0)
    _step(arb, mu_tdnn=0.9, mu_nls=0.9)
    c0 = arb.confidence.copy()
    for _ in range(100):  # 1 s without excitation
        _step(arb, alpha=0.2 * THR, mu_tdnn=0.3, mu_nls=0.3, excited=False)
    assert np.all(arb.status == Status.HOLD_LOW_EXCITATION)
    assert np.all(arb.mu == 0.9)
    np.testing.assert_allclose(arb.confidence, c0 * np.exp(-1.0), rtol=1e-9)


def test_out_of_domain_falls_back_to_nls():
    arb = _arb()
    _step(arb, mu_tdnn=0.8, mu_nls=0.7, in_domain=[True, False, True, False])
    assert arb.status.tolist() == [Status.TDNN, Status.NLS_FALLBACK, Status.TDNN, Status.NLS_FALLBACK]
    np.testing.assert_allclose(arb.mu, [0.8, 0.7, 0.8, 0.7])
    _step(arb, mu_tdnn=np.nan, mu_nls=0.7)  # no finite TDNN output: NLS as well
    assert np.all(arb.status == Status.NLS_FALLBACK)


def test_persistent_disagreement_with_hysteresis():
    arb = _arb(disagree_threshold=0.1, disagree_cycles=20)
    for k in range(19):
        _step(arb, mu_tdnn=0.9, mu_nls=0.6)
        assert np.all(arb.status == Status.TDNN), k  # a short disagreement is tolerated
    _step(arb, mu_tdnn=0.9, mu_nls=0.6)
    assert np.all(arb.status == Status.NLS_FALLBACK) and np.all(arb.mu == 0.6)
    for _ in range(19):  # agreeing again: the counter runs down before TDNN is trusted again
        _step(arb, mu_tdnn=0.62, mu_nls=0.6)
        assert np.all(arb.status == Status.NLS_FALLBACK)
    _step(arb, mu_tdnn=0.62, mu_nls=0.6)
    assert np.all(arb.status == Status.TDNN)


def test_stale_and_fault_hold():
    arb = _arb(hold_tau_s=0.5)
    _step(arb, mu_tdnn=0.85, mu_nls=0.85)
    c0 = arb.confidence.copy()
    for _ in range(50):
        arb.stale()
    assert np.all(arb.status == Status.STALE_INPUT) and np.all(arb.mu == 0.85)
    np.testing.assert_allclose(arb.confidence, c0 * np.exp(-1.0), rtol=1e-9)
    arb.fault()
    assert np.all(arb.status == Status.FAULT) and np.all(arb.mu == 0.85) and np.all(arb.confidence == 0)
    _step(arb, mu_tdnn=0.8, mu_nls=0.8)  # resumes by itself
    assert np.all(arb.status == Status.TDNN) and np.all(arb.mu == 0.8)
    arb.init()
    assert np.all(arb.status == Status.INIT)


def test_confidence_grows_with_excitation_fit_and_agreement():
    def conf(**kw):
        return _step(_arb(), **kw).confidence[0]

    base = conf(alpha=0.05, std=0.02, mu_tdnn=0.8, mu_nls=0.8)
    assert 0 < base <= 1
    assert conf(alpha=0.02, std=0.02, mu_tdnn=0.8, mu_nls=0.8) < base  # less excitation
    assert conf(alpha=0.05, std=0.08, mu_tdnn=0.8, mu_nls=0.8) < base  # worse NLS identifiability
    assert conf(alpha=0.05, std=0.02, mu_tdnn=0.8, mu_nls=0.65) < base  # disagreement
    # saturated, perfectly identified and agreeing: close to 1
    assert conf(alpha=0.3, std=1e-4, mu_tdnn=0.8, mu_nls=0.8) == pytest.approx(1.0, abs=1e-3)
    # no excitation information from the NLS (linear window, mu_std inf): confidence 0
    assert conf(alpha=0.05, std=np.inf) == 0.0
    # excitation factor: |alpha| / atan(3 mu Fz / C_alpha)
    c_exc = 0.02 / np.arctan(3 * 0.8 * 3000 / 45000)
    assert conf(alpha=0.02, std=1e-6, mu_tdnn=0.8, mu_nls=0.8) == pytest.approx(c_exc, rel=1e-6)


def test_published_mu_is_clipped_to_dbc_range():
    arb = _step(_arb(), mu_tdnn=2.7, mu_nls=2.7)
    assert np.all(arb.mu == 2.0)
    arb = _step(_arb(), mu_tdnn=-0.2, mu_nls=0.0)
    assert np.all(arb.mu == 0.0)


def test_params_validation():
    assert ArbiterParams().validate() == []
    assert {k for k, _ in ArbiterParams(disagree_cycles=0, hold_tau_s=0.0).validate()} == {
        "disagree_cycles",
        "hold_tau_s",
    }


def test_car_outside_the_training_range_scales_the_tdnn_confidence():
    ref = _step(_arb(), mu_tdnn=0.8, mu_nls=0.82)
    arb = _arb()
    arb.step(
        np.full(4, 0.06),
        FZ,
        np.ones(4, bool),
        np.full(4, 0.8),
        np.ones(4, bool),
        np.full(4, 0.82),
        np.ones(4, bool),
        np.full(4, 0.01),
        car_in_domain=False,
    )
    assert np.all(arb.status == Status.TDNN) and np.all(arb.mu == ref.mu)
    np.testing.assert_allclose(arb.confidence, arb.params.fallback_factor * ref.confidence, rtol=1e-12)


def _low_mu_step(arb, mu_tdnn, mu_nls, fyfz_max, residual_n):
    w4 = lambda x: np.full(4, float(x))  # noqa: E731
    arb.step(
        w4(0.06), FZ, np.ones(4, bool), w4(mu_tdnn), np.ones(4, bool), w4(mu_nls), np.ones(4, bool), w4(0.01),
        True, w4(fyfz_max), w4(residual_n),
    )  # fmt: skip
    return arb


def test_below_the_trained_mu_range_the_nls_is_published():
    """On ice the net (trained on mu >= 0.3) reads ~0.25; a clean NLS fit at the limit reads 0.1: after
    disagree_cycles the NLS is published, and the TDNN again once the NLS is back inside the range."""
    arb = _arb(mu_trained_min=0.3, disagree_threshold=2.0, disagree_cycles=5)
    for _ in range(4):
        _low_mu_step(arb, 0.25, 0.10, 0.105, 3.0)
    assert (arb.status == int(Status.TDNN)).all()  # hysteresis: not yet
    _low_mu_step(arb, 0.25, 0.10, 0.105, 3.0)
    assert (arb.status == int(Status.NLS_FALLBACK)).all() and arb.mu == pytest.approx(0.10)
    for _ in range(5):
        _low_mu_step(arb, 0.32, 0.31, 0.30, 3.0)
    assert (arb.status == int(Status.TDNN)).all() and arb.mu == pytest.approx(0.32)


@pytest.mark.parametrize(
    ("mu_tdnn", "mu_nls", "fyfz_max", "residual_n", "why"),
    [
        (0.25, 0.27, 0.26, 3.0, "the NLS is inside the range (0.3 - margin 0.05)"),
        (0.08, 0.10, 0.105, 3.0, "the TDNN reads lower than the NLS"),
        (0.40, 0.12, 0.20, 3.0, "the window carries |Fy/Fz| 0.20 > 0.12 / 0.85: a bad fit"),
        (0.40, 0.12, 0.125, 80.0, "residual 80 N > 0.15 x 0.12 x 3000 N: a bad fit"),
    ],
)
def test_low_mu_check_keeps_the_tdnn(mu_tdnn, mu_nls, fyfz_max, residual_n, why):
    arb = _arb(mu_trained_min=0.3, disagree_threshold=2.0, disagree_cycles=5)
    for _ in range(20):
        _low_mu_step(arb, mu_tdnn, mu_nls, fyfz_max, residual_n)
    assert (arb.status == int(Status.TDNN)).all(), why


def test_low_mu_check_is_off_without_a_trained_range():
    off = _arb(disagree_threshold=2.0, disagree_cycles=5)  # mu_trained_min 0 (a card without it)
    for _ in range(20):
        _low_mu_step(off, 0.25, 0.10, 0.105, 3.0)
    assert (off.status == int(Status.TDNN)).all()


def test_in_the_low_mu_fallback_a_weak_window_keeps_it():
    """A sine on ice: at its zero crossings the window holds too little force for a clean fit. In the fallback such
    a window (the NLS below the range, the largest |Fy/Fz| below it too) keeps the counter; a clean fit inside the
    range counts it down as before."""
    arb = _arb(mu_trained_min=0.3, disagree_threshold=2.0, disagree_cycles=5)
    for _ in range(5):
        _low_mu_step(arb, 0.25, 0.10, 0.105, 3.0)
    assert (arb.status == int(Status.NLS_FALLBACK)).all()
    for _ in range(20):  # weak windows: fit ratio 0.10 / 0.2 fails, but 0.2 < 0.25 is no evidence of grip
        _low_mu_step(arb, 0.25, 0.10, 0.20, 3.0)
    assert (arb.status == int(Status.NLS_FALLBACK)).all()
    for _ in range(5):  # the window carries |Fy/Fz| 0.4: the tire grips more than the fallback's mu
        _low_mu_step(arb, 0.5, 0.10, 0.40, 3.0)
    assert (arb.status == int(Status.TDNN)).all()
