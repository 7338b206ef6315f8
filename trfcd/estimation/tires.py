"""Lateral tire force models of the paper (section 2): simplified Pacejka (eq. 2), Dugoff (eq. 3), Brush (eq. 4).

All functions are numpy ufunc-style: every argument broadcasts, so one call covers wheels x samples.
Units: slip angle alpha in rad, loads and forces in N, cornering stiffness C_alpha in N/rad, mu dimensionless.

Sign convention (trfcd, the paper's eq. 3/4): ``Fy = -C_alpha tan(alpha) f(lambda)``, i.e. the force opposes the
slip angle; in a left turn alpha > 0 and Fy < 0. The Magic Formula of eq. 2 is written in the paper without the
minus sign (``Fy = D sin(...)``); `pacejka_fy` implements eq. 2 literally, so pass ``D = -mu Fz`` (or negate the
result) to get the trfcd sign.

Closed forms used below (derived from the paper's equations, with t = |tan alpha|, s = sign(alpha)):

- Dugoff: ``lambda = mu Fz / (2 C t)``. For lambda >= 1 (2 C t <= mu Fz): ``Fy = -C tan(alpha)`` (linear);
  otherwise ``|Fy| = mu Fz - (mu Fz)^2 / (4 C t)``, which is quadratic in mu and tends to mu Fz as t grows.
- Brush: with ``z = theta_y |sigma_y| = C t / (3 mu Fz)``, ``-3 mu Fz theta sigma (1 - |theta sigma| + (theta
  sigma)^2 / 3) = -s mu Fz (1 - (1 - z)^3)`` for z < 1 (|alpha| < alpha_sl), and ``-s mu Fz`` beyond.

Both are continuous with a continuous first derivative in mu, which the NLS fit (nls.py) relies on.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "brush_dfy_dmu",
    "brush_fy",
    "dugoff_dfy_dmu",
    "dugoff_fy",
    "pacejka_fy",
]


def pacejka_fy(alpha: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, E: ArrayLike, Svy: ArrayLike = 0.0):
    """Simplified Magic Formula, eq. 2: ``Fy = D sin(C atan(B a - E (B a - atan(B a)))) + Svy`` (N).

    B stiffness factor (1/rad), C shape, D peak (N), E curvature, Svy vertical offset (N). The paper's sign:
    Fy has the sign of D * alpha; use D = -mu Fz for the trfcd convention.
    """
    ba = np.multiply(B, alpha)
    return np.multiply(D, np.sin(np.multiply(C, np.arctan(ba - np.multiply(E, ba - np.arctan(ba)))))) + Svy


def _dugoff_parts(alpha, fz, mu, c_alpha):
    t = np.tan(alpha)
    abs_t = np.abs(t)
    c_t = np.multiply(c_alpha, abs_t)  # C |tan a|: the linear force magnitude
    mfz = np.multiply(mu, fz)  # mu Fz: the friction limit
    linear = 2.0 * c_t <= mfz  # lambda >= 1
    with np.errstate(divide="ignore", invalid="ignore"):
        sat_mag = mfz - mfz * mfz / (4.0 * c_t)
    return t, c_t, mfz, linear, sat_mag


def dugoff_fy(alpha: ArrayLike, fz: ArrayLike, mu: ArrayLike, c_alpha: ArrayLike) -> np.ndarray:
    """Dugoff lateral force, eq. 3: ``Fy = -C_alpha tan(alpha) f(lambda)``, ``lambda = mu Fz / (2 C_alpha |tan a|)``.

    f = (2 - lambda) lambda if lambda < 1 else 1. Fz <= 0 (a lifted wheel) gives no force in the saturated region.
    """
    t, c_t, _mfz, linear, sat_mag = _dugoff_parts(alpha, fz, mu, c_alpha)
    mag = np.where(linear, c_t, sat_mag)
    return -np.sign(t) * mag


def dugoff_dfy_dmu(alpha: ArrayLike, fz: ArrayLike, mu: ArrayLike, c_alpha: ArrayLike) -> np.ndarray:
    """d Fy / d mu of the Dugoff model (N): ``-s Fz (1 - lambda)`` in the saturated region (lambda < 1), else 0."""
    t, c_t, mfz, linear, _ = _dugoff_parts(alpha, fz, mu, c_alpha)
    fz = np.asarray(fz, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        d_mag = fz - mfz * fz / (2.0 * c_t)
    return -np.sign(t) * np.where(linear, 0.0, d_mag)


def _brush_z(alpha, fz, mu, c_alpha):
    t = np.tan(alpha)
    mfz = np.multiply(mu, fz)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.multiply(c_alpha, np.abs(t)) / (3.0 * mfz)  # theta_y |sigma_y|
    z = np.where(np.isnan(z), 0.0, z)  # 0/0 at alpha = 0 with mu Fz = 0: no slip, no force
    return t, mfz, z


def brush_fy(alpha: ArrayLike, fz: ArrayLike, mu: ArrayLike, c_alpha: ArrayLike) -> np.ndarray:
    """Brush lateral force, eq. 4 (N): ``-3 mu Fz theta sigma (1 - |theta sigma| + (theta sigma)^2/3)`` for
    ``|alpha| < alpha_sl = atan(1/theta)``, ``-mu Fz sign(alpha)`` beyond; ``theta = C_alpha / (3 mu Fz)``,
    ``sigma = tan(alpha)``.
    """
    t, mfz, z = _brush_z(alpha, fz, mu, c_alpha)
    zc = np.minimum(z, 1.0)
    return -np.sign(t) * mfz * (1.0 - (1.0 - zc) ** 3)


def brush_dfy_dmu(alpha: ArrayLike, fz: ArrayLike, mu: ArrayLike, c_alpha: ArrayLike) -> np.ndarray:
    """d Fy / d mu of the Brush model (N): ``-s Fz (g(z) - z g'(z))`` with ``g = 1 - (1 - z)^3`` for z < 1, and
    ``-s Fz`` in full sliding (z >= 1)."""
    t, _mfz, z = _brush_z(alpha, fz, mu, c_alpha)
    zc = np.minimum(z, 1.0)
    one_m = 1.0 - zc
    d = 1.0 - one_m**3 - 3.0 * zc * one_m**2
    return -np.sign(t) * np.asarray(fz, dtype=float) * d
