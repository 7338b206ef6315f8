"""The data that crosses the boundary of the functional core: one Sample in, one Estimate out, per 10 ms cycle.

Wheel order everywhere is fl, fr, rl, rr (index 0..3). Body axes are SAE as in the paper: x forward, y right,
z down; steering angle negative for left turns.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

WHEELS: tuple[str, str, str, str] = ("fl", "fr", "rl", "rr")
CYCLE_S = 0.01  # the pipeline's cycle: 100 Hz


class Status(enum.IntEnum):
    """Per-wheel status, the DBC value table TRFC_StatusTable."""

    INIT = 0
    TDNN = 1
    NLS_FALLBACK = 2
    HOLD_LOW_EXCITATION = 3
    STALE_INPUT = 4
    FAULT = 5


class Input(enum.IntFlag):
    """Input messages, as bits of the stale/fault mask (TRFC_Status.input_faults)."""

    IMU_ACCEL = 1
    IMU_GYRO = 2
    GNSS_VELOCITY = 4
    WHEEL_SPEED = 8
    STEERING = 16
    SUSPENSION = 32
    TORQUE = 64


ALL_INPUTS = Input(127)

# Which inputs each wheel's estimate needs; a stale one puts the wheel in STALE_INPUT and the estimator holds.
# Every wheel needs the body motion (IMU) and its steering angle, and the car's speed from one of VELOCITY_INPUTS.
# Without the suspension the loads come from the quasi-static load transfer (trfcd.estimation.vertical), without
# the GNSS/INS velocity u comes from the wheel speeds and v from the accelerometer and the Fy prior
# (trfcd.estimation.planar), and torques only refine Fx, so none of these alone stale the mu
# (docs/evaluation.md, "Shipped at stop 28").
REQUIRED_INPUTS = Input.IMU_ACCEL | Input.IMU_GYRO | Input.STEERING
VELOCITY_INPUTS = Input.GNSS_VELOCITY | Input.WHEEL_SPEED  # both stale: STALE_INPUT (nothing gives the speed)
# Inputs whose outage the daemon shows as DEGRADED (TRFC_Status.daemon_state): the required ones, and those without
# which the estimate goes on from coarser models.
DEGRADING_INPUTS = REQUIRED_INPUTS | Input.SUSPENSION | Input.GNSS_VELOCITY
# Inputs a car may lack altogether (`trfcd evaluate --without`, [inputs] absent): all but the required, and not
# both velocity ones
OPTIONAL_INPUTS = ALL_INPUTS & ~REQUIRED_INPUTS


def input_names(bits: int) -> list[str]:
    """The lower-case names of the Input bits set in `bits` (gnss_velocity, suspension, ...), in bit order."""
    return [b.name.lower() for b in Input if b & bits and b.name]


def optional_input_bits(names: Sequence[str]) -> int:
    """Input bits of inputs a car may lack, by name (suspension, gnss_velocity, wheel_speed, torque; any case);
    ValueError naming the problem for a required one, an unknown one, or both sources of the speed."""
    known = input_names(OPTIONAL_INPUTS)
    bits = 0
    for n in names:
        key = str(n).strip().lower()
        if key not in known:
            raise ValueError(f"{n!r} is not an input the estimator can do without ({', '.join(known)})")
        bits |= int(Input[key.upper()])
    if (bits & VELOCITY_INPUTS) == VELOCITY_INPUTS:
        raise ValueError("not both gnss_velocity and wheel_speed: one of them must give the speed")
    return bits


def _zeros4() -> np.ndarray:
    return np.zeros(4)


def _nan4() -> np.ndarray:
    return np.full(4, np.nan)


@dataclass(slots=True)
class Sample:
    """The bus signals of one 10 ms cycle, in physical SI units (decoded from the DBC).

    accel: specific force ax, ay, az at the CG, body axes, m/s^2 (az = -g at rest).
    gyro: p, q, r body rates, rad/s.  velocity: u, v, w of the CG in body axes, m/s.
    omega: wheel spin rates rad/s; delta: road-wheel steer angles rad; hz: suspension deflections m (+ compression);
    torque: wheel torques N m (drive +). Arrays of 4 are in WHEELS order.
    stale: Input bits whose message was not received within its allowed age (the value is the last one held).
    """

    t: float
    accel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    omega: np.ndarray = field(default_factory=_zeros4)
    delta: np.ndarray = field(default_factory=_zeros4)
    hz: np.ndarray = field(default_factory=_zeros4)
    torque: np.ndarray = field(default_factory=_zeros4)
    stale: int = 0

    def without(self, inputs: int) -> Sample:
        """This cycle as a car without the `inputs` (Input bits) would put it on its bus: their values zero, as the
        cycle assembly holds for a message never received, and stale. For `trfcd evaluate --without`."""
        out = Sample(self.t, self.accel, self.gyro, self.velocity, self.omega, self.delta, self.hz, self.torque)
        out.stale = int(self.stale) | int(inputs)
        for bit, name in _SAMPLE_FIELDS.items():
            if inputs & bit:
                setattr(out, name, np.zeros_like(getattr(self, name)))
        return out


@dataclass(slots=True)
class Estimate:
    """The estimator's output for one cycle. Arrays of 4 are in WHEELS order.

    mu: the published friction coefficient (chosen by the arbiter), status: Status per wheel, confidence: 0..1.
    mu_tdnn / mu_nls: each method's own estimate; nls_residual: RMS residual of the NLS fit, N (nan if none).
    mu_tdnn is the net's windows fused over time (trfcd.estimation.fusion), mu_tdnn_std its standard deviation
    (nan without fusion), mu_window the net's output on the latest excited window.
    fx, fy, fz: tire forces from the EKF cascade, N (tire frame for fx/fy; fy signed as the paper's eq. 3).
    alpha: slip angles from eq. 1, rad, after the 5 Hz filter. stale: the sample's stale Input bits, and those of
    inputs the observer rejects as failed (WHEEL_SPEED, TORQUE, GNSS_VELOCITY: trfcd.estimation.planar's checks;
    STEERING: trfcd.estimation.steering's; IMU_GYRO, IMU_ACCEL: trfcd.estimation.imu's).
    """

    t: float
    mu: np.ndarray
    status: np.ndarray
    confidence: np.ndarray
    mu_tdnn: np.ndarray
    mu_nls: np.ndarray
    nls_residual: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    fz: np.ndarray
    alpha: np.ndarray
    fy_fz: np.ndarray
    stale: int = 0
    mu_window: np.ndarray = field(default_factory=_nan4)
    mu_tdnn_std: np.ndarray = field(default_factory=_nan4)


_SAMPLE_FIELDS = {
    Input.IMU_ACCEL: "accel",
    Input.IMU_GYRO: "gyro",
    Input.GNSS_VELOCITY: "velocity",
    Input.WHEEL_SPEED: "omega",
    Input.STEERING: "delta",
    Input.SUSPENSION: "hz",
    Input.TORQUE: "torque",
}
