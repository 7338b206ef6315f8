"""The IMU/INS unit's yaw on the body, read from straight running: a check of `[mounting] imu_rotation_deg`.

In straight running the tires carry no lateral force, so the body does not slip sideways and the CG's velocity
points along the body's x axis. A unit turned by psi in yaw reads that velocity as (u cos psi, -u sin psi): the
mean of -atan2(v, u) over straight running is the yaw the data sheet has not accounted for (after `[mounting]`
is applied, trfcd.estimation.mounting). 2 degrees of it cost 0.017 in mu RMS on the evaluation scenarios
(docs/evaluation.md, "Shipped at stop 27"), and a unit's yaw on the body is hard to measure to better than a
degree by hand.

Straight running: forward speed above STRAIGHT_MIN_SPEED_M_S, |yaw rate| below STRAIGHT_MAX_YAW_RATE_RAD_S,
the front road-wheel angles' mean below STRAIGHT_MAX_STEER_RAD and |lateral specific force| below
STRAIGHT_MAX_AY_M_S2. The GNSS/INS velocity's own error wanders (a heading error with a correlation time of tens
of seconds), so the standard error is taken from the means of BLOCK_CYCLES-cycle blocks; with the simulator's 20 s
correlation that is optimistic by 2-3x, hence the SUSPECT_DEG floor. Measured over a minute of straight running at
25 m/s, four noise seeds: an aligned unit reads -0.15 to +0.25 deg, one turned 2 degrees 1.83 to 2.12 (README,
"Where the IMU sits"; tests/test_mounting.py). The estimate is a check, not a correction: the estimator logs it once when it is clear
(`suspect`), `trfcd replay` prints it, and neither applies it.
"""

from __future__ import annotations

import math

STRAIGHT_MIN_SPEED_M_S = 8.0
STRAIGHT_MAX_YAW_RATE_RAD_S = 0.02
STRAIGHT_MAX_STEER_RAD = math.radians(0.5)
STRAIGHT_MAX_AY_M_S2 = 0.5
BLOCK_CYCLES = 1000  # 10 s of straight running per block mean
MIN_BLOCKS = 6  # a minute of straight running before anything is said
SUSPECT_DEG = 0.5  # a yaw this large (and 3 standard errors) is worth a line in the log


class YawAlignment:
    """Block means of -atan2(v, u) over straight-running cycles (rad). Explicit state; `reset` forgets it."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._sum = 0.0
        self._n = 0
        self.blocks: list[float] = []  # each block's mean yaw, rad

    def step(self, u: float, v: float, r: float, steer_rad: float, ay: float) -> bool:
        """One cycle: u, v the CG's velocity in body axes (m/s), r the yaw rate (rad/s), steer_rad the front
        road-wheel angles' mean (rad), ay the lateral specific force (m/s^2). True when it closed a block."""
        if not (
            u > STRAIGHT_MIN_SPEED_M_S
            and abs(r) < STRAIGHT_MAX_YAW_RATE_RAD_S
            and abs(steer_rad) < STRAIGHT_MAX_STEER_RAD
            and abs(ay) < STRAIGHT_MAX_AY_M_S2
            and math.isfinite(v)
        ):
            return False
        self._sum -= math.atan2(v, u)
        self._n += 1
        if self._n < BLOCK_CYCLES:
            return False
        self.blocks.append(self._sum / BLOCK_CYCLES)
        self._sum, self._n = 0.0, 0
        return True

    @property
    def straight_s(self) -> float:
        """Straight running seen so far, in whole blocks (s)."""
        return len(self.blocks) * BLOCK_CYCLES * 0.01

    def estimate_deg(self) -> tuple[float, float] | None:
        """(the unit's unaccounted yaw, its standard error), deg; None before two blocks."""
        b = self.blocks
        if len(b) < 2:
            return None
        mean = sum(b) / len(b)
        var = sum((x - mean) ** 2 for x in b) / (len(b) - 1)
        return math.degrees(mean), math.degrees(math.sqrt(var / len(b)))

    @property
    def suspect(self) -> bool:
        """A minute of straight running or more, and a yaw over SUSPECT_DEG and 3 standard errors."""
        est = self.estimate_deg()
        if est is None or len(self.blocks) < MIN_BLOCKS:
            return False
        yaw, se = est
        return abs(yaw) > max(SUSPECT_DEG, 3.0 * se)
