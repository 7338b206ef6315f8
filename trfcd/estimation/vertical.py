"""Vertical stage of the force-observer cascade: a 12-state EKF for the wheel loads Fz, roll and pitch.

The paper (section 4, after Cordeiro et al.) estimates the vertical forces first, from a 3D vehicle model with a
12-state nonlinear system; the planar stage then uses these loads and the body attitude. Here the 12 states are the
suspension motion and the body attitude, and the loads are a linear output of the state, the corner force balance:

    Fz_i = Fz0_i + k_i hz_i + c_i dhz_i + k_arb (hz_i - hz_j)            (j = the other wheel of the axle)

(static load at the design position + spring + damper + anti-roll bar; the unsprung-mass inertia m_u d2zu/dt2 is
below 10 N on a flat road and is left out). The body accelerations and rates enter as measurements of the same
state: the roll and pitch moment balances of the whole car (the lateral/longitudinal tire forces act h below the
CG, so c sum(Fz_l - Fz_r) = h m a_y + Ixx dp/dt), the gyro rates and the kinematic link between suspension
deflection, tire deflection and body attitude.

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
deflection acceleration d2hz                     | 3 m/s^2       | a 1 Hz, 40 mm suspension stroke peaks near 1.6 m/s^2;
                                                 |               | x2 margin for steering steps
roll / pitch angular acceleration                | 3 rad/s^2     | a 0.05 rad roll at 1.5 Hz peaks near 4 rad/s^2

Measurement noise R                           | sigma              | reason
----------------------------------------------|--------------------|----------------------------------------------
hz_i (potentiometer)                          | 2e-4 m             | 1e-4 m sensor noise (sim/data sheet) x2
p, q gyro (through the Euler rates)           | 3e-3 rad/s         | 1.2e-3 rad/s white at 100 Hz + bias wander
roll / pitch kinematics (pseudo-measurement)  | 1.5e-3 rad         | tire-deflection and unsprung-mass lag residual
roll moment  c sum(Fz_l - Fz_r) = h m a_y     | 20 % + 150 N m     | CG height and mass known to ~10-20 %; Ixx dp/dt
pitch moment a Fz_f - b Fz_r = -h m a_x + Iyy dq | 20 % + 150 N m  | as above

The moment balances are deliberately weak (the suspension is the precise load cell); they correct the damper term
in fast transients and keep the loads consistent when a deflection sensor is biased.
"""

from __future__ import annotations

import math

import numpy as np

from trfcd.params import VehicleParams

N_STATE = 12
HZ = slice(0, 4)
DHZ = slice(4, 8)
PHI, THETA, DPHI, DTHETA = 8, 9, 10, 11

