"""Force observer (EKF cascade): static loads, a hand-computed steady turn, simulator accuracy, resets, determinism."""

from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np
import pytest

from trfcd.estimation.forces import ForceObserver, Forces
from trfcd.estimation.planar import BY, dugoff_combined
from trfcd.estimation.tires import dugoff_dfy_dmu, dugoff_fy
from trfcd.estimation.types import CYCLE_S, Input, Sample
from trfcd.params import load_vehicle

VEH = load_vehicle()
G = VEH.body.gravity_m_s2
M = VEH.body.mass_kg
A, B = VEH.body.a_m, VEH.body.b_m
L = A + B
C = VEH.body.half_track_m
STATIC = np.array([M * G * B / (2 * L)] * 2 + [M * G * A / (2 * L)] * 2)


def run(obs: ForceObserver, samples: list[Sample]) -> list[Forces]:
    return [obs.step(s, CYCLE_S) for s in samples]


def at_rest(hz: np.ndarray | None = None) -> Sample:
    return Sample(t=0.0, accel=np.array([0.0, 0.0, -G]), hz=np.zeros(4) if hz is None else hz)


# ---- static ---------------------------------------------------------------------------------------------------
def test_static_car_gives_static_loads_and_no_horizontal_force():
    out = run(ForceObserver(VEH), [at_rest()] * 200)
    assert not out[0].valid  # the initialising cycle
    f = out[-1]
    assert f.valid
    np.testing.assert_allclose(f.fz, STATIC, rtol=2e-3)  # m g b / 2L front, m g a / 2L rear
    np.testing.assert_allclose(f.fy, 0.0, atol=5.0)
    np.testing.assert_allclose(f.fx, 0.0, atol=5.0)
    assert np.all(f.fz_std > 0) and np.all(f.fz_std < 0.05 * STATIC)
    assert np.all(f.fy_std > 0)


def test_uniform_compression_adds_spring_force_and_weighs_the_payload():
    """A payload compressing every corner by 10 mm adds k * 10 mm per wheel (the anti-roll bars do not act), and
    the observer's mass and CG follow the loads (sum Fz / g; a = L Fz_rear / sum Fz)."""
    obs = ForceObserver(VEH)
    f = run(obs, [at_rest(np.full(4, 0.01))] * 200)[-1]
    k = np.array([VEH.suspension.spring_front_n_m] * 2 + [VEH.suspension.spring_rear_n_m] * 2)
    np.testing.assert_allclose(f.fz, STATIC + 0.01 * k, rtol=3e-3)
    assert obs.mass_kg == pytest.approx(f.fz.sum() / G, rel=1e-3)
    assert obs.mass_kg == pytest.approx(M + 0.01 * k.sum() / G, rel=5e-3)  # ~ +64 kg
    assert obs.cg_a_m == pytest.approx(L * (f.fz[2] + f.fz[3]) / f.fz.sum(), rel=1e-3)
    assert obs.cg_a_m > A  # the rear springs are stiffer: the payload sits behind the CG


