"""Planar stage of the force-observer cascade: a 17-state EKF for the per-wheel longitudinal and lateral forces.

The paper (section 4, after Cordeiro et al.) uses the planar vehicle model in two 7-state EKFs, one per force
direction, both carrying the body velocities (u, v, r) and four forces. This module keeps that model but runs it as
one filter over the union of the states, plus the four wheel spin rates:

- the two 7-state filters share u, v and r, and the steered front wheels couple Fx and Fy (a front Fy enters the
  vehicle-x balance through -Fy sin(delta)); one filter carries that coupling in its covariance instead of passing
  a one-step-old estimate between two filters. With ~17 states the cost is the numpy call overhead, not the flops,
  so one filter is also cheaper than two.
- the wheel spins make Fx observable per wheel: I_w domega/dt = T - R Fx - M_roll, with T on the bus.

State vector x (17)                      | unit  | meaning
-----------------------------------------|-------|-------------------------------------------------------------
x[0] u, x[1] v                           | m/s   | CG velocity, body x (forward) and y (right)
x[2] r                                   | rad/s | yaw rate (SAE, < 0 in a left turn)
x[3:7] omega_fl..rr                      | rad/s | wheel spin rates
x[7:11] Fx_fl..rr                        | N     | longitudinal tire force, wheel frame, + forward
x[11:15] Fy_fl..rr                       | N     | lateral tire force, wheel frame, paper eq. 3 sign (< 0 for alpha > 0)
x[15] b_x, x[16] b_y                     | m/s^2 | specific-force offsets the model does not explain: gravity
                                         |       | through road grade and bank, accelerometer bias and mounting

Prediction model (dt = 10 ms):
- u, v, r: planar rigid body, total mass m, yaw inertia Izz, aero drag 0.5 rho CdA u|u|;
- omega_i: I_w domega/dt = T_i - R Fx_i - f_r Fz_i R;
- Fy_i relaxes to the combined-slip Dugoff force (paper eq. 3) at the fixed mu = ekf_mu (0.8), with the tire's
  lateral relaxation length: tau = sigma_y / V (a first-order lag in distance, as a real tire);
- Fx_i relaxes to the quasi-static wheel balance (T_i - M_roll - I_w a_x / R) / R, with tau = I_w V / (R^2 C_sigma)
  + sigma_x / V. A slip-based Dugoff Fx would close a loop through omega with time constant I_w V / (R^2 C_sigma)
  ~ 6 ms at 20 m/s, stiffer than the 10 ms step (an explicit EKF would oscillate), and the wheel balance measures Fx
  more directly than any slip model. Torque is drive (+) and brake (-), so braking is covered too.
- m and Izz are the data sheet's scaled by the mass the observer weighs from the static loads (forces.py).
- Held inputs (Sample.stale): a held wheel speed is not a measurement; with the torque held (not required by the
  pipeline), undriven wheels keep T = 0, the driven wheels' spins are decoupled and their Fx share the drive force
  equally (one motor command), which the x balance then measures.

Process noise Q (per step)      | value                                    | reason
--------------------------------|------------------------------------------|-----------------------------------------
u, v                            | 3e-4 m/s                                 | the accelerometer pins the kinematics
                                |                                          | (4e-3 m/s^2 white: 4e-5 m/s per step);
                                |                                          | left: model error of the force sums
r                               | 1e-3 rad/s                               | unmodelled aligning moments
omega_i                         | 0.05 rad/s                               | wheel bearing/brake drag, radius change
Fx_i                            | 40 N + 5 % of the torque force           | motor torque error (1 %), rolling resist.
Fy_i                            | Fy(0.8) - Fy(0.3) (+) |C dFy/dC| 0.25    | the Dugoff prior is only as good as its
                                | (+) 30 N, scaled to a stationary spread; | mu (0.3..1.2 around 0.8) and C_alpha
                                | the mu part correlated 0.8 between       | (load dependence, tire spread); the mu
                                | wheels (one road surface)                | part is the spread down to mu = 0.3, not
                                |                                          | the slope at 0.8 (see below)
b_x, b_y                        | 1e-3 m/s^2 (0.01 m/s^2 per sqrt(s))      | a road's bank or grade changes over
                                |                                          | seconds (2 % = 0.2 m/s^2)

Slip angles need v to a few cm/s (0.05 m/s at 10 m/s is 0.3 degree), so v comes from integrating the
accelerometer, with GNSS correcting it over seconds, and b_y takes up what the accelerometer says that the force
model cannot (a banked road). Measured (5 paper-type scenarios, benchmarks/velocity_accuracy.py [--legacy]
[--bank 0.2]): v RMS error 0.011 m/s, against 0.050 m/s with GNSS as white noise of 0.1 m/s and no offset states;
with a 0.2 m/s^2 bank taken in over 2 s, 0.027 against 0.067 m/s.

Because the force uncertainty is the Dugoff model's spread over mu and its sensitivity to C_alpha, an acceleration
innovation is shared between wheels in proportion to how much each wheel's force can actually differ from the
model: a wheel at a slip angle where even a mu = 0.3 road would not saturate it barely moves, the others share in
proportion to their load. The mu part is the spread Fy(mu = 0.8) - Fy(mu = 0.3), not the slope dFy/dmu at 0.8
times 0.3: the slope is zero wherever the prior's tire is linear and small where it starts to saturate
(lambda near 1), though a lower mu saturates the real tire there. Measured against the slope (77 held-out
test scenarios of the training recipe, front wheels, error of the filtered slip angle, benchmarks/slip_accuracy.py): 0.343 -> 0.164 degree RMS
(mu < 0.5: 0.496 -> 0.139; mu > 0.8: 0.224 -> 0.141), the gain mostly on steady turns at the limit; front Fy
error over 18 scenarios 3.48 -> 3.56 % of peak (benchmarks/forces_accuracy.py). What it does not fix: in a noise-free steady turn on mu 0.35 at 1.3 degree (an experiment on the hand-computed turn of
tests/test_forces.py) v settles 0.04 m/s off either way, since the prior's relaxation keeps pulling the slip
angle towards a force the tire does not give.

Without the GNSS/INS velocity (its input stale), the u and v rows are dropped. Row 0 becomes the wheel speeds, each
R omega_i a measurement of its hub's speed along the wheel (`_wheel_speed_row`), with R the rolling radius that
straight running read against the GNSS/INS (`set_rolling_radius_scales`; the data sheet's until then). v then rests
on the accelerometer and the Fy prior. On the simulator (benchmarks/velocity_accuracy.py --without-gnss) v RMS
0.0067 m/s against 0.0107 with the GNSS, because its wheels roll on exactly their radius (docs/evaluation.md,
"Shipped at stop 28").

Without the wheel speeds (their input stale), each spin state is held to its hub's speed along the wheel and the
slip its Fx asks for, Fx / C_sigma (`_rolling_omega`, a pseudo-measurement), and starts there. Left to its own
dynamics the spin drifts, and at first it read 0 (the zeros of a message never received): a locked wheel, whose
combined slip empties the Dugoff prior's Fy. That read 0.305 of mu RMS on the 12 evaluation scenarios (published);
now 0.0754.

Failed signals whose frames stay on time: a wheel-speed reading no wheel can give (a jump of over 10 rad/s from the
last spin, or a slip over 0.5; `_implausible_wheels`) makes that spin follow its hub instead, and torques whose x
force the accelerometer contradicts (`_check_torques`) and a GNSS/INS velocity the wheels contradict
(`_check_gnss`) are ignored as while their message is out. All are counted and read by the observer
(trfcd.estimation.forces), which flags them on the estimates.

Measurement noise R          | sigma        | reason
-----------------------------|--------------|-------------------------------------------------------------------
u, v (GNSS/INS, body frame)  | 0.7 m/s      | 0.05 m/s Gauss-Markov error with tau = 1 s, taken as white noise
                             |              | at dt = 10 ms: sigma sqrt(2 tau / dt) = 0.05 x 14 (without the
                             |              | factor the filter counts 100 correlated samples a second as 100
                             |              | independent ones and follows the GNSS error)
r (gyro)                     | 2e-3 rad/s   | 1.2e-3 rad/s white at 100 Hz + bias wander
omega_i (encoder)            | 0.12 rad/s   | 2048 counts/rev over 10 ms: quantum 0.31 rad/s, sigma q/sqrt(12)
omega_i, wheel speeds out    | 0.1 rad/s    | the hub's speed and the slip of Fx: 0.025 m/s at the hub
f_x, f_y (accelerometer)     | 0.04 m/s^2   | 4e-3 white + 3e-3 bias + gravity through a 2-3 mrad attitude error
                             |              | + CG/mass model error

Observability (why per-wheel forces are only partly observable): the rigid-body equations give three balances
(x, y, yaw) for the four Fy. The rear Fy enter all three identically (delta_r = 0), so their left/right split is not
observable from the body motion at all; the front pair is separated only through sin(delta_fl) != sin(delta_fr) and
the track-width lever arm. With Ackermann steering the four wheels' lateral lines of action meet at the turn centre,
which makes the x, y, yaw rows of the two front wheels almost collinear (the front split is then only weakly
observable: for the paper's case-1 angles a 150 N left/right error moves the x balance by 6 N, below the
accelerometer's noise and the drag/rolling-resistance model error). The splits come from the Dugoff prior and Q
above; the axle sums from the accelerations. Measured on the simulator (paper scenarios, slalom): axle-sum RMS
errors 30-45 N, front left-minus-right RMS error 95-140 N, i.e. the per-wheel Fy error is the prior's split.
The reported fy_std / fz_std are conservative: on the simulator the RMS of error / std is 0.3-0.45.
"""

