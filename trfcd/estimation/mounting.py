"""The motion sensors' signals turned to the body's axes and moved from where they sit to the CG (rigid body).

A unit turned on the body (`[mounting] imu_rotation_deg`) reads its accelerations, rates and velocity in its own
axes: they are turned to the body's first, x_body = R x_unit (`trfcd.params.Mounting.rotation`).

The observer's models are written at the CG (DESIGN.md: the accelerometer's specific force and the GNSS/INS
velocity of the CG). A car's IMU is rarely there. At a point rho from the CG (body axes, m), a rigid body gives

    f_sensor = f_cg + omega_dot x rho + omega x (omega x rho)     (specific force, m/s^2)
    v_sensor = v_cg + omega x rho                                 (velocity, m/s)

with omega the body rates (rad/s), the same anywhere on the body. So the CG's values are the sensor's less those
terms. omega_dot (rad/s^2) is not on the bus. `RateDerivative` estimates it from the gyro: a steady-state Kalman
filter per axis on (omega, omega_dot, omega_ddot), driven by a white third derivative of omega, of sd 316 rad/s^4
(the body's handling and suspension motions, 0.1-0.5 rad/s at 0.5-2 Hz, have third derivatives of 100-300). It
estimates the current omega_dot without the delay of a low-pass and a backward difference. That delay is what
costs: with the unit 1.3 m from the CG, a 1 Hz weave at 20 m/s reads 0.087 at the CG, 0.128 through a 30 Hz
low-pass and a difference, 0.105 through the difference alone, 0.076 through this filter, and 0.087 with the
simulator's own omega_dot (front RMS of the fused mu; benchmarks/scenarios/fast_weave.toml).

Measured on the 12 evaluation scenarios with the unit 0.5-1.3 m from the CG: `benchmarks/model_details.py
--details nominal,unit_rear,unit_front_right,unit_boot_high [--where both]`.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from trfcd.estimation.types import CYCLE_S, Sample

GYRO_NOISE_RAD_S = 1.2e-3  # R = this^2: the gyro's white noise per 100 Hz sample (MTi-100 class density)
JERK_SD_RAD_S4 = 316.0  # Q: sd of the rates' third derivative over a cycle (module doc)


def _cross(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """a x b of two 3-vectors in python floats (np.cross costs ~10 us a call on 3-vectors; this ~0.3 us)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class RateDerivative:
    """omega_dot of the three body rates: a steady-state Kalman filter per axis (filterpy's names).

    State x (3 axes, 3) = (omega rad/s, omega_dot rad/s^2, omega_ddot rad/s^3); F the constant-omega_ddot
    transition over dt; Q = q G G^T with G = (dt^3/6, dt^2/2, dt) and q = JERK_SD_RAD_S4^2; H = (1, 0, 0), R the gyro's
    variance. The gain K is the steady state of the Riccati equation (scipy.linalg.solve_discrete_are), computed
    once: the cycle is fixed. The first gyro sample sets omega (omega_dot 0); a non-finite one is skipped (predict
    only), and a non-finite state resets the filter.
    """

    def __init__(
        self, dt_s: float = CYCLE_S, gyro_noise_rad_s: float = GYRO_NOISE_RAD_S, jerk_sd: float = JERK_SD_RAD_S4
    ) -> None:
        dt = float(dt_s)
        self.F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        G = np.array([[dt**3 / 6.0], [0.5 * dt * dt], [dt]])
        self.Q = jerk_sd**2 * (G @ G.T)
        self.H = np.array([[1.0, 0.0, 0.0]])
        self.R = np.array([[gyro_noise_rad_s**2]])
        P = scipy.linalg.solve_discrete_are(self.F.T, self.H.T, self.Q, self.R)
        self.K = (P @ self.H.T / (self.H @ P @ self.H.T + self.R))[:, 0]
        self._k = tuple(self.K.tolist())
        self.dt = dt
        self.reset()

    def reset(self) -> None:
        self.x: list[list[float]] | None = None  # per axis [omega, omega_dot, omega_ddot]

    def step(self, gyro: list[float]) -> tuple[float, float, float]:
        """One cycle's gyro (p, q, r) rad/s -> the current (p_dot, q_dot, r_dot) rad/s^2."""
        # python floats: three 3-state filters cost ~3 us this way against ~15 us in numpy calls on (3, 3) arrays
        if self.x is None:
            if not all(math.isfinite(g) for g in gyro):
                return (0.0, 0.0, 0.0)
            self.x = [[g, 0.0, 0.0] for g in gyro]
            return (0.0, 0.0, 0.0)
        dt = self.dt
        k0, k1, k2 = self._k
        out = []
        for x, z in zip(self.x, gyro):
            w, wd, wdd = x[0] + dt * x[1] + 0.5 * dt * dt * x[2], x[1] + dt * x[2], x[2]  # x = F x
            if math.isfinite(z):
                e = z - w  # innovation z - H x
                w, wd, wdd = w + k0 * e, wd + k1 * e, wdd + k2 * e
            x[0], x[1], x[2] = w, wd, wdd
            out.append(wd)
        if not all(math.isfinite(v) for v in out):
            self.reset()
            return (0.0, 0.0, 0.0)
        return (out[0], out[1], out[2])


