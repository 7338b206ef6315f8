"""What free rolling tells: a wheel whose speed reads a steady ratio off its hub's speed over the ground takes that
ratio into its rolling radius, before straight running has read it.

A space-saver spare (3-8 % smaller), a tire of another size, or a wheel-speed sensor set up for another tooth count
reads as a slip on every cycle: the Dugoff prior's combined slip, and the force observer's Fy, are then wrong. fl's
wheel speed 10 % high from 5 s read 0.120 on the sine steer instead of 0.055 (benchmarks/failed_signals.py,
`wheel_high_sine`, before this reader). Straight running reads every wheel's radius to a few tenths of a percent,
but only after a minute of it (trfcd.estimation.alignment).

A wheel rolls freely when its torque is under FREE_TORQUE_N_M (an undriven wheel, unbraked; a driven one coasting).
Its hub then moves along the wheel at (u - y r) cos delta + (v + x r) sin delta (the GNSS/INS velocity, the yaw
rate, the road-wheel angle), and R omega equals that up to the slip the torque asks for, T / (R C_sigma), a tenth of
a percent. The ratio R omega / hub - 1, less that slip, is low-passed over TAU_S while the wheel rolls freely above
MIN_HUB_M_S, loaded by MIN_LOAD_SHARE of its static load and steered less than MAX_STEER_RAD. Once the low-passed
ratio has stayed beyond OFF_REL for MIN_OFF_S of free rolling without a break, the mean of the ratio over that time is
taken into the wheel's radius (a rolling radius moves by 1-3 % with load, speed, pressure and wear: those are
straight running's to read; the mean of 200 cycles of a 100-count encoder's 8 % noise at 20 m/s is good to 0.6 %).
A torque that asks for little slip is not enough: a driven wheel that the slip control holds at the road's limit
slips 17 % at 92 N m (a held-out step of mu at 10 m/s), where the linear slip is 0.6 %.
"""

from __future__ import annotations

import math

from trfcd.params import VehicleParams, static_wheel_loads_n

TAU_S = 1.0
MIN_HUB_M_S = 5.0
FREE_TORQUE_N_M = 30.0
MIN_OFF_S = 2.0
OFF_REL = 0.03
MIN_LOAD_SHARE = 0.3
# a wheel steered more than this is not read: its hub's speed along it takes v sin(delta), and a GNSS/INS v that is
# wrong (it has no check; reading 0 in case 1's 17 degree turn made both fronts' radii 3 % off) would be read as radius
MAX_STEER_RAD = math.radians(5.0)


class FreeRolling:
    """Per wheel, the ratio of its speed to its hub's while it rolls freely (module docstring); `update` returns
    the wheels' new rolling radii (m) when one is taken, else None."""

    def __init__(self, vehicle: VehicleParams) -> None:
        body = vehicle.body
        self.wheelbase_m = body.wheelbase_m
        c = body.half_track_m
        self._y = (-c, c, -c, c)
        self.c_sigma = vehicle.estimator.longitudinal_stiffness_n
        front, rear = static_wheel_loads_n(vehicle)
        self._min_fz = [MIN_LOAD_SHARE * f for f in (front, front, rear, rear)]
        self.taken = [0] * 4  # radii taken per wheel, since start
        self.reset()

    def reset(self) -> None:
        self._ratio = [0.0] * 4
        self._free = [False] * 4  # rolling freely last cycle
        self._off_s = [0.0] * 4  # free rolling without a break with the low-passed ratio beyond OFF_REL (s)
        self._off_sum = [0.0] * 4  # the sum of the ratios over that time

    def update(
        self,
        u: float,
        v: float,
        r: float,
        delta: list[float],
        omega: list[float],
        torque: list[float] | None,
        radii_m: list[float],
        a_m: float,
        dt: float,
        skip: list[int],
        fz_n: list[float],
    ) -> list[float] | None:
        """One cycle of dt s: u, v the GNSS/INS's CG velocity (m/s), r the yaw rate (rad/s), the road-wheel angles
        (rad), the wheel spins (rad/s), the torques (N m; None: not known, so no wheel is known to roll freely), the
        rolling radii in use (m), the CG's distance to the front axle (m); `skip` the wheels whose reading is
        rejected; fz_n the wheel loads (N: a wheel under MIN_LOAD_SHARE of its static load, lifted or nearly, spins as
        it likes)."""
        if torque is None:
            return None
        k = 1.0 - math.exp(-dt / TAU_S)
        x = (a_m, a_m, a_m - self.wheelbase_m, a_m - self.wheelbase_m)
        out = None
        for i in range(4):
            if i in skip:
                continue
            hub = (u - self._y[i] * r) * math.cos(delta[i]) + (v + x[i] * r) * math.sin(delta[i])
            if (
                hub < MIN_HUB_M_S
                or abs(torque[i]) > FREE_TORQUE_N_M
                or fz_n[i] < self._min_fz[i]
                or abs(delta[i]) > MAX_STEER_RAD
            ):
                self._free[i] = False
                self._off_s[i] = self._off_sum[i] = 0.0
                continue
            rr = radii_m[i]
            now = rr * omega[i] / hub - 1.0 - torque[i] / (rr * self.c_sigma)
            if not self._free[i]:  # the low-pass starts at the first free cycle, not at 0
                self._free[i], self._ratio[i] = True, now
            self._ratio[i] += k * (now - self._ratio[i])
            if abs(self._ratio[i]) <= OFF_REL:
                self._off_s[i] = self._off_sum[i] = 0.0
                continue
            self._off_s[i] += dt
            self._off_sum[i] += now
            if self._off_s[i] >= MIN_OFF_S:
                mean = self._off_sum[i] * dt / self._off_s[i]
                out = list(radii_m) if out is None else out
                out[i] = rr / (1.0 + mean)  # R omega = hub: the radius the speed reads
                self.taken[i] += 1
                self._free[i] = False
                self._off_s[i] = self._off_sum[i] = 0.0
        return out
