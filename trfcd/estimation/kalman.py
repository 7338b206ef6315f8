"""The Kalman measurement update shared by the observer's two EKF stages (vertical.py, planar.py)."""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv


def correct(
    x: np.ndarray, P: np.ndarray, H: np.ndarray, R: np.ndarray, z: np.ndarray, hx: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """One EKF correction: S = H P H^T + R, K = P H^T S^-1, x += K (z - h(x)), P -= K H P.

    S is symmetric positive definite, so K comes from a Cholesky solve (LAPACK dposv) rather than an inverse.
    Updates x in place and returns (K, P symmetrised), or None when S is not positive definite (a broken
    covariance: the caller resets its filter). P is modified in place either way.
    """
    PHt = P @ H.T
    S = H @ PHt + R
    _c, X, info = dposv(S, PHt.T)
    if info != 0:
        return None
    K = X.T
    x += K @ (z - hx)
    P -= K @ PHt.T
    return K, 0.5 * (P + P.T)
