"""Full-vehicle dynamics, compiled with numba: the right-hand side, Magic Formula tires and an RK4 integrator.

Model (33 states, the paper's 32-state class plus the cruise controller's integrator):
- sprung body: horizontal motion in the yaw frame (X, Y, psi, U, V, psi_dot), heave (Zs, W), roll (phi, phi_dot)
  and pitch (theta, theta_dot). Horizontal translation and yaw carry the total mass (the unsprung masses move with
  the body horizontally); heave, roll and pitch are the sprung mass on four spring/damper corners and two
  anti-roll bars. Tire forces act at the contact patch, h below the CG, so load transfer comes out of the roll and
  pitch dynamics (suspension forces) and the unsprung masses, never imposed.
- four unsprung masses: vertical motion zu (world z down, from static) between suspension and tire spring.
- four wheel spins omega, driven by the motor torque (rear), the tire Fx and rolling resistance.
- four lateral and four longitudinal first-order slip relaxation states (tan alpha', kappa'), relaxation length
  sigma: sigma d(tan a')/dt = V_yw - |V_xw| tan a', sigma dk'/dt = (R omega - V_xw) - |V_xw| k' (no division by
  speed, so it is well-behaved at low speed).
- the PID cruise controller's integral of the speed error.

Axes are SAE (x forward, y right, z down). Tire forces follow the paper's signs: alpha = atan(V_yw / V_xw) (the
paper's eq. 1 written in wheel axes), Fy < 0 for alpha > 0.

Hand-written and compiled because the per-step work is a few hundred flops on 4-element arrays, where numpy's
per-call overhead would be ~100x the arithmetic (see benchmarks/sim_speed.py). This module imports numba; only
sim_bridge imports it, never the daemon.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# ---- state layout -------------------------------------------------------------------------------------------
SX, SY, SPSI, SU, SV, SR, SZ, SW, SPHI, SPHID, STH, STHD = range(12)
SOMEGA = 12  # 12..15
SZU = 16  # 16..19 unsprung vertical displacement (m, down +, from static)
SZUD = 20  # 20..23
STANA = 24  # 24..27 relaxed tan(alpha)
SKAP = 28  # 28..31 relaxed kappa
SINT = 32  # PID integral of the speed error (m)
N_STATE = 33

# ---- parameter vector layout -------------------------------------------------------------------------------
P_NAMES = (
    "m",
    "ms",
    "izz",
    "ixx",
    "iyy",
    "a",
    "b",
    "c",
    "h",
    "cda_rho",  # 0.5 rho Cd A
    "g",
    "rw",
    "iw",
    "mu_f",
    "mu_r",
    "f_roll",
    "ks_f",
    "ks_r",
    "cs_f",
    "cs_r",
    "karb_f",
    "karb_r",
    "kt",
    "ct",
    "fz0n",
    "sig_y",
    "sig_x",
    "cy",
    "ey",
    "c1",
    "c2",
    "cx",
    "ex",
    "kx_per_load",
    "rby",
    "rcy",
    "rbx",
    "rcx",
    "drive_mode",  # 0 rear, 1 front, 2 all
    "t_max",
    "kp",
    "ki",
    "kd",
    "xs",  # sprung-mass CG x offset from the total CG (m)
    "fs0_f",  # static suspension force per front corner (N)
    "fs0_r",
    "fz0_f",  # static tire load per front corner (N)
    "fz0_r",
    "brake_front_share",
    "t_brake_max",
    "kappa_sc1",
    "kappa_sc2",
    "ky_mu_exp",  # K_y scales as mu^p (tire.lateral.stiffness_mu_exponent)
    "ty_model",  # the pure lateral force curve (tire.lateral.model): 0 Magic Formula, 1 brush, 2 Dugoff
)
PI = {name: i for i, name in enumerate(P_NAMES)}
N_PARAM = len(P_NAMES)

# ---- derived output layout (one row per 100 Hz sample) ------------------------------------------------------
D_NAMES = (
    "u",  # body-frame velocity of the CG (m/s)
    "v",
    "w",
    "p",  # body rates (rad/s)
    "q",
    "r",
    "ax",  # specific force at the CG, body axes (m/s^2), az = -g at rest
    "ay",
    "az",
    "phi",
    "theta",
    "psi",
    "x",
    "y",
    "U",  # yaw-frame (horizontal) velocity
    "V",
    "yaw_rate",  # psi_dot
    "ax_yaw",  # horizontal acceleration of the CG in the yaw frame (m/s^2)
    "ay_yaw",
)
D4_NAMES = ("omega", "delta", "hz", "torque", "fx", "fy", "fz", "alpha", "alpha_relaxed", "kappa", "mu")
DI = {name: i for i, name in enumerate(D_NAMES)}
D4_BASE = len(D_NAMES)
DI4 = {name: D4_BASE + 4 * i for i, name in enumerate(D4_NAMES)}
N_DERIVED = D4_BASE + 4 * len(D4_NAMES)

V_LOW = 0.3  # m/s, low-speed guard of the slip relaxation

SIGN_Y = np.array([-1.0, 1.0, -1.0, 1.0])  # left wheels at y = -c


@njit(cache=True, fastmath=False)
def magic_formula(alpha, kappa, fz, mu, P):  # pragma: no cover - compiled
    """Combined-slip Magic Formula (Pacejka 2006 ch. 4), returns (Fx, Fy) in the wheel frame, N.

    Pure slip: F = D sin(C atan(B s - E (B s - atan(B s)))), D = mu Fz (friction scales only the peak),
    B = K / (C D) so the slip stiffness K is independent of mu (unless P[52] = p != 0: K_y times mu^p). With
    P[53] = 1 the pure lateral force is the brush model's instead, with P[53] = 2 Dugoff's (same K_y and mu Fz;
    C_y and E_y unused).
    K_y(Fz) = c1 Fz0 sin(2 atan(Fz / (c2 Fz0))), K_x = k Fz. Combined slip, cosine weighting (sec. 4.3.2, no shifts): Fx = Fx0 cos(rCx atan(rBx alpha)),
    Fy = Fy0 cos(rCy atan(rBy kappa)). Lateral sign per the paper's eq. 3: Fy < 0 for alpha > 0.
    """
    if fz <= 0.0:
        return 0.0, 0.0
    D = mu * fz
    # lateral
    ky = P[29] * P[24] * math.sin(2.0 * math.atan(fz / (P[30] * P[24])))
    if P[52] != 0.0:
        ky *= mu ** P[52]
    cy = P[27]
    by = ky / (cy * D)
    ey = P[28]
    if P[53] == 1.0:
        # brush (Fiala, parabolic pressure, one friction coefficient): the same K and peak mu Fz, reached at
        # tan(alpha_sl) = 3 mu Fz / K and held beyond, with no fall-off after the peak
        z = ky * abs(math.tan(alpha)) / (3.0 * D)
        zc = min(z, 1.0)
        fy0 = -math.copysign(D * (1.0 - (1.0 - zc) ** 3), alpha)
    elif P[53] == 2.0:
        # Dugoff (eq. 3): linear up to mu Fz / 2, then bending towards mu Fz, which it reaches only as alpha -> 90 deg
        lin = ky * abs(math.tan(alpha))
        lam = D / (2.0 * lin) if lin > 0.0 else 2.0
        fy0 = -math.copysign(lin * (2.0 - lam) * lam if lam < 1.0 else lin, alpha)
    else:
        bya = by * alpha
        fy0 = -D * math.sin(cy * math.atan(bya - ey * (bya - math.atan(bya))))
    # longitudinal
    kx = P[33] * fz
    cx = P[31]
    bx = kx / (cx * D)
    ex = P[32]
    bxk = bx * kappa
    fx0 = D * math.sin(cx * math.atan(bxk - ex * (bxk - math.atan(bxk))))
    gyk = math.cos(P[35] * math.atan(P[34] * kappa))
    gxa = math.cos(P[37] * math.atan(P[36] * alpha))
    return fx0 * gxa, fy0 * gyk


@njit(cache=True)
def rhs(x, P, delta, mu, u_set, dx, aux, wk):  # pragma: no cover - compiled
    """State derivative dx of state x (see the layout above) for road-wheel angles delta (4,) and friction mu (4,).

    aux (at least 4 * 8 + 4 values) receives the per-wheel quantities of this evaluation: fx, fy (wheel frame),
    fz, alpha (kinematic, eq. 1), alpha relaxed, kappa relaxed, suspension compression, wheel torque; then
    U_dot - r V, V_dot + r U (yaw-frame CG acceleration), W_dot, total drive torque. wk: scratch space (16,).
    """
    m = P[0]
    ms = P[1]
    a = P[5]
    b = P[6]
    c = P[7]
    h = P[8]
    g = P[10]
    rw = P[11]
    U = x[SU]
    V = x[SV]
    r = x[SR]
    W = x[SW]
    phi = x[SPHI]
    phid = x[SPHID]
    th = x[STH]
    thd = x[STHD]
    zs = x[SZ]

    sum_fx = 0.0
    sum_fy = 0.0
    mz = 0.0
    mx_susp = 0.0
    my_susp = 0.0
    sum_susp = 0.0

    # suspension compressions (body corner moves down relative to the wheel -> compression +)
    s = wk[0:4]
    sd = wk[4:8]
    for i in range(4):
        xi = a if i < 2 else -b
        yi = -c if (i % 2) == 0 else c
        s[i] = zs - xi * th + yi * phi - x[SZU + i]
        sd[i] = W - xi * thd + yi * phid - x[SZUD + i]
    arb_f = P[20] * (s[0] - s[1])
    arb_r = P[21] * (s[2] - s[3])

    fx_w = wk[8:12]
    m_roll = wk[12:16]

    for i in range(4):
        front = i < 2
        xi = a if front else -b
        yi = -c if (i % 2) == 0 else c
        # suspension force on the body (upward, N)
        if front:
            fsusp = P[44] + P[16] * s[i] + P[18] * sd[i] + (arb_f if i == 0 else -arb_f)
            mu_mass = P[13]
            fz_static = P[46]
        else:
            fsusp = P[45] + P[17] * s[i] + P[19] * sd[i] + (arb_r if i == 2 else -arb_r)
            mu_mass = P[14]
            fz_static = P[47]
        fz = fz_static + P[22] * x[SZU + i] + P[23] * x[SZUD + i]
        if fz < 0.0:
            fz = 0.0
        # corner velocity in the yaw frame, then in the wheel frame
        vx = U - yi * r
        vy = V + xi * r
        cd = math.cos(delta[i])
        sdl = math.sin(delta[i])
        vxw = vx * cd + vy * sdl
        vyw = -vx * sdl + vy * cd
        # Low-speed guard: the relaxation's damping term uses at least V_LOW, so the slip states stay bounded
        # (a damped tire deflection) when rolling slowly; above V_LOW it is the exact first-order lag.
        avx = max(abs(vxw), V_LOW)
        tana = x[STANA + i]
        kap = x[SKAP + i]
        alpha_r = math.atan(tana)
        fxw, fyw = magic_formula(alpha_r, kap, fz, mu[i], P)
        # relaxation (first order in distance travelled)
        dx[STANA + i] = (vyw - avx * tana) / P[25]
        dx[SKAP + i] = ((rw * x[SOMEGA + i] - vxw) - avx * kap) / P[26]
        fx_w[i] = fxw
        m_roll[i] = P[15] * fz * rw * math.tanh(x[SOMEGA + i] / 0.5)  # rolling resistance moment
        # forces to the yaw frame
        fx_y = fxw * cd - fyw * sdl
        fy_y = fxw * sdl + fyw * cd
        sum_fx += fx_y
        sum_fy += fy_y
        mz += xi * fy_y - yi * fx_y
        # body vertical: force on body is -fsusp (z down); moments about the CG
        sum_susp += fsusp
        mx_susp += -yi * fsusp
        my_susp += xi * fsusp
        # unsprung mass vertical
        dx[SZU + i] = x[SZUD + i]
        dx[SZUD + i] = (mu_mass * g + fsusp - fz) / mu_mass
        if aux.shape[0] > 0:
            aux[i] = fxw
            aux[4 + i] = fyw
            aux[8 + i] = fz
            if vxw != 0.0 or vyw != 0.0:
                aux[12 + i] = math.atan2(vyw, max(avx, 1e-6))
            else:
                aux[12 + i] = 0.0
            aux[16 + i] = alpha_r
            aux[20 + i] = kap
            aux[24 + i] = s[i]

    drag = P[9] * U * abs(U)
    ax_y = (sum_fx - drag) / m
    ay_y = sum_fy / m

    # PID cruise controller on the speed, derivative on the measurement; output: total drive torque (N m),
    # split equally over the driven wheels (independent motors).
    err = u_set - U
    t_tot = P[40] * err + P[41] * x[SINT] - P[42] * (ax_y + r * V)
    # Drive (+) goes to the driven wheels' motors; braking (-) to all four friction brakes (front share
    # P[48]), which only oppose the wheel's rotation. An ABS/TCS fades each wheel's torque out between
    # |kappa| = P[50] and P[51] when the torque pushes the slip further that way.
    n_driven = 2.0 if P[38] != 2.0 else 4.0
    t_lim = P[39] * n_driven if t_tot >= 0.0 else 2.0 * P[49] / max(P[48], 1.0 - P[48], 0.5)
    saturated = False
    if t_tot > t_lim:
        t_tot = t_lim
        saturated = True
    elif t_tot < -t_lim:
        t_tot = -t_lim
        saturated = True
    for i in range(4):
        front = i < 2
        om = x[SOMEGA + i]
        if t_tot >= 0.0:
            driven = P[38] == 2.0 or (P[38] == 0.0 and not front) or (P[38] == 1.0 and front)
            tq = t_tot / n_driven if driven else 0.0
        else:
            share = P[48] if front else 1.0 - P[48]
            tq = 0.5 * share * t_tot * math.tanh(om / 0.5)
        kap = x[SKAP + i]
        if tq * kap > 0.0:
            ak = abs(kap)
            if ak > P[50]:
                tq *= max(0.0, (P[51] - ak) / (P[51] - P[50]))
                saturated = True  # slip-limited: hold the integrator too
        dx[SOMEGA + i] = (tq - rw * fx_w[i] - m_roll[i]) / P[12]
        if aux.shape[0] > 0:
            aux[28 + i] = tq
    dx[SX] = U * math.cos(x[SPSI]) - V * math.sin(x[SPSI])
    dx[SY] = U * math.sin(x[SPSI]) + V * math.cos(x[SPSI])
    dx[SPSI] = r
    dx[SU] = ax_y + r * V
    dx[SV] = ay_y - r * U
    dx[SR] = mz / P[2]
    dx[SZ] = W
    wdot = (ms * g - sum_susp) / ms
    dx[SW] = wdot
    dx[SPHI] = phid
    # Roll and pitch about axes at ground level: the tire forces' moment h * F, and the sprung weight's moment
    # once the rolled/pitched CG has moved sideways/back over the wheels (the "roll-over" effect, ms g h sin).
    dx[SPHID] = (mx_susp - h * sum_fy + ms * g * h * math.sin(phi)) / P[3]
    dx[STH] = thd
    dx[STHD] = (my_susp + h * sum_fx - P[43] * ms * g + ms * g * h * math.sin(th)) / P[4]
    if saturated and err * t_tot > 0.0:
        dx[SINT] = 0.0  # anti-windup
    else:
        dx[SINT] = err
    if aux.shape[0] > 32:
        aux[32] = ax_y
        aux[33] = ay_y
        aux[34] = wdot
        aux[35] = t_tot


@njit(cache=True)
def _derived(x, P, delta, mu, u_set, out, dx, aux, wk):  # pragma: no cover - compiled
    """Fill one row of derived outputs (see D_NAMES / D4_NAMES) for state x."""
    rhs(x, P, delta, mu, u_set, dx, aux, wk)
    phi = x[SPHI]
    th = x[STH]
    psi_d = x[SR]
    cph = math.cos(phi)
    sph = math.sin(phi)
    cth = math.cos(th)
    sth = math.sin(th)
    # yaw-frame vectors -> body frame: v_b = Rx(phi)^T Ry(theta)^T v_yaw
    U = x[SU]
    V = x[SV]
    W = x[SW]
    wx = cth * U - sth * W
    wz = sth * U + cth * W
    out[0] = wx
    out[1] = cph * V + sph * wz
    out[2] = -sph * V + cph * wz
    out[3] = x[SPHID] - psi_d * sth
    out[4] = x[STHD] * cph + psi_d * sph * cth
    out[5] = -x[STHD] * sph + psi_d * cph * cth
    fxv = aux[32]
    fyv = aux[33]
    fzv = aux[34] - P[10]
    wx = cth * fxv - sth * fzv
    wz = sth * fxv + cth * fzv
    out[6] = wx
    out[7] = cph * fyv + sph * wz
    out[8] = -sph * fyv + cph * wz
    out[9] = phi
    out[10] = th
    out[11] = x[SPSI]
    out[12] = x[SX]
    out[13] = x[SY]
    out[14] = U
    out[15] = V
    out[16] = psi_d
    out[17] = aux[32]
    out[18] = aux[33]
    b4 = 19
    for i in range(4):
        out[b4 + i] = x[SOMEGA + i]
        out[b4 + 4 + i] = delta[i]
        out[b4 + 8 + i] = aux[24 + i]
        out[b4 + 12 + i] = aux[28 + i]
        out[b4 + 16 + i] = aux[i]
        out[b4 + 20 + i] = aux[4 + i]
        out[b4 + 24 + i] = aux[8 + i]
        out[b4 + 28 + i] = aux[12 + i]
        out[b4 + 32 + i] = aux[16 + i]
        out[b4 + 36 + i] = aux[20 + i]
        out[b4 + 40 + i] = mu[i]


@njit(cache=True)
def integrate(x0, P, delta_half, mu_half, u_half, dt, substeps, n_skip, n_out):  # pragma: no cover - compiled
    """Fixed-step RK4 from x0; inputs (steer, mu, set speed) on the half-step grid (row 2k = step k's start, 2k+1
    its midpoint).

    Runs n_skip + n_out output intervals of `substeps` steps each; returns (n_out, N_DERIVED) derived rows taken
    at the start of each of the last n_out intervals (the first n_skip are the hidden settling pre-roll) and the
    final state.
    """
    n = x0.shape[0]
    x = x0.copy()
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    xt = np.empty(n)
    dx = np.empty(n)
    aux = np.zeros(36)
    noaux = np.zeros(0)
    wk = np.zeros(16)
    out = np.empty((n_out, N_DERIVED))
    step = 0
    for j in range(n_skip + n_out):
        if j >= n_skip:
            _derived(x, P, delta_half[2 * step], mu_half[2 * step], u_half[2 * step], out[j - n_skip], dx, aux, wk)
        for _ in range(substeps):
            d0 = delta_half[2 * step]
            d1 = delta_half[2 * step + 1]
            d2 = delta_half[2 * step + 2]
            m0 = mu_half[2 * step]
            m1 = mu_half[2 * step + 1]
            u0 = u_half[2 * step]
            u1 = u_half[2 * step + 1]
            u2 = u_half[2 * step + 2]
            rhs(x, P, d0, m0, u0, k1, noaux, wk)
            for i in range(n):
                xt[i] = x[i] + 0.5 * dt * k1[i]
            rhs(xt, P, d1, m1, u1, k2, noaux, wk)
            for i in range(n):
                xt[i] = x[i] + 0.5 * dt * k2[i]
            rhs(xt, P, d1, m1, u1, k3, noaux, wk)
            for i in range(n):
                xt[i] = x[i] + dt * k3[i]
            rhs(xt, P, d2, m1, u2, k4, noaux, wk)
            for i in range(n):
                x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            step += 1
    return out, x