# ---- a steady left turn computed by hand (linear tires, bicycle equilibrium) -----------------------------------
def steady_turn(ay: float = -4.0, u: float = 20.0) -> tuple[Sample, dict[str, np.ndarray]]:
    """Bus signals and hand-computed forces of a steady left turn in the linear tire range (parallel steer).

    Yaw and lateral equilibrium: Fy_front = m ay b / L, Fy_rear = m ay a / L (per axle). Linear tires give the slip
    angles, hence v and delta. Roll: the spring/anti-roll moment carries h m a_y (less the unsprung weight's
    shift), split front/rear by roll stiffness; the body roll adds the tire deflections.
    """
    sus, tire, est = VEH.suspension, VEH.tire, VEH.estimator
    h = VEH.body.cg_height_m
    r = ay / u
    ca_f, ca_r = est.cornering_stiffness_front_n_rad, est.cornering_stiffness_rear_n_rad
    fy_f, fy_r = M * ay * B / L, M * ay * A / L  # per axle
    alpha_r = -fy_r / (2 * ca_r)
    v = u * alpha_r + B * r  # alpha_r = (v - b r) / u
    alpha_f = -fy_f / (2 * ca_f)
    delta = (v + A * r) / u - alpha_f  # alpha_f = (v + a r) / u - delta
    # roll: hz_l = -c phi_s, hz_r = +c phi_s; per-axle load difference Fz_r - Fz_l = 2 c phi_s (k + 2 k_arb)
    kf = sus.spring_front_n_m + 2 * sus.antiroll_front_n_m
    kr = sus.spring_rear_n_m + 2 * sus.antiroll_rear_n_m
    m_u = 2 * (VEH.wheel.unsprung_mass_front_kg + VEH.wheel.unsprung_mass_rear_kg)
    # c * sum(Fz_l - Fz_r) = h m ay_road - ms g h sin(phi)  (the sprung weight rides over with the roll)
    # solve for phi_s with phi = phi_s + (dFz_f + dFz_r) / (2 kt track) (a small fixed-point iteration)
    phi_s = 0.0
    for _ in range(50):
        dfz_f, dfz_r = 2 * C * phi_s * kf, 2 * C * phi_s * kr
        phi = phi_s + (dfz_f + dfz_r) / (2 * tire.vertical_stiffness_n_m * 2 * C)
        moment = h * M * ay - (M - m_u) * G * h * math.sin(phi)  # = c sum(Fz_l - Fz_r) = -c (dfz_f + dfz_r)
        phi_s = -moment / (C * 2 * C * (kf + kr))
    dfz_f, dfz_r = 2 * C * phi_s * kf, 2 * C * phi_s * kr
    phi = phi_s + (dfz_f + dfz_r) / (2 * tire.vertical_stiffness_n_m * 2 * C)
    fz = STATIC + np.array([-dfz_f, dfz_f, -dfz_r, dfz_r]) / 2
    fy = np.array([fy_f, fy_f, fy_r, fy_r]) / 2
    # longitudinal: sum Fx_body - drag = m (-v r); fronts roll (Fx = -f_r Fz), rears drive
    drag = 0.5 * VEH.body.air_density_kg_m3 * VEH.body.drag_area_m2 * u * u
    f_r, rw = VEH.wheel.rolling_resistance, VEH.wheel.radius_m
    fx_f = -f_r * fz[:2]
    front_x = float(np.sum(fx_f * math.cos(delta) - fy[:2] * math.sin(delta)))
    fx_rear_each = (M * (-v * r) + drag - front_x) / 2
    fx = np.array([fx_f[0], fx_f[1], fx_rear_each, fx_rear_each])
    torque = np.array([0.0, 0.0, *(rw * (fx[2:] + f_r * fz[2:]))])
    yw = np.array([-C, C, -C, C])
    xw = np.array([A, A, -B, -B])
    dl = np.array([delta, delta, 0.0, 0.0])
    vx, vy = u - yw * r, v + xw * r
    vxw = vx * np.cos(dl) + vy * np.sin(dl)
    omega = vxw * (1 + fx / (VEH.estimator.longitudinal_stiffness_n)) / rw
    sample = Sample(
        t=0.0,
        accel=np.array([-v * r, ay * math.cos(phi) - G * math.sin(phi), -G * math.cos(phi) - ay * math.sin(phi)]),
        gyro=np.array([0.0, r * math.sin(phi), r * math.cos(phi)]),
        velocity=np.array([u, v, 0.0]),
        omega=omega,
        delta=dl,
        hz=np.array([-C * phi_s, C * phi_s, -C * phi_s, C * phi_s]),
        torque=torque,
    )
    return sample, {"fy": fy, "fz": fz, "fx": fx, "phi": np.array([phi])}