from __future__ import annotations

import math

import numpy as np

from trfcd.estimation.kalman import correct
from trfcd.estimation.types import Input
from trfcd.params import VehicleParams

N_STATE = 17
U, V, R_ = 0, 1, 2
OMEGA = slice(3, 7)
FX = slice(7, 11)
FY = slice(11, 15)
BX, BY = 15, 16
N_MEAS = 9  # u, v, r, omega x4, f_x, f_y

_TORQUE_BIT = int(Input.TORQUE)  # plain ints: IntFlag arithmetic costs ~3 us per operation
_WHEEL_SPEED_BIT = int(Input.WHEEL_SPEED)
_VELOCITY_BIT = int(Input.GNSS_VELOCITY)
DT_TOL_S = 1e-6  # dt changes smaller than this reuse the cached F entries
V_MIN_M_S = 1.0  # slip kinematics use at least this speed (standstill has no slip angle)
KAPPA_MAX = 0.9

# Process noise (1 sigma per step), see the table above.
SIGMA_UV_M_S = 3e-4
SIGMA_R_RAD_S = 1e-3
SIGMA_OMEGA_RAD_S = 0.05
SIGMA_FX_N = 40.0
SIGMA_FX_REL = 0.05
SIGMA_FX_STALE_N = 100.0  # common drive-force change per step while the torque signal is held
BETA_EQUAL_SHARE = 0.1  # per step: driven wheels' Fx pulled to their mean while the torque is unknown
MU_LOW = 0.3  # the lowest road mu the estimator is specified for (the paper's range: 0.3-1.2)
MU_CORRELATION = 0.8  # mu errors are mostly common to the four wheels (one road)
SIGMA_C_REL = 0.25
SIGMA_FY_FLOOR_N = 30.0
SIGMA_BIAS_M_S2 = 1e-3  # specific-force offsets b_x, b_y (road bank/grade, accelerometer bias): random walk
# Measurement noise (1 sigma).
SIGMA_GNSS_M_S = 0.7
SIGMA_GYRO_RAD_S = 2e-3
SIGMA_WHEEL_RAD_S = 0.12
# Without the GNSS/INS velocity: each wheel's R omega as a measurement of its hub's speed along the wheel, with
# this floor (encoder quantum, rolling-radius error) plus SPEED_SLIP_REL of the speed (cruise slip) plus twice the
# slip its torque asks for, T / (R C_sigma)
SIGMA_WHEEL_SPEED_M_S = 0.05
SPEED_SLIP_REL = 0.01
SIGMA_ACCEL_M_S2 = 0.04
# Without the wheel speeds: each spin held to its hub's speed and the slip its Fx asks for (_rolling_omega), as a
# pseudo-measurement of this sigma (0.1 rad/s: 0.025 m/s at the hub, a slip ratio of 0.1-0.4 % at 6-30 m/s)
SIGMA_ROLLING_OMEGA_RAD_S = 0.1
# A wheel-speed reading no wheel can give (_implausible_wheels) is a failed sensor: that spin follows its hub instead.
# A jump of 10 rad/s in a cycle is 1000 rad/s^2, 1000 N m on the wheel's 1 kg m^2 that neither the bus torque nor the
# tire force explains; a slip of 0.5 is over twice what ABS and TCS allow (the simulator's slip control: 0.2).
WHEEL_JUMP_RAD_S = 10.0
WHEEL_JUMP_SIGMA = 6.0
WHEEL_SLIP_MAX = 0.5
WHEEL_CHECK_MIN_M_S = 3.0
_NO_WHEELS: list[int] = []
# The torque check (_check_torques): the bus torques' x force against m f_x, low-passed over TORQUE_CHECK_TAU_S. On
# the simulator the two agree within 63 N over every kept scenario, braking and accelerating too (115 N on other
# cars). A real car's rolling resistance, drag and accelerometer bias (~200 N between them) set the floor; its torque signals (brakes: from
# the pressure, 10-20 %) and a mass unweighed without the suspension (a payload of 30 % shows as 30 % of the force
# that accelerates or brakes the car) set the share. A wheel reading 1000 N m too much is 3100 N off, a phantom
# 500 N m on an undriven wheel 1700 N; a driven wheel's torque read as 0 at cruise, 150-220 N, is within the margin
# and not caught.
TORQUE_CHECK_TAU_S = 0.1
TORQUE_CHECK_N = 300.0
TORQUE_CHECK_REL = 0.35
TORQUE_CLEAR_S = 1.0
# The GNSS/INS check (_check_gnss): its u against the wheels' (R omega through each hub's kinematics, pooled with the
# wheel-speed row's sigmas), low-passed over GNSS_CHECK_TAU_S. The floor is for the GNSS/INS's own error, the share
# of u for a rolling radius off the data sheet's (speed, load, pressure and wear move it by 1-3 %; on 2 % larger
# wheels the two differ by up to 0.73 m/s at 30 m/s); the sigmas widen with the torques, since a braked or driven
# wheel slips. A GNSS/INS frozen or reading 0 on time is a failed signal, ignored as while it is out.
GNSS_CHECK_TAU_S = 0.2
GNSS_CHECK_M_S = 0.7
GNSS_CHECK_REL = 0.03
GNSS_CHECK_SIGMA = 5.0
GNSS_CLEAR_S = 1.0
# A GNSS/INS velocity that reads the same to the bit for GNSS_STUCK_S (track_gnss; a live unit's noise moves it every
# sample, a 5 Hz receiver's repeats last 0.2 s) while the wheels' speed (low-passed over GNSS_CHECK_TAU_S) has moved by
# GNSS_FROZEN_MOVE_M_S since it last changed is frozen: a noise-free one moves with the car. The IMU check
# (trfcd.estimation.imu) takes no reference from one that has read the same for GNSS_STUCK_S. The residual check alone needs the speed to move by
# GNSS_CHECK_M_S and more (1.4 m/s in the braking turn of benchmarks/failed_signals.py).
GNSS_STUCK_S = 0.3
GNSS_FROZEN_MOVE_M_S = 0.3
# Initial covariance (1 sigma).
P0_SIGMA = np.array([0.2, 0.2, 0.01] + [0.3] * 4 + [200.0] * 4 + [500.0] * 4 + [0.2] * 2)


