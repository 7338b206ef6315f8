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
- ``NLS_FALLBACK``: the TDNN has no finite output, its inputs left the training domain (window-wise), or it has
  disagreed with the NLS by more than `disagree_threshold` for `disagree_cycles` (hysteresis: the counter runs
  down while they agree). The NLS mu is published.
- ``TDNN``: otherwise.

Confidence (0..1) of a fresh estimate is the product of three factors, each in (0, 1]:

- excitation: |alpha| / alpha_peak, with alpha_peak = atan(3 mu Fz / C_alpha), the slip angle at which the
  Brush tire saturates for the current estimate (the paper: estimates are reliable only near saturation);
- identifiability: 1 / (1 + (mu_std / fit_std_ref)^2), mu_std being the NLS standard error of mu from the
  window's residual and curvature (large when the window holds no saturated samples or the fit is poor);
- agreement (TDNN published): 1 / (1 + (|mu_tdnn - mu_nls| / agree_ref)^2); in NLS_FALLBACK a fixed factor
  `fallback_factor` (the NLS carries its tire model's bias).

While a value is held, confidence = (confidence when it was last estimated) * exp(-age_s / hold_tau_s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trfcd.estimation.types import CYCLE_S, Status

MU_PUBLISH_MAX = 2.0  # the DBC range of TRFC_*.mu


@dataclass(frozen=True)
class ArbiterParams:
    """Arbiter tuning (defaults are conservative; the training engineer sets them from data)."""

    disagree_threshold: float = 0.15  # |mu_tdnn - mu_nls| beyond which the two disagree
    disagree_cycles: int = 50  # consecutive disagreeing cycles (0.5 s) before NLS_FALLBACK
    hold_tau_s: float = 2.0  # confidence decay time constant while holding
    fit_std_ref: float = 0.05  # mu standard error at which the identifiability factor is 0.5
    agree_ref: float = 0.10  # |mu_tdnn - mu_nls| at which the agreement factor is 0.5
    fallback_factor: float = 0.6  # confidence factor of an NLS_FALLBACK estimate
    domain_margin: float = 0.05  # tolerated excursion outside the training range, as a fraction of its width

    def validate(self) -> list[tuple[str, str]]:
        out = []
        for name in ("disagree_threshold", "hold_tau_s", "fit_std_ref", "agree_ref"):
            if not getattr(self, name) > 0:
                out.append((name, f"must be > 0, got {getattr(self, name)!r}"))
        if self.disagree_cycles < 1:
            out.append(("disagree_cycles", f"must be >= 1, got {self.disagree_cycles}"))
        if not 0 < self.fallback_factor <= 1:
            out.append(("fallback_factor", f"must be within (0, 1], got {self.fallback_factor}"))
        if self.domain_margin < 0:
            out.append(("domain_margin", f"must be >= 0, got {self.domain_margin}"))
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
    ) -> None:
        """One estimating cycle (windows full, forces valid). Updates .mu, .status, .confidence in place.

        alpha_now, fz_now: filtered current slip (rad) and load (N); excited: the window holds |alpha| >
        alpha_thres; mu_tdnn: the net's output (nan if none); tdnn_in_domain: the whole window lies inside the
        training domain; mu_nls / nls_fresh / nls_mu_std: the NLS value, whether it was fitted this cycle, and its
        standard error.
        """
        p = self.params
        self.active |= np.abs(alpha_now) > self.alpha_threshold_rad
        estimating = self.active & excited
        tdnn_ok = np.isfinite(mu_tdnn)
        nls_ok = nls_fresh & np.isfinite(mu_nls)
        # persistent disagreement, with hysteresis
        diff = np.abs(mu_tdnn - mu_nls)
        both = estimating & tdnn_ok & nls_ok
        dis = both & (diff > p.disagree_threshold)
        self.disagree = np.clip(self.disagree + np.where(dis, 1, np.where(both, -1, 0)), 0, p.disagree_cycles)
        self.fallback_disagree = np.where(
            self.disagree >= p.disagree_cycles, True, np.where(self.disagree == 0, False, self.fallback_disagree)
        )
        use_nls = ~tdnn_ok | ~tdnn_in_domain | self.fallback_disagree
        tdnn_pub = estimating & ~use_nls
        nls_pub = estimating & use_nls & nls_ok
        new_mu = np.where(tdnn_pub, mu_tdnn, np.where(nls_pub, mu_nls, self.mu))
        new_mu = np.clip(new_mu, 0.0, MU_PUBLISH_MAX)
        # confidence factors
        with np.errstate(invalid="ignore", divide="ignore"):
            alpha_peak = np.arctan(3.0 * np.maximum(new_mu, 0.05) * np.maximum(fz_now, 0.0) / self.c_alpha)
            c_exc = np.clip(np.abs(alpha_now) / alpha_peak, 0.0, 1.0)
            c_fit = 1.0 / (1.0 + (nls_mu_std / p.fit_std_ref) ** 2)
            c_agree = 1.0 / (1.0 + (diff / p.agree_ref) ** 2)
        c_exc = np.where(np.isfinite(c_exc), c_exc, 0.0)
        c_fit = np.where(nls_ok & np.isfinite(c_fit), c_fit, 0.0)
        c_agree = np.where(np.isfinite(c_agree), c_agree, 0.0)
        conf_fresh = c_exc * c_fit * np.where(tdnn_pub, c_agree, p.fallback_factor)
        published = tdnn_pub | nls_pub
        self.confidence = np.where(published, conf_fresh, self.confidence * self._decay_per_cycle)
        self.mu = new_mu
        self.status = np.where(
            tdnn_pub,
            int(Status.TDNN),
            np.where(estimating & use_nls, int(Status.NLS_FALLBACK), int(Status.HOLD_LOW_EXCITATION)),
        ).astype(np.int64)