def test_steady_turn_matches_hand_computed_forces():
    sample, truth = steady_turn()
    obs = ForceObserver(VEH)
    f = run(obs, [sample] * 300)[-1]
    assert f.valid
    assert truth["fz"][1] > truth["fz"][0]  # left turn loads the right (outer) wheels
    assert np.all(truth["fy"] < 0)  # and pushes the car left: Fy < 0 (paper eq. 3 sign)
    np.testing.assert_allclose(f.fz, truth["fz"], rtol=0.01)
    np.testing.assert_allclose(obs.vertical.x[8], truth["phi"][0], rtol=0.05)  # roll for the gravity correction
    # axle sums: the lateral and yaw balances pin them (2 %); single wheels follow the prior's split (6 %)
    np.testing.assert_allclose(f.fy[:2].sum(), truth["fy"][:2].sum(), rtol=0.02)
    np.testing.assert_allclose(f.fy[2:].sum(), truth["fy"][2:].sum(), rtol=0.02)
    np.testing.assert_allclose(f.fy, truth["fy"], rtol=0.06)
    np.testing.assert_allclose(f.fx, truth["fx"], atol=25.0)
    # filtered u, v, r. v within 0.025 m/s (half the GNSS/INS velocity error): the hand case's tires are linear,
    # Dugoff's at mu 0.8 start to saturate, and with GNSS weighted for its correlated error the filter trades a
    # little v (0.06 degree of slip at 20 m/s) for forces consistent with the prior
    np.testing.assert_allclose(f.velocity[[0, 2]], [sample.velocity[0], sample.gyro[2]], atol=1e-2)
    assert abs(f.velocity[1] - sample.velocity[1]) < 0.025


def test_banked_road_is_taken_up_by_the_specific_force_offset():
    """A road banked by 2 % (0.2 m/s^2 of gravity on the lateral accelerometer that no force explains), taken in
    over 2 s: the offset state b_y takes it up, and v and the axle forces return to their flat-road values."""
    sample, _ = steady_turn()
    obs = ForceObserver(VEH)
    flat = run(obs, [sample] * 500)[-1]
    v_flat = obs.planar.x[1]
    for k in range(2000):
        bank = 0.2 * min(k / 200.0, 1.0)
        f = obs.step(dataclasses.replace(sample, accel=sample.accel + np.array([0.0, bank, 0.0])), 0.01)
    assert obs.planar.x[BY] == pytest.approx(0.2, abs=0.02)
    assert abs(obs.planar.x[1] - v_flat) < 0.01
    np.testing.assert_allclose(f.fy[:2].sum(), flat.fy[:2].sum(), rtol=0.01)
    np.testing.assert_allclose(f.fy[2:].sum(), flat.fy[2:].sum(), rtol=0.01)


def test_mirrored_turn_gives_mirrored_forces():
    """A right turn (all lateral signals negated, left and right swapped) mirrors Fy and swaps the wheels."""
    sample, _ = steady_turn()
    sw = [1, 0, 3, 2]
    mirror = Sample(
        t=0.0,
        accel=sample.accel * np.array([1, -1, 1]),
        gyro=sample.gyro * np.array([-1, 1, -1]),
        velocity=sample.velocity * np.array([1, -1, 1]),
        omega=sample.omega[sw],
        delta=-sample.delta[sw],
        hz=sample.hz[sw],
        torque=sample.torque[sw],
    )
    a = run(ForceObserver(VEH), [sample] * 100)[-1]
    b = run(ForceObserver(VEH), [mirror] * 100)[-1]
    np.testing.assert_allclose(b.fy, -a.fy[sw], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b.fz, a.fz[sw], rtol=1e-9)
    np.testing.assert_allclose(b.fx, a.fx[sw], rtol=1e-6, atol=1e-6)


