"""Tire-force observer: the paper's EKF cascade (section 4, after Cordeiro et al.), from bus signals only.

Two stages run every 10 ms cycle, in cascade:

1. `trfcd.estimation.vertical.VerticalEKF` (12 states): suspension deflections and rates, roll and pitch. The
   wheel loads are the corner force balance (static load + spring + damper + anti-roll bar) fused with the roll and
   pitch moment balances of the body accelerations and with the gyro. Outputs Fz (4) and the attitude (phi, theta)
   that the planar stage needs to take gravity out of the IMU's specific force.
2. `trfcd.estimation.planar.PlanarEKF` (15 states): u, v, r, the four wheel spins and the per-wheel Fx and Fy.
   Prediction: planar rigid body + wheel spin dynamics + the Dugoff tire at the fixed mu = 0.8 (paper);
   correction: IMU specific force (gravity removed through roll/pitch), yaw rate, GNSS velocity, wheel speeds.

The state vectors and the reason for every noise value are tabulated in the two modules' docstrings (README-ready).
Only `Sample` (bus signals) enters; simulator truth never does.

A non-finite input, state or covariance resets both filters; that cycle reports ``valid=False`` (logged once per
run of consecutive failures). The first cycle after a reset initialises from the measurements and is also
``valid=False``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from trfcd.estimation.planar import FX, FY, PlanarEKF
from trfcd.estimation.types import Sample
from trfcd.estimation.vertical import VerticalEKF
from trfcd.params import VehicleParams

log = logging.getLogger(__name__)

__all__ = ["ForceObserver", "Forces"]


def _nan4() -> np.ndarray:
    return np.full(4, np.nan)


@dataclass(slots=True)
class Forces:
    """Per-wheel tire forces of one cycle (fl, fr, rl, rr), N.

    fx: longitudinal, wheel frame, + forward (drive). fy: lateral, wheel frame, sign of the paper's eq. 3 (< 0 for
    alpha > 0, i.e. to the left in a left turn). fz: normal load, + pressing the tire on the road.
    valid: False on a reset cycle (non-finite input/state) and on the initialising cycle.
    fz_std, fy_std: the filters' 1-sigma (N).
    """

    fx: np.ndarray
    fy: np.ndarray
    fz: np.ndarray
    valid: bool
    fz_std: np.ndarray = field(default_factory=_nan4)
    fy_std: np.ndarray = field(default_factory=_nan4)


class ForceObserver:
    """The EKF cascade: `step(sample, dt_s) -> Forces` once per cycle; `reset()` to start over."""

    def __init__(self, vehicle: VehicleParams) -> None:
        self.vehicle = vehicle
        self.vertical = VerticalEKF(vehicle)
        self.planar = PlanarEKF(vehicle)
        self._failing = False
        self.resets = 0

    def reset(self) -> None:
        """Forget the state; the next step initialises from its measurements."""
        self.vertical.reset()
        self.planar.reset()

    def _invalid(self, why: str) -> Forces:
        self.reset()
        self.resets += 1
        if not self._failing:
            log.warning("force observer reset: %s", why)
            self._failing = True
        z = np.zeros(4)
        return Forces(fx=z.copy(), fy=z.copy(), fz=self.vertical.Fz0.copy(), valid=False)

    def step(self, sample: Sample, dt_s: float) -> Forces:
        """Advance both filters by one cycle of dt_s seconds with the bus signals of `sample`."""
        acc, gyro, vel = sample.accel, sample.gyro, sample.velocity
        omega, delta, hz, torque = sample.omega, sample.delta, sample.hz, sample.torque
        # one finiteness test over all inputs (a NaN/inf anywhere makes the sum non-finite)
        if not (math.isfinite(float(np.concatenate((acc, gyro, vel, omega, delta, hz, torque)).sum())) and dt_s > 0.0):
            return self._invalid("non-finite input")
        vf, pf = self.vertical, self.planar
        first = not (vf.initialised and pf.initialised)
        vf.step(hz, acc, gyro, dt_s, float(vel[0]))
        fz = vf.fz()
        pf.step(vel, gyro, acc, omega, delta, torque, fz, float(vf.x[8]), float(vf.x[9]), dt_s)
        if not math.isfinite(float(vf.x.sum() + vf.P.sum() + pf.x.sum() + pf.P.sum())):
            return self._invalid("non-finite state or covariance")
        self._failing = False
        return Forces(
            fx=pf.x[FX].copy(),
            fy=pf.x[FY].copy(),
            fz=fz,
            valid=not first,
            fz_std=vf.fz_std(),
            fy_std=np.sqrt(np.maximum(pf.P.diagonal()[FY], 0.0)),
        )
