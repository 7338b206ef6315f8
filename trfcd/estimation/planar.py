"""Planar stage of the force-observer cascade: a 15-state EKF for the per-wheel longitudinal and lateral forces.

The paper (section 4, after Cordeiro et al.) uses the planar vehicle model in two 7-state EKFs, one per force
direction, both carrying the body velocities (u, v, r) and four forces. This module keeps that model but runs it as
one filter over the union of the states, plus the four wheel spin rates:

- the two 7-state filters share u, v and r, and the steered front wheels couple Fx and Fy (a front Fy enters the
  vehicle-x balance through -Fy sin(delta)); one filter carries that coupling in its covariance instead of passing
  a one-step-old estimate between two filters. With ~15 states the cost is the numpy call overhead, not the flops,
  so one filter is also cheaper than two.
- the wheel spins make Fx observable per wheel: I_w domega/dt = T - R Fx - M_roll, with T on the bus.

State vector x (15)                      | unit  | meaning
-----------------------------------------|-------|-------------------------------------------------------------
x[0] u, x[1] v                           | m/s   | CG velocity, body x (forward) and y (right)
x[2] r                                   | rad/s | yaw rate (SAE, < 0 in a left turn)
x[3:7] omega_fl..rr                      | rad/s | wheel spin rates
x[7:11] Fx_fl..rr                        | N     | longitudinal tire force, wheel frame, + forward
x[11:15] Fy_fl..rr                       | N     | lateral tire force, wheel frame, paper eq. 3 sign (< 0 for alpha > 0)

Prediction model (dt = 10 ms):
- u, v, r: planar rigid body, total mass m, yaw inertia Izz, aero drag 0.5 rho CdA u|u|;
- omega_i: I_w domega/dt = T_i - R Fx_i - f_r Fz_i R;
- Fy_i relaxes to the combined-slip Dugoff force (paper eq. 3) at the fixed mu = ekf_mu (0.8), with the tire's
  lateral relaxation length: tau = sigma_y / V (a first-order lag in distance, as a real tire);
- Fx_i relaxes to the quasi-static wheel balance (T_i - M_roll - I_w a_x / R) / R. A slip-based Dugoff Fx would
  close a loop through omega with time constant I_w V / (R^2 C_sigma) ~ 6 ms at 20 m/s, stiffer than the 10 ms step
  (an explicit EKF would oscillate), and the wheel balance measures Fx more directly than any slip model.

Process noise Q (per step)      | value                                    | reason
--------------------------------|------------------------------------------|-----------------------------------------
u, v                            | 0.01 m/s                                 | unmodelled: pitch/roll coupling, bank
r                               | 1e-3 rad/s                               | unmodelled aligning moments
omega_i                         | 0.05 rad/s                               | wheel bearing/brake drag, radius change
Fx_i                            | 40 N + 5 % of the torque force           | motor torque error (1 %), rolling resist.
Fy_i                            | |dFy/dmu| 0.3 (+) |C dFy/dC| 0.25 (+)    | the Dugoff prior is only as good as its
                                | 30 N, scaled to a stationary spread      | mu (0.3..1.2 around 0.8) and C_alpha
                                |                                          | (load dependence, tire spread); both
                                |                                          | sensitivities are analytic

Because the force uncertainty is the Dugoff model's sensitivity to mu and C_alpha, an acceleration innovation is
shared between wheels in proportion to how much each wheel's force can actually differ from the model: a wheel in
its linear range barely moves, saturated wheels share in proportion to their load.

Measurement noise R          | sigma        | reason
-----------------------------|--------------|-------------------------------------------------------------------
u, v (GNSS/INS, body frame)  | 0.1 m/s      | 0.07 m/s Gauss-Markov (tau 1 s) + 0.01 white; inflated for the
                             |              | correlation
r (gyro)                     | 2e-3 rad/s   | 1.2e-3 rad/s white at 100 Hz + bias wander
omega_i (encoder)            | 0.12 rad/s   | 2048 counts/rev over 10 ms: quantum 0.31 rad/s, sigma q/sqrt(12)
f_x, f_y (accelerometer)     | 0.04 m/s^2   | 4e-3 white + 3e-3 bias + gravity through a 2-3 mrad attitude error
                             |              | + CG/mass model error

Observability (why per-wheel forces are only partly observable): the rigid-body equations give three balances
(x, y, yaw) for the four Fy. The rear Fy enter all three identically (delta_r = 0), so their left/right split is not
observable from the body motion at all; the front pair is separated only through sin(delta_fl) != sin(delta_fr) and
the track-width lever arm. With Ackermann steering the four wheels' lateral lines of action meet at the turn centre,
which makes the x, y, yaw rows of the two front wheels almost collinear (the front split is then only weakly
observable). The splits come from the Dugoff prior and Q above; the axle sums from the accelerations.
"""

