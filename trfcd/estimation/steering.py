"""Checks of the front road-wheel angles that fail while their frames stay on time (frozen, reading 0, one sensor
of the two wrong), and the angles that stand in for a rejected one.

The steering angles are a required input: eq. 1's slip angle is atan(vy / vx) - delta, so a wrong angle is a wrong
slip angle one for one, and the Dugoff prior of the force observer takes it too. With both front angles reading 0
from 5 s, the sine steer read 0.343 instead of 0.055, case 1 0.211 instead of 0.074; with fl's alone reading 0, case 1
read 0.387 (benchmarks/failed_signals.py, its steer cases, before this check).

Two checks, on the physics a sensor cannot fake:

- **Slip against force** (needs the GNSS/INS velocity, in use, and u >= MIN_SPEED_M_S). The front axle's lateral
  force follows from the IMU alone: with the body's lateral specific force a_y (gravity removed) and yaw acceleration,
  m a_y = Y_f + Y_r and I_zz dr/dt = a Y_f - b Y_r - sum y_i F_x,i, so Y_f = (I_zz dr/dt + b m a_y + sum y_i F_x,i) / L.
  A tire's force never exceeds its linear one, |F_y| <= C_alpha |tan alpha| (every model of tires.py is concave in
  the slip), and has its slip's sign (F_y = -C tan alpha near 0, paper eq. 3). So each front wheel's slip angle,
  from its angle and the GNSS/INS velocity through eq. 1, must reach g = -F_y,f / (STIFFNESS_MARGIN C_alpha,f) on the
  side of g. A violation sgn(g) (g - alpha) over SLIP_LIMIT_RAD plus GNSS_V_SIGMAS of the GNSS/INS v's slip error
  (GNSS_V_SIGMA_M_S / u: 2.4 degrees in all at 10 m/s, 1.7 at 20) fails that wheel. STIFFNESS_MARGIN covers a data
  sheet's C_alpha that is too low (load, wear, another tire: the stiff probe tire's is 17 % over the data sheet's,
  and the estimator runs it with the data sheet's). The slip is lagged by the tire's relaxation length, as the force
  lags it, and the slip and the force are low-passed alike (TAU_S). A force that asks for no slip (|g| <
  EVIDENCE_RAD) says nothing either way.
- **The pair** (always): the left and right angles differ by their Ackermann geometry ([steering] ackermann), and by
  little else (compliance, zero offsets: alignment.py reads those). A difference from it beyond PAIR_LIMIT_RAD +
  PAIR_REL of full Ackermann's difference fails the pair (a data sheet's Ackermann share is seldom measured).

A failed check is sound again once its residual stays under half its limit for CLEAR_S, and a slip check counts that
time only while the force asks for a slip: a sensor seen failing is not believed again until it has been seen right.

The verdict: one wheel failing the slip check while the pair disagrees is that wheel; its partner's angle, through
the geometry, stands in for it and the estimate goes on. Both failing, or the pair disagreeing with nothing to tell
which (no GNSS/INS, or no force, PAIR_GRACE_S), or one failing while the pair agrees, rejects both: the estimator
then holds (STALE_INPUT) and the force observer takes the angles the motion gives, the kinematic ones plus the axle
slip the front force asks for on a road of the last published mu (`axle_slip`). A jump no rack makes is held for a
cycle (`screen`). docs/evaluation.md, "Shipped at stop 30", has the measurements.
Not caught: an angle that is too large (a front axle can slide at any slip on a slippery road), and without the
GNSS/INS velocity an angle frozen or 0 in both sensors alike (the rear axle's slip, unmeasured, can take up any
difference).
"""

from __future__ import annotations

import math

from trfcd.estimation.planar import SignalCheck
from trfcd.params import VehicleParams

