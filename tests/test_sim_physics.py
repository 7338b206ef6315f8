"""Physics validation of the simulator, each against a tolerance that means something physically.

Short scenarios, noise_scale 0 where the noise would only blur the check.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_bridge.scenario import load_scenario, scenario_from_dict
from sim_bridge.simulate import cornering_stiffness, simulate
from trfcd.estimation.tires import brush_fy, dugoff_fy
from trfcd.params import load_vehicle


def run(d: dict, **kw):
    base = {"noise_scale": 0.0, "mu": 1.0}
    base.update(d)
    return simulate(scenario_from_dict(base, name="t"), **kw)


@pytest.mark.parametrize(
    "overrides",
    [{}, {"body": {"mass_kg": 1500.0, "a_m": 1.2, "b_m": 1.6}, "wheel": {"unsprung_mass_rear_kg": 55.0}}],
)
def test_static_wheel_loads(overrides):
    r = run({"duration_s": 1.0, "speed_m_s": 1.0, "vehicle": overrides})
    v = r.vehicle
    m, g, a, b = v.body.mass_kg, v.body.gravity_m_s2, v.body.a_m, v.body.b_m
    expect = np.array([m * g * b, m * g * b, m * g * a, m * g * a]) / (2 * (a + b))
    fz = r.truth["fz"]
    assert np.all(np.abs(fz / expect - 1.0) < 0.01)
    assert np.sum(fz[-1]) == pytest.approx(m * g, rel=1e-3)
    # at rest on level ground the IMU reads the gravity reaction, az = -g, and the suspension sits at design height
    assert r.truth["az"][-1] == pytest.approx(-g, abs=0.01)
    assert np.max(np.abs(r.truth["hz"])) < 1e-3


def test_starts_settled_in_a_constant_turn():
    """The scenario's t = 0 is an equilibrium: no start-up transient in the yaw rate or the loads."""
    sc = dataclasses.replace(load_scenario("constant_steer_case1"), duration_s=2.0, noise_scale=0.0)
    tr = simulate(sc).truth
    assert abs(tr["yaw_rate"][0] - tr["yaw_rate"][-1]) < 1e-3 * abs(tr["yaw_rate"][-1])
    assert np.max(np.abs(tr["fz"][0] - tr["fz"][-1])) < 5.0  # N
    assert abs(tr["U"][0] - sc.speed_m_s) < 0.02


@pytest.mark.parametrize(("speed", "steer_deg"), [(10.0, -1.0), (20.0, -0.4), (25.0, 0.3)])
def test_yaw_rate_gain_matches_linear_bicycle(speed, steer_deg):
    r = run({"duration_s": 3.0, "speed_m_s": speed, "steering": {"type": "constant", "value": steer_deg}})
    v = r.vehicle
    m, a, b = v.body.mass_kg, v.body.a_m, v.body.b_m
    L, g = a + b, v.body.gravity_m_s2
    cf = 2 * cornering_stiffness(v, m * g * b / (2 * L))
    cr = 2 * cornering_stiffness(v, m * g * a / (2 * L))
    k_us = m / L * (b / cf - a / cr)  # understeer gradient, rad / (m/s^2)
    gain = (speed / L) / (1 + k_us * speed**2 / L)
    tr = r.truth
    assert abs(tr["ay_yaw"][-1]) < 2.0
    assert tr["yaw_rate"][-1] / math.radians(steer_deg) == pytest.approx(gain, rel=0.05)


def test_cornering_stiffness_does_not_depend_on_mu():
    """mu scales only the peak: in the linear range the response is the same on ice-like and dry roads."""
    d = {"duration_s": 3.0, "speed_m_s": 15.0, "steering": {"type": "constant", "value": -0.5}}
    r_dry = run({**d, "mu": 1.0}).truth
    r_low = run({**d, "mu": 0.4}).truth
    assert r_low["yaw_rate"][-1] == pytest.approx(r_dry["yaw_rate"][-1], rel=0.02)
    # ... while near the limit mu shows
    d = {"duration_s": 3.0, "speed_m_s": 8.5, "steering": {"type": "constant", "value": -17.0}}
    assert abs(run({**d, "mu": 0.6}).truth["yaw_rate"][-1]) < 0.9 * abs(run({**d, "mu": 1.0}).truth["yaw_rate"][-1])