# ---- the tire model inside the filter ------------------------------------------------------------------------
def test_dugoff_combined_reduces_to_paper_eq3_and_its_sensitivities():
    alpha = np.linspace(-0.15, 0.15, 31)
    fz, mu, ca = 3000.0, 0.8, 45000.0
    fy, _f, dmu, dc = dugoff_combined(np.tan(alpha), np.zeros_like(alpha), fz, mu, ca, 54000.0)
    np.testing.assert_allclose(fy, dugoff_fy(alpha, fz, mu, ca), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(dmu, dugoff_dfy_dmu(alpha, fz, mu, ca), rtol=1e-9, atol=1e-6)
    e = 1e-3 * ca
    num = ca * (dugoff_fy(alpha, fz, mu, ca + e) - dugoff_fy(alpha, fz, mu, ca - e)) / (2 * e)
    np.testing.assert_allclose(dc, num, rtol=1e-4, atol=1e-3)


# ---- simulator accuracy ---------------------------------------------------------------------------------------
def _sim_scores(name: str, duration_s: float, noise_scale: float) -> tuple[np.ndarray, np.ndarray]:
    sim = pytest.importorskip("sim_bridge.simulate")
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario

    sc = dataclasses.replace(load_scenario(name), duration_s=duration_s, noise_scale=noise_scale)
    res = sim.simulate(sc)
    out = run(ForceObserver(VEH), samples(res))
    valid = np.array([f.valid for f in out])
    assert valid[1:].all()
    fz = np.array([f.fz for f in out])[valid]
    fy = np.array([f.fy for f in out])[valid]
    tr = res.truth
    fz_pct = 100 * np.sqrt(np.mean((fz - tr["fz"][valid]) ** 2, axis=0)) / STATIC
    fy_pct = 100 * np.sqrt(np.mean((fy - tr["fy"][valid]) ** 2, axis=0)) / np.abs(tr["fy"]).max(axis=0)
    return fz_pct, fy_pct


@pytest.mark.parametrize("noise_scale", [0.0, 1.0])
def test_steady_cornering_on_the_simulator_meets_the_targets(noise_scale):
    """Case 2 (mu_fl != mu_fr, front tires near their limit), first 12 s (covers the mu step at 10 s).

    Targets (issue 3): front Fz RMS <= 3 % of the static load, front Fy RMS <= 8 % of the peak |Fy|. Measured
    (benchmarks/forces_accuracy.py) about 1 % and 3-5 %; the rear wheels are held to the same bounds.
    """
    fz_pct, fy_pct = _sim_scores("constant_steer_case2", 12.0, noise_scale)
    assert np.all(fz_pct[:2] <= 3.0), fz_pct
    assert np.all(fy_pct[:2] <= 8.0), fy_pct
    assert np.all(fz_pct[2:] <= 3.0), fz_pct
    assert np.all(fy_pct[2:] <= 8.0), fy_pct


# ---- robustness -----------------------------------------------------------------------------------------------
def test_non_finite_input_resets_and_recovers(caplog):
    sample, _ = steady_turn()
    obs = ForceObserver(VEH)
    run(obs, [sample] * 50)
    bad = dataclasses.replace(sample, accel=np.array([np.nan, 0.0, -G]))
    with caplog.at_level(logging.WARNING, logger="trfcd.estimation.forces"):
        out = run(obs, [bad, bad, bad])
    assert [f.valid for f in out] == [False] * 3
    assert all(np.isfinite(f.fz).all() and np.isfinite(f.fy).all() for f in out)
    assert len([r for r in caplog.records if "reset" in r.getMessage()]) == 1  # logged once per failure run
    after = run(obs, [sample] * 100)
    assert not after[0].valid and after[-1].valid  # re-initialises, then valid again
    good = run(ForceObserver(VEH), [sample] * 100)[-1]
    np.testing.assert_allclose(after[-1].fy, good.fy, rtol=1e-6)


@pytest.mark.filterwarnings("ignore:invalid value encountered")
def test_non_finite_state_resets():
    sample, _ = steady_turn()
    obs = ForceObserver(VEH)
    run(obs, [sample] * 20)
    obs.planar.P[3, 3] = np.inf  # a broken covariance (e.g. a numerical blow-up)
    f = obs.step(sample, CYCLE_S)
    assert not f.valid and obs.resets == 1
    assert np.isfinite(obs.planar.P).all() and np.isfinite(obs.vertical.P).all()
    assert run(obs, [sample] * 5)[-1].valid


def test_deterministic():
    sample, _ = steady_turn()
    seq = [dataclasses.replace(sample, accel=sample.accel + 0.01 * np.sin(k)) for k in range(100)]
    a = run(ForceObserver(VEH), seq)
    obs = ForceObserver(VEH)
    run(obs, seq[:30])
    obs.reset()
    b = run(obs, seq)
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.fy, fb.fy) and np.array_equal(fa.fz, fb.fz) and np.array_equal(fa.fx, fb.fx)


