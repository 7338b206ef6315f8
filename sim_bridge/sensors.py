"""Sensor models: what the car's sensors put on the bus, from the simulator's truth at 100 Hz.

- IMU (Xsens MTi 100-series class): specific force and body rates with white noise (the data sheet's noise
  density sampled at 100 Hz: sigma = density * sqrt(fs / 2)) plus a slowly wandering bias (first-order
  Gauss-Markov, stationary sigma and correlation time).
- GNSS/INS velocity in body axes: time-correlated Gauss-Markov error (0.05 m/s per axis, tau 1 s), a small white
  part, and the speed projected through a slowly wandering heading/pitch error (0.2 deg): ~0.1 m/s at 30 m/s.
- Wheel encoders: the count difference over each 10 ms window (quantisation of the wheel angle, so the error
  does not accumulate), from a random initial phase.
- Steering, suspension and torque sensors: white noise; the road-wheel angle sensors also a zero offset each
  (`steering_offset_rad`, 0 by default).
- The IMU and the GNSS/INS velocity are read where the car's [mounting] puts them, in the unit's axes
  (`at_mounting`; at the CG and aligned with the body by default).
- Then every signal is rounded to its DBC resolution and clipped to its DBC range.

One numpy Generator per scenario, seeded with the scenario's seed and drawn in a fixed order: the same seed gives
the same bytes. noise_scale multiplies every sigma and the encoder quantum (0 = noiseless, only DBC rounding).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.signal import lfilter

from sim_bridge.dbc import input_signal_names, load_db, quantise
from trfcd.estimation.types import CYCLE_S, WHEELS

if TYPE_CHECKING:
    from sim_bridge.scenario import Scenario
    from trfcd.params import Mounting, VehicleParams


def gauss_markov(rng: np.random.Generator, n: int, k: int, sigma: float, tau_s: float, dt_s: float) -> np.ndarray:
    """(n, k) stationary first-order Gauss-Markov processes: x[i] = phi x[i-1] + sigma sqrt(1 - phi^2) w[i]."""
    if sigma <= 0 or n == 0:
        return np.zeros((n, k))
    phi = math.exp(-dt_s / tau_s)
    w = rng.standard_normal((n, k))
    x_prev = sigma * rng.standard_normal(k)
    zi = (phi * x_prev)[None, :]
    y, _ = lfilter([sigma * math.sqrt(1.0 - phi * phi)], [1.0, -phi], w, axis=0, zi=zi)
    return y


def encoder_speed(
    omega_rad_s: np.ndarray, counts_per_rev: float, rng: np.random.Generator, dt_s: float = CYCLE_S
) -> np.ndarray:
    """Wheel speed (rad/s) from encoder counts over each sample window; omega (n, 4) is the true spin rate."""
    n = omega_rad_s.shape[0]
    if n == 0:
        return omega_rad_s.copy()
    quantum = 2.0 * math.pi / counts_per_rev
    # wheel angle at the sample instants (trapezoid), plus the angle one window before the first sample
    ang = np.zeros((n + 1, omega_rad_s.shape[1]))
    ang[1] = omega_rad_s[0] * dt_s
    ang[2:] = ang[1] + np.cumsum(0.5 * (omega_rad_s[1:] + omega_rad_s[:-1]) * dt_s, axis=0)
    ang += rng.uniform(0.0, quantum, size=omega_rad_s.shape[1])[None, :]
    counts = np.floor(ang / quantum)
    return np.diff(counts, axis=0) * quantum / dt_s


def at_mounting(
    accel: np.ndarray, gyro: np.ndarray, vel: np.ndarray, mounting: Mounting
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The CG's specific force, the body rates and the CG's velocity (N, 3), body axes, as the car's IMU/INS unit
    reads them: the force at the IMU, f + omega_dot x rho + omega x (omega x rho), and the velocity at its
    reference point, v + omega x rho, then all three in the unit's axes, R^T x (`Mounting.rotation`). omega_dot is
    the central difference of the 100 Hz body rates (np.gradient; exact to O(dt^2) on the simulator's smooth
    truth, whose body motions lie far below 50 Hz)."""
    if mounting.neutral:
        return accel, gyro, vel
    rho_a = np.asarray(mounting.imu_position_m, dtype=float)[None, :]
    rho_v = np.asarray(mounting.velocity_position_m, dtype=float)[None, :]
    omega_dot = np.gradient(gyro, CYCLE_S, axis=0) if gyro.shape[0] > 1 else np.zeros_like(gyro)
    accel = accel + np.cross(omega_dot, rho_a) + np.cross(gyro, np.cross(gyro, rho_a))
    vel = vel + np.cross(gyro, rho_v)
    if any(mounting.imu_rotation_deg):
        R = mounting.rotation()  # x_unit = R^T x_body; on rows: x @ R
        accel, gyro, vel = accel @ R, gyro @ R, vel @ R
    return accel, gyro, vel


