"""Checks of the IMU's yaw rate and horizontal specific forces that fail while their frames stay on time (frozen,
reading 0, reading half), against the motion the wheels and the GNSS/INS velocity measure.

The IMU is a required input and the force observer's backbone: the body balances m a_y = sum F_y and I_zz dr/dt =
sum of the moments are what make the per-wheel forces observable, so a wrong a_y or r is a wrong F_y on every wheel.
With a_y reading 0 from 5 s the sine steer read 0.607 instead of 0.055, with r reading 0 case 1 read 0.678 instead of
0.074 (benchmarks/failed_signals.py, its imu cases, before this check). Rigid-body kinematics in body axes tie the
IMU to the velocity: a_x = du/dt - r v and a_y = dv/dt + r u. Three checks, each on signals from other sensors than
the one judged:

- **The yaw rate against the wheels.** Each wheel's R omega / (1 + kappa) is its hub's speed along the wheel,
  (u - y_i r) cos delta_i + (v + x_i r) sin delta_i, kappa the slip its bus torque asks for at a slip stiffness that
  grows with the load. An axle's two wheels give u and r (a 2 x 2 solve; r is their speed difference over the track). An axle
  judges only while its wheels are read, not rejected, and roll gently (|F_x| under GENTLE_FX_SHARE of the load: no
  ABS or TCS slip), and two axles only while their low-passed r agree. The gyro's r fails when it is off theirs by
  YAW_LIMIT_RAD_S, plus what a left-right rolling-radius mismatch of RADIUS_MISMATCH_REL makes of the speed
  difference, plus YAW_REL of r: a tire's effective rolling radius falls with its load, so in a turn the outer wheel
  spins faster than its hub's speed says and the wheels read |r| high (the simulator's wheels roll on a fixed radius).
  This catches a gyro frozen or reading 0 in a turn, not one reading half.
- **a_y - r u against dv/dt** of the GNSS/INS v, within ACCEL_LIMIT_M_S2 plus ACCEL_REL of the acceleration. When
  it fails, a_y or r has: the one whose r (the gyro's, or (a_y - dv/dt) / u) is the farther from the wheels', or
  both when the wheels do not judge. Without the GNSS/INS, dv/dt is taken as 0 within NO_GNSS_LIMIT_M_S2 more.
- **a_x + r v against du/dt**, of the GNSS/INS u and of the wheels' (gently rolling) u: a_x fails only against
  every reference there is, within ACCEL_LIMIT_M_S2 plus ACCEL_REL.

The specific forces are taken less the force observer's offsets b_x, b_y (a road's grade and bank, the
accelerometer's bias), low-passed over BIAS_TAU_S while every residual is under half its limit, so the limits
need only cover how fast a bank changes. The yaw rates are low-passed over YAW_TAU_S, the specific forces and the
velocities alike over ACCEL_TAU_S (the
derivative of a low-passed signal is the low-passed derivative), and judged above MIN_SPEED_M_S once their filters
have run for WARM_TAUS time constants. A GNSS/INS velocity that reads the same to the bit for GNSS_STUCK_S
(trfcd.estimation.planar) is frozen and no reference: a veto, never a verdict, since a noise-free simulation's steady
state reads the same too. A failed check is sound again once its residual has stayed under half its limit for CLEAR_S. The
verdict (`failed`, the Input bits IMU_GYRO and IMU_ACCEL) makes the estimator hold, as for a stale IMU; the force
observer does not step on an IMU the motion contradicts, and starts over from the measurements when it is sound
(trfcd.estimation.forces). docs/evaluation.md, "Shipped at stop 31", has the measurements.

Not caught: an a_y wrong by less than a steep bank's worth (case 1 with a_y frozen, 0.75 m/s^2 off, reads 0.181); a
unit frozen in a straight line until the turn that follows is well under way; a gyro reading a share of r without
the GNSS/INS; the vertical specific force and the roll and pitch rates (the vertical stage's).
"""

from __future__ import annotations