def test_held_wheel_speed_is_not_used():
    """A stale (held) wheel-speed message must not drag Fx: the observer drops it as a measurement."""
    sample, truth = steady_turn()
    obs = ForceObserver(VEH)
    run(obs, [sample] * 200)
    held = dataclasses.replace(sample, omega=sample.omega * 0.9, stale=int(Input.WHEEL_SPEED))
    out = run(obs, [held] * 50)
    assert all(f.valid for f in out)
    dev = max(np.max(np.abs(f.fx - truth["fx"])) for f in out)
    assert dev < 30.0
    # the same wrong speeds taken as fresh: a 10 % drop in wheel speed reads as a braking transient (can fail)
    obs2 = ForceObserver(VEH)
    run(obs2, [sample] * 200)
    out2 = run(obs2, [dataclasses.replace(held, stale=0)] * 50)
    assert max(np.max(np.abs(f.fx - truth["fx"])) for f in out2) > 10 * dev


def test_missing_torque_degrades_gracefully():
    """Torque is not a required input: with the message stale (values held at 0), the drive force of the driven
    (rear) wheels comes from the body's x balance, shared equally, and nothing blows up."""
    sample, truth = steady_turn()
    obs = ForceObserver(VEH)
    held = dataclasses.replace(sample, torque=np.zeros(4), stale=int(Input.TORQUE))
    out = run(obs, [held] * 500)
    assert obs.resets == 0 and all(f.valid for f in out[1:])
    assert np.isfinite(obs.planar.P).all() and np.all(np.linalg.eigvalsh(obs.planar.P) > 0)
    np.testing.assert_allclose(out[-1].fx, truth["fx"], atol=40.0)
    np.testing.assert_allclose(out[-1].fy, truth["fy"], rtol=0.06)
    # fresh again: back to the wheel balance without a reset
    back = run(obs, [sample] * 100)
    assert obs.resets == 0 and back[-1].valid
    np.testing.assert_allclose(back[-1].fx, truth["fx"], atol=25.0)


def test_without_the_wheel_speeds_the_spins_follow_the_hubs_and_fy_holds():
    """A car whose wheel-speed message never arrives (zeros, stale): the spin states must not read a locked wheel
    (kappa -1 empties the Dugoff prior's Fy); each follows its hub's speed and the slip its Fx asks for."""
    sample, truth = steady_turn()
    obs = ForceObserver(VEH)
    out = run(obs, [sample.without(Input.WHEEL_SPEED)] * 500)
    assert obs.resets == 0 and all(f.valid for f in out[1:])
    np.testing.assert_allclose(out[-1].fy, truth["fy"], rtol=0.06)  # as with a held torque (above)
    pf = obs.planar
    u, v, r = pf.x[0:3]
    hub = (u - pf.yw * r) * np.cos(sample.delta) + (v + pf.xw * r) * np.sin(sample.delta)
    np.testing.assert_allclose(pf.x[3:7] * pf.rw, hub, rtol=0.005)  # free rolling within 0.5 % (no drive here)


def test_a_wheel_read_on_another_radius_slips_as_one_on_the_data_sheets_once_its_radius_is_read():
    """A sensor 10 % high (or a wheel 10 % small, a space-saver spare) reads a slip of 0.1 on the data sheet's radius,
    which the Dugoff prior's combined slip takes from Fy. With the radius straight running read, it slips as the
    others do; untold, the observer reads the radius from the wheel's free rolling within seconds
    (trfcd.estimation.rolling)."""
    sample, _ = steady_turn()
    off = dataclasses.replace(sample, omega=sample.omega * np.array([1.1, 1.0, 1.0, 1.0]))
    sound = run(ForceObserver(VEH), [sample] * 500)[-1]
    told = ForceObserver(VEH)
    told.planar.set_rolling_radius_scales([1 / 1.1, 1.0, 1.0, 1.0])
    untold = ForceObserver(VEH)
    before = run(untold, [off] * 150)[-1].fy  # 1.5 s: not yet read
    assert untold.rolling.taken == [0, 0, 0, 0]
    after = run(untold, [off] * 350)[-1].fy
    told_fy = run(told, [off] * 500)[-1].fy
    assert np.abs(told_fy - sound.fy).max() < 5.0  # N
    assert np.abs(before - sound.fy).max() > 300.0  # the slip it reads without: fl 700 N off
    assert untold.rolling.taken == [1, 0, 0, 0] and np.abs(after - sound.fy).max() < 30.0  # read: 25 N off


