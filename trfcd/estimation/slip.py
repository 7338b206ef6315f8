"""Wheel slip angles from body motion, the paper's eq. 1.

    alpha_fl,fr = atan((v + a r) / (u +- c r)) - delta_fl,fr     (+ for the left wheel, - for the right)
    alpha_rl,rr = atan((v - b r) / (u +- c r)) - delta_rl,rr

u, v body velocities (m/s), r yaw rate (rad/s), delta road-wheel steer angles (rad), a / b CG to front / rear axle
(m), c half track (m). SAE axes (y right): in a left turn r < 0, delta < 0 and alpha > 0. The rear steer angles
are zero on a car without rear steering; eq. 1 in the paper omits them, trfcd subtracts them when present.

At low speed the slip angle is undefined (the denominator goes to zero and the sign flips in reverse); the
longitudinal wheel velocity is floored at ``u_min_m_s`` so the result stays finite and bounded, and callers treat
``u < u_min_m_s`` as "no lateral excitation".
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

U_MIN_M_S = 1.0  # below this forward speed slip angles carry no information about the road

# +c r for the left wheels (y = -c), -c r for the right wheels (y = +c), in WHEELS order fl fr rl rr
_SIDE = np.array([1.0, -1.0, 1.0, -1.0])


def slip_angles(
    u: ArrayLike,
    v: ArrayLike,
    r: ArrayLike,
    delta: ArrayLike,
    a_m: float,
    b_m: float,
    c_m: float,
    u_min_m_s: float = U_MIN_M_S,
) -> np.ndarray:
    """Slip angles of the four wheels (rad), eq. 1. u, v, r are scalars or (N,); delta is (4,) or (N, 4).

    Returns (4,) or (N, 4) in WHEELS order.
    """
    u = np.asarray(u, dtype=float)[..., None]
    v = np.asarray(v, dtype=float)[..., None]
    r = np.asarray(r, dtype=float)[..., None]
    x = np.array([a_m, a_m, -b_m, -b_m])  # wheel positions forward of the CG
    lat = v + x * r  # lateral velocity of each wheel centre
    lon = np.maximum(u + _SIDE * c_m * r, u_min_m_s)  # longitudinal velocity, floored (see module doc)
    return np.arctan(lat / lon) - np.asarray(delta, dtype=float)


class SlipAngles:
    """Per-cycle eq. 1 for one vehicle, with the geometry preallocated (the 100 Hz path).

    ``step(u, v, r, delta)`` returns a new (4,) array; it equals `slip_angles` to the last bit.
    """

    __slots__ = ("_lon", "_side_c", "_x", "u_min_m_s")

    def __init__(self, a_m: float, b_m: float, c_m: float, u_min_m_s: float = U_MIN_M_S) -> None:
        self._x = np.array([a_m, a_m, -b_m, -b_m])
        self._side_c = _SIDE * c_m
        self._lon = np.empty(4)
        self.u_min_m_s = float(u_min_m_s)

    def step(self, u: float, v: float, r: float, delta: np.ndarray) -> np.ndarray:
        lon = self._lon
        np.multiply(self._side_c, r, out=lon)
        lon += u
        np.maximum(lon, self.u_min_m_s, out=lon)
        out = self._x * r
        out += v
        out /= lon
        np.arctan(out, out=out)
        out -= delta
        return out
