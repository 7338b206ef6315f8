"""What straight running tells about the sensors' zeros: the IMU/INS unit's yaw on the body, the front road-wheel
angle sensors' offsets, and the wheels' rolling radii. A check of `[mounting] imu_rotation_deg`, of the steering
inputs and of `[wheel] radius_m`.

In straight running the tires carry no lateral force, so the body does not slip sideways and the front wheels
point the way the car goes:
- the CG's velocity points along the body's x axis. A unit turned by psi in yaw reads it as (u cos psi,
  -u sin psi): the mean of -atan2(v, u) is the yaw the data sheet has not accounted for (after `[mounting]` is
  applied, trfcd.estimation.mounting). 2 degrees of it cost 0.017 in mu RMS on the evaluation scenarios
  (docs/evaluation.md, "Shipped at stop 27"), and a unit's yaw is hard to measure to better than a degree by hand;
- each wheel's hub moves at the car's speed u, so u / omega_i is its rolling radius. Without the GNSS/INS velocity
  the wheel speeds carry u (trfcd.estimation.planar), and a radius 2 % off the data sheet's reads 0.0808 instead
  of 0.0737 on the 12 evaluation scenarios (benchmarks/model_details.py --details nominal,radius_0.255 --without
  gnss_velocity), so the Estimator hands the radii read here to the observer for its outages
  (`rolling_radius_scales`);
- each front wheel's angle is its kinematic one, L r / u (L the wheelbase: the steer of a turn of radius u / r with
  no slip at either axle): the mean of delta - L r / u is the sensor's zero offset. On a gentle curve that passes
  the gates below (0.25 m/s^2 at 20 m/s), it reads 0.01 degree, the car's understeer. 0.5 degrees of road-wheel angle on both
  front sensors cost 0.015, 1 degree 0.047 (the 12 evaluation scenarios: 0.0751 -> 0.0905, 0.1219; docs/evaluation.md).

Straight running: forward speed above STRAIGHT_MIN_SPEED_M_S, |yaw rate| below STRAIGHT_MAX_YAW_RATE_RAD_S and
|lateral specific force| below STRAIGHT_MAX_AY_M_S2 (the steer is not gated: an offset sensor reads a steer while
the car runs straight). The standard errors are taken from the means of BLOCK_CYCLES-cycle blocks. The GNSS/INS
velocity's own error wanders, though: its heading error is correlated over tens of seconds, so neighbouring
blocks share it and their scatter understates the mean's. The yaw's standard error is therefore scaled by
`correlated_se_factor`, what an exponentially correlated error with HEADING_ERROR_TAU_S makes of block means
(2.4 at a minute). Measured over 20 noise seeds of two minutes at 25 m/s (an experiment script, not kept): the
mean's true scatter over the block means' standard error was 2.60 after a minute and 2.16 after two, the factor
2.40 and 2.31. Measured over a minute of straight running at 25 m/s, four noise seeds: README, "Where the IMU
sits"; tests/test_mounting.py. The estimates
are a check, not a correction: the estimator logs each once when it is clear (`yaw_suspect`, `steer_suspect`),
`trfcd replay` prints them, and neither applies them. A road's crown or a crosswind also needs a small steer and a
small lateral force to run straight, so a real drive's figures include those.
"""

from __future__ import annotations

import functools
import math

from trfcd.estimation.types import CYCLE_S

STRAIGHT_MIN_SPEED_M_S = 8.0
STRAIGHT_MAX_YAW_RATE_RAD_S = 0.02
STRAIGHT_MAX_AY_M_S2 = 0.3
BLOCK_CYCLES = 1000  # 10 s of straight running per block mean
MIN_BLOCKS = 6  # a minute of straight running before anything is said
YAW_SUSPECT_DEG = 0.5  # a unit's yaw this large (and 3 standard errors) is worth a line in the log
STEER_SUSPECT_DEG = 0.2  # a road-wheel angle offset this large (and 3 standard errors): 0.25 deg cost 0.005
RADIUS_SUSPECT_REL = 0.01  # a rolling radius this far off the data sheet's (and 3 standard errors)
OMEGA_MIN_RAD_S = 1.0  # a wheel spinning slower than this (locked, or a zero that was never received) adds nothing
# the INS heading error's correlation time (s): the MTi class's, as the simulator draws it (sim_bridge.scenario)
HEADING_ERROR_TAU_S = 20.0