# Process noise (white acceleration densities, see the module docstring table).
SIGMA_DDHZ_M_S2 = 3.0
SIGMA_DDPHI_RAD_S2 = 3.0
# Measurement noise (1 sigma).
SIGMA_HZ_M = 2e-4
SIGMA_GYRO_RAD_S = 3e-3
SIGMA_KINEMATIC_RAD = 1.5e-3
MOMENT_REL = 0.20
MOMENT_ABS_N_M = 150.0
# Initial covariance (1 sigma).
P0_SIGMA = np.array([5e-4] * 4 + [0.02] * 4 + [0.01, 0.01, 0.02, 0.02])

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
        self.m = body.mass_kg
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
        self.R = np.zeros((N_MEAS, N_MEAS))
        self._r_diag_fixed = np.array(
            [SIGMA_HZ_M**2] * 4 + [SIGMA_GYRO_RAD_S**2] * 2 + [SIGMA_KINEMATIC_RAD**2] * 2 + [0.0, 0.0]
        )
        self.x = np.zeros(N_STATE)
        self.P = np.diag(P0_SIGMA**2)
        self.F = np.eye(N_STATE)
        self.Q = np.zeros((N_STATE, N_STATE))
        self._dt = -1.0
        self.z = np.zeros(N_MEAS)
        self.hx = np.zeros(N_MEAS)
        self._I = np.eye(N_STATE)
        self._prev_gyro: np.ndarray | None = None
        self.initialised = False

    # ---- model --------------------------------------------------------------------------------------------
    def _set_dt(self, dt: float) -> None:
        """Constant-velocity transition F and white-acceleration process noise Q for step dt (s)."""
        if dt == self._dt:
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
        return np.sqrt(np.maximum(np.einsum("ij,ij->i", AP, self.A), 0.0))

    def reset(self) -> None:
        self.x[:] = 0.0
        self.P = np.diag(P0_SIGMA**2)
        self._prev_gyro = None
        self.initialised = False

    def initialise(self, hz: np.ndarray) -> None:
        """Start from the measured deflections, at rest in roll/pitch rate, attitude from the kinematics."""
        self.x[:] = 0.0
        self.x[HZ] = hz
        self.x[PHI] = -(self._H0[6] @ self.x)  # H[6] = e_phi - row_phi -> phi = row_phi @ x
        self.x[THETA] = -(self._H0[7] @ self.x)
        self.P = np.diag(P0_SIGMA**2)
        self.initialised = True

    def step(self, hz: np.ndarray, accel: np.ndarray, gyro: np.ndarray, dt: float) -> None:
        """One predict + correct cycle. hz (4,) m, accel (3,) specific force m/s^2, gyro (3,) p q r rad/s."""
        if not self.initialised:
            self.initialise(hz)
            self._prev_gyro = gyro.copy()
            return
        self._set_dt(dt)
        x, P = self.x, self.P
        # predict (linear)
        x[:] = self.F @ x
        P = self.F @ P @ self.F.T + self.Q
        # measurement vector
        p, q, r = float(gyro[0]), float(gyro[1]), float(gyro[2])
        pg = self._prev_gyro
        dp = (p - pg[0]) / dt if pg is not None else 0.0
        dq = (q - pg[1]) / dt if pg is not None else 0.0
        self._prev_gyro = gyro.copy()
        phi, th = x[PHI], x[THETA]
        sphi, cphi, sth, cth = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
        fx, fy = float(accel[0]), float(accel[1])
        mh = self.m * self.h
        z = self.z
        z[0:4] = hz
        z[4] = p
        z[5] = q
        z[6] = 0.0
        z[7] = 0.0
        z[8] = mh * fy + self.ixx * dp
        z[9] = -mh * fx + self.iyy * dq
        H = self.H
        H[:] = self._H0
        # Euler rates: p = dphi - r sin(theta), q = dtheta cos(phi) + r sin(phi) cos(theta)
        H[4, THETA] = -r * cth
        H[5, DTHETA] = cphi
        H[5, PHI] = -x[DTHETA] * sphi + r * cphi * cth
        H[5, THETA] = -r * sphi * sth
        # Moment balances move the gravity part of the specific force (a_y = f_y + g sin(phi)) to h(x).
        H[8, PHI] = -mh * self.g * cphi
        H[9, THETA] = -mh * self.g * cth
        hx = self.hx
        hx[0:4] = x[HZ]
        hx[4] = x[DPHI] - r * sth
        hx[5] = x[DTHETA] * cphi + r * sphi * cth
        hx[6] = self._H0[6] @ x
        hx[7] = self._H0[7] @ x
        hx[8] = self._H0[8] @ x - mh * self.g * sphi
        hx[9] = self._H0[9] @ x - mh * self.g * sth
        R = self.R
        R[np.diag_indices(N_MEAS)] = self._r_diag_fixed
        R[8, 8] = (MOMENT_REL * abs(z[8]) + MOMENT_ABS_N_M) ** 2
        R[9, 9] = (MOMENT_REL * abs(z[9]) + MOMENT_ABS_N_M) ** 2
        # correct
        PHt = P @ H.T
        S = H @ PHt + R
        K = np.linalg.solve(S, PHt.T).T
        x += K @ (z - hx)
        P = P - K @ PHt.T
        self.P = 0.5 * (P + P.T)
