"""The fusion of window estimates over time (trfcd.estimation.fusion) and its selection from data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trfcd.errors import ConfigError
from trfcd.estimation.fusion import FusionParams, MuFusion
from trfcd.estimation.types import CYCLE_S
from trfcd.tomlconfig import load_dataclass
from trfcd.training.fusion_select import choose_fusion, fused_runs, scored_rms
from trfcd.training.threshold import ValidationRun

# a window estimate at s >= 0.95 is good to 0.03, one in the linear region (s < 0.5) only to 0.2
PARAMS = FusionParams(s_edges=(0.5, 0.95), sd=(0.2, 0.1, 0.03), q_per_s=0.01)
ON = np.ones(4, dtype=bool)
OFF = np.zeros(4, dtype=bool)


def _steps(f: MuFusion, z: float, ratio: float, n: int, excited: np.ndarray = ON) -> np.ndarray:
    """n cycles of 10 ms, each with the same window estimate z and force ratio."""
    out = None
    for _ in range(n):
        f.predict(CYCLE_S)
        out = f.step(np.full(4, z), np.full(4, ratio), excited)
    return out


def test_identity_takes_excited_windows_and_holds_otherwise():
    f = MuFusion(None, mu0=0.5)
    assert np.all(f.step(np.full(4, 0.8), np.full(4, 0.3), np.array([1, 0, 1, 0], bool)) == [0.8, 0.5, 0.8, 0.5])
    assert np.all(f.step(np.full(4, 0.2), np.full(4, 0.1), OFF) == [0.8, 0.5, 0.8, 0.5])
    assert np.all(np.isnan(f.std))


def test_a_saturated_window_moves_the_estimate_quickly_a_linear_one_slowly():
    # at the limit (s = 0.7 / 0.7 = 1) the filter follows a new road within 0.1 s
    sat = MuFusion(PARAMS, mu0=0.5)
    _steps(sat, 1.0, 0.98, 300)  # settled on mu 1.0
    out = _steps(sat, 0.7, 0.69, 10)
    assert out[0] == pytest.approx(0.7, abs=0.03)
    # in the linear region (s = 0.2 / 0.7 < 0.5) the same change of window estimate moves it far less
    lin = MuFusion(PARAMS, mu0=0.5)
    _steps(lin, 1.0, 0.98, 300)
    out = _steps(lin, 0.7, 0.14, 10)
    assert out[0] > 0.9


def test_friction_circle_floor_raises_a_window_estimate_below_the_force_ratio():
    f = MuFusion(PARAMS, mu0=0.5)
    out = _steps(f, 0.6, 0.75, 300)  # |Fy/Fz| = 0.75: mu cannot be 0.6
    assert out[0] == pytest.approx(0.75, abs=1e-3)
    g = MuFusion(FusionParams(PARAMS.s_edges, PARAMS.sd, PARAMS.q_per_s, floor=False), mu0=0.5)
    assert _steps(g, 0.6, 0.75, 300)[0] == pytest.approx(0.6, abs=1e-3)


def test_variance_follows_the_scalar_riccati_equation():
    """Constant R and q dt: the posterior variance converges to the fixed point of P = (P + Q) R / (P + Q + R)."""
    f = MuFusion(PARAMS, mu0=0.5)
    _steps(f, 0.8, 0.79, 2000)  # s ~ 0.99: R = 0.03^2
    Q, R = PARAMS.q_per_s * CYCLE_S, 0.03**2
    p_inf = (-Q + math.sqrt(Q * Q + 4 * Q * R)) / 2
    assert f.std[0] ** 2 == pytest.approx(p_inf, rel=1e-9)
    # while not excited the estimate holds and its variance grows by q dt per cycle
    before_mu, before_p = f.mu.copy(), f.std**2
    _steps(f, 0.3, 0.0, 100, excited=OFF)
    assert np.all(f.mu == before_mu)
    np.testing.assert_allclose(f.std**2, before_p + 100 * Q, rtol=1e-12)
    # a gap of a minute in bus time: the estimate is held, but it is no longer trusted
    f.predict(60.0)
    np.testing.assert_allclose(f.std**2, before_p + 100 * Q + PARAMS.q_per_s * 60.0, rtol=1e-12)
    assert np.all(f.mu == before_mu)
    f.predict(-1.0)  # a timestamp that jumps back: no time passes
    f.predict(math.nan)
    np.testing.assert_allclose(f.std**2, before_p + 100 * Q + PARAMS.q_per_s * 60.0, rtol=1e-12)


def test_non_finite_window_is_skipped_and_a_non_finite_state_resets():
    f = MuFusion(PARAMS, mu0=0.5)
    _steps(f, 0.9, 0.85, 50)
    held = f.mu.copy()
    out = f.step(np.full(4, np.nan), np.full(4, 0.85), ON)
    assert np.all(out == held)
    f.x[1] = math.inf
    out = f.step(np.full(4, np.nan), np.full(4, 0.85), ON)
    assert out[1] == 0.5 and f.std[1] ** 2 == PARAMS.p0
    assert np.all(np.isfinite(out))


# one road: the common part of mu (sd 0.28) dominates each wheel's own part (sd 0.1)
ROAD = FusionParams(
    s_edges=(0.5, 0.95), sd=(0.2, 0.1, 0.03), q_per_s=1e-5, p0=0.01, q_common_per_s=0.003, p0_common=0.08
)


def _kalman_reference(params: FusionParams, z: np.ndarray, r: np.ndarray, excited: np.ndarray, n: int):
    """The same filter written with numpy matrices: P0, Q, and one scalar update per excited wheel."""
    one = np.ones((4, 4))
    x = np.full(4, 0.5)
    P = params.p0_common * one + params.p0 * np.eye(4)
    Q = (params.q_common_per_s * one + params.q_per_s * np.eye(4)) * CYCLE_S
    for _ in range(n):
        P = P + Q
        for i in np.flatnonzero(excited):
            zz = max(z[i], abs(r[i]))
            R = params.measurement_sd(abs(r[i]) / max(z[i], 0.05)) ** 2
            K = P[:, i] / (P[i, i] + R)
            x = x + K * (zz - x[i])
            P = P - np.outer(K, P[i, :])
    return x, P


def test_wheels_on_one_road_follow_the_textbook_kalman_filter():
    rng = np.random.default_rng(8)
    z = rng.uniform(0.6, 1.0, 4)
    r = rng.uniform(0.2, 0.9, 4)
    excited = np.array([True, False, True, True])
    f = MuFusion(ROAD, mu0=0.5)
    for _ in range(30):
        f.predict(CYCLE_S)
        out = f.step(z, r, excited)
    x, P = _kalman_reference(ROAD, z, r, excited, 30)
    np.testing.assert_allclose(out, x, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(f.covariance(), P, rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(f.std, np.sqrt(np.diag(P)), rtol=1e-10)


def test_a_wheel_near_its_limit_informs_the_others_on_one_road():
    """The outer front wheel of a steady turn hardly works (s ~ 0.2, its windows good to 0.2) while the others are
    at their limit (0.03): on one road their estimate carries over to it; filtered independently it does not."""
    rng = np.random.default_rng(3)
    r = np.array([0.87, 0.2, 0.87, 0.87])
    road, alone = MuFusion(ROAD, mu0=0.5), MuFusion(PARAMS, mu0=0.5)
    err_road, err_alone = [], []
    for k in range(400):
        z = 0.9 + np.array([0.03, 0.2, 0.03, 0.03]) * rng.standard_normal(4)
        for f in (road, alone):
            f.predict(CYCLE_S)
            f.step(z, r, ON)
        if k >= 200:
            err_road.append(road.mu[1] - 0.9)
            err_alone.append(alone.mu[1] - 0.9)
    rms = [float(np.sqrt(np.mean(np.square(e)))) for e in (err_road, err_alone)]
    assert rms[0] < 0.5 * rms[1]
    assert road.std[1] < alone.std[1]
    # a split road is still told apart where every wheel is near its limit: the own parts are learnt
    split = MuFusion(ROAD, mu0=0.5)
    _ = [
        (split.predict(CYCLE_S), split.step(np.array([0.9, 0.7, 0.9, 0.7]), np.array([0.88, 0.68] * 2), ON))
        for _ in range(300)
    ]
    np.testing.assert_allclose(split.mu, [0.9, 0.7, 0.9, 0.7], atol=0.01)


def test_without_a_common_part_the_wheels_are_independent():
    f = MuFusion(PARAMS, mu0=0.5)
    _steps(f, 0.8, 0.79, 100)
    P = f.covariance()
    assert np.all(P[~np.eye(4, dtype=bool)] == 0.0)
    g = MuFusion(PARAMS, mu0=0.5)
    for _ in range(100):
        g.predict(CYCLE_S)
        g.step(np.array([0.8, 0.3, 0.3, 0.3]), np.array([0.79, 0.1, 0.1, 0.1]), np.array([True, False, False, False]))
    assert g.mu[0] == pytest.approx(f.mu[0], abs=1e-15) and np.all(g.mu[1:] == 0.5)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"s_edges": [0.5], "sd": [0.1], "q_per_s": 0.01}, "fusion.sd"),
        ({"s_edges": [0.5, 0.4], "sd": [0.1, 0.1, 0.1], "q_per_s": 0.01}, "fusion.s_edges"),
        ({"s_edges": [0.5], "sd": [0.1, 0.1], "q_per_s": -1.0}, "fusion.q_per_s"),
        ({"s_edges": [0.5], "sd": [0.1, "x"], "q_per_s": 0.01}, "fusion.sd[1]"),
        ({"s_edges": [0.5], "sd": [0.1, 0.1], "q_per_s": 0.01, "p0_common": -0.1}, "fusion.p0_common"),
        ({"s_edges": [0.5], "sd": [0.1, 0.1], "q_per_s": 0.01, "q_common_per_s": math.nan}, "fusion.q_common_per_s"),
        ({"s_edges": [0.5], "sd": [0.1, 0.1], "q_per_s": 0.01, "std_scale": 0.0}, "fusion.std_scale"),
    ],
)
def test_bad_fusion_table_names_the_key(table, key):
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_dataclass(FusionParams, table, file="tdnn.json", prefix="fusion")


def _synthetic_runs(n_runs: int = 6, n: int = 600, seed: int = 0) -> list[ValidationRun]:
    """Runs whose window estimates are right to 0.02 at the limit and noisy (0.15) in the linear region; the
    manoeuvre alternates between the two every second on a road of constant mu."""
    rng = np.random.default_rng(seed)
    runs = []
    for j in range(n_runs):
        mu = 0.4 + 0.1 * j
        calls, fcalls = [], []
        for k in range(n):
            saturated = (k // 100) % 2 == 1
            ratio = np.full(4, (0.97 if saturated else 0.3) * mu)
            z = mu + rng.normal(0.0, 0.02 if saturated else 0.15, 4)
            fcalls.append(("predict", (CYCLE_S,)))
            fcalls.append(("step", (z, ratio, ON.copy())))
            calls.append(("step", (np.zeros(4), np.full(4, 3000.0), ON.copy(), z, ON.copy(), z, ON.copy(), z)))
        cycles = [k for k in range(n) for _ in range(2)]  # a predict and a step per cycle
        runs.append(ValidationRun(calls, np.full((n, 4), mu), None, fcalls, cycles))
    return runs


def test_selection_measures_the_noise_bands_and_beats_the_raw_windows():
    runs = _synthetic_runs()
    params, entry = choose_fusion(runs)
    assert params is not None and entry["q_per_s"] == params.q_per_s
    sd_sat = params.measurement_sd(0.97)
    sd_lin = params.measurement_sd(0.3)
    assert sd_sat == pytest.approx(0.02, rel=0.2)
    # s is the net's own view (ratio / window estimate), so a band holds the windows whose estimate put them there:
    # the linear windows' band is not the whole 0.15 spread, but it is several times the saturated one
    assert 0.08 < sd_lin < 0.2 and sd_lin > 4 * sd_sat
    assert scored_rms(runs, params) < 0.5 * scored_rms(runs, None)
    # the reported std is calibrated on the same runs: error / std has an RMS of 1 with it, not without it
    from dataclasses import replace

    from trfcd.training.fusion_select import std_ratio

    assert params.std_scale == pytest.approx(std_ratio(runs, params))
    assert std_ratio(runs, replace(params, std_scale=1.0)) == pytest.approx(params.std_scale)
    f = MuFusion(params)
    g = MuFusion(replace(params, std_scale=1.0))
    for fc in (f, g):
        _steps(fc, 0.8, 0.79, 50)
    np.testing.assert_allclose(f.std, params.std_scale * g.std, rtol=1e-12)
    np.testing.assert_allclose(f.covariance(), g.covariance(), rtol=0)  # the filter itself is unchanged
    np.testing.assert_array_equal(f.mu, g.mu)
    assert entry["selection"]["rms_by_q"]["none"] == pytest.approx(scored_rms(runs, None))
    # the arbiter then sees the fused values, one per step call
    fused = fused_runs(runs, params)
    from trfcd.training.fusion_select import fuse

    np.testing.assert_array_equal(np.array([a[3] for _, a in fused[0].calls]), fuse(runs[0], params))


def test_inconsistent_recording_is_an_error():
    run = _synthetic_runs(1, 50)[0]
    run.fusion_calls.pop()  # the last step
    with pytest.raises(RuntimeError, match="inconsistent"):
        fused_runs([run], PARAMS)


def test_the_filter_step_uses_the_same_measurement_as_the_selection():
    """MuFusion.step (python floats, per wheel) and window_measurement (the selection's arrays) are one rule."""
    from trfcd.estimation.fusion import window_measurement

    rng = np.random.default_rng(4)
    for _ in range(50):
        z = rng.uniform(-0.1, 1.3, 4)
        r = rng.uniform(-1.2, 1.2, 4)
        f = MuFusion(PARAMS, mu0=0.5)
        x0, p0 = np.array(f.x), f.std**2
        out = f.step(z, r, ON)
        zz, s = window_measurement(z, r)
        R = np.array([PARAMS.measurement_sd(v) for v in s]) ** 2
        np.testing.assert_allclose(out, x0 + p0 / (p0 + R) * (zz - x0), rtol=1e-12, atol=1e-15)
