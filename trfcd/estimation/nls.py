"""Sliding-window nonlinear least-squares friction fit, the paper's section 3 (eq. 5), vectorised over wheels.

For each wheel, over the last N (alpha, Fy, Fz) samples, find

    mu* = argmin_mu  J(mu) = sum_k (F(mu; alpha_k, Fz_k) - Fy_k)^2

with F the Dugoff (eq. 3) or Brush (eq. 4) lateral force and C_alpha known (vehicle parameters, [estimator]).
The decision variable is mu alone, bounded to [mu_min, mu_max].

Solver (a 1-D problem per wheel, all wheels at once):

1. Evaluate J on a fixed grid of mu (the same grid every call), keep the best point and its neighbours as a
   bracket. J is piecewise polynomial in mu and C1 (the breakpoints are where a sample enters saturation), so a
   grid finer than the width of its basins finds the global minimum in practice.
2. Safeguarded Newton on J'(mu) = 0 inside the bracket (exact J'' including the residual term, bisection when
   the Newton step leaves the bracket or the curvature is not positive), a few iterations to 1e-9 in mu.

Why not scipy.optimize.least_squares per wheel: one call per wheel costs ~14 ms for four wheels (measured, p50, on
the shared 2-core dev machine); this finds the same minimiser (tests compare them within 1e-3, and it never ends
in a worse local minimum than scipy's best of three starts) in ~0.25 ms there. The structure used: writing t = |tan a|, the model
magnitudes are
  Dugoff: |F| = mu Fz - mu^2 Fz^2 / (4 C t) while mu < 2 C t / Fz (saturated: quadratic in mu), else C t;
  Brush:  |F| = mu Fz while mu <= C t / (3 Fz) (sliding), else C t - P / mu + Q / mu^2 with P = 3 k^2 Fz,
          Q = k^3 Fz, k = C t / (3 Fz);
and the residual with the observed force is (|F| - y) with y = -sign(alpha) Fy, so every quantity is a few
vector ops on a (wheels, N) array.

Per cycle (`NlsEstimator`): the window moves on by one sample, so the last minimiser is warm-started
(`NlsFitter.refine_sums`: Newton on the polynomial piece of J containing it, from piece sums kept in a ring of the
window's samples, only the entering sample computed) and accepted only as a strict interior minimum within 0.05 of
the last one that beats J on the whole grid (J on the grid is carried along the same way, so a basin jump is seen);
otherwise, after a chain restart, and every GLOBAL_EVERY fits the global search above runs. Dugoff only (Brush:
the global search every cycle). Measured: ~65-80 us per cycle for four wheels against ~220 us for the global search;
benchmarks/step_equivalence.py: mu within 5.2e-5 of the global search where identifiable (mu_std < 0.05).

The fit reports, per wheel: mu, the residual RMS (N), the number of samples used, and mu_std, the standard error
of mu from the curvature (Gauss-Newton information sum (dF/dmu)^2): large when the window has no saturated
sample, i.e. when the data cannot tell mu (the linear region does not depend on mu).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

NlsModel = Literal["dugoff", "brush"]
MODELS: tuple[str, ...] = ("dugoff", "brush")

MU_MIN = 0.05
MU_MAX = 2.0
_CT_FLOOR = 1e-9  # N: floor of C|tan a| so alpha = 0 gives no division by zero (its force is 0 either way)
J_TIE_REL = 1e-10  # J values closer than this times sum y^2 tie: the rounding of the expanded polynomials
WARM_MAX_JUMP = 0.05  # a warm-started minimiser further than this from the previous one: global search instead
GLOBAL_EVERY = 20  # cycles: the global search runs at least this often even while warm starts succeed
_PROD_I = np.array([0, 1, 1, 2, 1, 2, 3])  # refine: products V[i] V[j] of (y, Fz, q, C t - y)
_PROD_J = np.array([0, 0, 1, 0, 2, 2, 3])
_FZ_MIN = 1.0  # N: a sample with less load (lifted wheel, bad estimate) is left out of the fit


@dataclass(frozen=True, slots=True)
class NlsFit:
    """The result of one fit over W wheels. Arrays are (W,)."""

    mu: np.ndarray  # the minimiser, clipped to [mu_min, mu_max]
    residual_rms: np.ndarray  # sqrt(J(mu*) / n), N (nan if n = 0)
    n: np.ndarray  # samples used (finite, Fz > 0)
    mu_std: np.ndarray  # standard error of mu (inf when the window does not identify mu)


class NlsFitter:
    """Stateless sliding-window NLS fit of mu for W wheels with a fixed cornering stiffness per wheel.

    ``fit(alpha, fy, fz)`` takes (W, N) arrays: slip angles (rad), lateral forces (N, eq. 3 sign), loads (N).

    Method (exact up to the polish tolerance): each sample has a breakpoint in mu where it changes regime
    (Dugoff: saturated for mu < 2 C t / Fz; Brush: sliding for mu <= C t / (3 Fz)). Between consecutive
    breakpoints J(mu) is one fixed polynomial in mu (Dugoff: powers 0..4; Brush: powers -4..2), whose
    coefficients are prefix sums (samples past their breakpoint) plus suffix sums (samples before it) over the
    samples sorted by breakpoint. J is evaluated at every breakpoint and on a fixed grid in [mu_min, mu_max];
    the best candidate is then polished by safeguarded Newton on the polynomial pieces on either side of it.
    Since every breakpoint is a candidate, each polish interval lies inside one piece.
    """

    def __init__(
        self,
        model: NlsModel,
        c_alpha_n_rad: np.ndarray | float,
        *,
        mu_min: float = MU_MIN,
        mu_max: float = MU_MAX,
        n_grid: int = 24,
        max_iter: int = 30,
        tol_mu: float = 1e-8,
    ) -> None:
        if model not in MODELS:
            raise ValueError(f"NLS model must be one of {MODELS}, got {model!r}")
        if not 0 < mu_min < mu_max:
            raise ValueError(f"need 0 < mu_min < mu_max, got {mu_min}, {mu_max}")
        self.model = model
        self.c_alpha = np.atleast_1d(np.asarray(c_alpha_n_rad, dtype=float))
        self.mu_min = float(mu_min)
        self.mu_max = float(mu_max)
        self.grid = np.linspace(self.mu_min, self.mu_max, int(n_grid))
        self.max_iter = int(max_iter)
        self.tol_mu = float(tol_mu)
        self.pows = np.arange(0.0, 5.0) if model == "dugoff" else np.arange(-4.0, 3.0)
        # J' and J'' coefficients: (first column kept, factor per kept column, lowest power)
        if model == "dugoff":
            self._dcoef = ((1, np.array([1.0, 2.0, 3.0, 4.0]), 0.0), (2, np.array([2.0, 6.0, 12.0]), 0.0))
        else:
            p = self.pows
            self._dcoef = ((0, p, p[0] - 1.0), (0, p * (p - 1.0), p[0] - 2.0))
        self._rows_cache: dict[int, np.ndarray] = {}
        self._off_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._arange_cache: dict[int, np.ndarray] = {}
        self._c_col = self.c_alpha[:, None]

    def _arange(self, N: int) -> np.ndarray:
        a = self._arange_cache.get(N)
        if a is None:
            a = self._arange_cache[N] = np.arange(N)
        return a

    def _offsets(self, W: int, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = (W, N)
        got = self._off_cache.get(key)
        if got is None:
            off = self._rows(W) * 1e4  # rows apart: breakpoints are clipped to 1e3 for the search
            got = self._off_cache[key] = (off, (self.grid + off).ravel(), self._rows(W) * N)
        return got

    def _full_n(self, W: int, N: int) -> np.ndarray:
        return np.full(W, N)

    def _rows(self, W: int) -> np.ndarray:
        rows = self._rows_cache.get(W)
        if rows is None:
            rows = self._rows_cache[W] = np.arange(W)[:, None]
        return rows

    def _samples(self, alpha: np.ndarray, fy: np.ndarray, fz: np.ndarray):
        """Per-sample weights, observed magnitudes y, model constants and breakpoints (all (W, N))."""
        w = fz > _FZ_MIN  # False for nan too
        all_valid = bool(w.all() and np.isfinite(alpha.sum() + fy.sum()))
        if not all_valid:  # slow path only with bad samples
            w &= np.isfinite(alpha) & np.isfinite(fy) & np.isfinite(fz)
            alpha = np.where(w, alpha, 0.0)
            fy = np.where(w, fy, 0.0)
            fz = np.where(w, fz, 1.0)
        t = np.tan(alpha)
        y = -np.sign(t) * fy  # observed force magnitude in the model's direction
        c = self._c_col if self.c_alpha.size > 1 else self.c_alpha
        ct = np.maximum(c * np.abs(t), _CT_FLOOR)
        if self.model == "dugoff":
            bp = 2.0 * ct / fz  # saturated (quadratic in mu) while mu < bp, else linear |F| = C t
            return w, y, fz, ct, bp, fz * fz / (4.0 * ct)
        bp = ct / (3.0 * fz)  # k: sliding (|F| = mu Fz) while mu <= k
        return w, y, fz, ct, bp, None

    def _mag_d1(self, mu: np.ndarray, y, fz, ct, bp, q):
        """Per-sample |F| and d|F|/dmu at mu (W, 1)."""
        if self.model == "dugoff":
            sat = mu < bp
            mag = np.where(sat, (fz - q * mu) * mu, ct)
            d1 = np.where(sat, fz - 2.0 * q * mu, 0.0)
            return mag, d1
        slide = mu <= bp
        inv = 1.0 / mu
        k2fz = bp * bp * fz
        mag = np.where(slide, mu * fz, ct - (3.0 * k2fz - k2fz * bp * inv) * inv)
        d1 = np.where(slide, fz, (3.0 * k2fz - 2.0 * k2fz * bp * inv) * inv * inv)
        return mag, d1

    def objective(self, mu: np.ndarray, alpha: np.ndarray, fy: np.ndarray, fz: np.ndarray) -> np.ndarray:
        """J(mu) per wheel for mu (W,), summed sample by sample (independent of the piecewise polynomials)."""
        w, y, fz_, ct, bp, q = self._samples(np.asarray(alpha, float), np.asarray(fy, float), np.asarray(fz, float))
        mag, _ = self._mag_d1(np.asarray(mu, dtype=float)[:, None], y, fz_, ct, bp, q)
        r = mag - y
        return np.sum(w * r * r, axis=1)

    def _piece_coefficients(self, w, y, fz, ct, q, bp, order):
        """Polynomial coefficients (W, N+1, P) of J on each piece, over self.pows (ascending powers).

        Piece j (0..N) lies between sorted breakpoints j-1 and j: samples 0..j-1 (sorted by breakpoint) are past
        their breakpoint, samples j..N-1 before it (Dugoff: saturated; Brush: sliding).
        """
        dug = self.model == "dugoff"
        stacked = np.stack((w, y, fz, ct, bp, q) if dug else (w, y, fz, ct, bp))
        srt = stacked[:, self._rows(order.shape[0]), order]  # one gather for all per-sample arrays
        wf, y, fz, ct, bps = srt[0], srt[1], srt[2], srt[3], srt[4]
        W, N = y.shape
        P = self.pows.size
        pc = np.empty((W, N + 1, P))
        c0 = ct - y
        if dug:
            q = srt[5]
            # (Fz mu - q mu^2 - y)^2 = y^2 - 2 Fz y mu + (Fz^2 + 2 q y) mu^2 - 2 Fz q mu^3 + q^2 mu^4; a sample whose
            # breakpoint is below mu_min never saturates in range: its quartic (huge for alpha ~ 0) is left out
            wa = wf * (bps > self.mu_min)
            wy = wa * y
            wfz = wa * fz
            above = np.empty((W, N, 5))
            np.multiply(wy, y, out=above[..., 0])
            np.multiply(wfz, -2.0 * y, out=above[..., 1])
            np.multiply(wfz, fz, out=above[..., 2])
            above[..., 2] += 2.0 * q * wy
            np.multiply(wfz, -2.0 * q, out=above[..., 3])
            np.multiply(wa * q, q, out=above[..., 4])
            # suffix sums over samples j..N-1 (a cumsum of the reversed samples, written reversed into pieces)
            np.cumsum(above[:, ::-1], axis=1, out=pc[:, N - 1 :: -1])
            pc[:, N] = 0.0
            # linear samples past their breakpoint: (C t - y)^2 at power 0, prefix sums
            pc[:, 1:, 0] += np.cumsum(wf * c0 * c0, axis=1)
        else:
            # sliding: (Fz mu - y)^2 (powers 0..2); past k: (c0 - P v + Q v^2)^2 with v = 1/mu, c0 = C t - y,
            # P = 3 k^2 Fz, Q = k^3 Fz (powers -4..0). Column i holds power i - 4.
            wb = wf * (bps < self.mu_max)  # samples sliding over the whole range need no Laurent part
            k2fz = bps * bps * fz
            Pc = 3.0 * k2fz
            Qc = k2fz * bps
            wc0 = wb * c0
            wQ = wb * Qc
            below = np.empty((W, N, 5))
            np.multiply(wQ, Qc, out=below[..., 0])
            np.multiply(wQ, -2.0 * Pc, out=below[..., 1])
            np.multiply(wb * Pc, Pc, out=below[..., 2])
            below[..., 2] += 2.0 * wc0 * Qc
            np.multiply(wc0, -2.0 * Pc, out=below[..., 3])
            np.multiply(wc0, c0, out=below[..., 4])
            pc[:, 0, :5] = 0.0
            np.cumsum(below, axis=1, out=pc[:, 1:, :5])
            pc[:, :, 5:] = 0.0
            wy = wf * y
            above = np.empty((W, N, 3))
            np.multiply(wy, y, out=above[..., 0])
            np.multiply(wy, -2.0 * fz, out=above[..., 1])
            np.multiply(wf * fz, fz, out=above[..., 2])
            pc[:, :N, 4:] += np.cumsum(above[:, ::-1], axis=1)[:, ::-1]
        return pc, bps

    def _peval(self, coef: np.ndarray, x: np.ndarray, pmin: float) -> np.ndarray:
        """sum_i coef[..., i] x^(pmin + i), by Horner."""
        r = coef[..., -1] * x + coef[..., -2]
        for i in range(coef.shape[-1] - 3, -1, -1):
            r *= x
            r += coef[..., i]
        if pmin == 0.0:
            return r
        if pmin == 1.0:
            return r * x
        return r * x**pmin

    def _polish(self, lo, hi, gends, c1, c2, p1, p2, mid) -> np.ndarray:
        """Bracketed Newton per interval (python floats); an interval without an interior minimum gives its mid."""
        out = []
        tol = self.tol_mu
        for j, (a, b) in enumerate(zip(lo, hi)):
            ga, gb = gends[j]
            if not (ga < 0.0 < gb):
                out.append(mid[j])
                continue
            k1 = c1[j][::-1]
            k2 = c2[j][::-1]
            x = a - ga * (b - a) / (gb - ga)  # regula falsi start
            for _ in range(self.max_iter):
                g1 = 0.0
                for cc in k1:
                    g1 = g1 * x + cc
                g2 = 0.0
                for cc in k2:
                    g2 = g2 * x + cc
                if p1:
                    g1 *= x**p1
                    g2 *= x**p2
                if g1 > 0.0:
                    b = x
                else:
                    a = x
                xn = x - g1 / g2 if g2 > 0.0 else -1.0
                if not a <= xn <= b:
                    xn = 0.5 * (a + b)
                done = abs(xn - x) < tol
                x = xn
                if done:
                    break
            out.append(x)
        return np.array(out)

    def fit(self, alpha: np.ndarray, fy: np.ndarray, fz: np.ndarray, samples=None) -> NlsFit:
        """Fit mu per wheel over (W, N) windows. Non-finite samples and Fz <= 1 N are left out; a wheel with fewer
        than 3 usable samples gets mu = nan. `samples`: `prepare(alpha, fy, fz)` if already at hand. Afterwards
        `grid_j` holds J (W, G) at the points of `grid`."""
        if samples is None:
            alpha = np.asarray(alpha, dtype=float)
            fy = np.asarray(fy, dtype=float)
            fz = np.asarray(fz, dtype=float)
            samples = self._samples(alpha, fy, fz)
        w, y, fzs, ct, bp, q = samples
        W, N = y.shape
        rows = self._rows(W)
        order = np.argsort(bp, axis=1)
        pc, bps = self._piece_coefficients(w, y, fzs, ct, q, bp, order)
        pmin = float(self.pows[0])
        # candidates: every breakpoint (in its own piece; J is continuous there) and the grid
        grid = self.grid
        G = grid.size
        cand = np.empty((W, N + G))
        cand[:, :N] = bps
        cand[:, N:] = grid
        piece = np.empty((W, N + G), dtype=np.intp)
        piece[:, :N] = self._arange(N)
        # grid pieces: number of breakpoints below each grid point, one searchsorted over rows offset apart
        off, grid_off, row_n = self._offsets(W, N)
        flat = (np.minimum(bps, 1e3) + off).ravel()
        piece[:, N:] = np.searchsorted(flat, grid_off).reshape(W, G) - row_n
        inrange = (cand >= self.mu_min) & (cand <= self.mu_max)
        cpos = np.where(inrange, cand, 1.0)
        jc = self._peval(pc[rows, piece], cpos, pmin)
        jc[~inrange] = np.inf
        self.grid_j = jc[:, N:]
        # ties (J_TIE_REL) go to the smallest mu: in a flat region (no sample saturated: J does not depend on mu)
        # that is the smallest mu consistent with the data, the largest breakpoint, which is also what the warm
        # start's flat rule gives (_flat_mu)
        tol = J_TIE_REL * (y * y).sum(axis=1, keepdims=True)
        ib = np.where(jc <= jc.min(axis=1, keepdims=True) + tol, cand, np.inf).argmin(axis=1)[:, None]
        cstar = cand[rows, ib]  # (W, 1)
        jstar = jc[rows, ib]
        left = np.where(inrange & (cand < cstar), cand, -np.inf).max(axis=1, keepdims=True)
        right = np.where(inrange & (cand > cstar), cand, np.inf).min(axis=1, keepdims=True)
        left = np.maximum(left, self.mu_min)
        right = np.minimum(right, self.mu_max)
        # polish: Newton on the two pieces [left, c*] and [c*, right], (W, 2), only where J' changes sign from
        # - to + inside (tested just inside the ends: J' vanishes at a breakpoint, F being C1 with dF/dmu = 0)
        lo = np.concatenate([left, cstar], axis=1)
        hi = np.concatenate([cstar, right], axis=1)
        mid = 0.5 * (lo + hi)
        pidx = np.searchsorted(flat, (mid + off).ravel()).reshape(W, 2) - row_n
        c = pc[rows, pidx]  # (W, 2, P)
        (s1, f1, p1), (s2, f2, p2) = self._dcoef
        c1 = c[..., s1:] * f1  # J' and J'' as polynomials (zero terms dropped)
        c2 = c[..., s2:] * f2
        eps = 1e-7 * (hi - lo)
        ends = np.stack([lo + eps, hi - eps], axis=-1)  # (W, 2, 2)
        gends = self._peval(c1[:, :, None, :], ends, p1)
        # Newton on J' = 0 in each interval where J' goes from - to + inside, safeguarded by the bracket
        # (bisection where J'' <= 0 or the step leaves it); 2-4 iterations from the regula-falsi start to 1e-8.
        # Written with python floats: these are at most 2 W tiny 1-D problems, where numpy's per-call cost
        # (~1 us per op on (W, 2) arrays, ~25 ops per iteration) would dominate.
        x = self._polish(
            lo.ravel().tolist(),
            hi.ravel().tolist(),
            gends.reshape(-1, 2).tolist(),
            c1.reshape(2 * W, -1).tolist(),
            c2.reshape(2 * W, -1).tolist(),
            p1,
            p2,
            mid.ravel().tolist(),
        ).reshape(W, 2)
        jx = self._peval(c, x, pmin)
        k = jx.argmin(axis=1)[:, None]
        # ties keep the candidate (see above)
        better = jx[rows, k] < jstar - tol
        mu = np.where(better, x[rows, k], cstar)[:, 0]
        return self._finish(mu, w, y, fzs, ct, bp, q)

    def _finish(self, mu, w, y, fzs, ct, bp, q) -> NlsFit:
        """The fit at mu (W,): residual and information sample by sample (no cancellation), mu_std, n."""
        W, N = y.shape
        mag, d1 = self._mag_d1(mu[:, None], y, fzs, ct, bp, q)
        res = mag - y
        if w.all():
            n = self._full_n(W, N)
        else:
            res[~w] = 0.0
            d1[~w] = 0.0
            n = np.count_nonzero(w, axis=1)
        j = (res * res).sum(axis=1)
        info = (d1 * d1).sum(axis=1)
        nf = np.maximum(n, 1.0)
        rms = np.sqrt(j / nf)
        # standard error of mu: sigma^2 / sum (dF/dmu)^2, sigma^2 = J / (n - 1); inf when nothing depends on mu
        mu_std = np.sqrt(j / np.maximum(nf - 1.0, 1.0) / np.maximum(info, 1e-300))
        mu_std[info <= 0] = np.inf
        bad = n < 3
        if bad.any():
            mu[bad] = np.nan
            rms[n == 0] = np.nan
        return NlsFit(mu=mu, residual_rms=rms, n=n, mu_std=mu_std)

    def prepare(self, alpha: np.ndarray, fy: np.ndarray, fz: np.ndarray):
        """The per-sample quantities of (W, N) windows for `refine` and `grid_residuals`: (w, y, fz, ct, bp, q).

        None of them shares memory with the inputs (the caller's windows may be views of a ring that moves on)."""
        w, y, fzs, ct, bp, q = self._samples(alpha, fy, fz)
        if fzs is fz:
            fzs = fzs.copy()
        return w, y, fzs, ct, bp, q

    def grid_residuals(self, samples) -> np.ndarray:
        """Every sample's squared residual (W, N, G) at each mu of `grid` (0 where unusable); Dugoff."""
        w, y, fzs, ct, bp, q = (a[..., None] for a in samples)
        g = self.grid
        r = np.where(g < bp, (fzs - q * g) * g, ct)
        r -= y
        r *= r
        r *= w
        return r

    def refine(
        self, samples, mu_start: list[float], need: list[bool]
    ) -> tuple[NlsFit, list[float], list[float], list[bool]] | None:
        """Warm start: Newton on J from mu_start (W,), the previous cycle's minimiser, on the polynomial piece of
        J that contains it (samples: from `prepare`). Returns the fit, J at its mu per wheel (nan where not
        needed), sum y^2 per wheel and the wheels fitted by the flat rule (`refine_sums`), or None: the caller then
        runs `fit`, the global search (the reference and the fallback). Whether the local minimum is the global
        one is the caller's check (NlsEstimator: against J on a grid).

        None unless, for every wheel with need[i]: Newton converged (|step| < tol_mu) to a strict interior minimum
        (J'' > 0, mu_min < mu < mu_max) within WARM_MAX_JUMP of mu_start, in the piece of its own saturation set
        (re-pieced at most once), or the flat rule applies within WARM_MAX_JUMP of mu_start. Dugoff only (None for
        Brush), and only for windows where every sample is usable. Wheels without need[i] get mu = nan.
        """
        if self.model != "dugoff":
            return None
        w, bp = samples[0], samples[4]
        if not w.all():
            return None
        return self.refine_sums(self.products(samples), bp, mu_start, need)

    def products(self, samples) -> np.ndarray:
        """Per-sample products (W, N, 7) for the polynomial sums of r^2 on a piece (Dugoff): saturated
        (Fz mu - q mu^2 - y)^2 needs y^2, Fz y, Fz^2, q y, Fz q, q^2; linear (C t - y)^2."""
        _, y, fzs, ct, _, q = samples
        W, N = y.shape
        V = np.empty((4, W, N))  # built as V[I] * V[J]: 3 numpy calls instead of 9
        V[0] = y
        V[1] = fzs
        V[2] = q
        np.subtract(ct, y, out=V[3])
        return (V[_PROD_I] * V[_PROD_J]).transpose(1, 2, 0)

    def refine_sums(
        self, prod: np.ndarray, bp: np.ndarray, mu_start: list[float], need: list[bool]
    ) -> tuple[NlsFit, list[float], list[float], list[bool]] | None:
        """`refine` from the per-sample products (W, N, 7, see `products`) and breakpoints (W, N) of the window's
        samples, in any order (only their sums enter). Returns the fit, J at its mu, sum y^2 and, per wheel, whether
        its mu is the flat rule's (below).

        Flat rule: a wheel with no sample saturated at mu_start has J = sum (C t - y)^2 for every mu from its
        largest breakpoint up (the data cannot tell mu there). Its fit is that breakpoint (the smallest mu
        consistent with the data, as `fit` breaks ties), or mu_min when every breakpoint lies below it, if J rises
        to the left of it: the last sample to saturate lies above its linear force, J'' = 4 q (y - C t) > 0."""
        W, N = bp.shape
        mu_lo, mu_hi, tol = self.mu_min, self.mu_max, self.tol_mu
        x = list(mu_start)
        jx = [math.nan] * W
        flat = [False] * W
        todo = [i for i in range(W) if need[i]]
        sel = np.empty((W, 2, N))
        for _pass in range(2):
            sat = bp > np.array(x)[:, None]  # saturated at x (mu < bp): the piece of J containing x
            sel[:, 0] = sat
            np.logical_not(sat, out=sel[:, 1])
            coef = np.matmul(sel, prod).tolist()  # (W, 2, 7): [saturated sums, linear sums]
            nsat = sat.sum(axis=1).tolist() if _pass == 0 else None
            left = []
            for i in todo:
                (k0, s_zy, s_zz, s_qy, s_zq, k4, _), l0 = coef[i][0], coef[i][1][6]
                if nsat is not None and nsat[i] == 0:  # the flat rule (docstring); in its own piece
                    xf = self._flat_mu(prod[i], bp[i], mu_start[i])
                    if xf is None:
                        return None
                    x[i], jx[i], flat[i] = xf, coef[i][0][6] + coef[i][1][6], True  # every sample linear there
                    continue
                k1, k2, k3 = -2.0 * s_zy, s_zz + 2.0 * s_qy, -2.0 * s_zq
                xi = x0 = x[i]
                ok = False
                for _ in range(self.max_iter):
                    g1 = k1 + xi * (2.0 * k2 + xi * (3.0 * k3 + 4.0 * k4 * xi))
                    g2 = 2.0 * k2 + xi * (6.0 * k3 + 12.0 * k4 * xi)
                    if not g2 > 0.0:
                        break
                    dx = g1 / g2
                    xi -= dx
                    if abs(dx) < tol:
                        ok = mu_lo < xi < mu_hi and abs(xi - mu_start[i]) < WARM_MAX_JUMP
                        break
                if not ok:
                    xf = self._flat_mu(prod[i], bp[i], mu_start[i])  # e.g. a sample just saturated at a flat mu
                    if xf is None:
                        return None
                    x[i], jx[i], flat[i] = xf, coef[i][0][6] + coef[i][1][6], True
                    continue
                x[i] = xi
                jx[i] = l0 + k0 + xi * (k1 + xi * (k2 + xi * (k3 + xi * k4)))
                if xi != x0:
                    left.append(i)
            if not left:
                break
            # the piece is right if no breakpoint lies between where it was taken and the solution
            sat_new = bp > np.array(x)[:, None]
            moved = (sat_new != sat).any(axis=1).tolist()
            todo = [i for i in left if moved[i]]
            if not todo:
                break
        else:
            return None
        # J and the information sum (dF/dmu)^2 at the solution from the piece's sums (python floats): the per-sample
        # evaluation of `_finish` costs ~40 us more for four wheels (measured); the expanded sums lose ~1e-16 of
        # sum y^2 to rounding, far below the residual of any real window (J is clamped at 0 for noise-free data)
        mu_l = [math.nan] * W
        rms_l = [math.nan] * W
        std_l = [math.nan] * W
        nf = float(N)
        for i in range(W):
            if not need[i]:
                continue
            (_, _, s_zz, _, s_zq, s_qq, _) = coef[i][0]
            xi = x[i]
            j = max(jx[i], 0.0)
            # sum over saturated samples of (Fz - 2 q mu)^2 (none at a flat wheel's mu)
            info = 0.0 if flat[i] else s_zz + xi * (-4.0 * s_zq + 4.0 * s_qq * xi)
            mu_l[i] = xi
            rms_l[i] = math.sqrt(j / nf)
            std_l[i] = math.sqrt(j / max(nf - 1.0, 1.0) / info) if info > 0.0 else math.inf
        fit = NlsFit(mu=np.array(mu_l), residual_rms=np.array(rms_l), n=self._full_n(W, N), mu_std=np.array(std_l))
        return fit, jx, [c[0][0] + c[1][0] for c in coef], flat

    def _flat_mu(self, prod: np.ndarray, bp: np.ndarray, mu_start: float) -> float | None:
        """The flat rule's mu for one wheel (prod (N, 7), bp (N,); see `refine_sums`), or None where it does not
        apply: J falls to the left of the largest breakpoint, or the result is WARM_MAX_JUMP or more from mu_start."""
        k = int(bp.argmax())
        top = float(bp[k])
        if top > self.mu_min and not prod[k, 1] > 0.5 * prod[k, 2] * top:  # y > C t = Fz bp / 2 (Fz y vs Fz^2 bp/2)
            return None
        xi = max(top, self.mu_min)
        return xi if abs(xi - mu_start) < WARM_MAX_JUMP else None


class NlsEstimator:
    """The paper's NLS estimator per wheel: mu0 until the slip angle first exceeds alpha_thres, then a fit every
    cycle on the sliding window; while the window holds no sample above alpha_thres the last fit is held (the
    linear region does not identify mu).

    ``step(alpha_win, fy_win, fz_win, alpha_now)`` takes (W, N) windows (oldest first) and the current (W,) slip
    angle, and returns the current NlsFit (mu held / mu0 where not fitting; residual nan there).
    """

    def __init__(
        self,
        fitter: NlsFitter,
        alpha_threshold_rad: float,
        mu0: float = 0.5,
        n_wheels: int = 4,
        *,
        global_every: int = GLOBAL_EVERY,
    ) -> None:
        self.fitter = fitter
        self.alpha_threshold_rad = float(alpha_threshold_rad)
        self.mu0 = float(mu0)
        self.n_wheels = int(n_wheels)
        self.global_every = int(global_every)  # 1: the global search every cycle (no warm starts)
        self._use_warm = self.global_every > 1 and fitter.model == "dugoff"
        self._c_list = np.broadcast_to(fitter.c_alpha, (self.n_wheels,)).tolist()
        self.reset()

    def reset(self) -> None:
        w = self.n_wheels
        self.active = np.zeros(w, dtype=bool)
        self.mu = np.full(w, self.mu0)
        self.residual_rms = np.full(w, np.nan)
        self.mu_std = np.full(w, np.inf)
        self.n = np.zeros(w, dtype=int)
        self.fitted = np.zeros(w, dtype=bool)  # this cycle's value is a fresh fit
        self.warm_fits = 0  # fits so far by warm start / by the global search
        self.global_fits = 0
        self.cold_start()

    def cold_start(self) -> None:
        """The next fit is a global search (the windows no longer continue the last fitted ones)."""
        self._since_global = self.global_every
        self._prev = None  # last call's windows (alpha, fy, fz), to recognise a one-sample shift
        # the window's samples for the warm start, in a ring (slot order; the oldest at _ring_pos): per-sample
        # products (W, N, 7) and quantities (5, W, N: y, Fz, C t, breakpoint, q); rebuilt by every global search,
        # moved on by one sample per warm cycle; _jgrid (W, G) is J on the grid
        self._ring_ok = False
        self._ring_pos = 0

    def _rebuild(self, smp) -> None:
        """The ring from the whole window (after a global search); not usable with an unusable sample in it."""
        fitter = self.fitter
        if not smp[0].all():
            self._ring_ok = False
            return
        self._ring_prod = np.ascontiguousarray(fitter.products(smp))
        self._ring_q = np.array(smp[1:6])  # (5, W, N): y, Fz, C t, breakpoint, q
        self._ring_pos = 0
        self._ring_ok = True

    def _track(self, alpha_win: np.ndarray, fy_win: np.ndarray, fz_win: np.ndarray) -> bool:
        """Whether the windows are the last call's moved by one sample; keeps the check grid's residuals of the
        samples in the window in step (the entering sample's row replaces the leaving one's)."""
        if not self._use_warm:
            return False
        prev = self._prev
        shifted = (
            prev is not None
            and prev[0].shape == alpha_win.shape
            and bool((alpha_win[:, :-1] == prev[0][:, 1:]).all())
            and bool((fy_win[:, :-1] == prev[1][:, 1:]).all())
            and bool((fz_win[:, :-1] == prev[2][:, 1:]).all())
        )
        if prev is None or prev[0].shape != alpha_win.shape:
            self._prev = prev = (alpha_win.copy(), fy_win.copy(), fz_win.copy())
        else:
            np.copyto(prev[0], alpha_win)
            np.copyto(prev[1], fy_win)
            np.copyto(prev[2], fz_win)
        if not shifted:
            self._ring_ok = False
        return shifted

    def _warm(self, alpha_win: np.ndarray, fy_win: np.ndarray, fz_win: np.ndarray, need: list[bool]) -> NlsFit | None:
        """The warm-started fit if, for every needed wheel, its J is below J at every point of the grid (else a better
        basin may exist elsewhere: the minimum has jumped, the global search takes over).

        Only the entering sample is computed (python floats, the same operations as NlsFitter._samples but
        math.tan for np.tan) and replaces the leaving one in the ring: the piece sums and J on the grid then cost
        one small matmul and two grid rows. Measured per warm NlsEstimator.step: ~65 us, against ~93 us
        recomputing the whole window and ~220 us for the global search (thread CPU, constant_steer_case1).
        """
        fitter = self.fitter
        W, N = self._ring_q.shape[1:]
        alphas, fys, fzs = alpha_win[:, -1].tolist(), fy_win[:, -1].tolist(), fz_win[:, -1].tolist()
        cs = self._c_list
        isfinite = math.isfinite
        prods = []
        col = [[0.0] * W for _ in range(5)]  # y, Fz, C t, breakpoint, q of the entering sample
        for i in range(W):
            a, f, z = alphas[i], fys[i], fzs[i]
            if not (z > _FZ_MIN and isfinite(a) and isfinite(f)):
                self._ring_ok = False  # an unusable sample: global searches until the window is clean again
                return None
            t = math.tan(a)
            y = -(1.0 if t > 0.0 else -1.0 if t < 0.0 else 0.0) * f
            ct = max(cs[i] * abs(t), _CT_FLOOR)
            bp = 2.0 * ct / z
            q = z * z / (4.0 * ct)
            c0 = ct - y
            prods.append((y * y, z * y, z * z, q * y, z * q, q * q, c0 * c0))
            col[0][i], col[1][i], col[2][i], col[3][i], col[4][i] = y, z, ct, bp, q
        # squared residuals on the grid of the leaving (its stored quantities) and the entering sample, in one pass;
        # recomputing the leaving one is cheaper overall than keeping every sample's row (41 us more per global
        # search, measured)
        pos = self._ring_pos
        ring_q = self._ring_q
        pair = np.empty((5, W, 2))
        pair[:, :, 0] = ring_q[:, :, pos]
        pair[:, :, 1] = col
        yy, zz, cc, bb, qq = pair[..., None]
        g = fitter.grid
        r = np.where(g < bb, (zz - qq * g) * g, cc)
        r -= yy
        r *= r
        jg = self._jgrid
        jg -= r[:, 0]
        jg += r[:, 1]
        ring_q[:, :, pos] = col
        self._ring_prod[:, pos] = prods
        self._ring_pos = (pos + 1) % N
        got = fitter.refine_sums(self._ring_prod, ring_q[3], self.mu.tolist(), need)
        if got is None:
            return None
        f, jx, ysq, flat = got
        jmin = jg.min(axis=1).tolist()
        for i, nd in enumerate(need):
            # better than every grid point by more than fit's tie tolerance (J_TIE_REL): otherwise the global search
            # may prefer a candidate; a flat wheel's J ties with the grid points above its breakpoint, so there no
            # grid point may be better beyond that tolerance
            tie = J_TIE_REL * ysq[i]
            if nd and not (jx[i] <= jmin[i] + tie if flat[i] else jx[i] < jmin[i] - tie):
                return None
        return f

    def step(
        self,
        alpha_win: np.ndarray,
        fy_win: np.ndarray,
        fz_win: np.ndarray,
        alpha_now: np.ndarray,
        excited: np.ndarray | None = None,
        shifted: bool | None = None,
    ) -> NlsFit:
        """One cycle. `excited` (W,) bool: the window holds |alpha| > alpha_thres (computed if None). `shifted`:
        the caller vouches that the windows are the last call's moved on by exactly one sample (the Estimator,
        which calls `cold_start` when its windows restart); None: compared here (~8 us).

        A wheel that was fitted in the previous call is warm-started from its last mu (`NlsFitter.refine`: the
        window moved one sample); the global search (`NlsFitter.fit`) runs when any fitted wheel was not fitted
        in the previous call, when a warm start is rejected, and at least every `global_every` calls.
        """
        thr = self.alpha_threshold_rad
        self.active |= np.abs(alpha_now) > thr
        if excited is None:
            excited = np.max(np.abs(alpha_win), axis=1) > thr
        do = self.active & excited
        prev = self.fitted
        self.fitted = do
        if shifted is None or not self._use_warm:
            shifted = self._track(alpha_win, fy_win, fz_win)
        else:
            self._prev = None  # (compare again if a later caller stops vouching)
            if not shifted:
                self._ring_ok = False
        if do.any():
            f = None
            if shifted and self._ring_ok and self._since_global < self.global_every:
                need = do.tolist()
                if all(p or not d for p, d in zip(prev.tolist(), need)):
                    f = self._warm(alpha_win, fy_win, fz_win, need)
            if f is None:
                if self._use_warm:  # J on the grid and the ring from scratch (drops the running sums' rounding)
                    smp = self.fitter.prepare(alpha_win, fy_win, fz_win)
                    f = self.fitter.fit(alpha_win, fy_win, fz_win, samples=smp)
                    self._jgrid = self.fitter.grid_j.copy()
                    self._rebuild(smp)
                else:
                    f = self.fitter.fit(alpha_win, fy_win, fz_win)
                self._since_global = 1
                self.global_fits += 1
            else:
                self._since_global += 1
                self.warm_fits += 1
            ok = do & np.isfinite(f.mu)
            if ok.all():
                self.mu, self.residual_rms, self.mu_std, self.n = f.mu, f.residual_rms, f.mu_std, f.n
            else:
                self.mu = np.where(ok, f.mu, self.mu)
                self.residual_rms = np.where(ok, f.residual_rms, self.residual_rms)
                self.mu_std = np.where(ok, f.mu_std, self.mu_std)
                self.n = np.where(ok, f.n, self.n)
            self.fitted = ok
        else:
            self._ring_ok = False  # the ring was not moved on with the windows
        # the state arrays are replaced each cycle, never written in place, so the result may share them
        return NlsFit(mu=self.mu, residual_rms=self.residual_rms, n=self.n, mu_std=self.mu_std)
