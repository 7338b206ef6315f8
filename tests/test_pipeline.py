"""Estimator: the whole chain per cycle, its batch helpers, robustness (non-finite, stale, gaps) and a simulated run."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from trfcd.config import Config, EstimatorConfig
from trfcd.errors import ConfigError
from trfcd.estimation.arbiter import ArbiterParams
from trfcd.estimation.forces import Forces
from trfcd.estimation.lowpass import LowPass
from trfcd.estimation.pipeline import Estimator, feature_windows, resolve_model
from trfcd.estimation.slip import slip_angles
from trfcd.estimation.tdnn import TdnnModel
from trfcd.estimation.tires import dugoff_fy
from trfcd.estimation.types import CYCLE_S, Input, Sample, Status
from trfcd.params import load_vehicle

VEHICLE = load_vehicle()
B = VEHICLE.body
EST = VEHICLE.estimator  # the perfect observer below uses the estimator's own cornering stiffness
C_ALPHA = np.array([EST.cornering_stiffness_front_n_rad] * 2 + [EST.cornering_stiffness_rear_n_rad] * 2)
THR = np.deg2rad(1.0)


class TireObserver:
    """A perfect force observer for the tests: Dugoff forces at the slip angles of the sample's own signals."""

    def __init__(self, mu=0.8, fz=(2600.0, 3400.0, 2300.0, 3000.0)):
        self.mu = np.broadcast_to(np.asarray(mu, float), (4,))
        self.fz = np.asarray(fz, float)
        self.calls = 0

    def reset(self):
        pass

    def step(self, sample, dt_s):
        self.calls += 1
        u, v, r = sample.velocity[0], sample.velocity[1], sample.gyro[2]
        with np.errstate(invalid="ignore"):
            alpha = slip_angles(u, v, r, sample.delta, B.a_m, B.b_m, B.half_track_m)
            fy = dugoff_fy(alpha, self.fz, self.mu, C_ALPHA)
        finite = bool(np.isfinite(fy).all())
        return Forces(fx=np.zeros(4), fy=fy, fz=self.fz.copy(), valid=finite)


def _samples(n, steer_rad, u=15.0, v=0.0, r=0.0, t0=1700000000.0, seed=0):
    """Samples of a car at speed u with front steer steer_rad[k] (rad, per cycle), small noise."""
    rng = np.random.default_rng(seed)
    steer = np.broadcast_to(np.asarray(steer_rad, float), (n,))
    out = []
    for k in range(n):
        d = steer[k] + rng.normal(0, 1e-4)
        out.append(
            Sample(
                t=t0 + k * CYCLE_S,
                accel=np.array([0.0, 0.0, -9.81]),
                gyro=np.array([0.0, 0.0, r]),
                velocity=np.array([u, v, 0.0]),
                delta=np.array([d, d, 0.0, 0.0]),
            )
        )
    return out


def _model(rng, taps=50, domain_alpha=(-0.2, 0.2), sign_canonical=False):
    return TdnnModel(
        rng.normal(0, 0.2, (8, 2 * taps)),
        rng.normal(0, 0.2, 8),
        rng.normal(0, 0.2, (1, 8)),
        np.zeros(1),
        np.zeros(2 * taps),
        np.r_[np.full(taps, 0.5), np.full(taps, 0.05)],
        0.8,
        0.2,
        taps=taps,
        sign_canonical=sign_canonical,
        domain_fyfz=(-1.2, 1.2),
        domain_alpha=domain_alpha,
    )


def _est(model=None, **kw):
    return Estimator(VEHICLE, model=model, observer=kw.pop("observer", TireObserver()), **kw)


def test_holds_mu0_then_estimates_after_alpha_thres():
    # steer ramps from 0 to -6 deg (left turn: alpha > 0) over 4 s
    steer = np.linspace(0.0, -np.deg2rad(6.0), 400)
    est = _est(_model(np.random.default_rng(0)))
    out = est.run(_samples(400, steer))
    alpha = out["alpha"]
    assert np.all(out["status"][:49] == Status.INIT)  # the 0.5 s windows fill first
    crossed = np.argmax(np.abs(alpha[:, 0]) > THR)
    assert 49 < crossed < 399
    before = slice(50, crossed)
    assert np.all(out["status"][before, 0] == Status.HOLD_LOW_EXCITATION)
    assert np.all(out["mu"][before, 0] == 0.5) and np.all(out["mu_nls"][before, 0] == 0.5)
    assert np.all(out["mu_tdnn"][before, 0] == 0.5)
    assert np.all(np.isin(out["status"][crossed:, 0], [Status.TDNN, Status.NLS_FALLBACK]))
    # the filtered slip angle is eq. 1 through the 5 Hz filter, and left turn -> alpha > 0, Fy < 0
    assert alpha[-1, 0] > 0 and out["fy"][-1, 0] < 0 and out["fy_fz"][-1, 0] < 0