TAU_S = 0.1  # the low-pass of the slip and the force (and of the pair's difference)
MIN_SPEED_M_S = 8.0  # below this the GNSS/INS v's noise is a large slip angle (0.05 m/s is 0.4 deg at 8 m/s)
STIFFNESS_MARGIN = 1.5
EVIDENCE_RAD = math.radians(0.5)  # the least slip g the force must ask for before the slip check judges
# the GNSS/INS heading error (0.2 deg), v's noise, the angle sensors' zero offsets (0.25 deg costs 0.005 in mu,
# alignment.py) and the tire's lag beyond its relaxation, with room: on the 50 kept scenarios the violation stays
# under 0.44 deg (docs/evaluation.md, "Shipped at stop 30")
SLIP_LIMIT_RAD = math.radians(1.0)
# plus GNSS_V_SIGMAS of the slip error a GNSS/INS v error makes, sigma_v / u: its error is correlated over seconds (the
# simulator's: 0.05 m/s, Gauss-Markov), so the low-pass does not average it away. 0.1 m/s is an automotive unit's; at
# 2.7 times the simulator's noise a lane change at 10 m/s read 1.39 deg (benchmarks/chain_test_split.py
# --noise-scale-max 3: one episode of 40 with the 1 degree alone, none with this)
GNSS_V_SIGMA_M_S = 0.1
GNSS_V_SIGMAS = 2.5
PAIR_LIMIT_RAD = math.radians(1.0)
# plus PAIR_REL of full Ackermann's difference: a data sheet's [steering] ackermann is seldom measured (real linkages
# run 30-100 %), and a parallel-steer car read as a full-Ackermann one differs by all of it (7.7 deg at 30 deg of
# steer on benchmarks/scenarios/speed_slow_tight_turn.toml; docs/evaluation.md, "Shipped at stop 30")
PAIR_REL = 1.0
# a pair that disagrees while the slip checks judge is given this long for them to find the wheel (a wheel reading 0
# in a turn fails its slip check within a few cycles) before both are rejected
PAIR_GRACE_S = 0.3
CLEAR_S = 1.0
# A road-wheel angle cannot move 3 degrees in a 10 ms cycle (300 deg/s; a fast electric rack turns the road wheels at
# 40-70 deg/s, and the J-turns kept move them 1.6 deg per cycle at most): such a jump is held for a cycle, and taken
# only if the next reading confirms it (a spike returns, a step stays).
JUMP_RAD = math.radians(3.0)
MAX_SLIP_RAD = math.radians(12.0)  # the largest axle slip the stand-in angles assume (past any tire's peak)
WARM_TAUS = 3.0  # the slip check judges once its filters have run this many TAU_S


def ackermann_pair(mean_rad: float, wheelbase_m: float, half_track_m: float, ackermann: float) -> tuple[float, float]:
    """Left and right road-wheel angles (rad) of a mean angle, the turn centre on the rear axle's line: the inner
    wheel atan(L / (R - c)), the outer atan(L / (R + c)), R = L / tan|mean|; `ackermann` blends parallel (0) to full
    (1). Negative angles steer left (the left wheel is then the inner one)."""
    mag = abs(mean_rad)
    if mag < 1e-9:
        return mean_rad, mean_rad
    radius = wheelbase_m / math.tan(mag)
    inner = mag + ackermann * (math.atan(wheelbase_m / max(radius - half_track_m, 1e-6)) - mag)
    outer = mag + ackermann * (math.atan(wheelbase_m / (radius + half_track_m)) - mag)
    return (-inner, -outer) if mean_rad < 0.0 else (outer, inner)


def axle_slip(fy_n: float, fz_n: float, mu: float, c_n_rad: float) -> float:
    """The slip angle (rad) at which an axle of cornering stiffness c_n_rad (N/rad) and load fz_n (N) makes the
    lateral force fy_n (N, paper sign: < 0 for a slip > 0) on a road of friction mu: pure-lateral Dugoff (paper eq.
    3) inverted. Linear, tan a = |F| / C, up to mu Fz / 2; beyond, F = mu Fz (1 - mu Fz / (4 C tan a)), so
    tan a = (mu Fz)^2 / (4 C (mu Fz - |F|)); a force at or over mu Fz (mu estimated low) takes MAX_SLIP_RAD."""
    f, cap = abs(fy_n), max(mu, 0.05) * max(fz_n, 0.0)
    if f <= 0.5 * cap:
        t = f / c_n_rad
    elif f < cap:
        t = min(cap * cap / (4.0 * c_n_rad * (cap - f)), math.tan(MAX_SLIP_RAD))
    else:
        t = math.tan(MAX_SLIP_RAD)
    return -math.copysign(math.atan(t), fy_n)