import math

from trfcd.estimation.planar import GNSS_STUCK_S, SignalCheck
from trfcd.estimation.types import Input
from trfcd.params import VehicleParams, static_wheel_loads_n

YAW_TAU_S = 0.2  # the low-pass of the yaw rates compared (s)
# the low-pass of the specific forces and of the velocities whose change they are compared with (s). It is set by the
# GNSS/INS velocity's noise through the derivative against a sine's residual: over the 50 kept scenarios at three
# times the simulator's noise the worst residual reached 0.96 of its limit at 0.5 s, 0.74 at 0.7 s; at 1.0 s the
# low-pass took so much of a 0.5 Hz sine's residual that a_y reading half was caught late and cleared
ACCEL_TAU_S = 0.7
WARM_TAUS = 3.0  # a check judges once its filters have run this many time constants without a break
MIN_SPEED_M_S = 5.0  # below this the wheels' speed difference is a few encoder quanta
GENTLE_FX_SHARE = 0.3  # an axle's wheels give r only while |F_x| < this share of F_z (no ABS or TCS slip)
KAPPA_MAX = 0.1  # the slip correction's clip
YAW_LIMIT_RAD_S = 0.03  # the gyro's bias and the wheels' encoder quanta, with room
# left and right rolling radii differ by tire pressure and wear (0.2 bar is 0.1-0.2 %, 2 mm of tread 0.6 %): this
# share of u over the track is what that makes of r (0.067 rad/s at 20 m/s on a 1.5 m track)
RADIUS_MISMATCH_REL = 0.005
# the effective rolling radius falls with the load: by a third of the tire's deflection on the simulator's wheels
# (200 kN/m), the worst of the 50 kept scenarios reaches 0.75 of the limit, 0.41 without (at 36 m/s and 5 m/s^2 the
# wheels then read r at 2.5 times the gyro's). A third is pessimistic for a radial tire: MF-Tyre's R_e = R_0 -
# rho_Fz0 (D atan(B rho / rho_Fz0) + F rho / rho_Fz0) with MFeval's MF 6.2 example tire (BREFF 6.217, DREFF 0.238,
# FREFF 0.081) falls by 0.12 of the deflection at the nominal load
YAW_REL = 0.5
# a road's bank or grade changing faster than BIAS_TAU_S follows, the roll and pitch the vertical stage misses, and
# the GNSS/INS velocity's noise through the derivative (the low-pass above)
ACCEL_LIMIT_M_S2 = 1.0
ACCEL_REL = 0.15  # of the larger acceleration of the two compared: a scale factor error is not a failure
NO_GNSS_LIMIT_M_S2 = 2.0  # dv/dt unknown without the GNSS/INS: a sine's v changes at up to 1.6 m/s^2
CLEAR_S = 1.0
# the force observer's specific-force offsets b_x, b_y (a road's grade and bank, the accelerometer's bias) are taken
# out, low-passed over this (s) while every residual is under half its limit (a failing accelerometer moves them
# within cycles): a 6 % bank and grade held through the 50 kept scenarios read 0.86 / 0.68 of the limits without
BIAS_TAU_S = 5.0

_GYRO = int(Input.IMU_GYRO)
_ACCEL = int(Input.IMU_ACCEL)
_Row = tuple[float, float, float]


def _axle(left: _Row | None, right: _Row | None, min_det: float) -> tuple[float, float] | None:
    """(u, r) of an axle (m/s, rad/s) from its two wheels' rows (c, x s - y c, R omega / (1 + kappa) - v s), each
    wheel's R omega / (1 + kappa) = u c + r (x s - y c) + v s; None without both, or with a solve worse than
    min_det."""
    if left is None or right is None:
        return None
    (a1, b1, z1), (a2, b2, z2) = left, right
    det = a1 * b2 - a2 * b1
    if abs(det) < min_det:
        return None
    return (z1 * b2 - z2 * b1) / det, (a1 * z2 - a2 * z1) / det


