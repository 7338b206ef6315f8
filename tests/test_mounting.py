"""Sensors off the CG ([mounting]): the rigid-body lever arm in the simulator's sensors and in the estimator."""

import dataclasses
import re

import numpy as np
import pytest

from sim_bridge.scenario import load_scenario
from sim_bridge.sensors import at_mounting
from sim_bridge.simulate import simulate
from trfcd.errors import ConfigError
from trfcd.estimation.mounting import GYRO_NOISE_RAD_S, LeverArm, RateDerivative
from trfcd.estimation.pipeline import Estimator
from trfcd.estimation.tdnn import TdnnModel
from trfcd.estimation.types import CYCLE_S, Input, Sample
from trfcd.evaluate import rms_from_first_active, run_chain
from trfcd.params import Mounting, load_vehicle, vehicle_digest
from trfcd.training import dataset as ds

VEHICLE = load_vehicle()
BOOT_HIGH = (-1.2, 0.0, -0.5)  # in the boot, above the CG (SAE: z down): 1.3 m from it


def rigid_motion(n: int, rho: tuple[float, float, float]):
    """A rigid body's body rates (roll 1.5 Hz, pitch 1 Hz, yaw 0.5 Hz, handling-sized), its CG's specific force
    and velocity, and the same at the point rho, with omega_dot taken analytically."""
    t = np.arange(n) * CYCLE_S
    amp = np.array([0.1, 0.05, 0.4])  # rad/s
    f = np.array([1.5, 1.0, 0.5])  # Hz
    w = amp * np.sin(2 * np.pi * f * t[:, None])
    wd = amp * 2 * np.pi * f * np.cos(2 * np.pi * f * t[:, None])
    a_cg = np.stack([0.5 * np.sin(t), 6.0 * np.sin(2 * np.pi * 0.5 * t), -9.81 + 0.2 * np.cos(3 * t)], axis=1)
    v_cg = np.stack([15.0 + 0.0 * t, 0.3 * np.sin(2 * np.pi * 0.5 * t), 0.0 * t], axis=1)
    r = np.asarray(rho)[None, :]
    a_s = a_cg + np.cross(wd, r) + np.cross(w, np.cross(w, r))
    v_s = v_cg + np.cross(w, r)
    return t, w, a_cg, v_cg, a_s, v_s


def test_lever_arm_takes_a_rigid_body_s_sensor_signals_back_to_the_cg():
    t, w, a_cg, v_cg, a_s, v_s = rigid_motion(1000, BOOT_HIGH)
    arm = LeverArm(BOOT_HIGH, BOOT_HIGH)
    acc, vel = [], []
    for k in range(t.size):
        out = arm.to_cg(Sample(t=float(t[k]), accel=a_s[k], gyro=w[k], velocity=v_s[k]))
        acc.append(out.accel)
        vel.append(out.velocity)
    acc, vel = np.array(acc)[50:], np.array(vel)[50:]  # after the low-pass's first half second
    np.testing.assert_allclose(vel, v_cg[50:], atol=1e-12)  # omega x rho needs no derivative: exact
    before = np.sqrt(np.mean((a_s[50:] - a_cg[50:]) ** 2, axis=0))
    after = np.sqrt(np.mean((acc - a_cg[50:]) ** 2, axis=0))
    # what is left is omega_dot's delay (about 12 ms): at most a fifth of the lever arm's own error per axis,
    # and below 0.05 m/s^2 (the accelerometer's own bias class is 0.01-0.05 m/s^2)
    assert (after < 0.2 * before).all() and (after < 0.05).all(), (before, after)


def test_rate_derivative_tracks_without_delay_and_tames_the_gyro_noise():
    rd = RateDerivative()
    t = np.arange(3000) * CYCLE_S
    est = np.array([rd.step([0.5 * np.sin(2 * np.pi * tk), 0.0, 0.0])[0] for tk in t])
    true = 0.5 * 2 * np.pi * np.cos(2 * np.pi * t)
    # a 1 Hz yaw weave: RMS within 3 % of its yaw acceleration (the 12 ms delay of a low-pass and a difference
    # leaves 5.3 %)
    assert np.sqrt(np.mean((est - true)[500:] ** 2)) < 0.03 * 0.5 * 2 * np.pi
    rd.reset()
    rng = np.random.default_rng(1)
    noise = [rd.step([0.1 + GYRO_NOISE_RAD_S * rng.standard_normal(), 0.0, 0.0])[0] for _ in range(5000)]
    # the backward difference of the raw gyro has sqrt(2) 1.2e-3 / 0.01 = 0.17 rad/s^2 of noise
    assert np.std(noise[500:]) < 0.1
    assert rd.step([np.nan, 0.0, 0.0])[0] == pytest.approx(noise[-1], abs=0.5)  # skipped: predicted only
    assert all(np.isfinite(rd.step([0.1, 0.0, 0.0])))