class SteeringCheck:
    """The front road-wheel angles' checks (module docstring): `update` once per cycle with the raw angles and the
    body's motion; `rejected` (fl, fr) and `held` give the verdict, `angles` the angles to use."""

    def __init__(self, vehicle: VehicleParams) -> None:
        body = vehicle.body
        self.c = body.half_track_m
        self.L = body.wheelbase_m
        self.ackermann = vehicle.steering.ackermann
        self.c_axle = 2.0 * vehicle.estimator.cornering_stiffness_front_n_rad  # N/rad, the front pair
        self.c_rear_axle = 2.0 * vehicle.estimator.cornering_stiffness_rear_n_rad
        self.sigma_y = vehicle.tire.relaxation_length_lat_m
        self.jumps = 0  # cycles a jump was held (screen): spikes, and the first cycle of a step; since start
        self._accepted: list[float] | None = None  # the last angles screen let through
        self._candidate: list[float | None] = [None] * 4
        self.pair_check = SignalCheck(CLEAR_S)
        self.slip_checks = (SignalCheck(CLEAR_S), SignalCheck(CLEAR_S))
        self.reset()

    def reset(self) -> None:
        """Forget the filters' states (the latches and their counts stay)."""
        self._alpha_relaxed = [0.0, 0.0]
        self._alpha_lp = [0.0, 0.0]
        self._r_lp = math.nan  # the yaw rate, low-passed (rad/s)
        self._s_lp = 0.0  # b m a_y + sum y_i F_x,i - L sum_front F_x sin(delta), low-passed (N m)
        self._ay_lp = 0.0  # m/s^2
        self._pair_lp = 0.0
        self._slip_cycles = 0  # cycles the slip filters have run without a break
        self._unresolved_s = 0.0  # how long the pair has disagreed with neither slip check failed (s)
        self.fy_front_n = 0.0  # the front pair's lateral force, tire frame, paper sign, N (low-passed)
        self.fy_rear_n = 0.0
        self.violation_rad = [0.0, 0.0]  # each front wheel's sgn(g) (g - alpha), the last judged one
        self.pair_off_rad = 0.0  # the pair's difference less the geometry's, low-passed
        self.pair_limit_rad = PAIR_LIMIT_RAD  # the limits of the last update (rad)
        self.slip_limit_rad = SLIP_LIMIT_RAD
        self.rejected = (False, False)
        self.held = False

    def screen(self, delta: list[float]) -> tuple[list[float], bool]:
        """The four bus angles (rad) with a jump of over JUMP_RAD from the last accepted one held for a cycle (the
        next reading confirms it or not), and whether one was held."""
        acc = self._accepted
        if acc is None:
            self._accepted = list(delta)
            return delta, False
        out = list(delta)
        held = False
        cand = self._candidate
        for i in range(4):
            d = delta[i]
            if abs(d - acc[i]) > JUMP_RAD:
                c = cand[i]
                if c is None or abs(d - c) > JUMP_RAD:  # not a confirmed step: hold the last accepted
                    cand[i] = d
                    out[i] = acc[i]
                    held = True
                    continue
            cand[i] = None
            acc[i] = d
        if held:
            self.jumps += 1
        return out, held

    @property
    def episodes(self) -> int:
        """Failures seen since start: the slip checks' and the pair's."""
        return self.pair_check.episodes + sum(s.episodes for s in self.slip_checks)

    def update(
        self,
        delta_fl: float,
        delta_fr: float,
        u: float,
        v: float | None,
        r: float,
        ay_m_s2: float,
        yaw_moment_fx_n_m: float,
        front_fx_sin_n: float,
        mass_kg: float,
        izz_kg_m2: float,
        a_m: float,
        dt: float,
    ) -> None:
        """One cycle of dt s. delta_fl, delta_fr: the bus's front road-wheel angles, rad. u, v: the GNSS/INS's CG
        velocity, m/s (v None: not in use). r: yaw rate, rad/s. ay_m_s2: the body's lateral acceleration, gravity
        removed. yaw_moment_fx_n_m: sum y_i F_x,i of the body-frame x forces (N m); front_fx_sin_n: the front
        wheels' sum F_x sin(delta) (N); mass, yaw inertia and CG position a as the observer weighs them."""
        k = 1.0 - math.exp(-dt / TAU_S)
        L = self.L
        # the pair, against its geometry
        mean = 0.5 * (delta_fl + delta_fr)
        gl, gr = ackermann_pair(mean, L, self.c, self.ackermann)
        full_l, full_r = ackermann_pair(mean, L, self.c, 1.0)
        self._pair_lp += k * ((delta_fl - delta_fr) - (gl - gr) - self._pair_lp)
        self.pair_off_rad = abs(self._pair_lp)
        self.pair_limit_rad = PAIR_LIMIT_RAD + PAIR_REL * abs(full_l - full_r)
        self.pair_check.update(self.pair_off_rad, self.pair_limit_rad, dt)
        # the front axle's lateral force from the body's motion; the yaw acceleration is the derivative of the
        # low-passed r, which is the low-passed derivative, so that every term is low-passed alike
        s = (L - a_m) * mass_kg * ay_m_s2 + yaw_moment_fx_n_m - L * front_fx_sin_n
        if math.isnan(self._r_lp):  # the first cycle: the filters start where the car is
            self._r_lp, self._s_lp, self._ay_lp = r, s, ay_m_s2
        r_step = k * (r - self._r_lp)
        self._r_lp += r_step
        self._s_lp += k * (s - self._s_lp)
        self._ay_lp += k * (ay_m_s2 - self._ay_lp)
        fy_front = (izz_kg_m2 * r_step / dt + self._s_lp) / L  # tire frame (cos delta ~ 1)
        self.fy_front_n = fy_front
        self.fy_rear_n = mass_kg * self._ay_lp - fy_front
        judged = False  # the slip checks judged this cycle
        if v is None or u < 1.0:  # no slip angle: its filters start over when there is one
            self._slip_cycles = 0
        else:
            g = -fy_front / (STIFFNESS_MARGIN * self.c_axle)
            beta = 1.0 - math.exp(-dt * u / self.sigma_y)
            start = self._slip_cycles == 0
            self._slip_cycles += 1
            # judged once its filters have run for WARM_TAUS time constants (they start at the first slip, not 0)
            judged = u >= MIN_SPEED_M_S and abs(g) > EVIDENCE_RAD and self._slip_cycles * dt >= WARM_TAUS * TAU_S
            self.slip_limit_rad = limit = SLIP_LIMIT_RAD + GNSS_V_SIGMAS * GNSS_V_SIGMA_M_S / u
            for i, (y, d) in enumerate(((-self.c, delta_fl), (self.c, delta_fr))):
                # eq. 1 (slip.SlipAngles), in scalars for the two front wheels and the weighed CG
                alpha = math.atan2(v + a_m * r, u - y * r) - d
                if start:
                    self._alpha_relaxed[i] = self._alpha_lp[i] = alpha
                self._alpha_relaxed[i] += beta * (alpha - self._alpha_relaxed[i])
                self._alpha_lp[i] += k * (self._alpha_relaxed[i] - self._alpha_lp[i])
                if judged:
                    off = (g - self._alpha_lp[i]) if g > 0.0 else (self._alpha_lp[i] - g)
                    self.violation_rad[i] = off
                    self.slip_checks[i].update(off, limit, dt)
        s_fl, s_fr = (c.failed for c in self.slip_checks)
        if s_fl and s_fr:
            self.rejected = (True, True)
        elif self.pair_check.failed:  # they disagree: a wheel whose slip the force contradicts is the one
            if s_fl or s_fr:
                self.rejected = (s_fl, s_fr)
            else:  # both, unless the slip checks judge now and have had less than PAIR_GRACE_S to tell which
                self._unresolved_s = self._unresolved_s + dt if judged else PAIR_GRACE_S
                self.rejected = (True, True) if self._unresolved_s >= PAIR_GRACE_S else (False, False)
        else:  # they agree: one failing the slip check is both (they read alike)
            self.rejected = (True, True) if s_fl or s_fr else (False, False)
        if not self.pair_check.failed:
            self._unresolved_s = 0.0
        self.held = self.rejected[0] and self.rejected[1]

    def angles(
        self, delta: list[float], u: float, v: float | None, r: float, a_m: float, fz_n: list[float], mu: float
    ) -> list[float]:
        """The four road-wheel angles to use (rad) given the bus's `delta` and the verdict of the last update: a
        rejected front wheel takes its partner's angle through the geometry; both rejected take the motion's, the
        kinematic angle plus the slip the front force asks for of an axle with the loads fz_n (N, the four) on a
        road of friction mu (`axle_slip`) (with the GNSS/INS v), or without it the kinematic mean angle L r / u
        plus the axles' slip difference, split by the geometry."""
        out = list(delta)
        rj_fl, rj_fr = self.rejected
        L, c = self.L, self.c
        if rj_fl and rj_fr:
            alpha_f = axle_slip(self.fy_front_n, fz_n[0] + fz_n[1], mu, self.c_axle)
            if v is not None and u >= MIN_SPEED_M_S:
                out[0] = math.atan2(v + a_m * r, u + c * r) - alpha_f
                out[1] = math.atan2(v + a_m * r, u - c * r) - alpha_f
            else:
                alpha_r = axle_slip(self.fy_rear_n, fz_n[2] + fz_n[3], mu, self.c_rear_axle)
                mean = math.atan(L * r / max(u, 1.0)) - alpha_f + alpha_r
                out[0], out[1] = ackermann_pair(mean, L, c, self.ackermann)
        elif rj_fl or rj_fr:
            good = 1 if rj_fl else 0
            d = delta[good]
            # the mean angle whose geometry gives the good wheel its angle (one fixed-point step: the two differ by
            # a few hundredths of a degree)
            mean = d - (ackermann_pair(d, L, c, self.ackermann)[good] - d)
            out[1 - good] = ackermann_pair(mean, L, c, self.ackermann)[1 - good]
        return out