def test_tdnn_holds_its_estimate_once_excitation_is_lost():
    # 2 s turn at -6 deg, then 3 s straight: after the last over-threshold sample leaves the 0.5 s window the
    # TDNN output is held (as the NLS), never the net's output on a window it was not trained on
    steer = np.r_[np.full(200, -np.deg2rad(6.0)), np.zeros(300)]
    out = _est(_model(np.random.default_rng(0))).run(_samples(500, steer))
    last = np.nonzero(np.abs(out["alpha"][:, 0]) > THR)[0].max()
    held = slice(last + 50, 500)
    assert out["mu_tdnn"][held, 0] == pytest.approx(out["mu_tdnn"][last + 49, 0], abs=0)
    assert np.all(out["status"][held, 0] == Status.HOLD_LOW_EXCITATION)
    assert np.ptp(out["mu_tdnn"][100:last, 0]) > 0  # while excited it moves


def test_extended_input_model_reads_the_load_and_the_axle_partner():
    """A model with the Fz and partner blocks gets exactly the ring's windows and the filtered loads."""
    from trfcd.estimation.tdnn import build_inputs, input_layout

    rng = np.random.default_rng(5)
    T = 50
    inputs = ("fy_fz", "alpha", "fz", "fy_fz_partner", "fz_partner")
    n_in = input_layout(inputs, T)[-1][1].stop
    x_std = np.r_[np.full(T, 0.5), np.full(T, 0.05), 500.0, np.full(T, 0.5), 500.0]
    x_mean = np.r_[np.zeros(2 * T), 3000.0, np.zeros(T), 3000.0]
    m = TdnnModel(
        rng.normal(0, 0.2, (8, n_in)), rng.normal(0, 0.2, 8), rng.normal(0, 0.2, (1, 8)), np.zeros(1),
        x_mean, x_std, 0.8, 0.2, taps=T, inputs=inputs, sign_canonical=True,
        domain_fyfz=(-1.2, 1.2), domain_alpha=(-0.2, 0.2),
    )  # fmt: skip
    steer = -np.deg2rad(4.0) * np.sin(np.linspace(0, 3, 200))
    est = _est(m, observer=TireObserver(fz=(2600.0, 3400.0, 2300.0, 3000.0)))
    for smp in _samples(200, steer, seed=2):
        e = est.step(smp)
    w = est.windows()
    x = build_inputs({"fy_fz": w[0], "alpha": w[1]}, {"fz": w[3][:, -1]}, inputs)
    assert x[0, 2 * T] == pytest.approx(2600.0) and x[0, -1] == pytest.approx(3400.0)  # fl's load, then fr's
    np.testing.assert_allclose(e.mu_tdnn[:2], m.predict_x(x)[:2], atol=1e-12)  # the (steered) front is excited
    assert np.all(e.mu_tdnn[2:] == 0.5)  # the rear never was: mu0


def test_nls_recovers_mu_through_the_chain():
    # steady cornering on a Dugoff tire, slow steer sweep so the window spans a range of slip angles
    steer = -np.deg2rad(5.0) - np.deg2rad(2.0) * np.sin(np.linspace(0, 6 * np.pi, 600))
    est = _est(False, observer=TireObserver(mu=[0.4, 0.6, 0.8, 1.0]))  # False: no TDNN, NLS only
    out = est.run(_samples(600, steer))
    assert out["mu_nls"][-1, :2] == pytest.approx([0.4, 0.6], abs=0.01)  # front wheels saturate
    assert np.all(out["status"][-1, :2] == Status.NLS_FALLBACK)  # no TDNN model given


def test_step_windows_equal_feature_windows_and_tdnn_inputs():
    rng = np.random.default_rng(1)
    m = _model(rng)
    steer = -np.deg2rad(4.0) * np.sin(np.linspace(0, 3, 300))
    samples = _samples(300, steer, seed=2)
    est = _est(m)
    ring_windows, mu_tdnn = [], []
    for s in samples:
        e = est.step(s)
        if est.fill == est.taps:
            ring_windows.append(est.windows()[:2].copy())
            mu_tdnn.append(e.mu_tdnn)
    feats = _est(m).features(samples)
    (wfz, wa), idx = feature_windows(feats, taps=50)
    assert len(idx) == len(ring_windows) == 251
    np.testing.assert_array_equal(wfz, np.array([w[0] for w in ring_windows]))
    np.testing.assert_array_equal(wa, np.array([w[1] for w in ring_windows]))
    raw = m.predict_batch(wfz.reshape(-1, 50), wa.reshape(-1, 50)).reshape(-1, 4)
    active = np.array(mu_tdnn) != 0.5
    np.testing.assert_allclose(np.array(mu_tdnn)[active], raw[active], atol=1e-12)
    # the filtered features are the 5 Hz filter of eq. 1's slip angles
    u = np.array([s.velocity[0] for s in samples])
    d = np.array([s.delta for s in samples])
    a_raw = slip_angles(u, 0 * u, 0 * u, d, B.a_m, B.b_m, B.half_track_m)
    np.testing.assert_allclose(feats["alpha"], LowPass(4).filter_batch(a_raw), atol=1e-15)


