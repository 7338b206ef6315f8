"""Temporal fusion of the TDNN's per-window mu: one Kalman filter over the four wheels, mu as a random walk.

The net sees one 0.5 s window at a time. How much a window says about mu depends on how close to its limit the tire
works: near saturation the curve's shape fixes mu, in the linear region it hardly shows (the cornering stiffness
does not depend on mu). A raw per-window output therefore wanders with the manoeuvre, and the last window before
the excitation fades, usually the least informative one, is the value that gets held. The filter weighs each
window by what it is worth, measured on validation scenarios (trfcd.training.fusion_select), and carries mu
between windows:

- state ``x`` (4,) = mu of each wheel (-), covariance ``P`` (4, 4) (-^2). The four wheels are on one road, so mu
  is modelled as ``mu_i = m + d_i``: ``m`` common to the four wheels (variance ``p0_common`` at the start, random
  walk ``q_common_per_s``) and ``d_i`` the wheel's own part, a split-mu road or a worn tire (``p0``,
  ``q_per_s``). So ``P0 = p0_common 1 1^T + p0 I``. With the common part zero this is four independent scalar
  filters;
- predict, with the bus time: ``P += (q_common 1 1^T + q I) dt`` (the road changes while time passes; q in 1/s),
  every cycle and across gaps, stale inputs and chain restarts, so a long outage leaves an uncertain estimate;
- measurement, on each excited wheel's window: ``z_i = max(mu_window_i, |Fy/Fz|_i)``. The friction circle bounds
  mu from below by the tire's current force ratio, so a window estimate below it is raised to it. Its variance
  ``R = sd(s)^2`` comes from a table over the saturation proxy ``s = |Fy/Fz| / mu_window`` (the net's own view of
  how close to the limit the tire is): the RMS error of the net on validation windows in that band of s;
- update, one scalar measurement per excited wheel in turn (exact for independent measurement errors):
  ``K = P e_i / (P_ii + R)``, ``x += K (z_i - x_i)``, ``P -= K (P e_i)^T``. Through the common part a wheel near its
  limit also informs the others, for instance the lightly used outer front wheel of a steady turn from the inner
  one.

The reported standard deviation (``variance``, ``std``; ``Estimate.mu_tdnn_std``) is ``sqrt(P_ii) std_scale``:
the filter takes a hundred overlapping windows a second for independent measurements, so its own P is too small,
and ``std_scale`` (the RMS of error / own std on the validation scenarios) calibrates it; ``covariance()`` is the
filter's own P.

Without params the fusion is the identity the estimator used before it existed: the window estimate on excited
windows, the last one held otherwise. A non-finite state or covariance resets the filter to (mu0, P0).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from operator import itemgetter

import numpy as np

MU_WINDOW_MIN = 0.05  # the window estimate's floor in s = |Fy/Fz| / mu_window (a near-zero output must not blow s up)


def _upper(n: int) -> tuple[tuple[tuple[int, int], ...], tuple[tuple[int, ...], ...]]:
    """The packed upper triangle of a symmetric n x n matrix: its (row, column) pairs, and for each row the
    positions of that row's n elements in the packed list."""
    pairs = tuple((i, j) for i in range(n) for j in range(i, n))
    where = {p: k for k, p in enumerate(pairs)}
    rows = tuple(tuple(where[(min(i, j), max(i, j))] for j in range(n)) for i in range(n))
    return pairs, rows