def test_lever_arm_leaves_the_other_signals_and_its_input_alone_and_resets():
    arm = LeverArm((0.5, 0.1, 0.0), (0.5, 0.1, 0.0))
    s = Sample(t=1.0, accel=np.array([0.1, 2.0, -9.8]), gyro=np.array([0.0, 0.0, 0.3]), velocity=np.array([10, 0, 0.0]))
    s.omega[:] = 40.0
    s.stale = 8
    before = (s.accel.copy(), s.velocity.copy())
    out = arm.to_cg(s)
    assert out is not s and out.omega is s.omega and out.stale == 8 and out.gyro is s.gyro
    np.testing.assert_array_equal(s.accel, before[0])
    np.testing.assert_array_equal(s.velocity, before[1])
    # yaw 0.3 rad/s at 0.5 m ahead, 0.1 m right: the centripetal term points to the CG, v_y gains r x
    np.testing.assert_allclose(out.accel, [0.1 + 0.09 * 0.5, 2.0 + 0.09 * 0.1, -9.8], atol=1e-12)
    np.testing.assert_allclose(out.velocity, [10.0 + 0.3 * 0.1, -0.3 * 0.5, 0.0], atol=1e-12)
    arm.to_cg(Sample(t=1.01, gyro=np.array([0.0, 0.0, 0.31])))
    assert arm.omega_dot[2] != 0.0
    arm.reset()
    assert arm.omega_dot == (0.0, 0.0, 0.0)
    arm.to_cg(Sample(t=2.0, gyro=np.array([0.0, 0.0, 5.0])))  # the first cycle after a reset: no derivative
    assert arm.omega_dot == (0.0, 0.0, 0.0)