def test_a_tire_whose_cornering_stiffness_follows_mu():
    """tire.lateral.stiffness_mu_exponent p: K = K(Fz) mu^p. With p = 1 each tire's Fy / alpha in the linear range
    halves on mu 0.5; with p = 0 (the data sheet's tire) it does not change with mu, and at mu 1.0 p changes
    nothing."""
    d = {"duration_s": 3.0, "speed_m_s": 15.0, "steering": {"type": "constant", "value": -0.5}}
    soft = {"tire": {"lateral": {"stiffness_mu_exponent": 1.0}}}

    def slope(tr):  # steady state: the relaxed slip angle has caught up with the kinematic one
        return tr["fy"][-1] / tr["alpha"][-1]

    dry = run({**d, "mu": 1.0}).truth
    np.testing.assert_allclose(run({**d, "mu": 1.0, "vehicle": soft}).truth["alpha"][-1], dry["alpha"][-1], rtol=1e-9)
    np.testing.assert_allclose(slope(run({**d, "mu": 0.5}).truth), slope(dry), rtol=0.03)
    np.testing.assert_allclose(slope(run({**d, "mu": 0.5, "vehicle": soft}).truth), 0.5 * slope(dry), rtol=0.03)


@pytest.mark.parametrize(("model", "model_fy"), [("brush", brush_fy), ("dugoff", dugoff_fy)])
def test_a_tire_of_another_shape_follows_the_estimators_model(model, model_fy):
    """tire.lateral.model = "brush" / "dugoff": the simulated front tires' Fy is eq. 4 / eq. 3
    (trfcd.estimation.tires, an independent implementation) at the tire's own K(Fz). The brush tire holds mu Fz
    past its limit, where the data sheet's Magic Formula tire falls off."""
    d = {
        "duration_s": 8.0,
        "speed_m_s": 12.0,
        "steering": {"type": "ramp", "from": 0.0, "to": -24.0, "start_s": 0.0, "end_s": 6.0},
        "mu": 0.6,
    }
    tr = run({**d, "vehicle": {"tire": {"lateral": {"model": model}}}}).truth
    lat, fz0 = load_vehicle().tire.lateral, load_vehicle().tire.nominal_load_n
    fz, alpha = tr["fz"][:, :2], tr["alpha_relaxed"][:, :2]
    k = lat.stiffness_c1 * fz0 * np.sin(2.0 * np.arctan(fz / (lat.stiffness_c2 * fz0)))
    # the front wheels roll free: only rolling resistance's kappa weights Fy, by well under 0.1 %, until the car
    # slides out (the Dugoff tire's force creeps up to mu Fz only slowly); up to 0.25 rad of slip, as in training
    keep = np.cumprod(np.abs(alpha).max(axis=1) < 0.25).astype(bool)
    fy, expect = tr["fy"][keep, :2], model_fy(alpha, fz, tr["mu"][:, :2], k)[keep]
    np.testing.assert_allclose(fy, expect, rtol=2e-3, atol=1.0)
    used = np.abs(tr["fy"][:, :2]) / (0.6 * fz)
    assert used[keep].max() > 0.95  # the ramp reaches the limit region before the cut
    if model == "brush":
        past = np.abs(np.tan(alpha)) > 3.0 * 0.6 * fz / k
        assert past[:, 0].sum() > 50 and np.all(used[past] > 0.995)
        mf = run(d).truth
        assert (np.abs(mf["fy"][-1, 0]) / (0.6 * mf["fz"][-1, 0])) < 0.97  # the Magic Formula's peak is behind it