@functools.cache
def correlated_se_factor(
    n_blocks: int, block_s: float = BLOCK_CYCLES * CYCLE_S, tau_s: float = HEADING_ERROR_TAU_S
) -> float:
    """How much the standard error of n_blocks block means (each block_s long) understates that of their mean, when
    the error is exponentially correlated with time constant tau_s: sqrt(Var(mean) / E[s^2 / n]).

    Var(mean) sums the block means' covariances (per unit variance): c0 = 2 (tau/B) (1 - (tau/B)(1 - e^(-B/tau)))
    for a block with itself, (tau/B)^2 (1 - e^(-B/tau))^2 e^(-(k-1) B/tau) for blocks k apart; E[s^2] is
    n (c0 - Var(mean)) / (n - 1). 1 for an uncorrelated error (tau_s -> 0).
    """
    n, x = int(n_blocks), block_s / tau_s
    if n < 2:
        raise ValueError(f"need two blocks or more, got {n_blocks!r}")
    e = math.exp(-x)
    c0 = 2.0 / x * (1.0 - (1.0 - e) / x)
    near = (1.0 - e) ** 2 / x**2  # blocks next to each other; each further block multiplies by e
    var_mean = (n * c0 + 2.0 * sum((n - k) * near * e ** (k - 1) for k in range(1, n))) / n**2
    return math.sqrt(var_mean * (n - 1) / (c0 - var_mean))


def _mean_se_deg(values: list[float]) -> tuple[float, float]:
    """Mean and its standard error of block means (rad), in degrees."""
    n = len(values)
    mean = sum(values) / n
    var = sum((x - mean) ** 2 for x in values) / (n - 1)
    return math.degrees(mean), math.degrees(math.sqrt(var / n))


