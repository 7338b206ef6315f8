"""Vertical stage of the force-observer cascade: a 12-state EKF for the wheel loads Fz, roll and pitch.

The paper (section 4, after Cordeiro et al.) estimates the vertical forces first, from a 3D vehicle model with a
12-state nonlinear system; the planar stage then uses these loads and the body attitude. Here the 12 states are the
suspension motion and the body attitude, and the loads are a linear output of the state, the corner force balance:

    Fz_i = Fz0_i + k_i hz_i + c_i dhz_i + k_arb (hz_i - hz_j)            (j = the other wheel of the axle)

(static load at the design position + spring + damper + anti-roll bar; the unsprung-mass inertia m_u d2zu/dt2 is
below 10 N on a flat road and is left out). The body accelerations and rates enter as measurements of the same
state: the roll and pitch moment balances of the whole car (the lateral/longitudinal tire forces act h below the
CG and the rolled sprung weight shifts sideways, so with the measured specific force f_y,
c sum(Fz_l - Fz_r) = h m f_y + m_u h g sin(phi) + Ixx dp/dt), the gyro rates and the kinematic link between
suspension deflection, tire deflection and body attitude (phi = [(hz_r - hz_l) + (Fz_r - Fz_l) / k_t] / track,
averaged over the axles; theta likewise over the wheelbase). A payload compresses the springs from the design
position, so the loads include it; the observer weighs the car from them (forces.py).

State vector x (12)                          | unit  | meaning
---------------------------------------------|-------|----------------------------------------------------------
x[0:4]  hz_fl, hz_fr, hz_rl, hz_rr           | m     | suspension deflection, + compression, from design position
x[4:8]  dhz_fl ... dhz_rr                    | m/s   | deflection rate (drives the damper force)
x[8]    phi                                  | rad   | body roll, + right side down (SAE)
x[9]    theta                                | rad   | body pitch, + nose up (SAE)
x[10]   dphi                                 | rad/s | roll-angle rate
x[11]   dtheta                               | rad/s | pitch-angle rate

Process noise Q (white acceleration, per step)  | value         | reason
------------------------------------------------|---------------|---------------------------------------------------
deflection acceleration d2hz                     | 1 m/s^2       | handling inputs: a 25 mm stroke at 1 Hz peaks at
                                                 |               | 1 m/s^2 (larger lets hz noise into the damper term)
roll / pitch angular acceleration                | 3 rad/s^2     | a 0.05 rad roll at 1.5 Hz peaks near 4 rad/s^2

Measurement noise R                           | sigma              | reason
----------------------------------------------|--------------------|----------------------------------------------
hz_i (potentiometer)                          | 2e-4 m             | 1e-4 m sensor noise (sim/data sheet) x2
hz_i quasi-static, without the potentiometers | 3e-3 m             | the roll and pitch dynamics it leaves out:
  (the suspension input stale)                |                    | against the simulator's deflections, RMS
                                              |                    | 0.4-0.6 mm in case 1, 1.0 / 1.7 / 2.7 mm in
                                              |                    | the lane change / slalom / sine (max 5.5 mm)
p, q gyro (through the Euler rates)           | 3e-3 rad/s         | 1.2e-3 rad/s white at 100 Hz + bias wander
roll / pitch kinematics (pseudo-measurement)  | 1.5e-3 rad         | tire-deflection and unsprung-mass lag residual
roll moment (above)                           | 20 % + 400 N m     | CG height and mass known to ~10-20 %; a payload
                                              |                    | (100 kg, 0.4 m off the CG) moves the static balance
pitch moment a dFz_f - b dFz_r = -h (m f_x +  | 20 % + 400 N m     | as above
  drag) + m_u h g sin(theta) + Iyy dq/dt      |                    |

The moment balances are deliberately weak: the suspension is the precise load cell, and a payload off the CG biases
a balance written about the data-sheet CG. Measured on the simulator, stronger balances make Fz slightly worse
(benchmarks/forces_accuracy.py); they stay as a consistency check for fast transients.
"""

from __future__ import annotations

import math

import numpy as np

from trfcd.estimation.kalman import correct
from trfcd.params import VehicleParams