def test_a_turned_unit_is_turned_back_to_the_body_s_axes():
    m = Mounting(imu_rotation_deg=(0.0, 0.0, 90.0))  # the unit's x points to the body's right (SAE y)
    R = m.rotation()
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    arm = LeverArm(m.imu_position_m, m.velocity_position_m, R)
    # driving forward at 10 m/s with 2 m/s^2 to the right, yawing right: the unit reads it all along its -x / +y
    s = Sample(
        t=0.0, accel=np.array([2.0, 0.0, -9.81]), gyro=np.array([0.0, 0.0, 0.3]), velocity=np.array([0.0, -10.0, 0.0])
    )
    out = arm.to_cg(s)
    np.testing.assert_allclose(out.accel, [0.0, 2.0, -9.81], atol=1e-12)
    np.testing.assert_allclose(out.velocity, [10.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out.gyro, [0.0, 0.0, 0.3], atol=1e-12)
    # roll, pitch, yaw compose in the yaw-pitch-roll order, and the simulator's sensors read R^T x
    m = Mounting((0.4, -0.1, 0.2), (0.4, -0.1, 0.2), (3.0, -2.0, 5.0))
    rng = np.random.default_rng(0)
    a, w, v = rng.normal(size=(3, 200, 3))
    _, w_u, _ = at_mounting(a, w, v, m)
    np.testing.assert_allclose(w_u @ m.rotation().T, w, atol=1e-12)


def test_a_non_finite_gyro_does_not_poison_the_next_cycles():
    arm = LeverArm(BOOT_HIGH, BOOT_HIGH)
    for k in range(20):
        arm.to_cg(Sample(t=k * CYCLE_S, gyro=np.array([0.0, 0.0, 0.2])))
    bad = arm.to_cg(Sample(t=0.2, gyro=np.array([np.nan, 0.0, 0.2])))
    assert not np.isfinite(bad.accel).all()  # this cycle is a fault for the observer ...
    good = arm.to_cg(Sample(t=0.21, gyro=np.array([0.0, 0.0, 0.2])))
    assert np.isfinite(good.accel).all() and np.isfinite(arm.omega_dot).all()  # ... the next one is not


def test_simulated_sensors_sit_where_the_mounting_says():
    sc = dataclasses.replace(load_scenario("slalom"), duration_s=6.0, noise_scale=0.0)
    car = dataclasses.replace(VEHICLE, mounting=Mounting(BOOT_HIGH, (0.3, -0.2, 0.0)))
    at_cg, off = simulate(sc), simulate(sc, car)
    tr = off.truth
    np.testing.assert_array_equal(at_cg.truth["ay"], tr["ay"])  # the same car and drive: only the sensors moved
    w = np.stack([tr["p"], tr["q"], tr["r"]], axis=1)
    a = np.stack([tr["ax"], tr["ay"], tr["az"]], axis=1)
    v = np.stack([tr["u"], tr["v"], tr["w"]], axis=1)
    a_s, _, v_s = at_mounting(a, w, v, car.mounting)
    for i, name in enumerate(("ax", "ay", "az")):
        np.testing.assert_allclose(off.signals[name], a_s[:, i], atol=0.001 + 1e-9)  # half the DBC's resolution
    np.testing.assert_allclose(off.signals["v"], v_s[:, 1], atol=0.0025 + 1e-9)
    lever = np.abs(off.signals["ay"] - at_cg.signals["ay"]).max()
    assert lever > 0.3  # m/s^2: the slalom's yaw acceleration at 1.2 m
    assert at_mounting(a, w, v, Mounting())[0] is a  # at the CG the signals are the truth's, untouched


def test_the_estimator_told_where_the_unit_sits_reads_as_if_it_sat_at_the_cg():
    sc = load_scenario("sine_steer")
    model = TdnnModel.load()
    car = dataclasses.replace(VEHICLE, mounting=Mounting(BOOT_HIGH, BOOT_HIGH))
    res_cg, res_off = simulate(sc), simulate(sc, car)

    def front_rms(res, vehicle):
        run = run_chain(sc, res, model, vehicle=vehicle)
        return float(np.mean(rms_from_first_active(run.mu_published, run.mu_true, run.status)[:2]))

    nominal = front_rms(res_cg, VEHICLE)
    told = front_rms(res_off, car)
    not_told = front_rms(res_off, VEHICLE)
    # measured 0.055 at the CG, 0.09 with the unit 1.3 m away and the estimator not told, 0.066 told
    assert told < nominal + 0.02 and not_told > told + 0.015, (nominal, told, not_told)


def test_the_estimator_told_how_the_unit_is_turned_reads_as_if_it_were_aligned():
    sc = dataclasses.replace(load_scenario("constant_steer_case1"), duration_s=20.0)
    model = TdnnModel.load()
    car = dataclasses.replace(VEHICLE, mounting=Mounting(imu_rotation_deg=(0.0, 0.0, 2.0)))
    res_cg, res_off = simulate(sc), simulate(sc, car)

    def front_rms(res, vehicle):
        run = run_chain(sc, res, model, vehicle=vehicle)
        return float(np.mean(rms_from_first_active(run.mu_published, run.mu_true, run.status)[:2]))

    nominal, told, not_told = front_rms(res_cg, VEHICLE), front_rms(res_off, car), front_rms(res_off, VEHICLE)
    # 2 degrees of yaw turn 3.5 % of the forward speed into lateral velocity: 2 degrees of slip at every wheel
    assert abs(told - nominal) < 0.01 and not_told > told + 0.015, (nominal, told, not_told)


def test_estimator_skips_the_lever_arm_at_the_cg_and_resets_it_with_the_chain():
    assert Estimator(VEHICLE, model=False).mounting is None
    est = Estimator(dataclasses.replace(VEHICLE, mounting=Mounting(imu_position_m=(0.2, 0.0, 0.0))), model=False)
    assert est.mounting is not None and est.mounting.rho_vel == (0.0, 0.0, 0.0)
    est.mounting.omega_dot = (1.0, 2.0, 3.0)
    est.reset()
    assert est.mounting.omega_dot == (0.0, 0.0, 0.0)


def test_mounting_is_checked_with_the_key_and_the_file(tmp_path):
    from trfcd.resources import CONFIG_DIR

    base = (CONFIG_DIR / "vehicle.toml").read_text().split("[mounting]")[0]  # the data sheet without its own
    for bad, needle in (
        ("imu_position_m = [0.0, 0.0]", "mounting.imu_position_m"),
        ("imu_position_m = [0.0, 9.0, 0.0]", "mounting.imu_position_m: each component"),
        ("velocity_position_m = [0.0, nan, 0.0]", "mounting.velocity_position_m"),
        ("imu_rotation_deg = [0.0, 0.0, 270.0]", "mounting.imu_rotation_deg: each angle"),
        ("imu_positon_m = [0.0, 0.0, 0.0]", "mounting.imu_positon_m: unknown key"),
    ):
        f = tmp_path / "car.toml"
        f.write_text(base + f"\n[mounting]\n{bad}\n")
        with pytest.raises(ConfigError, match=needle) as exc:
            load_vehicle(f)
        assert str(f) in str(exc.value)


def test_the_sensors_place_is_not_part_of_the_car_but_is_part_of_its_training_data(tmp_path):
    from trfcd.resources import CONFIG_DIR

    car = dataclasses.replace(VEHICLE, mounting=Mounting(BOOT_HIGH, BOOT_HIGH))
    assert vehicle_digest(car) == vehicle_digest(VEHICLE)  # a net trained for the car serves it with any mounting
    plain = tmp_path / "plain.toml"
    moved = tmp_path / "moved.toml"
    plain.write_text((CONFIG_DIR / "vehicle.toml").read_text().split("[mounting]")[0])
    moved.write_text(plain.read_text() + "\n[mounting]\nimu_position_m = [-1.2, 0.0, -0.5]\n")
    assert ds.DatasetRecipe(vehicle_file=str(plain)).key() != ds.DatasetRecipe(vehicle_file=str(moved)).key()


def test_straight_running_tells_a_unit_turned_in_yaw_and_the_estimator_says_so_once(caplog):
    from sim_bridge.frames import samples
    from trfcd.estimation.alignment import StraightRunning

    def straight(yaw_deg: float, seed: int) -> Estimator:
        car = dataclasses.replace(VEHICLE, mounting=Mounting(imu_rotation_deg=(0.0, 0.0, yaw_deg)))
        sc = dataclasses.replace(load_scenario("straight_line"), seed=seed, duration_s=65.0, speed_m_s=15.0)
        est = Estimator(VEHICLE, model=False)  # the data sheet does not know the turn
        for s in samples(simulate(sc, car)):
            est.step(s)
        return est

    caplog.set_level("WARNING", logger="trfcd.estimation.pipeline")
    aligned = straight(0.0, 3)
    yaw, _ = aligned.alignment.estimate_deg()
    # the simulated INS's heading error (0.2 deg, 20 s correlation) leaves about 0.2 deg over a minute
    assert abs(yaw) < 0.4 and not aligned.alignment.yaw_suspect
    assert not [r for r in caplog.records if "straight running" in r.getMessage()]
    turned = straight(2.0, 1)
    yaw, _ = turned.alignment.estimate_deg()
    assert abs(yaw - 2.0) < 0.4 and turned.alignment.yaw_suspect and turned.alignment.straight_s == 60.0
    said = [r.getMessage() for r in caplog.records if "straight running" in r.getMessage()]
    assert len(said) == 1
    told = re.search(r"imu_rotation_deg = \[0, 0, (-?[0-9.]+)\]", said[0])
    assert told and abs(float(told.group(1)) - 2.0) < 0.4
    # only straight running counts: a turn, slow running or steering add nothing
    al = StraightRunning(VEHICLE.body.wheelbase_m)
    for args in ((5.0, 0.0, 0.0, 0.0, 0.0, 0.0), (15.0, 0.5, 0.1, 0.0, 0.0, 0.0), (15.0, 0.0, 0.0, 0.0, 0.0, 2.0)):
        for _ in range(2000):
            al.step(*args)
    assert al.blocks == [] and al.estimate_deg() is None and al.steer_zero_deg() is None


def test_straight_running_tells_the_front_steer_sensors_zero_offsets(caplog):
    from sim_bridge.frames import samples

    caplog.set_level("WARNING", logger="trfcd.estimation.pipeline")
    sc = dataclasses.replace(load_scenario("straight_line"), seed=2, duration_s=65.0, speed_m_s=15.0)
    smp = samples(simulate(sc))
    est = Estimator(VEHICLE, model=False)
    for s in smp:
        est.step(s)
    (fl, fr), _ = est.alignment.steer_zero_deg()
    assert abs(fl) < 0.1 and abs(fr) < 0.1 and not est.alignment.steer_suspect  # the simulator's sensors: zero
    est = Estimator(VEHICLE, model=False)
    for s in smp:  # the same drive, read by front sensors 0.5 and 0.3 degrees off (the car still runs straight)
        est.step(dataclasses.replace(s, delta=s.delta + np.radians([0.5, 0.3, 0.0, 0.0])))
    (fl, fr), _ = est.alignment.steer_zero_deg()
    assert abs(fl - 0.5) < 0.1 and abs(fr - 0.3) < 0.1 and est.alignment.steer_suspect
    said = [r.getMessage() for r in caplog.records if "road-wheel angles" in r.getMessage()]
    assert len(said) == 1 and "+0.50 / +0.30 deg" in said[0], said
    # a car without the GNSS/INS: the wheels give the speed, the steer offsets are read, the yaw and radii are not
    est = Estimator(VEHICLE, model=False)
    for s in smp:
        est.step(dataclasses.replace(s, delta=s.delta + np.radians([0.5, 0.3, 0.0, 0.0])).without(Input.GNSS_VELOCITY))
    (fl, fr), _ = est.alignment.steer_zero_deg()
    assert abs(fl - 0.5) < 0.1 and abs(fr - 0.3) < 0.1 and est.alignment.steer_suspect
    rep = est.alignment.report()
    assert rep["straight_s"] == 60.0 and "unit_yaw_deg" not in rep and "rolling_radius_m" not in rep


def test_the_simulator_s_steering_sensors_read_their_zero_offsets():
    sc = dataclasses.replace(load_scenario("slalom"), duration_s=2.0, noise_scale=0.0)
    off = (0.01, -0.005, 0.0, 0.002)
    plain = simulate(sc)
    shifted = simulate(dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, steering_offset_rad=off)))
    np.testing.assert_array_equal(plain.truth["delta"], shifted.truth["delta"])  # the wheels steer as before
    for i, w in enumerate(("fl", "fr", "rl", "rr")):
        np.testing.assert_allclose(shifted.signals[f"delta_{w}"] - plain.signals[f"delta_{w}"], off[i], atol=1.5e-4)
    bad = dataclasses.replace(sc.sensors, steering_offset_rad=(0.5, 0.0, 0.0, 0.0))
    assert bad.validate() and "steering_offset_rad" in bad.validate()[0][0]