@pytest.mark.parametrize("fault", ["zero", "spikes"])
def test_a_wheel_speed_no_wheel_can_give_is_rejected_and_its_spin_follows_the_hub(fault):
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(load_scenario("sine_steer"))
    fy_true = np.asarray(res.truth["fy"])
    obs, clean = ForceObserver(VEH), ForceObserver(VEH)
    fy, fy_clean, failed = [], [], []
    for k, s in enumerate(samples(res)):
        fy_clean.append(clean.step(s, CYCLE_S).fy[0])
        if k >= 500 and (fault == "zero" or k % 97 == 0):  # fl fails to 0 at 20 m/s, or reads 400 rad/s at times
            s.omega = s.omega.copy()
            s.omega[0] = 0.0 if fault == "zero" else 400.0
        fy.append(obs.step(s, CYCLE_S).fy[0])
        failed.append(obs.failed_inputs)
    n = len(fy)
    err = np.sqrt(np.mean((np.array(fy) - fy_true[:n, 0])[600:] ** 2))
    err_clean = np.sqrt(np.mean((np.array(fy_clean) - fy_true[:n, 0])[600:] ** 2))
    # 49 N with a sound sensor; read as a locked wheel (before the check) 1219 N, the spikes 289 N
    assert err < err_clean + 5.0 and clean.wheel_speed_faults == [0, 0, 0, 0]
    assert obs.wheel_speed_faults[1:] == [0, 0, 0] and obs.planar.wheel_rejections[1:] == [0, 0, 0]
    if fault == "zero":
        assert obs.wheel_speed_faults[0] == 1 and all(failed[501:]) and not any(failed[:500])
    else:
        assert obs.wheel_speed_faults[0] == obs.planar.wheel_rejections[0] == len(range(582, n, 97))


@pytest.mark.parametrize(("wheel", "torque_n_m"), [(0, 500.0), (2, 1000.0)])
def test_torques_the_accelerometer_contradicts_are_ignored_and_said(wheel, torque_n_m, caplog):
    """A phantom 500 N m on an undriven front wheel, or a rear motor's torque read as 1000 N m: the x force they
    claim is 1.7-3.1 kN off what the accelerometer measures. The observer ignores the torques then, as while their
    message is out; it does not blame the wheel-speed sensor, whose spin the wrong torque would drive."""
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    caplog.set_level(logging.INFO, logger="trfcd.estimation.forces")
    res = simulate(load_scenario("sine_steer"))
    fy_true = np.asarray(res.truth["fy"])
    obs, clean = ForceObserver(VEH), ForceObserver(VEH)
    fy, fy_clean, failed = [], [], []
    for k, s in enumerate(samples(res)):
        fy_clean.append(clean.step(s, CYCLE_S).fy)
        if k >= 500:
            s.torque = s.torque.copy()
            s.torque[wheel] = torque_n_m
        fy.append(obs.step(s, CYCLE_S).fy)
        failed.append(obs.failed_inputs)
    n = len(fy)
    err = np.sqrt(np.mean((np.array(fy) - fy_true[:n])[600:] ** 2, axis=0))
    err_clean = np.sqrt(np.mean((np.array(fy_clean) - fy_true[:n])[600:] ** 2, axis=0))
    # with the torques believed: 260-790 N on each wheel; ignored: within 10 N of the sound torques' 49-57 N
    assert np.all(err < err_clean + 10.0)
    assert clean.planar.torque_check.episodes == 0 and not any(f & int(Input.TORQUE) for f in failed[:500])
    assert obs.planar.torque_check.episodes == 1 and all(f == int(Input.TORQUE) for f in failed[510:])  # within 0.1 s
    assert obs.planar.wheel_rejections == [0, 0, 0, 0]
    said = [r.getMessage() for r in caplog.records]
    assert sum("wheel torques rejected" in m for m in said) == 1 and not any("wheel speed" in m for m in said)


