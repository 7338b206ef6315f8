"""Which mu each wheel publishes, with what status and confidence (DESIGN.md status value table).

Per wheel and cycle, in priority order:

- ``FAULT``: the force observer reported the cycle invalid or a force/slip value is non-finite. The last
  published mu is held; confidence 0.
- ``STALE_INPUT``: a required input (types.REQUIRED_INPUTS) is stale. The estimator holds (it does not step), and
  resumes by itself when the inputs return. The last mu is held, its confidence decays with the age.
- ``INIT``: the 0.5 s windows are (re)filling (at start, and after a long input gap resets the signal chain).
  mu0 (or the last held mu) is published, confidence decays / is 0.
- ``HOLD_LOW_EXCITATION``: before the wheel's slip angle has first exceeded alpha_thres (paper: mu0 is held), or
  after excitation is lost (no sample above alpha_thres in the window): the last value is held, its confidence
  decaying as exp(-age / hold_tau_s).
- ``NLS_FALLBACK``: the TDNN has no finite output, its inputs left the training domain (window-wise: a sample
  of the wheel's or its axle partner's window beyond an input's training range by more than that input's
  `domain_margin_*`, in widths of the range; the card's margins are chosen on validation runs), or it has
  disagreed with the NLS by more than `disagree_threshold` for `disagree_cycles` (hysteresis: the counter runs
  down while they agree). The NLS mu is published. A fresh NLS value below `mu_trained_min - low_mu_margin`
  with the TDNN above it counts as a disagreement whatever the threshold: the net was trained on roads of mu >=
  `mu_trained_min` (the model card's, 0.3) and cannot answer below (ice, packed snow). There it reads 0.2-0.3,
  too high, while the NLS fit of a tire at its limit is about Fy/Fz (docs/evaluation.md, "Shipped at stop
  22"). Once in that fallback, a window too weak for a clean fit (its largest |Fy/Fz| below the same bound) holds
  the counter rather than running it down, as at the zero crossings of a sine on ice.
- ``TDNN``: otherwise.

Confidence (0..1) of a fresh estimate is the product of three factors, each in (0, 1]:

- excitation: |alpha| / alpha_peak, with alpha_peak = atan(3 mu Fz / C_alpha), the slip angle at which the
  Brush tire saturates for the current estimate (the paper: estimates are reliable only near saturation);
- identifiability: 1 / (1 + (mu_std / fit_std_ref)^2), mu_std being the NLS standard error of mu from the
  window's residual and curvature (large when the window holds no saturated samples or the fit is poor);
- agreement (TDNN published): 1 / (1 + (|mu_tdnn - mu_nls| / agree_ref)^2); in NLS_FALLBACK a fixed factor
  `fallback_factor` (the NLS carries its tire model's bias). A TDNN estimate for a car outside the net's training
  range (the mass the observer weighs, against the model card's `input_ranges.mass_scale`), or from a net trained
  for another car's data sheet (the card's `data.vehicle.digest`), gets `fallback_factor` on top: the net and the
  NLS then read the same forces of a car unlike the one the net learned, and can agree and be wrong together.

While a value is held, confidence = (confidence when it was last estimated) * exp(-age_s / hold_tau_s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from trfcd.estimation.types import CYCLE_S, Status

MU_PUBLISH_MAX = 2.0  # the DBC range of TRFC_*.mu
# The low-mu check takes an NLS mu only if it is at least this share of the window's largest |Fy/Fz|, and only if
# the fit's residual RMS is at most LOW_MU_RESIDUAL_SHARE of the force mu Fz it fits. p10-p90 over the cycles
# where the NLS reads under 0.25 and the TDNN higher (`benchmarks/low_mu.py [--held-out]`; docs/evaluation.md,
# "Shipped at stop 22"): glare ice 0.99-1.02 and 0.006-0.028, packed snow 1.07-1.18 and 0.007-0.097; bad fits on
# held-out roads of mu 0.30-0.34 driven on tires whose stiffness falls with mu, 0.67-1.07 and 0.07-0.37.
LOW_MU_FIT_RATIO = 0.85
LOW_MU_RESIDUAL_SHARE = 0.15
DOMAIN_INPUTS = ("fy_fz", "alpha", "fz")  # the inputs whose training range the domain check holds a window to


@dataclass(frozen=True)
class ArbiterParams:
    """Arbiter tuning (defaults are conservative; the training engineer sets them from data)."""

    disagree_threshold: float = 0.15  # |mu_tdnn - mu_nls| beyond which the two disagree
    disagree_cycles: int = 50  # consecutive disagreeing cycles (0.5 s) before NLS_FALLBACK
    hold_tau_s: float = 2.0  # confidence decay time constant while holding
    fit_std_ref: float = 0.05  # mu standard error at which the identifiability factor is 0.5
    agree_ref: float = 0.10  # |mu_tdnn - mu_nls| at which the agreement factor is 0.5
    fallback_factor: float = 0.6  # confidence factor of an NLS_FALLBACK estimate
    # tolerated excursion of each TDNN input outside its training range, as a fraction of the range's width
    # (DOMAIN_INPUTS: the window's Fy/Fz, its slip angle and the load); `trfcd train` chooses them from data
    domain_margin_fy_fz: float = 0.05
    domain_margin_alpha: float = 0.05
    domain_margin_fz: float = 0.05
    mu_trained_min: float = 0.0  # the lowest road mu the net was trained on (the card's); 0: no low-mu check
    low_mu_margin: float = 0.05  # an NLS mu this far below mu_trained_min is outside what the net can answer

    def validate(self) -> list[tuple[str, str]]:
        out = []
        for name in ("disagree_threshold", "hold_tau_s", "fit_std_ref", "agree_ref"):
            if not getattr(self, name) > 0:
                out.append((name, f"must be > 0, got {getattr(self, name)!r}"))
        if self.disagree_cycles < 1:
            out.append(("disagree_cycles", f"must be >= 1, got {self.disagree_cycles}"))
        if not 0 < self.fallback_factor <= 1:
            out.append(("fallback_factor", f"must be within (0, 1], got {self.fallback_factor}"))
        for name in (*(f"domain_margin_{k}" for k in DOMAIN_INPUTS), "mu_trained_min", "low_mu_margin"):
            if not getattr(self, name) >= 0:
                out.append((name, f"must be >= 0, got {getattr(self, name)!r}"))
        return out


class Arbiter:
    """Per-wheel decision state (explicit, reset()-able). Arrays are (4,) in WHEELS order."""

    def __init__(
        self,
        c_alpha_n_rad: np.ndarray,
        alpha_threshold_rad: float,
        mu0: float = 0.5,
        params: ArbiterParams | None = None,
        n_wheels: int = 4,
    ) -> None:
        self.params = params or ArbiterParams()
        self.c_alpha = np.asarray(c_alpha_n_rad, dtype=float)
        self.alpha_threshold_rad = float(alpha_threshold_rad)
        self.mu0 = float(mu0)
        self.n_wheels = int(n_wheels)
        self._decay_per_cycle = float(np.exp(-CYCLE_S / self.params.hold_tau_s))
        self.reset()

    def reset(self) -> None:
        w = self.n_wheels
        self.active = np.zeros(w, dtype=bool)  # slip angle has exceeded alpha_thres at least once
        self.mu = np.full(w, self.mu0)  # the published value (held when not estimating)
        self.confidence = np.zeros(w)
        self.status = np.full(w, int(Status.INIT), dtype=np.int64)
        self.disagree = np.zeros(w, dtype=np.int64)  # hysteresis counter, 0..disagree_cycles
        self.fallback_disagree = np.zeros(w, dtype=bool)

    def _hold(self, status: Status, confidence: np.ndarray | float | None = None) -> None:
        self.status[:] = int(status)
        if confidence is None:
            self.confidence *= self._decay_per_cycle
        else:
            self.confidence[:] = confidence

    def fault(self) -> None:
        """A cycle without usable forces: hold mu, confidence 0, FAULT."""
        self._hold(Status.FAULT, 0.0)

    def stale(self) -> None:
        """A cycle with a stale required input: hold mu, confidence decays, STALE_INPUT."""
        self._hold(Status.STALE_INPUT)

    def init(self) -> None:
        """The windows are refilling: hold mu, confidence decays, INIT."""
        self._hold(Status.INIT)

    def step(
        self,
        alpha_now: np.ndarray,
        fz_now: np.ndarray,
        excited: np.ndarray,
        mu_tdnn: np.ndarray,
        tdnn_in_domain: np.ndarray,
        mu_nls: np.ndarray,
        nls_fresh: np.ndarray,
        nls_mu_std: np.ndarray,
        car_in_domain: bool = True,
        fyfz_max: np.ndarray | None = None,
        nls_residual_n: np.ndarray | None = None,
    ) -> None:
        """One estimating cycle (windows full, forces valid). Updates .mu, .status, .confidence in place.

        alpha_now, fz_now: filtered current slip (rad) and load (N); excited: the window holds |alpha| >
        alpha_thres; mu_tdnn: the net's output (nan if none); tdnn_in_domain: the whole window lies inside the
        training domain; mu_nls / nls_fresh / nls_mu_std: the NLS value, whether it was fitted this cycle, and its
        standard error; car_in_domain: the car the observer weighs is one the net was trained on (else a TDNN
        estimate's confidence is scaled by fallback_factor, as an NLS_FALLBACK one's); fyfz_max: the largest
        |Fy/Fz| of each wheel's window, and nls_residual_n: the NLS fit's residual RMS (N), for the low-mu check
        (either None: no check). An NLS mu below the window's force ratio is a bad fit, since no tire carries more
        than mu Fz, and so is one whose residual is a large share of the force mu Fz it fits.
        """
        # Per wheel in python floats: four wheels of scalar logic cost less than ~40 numpy calls on (4,) arrays.
        p = self.params
        thr = self.alpha_threshold_rad
        mu_low = p.mu_trained_min - p.low_mu_margin  # an NLS value below it: the road is below the net's range
        decay = self._decay_per_cycle
        active = self.active
        mu_out = self.mu.tolist()
        conf_out = self.confidence.tolist()
        dis_out = self.disagree.tolist()
        fb_out = self.fallback_disagree.tolist()
        status_out = [int(Status.HOLD_LOW_EXCITATION)] * self.n_wheels
        rows = zip(
            alpha_now.tolist(),
            fz_now.tolist(),
            np.asarray(excited).tolist(),
            np.asarray(mu_tdnn, dtype=float).tolist(),
            np.asarray(tdnn_in_domain).tolist(),
            np.asarray(mu_nls, dtype=float).tolist(),
            np.asarray(nls_fresh).tolist(),
            np.asarray(nls_mu_std, dtype=float).tolist(),
            self.c_alpha.tolist(),
            [math.inf] * self.n_wheels if fyfz_max is None else np.asarray(fyfz_max, dtype=float).tolist(),
            [math.inf] * self.n_wheels if nls_residual_n is None else np.asarray(nls_residual_n, dtype=float).tolist(),
        )
        for i, (a, fz, exc, mt, dom, mn, fresh, std, ca, fmax, res) in enumerate(rows):
            if abs(a) > thr:
                active[i] = True
            if not (active[i] and exc):
                conf_out[i] *= decay  # HOLD_LOW_EXCITATION: hold the last value
                continue
            tdnn_ok = math.isfinite(mt)
            nls_ok = bool(fresh) and math.isfinite(mn)
            diff = abs(mt - mn) if tdnn_ok and nls_ok else math.nan
            if tdnn_ok and nls_ok:  # persistent disagreement, with hysteresis
                # the road is below the net's range: the NLS says so, consistently with the window's largest force
                low = mn < mu_low and mt > mn
                clean = low and mn >= LOW_MU_FIT_RATIO * fmax and res <= LOW_MU_RESIDUAL_SHARE * mn * fz
                step = 1 if diff > p.disagree_threshold or clean else -1
                if step < 0 and low and fb_out[i] and fmax < mu_low:
                    step = 0  # in the fallback, a window too weak for a clean fit keeps the counter where it is
                d = dis_out[i] + step
                d = min(max(d, 0), p.disagree_cycles)
                dis_out[i] = d
                if d >= p.disagree_cycles:
                    fb_out[i] = True
                elif d == 0:
                    fb_out[i] = False
            use_nls = not tdnn_ok or not dom or fb_out[i]
            if not use_nls:
                new, status = mt, Status.TDNN
            elif nls_ok:
                new, status = mn, Status.NLS_FALLBACK
            else:  # NLS_FALLBACK without a fresh NLS value: hold
                status_out[i] = int(Status.NLS_FALLBACK)
                conf_out[i] *= decay
                continue
            new = min(max(new, 0.0), MU_PUBLISH_MAX)
            # confidence: excitation x identifiability x agreement (see the module doc)
            alpha_peak = math.atan(3.0 * max(new, 0.05) * max(fz, 0.0) / ca)
            c_exc = min(abs(a) / alpha_peak, 1.0) if alpha_peak > 0 else 0.0
            c_fit = 1.0 / (1.0 + (std / p.fit_std_ref) ** 2) if nls_ok and math.isfinite(std) else 0.0
            if status == Status.TDNN:
                c_agree = 1.0 / (1.0 + (diff / p.agree_ref) ** 2) if nls_ok else 0.0
                if not car_in_domain:
                    c_agree *= p.fallback_factor
            else:
                c_agree = p.fallback_factor
            conf = c_exc * c_fit * c_agree
            mu_out[i] = new
            conf_out[i] = conf if math.isfinite(conf) else 0.0
            status_out[i] = int(status)
        self.mu = np.array(mu_out)
        self.confidence = np.array(conf_out)
        self.disagree = np.array(dis_out, dtype=np.int64)
        self.fallback_disagree = np.array(fb_out, dtype=bool)
        self.status = np.array(status_out, dtype=np.int64)