def test_the_checks_are_in_the_daemon_s_health_report():
    import json

    from trfcd.estimation.alignment import BLOCK_CYCLES, StraightRunning
    from trfcd.io.health import Health

    al = StraightRunning(VEHICLE.body.wheelbase_m)
    h = Health()
    assert "sensor_checks" not in h.as_dict()
    h.sensor_checks = al.report
    assert h.as_dict()["sensor_checks"] == {"straight_s": 0.0}
    for _ in range(7 * BLOCK_CYCLES):  # 70 s straight at 20 m/s, the unit turned 1 degree, fl's sensor 0.3 off
        al.step(20.0, -20.0 * np.tan(np.radians(1.0)), 0.0, np.radians(0.3), 0.0, 0.0)
    rep = json.loads(json.dumps(h.as_dict()))["sensor_checks"]  # JSON-ready, as the MQTT health topic sends it
    assert rep["straight_s"] == 70.0 and rep["unit_yaw_deg"] == pytest.approx(1.0, abs=1e-3)
    assert rep["unit_yaw_suspect"] and rep["steer_zero_suspect"]
    assert rep["steer_zero_deg"] == pytest.approx([0.3, 0.0], abs=1e-4)


def test_the_yaw_s_standard_error_carries_the_heading_error_s_correlation_between_blocks():
    from scipy.signal import lfilter

    from trfcd.estimation.alignment import BLOCK_CYCLES, HEADING_ERROR_TAU_S, correlated_se_factor

    # 4000 minutes of a unit-variance Gauss-Markov error at 100 Hz with the INS's correlation time, cut into
    # 6 blocks of 10 s per minute: the scatter of each minute's mean over the block means' standard error
    n_blocks, runs = 6, 4000
    phi = np.exp(-CYCLE_S / HEADING_ERROR_TAU_S)
    rng = np.random.default_rng(5)
    x = lfilter([np.sqrt(1 - phi**2)], [1.0, -phi], rng.standard_normal(runs * n_blocks * BLOCK_CYCLES))
    blocks = x.reshape(runs, n_blocks, BLOCK_CYCLES).mean(axis=2)
    ratio = blocks.mean(axis=1).std() / np.sqrt((blocks.var(axis=1, ddof=1) / n_blocks).mean())
    assert ratio > 2.0  # the naive block standard error is well short of the truth ...
    assert correlated_se_factor(n_blocks) == pytest.approx(ratio, rel=0.05)  # ... and the factor is what it lacks
    assert correlated_se_factor(n_blocks, tau_s=1e-4) == pytest.approx(1.0, abs=1e-3)  # white: no correction
    with pytest.raises(ValueError):
        correlated_se_factor(1)