def window_measurement(mu_window: np.ndarray, fy_fz: np.ndarray, floor: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """What windows tell the filter, for arrays of any shape: (z, s). z = max(mu_window, |Fy/Fz|) with the floor,
    else mu_window; s = |Fy/Fz| / max(mu_window, MU_WINDOW_MIN), the saturation proxy. `MuFusion.step` computes
    the same per wheel in python floats (the 100 Hz path); the training's noise table uses this form."""
    r = np.abs(fy_fz)
    s = r / np.maximum(mu_window, MU_WINDOW_MIN)
    return (np.maximum(mu_window, r) if floor else mu_window), s


@dataclass(frozen=True)
class FusionParams:
    """The measurement-noise table and the process noise, chosen from validation data (model card "fusion").

    s_edges: ascending upper edges of the bands of s = |Fy/Fz| / mu_window (-); sd: the window estimate's standard
    deviation (-) per band, one more than s_edges (the last band is open); q_per_s: random-walk variance rate of
    each wheel's own part of mu (1/s); p0: its variance before the first window (-^2); floor: raise a window
    estimate to |Fy/Fz|; q_common_per_s, p0_common: the same for the part of mu common to the four wheels (0: the
    wheels are filtered independently); std_scale: the factor from the filter's standard deviation to the one it
    reports (-), measured on validation data (the filter counts a hundred overlapping windows a second as
    independent measurements, so its own P is too small).
    """

    s_edges: tuple[float, ...]
    sd: tuple[float, ...]
    q_per_s: float
    p0: float = 0.09
    floor: bool = True
    q_common_per_s: float = 0.0
    p0_common: float = 0.0
    std_scale: float = 1.0

    def validate(self) -> list[tuple[str, str]]:
        out = []
        if len(self.sd) != len(self.s_edges) + 1:
            out.append(("sd", f"needs {len(self.s_edges) + 1} values (one per band of s_edges), got {len(self.sd)}"))
        if any(b <= a for a, b in zip(self.s_edges, self.s_edges[1:])):
            out.append(("s_edges", "must be strictly ascending"))
        if not all(v > 0 and math.isfinite(v) for v in self.sd):
            out.append(("sd", "every value must be finite and > 0"))
        if not (self.q_per_s > 0 and math.isfinite(self.q_per_s)):
            out.append(("q_per_s", f"must be finite and > 0, got {self.q_per_s!r}"))
        if not (self.p0 > 0 and math.isfinite(self.p0)):
            out.append(("p0", f"must be finite and > 0, got {self.p0!r}"))
        if not (self.std_scale > 0 and math.isfinite(self.std_scale)):
            out.append(("std_scale", f"must be finite and > 0, got {self.std_scale!r}"))
        for name in ("q_common_per_s", "p0_common"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                out.append((name, f"must be finite and >= 0, got {v!r}"))
        return out

    def measurement_sd(self, s: float) -> float:
        """The window estimate's standard deviation at saturation proxy s."""
        return self.sd[bisect.bisect_right(self.s_edges, s)]


class MuFusion:
    """The filter's state (explicit, reset()-able). `params` None: the identity (hold the last window estimate)."""

    def __init__(self, params: FusionParams | None, mu0: float = 0.5, n_wheels: int = 4) -> None:
        self.params = params
        self.mu0 = float(mu0)
        self.n_wheels = int(n_wheels)
        self._pairs, self._rows = _upper(self.n_wheels)
        self._diag = [self._rows[i][i] for i in range(self.n_wheels)]
        self._on_diag = [i == j for i, j in self._pairs]
        # C-level gathers for the update: column i of the packed P, and the (row, column) factors of each entry
        self._col = [itemgetter(*r) for r in self._rows]
        self._first = itemgetter(*(a for a, _ in self._pairs))
        self._second = itemgetter(*(b for _, b in self._pairs))
        self._var = [v * v for v in params.sd] if params else []  # measurement variance per band of s
        self.reset()

    def reset(self) -> None:
        w, p = self.n_wheels, self.params
        self.x = [self.mu0] * w
        # P is kept packed: its upper triangle, row by row (a symmetric update in one short list comprehension)
        if p is None:
            self.P = [math.nan] * len(self._pairs)
        else:
            self.P = [p.p0_common + (p.p0 if i == j else 0.0) for i, j in self._pairs]

    def covariance(self) -> np.ndarray:
        """P (n_wheels, n_wheels) of the fused mu (-^2)."""
        P = self.P
        return np.array([[P[k] for k in row] for row in self._rows])

    @property
    def mu(self) -> np.ndarray:
        return np.array(self.x)

    @property
    def variance(self) -> list[float]:
        """The reported variance of each wheel's fused mu (-^2): the diagonal of P times std_scale^2; nan for the
        identity. P itself is `covariance()`."""
        P = self.P
        s2 = self.params.std_scale**2 if self.params else 1.0
        return [P[k] * s2 for k in self._diag]

    @property
    def std(self) -> np.ndarray:
        """The reported standard deviation of each wheel's fused mu (-); nan for the identity."""
        return np.sqrt(np.array(self.variance))

    def predict(self, dt_s: float) -> None:
        """Let dt_s seconds of bus time pass: P grows by (q_common 1 1^T + q I) dt_s (nothing without params)."""
        p = self.params
        if p is None or not (dt_s > 0.0 and math.isfinite(dt_s)):
            return
        dq, dc = p.q_per_s * dt_s, p.q_common_per_s * dt_s
        self.P = [v + dc + dq if d else v + dc for v, d in zip(self.P, self._on_diag)]

    def step(self, mu_window: np.ndarray, fy_fz: np.ndarray, excited: np.ndarray) -> np.ndarray:
        """One estimating cycle (after `predict` for its time). mu_window: the net's output per wheel; fy_fz: the
        filtered Fy/Fz now; excited: the window holds |alpha| > alpha_thres. Returns the fused mu (4,)."""
        p = self.params
        x, P, w = self.x, self.P, self.n_wheels
        zs, rs, es = mu_window.tolist(), fy_fz.tolist(), excited.tolist()
        if p is None:
            for i in range(w):
                if es[i] and math.isfinite(zs[i]):
                    x[i] = zs[i]
            return np.array(x)
        # python floats: a 4 x 4 filter costs less in scalars than in a dozen numpy calls on tiny arrays
        edges, var, floor, isfinite = p.s_edges, self._var, p.floor, math.isfinite
        get_col, first, second, diag = self._col, self._first, self._second, self._diag
        for i in range(w):
            z, r = zs[i], rs[i]
            if not (es[i] and isfinite(z) and isfinite(r)):
                continue
            r = abs(r)
            s = r / (z if z > MU_WINDOW_MIN else MU_WINDOW_MIN)  # window_measurement, per wheel
            if floor and z < r:
                z = r
            col = get_col[i](P)  # P e_i
            inv = 1.0 / (col[i] + var[bisect.bisect_right(edges, s)])  # R = measurement_sd(s)^2
            innov = (z - x[i]) * inv
            x = [xj + c * innov for xj, c in zip(x, col)]  # x += K (z - x_i), K = P e_i / (P_ii + R)
            P = [v - a * b * inv for v, a, b in zip(P, first(col), second(col))]  # P -= K (P e_i)^T, packed
        self.x, self.P = x, P
        if not isfinite(sum(x) + sum([P[k] for k in diag])):  # a nan or inf anywhere in x or on P's diagonal
            self.reset()
        return np.array(self.x)