from __future__ import annotations

import math

import numpy as np

from trfcd.params import VehicleParams

N_STATE = 15
U, V, R_ = 0, 1, 2
OMEGA = slice(3, 7)
FX = slice(7, 11)
FY = slice(11, 15)
N_MEAS = 9  # u, v, r, omega x4, f_x, f_y

C_LOAD_EXPONENT = 0.0  # cornering stiffness grows sub-linearly with load (see PlanarEKF.cornering_stiffness)
V_MIN_M_S = 1.0  # slip kinematics use at least this speed (standstill has no slip angle)
KAPPA_MAX = 0.9

# Process noise (1 sigma per step), see the table above.
SIGMA_UV_M_S = 0.01
SIGMA_R_RAD_S = 1e-3
SIGMA_OMEGA_RAD_S = 0.05
SIGMA_FX_N = 40.0
SIGMA_FX_REL = 0.05
SIGMA_MU = 0.3
MU_CORRELATION = 0.8  # mu errors are mostly common to the four wheels (one road)
SIGMA_C_REL = 0.25
SIGMA_FY_FLOOR_N = 30.0
# Measurement noise (1 sigma).
SIGMA_GNSS_M_S = 0.1
SIGMA_GYRO_RAD_S = 2e-3
SIGMA_WHEEL_RAD_S = 0.12
SIGMA_ACCEL_M_S2 = 0.04
# Initial covariance (1 sigma).
P0_SIGMA = np.array([0.2, 0.2, 0.01] + [0.3] * 4 + [200.0] * 4 + [500.0] * 4)