def test_straight_running_reads_the_rolling_radii_and_the_observer_takes_them_for_its_outages(caplog):
    from sim_bridge.frames import samples
    from trfcd.estimation.alignment import BLOCK_CYCLES, MIN_BLOCKS, StraightRunning

    # by hand: wheels on 0.255 m (the data sheet's 0.25), the rear driven ones slipping 0.3 % more
    al = StraightRunning(VEHICLE.body.wheelbase_m, 0.25)
    u = 20.0
    omega = [u / 0.255, u / 0.255, u / 0.255 * 1.003, u / 0.255 * 1.003]
    for _ in range(MIN_BLOCKS * BLOCK_CYCLES - 1):
        al.step(u, 0.0, 0.0, 0.0, 0.0, 0.0, omega)
    assert al.rolling_radius_scales() is None  # not a minute yet
    al.step(u, 0.0, 0.0, 0.0, 0.0, 0.0, omega)
    scales, ses = al.rolling_radius_scales()
    assert scales == pytest.approx([1.02, 1.02, 1.02 / 1.003, 1.02 / 1.003], rel=1e-9) and max(ses) < 1e-12
    assert al.radius_suspect and al.report()["rolling_radius_m"] == pytest.approx([0.255, 0.255, 0.25424, 0.25424])
    # blocks without fresh wheel speeds (None) or with a wheel that does not turn add no radius
    al = StraightRunning(VEHICLE.body.wheelbase_m, 0.25)
    for k in range(MIN_BLOCKS * BLOCK_CYCLES):
        al.step(u, 0.0, 0.0, 0.0, 0.0, 0.0, None if k % 2 else [80.0, 80.0, 0.0, 80.0])
    assert al.rolling_radius_scales() is None and "rolling_radius_m" not in al.report()
    # through the simulator and the estimator: 65 s straight on 0.255 m wheels
    caplog.set_level("INFO", logger="trfcd.estimation.pipeline")
    car = dataclasses.replace(VEHICLE, wheel=dataclasses.replace(VEHICLE.wheel, radius_m=0.255))
    sc = dataclasses.replace(load_scenario("straight_line"), seed=4, duration_s=65.0, speed_m_s=20.0)
    est = Estimator(VEHICLE, model=False)
    for s in samples(simulate(sc, car)):
        est.step(s)
    radii = est.observer.planar.rolling_radius_m
    assert radii[:2] == pytest.approx([0.255, 0.255], rel=0.002)  # the free-rolling fronts (rolling resistance slip)
    assert radii[2:] == pytest.approx([0.255, 0.255], rel=0.006)  # the driven rears, less their cruise slip
    said = [r for r in caplog.records if "roll on radii" in r.getMessage()]
    assert len(said) == 1 and said[0].levelname == "WARNING" and "over 1 % off" in said[0].getMessage()
    est.reset()
    assert est.observer.planar.rolling_radius_m == [0.25] * 4  # a new car: the data sheet's again