def test_lateral_force_bounded_by_mu_fz_and_reaches_it():
    r = run(
        {
            "duration_s": 8.0,
            "speed_m_s": 12.0,
            "steering": {"type": "ramp", "from": 0.0, "to": -20.0, "start_s": 0.0, "end_s": 6.0},
            "mu": {"all": 0.5, "fr": 0.7},
        }
    )
    tr = r.truth
    limit = tr["mu"] * tr["fz"]
    assert np.all(np.abs(tr["fy"]) <= limit * (1 + 1e-9) + 1e-6)
    assert np.all(np.abs(tr["fx"]) <= limit * (1 + 1e-9) + 1e-6)
    used = np.abs(tr["fy"]) / limit
    assert used[:, 0].max() > 0.97 and used[:, 1].max() > 0.97  # the front tires saturate


def test_mirrored_scenario_gives_mirrored_signals():
    left = dataclasses.replace(load_scenario("constant_steer_case1"), duration_s=3.0, noise_scale=0.0)
    right = dataclasses.replace(load_scenario("constant_steer_case1_right"), duration_s=3.0, noise_scale=0.0)
    a, b = simulate(left), simulate(right)
    swap = [1, 0, 3, 2]
    ta, tb = a.truth, b.truth
    for key, sign in (("u", 1), ("v", -1), ("r", -1), ("p", -1), ("q", 1), ("ax", 1), ("ay", -1), ("az", 1)):
        scale = max(np.max(np.abs(ta[key])), 1e-3)
        assert np.allclose(ta[key], sign * tb[key], rtol=0, atol=1e-6 * scale + 1e-9), key
    for key, sign in (("fz", 1), ("fy", -1), ("alpha", -1), ("fx", 1), ("hz", 1), ("omega", 1)):
        scale = np.max(np.abs(ta[key]))
        assert np.allclose(ta[key], sign * tb[key][:, swap], rtol=0, atol=1e-6 * scale + 1e-9), key
    sa, sb = a.signals, b.signals
    assert np.array_equal(sa["ay"], -sb["ay"])
    assert np.array_equal(sa["delta_fl"], -sb["delta_fr"])
    assert np.array_equal(sa["hz_fl"], sb["hz_fr"])


@pytest.mark.parametrize("steer_deg", [-6.0, -12.0])
def test_steady_lateral_load_transfer(steer_deg):
    r = run({"duration_s": 3.0, "speed_m_s": 10.0, "steering": {"type": "constant", "value": steer_deg}})
    v = r.vehicle
    tr = r.truth
    fz = tr["fz"][-1]
    transfer = 0.5 * ((fz[1] + fz[3]) - (fz[0] + fz[2]))  # outer (right) minus inner (left), per side
    expect = v.body.mass_kg * abs(tr["ay_yaw"][-1]) * v.body.cg_height_m / v.body.track_m
    assert abs(tr["ay_yaw"][-1]) > 2.5
    assert transfer == pytest.approx(expect, rel=0.10)


def test_mu_step_slip_angle_rise_time():
    """After a mu drop in a steady near-limit turn the front slip angle rises within 0.1-0.4 s (10-90 %)."""
    r = run(
        {
            "duration_s": 4.0,
            "speed_m_s": 8.5,
            "steering": {"input": "per_wheel", "fl": {"value": -18.36}, "fr": {"value": -15.82}},
            "mu": {"all": [[0.0, 1.0], [1.0, 0.7]]},
        }
    )
    t = r.scenario_time_s
    for w in (0, 1):
        al = r.truth["alpha"][:, w]
        a0, a1 = al[t < 1.0][-1], al[-1]
        assert a1 - a0 > 0.01  # the slip angle grows when the road gets slippery
        frac = (al - a0) / (a1 - a0)
        after = t >= 1.0
        t10 = t[after][np.argmax(frac[after] >= 0.1)]
        t90 = t[after][np.argmax(frac[after] >= 0.9)]
        assert 0.1 <= t90 - t10 <= 0.4