def apply_sensors(
    truth: dict[str, np.ndarray], scenario: Scenario, vehicle: VehicleParams, hz_offset_m: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The DBC input signals (name -> (N,) array), noisy and quantised, from the truth of one scenario.

    hz_offset_m: (4,) static compression the suspension sensors read beyond their zero (a car that differs from
    the data sheet the sensors were zeroed on); None = the car is the data-sheet car.
    """
    sp = scenario.sensors
    k = scenario.noise_scale
    n = truth["u"].shape[0]
    rng = np.random.default_rng(scenario.seed)
    fs = 1.0 / CYCLE_S
    raw: dict[str, np.ndarray] = {}

    accel = np.stack([truth["ax"], truth["ay"], truth["az"]], axis=1)
    gyro = np.stack([truth["p"], truth["q"], truth["r"]], axis=1)
    vel = np.stack([truth["u"], truth["v"], truth["w"]], axis=1)
    accel, gyro, vel = at_mounting(accel, gyro, vel, vehicle.mounting)
    omega = truth["omega"].copy()
    delta = truth["delta"].copy()
    if any(sp.steering_offset_rad):
        delta += np.asarray(sp.steering_offset_rad, dtype=float)[None, :]
    hz = truth["hz"].copy()
    if hz_offset_m is not None:
        hz += hz_offset_m
    torque = truth["torque"].copy()
    if k > 0:
        # Draw order is part of the reproducibility contract: do not reorder.
        accel += k * sp.accel_noise_density_m_s2_rthz * math.sqrt(fs / 2) * rng.standard_normal((n, 3))
        accel += gauss_markov(rng, n, 3, k * sp.accel_bias_sigma_m_s2, sp.accel_bias_tau_s, CYCLE_S)
        gyro += k * sp.gyro_noise_density_rad_s_rthz * math.sqrt(fs / 2) * rng.standard_normal((n, 3))
        gyro += gauss_markov(rng, n, 3, k * sp.gyro_bias_sigma_rad_s, sp.gyro_bias_tau_s, CYCLE_S)
        gm_sigma = np.array(
            [sp.gnss_velocity_sigma_m_s, sp.gnss_velocity_sigma_m_s, sp.gnss_velocity_vertical_sigma_m_s]
        )
        vel += gauss_markov(rng, n, 3, k, sp.gnss_velocity_tau_s, CYCLE_S) * gm_sigma[None, :]
        vel += k * sp.gnss_velocity_white_m_s * rng.standard_normal((n, 3))
        att = gauss_markov(rng, n, 2, k * sp.attitude_error_sigma_rad, sp.attitude_error_tau_s, CYCLE_S)
        speed = truth["u"]
        vel[:, 1] += speed * att[:, 0]  # heading error rotates the velocity into the lateral axis
        vel[:, 2] -= speed * att[:, 1]  # pitch error into the vertical axis
        omega = encoder_speed(omega, sp.encoder_counts_per_rev / k, rng)
        delta += k * sp.steering_sigma_rad * rng.standard_normal((n, 4))
        hz += k * sp.suspension_sigma_m * rng.standard_normal((n, 4))
        torque += k * (sp.torque_sigma_n_m + sp.torque_rel_sigma * np.abs(torque)) * rng.standard_normal((n, 4))
    for i, name in enumerate(("ax", "ay", "az")):
        raw[name] = accel[:, i]
    for i, name in enumerate(("p", "q", "r")):
        raw[name] = gyro[:, i]
    for i, name in enumerate(("u", "v", "w")):
        raw[name] = vel[:, i]
    for i, w in enumerate(WHEELS):
        raw[f"omega_{w}"] = omega[:, i]
        raw[f"delta_{w}"] = delta[:, i]
        raw[f"hz_{w}"] = hz[:, i]
        raw[f"torque_{w}"] = torque[:, i]
    db = load_db()
    return {name: quantise(name, raw[name], db) for name in input_signal_names(db)}
