"""Tire-force observer: the paper's EKF cascade (section 4, after Cordeiro et al.), from bus signals only.

Two stages run every 10 ms cycle, in cascade:

1. `trfcd.estimation.vertical.VerticalEKF` (12 states): suspension deflections and rates, roll and pitch. The
   wheel loads are the corner force balance (static load + spring + damper + anti-roll bar) fused with the roll and
   pitch moment balances of the body accelerations and with the gyro. Outputs Fz (4) and the attitude (phi, theta)
   that the planar stage needs to take gravity out of the IMU's specific force. The loads also weigh the car:
   the mass both stages use is sum(Fz) / g and the CG position a = L Fz_rear / sum(Fz) (a payload compresses the
   springs from their design position).
2. `trfcd.estimation.planar.PlanarEKF` (17 states): u, v, r, the four wheel spins, the per-wheel Fx and Fy, and two
   specific-force offsets (road bank and grade, accelerometer bias).
   Prediction: planar rigid body + wheel spin dynamics + the Dugoff tire at the fixed mu = 0.8 (paper);
   correction: IMU specific force (gravity removed through roll/pitch), yaw rate, GNSS velocity, wheel speeds.

Without the suspension deflections (the input stale: held, or never received) the vertical stage takes the
deflections of the quasi-static load transfer of the measured specific force instead, and the car's last weighed
mass is held. The 12 evaluation scenarios with the suspension out read 0.0795 instead of 0.0751 (published mu, mean
front RMS; docs/evaluation.md, "Shipped at stop 28"), so the suspension is not a required input: its outage is
logged and shown in TRFC_Status.input_faults, and the estimate goes on. Without the GNSS/INS velocity the planar
stage takes u from the wheel speeds (trfcd.estimation.planar).

The state vectors and the reason for every noise value are tabulated in the two modules' docstrings (README-ready).
Only `Sample` (bus signals) enters; simulator truth never does.

A non-finite input, state or covariance resets both filters; that cycle reports ``valid=False`` (logged once, and
again only after QUIET_CYCLES clean cycles). The first cycle after a reset initialises from the measurements and is also
``valid=False``.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from trfcd.estimation.imu import ImuCheck
from trfcd.estimation.planar import BX, BY, FX, FY, PlanarEKF, SignalCheck
from trfcd.estimation.rolling import FreeRolling
from trfcd.estimation.steering import JUMP_RAD, SteeringCheck
from trfcd.estimation.types import WHEELS, Input, Sample
from trfcd.estimation.vertical import VerticalEKF
from trfcd.params import VehicleParams

log = logging.getLogger(__name__)

__all__ = ["ForceObserver", "Forces"]

MASS_TAU_S = 2.0  # low-pass of the mass estimate: slower than body heave/pitch (1.4 Hz), faster than loading
MASS_RANGE = (0.7, 1.6)  # plausible mass / data-sheet mass (empty car with a light driver .. full payload)
_SUSPENSION_BIT = int(Input.SUSPENSION)
_VELOCITY_BIT = int(Input.GNSS_VELOCITY)
_WHEEL_SPEED_BIT = int(Input.WHEEL_SPEED)
_TORQUE_BIT = int(Input.TORQUE)
_STEERING_BIT = int(Input.STEERING)
_IMU_BITS = int(Input.IMU_ACCEL | Input.IMU_GYRO)
QUIET_CYCLES = 100  # a reset is logged again only after this many clean cycles (no log flood on a flapping input)
CG_RANGE = (0.3, 0.7)  # plausible rear-axle share of the weight (= a / L)
BY_TAU_S = 2.0  # the low-pass of b_y the steering check reads (a road's bank changes over seconds)
# a torque rejection this recent when the front angles are rejected is taken back (_check_steering)
RETRACT_S = 0.5
# a torque, GNSS/INS or front-angle rejection this recent when the IMU is rejected is taken back (_check_imu): their
# checks read the IMU, and faster (the IMU check's kinematics are low-passed over trfcd.estimation.imu.ACCEL_TAU_S)
IMU_RETRACT_S = 1.0


def _nan4() -> np.ndarray:
    return np.full(4, np.nan)


class Forces:
    """Per-wheel tire forces of one cycle (fl, fr, rl, rr), N.

    fx: longitudinal, wheel frame, + forward (drive). fy: lateral, wheel frame, sign of the paper's eq. 3 (< 0 for
    alpha > 0, i.e. to the left in a left turn). fz: normal load, + pressing the tire on the road.
    valid: False on a reset cycle (non-finite input/state) and on the initialising cycle.
    fz_std, fy_std: the filters' 1-sigma (N), nan when not known.
    velocity: the planar filter's u (m/s), v (m/s), r (rad/s): GNSS fused with the accelerometer and gyro; its v
    RMS error is 1.1-2x smaller than the raw GNSS v's on the simulator (a candidate input for eq. 1's slip angles).

    The observer passes its covariances (`cov`) instead of fz_std / fy_std: they are computed on first access
    (the estimator's hot path never reads them: ~10 us per cycle saved, measured). The covariance arrays are
    replaced, never written in place, by the filters, so the snapshot stays that cycle's.
    """

    __slots__ = ("_cov", "_fy_std", "_fz_std", "fx", "fy", "fz", "valid", "velocity")

    def __init__(
        self,
        fx: np.ndarray,
        fy: np.ndarray,
        fz: np.ndarray,
        valid: bool,
        fz_std: np.ndarray | None = None,
        fy_std: np.ndarray | None = None,
        velocity: np.ndarray | None = None,
        *,
        cov: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.fx = fx
        self.fy = fy
        self.fz = fz
        self.valid = valid
        self.velocity = np.full(3, np.nan) if velocity is None else velocity
        self._fz_std = fz_std
        self._fy_std = fy_std
        self._cov = cov  # (vertical A, vertical P, planar P)

    @property
    def fz_std(self) -> np.ndarray:
        if self._fz_std is None:
            if self._cov is None:
                self._fz_std = _nan4()
            else:
                A, Pv, _ = self._cov
                self._fz_std = np.sqrt(np.maximum(((A @ Pv) * A).sum(axis=1), 0.0))  # VerticalEKF.fz_std
        return self._fz_std

    @property
    def fy_std(self) -> np.ndarray:
        if self._fy_std is None:
            self._fy_std = _nan4() if self._cov is None else np.sqrt(np.maximum(self._cov[2].diagonal()[FY], 0.0))
        return self._fy_std

    def __repr__(self) -> str:
        return f"Forces(fx={self.fx!r}, fy={self.fy!r}, fz={self.fz!r}, valid={self.valid!r})"


class ForceObserver:
    """The EKF cascade: `step(sample, dt_s) -> Forces` once per cycle; `reset()` to start over."""

    def __init__(self, vehicle: VehicleParams, use_suspension: bool = True) -> None:
        """use_suspension False: the loads always come from the quasi-static load transfer, as while the
        suspension input is stale ([estimator] wheel_loads = "quasi_static"), with nothing logged for it."""
        self.vehicle = vehicle
        self.use_suspension = bool(use_suspension)
        self.vertical = VerticalEKF(vehicle)
        self.planar = PlanarEKF(vehicle)
        self._failing = False
        self._clean = 0
        self.resets = 0
        self.mass_kg = vehicle.body.mass_kg  # weighed from the static loads (_weigh)
        self.cg_a_m = vehicle.body.a_m  # CG to front axle, from the static front/rear split (_weigh)
        self._without_suspension = False  # the suspension input is stale: the loads are quasi-static
        self.suspension_outages = 0
        # wheels whose speed reading the planar filter rejects as no wheel's (PlanarEKF._implausible_wheels)
        self.wheel_speed_failed = [False] * 4
        self.wheel_speed_faults = [0] * 4  # episodes of rejected readings per wheel, since start
        # the front road-wheel angles' checks (trfcd.estimation.steering); delta_used: the angles this cycle used
        self.steering = SteeringCheck(vehicle)
        self.rolling = FreeRolling(vehicle)  # a wheel's radius from its free rolling (trfcd.estimation.rolling)
        self.delta_used = np.zeros(4)
        self.steering_faults = 0  # episodes of rejected front angles, since start
        # the road's friction as last estimated (the estimator sets it): the stand-in angles' axle slip at the limit
        self.mu_road = vehicle.estimator.ekf_mu
        self._by_sound = 0.0  # the planar filter's b_y while the front angles were last sound (m/s^2)
        # the IMU's yaw rate and specific forces against the wheels' and the GNSS/INS's motion (trfcd.estimation.imu)
        self.imu = ImuCheck(vehicle)
        self.imu_faults = 0  # episodes of a rejected IMU, since start
        self._imu_paused = False  # the filters stopped on a rejected IMU: they start over when it is sound
        self._fz_last = self.vertical.Fz0.copy()
        self._weighed = False  # the car weighed once (a restart of the filters keeps the mass)
        # Input bits the observer holds failed this cycle: WHEEL_SPEED, TORQUE and GNSS_VELOCITY (PlanarEKF's checks),
        # STEERING (the steering check), IMU_GYRO and IMU_ACCEL (the IMU check)
        self.failed_inputs = 0

    @property
    def required_held(self) -> bool:
        """A required input rejected (both front angles, or the IMU): the estimate must hold."""
        return self.steering.held or bool(self.failed_inputs & _IMU_BITS)

    def _check_imu(self, sample: Sample, dt_s: float) -> None:
        """One cycle of the IMU's checks (ImuCheck.update) with the wheels the planar filter accepts, the GNSS/INS
        in use and the bus's torques and angles; count and log (the first episode and its end) a rejection, and
        take back the torques', the GNSS/INS's and the front angles' rejections of the last IMU_RETRACT_S;
        failed_inputs carries IMU_GYRO / IMU_ACCEL while one lasts."""
        pf, vf, ic = self.planar, self.vertical, self.imu
        stale = int(sample.stale) | self.failed_inputs
        vel = sample.velocity
        gnss = None if stale & _VELOCITY_BIT else (float(vel[0]), float(vel[1]))
        omega = None
        if not int(sample.stale) & _WHEEL_SPEED_BIT:
            omega = sample.omega.tolist()
            for i in pf.wheel_rejected:
                omega[i] = math.nan
        # each wheel's Fx from its bus torque (quasi-static), which a failing IMU does not move; the filter's while
        # the torques are out or rejected (a wrong yaw rate moves the filter's Fx within a cycle)
        fx = pf.x[FX].tolist() if stale & _TORQUE_BIT else [t / pf.rw for t in sample.torque.tolist()]
        sc = self.steering
        # this cycle's angles (the filters' may be a pause old); the front axle's only while the sensors are believed
        delta = sample.delta.tolist()
        cosd = [math.cos(d) for d in delta]
        sind = [math.sin(d) for d in delta]
        before = self.failed_inputs & _IMU_BITS
        ic.update(
            sample.accel.tolist(),
            float(sample.gyro[2]),
            float(vf.x[8]),
            float(vf.x[9]),
            pf.g,
            gnss,
            omega,
            pf.rolling_radius_m,
            pf._xw_l,
            pf._yw_l,
            cosd,
            sind,
            fx,
            self._fz_last.tolist(),
            not (sc.rejected[0] or sc.rejected[1]),
            float(pf.x[1]),
            (float(pf.x[BX]), float(pf.x[BY])),
            pf.gnss_same_s,
            dt_s,
        )
        now = ic.failed
        self.failed_inputs = (self.failed_inputs & ~_IMU_BITS) | now
        if bool(now) == bool(before):
            return
        if now:
            self.imu_faults += 1
            taken_back = []
            for check, bit, name in (
                (pf.torque_check, _TORQUE_BIT, "wheel torques"),
                (pf.gnss_check, _VELOCITY_BIT, "GNSS/INS velocity"),
            ):
                if check.failed and check.failed_s < IMU_RETRACT_S:
                    check.retract()
                    self.failed_inputs &= ~bit
                    taken_back.append(name)
            latches = [c for c in (sc.pair_check, *sc.slip_checks) if c.failed]
            if (sc.rejected[0] or sc.rejected[1]) and max((c.failed_s for c in latches), default=0.0) < IMU_RETRACT_S:
                for check in latches:
                    check.retract()
                sc.rejected, sc.held = (False, False), False
                self.steering_faults -= 1
                self.failed_inputs &= ~_STEERING_BIT
                taken_back.append("front road-wheel angles")
            if taken_back:
                log.info("%s believed again: their disagreement was the IMU's", " and ".join(taken_back))
        if self.imu_faults != 1:
            return
        if now:
            log.warning(
                "IMU %s rejected: the gyro's r is %.3f rad/s off the wheels' (limit %.3f), a_y - r u %.2f m/s^2 off "
                "the velocity's change (limit %.2f), a_x + r v %.2f m/s^2 off (limit %.2f); the estimate holds "
                "while it is (a required input), and the force observer starts over when it is sound",
                " and ".join(
                    n
                    for b, n in ((int(Input.IMU_GYRO), "yaw rate"), (int(Input.IMU_ACCEL), "specific force"))
                    if now & b
                ),
                ic.yaw_off,
                ic.yaw_limit,
                ic.lateral_off,
                ic.lateral_limit,
                ic.longitudinal_off,
                ic.longitudinal_limit,
            )
        else:
            log.info("IMU agrees with the wheels and the GNSS/INS velocity again")

    def _track_wheel_speeds(self, rejected: list[int], omega: np.ndarray) -> None:
        """Count and log (each wheel's first episode and its end) the wheel-speed readings the planar filter
        rejects; failed_inputs carries WHEEL_SPEED while any is."""
        pf = self.planar
        for i in range(4):
            now = i in rejected
            if now == self.wheel_speed_failed[i]:
                continue
            self.wheel_speed_failed[i] = now
            if now:
                self.wheel_speed_faults[i] += 1
            if self.wheel_speed_faults[i] != 1:
                continue
            if now:
                log.warning(
                    "wheel speed %s rejected: it reads %.1f rad/s, where the car's motion gives %.1f (no wheel "
                    "jumps or slips so); its spin follows its hub's speed while it does",
                    WHEELS[i],
                    float(omega[i]),
                    float(pf.x[3 + i]),  # the spin the filter keeps: the hub's speed and the slip of Fx
                )
            else:
                log.info("wheel speed %s plausible again", WHEELS[i])
        self.failed_inputs = (self.failed_inputs & ~_WHEEL_SPEED_BIT) | (
            _WHEEL_SPEED_BIT if any(self.wheel_speed_failed) else 0
        )

    def _track(self, bit: int, check: SignalCheck, failed: str, sound: str) -> None:
        """Log a failed-signal check's first episode (`failed`, formatted) and its end (`sound`); failed_inputs
        carries `bit` while the check holds the signal failed (PlanarEKF._check_torques, _check_gnss)."""
        self.failed_inputs = (self.failed_inputs & ~bit) | (bit if check.failed else 0)
        if check.episodes == 1:
            if check.failed:
                log.warning("%s", failed)
            else:
                log.info("%s", sound)

    def _read_radii(self, sample: Sample, delta: np.ndarray, v: float, fz: np.ndarray, dt_s: float) -> None:
        """A wheel whose speed reads a steady ratio off its hub's while it rolls freely takes the ratio into its
        rolling radius (FreeRolling); logged once per wheel."""
        pf = self.planar
        torque_known = not (int(sample.stale) & _TORQUE_BIT or pf.torque_check.failed)
        radii = self.rolling.update(
            float(sample.velocity[0]),
            v,
            float(sample.gyro[2]),
            delta.tolist(),
            sample.omega.tolist(),
            sample.torque.tolist() if torque_known else None,
            pf.rolling_radius_m,
            self.cg_a_m,
            dt_s,
            pf.wheel_rejected,
            fz.tolist(),
        )
        if radii is None:
            return
        for i, (new, old) in enumerate(zip(radii, pf.rolling_radius_m)):
            if new != old and self.rolling.taken[i] == 1:
                log.warning(
                    "wheel %s rolls on %.4f m while rolling freely, %+.1f %% off the radius in use (%.4f m): a spare "
                    "or a tire of another size, or a wheel-speed sensor of another tooth count; its speed is read "
                    "with that radius (trfcd/estimation/rolling.py)",
                    WHEELS[i],
                    new,
                    100.0 * (new / old - 1.0),
                    old,
                )
        pf.set_rolling_radius_scales([rr / pf.rw for rr in radii])

    def _check_steering(
        self,
        sample: Sample,
        raw: list[float],
        delta: np.ndarray,
        u: float,
        v: float | None,
        phi: float,
        dt_s: float,
    ) -> None:
        """One cycle of the front angles' checks (SteeringCheck.update) on the bus's angles (`raw`, screened for
        jumps; `delta` the angles the filters used), with the body's lateral acceleration (gravity and the planar
        filter's specific-force offset removed) and the planar filter's Fx; count and log (the first episode and its
        end) a rejection; failed_inputs carries STEERING while one lasts."""
        pf, sc = self.planar, self.steering
        x = pf.x
        if not (sc.rejected[0] or sc.rejected[1]):
            # the planar filter's offset b_y (a road's bank, the accelerometer's bias), low-passed over BY_TAU_S while
            # the angles are sound: with a wrong angle its forces cannot explain the lateral specific force and b_y
            # takes up the rest within cycles (2.3 m/s^2 in 0.1 s with both angles read as 0 in a turn)
            self._by_sound += (1.0 - math.exp(-dt_s / BY_TAU_S)) * (float(x[BY]) - self._by_sound)
        ay = (float(sample.accel[1]) - self._by_sound + pf.g * math.sin(phi)) / math.cos(phi)
        fx = x[FX].tolist()
        fy = x[FY].tolist()
        cd, sd = pf.cos_delta, pf.sin_delta  # of `delta`, from the planar filter's step
        yl = pf._yw_l
        mx = 0.0
        for i in range(4):
            mx += yl[i] * (fx[i] * cd[i] - fy[i] * sd[i])
        fx_sin = fx[0] * sd[0] + fx[1] * sd[1]
        before = sc.rejected
        sc.update(
            float(raw[0]), float(raw[1]), u, v, float(sample.gyro[2]), ay, mx, fx_sin, pf.m, pf.izz, self.cg_a_m, dt_s
        )
        now = sc.rejected
        if now == before:
            return
        self.failed_inputs = (self.failed_inputs & ~_STEERING_BIT) | (_STEERING_BIT if now[0] or now[1] else 0)
        if (before[0] or before[1]) == (now[0] or now[1]):
            return  # from one wheel to both, or back: the same episode
        if now[0] or now[1]:
            self.steering_faults += 1
            x[BY] = self._by_sound  # what the wrong angle put into it is not the road's
            tc = pf.torque_check
            if tc.failed and tc.failed_s < RETRACT_S:
                # a wrong front angle breaks the x balance too (the front Fy's share, Fy sin delta), and the torque
                # check's faster low-pass fires first: that rejection was the steering's
                tc.retract()
                pf.torque_residual_n = 0.0
                self.failed_inputs &= ~_TORQUE_BIT
                log.info("wheel torques believed again: their disagreement was the front angles'")
        if self.steering_faults != 1:
            return
        if now[0] or now[1]:
            which = "fl and fr" if sc.held else WHEELS[0 if now[0] else 1]
            log.warning(
                "front road-wheel angle %s rejected: they read %.2f / %.2f deg, the pair %.2f deg off its geometry "
                "(limit %.2f), and each wheel's slip %.2f / %.2f deg short of what the front axle's force needs "
                "(limit %.2f; negative: more than it needs); %s",
                which,
                math.degrees(float(raw[0])),
                math.degrees(float(raw[1])),
                math.degrees(sc.pair_off_rad),
                math.degrees(sc.pair_limit_rad),
                math.degrees(sc.violation_rad[0]),
                math.degrees(sc.violation_rad[1]),
                math.degrees(sc.slip_limit_rad),
                "the estimate holds while they do (a required input)"
                if sc.held
                else "its partner's angle stands in for it",
            )
        else:
            log.info("front road-wheel angles plausible again")

    def reset(self) -> None:
        """Forget the state; the next step initialises from its measurements."""
        self.vertical.reset()
        self.planar.reset()
        self.steering.reset()
        self.rolling.reset()
        self.imu.reset()
        self._imu_paused = False
        self._weighed = False
        self.mass_kg = self.vertical.m_nominal
        self.cg_a_m = self.vertical.a
        self.planar.set_mass_scale(1.0)
        self.planar.set_cg(self.cg_a_m)
        self.vertical.m = self.mass_kg

    def _weigh(self, fz: np.ndarray, ax_m_s2: float, dt_s: float, first: bool) -> None:
        """The car's mass and CG position from its static loads: m = sum(Fz) / g, a = L Fz_rear / sum(Fz).

        hz is measured from the data-sheet design position (BRIEF), so a payload shows as compression and the
        loads include it; the planar balances (sum Fy = m a_y, the yaw moment) then use the same car. On a flat
        road sum(Fz) = m g up to the body's heave acceleration, and the rear share is corrected for the pitch load
        transfer h m a_x / L; the low-pass (MASS_TAU_S) averages the rest.
        """
        vf = self.vertical
        m_nom = vf.m_nominal
        f0, f1, f2, f3 = fz.tolist()
        sum_fz = f0 + f1 + f2 + f3
        m_now = min(max(sum_fz / vf.g, MASS_RANGE[0] * m_nom), MASS_RANGE[1] * m_nom)
        L = vf.a + vf.b
        rear = (f2 + f3 - vf.h * m_now * ax_m_s2 / L) / max(sum_fz, 1.0)
        a_now = L * min(max(rear, CG_RANGE[0]), CG_RANGE[1])
        if first:
            self.mass_kg, self.cg_a_m = m_now, a_now
        else:
            k = dt_s / MASS_TAU_S
            self.mass_kg += k * (m_now - self.mass_kg)
            self.cg_a_m += k * (a_now - self.cg_a_m)
        vf.m = self.mass_kg
        self.planar.set_mass_scale(self.mass_kg / m_nom)
        self.planar.set_cg(self.cg_a_m)

    def _invalid(self, why: str) -> Forces:
        """Reset both filters and report an invalid cycle (logged once, then again after QUIET_CYCLES clean cycles)."""
        self.reset()
        self.resets += 1
        if not self._failing:
            log.warning("force observer reset: %s (further resets logged after %d clean cycles)", why, QUIET_CYCLES)
            self._failing = True
        self._clean = 0
        z = np.zeros(4)
        return Forces(fx=z.copy(), fy=z.copy(), fz=self.vertical.Fz0.copy(), valid=False)

    def step(self, sample: Sample, dt_s: float) -> Forces:
        """Advance both filters by one cycle of dt_s seconds with the bus signals of `sample`."""
        acc, gyro, vel = sample.accel, sample.gyro, sample.velocity
        omega, delta, hz, torque = sample.omega, sample.delta, sample.hz, sample.torque
        hz_valid = not (int(sample.stale) & _SUSPENSION_BIT)  # held or never received: VerticalEKF goes without
        if not self.use_suspension:
            hz_valid = False
        elif hz_valid == self._without_suspension:
            self._without_suspension = not hz_valid
            if not hz_valid:
                self.suspension_outages += 1
            if self.suspension_outages == 1:  # the first outage and its end (later ones: the daemon counts them)
                log.log(
                    logging.INFO if hz_valid else logging.WARNING,
                    "suspension deflections back: loads measured again"
                    if hz_valid
                    else "no suspension deflections: wheel loads from the quasi-static load transfer of the "
                    "accelerometer, the car's mass held (about 0.004 more mu RMS; trfcd/estimation/vertical.py)",
                )
        # one finiteness test over all inputs (a NaN/inf anywhere makes the sum non-finite)
        used = [acc, gyro, omega, delta, torque]
        if hz_valid:
            used.append(hz)
        if not int(sample.stale) & _VELOCITY_BIT:  # a held velocity is not used (PlanarEKF)
            used.append(vel)
        if not (math.isfinite(float(np.concatenate(used).sum())) and dt_s > 0.0):
            return self._invalid("non-finite input")
        vf, pf = self.vertical, self.planar
        pf.track_gnss(None if int(sample.stale) & _VELOCITY_BIT else (float(vel[0]), float(vel[1])), dt_s)
        if pf.initialised:
            self._check_imu(sample, dt_s)
            if self.failed_inputs & _IMU_BITS:  # the filters do not step on an IMU the motion contradicts
                self._imu_paused = True
                return Forces(
                    fx=pf.x[FX].copy(),
                    fy=pf.x[FY].copy(),
                    fz=self._fz_last.copy(),
                    valid=True,
                    velocity=pf.x[0:3].copy(),
                    cov=(vf.A, vf.P, pf.P),
                )
        if self._imu_paused:  # sound again: start over from the measurements (the car's mass stays)
            self._imu_paused = False
            vf.reset()
            pf.reset()
            self.steering.reset()
            self.imu.reset()
        first = not (vf.initialised and pf.initialised)
        # the forward speed for the drag's pitch moment: the GNSS/INS's, or while it is out the planar filter's
        u = (
            float(pf.x[0])
            if (int(sample.stale) | self.failed_inputs) & _VELOCITY_BIT and pf.initialised
            else float(vel[0])
        )
        vf.step(hz, acc, gyro, dt_s, u, hz_valid)
        fz = vf.fz()
        self._fz_last = fz
        if hz_valid:  # without the suspension the loads hold no payload: the last weighed car is kept
            self._weigh(fz, float(acc[0]) - vf.g * math.sin(float(vf.x[9])), dt_s, first and not self._weighed)
            self._weighed = True
        gnss_v = (
            None if (int(sample.stale) | self.failed_inputs) & _VELOCITY_BIT or not pf.initialised else float(vel[1])
        )
        u_check = float(vel[0]) if gnss_v is not None else float(pf.x[0])
        sc = self.steering
        screened, spike = sc.screen(delta.tolist())
        if spike:
            delta = np.array(screened)
            if sc.jumps == 1:
                log.warning(
                    "road-wheel angle jumped by over %.0f deg in a cycle (%s deg): no rack moves so fast; such a "
                    "reading is held for a cycle and taken only if the next confirms it (further ones are counted)",
                    math.degrees(JUMP_RAD),
                    " / ".join(f"{math.degrees(d):.1f}" for d in sample.delta.tolist()),
                )
        if sc.rejected[0] or sc.rejected[1]:  # last cycle's verdict: the angles the partner or the motion give
            delta = np.array(
                sc.angles(delta.tolist(), u_check, gnss_v, float(gyro[2]), self.cg_a_m, fz.tolist(), self.mu_road)
            )
        self.delta_used = delta
        phi, theta = float(vf.x[8]), float(vf.x[9])
        pf.torque_check_paused = sc.held  # the torques' x force needs the front angles (the front Fy sin delta)
        pf.step(vel, gyro, acc, omega, delta, torque, fz, phi, theta, dt_s, sample.stale)
        if pf.initialised:
            self._check_steering(sample, screened, delta, u_check, gnss_v, phi, dt_s)
            if gnss_v is not None and not int(sample.stale) & _WHEEL_SPEED_BIT:
                self._read_radii(sample, delta, gnss_v, fz, dt_s)
        if pf.wheel_rejected or self.failed_inputs & _WHEEL_SPEED_BIT:
            self._track_wheel_speeds(pf.wheel_rejected, omega)
        tc, gc = pf.torque_check, pf.gnss_check
        if tc.failed != bool(self.failed_inputs & _TORQUE_BIT):
            self._track(
                _TORQUE_BIT,
                tc,
                f"wheel torques rejected: their x force is {pf.torque_residual_n:.0f} N off the accelerometer's "
                f"(torques {' / '.join(f'{t:.0f}' for t in torque.tolist())} N m); they are ignored while they "
                "disagree, as while their message is out",
                "wheel torques agree with the accelerometer again",
            )
        if gc.failed != bool(self.failed_inputs & _VELOCITY_BIT):
            self._track(
                _VELOCITY_BIT,
                gc,
                (
                    f"GNSS/INS velocity rejected: it reads {float(vel[0]):.2f} / {float(vel[1]):.2f} m/s to the bit "
                    "while the wheels' speed moves (frozen)"
                    if pf.gnss_frozen
                    else f"GNSS/INS velocity rejected: its u of {float(vel[0]):.2f} m/s is "
                    f"{pf.gnss_residual_m_s:.2f} m/s off the wheels' speed"
                )
                + "; it is ignored while they disagree, as while its message is out",
                "GNSS/INS velocity agrees with the wheels again",
            )
        if not math.isfinite(float(vf.x.sum() + vf.P.sum() + pf.x.sum() + pf.P.sum())):
            return self._invalid("non-finite state or covariance")
        self._clean += 1
        if self._clean >= QUIET_CYCLES:
            self._failing = False
        return Forces(
            fx=pf.x[FX].copy(),
            fy=pf.x[FY].copy(),
            fz=fz,
            valid=not first,
            velocity=pf.x[0:3].copy(),
            cov=(vf.A, vf.P, pf.P),
        )
