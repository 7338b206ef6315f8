"""Temporal fusion of the TDNN's per-window mu: one scalar Kalman filter per wheel, mu as a random walk.

The net sees one 0.5 s window at a time. How much a window says about mu depends on how close to its limit the tire
works: near saturation the curve's shape fixes mu, in the linear region it hardly shows (the cornering stiffness
does not depend on mu). A raw per-window output therefore wanders with the manoeuvre, and the last window before
the excitation fades, usually the least informative one, is the value that gets held. The filter weighs each
window by what it is worth, measured on validation scenarios (trfcd.training.fusion_select), and carries mu
between windows:

- state ``x`` = mu of the wheel (-), variance ``P`` (-^2);
- predict, with the bus time: ``P += q dt`` (the road changes while time passes; q in 1/s), every cycle and
  across gaps, stale inputs and chain restarts, so a long outage leaves an uncertain estimate;
- measurement, on an excited window: ``z = max(mu_window, |Fy/Fz|)``. The friction circle bounds mu from below
  by the tire's current force ratio, so a window estimate below it is raised to it. Its variance
  ``R = sd(s)^2`` comes from a table over the saturation proxy ``s = |Fy/Fz| / mu_window`` (the net's own view of
  how close to the limit the tire is): the RMS error of the net on validation windows in that band of s;
- update: ``K = P / (P + R)``, ``x += K (z - x)``, ``P = (1 - K) P``.

Without params the fusion is the identity the estimator used before it existed: the window estimate on excited
windows, the last one held otherwise. A non-finite state or variance resets that wheel to (mu0, p0).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

MU_WINDOW_MIN = 0.05  # the window estimate's floor in s = |Fy/Fz| / mu_window (a near-zero output must not blow s up)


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
    deviation (-) per band, one more than s_edges (the last band is open); q_per_s: random-walk variance rate of mu
    (1/s); p0: the variance before the first window (-^2); floor: raise a window estimate to |Fy/Fz|.
    """

    s_edges: tuple[float, ...]
    sd: tuple[float, ...]
    q_per_s: float
    p0: float = 0.09
    floor: bool = True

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
        return out

    def measurement_sd(self, s: float) -> float:
        """The window estimate's standard deviation at saturation proxy s."""
        return self.sd[bisect.bisect_right(self.s_edges, s)]


class MuFusion:
    """Per-wheel state (explicit, reset()-able). `params` None: the identity (hold the last window estimate)."""

    def __init__(self, params: FusionParams | None, mu0: float = 0.5, n_wheels: int = 4) -> None:
        self.params = params
        self.mu0 = float(mu0)
        self.n_wheels = int(n_wheels)
        self.reset()

    def reset(self) -> None:
        w = self.n_wheels
        self.x = [self.mu0] * w
        self.P = [self.params.p0 if self.params else math.nan] * w

    @property
    def mu(self) -> np.ndarray:
        return np.array(self.x)

    @property
    def std(self) -> np.ndarray:
        """The standard deviation of the fused mu (-); nan for the identity."""
        return np.sqrt(np.array(self.P))

    def predict(self, dt_s: float) -> None:
        """Let dt_s seconds of bus time pass: the variance grows by q dt_s (nothing without params)."""
        p = self.params
        if p is None or not (dt_s > 0.0 and math.isfinite(dt_s)):
            return
        dq = p.q_per_s * dt_s
        P = self.P
        for i in range(self.n_wheels):
            P[i] += dq

    def step(self, mu_window: np.ndarray, fy_fz: np.ndarray, excited: np.ndarray) -> np.ndarray:
        """One estimating cycle (after `predict` for its time). mu_window: the net's output per wheel; fy_fz: the
        filtered Fy/Fz now; excited: the window holds |alpha| > alpha_thres. Returns the fused mu (4,)."""
        p = self.params
        x, P = self.x, self.P
        zs, rs, es = mu_window.tolist(), fy_fz.tolist(), excited.tolist()
        if p is None:
            for i in range(self.n_wheels):
                if es[i] and math.isfinite(zs[i]):
                    x[i] = zs[i]
            return np.array(x)
        # python floats: four scalar filters cost less than a dozen numpy calls on (4,) arrays (~3 us per cycle)
        band_sd, floor, isfinite = p.measurement_sd, p.floor, math.isfinite
        for i in range(self.n_wheels):
            z, r = zs[i], rs[i]
            if es[i] and isfinite(z) and isfinite(r):
                r = abs(r)
                s = r / (z if z > MU_WINDOW_MIN else MU_WINDOW_MIN)  # window_measurement, per wheel
                if floor and z < r:
                    z = r
                R = band_sd(s) ** 2
                K = P[i] / (P[i] + R)
                x[i] += K * (z - x[i])
                P[i] *= 1.0 - K
            if not (isfinite(x[i]) and isfinite(P[i])):
                x[i], P[i] = self.mu0, p.p0
        return np.array(x)