def dugoff_combined(
    tan_alpha: np.ndarray, kappa: np.ndarray, fz: np.ndarray, mu: float, c_alpha: np.ndarray, c_sigma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Combined-slip Dugoff tire (Dugoff et al. 1969; pure-lateral form = paper eq. 3).

    lambda = mu Fz (1 - |kappa|) / (2 sqrt((C_s kappa)^2 + (C_a tan a)^2)), f = (2 - lambda) lambda if lambda < 1
    else 1; Fy = -C_a tan(a) f / (1 - |kappa|). Returns (Fy, f, dFy/dmu, C_a dFy/dC_a) (N), broadcasting over
    any shape. The sensitivities are those of the pure-lateral model (kappa enters only through 1 - |kappa|).
    """
    ak = np.abs(kappa)
    one_m = 1.0 - ak
    cat = c_alpha * tan_alpha
    s = np.sqrt((c_sigma * kappa) ** 2 + cat * cat)
    lam = mu * np.maximum(fz, 0.0) * one_m / (2.0 * np.maximum(s, 1e-9))
    sat = lam < 1.0
    f = np.where(sat, (2.0 - lam) * lam, 1.0)
    lin = -cat / one_m  # the linear (unsaturated) force
    fy = lin * f
    dmu = np.where(sat, lin * (2.0 - 2.0 * lam) * lam / mu, 0.0)
    dc = np.where(sat, lin * lam * lam, lin)
    return fy, f, dmu, dc


class PlanarEKF:
    """15-state EKF over u, v, r, the wheel spins and the per-wheel Fx, Fy (see the module docstring).

    Textbook names: x, P, F, Q, H, R, K. Inputs per step: road-wheel angles, wheel torques, wheel loads and
    attitude from the vertical stage, and the measured specific force.
    """

    def __init__(self, vehicle: VehicleParams) -> None:
        body, wheel, est = vehicle.body, vehicle.wheel, vehicle.estimator
        self.m = body.mass_kg
        self.izz = body.izz_kg_m2
        self.g = body.gravity_m_s2
        self.cda = 0.5 * body.air_density_kg_m3 * body.drag_area_m2
        a, b, c = body.a_m, body.b_m, body.half_track_m
        self.xw = np.array([a, a, -b, -b])  # wheel positions from the CG, body axes
        self.yw = np.array([-c, c, -c, c])
        self.rw = wheel.radius_m
        self.iw = wheel.inertia_kg_m2
        self.f_roll = wheel.rolling_resistance
        self.c_alpha = np.array([est.cornering_stiffness_front_n_rad] * 2 + [est.cornering_stiffness_rear_n_rad] * 2)
        self.fz_nominal = vehicle.tire.nominal_load_n
        self.c_load_exp = C_LOAD_EXPONENT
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
        self.R = np.diag(
            [SIGMA_GNSS_M_S**2] * 2 + [SIGMA_GYRO_RAD_S**2] + [SIGMA_WHEEL_RAD_S**2] * 4 + [SIGMA_ACCEL_M_S2**2] * 2
        )
        self.z = np.zeros(N_MEAS)
        self.hx = np.zeros(N_MEAS)
        # perturbation batch for the numerical Jacobian of the Dugoff prior w.r.t. (u, v, r)
        self._eps = np.array([0.0, 1e-3, 1e-3, 1e-5])
        self._diag_omega = np.arange(3, 7)
        self._diag_fx = np.arange(7, 11)
        self._diag_fy = np.arange(11, 15)
        self._qdiag = np.empty(N_STATE)
        self._qdiag[U] = self._qdiag[V] = SIGMA_UV_M_S**2
        self._qdiag[R_] = SIGMA_R_RAD_S**2
        self._qdiag[OMEGA] = SIGMA_OMEGA_RAD_S**2
        self.initialised = False

    # ---- tire / kinematics ----------------------------------------------------------------------------------
    def cornering_stiffness(self, fz: np.ndarray) -> np.ndarray:
        """C_alpha (N/rad) at load fz: the data-sheet value at the nominal load, scaled (Fz / Fz0)^zeta."""
        return self.c_alpha * (np.maximum(fz, 0.05 * self.fz_nominal) / self.fz_nominal) ** self.c_load_exp

    def slips(self, u, v, r, omega, cd, sd, tan_d):
        """Slip angle tangents (paper eq. 1) and slip ratios; u, v, r may be (k, 1) columns for a batch."""
        vx = u - self.yw * r
        vy = v + self.xw * r
        vxg = np.maximum(np.abs(vx), V_MIN_M_S)
        ratio = vy / vxg
        # tan(atan(vy/vx) - delta)
        tan_a = (ratio - tan_d) / (1.0 + ratio * tan_d)
        vxw = vx * cd + vy * sd
        kappa = np.clip((self.rw * omega - vxw) / np.maximum(np.abs(vxw), V_MIN_M_S), -KAPPA_MAX, KAPPA_MAX)
        return tan_a, kappa, vxg

    def reset(self) -> None:
        self.x[:] = 0.0
        self.P = np.diag(P0_SIGMA**2)
        self.initialised = False

    def initialise(self, vel, gyro, omega, delta, torque, fz) -> None:
        """Start from the measured velocities/rates, Fx from the wheel balance and Fy from the Dugoff prior."""
        x = self.x
        x[U], x[V], x[R_] = float(vel[0]), float(vel[1]), float(gyro[2])
        x[OMEGA] = omega
        cd, sd = np.cos(delta), np.sin(delta)
        tan_a, kappa, _ = self.slips(x[U], x[V], x[R_], omega, cd, sd, np.tan(delta))
        x[FX] = (torque - self.f_roll * fz * self.rw * np.tanh(omega / 0.5)) / self.rw
        x[FY] = dugoff_combined(tan_a, kappa, fz, self.mu, self.cornering_stiffness(fz), self.c_sigma)[0]
        self.P = np.diag(P0_SIGMA**2)
        self.initialised = True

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
    ) -> None:
        """One predict + correct cycle (SI units; arrays of 4 in wheel order fl fr rl rr)."""
        if not self.initialised:
            self.initialise(vel, gyro, omega, delta, torque, fz)
            return
        x = self.x
        m, izz, rw, iw = self.m, self.izz, self.rw, self.iw
        u, v, r = x[U], x[V], x[R_]
        om = x[OMEGA]
        fxs = x[FX]
        fys = x[FY]
        cd = np.cos(delta)
        sd = np.sin(delta)
        tan_d = sd / cd
        xw, yw = self.xw, self.yw

        # --- tire prior (batch: nominal, +du, +dv, +dr) for the Jacobian w.r.t. u, v, r
        eps = self._eps
        uu = np.array([u, u + eps[1], u, u])[:, None]
        vv = np.array([v, v, v + eps[2], v])[:, None]
        rr = np.array([r, r, r, r + eps[3]])[:, None]
        tan_a, kappa, vxg = self.slips(uu, vv, rr, om, cd, sd, tan_d)
        fy_d, _f, dmu, dc = dugoff_combined(tan_a, kappa, fz, self.mu, self.cornering_stiffness(fz), self.c_sigma)
        fy_dug = fy_d[0]
        dfy_du = (fy_d[1] - fy_dug) / eps[1]
        dfy_dv = (fy_d[2] - fy_dug) / eps[2]
        dfy_dr = (fy_d[3] - fy_dug) / eps[3]
        vref = vxg[0]
        beta_y = 1.0 - np.exp(-dt * vref / self.sigma_y)
        tau_x = iw * vref / (rw * rw * self.c_sigma) + self.sigma_x / vref
        beta_x = 1.0 - np.exp(-dt / tau_x)

        # --- quasi-static wheel balance (the Fx prior)
        m_roll = self.f_roll * fz * rw * np.tanh(om / 0.5)
        ax_meas = float(accel[0]) - self.g * math.sin(theta)
        fx_qs = (torque - m_roll - iw * ax_meas / rw) / rw

        # --- body dynamics
        fxb = fxs * cd - fys * sd
        fyb = fxs * sd + fys * cd
        drag = self.cda * u * abs(u)
        sfx = float(fxb.sum()) - drag
        sfy = float(fyb.sum())
        mz = float(xw @ fyb - yw @ fxb)
        du = v * r + sfx / m
        dv = -u * r + sfy / m
        dr = mz / izz
        dom = (torque - rw * fxs - m_roll) / iw

        # --- Jacobian F (before overwriting x)
        F = self.F
        F[:] = 0.0
        F[U, U] = 1.0 - dt * 2.0 * self.cda * abs(u) / m
        F[U, V] = dt * r
        F[U, R_] = dt * v
        F[U, FX] = dt * cd / m
        F[U, FY] = -dt * sd / m
        F[V, U] = -dt * r
        F[V, V] = 1.0
        F[V, R_] = -dt * u
        F[V, FX] = dt * sd / m
        F[V, FY] = dt * cd / m
        F[R_, R_] = 1.0
        F[R_, FX] = dt * (xw * sd - yw * cd) / izz
        F[R_, FY] = dt * (xw * cd + yw * sd) / izz
        F[self._diag_omega, self._diag_omega] = 1.0
        F[self._diag_omega, self._diag_fx] = -dt * rw / iw
        F[self._diag_fx, self._diag_fx] = 1.0 - beta_x
        F[self._diag_fy, self._diag_fy] = 1.0 - beta_y
        F[FY, U] = beta_y * dfy_du
        F[FY, V] = beta_y * dfy_dv
        F[FY, R_] = beta_y * dfy_dr

        # --- state prediction
        x[U] = u + dt * du
        x[V] = v + dt * dv
        x[R_] = r + dt * dr
        x[OMEGA] = om + dt * dom
        x[FX] = fxs + beta_x * (fx_qs - fxs)
        x[FY] = fys + beta_y * (fy_dug - fys)

        # --- process noise Q (diagonal)
        Q = self.Q
        Q[:] = 0.0
        # Fy: the Dugoff prior's uncertainty, from its sensitivity to mu (correlated between wheels: one road)
        # and to C_alpha (independent per tire), scaled so the stationary spread about the prior is that size.
        w = np.sqrt(1.0 - (1.0 - beta_y) ** 2)
        smu = SIGMA_MU * dmu[0] * w
        sc2 = ((SIGMA_C_REL * dc[0]) ** 2 + SIGMA_FY_FLOOR_N**2) * w * w
        sig_fx2 = (SIGMA_FX_N + SIGMA_FX_REL * np.abs(torque) / rw) ** 2
        qdiag = self._qdiag
        qdiag[FX] = sig_fx2 * (1.0 - (1.0 - beta_x) ** 2)
        qdiag[FY] = sc2 + (1.0 - MU_CORRELATION) * smu * smu
        np.fill_diagonal(Q, qdiag)
        Q[FY, FY] += MU_CORRELATION * np.outer(smu, smu)
        P = F @ self.P @ F.T + Q

        # --- measurement
        u, v, r = x[U], x[V], x[R_]
        fxs = x[FX]
        fys = x[FY]
        fxb = fxs * cd - fys * sd
        fyb = fxs * sd + fys * cd
        drag = self.cda * u * abs(u)
        sfx = (float(fxb.sum()) - drag) / m
        sfy = float(fyb.sum()) / m
        cph, sph, cth, sth = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
        z = self.z
        z[0] = vel[0]
        z[1] = vel[1]
        z[2] = gyro[2]
        z[3:7] = omega
        z[7] = accel[0]
        z[8] = accel[1]
        hx = self.hx
        hx[0] = u
        hx[1] = v
        hx[2] = r
        hx[3:7] = x[OMEGA]
        g = self.g
        # specific force in body axes from the yaw-frame acceleration (gravity through roll and pitch)
        hx[7] = cth * sfx + g * sth
        hx[8] = cph * sfy + sph * sth * sfx - g * sph * cth
        H = self.H
        ddrag = 2.0 * self.cda * abs(u) / m
        H[7, U] = -cth * ddrag
        H[7, FX] = cth * cd / m
        H[7, FY] = -cth * sd / m
        H[8, U] = -sph * sth * ddrag
        H[8, FX] = (cph * sd + sph * sth * cd) / m
        H[8, FY] = (cph * cd - sph * sth * sd) / m
        PHt = P @ H.T
        S = H @ PHt + self.R
        K = np.linalg.solve(S, PHt.T).T
        x += K @ (z - hx)
        P = P - K @ PHt.T
        self.P = 0.5 * (P + P.T)