@pytest.mark.parametrize("fault", ["zero", "frozen"])
def test_a_gnss_velocity_the_wheels_contradict_is_ignored_and_said(fault, caplog):
    """The GNSS/INS velocity reading 0, or frozen, while its frames stay on time: believed, u follows it (the wheel
    speeds inform only the spins while it is on the bus). The wheels' speed contradicts it; it is then ignored as
    while its message is out, and the wheels give u."""
    from pathlib import Path

    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    caplog.set_level(logging.INFO, logger="trfcd.estimation.forces")
    brake = Path(__file__).resolve().parents[1] / "benchmarks" / "scenarios" / "brake_turn.toml"
    res = simulate(load_scenario(brake))  # a turn, braking from 20 m/s: a frozen reading drifts off
    smp = samples(res)[:1500]
    u_true = np.asarray(res.truth["u"])[: len(smp)]
    obs = ForceObserver(VEH)
    u, failed = [], []
    for k, s in enumerate(smp):
        if k >= 500:
            s.velocity = np.zeros(3) if fault == "zero" else smp[500].velocity.copy()
        u.append(obs.step(s, CYCLE_S).velocity[0])
        failed.append(obs.failed_inputs)
    err = np.abs(np.array(u) - u_true)
    assert not any(failed[:500]) and obs.planar.gnss_check.episodes == 1 and failed[-1] == int(Input.GNSS_VELOCITY)
    # the wheels' u: within 0.2 m/s from a second after the rejection (believed, u followed the reading: up to
    # 20 m/s off); a frozen reading is rejected once it has read the same to the bit for 0.3 s while the wheels'
    # speed moved 0.3 m/s (the residual alone waited for 1.4 m/s of drift, as the car braked)
    first = failed.index(int(Input.GNSS_VELOCITY))
    assert err[first + 100 :].max() < 0.2
    if fault == "frozen":
        assert err[first] < 0.5 and obs.planar.gnss_frozen
    said = [r.getMessage() for r in caplog.records]
    assert sum("GNSS/INS velocity rejected" in m for m in said) == 1
    rejected = next(m for m in said if "GNSS/INS velocity rejected" in m)
    assert ("to the bit" in rejected) == (fault == "frozen")


def test_without_the_suspension_the_loads_come_from_the_quasi_static_load_transfer(caplog):
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    caplog.set_level(logging.INFO, logger="trfcd.estimation.forces")
    res = simulate(load_scenario("sine_steer"))
    smp = samples(res)
    fz_true = np.asarray(res.truth["fz"])[: len(smp)]
    out_bit = int(Input.SUSPENSION)
    obs = ForceObserver(VEH)
    fz = []
    for k, s in enumerate(smp):
        if 300 <= k < 1500:  # the sensors fall silent mid-drive: the cycles hold their last value, marked stale
            s = dataclasses.replace(s, stale=int(s.stale) | out_bit, hz=smp[299].hz)
        f = obs.step(s, CYCLE_S)
        assert f.valid or k == 0
        fz.append(f.fz)
    err = np.abs(np.array(fz) - fz_true)[400:1500]  # after the outage's first second
    # the bound for the observer with its sensors (3 % of the static load, RMS) holds without them too
    rms = np.sqrt((err**2).mean(axis=0)) / STATIC
    assert np.all(rms < 0.03) and rms.max() > 0.01  # ... and the outage shows: with them it is 0.5 %
    assert obs.mass_kg == pytest.approx(M, rel=0.01)  # the weighed car is held, not re-weighed from nothing
    said = [r.getMessage() for r in caplog.records]
    assert sum("no suspension deflections" in m for m in said) == 1 and sum("back" in m for m in said) == 1
    # a turn the quasi-static transfer states exactly: 4 m/s^2 to the left, steady, no suspension at all
    obs = ForceObserver(VEH)
    turn = Sample(t=0.0, accel=np.array([0.0, -4.0, -G]), stale=out_bit)
    f = run(obs, [turn] * 500)[-1]
    transfer = M * 4.0 * VEH.body.cg_height_m / C  # the roll moment m h f_y over the half track c, both axles
    left_minus_right = (f.fz[0] - f.fz[1]) + (f.fz[2] - f.fz[3])
    assert left_minus_right == pytest.approx(-transfer, rel=0.05)  # the outer (right) wheels carry it
    assert f.fz.sum() == pytest.approx(STATIC.sum(), rel=0.01)