class _Lp:
    """A first-order low-pass of time constant tau_s that starts at its first input, with its derivative (unit/s)
    and a warm-up count. In scalars: nine of these run every cycle, and a scipy.signal.lfilter call on one sample
    costs more than the whole check (as the steering check's, trfcd.estimation.steering)."""

    __slots__ = ("_dt", "_k", "cycles", "dy", "tau_s", "y")

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.y = math.nan
        self.dy = 0.0
        self.cycles = 0
        self._dt = self._k = 0.0

    def step(self, x: float, dt: float) -> float:
        if dt != self._dt:
            self._dt, self._k = dt, 1.0 - math.exp(-dt / self.tau_s)
        k = self._k
        if self.cycles == 0:
            self.y, self.dy = x, 0.0
        else:
            step = k * (x - self.y)
            self.y += step
            self.dy = step / dt
        self.cycles += 1
        return self.y

    def stop(self) -> None:
        self.cycles = 0

    def warm(self, dt: float) -> bool:
        return self.cycles * dt >= WARM_TAUS * self.tau_s


class ImuCheck:
    """The IMU's checks (module docstring): `update` once per cycle; `failed` (Input bits) the verdict."""

    def __init__(self, vehicle: VehicleParams) -> None:
        body = vehicle.body
        self.track_m = 2.0 * body.half_track_m
        self.c_sigma_per_n = vehicle.estimator.longitudinal_stiffness_n / (sum(static_wheel_loads_n(vehicle)) / 2.0)
        self.yaw_check = SignalCheck(CLEAR_S)
        self.lateral_check = SignalCheck(CLEAR_S)
        self.longitudinal_check = SignalCheck(CLEAR_S)
        # b_x, b_y low-passed over BIAS_TAU_S (m/s^2): the road's, kept across a restart of the filters
        self._bias: list[float] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the filters' states (the latches and their counts stay)."""
        self._gyro = _Lp(YAW_TAU_S)  # r, rad/s
        # each axle's (front, rear) r (rad/s) and u (m/s) from its wheels: the encoder's quantum is 0.09 m/s of a
        # wheel's speed in one 10 ms sample, so the axles are compared, and judge, low-passed
        self._axle_r = (_Lp(YAW_TAU_S), _Lp(YAW_TAU_S))
        self._axle_u = (_Lp(ACCEL_TAU_S), _Lp(ACCEL_TAU_S))
        self._ay = _Lp(ACCEL_TAU_S)  # a_y, m/s^2
        self._ru = _Lp(ACCEL_TAU_S)  # r u, m/s^2
        self._lon = _Lp(ACCEL_TAU_S)  # a_x + r v, m/s^2
        self._v = _Lp(ACCEL_TAU_S)  # the GNSS/INS v, m/s
        self._u = _Lp(ACCEL_TAU_S)  # the GNSS/INS u, m/s
        self.blame_lateral = 0  # the Input bits the lateral check blames while failed
        # the last judged residuals and limits, for the log: yaw (rad/s), lateral and longitudinal (m/s^2)
        self.yaw_off = self.yaw_limit = 0.0
        self.lateral_off = self.lateral_limit = 0.0
        self.longitudinal_off = self.longitudinal_limit = 0.0
        self.wheel_r = math.nan  # the wheels' r, low-passed (rad/s; nan: they do not judge)
        self._quiet = True  # every residual under half its limit last cycle (the offsets follow)

    @property
    def failed(self) -> int:
        """The Input bits (IMU_GYRO, IMU_ACCEL) the checks hold failed."""
        bits = _GYRO if self.yaw_check.failed else 0
        if self.lateral_check.failed:
            bits |= self.blame_lateral
        if self.longitudinal_check.failed:
            bits |= _ACCEL
        return bits

    @property
    def episodes(self) -> int:
        """Failures seen since start, of the three checks."""
        return self.yaw_check.episodes + self.lateral_check.episodes + self.longitudinal_check.episodes

    def retract(self, bits: int) -> None:
        """Take back the checks' current failures that blame only `bits` (another check explained them)."""
        if bits & _GYRO:
            self.yaw_check.retract()
        if bits & _ACCEL:
            self.longitudinal_check.retract()
        if self.lateral_check.failed and not self.blame_lateral & ~bits:
            self.lateral_check.retract()

    def update(
        self,
        accel: list[float],
        r_gyro: float,
        phi: float,
        theta: float,
        g: float,
        gnss: tuple[float, float] | None,
        omega: list[float] | None,
        radius_m: list[float],
        x_m: list[float],
        y_m: list[float],
        cosd: list[float],
        sind: list[float],
        fx_n: list[float],
        fz_n: list[float],
        front_ok: bool,
        v_model: float,
        bias: tuple[float, float],
        gnss_same_s: float,
        dt: float,
    ) -> None:
        """One cycle of dt s. accel: the specific force (f_x, f_y) at the CG, body axes, m/s^2; r_gyro rad/s;
        phi, theta: roll and pitch (rad) to take gravity out; gnss: the GNSS/INS (u, v) in use (m/s) or None;
        omega: the four wheel speeds (rad/s) the wheels' checks accept, or None (stale, or a wheel rejected: an
        axle with a rejected wheel is passed as nan); radius_m their rolling radii; x_m, y_m the wheels' positions
        from the CG (m); cosd, sind of the road-wheel angles in use; fx_n each wheel's F_x (N: its bus torque over R, which a failing IMU
        does not move) and fz_n its load;
        front_ok: the front angles are the sensors' (not stand-ins); v_model: v to use without the GNSS/INS; bias:
        the observer's specific-force offsets (b_x, b_y), m/s^2; gnss_same_s: how long the GNSS/INS velocity has
        read the same to the bit (s, PlanarEKF.track_gnss)."""
        if self._bias is None:
            self._bias = list(bias)
        elif self._quiet:
            kb = dt / BIAS_TAU_S
            self._bias[0] += kb * (bias[0] - self._bias[0])
            self._bias[1] += kb * (bias[1] - self._bias[1])
        ax = accel[0] - self._bias[0] - g * math.sin(theta)
        ay = (accel[1] - self._bias[1] + g * math.sin(phi) * math.cos(theta)) / math.cos(phi)
        # the offsets follow while every residual was under half its limit last cycle (one not judged yet: 0 / 0)
        self._quiet = (
            self.yaw_off <= 0.5 * self.yaw_limit
            and self.lateral_off <= 0.5 * self.lateral_limit
            and self.longitudinal_off <= 0.5 * self.longitudinal_limit
            and not self.failed
        )
        if gnss_same_s >= GNSS_STUCK_S:  # a GNSS/INS velocity that does not move is no measure of its change
            gnss = None
        v = gnss[1] if gnss is not None else v_model
        # each wheel's row of its hub's kinematics, while it rolls gently (the fronts' only with their own angles)
        rows: list[_Row | None] = [None] * 4
        if omega is not None:
            for j in range(0 if front_ok else 2, 4):
                fz, fx = fz_n[j], fx_n[j]
                if math.isfinite(omega[j]) and fz > 0.0 and abs(fx) <= GENTLE_FX_SHARE * fz:
                    kappa = min(max(fx / (self.c_sigma_per_n * fz), -KAPPA_MAX), KAPPA_MAX)
                    c, sn = cosd[j], sind[j]
                    rows[j] = (c, x_m[j] * sn - y_m[j] * c, radius_m[j] * omega[j] / (1.0 + kappa) - v * sn)
        min_det = 0.1 * self.track_m
        axles = [_axle(rows[0], rows[1], min_det), _axle(rows[2], rows[3], min_det)]
        got = [a for a in axles if a is not None]
        u_ref = gnss[0] if gnss is not None else (sum(a[0] for a in got) / len(got) if got else math.nan)
        au = abs(u_ref)
        if not au >= MIN_SPEED_M_S:
            for f in (
                self._gyro,
                *self._axle_r,
                *self._axle_u,
                self._ay,
                self._ru,
                self._lon,
                self._v,
                self._u,
            ):
                f.stop()
            self.wheel_r = math.nan
            return
        yaw_margin = YAW_LIMIT_RAD_S + RADIUS_MISMATCH_REL * au / self.track_m
        rs, dus = [], []  # each axle's r and du/dt, once its filters are warm
        for a, fr, fu in zip(axles, self._axle_r, self._axle_u, strict=True):
            if a is None:
                fr.stop()
                fu.stop()
                continue
            fu.step(a[0], dt)
            fr.step(a[1], dt)
            if fr.warm(dt):
                rs.append(fr.y)
            if fu.warm(dt):
                dus.append(fu.dy)
        # the wheels' r and du/dt: the axles' mean, while they agree
        agree = len(rs) < 2 or abs(rs[0] - rs[1]) < yaw_margin + YAW_REL * 0.5 * abs(rs[0] + rs[1])
        r_wheels = sum(rs) / len(rs) if rs and agree else None
        du_wheels = sum(dus) / len(dus) if dus and agree else None
        r_lp = self._gyro.step(r_gyro, dt)
        self.wheel_r = math.nan
        if r_wheels is not None and self._gyro.warm(dt):
            self.wheel_r = rw = r_wheels
            self.yaw_off = abs(r_lp - rw)
            self.yaw_limit = yaw_margin + YAW_REL * abs(rw)
            self.yaw_check.update(self.yaw_off, self.yaw_limit, dt)
        # lateral: a_y - r u against dv/dt
        ay_lp = self._ay.step(ay, dt)
        ru = self._ru.step(r_gyro * u_ref, dt)
        lat = ay_lp - ru  # a_y - r u, low-passed (the filter is linear)
        if gnss is not None:
            self._v.step(gnss[1], dt)
            vdot, extra, warm = self._v.dy, 0.0, self._v.warm(dt)
        else:
            self._v.stop()
            vdot, extra, warm = 0.0, NO_GNSS_LIMIT_M_S2, True
        if warm and self._ay.warm(dt):
            self.lateral_off = abs(lat - vdot)
            self.lateral_limit = ACCEL_LIMIT_M_S2 + extra + ACCEL_REL * max(abs(ay_lp), abs(ru + vdot))
            was = self.lateral_check.failed
            self.lateral_check.update(self.lateral_off, self.lateral_limit, dt)
            if self.lateral_check.failed and (not was or self.blame_lateral == 0):
                self.blame_lateral = self._blame(r_lp, (ay_lp - vdot) / u_ref)
        # longitudinal: a_x + r v against du/dt (the GNSS/INS's, or the wheels')
        lon = self._lon.step(ax + r_gyro * v, dt)
        refs = []  # du/dt of the GNSS/INS and of the wheels, those there are: a_x fails only against all
        if gnss is not None:
            self._u.step(gnss[0], dt)
            if self._u.warm(dt):
                refs.append(self._u.dy)
        else:
            self._u.stop()
        if du_wheels is not None:
            refs.append(du_wheels)
        if refs and self._lon.warm(dt):
            udot = min(refs, key=lambda d: abs(lon - d))
            self.longitudinal_off = abs(lon - udot)
            self.longitudinal_limit = ACCEL_LIMIT_M_S2 + ACCEL_REL * max(abs(lon), abs(udot))
            self.longitudinal_check.update(self.longitudinal_off, self.longitudinal_limit, dt)

    def _blame(self, r_gyro: float, r_accel: float) -> int:
        """Which of the gyro and the accelerometer the lateral check's failure is: the one whose r is the farther
        from the wheels', or both without the wheels' r."""
        rw = self.wheel_r
        if not math.isfinite(rw):
            return _GYRO | _ACCEL
        return _GYRO if abs(r_gyro - rw) > abs(r_accel - rw) else _ACCEL