class StraightRunning:
    """Block means over straight-running cycles of the unit's yaw, -atan2(v, u) (rad), of each front wheel's angle
    less its kinematic one, delta - L r / u (rad), and of each wheel's rolling radius over the data sheet's,
    u / (R omega_i). Explicit state; `reset` forgets it."""

    def __init__(self, wheelbase_m: float, wheel_radius_m: float = 0.0) -> None:
        """wheelbase_m: L (m); wheel_radius_m: the data sheet's rolling radius (m; 0: no radius check)."""
        self.wheelbase_m = float(wheelbase_m)
        self.wheel_radius_m = float(wheel_radius_m)
        self.reset()

    def reset(self) -> None:
        self._sums = [0.0] * 7  # yaw, fl, fr offsets, then u / (R omega_i) of the four wheels
        self._n = 0
        self._n_yaw = 0
        self._n_radius = 0
        # each block's mean (yaw, fl offset, fr offset rad; the four radius scales); nan for a block without the
        # GNSS/INS velocity (the yaw, the radii) or the wheel speeds (the radii)
        self.blocks: list[tuple[float, ...]] = []

    def step(
        self,
        u: float,
        v: float | None,
        r: float,
        delta_fl: float,
        delta_fr: float,
        ay: float,
        omega: list[float] | None = None,
    ) -> bool:
        """One cycle: u, v the CG's velocity in body axes (m/s; v None without the GNSS/INS, u then the wheels'),
        r the yaw rate (rad/s), the front road-wheel angles (rad), ay the lateral specific force (m/s^2), omega the
        wheel spins (rad/s, None: not fresh). True when it closed a block. Without v only the steer offsets are
        read: the yaw needs the GNSS/INS's direction, the radii its speed."""
        if not (
            u > STRAIGHT_MIN_SPEED_M_S
            and abs(r) < STRAIGHT_MAX_YAW_RATE_RAD_S
            and abs(ay) < STRAIGHT_MAX_AY_M_S2
            and math.isfinite(delta_fl + delta_fr)
        ):
            return False
        kin = self.wheelbase_m * r / u
        sums = self._sums
        sums[1] += delta_fl - kin
        sums[2] += delta_fr - kin
        gnss = v is not None and math.isfinite(v)
        if gnss:
            sums[0] -= math.atan2(v, u)  # type: ignore[arg-type]
            self._n_yaw += 1
        rw = self.wheel_radius_m
        if gnss and rw > 0.0 and omega is not None and min(omega) > OMEGA_MIN_RAD_S and math.isfinite(sum(omega)):
            for i in range(4):
                sums[3 + i] += u / (rw * omega[i])
            self._n_radius += 1
        self._n += 1
        if self._n < BLOCK_CYCLES:
            return False
        # a block's yaw and radii count only if the GNSS/INS (and the wheels, turning) were there through most of it
        ky, kr, half = self._n_yaw, self._n_radius, BLOCK_CYCLES // 2
        yaw = sums[0] / ky if ky >= half else math.nan
        radii = [s / kr if kr >= half else math.nan for s in sums[3:]]
        self.blocks.append((yaw, sums[1] / BLOCK_CYCLES, sums[2] / BLOCK_CYCLES, *radii))
        self._sums, self._n, self._n_yaw, self._n_radius = [0.0] * 7, 0, 0, 0
        return True

    @property
    def straight_s(self) -> float:
        """Straight running seen so far, in whole blocks (s)."""
        return len(self.blocks) * BLOCK_CYCLES * CYCLE_S

    def _values(self, k: int) -> list[float]:
        """Column k of the blocks that have it."""
        return [b[k] for b in self.blocks if math.isfinite(b[k])]

    def _column_deg(self, k: int) -> tuple[float, float] | None:
        """(mean, standard error) of the blocks' column k, deg; None before two blocks with it. The yaw's (k = 0)
        carries the INS heading error's correlation between blocks (correlated_se_factor)."""
        values = self._values(k)
        n = len(values)
        if n < 2:
            return None
        mean, se = _mean_se_deg(values)
        return (mean, se * correlated_se_factor(n)) if k == 0 else (mean, se)

    def _suspect(self, k: int, floor_deg: float) -> bool:
        """A minute of straight running or more with column k, and it over floor_deg and 3 standard errors."""
        est = self._column_deg(k)
        return est is not None and len(self._values(k)) >= MIN_BLOCKS and abs(est[0]) > max(floor_deg, 3.0 * est[1])

    def estimate_deg(self) -> tuple[float, float] | None:
        """(the unit's yaw that [mounting] lacks, its standard error), deg; None before two blocks."""
        return self._column_deg(0)

    def steer_zero_deg(self) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """((fl, fr) road-wheel angle offsets, (their standard errors)), deg; None before two blocks."""
        fl, fr = self._column_deg(1), self._column_deg(2)
        return None if fl is None or fr is None else ((fl[0], fr[0]), (fl[1], fr[1]))

    def rolling_radius_scales(self) -> tuple[list[float], list[float]] | None:
        """((the four wheels' rolling radius over the data sheet's), (their standard errors)); None before
        MIN_BLOCKS blocks with the wheel speeds. The GNSS/INS speed error is correlated over a second, far shorter
        than a block."""
        got = [b[3:] for b in self.blocks if len(b) > 3 and math.isfinite(b[3])]
        if len(got) < MIN_BLOCKS:
            return None
        n = len(got)
        means = [sum(g[i] for g in got) / n for i in range(4)]
        ses = [math.sqrt(sum((g[i] - means[i]) ** 2 for g in got) / (n - 1) / n) for i in range(4)]
        return means, ses

    @property
    def radius_suspect(self) -> bool:
        """A rolling radius over RADIUS_SUSPECT_REL and 3 standard errors off the data sheet's."""
        got = self.rolling_radius_scales()
        return got is not None and any(
            abs(m - 1.0) > max(RADIUS_SUSPECT_REL, 3.0 * se) for m, se in zip(*got, strict=True)
        )

    @property
    def yaw_suspect(self) -> bool:
        """A minute of straight running or more, and a yaw over YAW_SUSPECT_DEG and 3 standard errors."""
        return self._suspect(0, YAW_SUSPECT_DEG)

    @property
    def steer_suspect(self) -> bool:
        """A minute of straight running or more, and a front wheel's offset over STEER_SUSPECT_DEG and 3 standard
        errors."""
        return self._suspect(1, STEER_SUSPECT_DEG) or self._suspect(2, STEER_SUSPECT_DEG)

    def report(self) -> dict[str, object]:
        """The checks as a JSON-ready dict (the daemon's MQTT health): the straight running seen (s), once two
        blocks exist the unit's yaw and the front steer offsets (deg, with standard errors), and after a minute with
        the wheel speeds the four rolling radii (m, with standard errors); and whether each is suspect."""
        out: dict[str, object] = {"straight_s": self.straight_s}
        yaw, steer = self.estimate_deg(), self.steer_zero_deg()
        if yaw is not None:
            out.update(
                unit_yaw_deg=round(yaw[0], 3),
                unit_yaw_se_deg=round(yaw[1], 3),
                unit_yaw_suspect=self.yaw_suspect,
            )
        if steer is not None:
            out.update(
                steer_zero_deg=[round(x, 4) for x in steer[0]],
                steer_zero_se_deg=[round(x, 4) for x in steer[1]],
                steer_zero_suspect=self.steer_suspect,
            )
        radii = self.rolling_radius_scales()
        if radii is not None:
            out.update(
                rolling_radius_m=[round(self.wheel_radius_m * m, 5) for m in radii[0]],
                rolling_radius_se_m=[round(self.wheel_radius_m * se, 5) for se in radii[1]],
                rolling_radius_suspect=self.radius_suspect,
            )
        return out