def test_an_observer_told_to_do_without_the_suspension_ignores_it_and_says_nothing(caplog):
    caplog.set_level(logging.INFO, logger="trfcd.estimation.forces")
    turn = Sample(t=0.0, accel=np.array([0.0, -4.0, -G]), hz=np.full(4, 0.03))  # a 3 cm squat the observer must not see
    told = run(ForceObserver(VEH, use_suspension=False), [turn] * 300)[-1]
    assert not caplog.records  # configured, not an outage: nothing to log
    stale = run(ForceObserver(VEH), [dataclasses.replace(turn, stale=int(Input.SUSPENSION))] * 300)[-1]
    used = run(ForceObserver(VEH), [turn] * 300)[-1]
    np.testing.assert_allclose(told.fz, stale.fz, rtol=1e-9)  # the same loads as an outage's ...
    assert told.fz.sum() == pytest.approx(STATIC.sum(), rel=0.01) and used.fz.sum() > 1.2 * STATIC.sum()


@pytest.mark.parametrize("name", ["constant_steer_case1", "sine_steer"])
def test_without_the_gnss_the_wheel_speeds_carry_u_and_the_models_v(name):
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(load_scenario(name))  # case 1 starts in its turn: v -0.93 m/s, which the first cycle cannot see
    obs = ForceObserver(VEH)
    vel = np.array([obs.step(s.without(Input.GNSS_VELOCITY), CYCLE_S).velocity for s in samples(res)])[100:]
    n = len(vel) + 100
    eu = vel[:, 0] - np.asarray(res.truth["u"])[100:n]
    ev = vel[:, 1] - np.asarray(res.truth["v"])[100:n]
    # 0.02 m/s of v at 9 m/s is 0.13 degree of slip angle (benchmarks/velocity_accuracy.py --without-gnss: u
    # 0.015 / 0.021, v 0.010 / 0.008 m/s; with the GNSS 0.038 / 0.017 and 0.027 / 0.006)
    assert np.sqrt(np.mean(eu**2)) < 0.05 and np.sqrt(np.mean(ev**2)) < 0.02


def test_a_sample_without_an_input_is_what_the_bus_gives_for_a_message_never_received():
    from trfcd.argtypes import optional_inputs

    s = Sample(t=1.0, velocity=np.array([20.0, 0.1, 0.0]), hz=np.full(4, 0.01), stale=int(Input.TORQUE))
    w = s.without(Input.GNSS_VELOCITY | Input.SUSPENSION)
    assert w.stale == int(Input.GNSS_VELOCITY | Input.SUSPENSION | Input.TORQUE)
    assert not w.velocity.any() and not w.hz.any() and s.velocity[0] == 20.0 and s.hz[0] == 0.01  # a copy
    assert optional_inputs("suspension, gnss_velocity") == int(Input.SUSPENSION | Input.GNSS_VELOCITY)
    import argparse

    for bad in ("steering", "imu_accel", "gnss_velocity,wheel_speed", "gps"):
        with pytest.raises(argparse.ArgumentTypeError):
            optional_inputs(bad)


def test_without_the_gnss_a_wheel_speed_sensor_that_fails_to_zero_does_not_take_u_with_it():
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate

    res = simulate(load_scenario("sine_steer"))
    obs = ForceObserver(VEH)
    vel = []
    for k, s in enumerate(samples(res)):
        s = s.without(Input.GNSS_VELOCITY)
        if k >= 500:  # fl's sensor reads 0 from 5 s on, at 20 m/s: its innovation is 80 of its sigmas
            s.omega = s.omega.copy()
            s.omega[0] = 0.0
        vel.append(obs.step(s, CYCLE_S).velocity)
    eu = np.array(vel)[600:, 0] - np.asarray(res.truth["u"])[600 : len(vel)]
    # 0.19 m/s measured, as with the GNSS on the bus (0.29); before the innovation gate, 6.4 m/s
    assert np.sqrt(np.mean(eu**2)) < 0.5