def test_imu_specific_force_sees_roll():
    r = run({"duration_s": 2.0, "speed_m_s": 10.0, "steering": {"type": "constant", "value": -8.0}})
    tr = r.truth
    g = r.vehicle.body.gravity_m_s2
    f_body = np.array([tr["ax"][-1], tr["ay"][-1], tr["az"][-1]])
    f_yaw = np.array([tr["ax_yaw"][-1], tr["ay_yaw"][-1], -g])
    # a rotation keeps the norm; the rolled body sees part of gravity on its y axis (ay_body ~ ay - g phi)
    assert np.linalg.norm(f_body) == pytest.approx(np.linalg.norm(f_yaw), rel=1e-6)
    assert tr["phi"][-1] > 0.005  # rolls to the outside (right side down) in a left turn
    assert tr["ay"][-1] == pytest.approx(tr["ay_yaw"][-1] - g * tr["phi"][-1], abs=0.02)


def test_sensor_noise_levels_match_the_data_sheet():
    sc = scenario_from_dict({"duration_s": 20.0, "speed_m_s": 20.0, "seed": 5}, name="noise")
    r = simulate(sc)
    sp = sc.sensors
    # white part from first differences (the slow bias cancels); the DBC resolution adds q^2/12 per sample
    d = np.diff(r.signals["r"] - r.truth["r"])
    sigma = sp.gyro_noise_density_rad_s_rthz * math.sqrt(50.0)
    assert np.std(d) / math.sqrt(2) == pytest.approx(math.sqrt(sigma**2 + 0.0002**2 / 12), rel=0.15)
    d = np.diff(r.signals["ax"] - r.truth["ax"])
    sigma = sp.accel_noise_density_m_s2_rthz * math.sqrt(50.0)
    assert np.std(d) / math.sqrt(2) == pytest.approx(math.sqrt(sigma**2 + 0.002**2 / 12), rel=0.15)
    ev = r.signals["v"] - r.truth["v"]
    assert 0.02 < np.std(ev) < 0.2  # GNSS velocity error ~0.1 m/s class, time-correlated
    assert np.corrcoef(ev[:-10], ev[10:])[0, 1] > 0.8  # correlated over 0.1 s
    load = load_vehicle()
    assert load.body.mass_kg > 0


def test_speed_profile_drive_and_brake_without_locking():
    """Accelerate then brake hard on a slippery road: the cruise PID tracks, torque signs follow the contract
    (drive +, brake -), and the ABS/TCS keeps the wheels rolling (|kappa| bounded, omega > 0)."""
    r = run(
        {
            "duration_s": 12.0,
            "speed_m_s": 12.0,
            "speed_profile": {
                "type": "table",
                "points": [[0.0, 12.0], [1.0, 12.0], [4.0, 18.0], [6.0, 18.0], [7.0, 6.0]],
            },
            "mu": 0.3,
        }
    )
    tr = r.truth
    t = r.scenario_time_s
    assert np.all(tr["torque"][(t > 1.5) & (t < 3.5)][:, 2:] > 50.0)  # rear motors drive
    assert np.all(tr["torque"][(t > 1.5) & (t < 3.5)][:, :2] == 0.0)  # fronts are not driven
    braking = (t > 6.2) & (t < 7.5)
    assert np.all(tr["torque"][braking] < 0.0)  # all four brakes
    assert np.all(tr["omega"] > 0.0)
    assert np.max(np.abs(tr["kappa"])) < 0.25
    g = r.vehicle.body.gravity_m_s2
    assert np.min(tr["ax_yaw"]) > -0.3 * g * 1.05  # cannot brake harder than mu g
    assert np.min(tr["ax_yaw"]) < -0.2 * g  # but uses most of it
    assert tr["U"][-1] == pytest.approx(6.0, abs=0.5)


def test_spin_is_flagged():
    calm = run({"duration_s": 2.0, "speed_m_s": 10.0, "steering": {"type": "constant", "value": -5.0}})
    assert calm.meta["spin_s"] is None
    wild = run(
        {
            "duration_s": 8.0,
            "speed_m_s": 25.0,
            "steering": {"type": "ramp", "from": 0.0, "to": -9.0, "start_s": 0.5, "end_s": 2.5},
            "mu": 0.8,
        }
    )
    assert wild.meta["spin_s"] is not None and 0.5 < wild.meta["spin_s"] < 8.0