def test_the_nls_checker_runs_after_the_estimate_on_the_same_windows():
    """The arbiter of cycle k uses the NLS fit of cycle k-1's windows; running it early (run_checker, as the daemon
    does once a cycle's frames are out) or late (at the next step) gives the same cycles."""
    from trfcd.estimation.nls import NlsEstimator, NlsFitter

    steer = -np.deg2rad(5.0) - np.deg2rad(2.0) * np.sin(np.linspace(0, 6 * np.pi, 300))
    samples = _samples(300, steer, seed=5)
    mus = [0.4, 0.6, 0.8, 1.0]
    lazy = _est(_model(np.random.default_rng(4)), observer=TireObserver(mu=mus))
    eager = _est(_model(np.random.default_rng(4)), observer=TireObserver(mu=mus))
    ref = NlsEstimator(NlsFitter("dugoff", C_ALPHA), THR, 0.5)
    ref_mu = []  # the reference NLS on each estimating cycle's windows, in the estimator's order
    checked = 0
    for s in samples:
        a = lazy.step(s)
        b = eager.step(s)
        for k in ("mu", "confidence", "mu_nls", "mu_tdnn", "fy"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        np.testing.assert_array_equal(a.status, b.status)
        if ref_mu:  # this cycle's Estimate carries the fit of the previous estimating cycle's windows
            np.testing.assert_allclose(a.mu_nls, ref_mu[-1], atol=1e-12)
            checked += 1
        if eager.fill == eager.taps and eager._checker_due is not None:
            win = eager.windows()
            excited = np.max(np.abs(win[1]), axis=1) > THR
            ref_mu.append(ref.step(win[1], win[2], win[3], eager._filtered[8:12], excited).mu.copy())
        eager.run_checker()
        assert eager._checker_due is None
    assert checked > 200
    assert lazy.nls.mu[:2] == pytest.approx(mus[:2], abs=0.02)  # the front tires saturate: the NLS finds mu


def test_deterministic():
    steer = -np.deg2rad(5.0) * np.ones(200)
    a = _est(_model(np.random.default_rng(3))).run(_samples(200, steer, seed=4))
    b = _est(_model(np.random.default_rng(3))).run(_samples(200, steer, seed=4))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_non_finite_input_is_a_fault_cycle_and_never_raises():
    steer = -np.deg2rad(5.0) * np.ones(300)
    samples = _samples(300, steer)
    for k in (150, 151, 152):
        samples[k].velocity[1] = np.nan
    samples[200].delta[0] = np.inf
    samples[210].t = np.nan
    est = _est(_model(np.random.default_rng(5)))
    out = est.run(samples)
    assert np.all(out["status"][[150, 151, 152, 200]] == Status.FAULT)
    assert np.all(out["confidence"][[150, 151, 152, 200]] == 0)
    np.testing.assert_array_equal(out["mu"][150], out["mu"][149])  # held
    assert np.all(np.isfinite(est.lowpass.state)) and np.all(np.isfinite(est.windows()))
    assert np.all(np.isin(out["status"][220:, :2], [Status.TDNN, Status.NLS_FALLBACK]))  # recovered by itself
    assert np.all(out["status"][220:, 2:] == Status.HOLD_LOW_EXCITATION)  # rear: no slip in this drive


def test_stale_required_input_holds_and_resumes():
    steer = -np.deg2rad(5.0) * np.ones(400)
    samples = _samples(400, steer)
    for k in range(200, 240):  # 0.4 s without the steering message
        samples[k].stale = int(Input.STEERING)
    samples[300].stale = int(Input.WHEEL_SPEED)  # not a required input: estimation goes on
    samples[310].stale = int(Input.SUSPENSION)  # nor is the suspension (the loads are then quasi-static)
    samples[320].stale = int(Input.GNSS_VELOCITY)  # nor the GNSS/INS velocity (u from the wheel speeds) ...
    samples[330].stale = int(Input.GNSS_VELOCITY | Input.WHEEL_SPEED)  # ... but one of them must give the speed
    obs = TireObserver()
    est = _est(_model(np.random.default_rng(6)), observer=obs)
    out = est.run(samples)
    assert np.all(out["status"][200:240] == Status.STALE_INPUT)
    np.testing.assert_array_equal(out["mu"][239], out["mu"][199])
    assert np.all(np.diff(out["confidence"][200:240], axis=0) <= 0)  # decaying
    assert obs.calls == 400 - 41  # the chain did not step while stale
    live = np.r_[240:330, 331:400]  # (cycle 330 had no speed: below)
    assert np.all(np.isin(out["status"][live, :2], [Status.TDNN, Status.NLS_FALLBACK]))  # short gap: no restart
    assert all(out["status"][k, 0] != Status.STALE_INPUT for k in (300, 310, 320))
    assert np.all(out["status"][330] == Status.STALE_INPUT)


def test_long_gap_restarts_chain_and_refills():
    steer = -np.deg2rad(5.0) * np.ones(150)
    samples = _samples(150, steer) + _samples(150, steer, t0=1700000000.0 + 10.0)  # 8.5 s of silence
    est = _est(_model(np.random.default_rng(7)))
    out = est.run(samples)
    assert est.segment == 1
    assert np.all(out["status"][150:199] == Status.INIT)
    np.testing.assert_array_equal(out["mu"][150], out["mu"][149])  # the held value survives the restart
    assert np.all(np.isin(out["status"][199:, :2], [Status.TDNN, Status.NLS_FALLBACK]))
    # the first cycle after the refill has no NLS fit of its windows' predecessor (that was before the restart):
    # no confidence from the checker; the next one has
    assert np.all(out["confidence"][199, :2] == 0.0) and np.all(out["confidence"][200, :2] > 0.0)
    assert np.all(out["confidence"][148, :2] > 0.0)
    feats = _est(_model(np.random.default_rng(7))).features(samples)
    _, idx = feature_windows(feats)
    assert len(idx) == 2 * (150 - 49)  # no window spans the restart


def test_out_of_training_domain_falls_back():
    steer = -np.deg2rad(8.0) * np.ones(200)  # alpha ~ 0.14 rad, outside a 0.05 rad training range
    out = _est(_model(np.random.default_rng(8), domain_alpha=(-0.05, 0.05))).run(_samples(200, steer))
    assert np.all(out["status"][60:, :2] == Status.NLS_FALLBACK)
    out = _est(_model(np.random.default_rng(8), domain_alpha=(-0.2, 0.2))).run(_samples(200, steer))
    assert np.all(out["status"][60:, :2] == Status.TDNN)


def test_each_input_has_its_own_domain_margin_and_the_window_returns_to_the_domain():
    # the front slip angle reaches ~0.14 rad for 1 s, then 0: in widths of the (-0.05, 0.05) training range that is
    # (0.14 - 0.05) / 0.1 ~ 0.9 outside; Fy/Fz and the load stay inside theirs
    steer = -np.deg2rad(np.r_[np.full(150, 8.0), np.zeros(150)])
    model = _model(np.random.default_rng(8), domain_alpha=(-0.05, 0.05))
    est = _est(model)
    samples = _samples(300, steer)
    seen = []
    for k, s in enumerate(samples):
        est.step(s)
        if k == 140:
            seen = est.domain_excursion.copy()  # (fy_fz, alpha, fz) x wheel: the largest in each window
    assert seen.shape == (3, 4)
    assert np.all(seen[0] == 0.0) and np.all(seen[2] == 0.0)
    assert np.all((seen[1, :2] > 0.7) & (seen[1, :2] < 1.0)) and np.all(seen[1, 2:] == 0.0)
    for margin, status in ((0.5, Status.NLS_FALLBACK), (1.0, Status.TDNN)):
        params = dataclasses.replace(ArbiterParams(), domain_margin_alpha=margin)
        out = _est(model, arbiter_params=params).run(samples)
        assert np.all(out["status"][60:150, :2] == status)
    # a margin on another input changes nothing here
    params = dataclasses.replace(ArbiterParams(), domain_margin_fy_fz=5.0, domain_margin_fz=5.0)
    out = _est(model, arbiter_params=params).run(samples)
    assert np.all(out["status"][60:150, :2] == Status.NLS_FALLBACK)
    # the window is back in the domain once the last sample outside has left it (50 taps)
    est = _est(model)
    for s in samples[:240]:
        est.step(s)
    assert np.all(est.domain_excursion[1, :2] == 0.0)


def test_from_config_and_model_errors(tmp_path):
    rng = np.random.default_rng(9)
    path = _model(rng).save(tmp_path / "tdnn.npz", card={"seed": 1})
    est = Estimator.from_config(Config(estimator=EstimatorConfig(model=str(path), nls_model="brush", mu0=0.4)))
    assert est.model is not None and est.model_id == est.model.model_id != 0
    assert est.nls.fitter.model == "brush" and est.mu0 == 0.4
    assert est.alpha_threshold_rad == pytest.approx(THR) and est.observer.use_suspension
    qs = Estimator.from_config(Config(estimator=EstimatorConfig(model=str(path), wheel_loads="quasi_static")))
    assert not qs.observer.use_suspension
    with pytest.raises(ConfigError, match=r"missing\.npz"):
        Estimator.from_config(Config(estimator=EstimatorConfig(model=str(tmp_path / "missing.npz"))))
    rel = Estimator.from_config(Config(estimator=EstimatorConfig(model="tdnn.npz")), config_file=tmp_path / "x.toml")
    assert rel.model is not None and rel.model.path == path
    # None and True both mean the shipped net, False none
    assert resolve_model(True).sha256 == resolve_model(None).sha256 != ""
    assert resolve_model(False) is None


def test_simulated_scenario_through_the_real_observer():
    sim = pytest.importorskip("sim_bridge.simulate")
    from sim_bridge.frames import samples as sim_samples
    from sim_bridge.scenario import scenario_from_dict

    scenario = scenario_from_dict(
        {
            "duration_s": 6.0,
            "speed_m_s": 10.0,
            "seed": 3,
            "steering": {"input": "road_wheel", "unit": "deg", "type": "constant", "value": -12.0},
            "mu": {"all": 0.6},
        },
        name="short_left_turn",
    )
    res = sim.simulate(scenario)
    est = Estimator(VEHICLE, model=_model(np.random.default_rng(10), domain_alpha=(-0.3, 0.3)))
    out = est.run(sim_samples(res))
    st = out["status"]
    assert np.all(st[:49] == Status.INIT)  # incl. the observer's initialising cycle: not a fault
    assert np.all(st != Status.FAULT)
    assert np.all(np.isin(st[-100:, :2], [Status.TDNN, Status.NLS_FALLBACK]))
    tr = res.truth
    # the chain sees the physics: left turn -> alpha > 0, Fy < 0 on the front wheels; filtered alpha near truth
    assert np.all(out["alpha"][-100:, :2] > 0) and np.all(out["fy"][-100:, :2] < 0)
    assert np.abs(out["alpha"][-100:, :2] - tr["alpha"][-100:, :2]).mean() < 0.02
    # the front tires are near saturation at mu 0.6: the NLS (Dugoff, model-mismatched) lands near the truth
    assert np.abs(out["mu_nls"][-100:, :2] - 0.6).mean() < 0.2
    assert np.all((out["confidence"] >= 0) & (out["confidence"] <= 1))
    # on the chain's own windows, the NLS fitter finds scipy.optimize.least_squares' minimum
    from scipy.optimize import least_squares

    _, wa, wy, wz = est.windows()
    fit = est.nls.fitter.fit(wa, wy, wz)
    compared = 0
    for w in range(4):
        if not fit.mu_std[w] < 0.2:
            continue
        compared += 1
        ref = min(
            (
                least_squares(lambda m, w=w: dugoff_fy(wa[w], wz[w], m[0], C_ALPHA[w]) - wy[w], [x0], bounds=(0.05, 2))
                for x0 in (0.2, 0.7, 1.5)
            ),
            key=lambda r: r.cost,
        )
        assert fit.mu[w] == pytest.approx(ref.x[0], abs=1e-3)
    assert compared >= 2


def test_model_card_sets_arbiter_params(tmp_path):
    rng = np.random.default_rng(11)
    path = _model(rng).save(
        tmp_path / "tdnn.npz", card={"arbiter": {"disagree_threshold": 0.07, "disagree_cycles": 30}}
    )
    est = Estimator(VEHICLE, model=path, observer=TireObserver())
    assert est.arbiter.params.disagree_threshold == 0.07 and est.arbiter.params.disagree_cycles == 30
    bad = _model(rng).save(tmp_path / "bad.npz", card={"arbiter": {"disagree_cycles": 0.5, "selection": {"x": 1}}})
    with pytest.raises(ConfigError, match=r"arbiter\.disagree_cycles"):
        Estimator(VEHICLE, model=bad, observer=TireObserver())


def test_slow_car_is_not_excited():
    # 1 m/s with GNSS-like lateral velocity noise: eq. 1 gives several degrees of "slip" that is not excitation
    rng = np.random.default_rng(12)
    samples = _samples(300, 0.0, u=1.0)
    for s in samples:
        s.velocity[1] = rng.normal(0, 0.1)
    out = _est(_model(rng)).run(samples)
    assert np.abs(out["alpha"][50:, 0]).max() > THR  # the raw signal does cross alpha_thres
    assert np.all(out["status"][49:] == Status.HOLD_LOW_EXCITATION)
    assert np.all(out["mu"] == 0.5)


def test_model_card_sets_the_fusion_and_the_estimator_fuses_the_windows(tmp_path):
    """The card's "fusion" table drives mu_tdnn; mu_window stays the net's own output on the latest window."""
    from trfcd.estimation.fusion import MuFusion

    rng = np.random.default_rng(13)
    fusion = {"s_edges": [0.5, 0.95], "sd": [0.2, 0.1, 0.03], "q_per_s": 0.01, "selection": {"how": "test"}}
    m = _model(rng)
    path = m.save(tmp_path / "tdnn.npz", card={"fusion": fusion})
    steer = -np.deg2rad(4.0) * np.sin(np.linspace(0, 3, 300))
    samples = _samples(300, steer, seed=2)
    est = Estimator(VEHICLE, model=path, observer=TireObserver())
    assert est.fusion_params is not None and est.fusion_params.q_per_s == 0.01
    raw = Estimator(VEHICLE, model=path, observer=TireObserver(), fusion_params=False)
    ref = MuFusion(est.fusion_params)
    for k, s in enumerate(samples):
        e, r = est.step(s), raw.step(s)
        ref.predict(CYCLE_S if k == 0 else s.t - samples[k - 1].t)  # the bus time, every cycle
        np.testing.assert_array_equal(e.mu_window, r.mu_tdnn)  # the raw path is the identity fusion
        if est.fill == est.taps:
            excited = np.array([a < est.taps for a in est._exc_age])
            fresh = np.where(excited, e.mu_window, np.nan)  # the window estimate of this cycle where excited
            np.testing.assert_allclose(e.mu_tdnn, ref.step(np.nan_to_num(fresh), e.fy_fz, excited), atol=1e-12)
    assert np.any(np.abs(e.mu_tdnn - e.mu_window) > 1e-3)  # the fusion does something
    assert np.all(np.isfinite(e.mu_tdnn_std[:2])) and np.all(e.mu_tdnn_std[:2] < 0.3)
    # 30 s of bus silence: the chain restarts and holds mu, and the fusion no longer trusts it as much
    last = samples[-1]
    after = est.step(
        Sample(t=last.t + 30.0, accel=last.accel, gyro=last.gyro, velocity=last.velocity, delta=last.delta)
    )
    np.testing.assert_array_equal(after.mu_tdnn, e.mu_tdnn)
    np.testing.assert_allclose(after.mu_tdnn_std**2, e.mu_tdnn_std**2 + 0.01 * 30.0, rtol=1e-9)
    # a fusion the selection declined leaves only its notes in the card: the identity
    declined = m.save(tmp_path / "declined.npz", card={"fusion": {"selection": {"rms_by_q": {"none": 0.1}}}})
    assert Estimator(VEHICLE, model=declined, observer=TireObserver()).fusion_params is None
    bad = m.save(tmp_path / "bad.npz", card={"fusion": {**fusion, "q_per_s": 0.0}})
    with pytest.raises(ConfigError, match=r"bad\.json: fusion\.q_per_s"):
        Estimator(VEHICLE, model=bad, observer=TireObserver())


def _steady_turn(duration_s: float, seed: int, vehicle: dict | None = None) -> list:
    """The bus samples of a simulated 12 deg left turn at 10 m/s on mu 0.6 (the car: `vehicle` overrides)."""
    sim = pytest.importorskip("sim_bridge.simulate")
    from sim_bridge.frames import samples as sim_samples
    from sim_bridge.scenario import scenario_from_dict

    d = {
        "duration_s": duration_s,
        "speed_m_s": 10.0,
        "seed": seed,
        "steering": {"input": "road_wheel", "unit": "deg", "type": "constant", "value": -12.0},
        "mu": {"all": 0.6},
    }
    if vehicle:
        d["vehicle"] = vehicle
    return sim_samples(sim.simulate(scenario_from_dict(d, name="turn")))


def test_a_car_outside_the_trained_mass_range_lowers_the_tdnn_confidence(caplog):
    """The shipped card's input_ranges.mass_scale: a car the observer weighs 18 % above the data sheet (trained:
    x0.88-1.15) keeps its TDNN estimates, at fallback_factor of their confidence; logged once."""
    import logging

    pytest.importorskip("sim_bridge.simulate")
    from trfcd.training.export import default_model_path

    def drive(mass_kg):
        return _steady_turn(6.0, 3, {"body": {"mass_kg": mass_kg}})

    model = TdnnModel.load(default_model_path())
    assert model.card["input_ranges"]["mass_scale"] == [0.88, 1.15]
    heavy = drive(1300.0)
    caplog.set_level(logging.INFO, logger="trfcd.estimation.pipeline")
    est = Estimator(VEHICLE, model=model)
    out = est.run(heavy)
    warned = [r for r in caplog.records if "outside the TDNN's training range" in r.getMessage()]
    assert len(warned) == 1 and "1300 kg" in warned[0].getMessage()
    unchecked = Estimator(VEHICLE, model=model)
    unchecked._dom_mass_kg = None  # the same estimator without the check
    ref = unchecked.run(heavy)
    np.testing.assert_array_equal(out["mu"], ref["mu"])
    tdnn = (out["status"] == Status.TDNN) & (ref["confidence"] > 0)
    assert tdnn[-100:].all()
    f = est.arbiter_params.fallback_factor
    np.testing.assert_allclose(out["confidence"][tdnn], f * ref["confidence"][tdnn], rtol=1e-12)
    caplog.clear()
    Estimator(VEHICLE, model=model).run(drive(1100.0))  # the data-sheet car: no warning
    assert not [r for r in caplog.records if "training range" in r.getMessage()]


def test_a_net_trained_for_another_car_lowers_the_tdnn_confidence(caplog, tmp_path):
    """The card's data.vehicle.digest names the data sheet the net was trained for: configured for another car,
    the estimator logs it once and keeps the TDNN's estimates at fallback_factor of their confidence."""
    import json
    import logging
    import shutil

    pytest.importorskip("sim_bridge.simulate")
    from trfcd.params import vehicle_digest
    from trfcd.training.export import default_model_path

    shipped = default_model_path()
    assert json.loads(shipped.with_suffix(".json").read_text())["data"]["vehicle"]["digest"] == vehicle_digest(VEHICLE)
    other = tmp_path / "other.npz"
    shutil.copy(shipped, other)
    card = json.loads(shipped.with_suffix(".json").read_text())
    card["data"]["vehicle"]["digest"] = "0123456789abcdef"
    other.with_suffix(".json").write_text(json.dumps(card))
    smp = _steady_turn(5.0, 4)
    caplog.set_level(logging.WARNING, logger="trfcd.estimation.pipeline")
    ref = Estimator(VEHICLE, model=shipped).run(smp)
    assert not caplog.records
    est = Estimator(VEHICLE, model=other)
    out = est.run(smp)
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 1 and "trained for another car" in warned[0] and "0123456789abcdef" in warned[0]
    np.testing.assert_array_equal(out["mu"], ref["mu"])
    tdnn = (out["status"] == Status.TDNN) & (ref["confidence"] > 0)
    assert tdnn[-100:].all()
    f = est.arbiter_params.fallback_factor
    np.testing.assert_allclose(out["confidence"][tdnn], f * ref["confidence"][tdnn], rtol=1e-12)
    caplog.clear()  # a second estimator for the same pair (evaluate builds one per scenario): not logged again
    again = Estimator(VEHICLE, model=other).run(smp)
    assert not caplog.records
    np.testing.assert_array_equal(again["confidence"], out["confidence"])


def test_car_input_scales_map_another_car_onto_the_trained_one():
    """alpha x (C_alpha / Fz0)_car / (C_alpha / Fz0)_trained and Fz x Fz0_trained / Fz0_car, per axle; nothing to
    scale for the trained car itself or for a card without the record."""
    import dataclasses

    from trfcd.estimation.pipeline import car_input_scales
    from trfcd.params import static_wheel_loads_n
    from trfcd.training.export import default_model_path

    model = TdnnModel.load(default_model_path())
    assert car_input_scales(model, VEHICLE) is None
    est = VEHICLE.estimator
    stiffer = dataclasses.replace(
        VEHICLE,
        estimator=dataclasses.replace(est, cornering_stiffness_front_n_rad=1.2 * est.cornering_stiffness_front_n_rad),
    )
    sa, sz = car_input_scales(model, stiffer)
    np.testing.assert_allclose(sa, [1.2, 1.2, 1.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(sz, 1.0, rtol=1e-12)
    heavier = dataclasses.replace(VEHICLE, body=dataclasses.replace(VEHICLE.body, mass_kg=1.25 * VEHICLE.body.mass_kg))
    assert static_wheel_loads_n(heavier)[0] == pytest.approx(1.25 * static_wheel_loads_n(VEHICLE)[0])
    sa, sz = car_input_scales(model, heavier)
    np.testing.assert_allclose(sa, 0.8, rtol=1e-12)  # the same C_alpha on 25 % more load: a flatter Fy/Fz curve
    np.testing.assert_allclose(sz, 0.8, rtol=1e-12)
    for key in ("c_alpha_n_rad", "static_load_n"):  # a card from before the record: not scaled
        del model.card["data"]["vehicle"][key]
    assert car_input_scales(model, stiffer) is None


def test_a_net_reads_a_stiffer_tire_through_its_data_sheet():
    """The data-sheet car on a tire 17 % stiffer (benchmarks/cars/stiff_tire.toml, its data sheet's C_alpha the
    tire's): in a steady turn at 0.75 of the limit the shipped net, trained on the softer tire, takes the steeper
    curve for grip (reads 0.25-0.30 high). With the slip angles scaled by the two data sheets' C_alpha it reads
    within 0.12, the scaling taking at least 60 % of the error away (stop 17's net: +0.06 / +0.10)."""
    sim = pytest.importorskip("sim_bridge.simulate")
    from sim_bridge.frames import samples as sim_samples
    from sim_bridge.scenario import scenario_from_dict
    from trfcd.training.dataset import REPO_ROOT

    car = load_vehicle(REPO_ROOT / "benchmarks" / "cars" / "stiff_tire.toml")
    lat = car.tire.lateral
    d = {
        "duration_s": 10.0,
        "speed_m_s": 16.0,
        "seed": 5,
        "steering": {"input": "road_wheel", "unit": "deg", "type": "constant", "value": -5.0},
        "mu": {"all": 0.7},
        "vehicle": {"tire": {"lateral": {"C": lat.C, "E": lat.E, "stiffness_c1": lat.stiffness_c1}}},
    }
    smp = sim_samples(sim.simulate(scenario_from_dict(d, name="stiff turn")))
    scaled = Estimator(car).run(smp)["mu"][-300:, :2].mean(axis=0)
    plain = Estimator(car, car_scaling=False).run(smp)["mu"][-300:, :2].mean(axis=0)
    assert np.all(plain - 0.7 > 0.15), plain
    assert np.all(np.abs(scaled - 0.7) < 0.12), scaled
    assert np.all(np.abs(scaled - 0.7) < 0.4 * (plain - 0.7)), (plain, scaled)


@pytest.mark.parametrize("bad", [[40540.0], [40540.0, -1.0], [40540.0, float("nan")], "stiff", None])
def test_a_card_with_a_broken_car_record_is_a_clear_error(tmp_path, bad):
    """A weights file whose card records its car's C_alpha wrongly fails to load into an estimator for another
    car with one line naming the card (trfcd's CLI prints it without a traceback)."""
    import json
    import shutil

    from trfcd.training.export import default_model_path

    shipped = default_model_path()
    other = tmp_path / "other.npz"
    shutil.copy(shipped, other)
    card = json.loads(shipped.with_suffix(".json").read_text())
    card["data"]["vehicle"]["c_alpha_n_rad"] = bad
    other.with_suffix(".json").write_text(json.dumps(card))
    car = load_vehicle(overrides={"body": {"mass_kg": 1200.0}})
    with pytest.raises(ConfigError, match=r"other\.json: data\.vehicle\.c_alpha_n_rad and static_load_n"):
        Estimator(car, model=other)


def test_a_c_alpha_left_from_the_trained_car_is_logged(caplog):
    """A data sheet edited for a heavier car whose C_alpha is still the trained car's: the scaling would read the
    new loads through an old stiffness, so the estimator says so once, naming the keys to set. A car with its own
    C_alpha, or the same loads, is not flagged."""
    import dataclasses
    import logging

    from trfcd.estimation.pipeline import stale_c_alpha
    from trfcd.training.export import default_model_path

    model = TdnnModel.load(default_model_path())
    heavier = dataclasses.replace(VEHICLE, body=dataclasses.replace(VEHICLE.body, mass_kg=1.2 * VEHICLE.body.mass_kg))
    assert stale_c_alpha(model, heavier) == pytest.approx(0.2)
    assert stale_c_alpha(model, VEHICLE) is None
    est = dataclasses.replace(heavier.estimator, cornering_stiffness_front_n_rad=48000.0)
    assert stale_c_alpha(model, dataclasses.replace(heavier, estimator=est)) is None
    caplog.set_level(logging.WARNING, logger="trfcd.estimation.pipeline")
    Estimator(heavier, model=model)
    Estimator(heavier, model=model)
    stale = [r.getMessage() for r in caplog.records if "C_alpha is the one" in r.getMessage()]
    assert len(stale) == 1 and "up to 20 %" in stale[0] and "cornering_stiffness_front_n_rad" in stale[0]


def test_on_ice_the_nls_is_published_where_the_net_reads_its_training_floor():
    """Glare ice (mu 0.1) lies below the shipped net's training range (0.3-1.2): the net reads 0.2-0.25 there,
    while the NLS fit of a front tire at its limit reads ~0.09. The arbiter publishes the NLS (NLS_FALLBACK)."""
    from sim_bridge.scenario import load_scenario

    sim = pytest.importorskip("sim_bridge.simulate")
    from sim_bridge.frames import samples as sim_samples

    ice = Path(__file__).resolve().parents[1] / "benchmarks" / "scenarios" / "ice_turn.toml"
    rec = Estimator(VEHICLE).run(sim_samples(sim.simulate(load_scenario(ice))))
    last = slice(-200, None)  # the last 2 s of the steady turn
    front = rec["status"][last, :2]
    assert (front == int(Status.NLS_FALLBACK)).all()
    assert np.abs(rec["mu"][last, :2] - 0.1).max() < 0.03  # within 0.03 of the true 0.1
    assert rec["mu_tdnn"][last, :2].min() > 0.18  # the net alone: about twice the truth


@pytest.mark.parametrize(
    "lacks",
    [Input.SUSPENSION, Input.GNSS_VELOCITY, Input.SUSPENSION | Input.GNSS_VELOCITY, Input.WHEEL_SPEED, Input.TORQUE],
)
def test_the_whole_chain_goes_on_without_an_optional_sensor(lacks):
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.evaluate import rms_from_first_active

    res = simulate(load_scenario("sine_steer"))
    smp = samples(res)
    mu_true = np.asarray(res.truth["mu"])[: len(smp)]
    rms = {}
    for out in (False, True):
        est = Estimator(VEHICLE)  # the shipped net
        cycles = [est.step(s.without(lacks) if out else s) for s in smp]  # never received: zeros, stale
        status = np.array([e.status for e in cycles])
        assert not np.any(status == Status.STALE_INPUT) and np.any(status == Status.TDNN)
        assert all((e.stale & lacks == lacks) == out for e in cycles)  # the outage is on every estimate
        mu = np.array([e.mu for e in cycles])
        rms[out] = np.mean(rms_from_first_active(mu, mu_true, status)[:2])
    # the quasi-static loads and the wheel speeds' u cost little: 0.055 here, 0.063 without the suspension (0.0751
    # -> 0.0795 on the 12 evaluation scenarios), 0.053 without the GNSS (0.0737), 0.053 without the wheel speeds
    # (0.0754; before their spins followed the hubs, 0.36 here and 0.305)
    assert rms[True] < rms[False] + 0.02 and rms[True] < 0.1


def test_a_failed_torque_signal_is_flagged_on_the_estimates_and_in_the_sensor_report():
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.evaluate import rms_from_first_active

    res = simulate(load_scenario("sine_steer"))
    smp = samples(res)
    mu_true = np.asarray(res.truth["mu"])[: len(smp)]
    for k in range(500, len(smp)):  # fl reports 500 N m from 5 s on: an undriven wheel, no brake applied
        smp[k] = dataclasses.replace(smp[k], torque=smp[k].torque + np.array([500.0, 0.0, 0.0, 0.0]))
    est = Estimator(VEHICLE)
    cycles = [est.step(s) for s in smp]
    flagged = [k for k, e in enumerate(cycles) if e.stale & int(Input.TORQUE)]
    assert flagged[0] >= 500 and flagged[0] <= 510 and flagged[-1] == len(smp) - 1
    assert est.sensor_report()["torque_faults"] == 1
    status = np.array([e.status for e in cycles])
    rms = np.mean(rms_from_first_active(np.array([e.mu for e in cycles]), mu_true, status)[:2])
    # 0.048 measured, against 0.055 with the sound signal; believed, the phantom read 0.36
    assert rms < 0.07


def test_a_failed_gnss_velocity_is_flagged_and_the_wheels_carry_the_estimates():
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.evaluate import rms_from_first_active

    accel = Path(__file__).resolve().parents[1] / "benchmarks" / "scenarios" / "const_steer_accel.toml"
    res = simulate(load_scenario(accel))  # constant steer while speeding up: a frozen reading drifts off
    smp = samples(res)
    mu_true = np.asarray(res.truth["mu"])[: len(smp)]
    for k in range(500, len(smp)):
        smp[k] = dataclasses.replace(smp[k], velocity=smp[500].velocity.copy())
    est = Estimator(VEHICLE)
    cycles = [est.step(s) for s in smp]
    flagged = [k for k, e in enumerate(cycles) if e.stale & int(Input.GNSS_VELOCITY)]
    assert flagged and flagged[0] > 500 and flagged[-1] == len(smp) - 1
    assert est.sensor_report()["gnss_velocity_faults"] == 1
    status = np.array([e.status for e in cycles])
    rms = np.mean(rms_from_first_active(np.array([e.mu for e in cycles]), mu_true, status)[:2])
    # 0.057 measured, as with the sound reading (0.058); believed, the frozen reading read 0.26
    assert rms < 0.08