class SignalCheck:
    """A failed-signal latch: failed once a residual is over its limit, sound again once it has stayed under half
    the limit for clear_s. `episodes` counts the failures since start."""

    def __init__(self, clear_s: float) -> None:
        self.clear_s = float(clear_s)
        self.failed = False
        self.episodes = 0
        self.failed_s = 0.0  # how long the signal has been failed (s)
        self._clear_s = 0.0

    def retract(self) -> None:
        """Take the current failure back (another signal's explained it): sound, and not counted."""
        if self.failed:
            self.failed = False
            self.episodes -= 1
            self._clear_s = 0.0

    def update(self, off: float, limit: float, dt: float) -> None:
        """One cycle of dt seconds with the residual's size `off` and the limit, in the residual's unit."""
        if not self.failed:
            if off > limit:
                self.failed = True
                self.episodes += 1
                self.failed_s = 0.0
                self._clear_s = 0.0
            return
        self.failed_s += dt
        if off < 0.5 * limit:
            self._clear_s += dt
            if self._clear_s >= self.clear_s:
                self.failed = False
        else:
            self._clear_s = 0.0


def dugoff_combined(
    tan_alpha: np.ndarray, kappa: np.ndarray, fz: np.ndarray, mu: float, c_alpha: np.ndarray, c_sigma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Combined-slip Dugoff tire (Dugoff et al. 1969; pure-lateral form = paper eq. 3).

    lambda = mu Fz (1 - |kappa|) / (2 sqrt((C_s kappa)^2 + (C_a tan a)^2)), f = (2 - lambda) lambda if lambda < 1
    else 1; Fy = -C_a tan(a) f / (1 - |kappa|). Returns (Fy, f, dFy/dmu, C_a dFy/dC_a) (N), broadcasting over
    any shape. The sensitivities are those of the pure-lateral model (kappa enters only through 1 - |kappa|); the
    filter's own loop uses C dFy/dC, and for mu the spread down to MU_LOW instead of dFy/dmu (module docstring).
    With l = min(lambda, 1) the two branches are one expression: f = (2 - l) l, dFy/dmu = Fy_lin (2 - 2 l) l / mu,
    C dFy/dC = Fy_lin l^2.
    """
    one_m = 1.0 - np.abs(kappa)
    cat = c_alpha * tan_alpha
    s = np.sqrt((c_sigma * kappa) ** 2 + cat * cat)
    lam = np.minimum(mu * np.maximum(fz, 0.0) * one_m / (2.0 * np.maximum(s, 1e-9)), 1.0)
    f = (2.0 - lam) * lam
    lin = -cat / one_m  # the linear (unsaturated) force
    return lin * f, f, lin * (2.0 - 2.0 * lam) * lam / mu, lin * lam * lam


class PlanarEKF:
    """17-state EKF over u, v, r, the wheel spins, the per-wheel Fx, Fy and two specific-force offsets (see the
    module docstring).

    Textbook names: x, P, F, Q, H, R, K. Inputs per step: road-wheel angles, wheel torques, wheel loads and
    attitude from the vertical stage, and the measured specific force.
    """

    def __init__(self, vehicle: VehicleParams) -> None:
        body, wheel, est = vehicle.body, vehicle.wheel, vehicle.estimator
        self.m_nominal = body.mass_kg
        self.izz_nominal = body.izz_kg_m2
        self.m = body.mass_kg  # the mass in use (set_mass_scale), kg
        self.izz = body.izz_kg_m2
        self.g = body.gravity_m_s2
        self.cda = 0.5 * body.air_density_kg_m3 * body.drag_area_m2
        a, b, c = body.a_m, body.b_m, body.half_track_m
        self.xw = np.array([a, a, -b, -b])  # wheel positions from the CG, body axes
        self.wheelbase = a + b
        self.yw = np.array([-c, c, -c, c])
        self.rw = wheel.radius_m
        self.iw = wheel.inertia_kg_m2
        self.f_roll = wheel.rolling_resistance
        self.c_alpha = np.array([est.cornering_stiffness_front_n_rad] * 2 + [est.cornering_stiffness_rear_n_rad] * 2)
        self.c_sigma = est.longitudinal_stiffness_n
        self.mu = est.ekf_mu
        self.sigma_y = vehicle.tire.relaxation_length_lat_m
        self.sigma_x = vehicle.tire.relaxation_length_lon_m
        self.x = np.zeros(N_STATE)
        self.P = np.diag(P0_SIGMA**2)
        self.F = np.eye(N_STATE)
        self.Q = np.zeros((N_STATE, N_STATE))
        self.H = np.zeros((N_MEAS, N_STATE))
        self.H[0, U] = 1.0
        self.H[1, V] = 1.0
        self.H[2, R_] = 1.0
        for i in range(4):
            self.H[3 + i, 3 + i] = 1.0
        self.H[7, BX] = 1.0
        self.H[8, BY] = 1.0
        self.R = np.diag(
            [SIGMA_GNSS_M_S**2] * 2 + [SIGMA_GYRO_RAD_S**2] + [SIGMA_WHEEL_RAD_S**2] * 4 + [SIGMA_ACCEL_M_S2**2] * 2
        )
        self.K = np.zeros((N_STATE, N_MEAS))
        self.z = np.zeros(N_MEAS)
        self.hx = np.zeros(N_MEAS)
        # perturbation batch (rows: nominal, +du, +dv, +dr) for the Jacobian of the Dugoff prior w.r.t. u, v, r
        self._eps = np.array([1e-3, 1e-3, 1e-5])[:, None]
        self._du = np.array([0.0, 1e-3, 0.0, 0.0])[:, None]
        self._dv = np.array([0.0, 0.0, 1e-3, 0.0])[:, None]
        self._dr = np.array([0.0, 0.0, 0.0, 1e-5])[:, None]
        self._diag_all = np.arange(N_STATE)
        self._diag_fx = np.arange(7, 11)
        self._diag_omega = np.arange(3, 7)
        self._diag_fy = np.arange(11, 15)
        self._qdiag = np.empty(N_STATE)
        self._qdiag[U] = self._qdiag[V] = SIGMA_UV_M_S**2
        self._qdiag[R_] = SIGMA_R_RAD_S**2
        self._qdiag[OMEGA] = SIGMA_OMEGA_RAD_S**2
        self._qdiag[BX] = self._qdiag[BY] = SIGMA_BIAS_M_S2**2
        self._dt = -1.0
        self._torque_stale = False
        self.set_rolling_radius_scales(None)  # the wheels' radii over the ground (straight running reads them)
        self.wheel_rejected: list[int] = _NO_WHEELS  # wheels whose speed reading was rejected this cycle
        self.wheel_rejections = [0] * 4  # cycles each wheel's reading was rejected, since start
        self.torque_residual_n = 0.0  # the bus torques' x force less the accelerometer's, low-passed (N)
        self.torque_check = SignalCheck(TORQUE_CLEAR_S)  # failed: the torques are ignored (_check_torques)
        self.torque_check_paused = False  # set while the front angles are rejected: the check needs them
        self.cos_delta, self.sin_delta = [1.0] * 4, [0.0] * 4  # of the last step's road-wheel angles
        self.gnss_residual_m_s = 0.0  # the GNSS/INS u less the wheels', low-passed (m/s)
        self.gnss_check = SignalCheck(GNSS_CLEAR_S)  # failed: the GNSS/INS velocity is ignored (_check_gnss)
        self.gnss_frozen = False  # the GNSS/INS reads the same to the bit while the wheels' speed moves
        self._gnss_last: tuple[float, float] | None = None
        self.gnss_same_s = 0.0  # how long the GNSS/INS velocity has read the same to the bit (s; track_gnss)
        self._u_wheels_lp = math.nan  # the wheels' u, low-passed over GNSS_CHECK_TAU_S (m/s; nan: to start)
        self._u_wheels_at_change = math.nan  # ... when the GNSS/INS velocity last changed (nan: since a (re)start)
        drive = vehicle.drivetrain.driven
        self._driven_l = [drive in ("front", "all")] * 2 + [drive in ("rear", "all")] * 2
        self._driven_idx = [i for i in range(4) if self._driven_l[i]]
        self._driven_arr = np.array(self._driven_l, dtype=float)
        self._driven_outer = np.outer(self._driven_arr, self._driven_arr) * (1.0 - (1.0 - BETA_EQUAL_SHARE) ** 2)
        self._xw_l = self.xw.tolist()
        self._yw_l = self.yw.tolist()
        self._ca_l = self.c_alpha.tolist()
        # flat indices of the variable entries of F, in the order step() fills self._fvals
        idx = []
        for i in range(4):
            fx, fy = 7 + i, 11 + i
            idx += [
                (U, fx),
                (U, fy),
                (V, fx),
                (V, fy),
                (R_, fx),
                (R_, fy),
                (fx, fx),
                (fy, fy),
                (fy, U),
                (fy, V),
                (fy, R_),
            ]
        idx += [(U, U), (U, V), (U, R_), (V, U), (V, V), (V, R_)]
        self._f_idx = np.array([a * N_STATE + b for a, b in idx])
        self._fvals = [0.0] * len(idx)
        hidx = []
        for i in range(4):
            hidx += [(7, 7 + i), (7, 11 + i), (8, 7 + i), (8, 11 + i)]
        hidx += [(7, U), (8, U)]
        self._h_idx = np.array([a * N_STATE + b for a, b in hidx])
        self._hvals = [0.0] * len(hidx)
        self._q_diag_flat = np.arange(N_STATE) * (N_STATE + 1)
        self.initialised = False

    def _equal_share(self, fxs: list[float], fx_new: list[float]) -> None:
        """Torque unknown: the driven wheels' Fx relax to their mean (one motor command, equal split); F rows."""
        idx = self._driven_idx
        mean = sum(fxs[i] for i in idx) / len(idx)
        b = BETA_EQUAL_SHARE
        F = self.F
        for i in idx:
            fx_new[i] = fxs[i] + b * (mean - fxs[i])
            for j in idx:
                F[7 + i, 7 + j] = b / len(idx)
            F[7 + i, 7 + i] = 1.0 - b + b / len(idx)

    def set_cg(self, a_m: float) -> None:
        """Move the CG: a_m from the front axle (the wheelbase is fixed); wheel positions follow."""
        b_m = self.wheelbase - a_m
        self._xw_l = [a_m, a_m, -b_m, -b_m]
        self.xw = np.array(self._xw_l)

    def set_mass_scale(self, scale: float) -> None:
        """Use mass and yaw inertia = data sheet x scale (a payload spread like the car's own mass)."""
        self.m = self.m_nominal * scale
        self.izz = self.izz_nominal * scale

    # ---- tire / kinematics ----------------------------------------------------------------------------------
    def slips(self, u, v, r, omega, cd, sd, tan_d):
        """Slip angle tangents (paper eq. 1), slip ratios and |vx| (guarded) per wheel; u, v, r may be (k, 1)."""
        vx = u - self.yw * r
        vy = v + self.xw * r
        vxg = np.maximum(np.abs(vx), V_MIN_M_S)
        ratio = vy / vxg
        tan_a = (ratio - tan_d) / (1.0 + ratio * tan_d)  # tan(atan(vy / vx) - delta)
        vxw = vx * cd + vy * sd
        kappa = np.minimum(
            np.maximum((self._rr * omega - vxw) / np.maximum(np.abs(vxw), V_MIN_M_S), -KAPPA_MAX), KAPPA_MAX
        )
        return tan_a, kappa, vxg

    def reset(self) -> None:
        self._u_wheels_lp = self._u_wheels_at_change = math.nan
        self._gnss_last, self.gnss_same_s = None, 0.0
        self.x[:] = 0.0
        self.P = np.diag(P0_SIGMA**2)
        self.initialised = False

    def initialise(self, vel, gyro, omega, delta, torque, fz, stale: int = 0) -> None:
        """Start from the measured velocities/rates, Fx from the wheel balance and Fy from the Dugoff prior. Without
        the GNSS/INS velocity (stale), u from the wheel speeds (their mean times the radius) and v = 0."""
        x = self.x
        if stale & _VELOCITY_BIT:
            x[U], x[V] = self.rw * float(np.mean(omega)), 0.0
        else:
            x[U], x[V] = float(vel[0]), float(vel[1])
        x[R_] = float(gyro[2])
        cd, sd = np.cos(delta), np.sin(delta)
        self.cos_delta, self.sin_delta = cd.tolist(), sd.tolist()
        rolling = self._rolling_omega(x[U], x[V], x[R_], cd, sd, np.zeros(4))
        if stale & _WHEEL_SPEED_BIT:  # no wheel speeds: each wheel rolling freely at its hub's speed
            omega = rolling
        else:  # a reading slipping beyond WHEEL_SLIP_MAX is a failed sensor (_implausible_wheels)
            hub = rolling * self._rr
            bad = (np.abs(hub) > WHEEL_CHECK_MIN_M_S) & (np.abs(self._rr * omega - hub) > WHEEL_SLIP_MAX * np.abs(hub))
            omega = np.where(bad, rolling, omega)
        x[OMEGA] = omega
        tan_a, kappa, _ = self.slips(x[U], x[V], x[R_], omega, cd, sd, np.tan(delta))
        x[FX] = (torque - self.f_roll * fz * self.rw * np.tanh(omega / 0.5)) / self.rw
        x[FY] = dugoff_combined(tan_a, kappa, fz, self.mu, self.c_alpha, self.c_sigma)[0]
        self.P = np.diag(P0_SIGMA**2)
        self.initialised = True

    def _rolling_omega(self, u, v, r, cd, sd, fx) -> np.ndarray:
        """The spin rates (rad/s) of wheels whose hubs move at the body's u, v, r (m/s, rad/s) along wheels steered
        by cos/sin delta, each slipping by the ratio its Fx asks for in the linear region, Fx / C_sigma: what stands
        in for the wheel speeds while they are out (a spin state left to itself drifts, and a wrong spin makes the
        Dugoff prior's combined slip, and so Fy, wrong)."""
        vxw = (u - self.yw * r) * cd + (v + self.xw * r) * sd
        kappa = np.clip(np.asarray(fx, dtype=float) / self.c_sigma, -KAPPA_MAX, KAPPA_MAX)
        return vxw * (1.0 + kappa) / self._rr

    def _implausible_wheels(self, omega, P, cosd, sind, om_before: list[float]) -> list[int]:
        """The wheels whose speed reading no wheel can give (their indices): a jump from the last cycle's spin
        (om_before, the filter's) beyond WHEEL_JUMP_SIGMA sigmas and WHEEL_JUMP_RAD_S, or a slip beyond WHEEL_SLIP_MAX
        of a hub moving faster than WHEEL_CHECK_MIN_M_S (ABS and TCS hold slip near 0.2). A sensor failing to 0 or to
        a wrong value is both; a wheel that really locks or spins up does so over cycles. The jump is taken from the
        last spin, not from the predicted one, so that a wrong torque (which drives the prediction) is not read as a
        failed wheel-speed sensor: the torque check is its own (torque_check)."""
        x = self.x
        u, v, r = float(x[0]), float(x[1]), float(x[2])
        om = omega.tolist()
        out = []
        for i in range(4):
            e = abs(om[i] - om_before[i])
            jump = e > WHEEL_JUMP_RAD_S and e > WHEEL_JUMP_SIGMA * math.sqrt(
                float(P[3 + i, 3 + i]) + SIGMA_WHEEL_RAD_S**2
            )
            hub = (u - self._yw_l[i] * r) * cosd[i] + (v + self._xw_l[i] * r) * sind[i]
            slip = abs(hub) > WHEEL_CHECK_MIN_M_S and abs(
                self.rolling_radius_m[i] * om[i] - hub
            ) > WHEEL_SLIP_MAX * abs(hub)
            if jump or slip:
                out.append(i)
        return out

    def _check_torques(self, torque: list[float], rw: float, dt: float) -> None:
        """Whether the bus torques are failed (torque_check): their x force, low-passed, off the accelerometer's by
        more than TORQUE_CHECK_N + TORQUE_CHECK_REL of the force they claim (sum |T| / R); sound again once under half
        that for TORQUE_CLEAR_S. While failed the torques are ignored, as while their message is stale."""
        limit = TORQUE_CHECK_N + TORQUE_CHECK_REL * sum(abs(t) for t in torque) / rw
        self.torque_check.update(abs(self.torque_residual_n), limit, dt)

    def track_gnss(self, gnss_uv: tuple[float, float] | None, dt: float) -> None:
        """Once per cycle, before the checks that read it: how long the bus's GNSS/INS velocity (u, v in m/s; None:
        not on the bus) has read the same to the bit (gnss_same_s, s)."""
        self.gnss_same_s = self.gnss_same_s + dt if gnss_uv is not None and gnss_uv == self._gnss_last else 0.0
        self._gnss_last = gnss_uv

    def _check_gnss(self, u_gnss, omega, cosd, sind, torque, skip: list[int], dt: float) -> None:
        """Whether the GNSS/INS velocity is failed (gnss_check): its u, low-passed, off the wheels' by more than
        GNSS_CHECK_M_S + GNSS_CHECK_REL |u| + GNSS_CHECK_SIGMA of the wheels' sigma, or frozen while the wheels' speed
        moves (GNSS_STUCK_S, track_gnss); sound again once under half that for GNSS_CLEAR_S.
        Each wheel's R omega gives u through its hub's kinematics, with `_wheel_speed_sigma` (wide for a driven or braked
        wheel) widened by its excess over 3 sigma from the wheels' median, so that the wheels judge
        the GNSS/INS among themselves; `skip` are the wheels whose readings were rejected."""
        x = self.x
        u, v, r = float(x[0]), float(x[1]), float(x[2])
        au = abs(u)
        om = omega.tolist()
        us, sigs = [], []
        for i in range(4):
            c = cosd[i]
            if i in skip or c < 0.5:
                continue
            rr = self.rolling_radius_m[i]
            us.append((rr * om[i] - (v + self._xw_l[i] * r) * sind[i]) / c + self._yw_l[i] * r)
            sigs.append(self._wheel_speed_sigma(i, au, torque[i]) / c)
        if len(us) < 2:
            return
        mid = sorted(us)[len(us) // 2]
        sw = zw = 0.0
        for ui, sig in zip(us, sigs):
            sig += max(0.0, abs(ui - mid) - 3.0 * sig)
            w = 1.0 / (sig * sig)
            sw += w
            zw += w * ui
        u_wheels = zw / sw
        k = 1.0 - math.exp(-dt / GNSS_CHECK_TAU_S)
        self.gnss_residual_m_s += k * (u_gnss - u_wheels - self.gnss_residual_m_s)
        if math.isnan(self._u_wheels_lp):  # the first check since a (re)start: the filter starts at the wheels' speed
            self._u_wheels_lp = u_wheels
        else:
            self._u_wheels_lp += k * (u_wheels - self._u_wheels_lp)
        if self.gnss_same_s == 0.0 or math.isnan(self._u_wheels_at_change):  # it changed, or the first check
            self._u_wheels_at_change = self._u_wheels_lp
        limit = GNSS_CHECK_M_S + GNSS_CHECK_REL * abs(u_gnss) + GNSS_CHECK_SIGMA / math.sqrt(sw)
        off = abs(self.gnss_residual_m_s)
        self.gnss_frozen = (
            self.gnss_same_s >= GNSS_STUCK_S
            and abs(self._u_wheels_lp - self._u_wheels_at_change) > GNSS_FROZEN_MOVE_M_S
        )
        self.gnss_check.update(max(off, 2.0 * limit) if self.gnss_frozen else off, limit, dt)

    def set_rolling_radius_scales(self, scales: list[float] | None) -> None:
        """The wheels' rolling radii over the data sheet's, as straight running read them against the GNSS/INS
        (trfcd.estimation.alignment); None: the data sheet's. They turn each spin into its wheel's speed over the
        ground: the slip ratio of the Dugoff prior, the spin of a wheel whose speed is out, and the wheel-speed row
        while the velocity is out. The torque's force keeps the data sheet's radius."""
        self.rolling_radius_m = [self.rw * (1.0 if scales is None else float(k)) for k in (scales or [1.0] * 4)]
        self._rr = np.array(self.rolling_radius_m)

    def _wheel_speed_sigma(self, i: int, abs_u: float, torque_n_m: float) -> float:
        """Sigma (m/s) of wheel i's R omega as its hub's speed: SIGMA_WHEEL_SPEED_M_S + SPEED_SLIP_REL |u| + twice
        the slip its torque asks for, 2 |T| |u| / (R C_sigma) (the outage's wheel-speed row and the GNSS/INS check)."""
        return (
            SIGMA_WHEEL_SPEED_M_S
            + SPEED_SLIP_REL * abs_u
            + 2.0 * abs(torque_n_m) * abs_u / (self.rolling_radius_m[i] * self.c_sigma)
        )

    def _wheel_speed_row(self, H, R, z, hx, omega, cosd, sind, torque, x) -> None:
        """Row 0 without the GNSS/INS velocity: the wheels' R omega_i, each a measurement of its hub's speed along
        the wheel, (u - y_i r) cos(delta_i) + (v + x_i r) sin(delta_i), up to its slip; pooled by inverse variance
        (sigma_i from `_wheel_speed_sigma`, plus its innovation's excess over 3 sigma_i: a braked or driven wheel slips, a free-rolling one barely, and one far from where the
        state puts it is suspect)."""
        u, v, r = float(x[0]), float(x[1]), float(x[2])
        au = abs(u)
        om = omega.tolist()
        sw = zw = hw = du = dv = dr = 0.0
        for i in range(4):
            rw = self.rolling_radius_m[i]
            xi, yi, c, s = self._xw_l[i], self._yw_l[i], cosd[i], sind[i]
            zi = rw * om[i]
            hi = (u - yi * r) * c + (v + xi * r) * s
            # an innovation beyond 3 sigma widens a wheel's sigma by its excess: a locked wheel, or a failed sensor
            # reading 0, then counts for little against the others (tests/test_forces.py: u 0.19 m/s RMS off, not 6.4)
            sig = self._wheel_speed_sigma(i, au, torque[i])
            sig += max(0.0, abs(zi - hi) - 3.0 * sig)
            w = 1.0 / (sig * sig)
            sw += w
            zw += w * zi
            hw += w * hi
            du += w * c
            dv += w * s
            dr += w * (xi * s - yi * c)
        H[0, :] = 0.0
        H[0, U], H[0, V], H[0, R_] = du / sw, dv / sw, dr / sw
        z[0], hx[0] = zw / sw, hw / sw
        R[0, 0] = 1.0 / sw

    def _set_dt(self, dt: float) -> None:
        """The entries of F that depend only on dt."""
        self._dt = dt
        F = self.F
        F[:] = 0.0
        F[np.arange(7), np.arange(7)] = 1.0  # u, v, r, omega (variable entries are overwritten each step)
        F[BX, BX] = F[BY, BY] = 1.0  # specific-force offsets: random walks
        # I_w domega/dt = T - R Fx - M_roll (no coupling on driven wheels while their torque is unknown)
        unknown = self._driven_arr if self._torque_stale else np.zeros(4)
        F[np.arange(3, 7), self._diag_fx] = (1.0 - unknown) * (-dt * self.rw / self.iw)

    # ---- filter ---------------------------------------------------------------------------------------------
    def step(
        self,
        vel: np.ndarray,
        gyro: np.ndarray,
        accel: np.ndarray,
        omega: np.ndarray,
        delta: np.ndarray,
        torque: np.ndarray,
        fz: np.ndarray,
        phi: float,
        theta: float,
        dt: float,
        stale: int = 0,
    ) -> None:
        """One predict + correct cycle (SI units; arrays of 4 in wheel order fl fr rl rr).

        stale: `Input` bits of held (not fresh) inputs. A held wheel speed or GNSS/INS velocity is not used as a
        measurement (without the velocity, the wheel speeds carry u, and the accelerometer with the Fy prior v); with a
        held torque the wheel balance is switched off (the Fx prior and the spin dynamics) and Fx is a random walk
        that only the body balances inform.

        The per-wheel model (slip kinematics, Dugoff prior and its analytic Jacobian, body forces) is written in
        scalar Python on purpose: a numpy call on a 4-element array costs ~1 us of overhead, ~20x the arithmetic,
        and numpy is kept for the 15 x 15 covariance algebra (benchmarks/forces_accuracy.py prints the step time).
        """
        if not self.initialised:
            self.initialise(vel, gyro, omega, delta, torque, fz, stale)
            return
        gnss_on_bus = not stale & _VELOCITY_BIT
        if self.gnss_check.failed:  # the GNSS/INS velocity contradicts the wheels: as while it is out (_check_gnss)
            stale |= _VELOCITY_BIT
        torque_stale = bool(stale & _TORQUE_BIT) or self.torque_check.failed
        if abs(dt - self._dt) > DT_TOL_S or torque_stale != self._torque_stale:  # dt jitters in the last bits
            self._torque_stale = torque_stale
            self._set_dt(dt)
            self.Q[FX, FX] = 0.0
        x = self.x
        m, izz, rw, iw, g = self.m, self.izz, self.rw, self.iw, self.g
        rr_l = self.rolling_radius_m
        mu, c_sig, sig_y, sig_x = self.mu, self.c_sigma, self.sigma_y, self.sigma_x
        mu_low_ratio = MU_LOW / mu
        xs = x.tolist()
        u, v, r = xs[0], xs[1], xs[2]
        oms, fxs, fys = xs[3:7], xs[7:11], xs[11:15]
        d_l, t_l, fz_l = delta.tolist(), torque.tolist(), fz.tolist()
        xw_l, yw_l, ca_l = self._xw_l, self._yw_l, self._ca_l
        driven = self._driven_l
        ax_corr = float(accel[0]) - g * math.sin(theta)  # yaw-frame a_x (gravity removed)
        dtm = dt / m
        dti = dt / izz
        cda = self.cda
        f_roll_rw = self.f_roll * rw
        self.cos_delta = cosd = [0.0] * 4  # of this step's road-wheel angles (the steering check reads them)
        self.sin_delta = sind = [0.0] * 4
        fy_new = [0.0] * 4
        fx_new = [0.0] * 4
        om_new = [0.0] * 4
        smu = [0.0] * 4
        qfy = [0.0] * 4
        qfx = [0.0] * 4
        fvals = self._fvals
        sfx = -cda * u * abs(u)
        sfy = 0.0
        mz = 0.0
        fx_bus = sfx
        for i in range(4):
            xi, yi, ca = xw_l[i], yw_l[i], ca_l[i]
            cdi = math.cos(d_l[i])
            sdi = math.sin(d_l[i])
            cosd[i] = cdi
            sind[i] = sdi
            td = sdi / cdi
            # slip angle, paper eq. 1: alpha = atan(vy / vx) - delta, and its derivatives w.r.t. u, v, r
            vx = u - yi * r
            vy = v + xi * r
            avx = abs(vx)
            if avx > V_MIN_M_S:
                vxg = avx
                sg = 1.0 if vx > 0.0 else -1.0
            else:
                vxg = V_MIN_M_S
                sg = 0.0
            rho = vy / vxg
            den = 1.0 + rho * td
            ta = (rho - td) / den
            dta = (1.0 + td * td) / (den * den)
            drho_du = -rho * sg / vxg
            drho_dv = 1.0 / vxg
            drho_dr = (xi + rho * yi * sg) / vxg
            # slip ratio from the wheel spin (treated as an input of the Fy prior)
            vxw = vx * cdi + vy * sdi
            kap = (rr_l[i] * oms[i] - vxw) / max(abs(vxw), V_MIN_M_S)
            kap = min(max(kap, -KAPPA_MAX), KAPPA_MAX)
            om1 = 1.0 - abs(kap)
            # combined-slip Dugoff at the fixed mu (see dugoff_combined)
            cat = ca * ta
            s2 = (c_sig * kap) ** 2 + cat * cat
            lam = mu * max(fz_l[i], 0.0) * om1 / (2.0 * max(math.sqrt(s2), 1e-9))
            lin = -cat / om1
            if lam < 1.0:
                fdug = (2.0 - lam) * lam
                dlam_dta = -lam * ca * cat / max(s2, 1e-18)
                dfy_dta = (-ca / om1) * fdug + lin * (2.0 - 2.0 * lam) * dlam_dta
                dfy_dc = lin * lam * lam
            else:
                fdug = 1.0
                dfy_dta = -ca / om1
                dfy_dc = lin
            fy_dug = lin * fdug
            # the prior's spread over the roads it may be wrong about: Dugoff at MU_LOW, which saturates sooner
            lam_lo = lam * mu_low_ratio
            fy_lo = lin * ((2.0 - lam_lo) * lam_lo if lam_lo < 1.0 else 1.0)
            # relaxation (first-order lag in distance) of Fy and of Fx
            beta_y = 1.0 - math.exp(-dt * vxg / sig_y)
            beta_x = 1.0 - math.exp(-dt / (iw * vxg / (rw * rw * c_sig) + sig_x / vxg))
            unknown = torque_stale and driven[i]  # a held torque signal: undriven wheels keep T = 0
            ti = 0.0 if torque_stale else t_l[i]
            if unknown:
                beta_x = 0.0  # replaced below by the equal-share relaxation between driven wheels
            # wheel balance: I_w domega/dt = T - R Fx - M_roll; quasi-static Fx prior
            m_roll = f_roll_rw * fz_l[i] * math.tanh(2.0 * oms[i])
            fx_qs = (ti - m_roll - (iw / rw) * ax_corr) / rw
            # body forces (yaw frame) and yaw moment
            fxi, fyi = fxs[i], fys[i]
            fxb = fxi * cdi - fyi * sdi
            fyb = fxi * sdi + fyi * cdi
            sfx += fxb
            sfy += fyb
            mz += xi * fyb - yi * fxb
            # the x force the bus torques give (the torque check): this wheel's quasi-static Fx at its torque
            fx_bus += ((t_l[i] - m_roll - (iw / rw) * ax_corr) / rw) * cdi - fyi * sdi
            # new states
            if unknown:  # unknown torque: the spin says nothing about Fx (omega is a random walk)
                om_new[i] = oms[i]
            else:
                om_new[i] = oms[i] + (dt / iw) * (ti - rw * fxi - m_roll)
            fx_new[i] = fxi + beta_x * (fx_qs - fxi)
            fy_new[i] = fyi + beta_y * (fy_dug - fyi)
            # F entries, in the order of self._f_idx
            k = 11 * i
            fvals[k] = dtm * cdi
            fvals[k + 1] = -dtm * sdi
            fvals[k + 2] = dtm * sdi
            fvals[k + 3] = dtm * cdi
            fvals[k + 4] = dti * (xi * sdi - yi * cdi)
            fvals[k + 5] = dti * (xi * cdi + yi * sdi)
            fvals[k + 6] = 1.0 - beta_x
            fvals[k + 7] = 1.0 - beta_y
            bd = beta_y * dfy_dta
            fvals[k + 8] = bd * drho_du * dta
            fvals[k + 9] = bd * drho_dv * dta
            fvals[k + 10] = bd * drho_dr * dta
            # process noise: Dugoff-prior uncertainty (mu part correlated across wheels), stationary scaling
            w2 = 1.0 - (1.0 - beta_y) ** 2
            smu[i] = math.sqrt(w2) * (fy_dug - fy_lo)
            qfy[i] = ((SIGMA_C_REL * dfy_dc) ** 2 + SIGMA_FY_FLOOR_N**2) * w2 + smu[i] * smu[i]
            if unknown:
                qfx[i] = SIGMA_FX_N**2 * (1.0 - (1.0 - BETA_EQUAL_SHARE) ** 2)
            else:
                qfx[i] = (SIGMA_FX_N + (SIGMA_FX_REL / rw) * abs(ti)) ** 2 * (1.0 - (1.0 - beta_x) ** 2)
        fvals[44:50] = (1.0 - dtm * 2.0 * cda * abs(u), dt * r, dt * v, -dt * r, 1.0, -dt * u)
        # the torques' x force against the accelerometer's (m f_x: the tire forces and the drag, a grade or not), N, low-passed
        resid = fx_bus - m * ax_corr / math.cos(theta)
        self.torque_residual_n += (1.0 - math.exp(-dt / TORQUE_CHECK_TAU_S)) * (resid - self.torque_residual_n)
        if not (stale & _TORQUE_BIT or self.torque_check_paused):
            self._check_torques(t_l, rw, dt)
        F = self.F
        F.flat[self._f_idx] = fvals
        if torque_stale:
            self._equal_share(fxs, fx_new)
        # state prediction x = f(x)
        x[:BX] = [  # the offsets b_x, b_y are random walks: unchanged
            u + dt * (v * r + sfx / m),
            v + dt * (-u * r + sfy / m),
            r + dt * mz / izz,
            *om_new,
            *fx_new,
            *fy_new,
        ]
        Q = self.Q
        smu_a = np.array(smu)
        Q[FY, FY] = MU_CORRELATION * (smu_a[:, None] * smu_a[None, :])  # np.outer, without its ~2 us of python
        qd = self._qdiag
        qd[7:15] = qfx + qfy
        Q.flat[self._q_diag_flat] = qd  # the Fy diagonal: independent part + the full mu part
        if torque_stale:  # the drive force of the driven wheels moves together (one motor command)
            Q[FX, FX] = SIGMA_FX_STALE_N**2 * self._driven_outer + np.diag(qfx)
        P = F @ self.P @ F.T + Q

        # measurement model h(x) and its Jacobian H (rows 0..6 are constant selections)
        u = x[0]
        cph, sph, cth, sth = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
        spst = sph * sth
        sfx = -cda * u * abs(u)
        sfy = 0.0
        hvals = self._hvals
        for i in range(4):
            cdi, sdi = cosd[i], sind[i]
            fxi, fyi = fx_new[i], fy_new[i]
            sfx += fxi * cdi - fyi * sdi
            sfy += fxi * sdi + fyi * cdi
            k = 4 * i
            hvals[k] = cth * cdi / m
            hvals[k + 1] = -cth * sdi / m
            hvals[k + 2] = (cph * sdi + spst * cdi) / m
            hvals[k + 3] = (cph * cdi - spst * sdi) / m
        sfx /= m
        sfy /= m
        ddrag = 2.0 * cda * abs(u) / m
        hvals[16] = -cth * ddrag
        hvals[17] = -spst * ddrag
        H = self.H
        H.flat[self._h_idx] = hvals
        z = self.z
        z[0:2] = vel[0:2]
        z[2] = gyro[2]
        z[3:7] = omega
        z[7:9] = accel[0:2]
        hx = self.hx
        hx[0:7] = x[0:7]
        # specific force in body axes from the yaw-frame acceleration: gravity enters through roll and pitch
        hx[7] = cth * sfx + g * sth + x[BX]
        hx[8] = cph * sfy + spst * sfx - g * sph * cth + x[BY]

        # correction (kalman.correct: Cholesky solve of S = H P H^T + R)
        R = self.R
        rejected = None if stale & _WHEEL_SPEED_BIT else self._implausible_wheels(omega, P, cosd, sind, oms)
        self.wheel_rejected = rejected or _NO_WHEELS
        if rejected:  # a failed sensor: that spin follows its hub, as while the wheel speeds are out
            R = R.copy()
            roll = self._rolling_omega(x[U], x[V], x[R_], np.array(cosd), np.array(sind), x[FX])
            for i in rejected:
                z[3 + i] = roll[i]
                R[3 + i, 3 + i] = SIGMA_ROLLING_OMEGA_RAD_S**2
                self.wheel_rejections[i] += 1
        if gnss_on_bus and not stale & _WHEEL_SPEED_BIT:
            self._check_gnss(float(vel[0]), omega, cosd, sind, t_l, rejected or _NO_WHEELS, dt)
        if stale & (_WHEEL_SPEED_BIT | _VELOCITY_BIT):
            if R is self.R:
                R = R.copy()
            if stale & _WHEEL_SPEED_BIT:  # a held wheel speed carries no information: the spins follow the hubs
                z[3:7] = self._rolling_omega(x[U], x[V], x[R_], np.array(cosd), np.array(sind), x[FX])
                R[self._diag_omega, self._diag_omega] = SIGMA_ROLLING_OMEGA_RAD_S**2
            if stale & _VELOCITY_BIT:  # nor a held GNSS/INS velocity: u from the wheels, v from the models
                R[1, 1] = 1e6
                if stale & _WHEEL_SPEED_BIT:
                    R[0, 0] = 1e6
                else:
                    H = H.copy()
                    self._wheel_speed_row(H, R, z, hx, omega, cosd, sind, t_l, x)
        updated = correct(x, P, H, R, z, hx)
        if updated is None:  # S not positive definite: the covariance is broken, let the observer reset
            self.P = np.full((N_STATE, N_STATE), np.nan)
            return
        self.K, self.P = updated
