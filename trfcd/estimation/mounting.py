"""The motion sensors' signals moved from where they sit on the body to the CG (rigid-body kinematics).

The observer's models are written at the CG (DESIGN.md: the accelerometer's specific force and the GNSS/INS
velocity of the CG). A car's IMU is rarely there. At a point rho from the CG (body axes, m), a rigid body gives

    f_sensor = f_cg + omega_dot x rho + omega x (omega x rho)     (specific force, m/s^2)
    v_sensor = v_cg + omega x rho                                 (velocity, m/s)

with omega the body rates (rad/s), the same anywhere on the body. So the CG's values are the sensor's less those
terms. omega_dot (rad/s^2) is not on the bus: it is the backward difference of the gyro after a 2nd-order
Butterworth low-pass at `RATE_CUTOFF_HZ`. The difference of the raw gyro at 100 Hz amplifies its white noise (1.2e-3
rad/s at the MTi-100 class density: about 0.17 rad/s^2), and a low-pass delays omega_dot (at 30 Hz: about 7.5 ms,
plus 5 ms for the difference). The delay costs more than the noise. With the unit 1.3 m from the CG, the
evaluation set's sine, lane change and slalom read (front RMS of the published mu) 0.085 / 0.065 / 0.116 through
a 10 Hz low-pass, 0.073 / 0.055 / 0.118 at 20 Hz, 0.066 / 0.051 / 0.120 at 35 Hz and 0.061 / 0.049 / 0.121
with none; with the simulator's true omega_dot 0.055 / 0.048 / 0.125. A three-point difference, lag-free to second
order, read 0.16 at three times the sensor noise. At 30 Hz the difference keeps 0.56 of its raw noise.

Measured on the 12 evaluation scenarios with the unit 0.5-1.3 m from the CG: `benchmarks/model_details.py
--details nominal,unit_rear,unit_front_right,unit_boot_high [--where both]`.
"""

from __future__ import annotations

import math

import numpy as np

from trfcd.estimation.lowpass import LowPass
from trfcd.estimation.types import CYCLE_S, Sample

RATE_CUTOFF_HZ = 30.0  # the gyro's low-pass before it is differentiated into omega_dot (see the module doc)


def _cross(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """a x b of two 3-vectors in python floats (np.cross costs ~10 us a call on 3-vectors; this ~0.3 us)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class LeverArm:
    """Moves a Sample's specific force and velocity from the sensors' positions to the CG.

    imu_position_m, velocity_position_m: from the CG, body axes (SAE), m. State: the low-passed gyro of the last
    cycle (for omega_dot); `reset` forgets it (a chain restart), and the first cycle after it takes omega_dot = 0.
    A non-finite gyro value is held by the low-pass, so one bad sample does not poison omega_dot; the cycle's own
    signals stay non-finite and the observer treats the cycle as a fault.
    """

    def __init__(
        self,
        imu_position_m: tuple[float, float, float],
        velocity_position_m: tuple[float, float, float],
        cutoff_hz: float = RATE_CUTOFF_HZ,
    ) -> None:
        self.rho_imu = tuple(float(c) for c in imu_position_m)
        self.rho_vel = tuple(float(c) for c in velocity_position_m)
        self._lp = LowPass(3, cutoff_hz)
        self._last: tuple[float, float, float] | None = None
        self.omega_dot: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s^2, the last cycle's estimate

    def reset(self) -> None:
        self._lp.reset()
        self._last = None
        self.omega_dot = (0.0, 0.0, 0.0)

    def _omega_dot(self, gyro: np.ndarray, dt_s: float) -> tuple[float, float, float]:
        y = self._lp.step(gyro).tolist()
        last, self._last = self._last, (y[0], y[1], y[2])
        if last is None or not (dt_s > 0.0 and math.isfinite(dt_s)):
            return (0.0, 0.0, 0.0)
        return ((y[0] - last[0]) / dt_s, (y[1] - last[1]) / dt_s, (y[2] - last[2]) / dt_s)

    def to_cg(self, sample: Sample, dt_s: float = CYCLE_S) -> Sample:
        """The sample as sensors at the CG would have read it (a new Sample; the input is not changed).

        dt_s: the bus time since the last cycle passed here (s)."""
        g = sample.gyro.tolist()
        w = (g[0], g[1], g[2])
        wd = self.omega_dot = self._omega_dot(sample.gyro, dt_s)
        ri, rv = self.rho_imu, self.rho_vel
        tang = _cross(wd, ri)
        cent = _cross(w, _cross(w, ri))
        rot = _cross(w, rv)
        a = sample.accel.tolist()
        v = sample.velocity.tolist()
        accel = np.array([a[0] - tang[0] - cent[0], a[1] - tang[1] - cent[1], a[2] - tang[2] - cent[2]])
        velocity = np.array([v[0] - rot[0], v[1] - rot[1], v[2] - rot[2]])
        return Sample(
            t=sample.t,
            accel=accel,
            gyro=sample.gyro,
            velocity=velocity,
            omega=sample.omega,
            delta=sample.delta,
            hz=sample.hz,
            torque=sample.torque,
            stale=sample.stale,
        )