N_STATE = 12
HZ = slice(0, 4)
DHZ = slice(4, 8)
PHI, THETA, DPHI, DTHETA = 8, 9, 10, 11

# Process noise (white acceleration densities, see the module docstring table).
SIGMA_DDHZ_M_S2 = 1.0
SIGMA_DDPHI_RAD_S2 = 3.0
# Measurement noise (1 sigma).
SIGMA_HZ_M = 2e-4
SIGMA_HZ_QUASI_STATIC_M = 3e-3  # the quasi-static deflections' error in a transient (no suspension sensors)
SIGMA_GYRO_RAD_S = 3e-3
SIGMA_KINEMATIC_RAD = 1.5e-3
MOMENT_REL = 0.20
MOMENT_ABS_N_M = 400.0
# Initial covariance (1 sigma).
P0_SIGMA = np.array([5e-4] * 4 + [0.02] * 4 + [0.01, 0.01, 0.02, 0.02])

DT_TOL_S = 1e-6  # dt changes smaller than this reuse F and Q
N_MEAS = 10  # hz x4, p, q, roll kinematics, pitch kinematics, roll moment, pitch moment


class VerticalEKF:
    """12-state EKF: suspension deflections and rates, roll and pitch; outputs the four wheel loads Fz (N).

    Textbook names: x (state), P (covariance), F (transition Jacobian), Q (process noise), H (measurement
    Jacobian), R (measurement noise), K (gain). `A` maps the state to the loads: Fz = Fz0 + A x.
    """

    def __init__(self, vehicle: VehicleParams) -> None:
        body, sus = vehicle.body, vehicle.suspension
        g = body.gravity_m_s2
        L = body.wheelbase_m
        self.m_nominal = body.mass_kg
        self.m = body.mass_kg  # mass in the moment balances (the observer updates it from the static loads)
        self.h = body.cg_height_m
        self.a = body.a_m
        self.b = body.b_m
        self.c = body.half_track_m
        self.ixx = body.ixx_kg_m2
        self.iyy = body.iyy_kg_m2
        self.g = g
        # Static tire loads at the design position (total mass, incl. unsprung).
        fz0_f = self.m * g * self.b / (2.0 * L)
        fz0_r = self.m * g * self.a / (2.0 * L)
        self.Fz0 = np.array([fz0_f, fz0_f, fz0_r, fz0_r])
        k = np.array([sus.spring_front_n_m] * 2 + [sus.spring_rear_n_m] * 2)
        cd = np.array([sus.damper_front_n_s_m] * 2 + [sus.damper_rear_n_s_m] * 2)
        karb = np.array([sus.antiroll_front_n_m] * 2 + [sus.antiroll_rear_n_m] * 2)
        A = np.zeros((4, N_STATE))
        for i in range(4):
            j = i ^ 1  # the other wheel of the axle
            A[i, i] = k[i] + karb[i]
            A[i, j] = -karb[i]
            A[i, 4 + i] = cd[i]
        self.A = A
        kt = vehicle.tire.vertical_stiffness_n_m
        track = body.track_m
        # Kinematics: phi = [(hz_fr - hz_fl) + (hz_rr - hz_rl) + ((Fz_fr - Fz_fl) + (Fz_rr - Fz_rl)) / kt] / (2 track)
        lr = np.array([-1.0, 1.0, -1.0, 1.0])  # right minus left
        fr = np.array([-1.0, -1.0, 1.0, 1.0])  # rear minus front
        row_phi = np.zeros(N_STATE)
        row_phi[HZ] = lr / (2.0 * track)
        row_phi += (lr @ A) / (2.0 * track * kt)
        row_th = np.zeros(N_STATE)
        row_th[HZ] = fr / (2.0 * L)
        row_th += (fr @ A) / (2.0 * L * kt)
        # H rows that do not depend on the operating point.
        H = np.zeros((N_MEAS, N_STATE))
        for i in range(4):
            H[i, i] = 1.0
        H[4, DPHI] = 1.0
        H[5, DTHETA] = 1.0
        H[6] = -row_phi
        H[6, PHI] += 1.0
        H[7] = -row_th
        H[7, THETA] += 1.0
        # Roll moment about the CG: c [(Fz_fl - Fz_fr) + (Fz_rl - Fz_rr)] = c * (-lr) @ Fz
        H[8] = self.c * (-lr) @ A
        # Pitch moment: a (Fz_fl + Fz_fr) - b (Fz_rl + Fz_rr), deviation from static
        H[9] = np.array([self.a, self.a, -self.b, -self.b]) @ A
        self._H0 = H
        self.H = H.copy()
        # Without the suspension sensors (stale or never received), the deflections are replaced by their
        # quasi-static values for the measured specific force: the pitch transfer -m h f_x / L split equally over
        # an axle's wheels, the roll transfer m h f_y / c split between the axles by their roll stiffness
        # (k + 2 k_arb: a pure roll of +-d moves the loads by +-(k + 2 k_arb) d), then hz = A_k^-1 dFz with A_k
        # the springs and bars of A. A pseudo-measurement with SIGMA_HZ_QUASI_STATIC_M: the roll and pitch
        # dynamics, the moment balances and the kinematics still act, but a payload does not show.
        roll_k = k + 2.0 * karb
        share = np.array([roll_k[0], roll_k[0], roll_k[2], roll_k[2]]) / (roll_k[0] + roll_k[2])
        self._qs_fx = np.array([-1.0, -1.0, 1.0, 1.0]) * self.m * self.h / (2.0 * L)  # dFz per m/s^2 of f_x
        self._qs_fy = (-lr) * share * self.m * self.h / (2.0 * self.c)  # dFz per m/s^2 of f_y (left: +)
        self._qs_inv = np.linalg.inv(A[:, HZ])
        self.R = np.zeros((N_MEAS, N_MEAS))
        self._r_diag_fixed = np.array(
            [SIGMA_HZ_M**2] * 4 + [SIGMA_GYRO_RAD_S**2] * 2 + [SIGMA_KINEMATIC_RAD**2] * 2 + [0.0, 0.0]
        )
        np.fill_diagonal(self.R, self._r_diag_fixed)
        self.K = np.zeros((N_STATE, N_MEAS))
        # the operating-point entries of H, in the order step() writes them
        hidx = [(4, THETA), (5, DTHETA), (5, PHI), (5, THETA), (8, PHI), (9, THETA)]
        self._h_idx = np.array([a * N_STATE + b for a, b in hidx])
        # unsprung mass: its weight does not roll/pitch with the body (the sprung weight's moment does)
        self.cda = 0.5 * body.air_density_kg_m3 * body.drag_area_m2
        self.m_unsprung = 2.0 * (vehicle.wheel.unsprung_mass_front_kg + vehicle.wheel.unsprung_mass_rear_kg)
        self.x = np.zeros(N_STATE)
        self.P = np.diag(P0_SIGMA**2)
        self.F = np.eye(N_STATE)
        self.Q = np.zeros((N_STATE, N_STATE))
        self._dt = -1.0
        self.z = np.zeros(N_MEAS)
        self.hx = np.zeros(N_MEAS)
        self._I = np.eye(N_STATE)
        self._prev_gyro: list[float] = [0.0, 0.0, 0.0]
        self.initialised = False
        self._hz_valid = True

    # ---- model --------------------------------------------------------------------------------------------
    def _set_dt(self, dt: float) -> None:
        """Constant-velocity transition F and white-acceleration process noise Q for step dt (s)."""
        if abs(dt - self._dt) <= DT_TOL_S:  # bus-time differences jitter in the last bits
            return
        self._dt = dt
        F = np.eye(N_STATE)
        Q = np.zeros((N_STATE, N_STATE))
        q11, q12, q22 = dt**4 / 4.0, dt**3 / 2.0, dt**2
        for pos, vel, sig in [(i, 4 + i, SIGMA_DDHZ_M_S2) for i in range(4)] + [
            (PHI, DPHI, SIGMA_DDPHI_RAD_S2),
            (THETA, DTHETA, SIGMA_DDPHI_RAD_S2),
        ]:
            F[pos, vel] = dt
            s2 = sig * sig
            Q[pos, pos] = q11 * s2
            Q[pos, vel] = Q[vel, pos] = q12 * s2
            Q[vel, vel] = q22 * s2
        self.F = F
        self.Q = Q

    def fz(self) -> np.ndarray:
        """Wheel loads (4,) N from the current state."""
        return self.Fz0 + self.A @ self.x

    def fz_std(self) -> np.ndarray:
        """1-sigma of the wheel loads (4,) N, from A P A^T."""
        AP = self.A @ self.P
        return np.sqrt(np.maximum((AP * self.A).sum(axis=1), 0.0))

    def reset(self) -> None:
        self.x = np.zeros(N_STATE)
        self.P = np.diag(P0_SIGMA**2)
        self.initialised = False

    def initialise(self, hz: np.ndarray) -> None:
        """Start from the measured deflections, at rest in roll/pitch rate, attitude from the kinematics."""
        self.x = np.zeros(N_STATE)
        self.x[HZ] = hz
        self.x[PHI] = -(self._H0[6] @ self.x)  # H[6] = e_phi - row_phi -> phi = row_phi @ x
        self.x[THETA] = -(self._H0[7] @ self.x)
        self.P = np.diag(P0_SIGMA**2)
        self.initialised = True

    def quasi_static_hz(self, accel: np.ndarray) -> np.ndarray:
        """The deflections (4,) m that carry the quasi-static load transfer of the specific force accel (m/s^2)."""
        return self._qs_inv @ (self._qs_fx * float(accel[0]) + self._qs_fy * float(accel[1]))

    def step(
        self, hz: np.ndarray, accel: np.ndarray, gyro: np.ndarray, dt: float, u: float = 0.0, hz_valid: bool = True
    ) -> None:
        """One predict + correct cycle. hz (4,) m, accel (3,) specific force m/s^2, gyro (3,) p q r rad/s, u m/s
        (forward speed, for the aerodynamic drag in the pitch balance). hz_valid False: the suspension sensors are
        out, and hz is ignored for the quasi-static deflections (quasi_static_hz)."""
        if hz_valid != self._hz_valid:
            self._hz_valid = hz_valid
            self.R[HZ, HZ] = np.diag([SIGMA_HZ_M**2 if hz_valid else SIGMA_HZ_QUASI_STATIC_M**2] * 4)
        if not hz_valid:
            hz = self.quasi_static_hz(accel)
        if not self.initialised:
            self.initialise(hz)
            self._prev_gyro = gyro.tolist()
            return
        self._set_dt(dt)
        F = self.F
        # predict (linear constant-velocity model)
        x = F @ self.x
        P = F @ self.P @ F.T + self.Q
        # measurement vector z and model h(x), H
        p, q, r = gyro.tolist()
        pg = self._prev_gyro
        dp = (p - pg[0]) / dt
        dq = (q - pg[1]) / dt
        self._prev_gyro = [p, q, r]
        phi, th, dth = float(x[PHI]), float(x[THETA]), float(x[DTHETA])
        sphi, cphi, sth, cth = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
        mh = self.m * self.h
        mug = self.m_unsprung * self.h * self.g
        z = self.z
        z[0:4] = hz
        z[4] = p
        z[5] = q
        z[8] = mh * float(accel[1]) + self.ixx * dp
        z[9] = -mh * float(accel[0]) + self.iyy * dq - self.h * self.cda * u * abs(u)
        H = self.H
        H.flat[self._h_idx] = (-r * cth, cphi, -dth * sphi + r * cphi * cth, -r * sphi * sth, -mug * cphi, -mug * cth)
        hx = self._H0 @ x
        # Euler rates: p = dphi - r sin(theta), q = dtheta cos(phi) + r sin(phi) cos(theta)
        hx[4] = x[DPHI] - r * sth
        hx[5] = dth * cphi + r * sphi * cth
        # moment balances: the unsprung masses' weight shifts with the body's roll/pitch no more than the wheels
        hx[8] -= mug * sphi
        hx[9] -= mug * sth
        R = self.R
        R[8, 8] = (MOMENT_REL * abs(z[8]) + MOMENT_ABS_N_M) ** 2
        R[9, 9] = (MOMENT_REL * abs(z[9]) + MOMENT_ABS_N_M) ** 2
        # correction (kalman.correct: Cholesky solve of S = H P H^T + R)
        updated = correct(x, P, H, R, z, hx)
        if updated is None:
            self.P = np.full((N_STATE, N_STATE), np.nan)
            return
        self.K, self.P = updated
        self.x = x