class LeverArm:
    """Turns a Sample's specific force, rates and velocity from the unit's axes to the body's, and moves the force
    and the velocity from the sensors' positions to the CG.

    imu_position_m, velocity_position_m: from the CG, body axes (SAE), m; rotation: R, body vector = R @ the unit's
    (`trfcd.params.Mounting.rotation`; None: aligned). Cost per cycle (`python -m timeit` of `to_cg`, the AMD VM
    of stop 27, two runs): 5-7 us, 11-15 us with a turned unit; nothing at the CG, where the Estimator does not
    build one. State: the `RateDerivative`; `reset` forgets it (a chain restart), and the first cycle after it
    takes omega_dot = 0. A non-finite gyro value is skipped by it, so one bad sample does not poison omega_dot;
    the cycle's own signals stay non-finite and the observer treats the cycle as a fault.
    """

    def __init__(
        self,
        imu_position_m: tuple[float, float, float],
        velocity_position_m: tuple[float, float, float],
        rotation: np.ndarray | None = None,
    ) -> None:
        self.rho_imu = tuple(float(c) for c in imu_position_m)
        self.rho_vel = tuple(float(c) for c in velocity_position_m)
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
        # None when the unit is aligned with the body (the usual case: no matrix product per cycle)
        self.R: tuple[tuple[float, ...], ...] | None = None if np.array_equal(R, np.eye(3)) else tuple(map(tuple, R))
        self.rates = RateDerivative()
        self.omega_dot: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s^2, the last cycle's estimate

    def reset(self) -> None:
        self.rates.reset()
        self.omega_dot = (0.0, 0.0, 0.0)

    def _turn(self, x: list[float]) -> tuple[float, float, float]:
        """The unit's vector in the body's axes: R x."""
        R = self.R
        x0, x1, x2 = x
        if R is None:
            return (x0, x1, x2)
        (a, b, c), (d, e, f), (g, h, i) = R  # written out: a generator over the rows costs 4 us a vector
        return (a * x0 + b * x1 + c * x2, d * x0 + e * x1 + f * x2, g * x0 + h * x1 + i * x2)

    def to_cg(self, sample: Sample) -> Sample:
        """The sample as sensors at the CG, aligned with the body, would have read it (a new Sample; the input is
        not changed)."""
        w = self._turn(sample.gyro.tolist())
        a = self._turn(sample.accel.tolist())
        v = self._turn(sample.velocity.tolist())
        wd = self.omega_dot = self.rates.step(w)
        ri, rv = self.rho_imu, self.rho_vel
        tang = _cross(wd, ri)
        cent = _cross(w, _cross(w, ri))
        rot = _cross(w, rv)
        accel = np.array([a[0] - tang[0] - cent[0], a[1] - tang[1] - cent[1], a[2] - tang[2] - cent[2]])
        velocity = np.array([v[0] - rot[0], v[1] - rot[1], v[2] - rot[2]])
        return Sample(
            t=sample.t,
            accel=accel,
            gyro=sample.gyro if self.R is None else np.array(w),
            velocity=velocity,
            omega=sample.omega,
            delta=sample.delta,
            hz=sample.hz,
            torque=sample.torque,
            stale=sample.stale,
        )
