"""The arbiter's TDNN/NLS disagreement threshold, chosen from data (issue 3, section 6).

The validation scenarios of the data recipe (never the test split, never the paper's scenarios) are simulated and
run through the full `Estimator` with the new model and the Dugoff NLS. Every call the estimator makes into its
arbiter is recorded; the arbiter's inputs do not depend on its own decisions, so the same cycles can be replayed
through fresh arbiters with other thresholds. The chosen threshold minimises the RMS error of the *published* mu
over the estimating cycles (status TDNN or NLS_FALLBACK) against the true mu; within 2 % of the best, the largest
threshold wins (fewer switches). "Never fall back on disagreement" is a candidate too, so the search can conclude
that the NLS does not help. The same replay then picks the confidence scales (fit_std_ref, agree_ref) under
which the confidence ranks the published error best (section 6: confidence must mean something).

The domain check's margins (how far each TDNN input, Fy/Fz, alpha and Fz, may leave its training range before a
wheel goes to the NLS) are chosen the same way: the estimator records how far each window reached outside
(`Estimator.domain_excursion`), and the replay applies other margins to it (`at_margins`, `_choose_margins`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.estimation.arbiter import DOMAIN_INPUTS
from trfcd.estimation.types import Status

log = logging.getLogger(__name__)

CANDIDATES = (0.05, 0.075, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)
# domain margins (ArbiterParams.domain_margin_*, in widths of each input's training range): per input, the smallest
# within 1 % of the best, so the check stays as tight as the data allows; 1.0 is the widest, so it always exists
MARGINS = (0.05, 0.1, 0.2, 0.3, 0.5, 1.0)
NEVER = 2.0  # larger than any |mu_tdnn - mu_nls| the DBC can carry: disagreement never triggers the fallback
ACTIVE = (int(Status.TDNN), int(Status.NLS_FALLBACK))


class _Recorder:
    """Wraps an Arbiter (or the fusion): forwards every call and keeps (method, args) for the replay, and the
    estimator cycle (0-based) of each call in `cycles` when given a `clock`."""

    METHODS = ("step", "fault", "stale", "init")

    def __init__(self, target: Any, clock: Any = None, methods: tuple[str, ...] = METHODS) -> None:
        self._arb = target
        self._clock = clock
        self._methods = methods
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.cycles: list[int] = []

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._arb, name)
        if name in self._methods:

            def wrapped(*args: Any) -> Any:
                self.calls.append((name, tuple(None if a is None else np.array(a, copy=True) for a in args)))
                if self._clock is not None:
                    self.cycles.append(int(self._clock()) - 1)
                return attr(*args)

            return wrapped
        return attr


@dataclass
class ValidationRun:
    """One validation scenario through the estimator, recorded with the fusion off (the raw window estimate).

    calls: the arbiter's calls; mu_true (N, 4) per cycle; template: the arbiter (its parameters for the replay);
    fusion_calls: the fusion's predict(dt) and step(mu_window, fy_fz, excited) calls in order, fusion_cycles the
    cycle of each; one step per arbiter step call and in the same order (the estimator calls the fusion just
    before the arbiter on a TDNN cycle). domain_excursion (steps, 3, 4): at each arbiter step call, how far each
    input's window reached outside the net's training domain per wheel (`Estimator.domain_excursion`), so that
    the replay can apply other domain margins (`at_margins`).
    """

    calls: list[tuple[str, tuple[Any, ...]]]
    mu_true: np.ndarray
    template: Any
    fusion_calls: list[tuple[str, tuple[Any, ...]]] = field(default_factory=list)
    fusion_cycles: list[int] = field(default_factory=list)
    domain_excursion: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 4)))


def record_validation_runs(
    model_path: Path, plans: list[dict[str, Any]], progress: bool = False, workers: int = 1, vehicle: Any = None
) -> list[ValidationRun]:
    """Simulate the plans and run the full estimator (the card's fusion and arbiter tuning off: defaults), over
    `workers` processes; the runs come back in the plans' order. vehicle: the car's data sheet (default
    configs/vehicle.toml), the estimator's parameters and the nominal car of the plans."""
    from trfcd.params import load_vehicle
    from trfcd.training.dataset import quiet_spin_outs
    from trfcd.training.parallel import fork_map

    if vehicle is None:
        vehicle = load_vehicle()
    with quiet_spin_outs():
        runs = fork_map(
            lambda plan: _record(model_path, plan, vehicle), plans, workers, "validation runs" if progress else None
        )
    return [r for r in runs if r is not None]


def _record(model_path: Path, plan: dict[str, Any], vehicle: Any) -> ValidationRun | None:
    """One plan simulated and run through the estimator, its arbiter and fusion calls recorded (None: too short)."""
    from trfcd.estimation.arbiter import ArbiterParams
    from trfcd.estimation.pipeline import Estimator
    from trfcd.training.dataset import simulate_plan

    res, smp = simulate_plan(plan, vehicle)
    n = len(smp)
    if n < 100:
        return None
    est = Estimator(vehicle, model=model_path, nls_model="dugoff", arbiter_params=ArbiterParams(), fusion_params=False)
    rec = _Recorder(est.arbiter)
    fus = _Recorder(est.fusion, clock=lambda est=est: est.cycles, methods=("predict", "step"))
    est.arbiter = rec  # type: ignore[assignment]
    est.fusion = fus  # type: ignore[assignment]
    excursion = []
    for s in smp:
        before = len(rec.calls)
        est.step(s)
        if len(rec.calls) > before and rec.calls[-1][0] == "step":  # at most one arbiter call per cycle
            excursion.append(est.domain_excursion)  # a fresh array each time
    mu_true = np.asarray(res.truth["mu"][:n], dtype=float)
    exc = np.array(excursion).reshape(-1, 3, 4)
    return ValidationRun(rec.calls, mu_true, rec._arb, fus.calls, fus.cycles, exc)


def at_margins(run: ValidationRun, margins: dict[str, float]) -> ValidationRun:
    """The run as the arbiter would see it with these domain margins (DOMAIN_INPUTS -> margin, in range widths):
    each step call's tdnn_in_domain is whether every input of the window stays within its margin."""
    lim = np.array([[margins[k]] for k in DOMAIN_INPUTS])
    calls, i = [], 0
    for name, args in run.calls:
        if name == "step":
            args = (*args[:4], (run.domain_excursion[i] <= lim).all(axis=0), *args[5:])
            i += 1
        calls.append((name, args))
    return replace(run, calls=calls)


def validation_runs(
    model_path: Path, recipe: Any, progress: bool = False, max_scenarios: int = 60
) -> list[ValidationRun]:
    """The recipe's validation scenarios (never the test split, never the paper's) through the estimator."""
    from trfcd.training.dataset import recipe_vehicle, split_plans

    val = split_plans(recipe, 1)[:max_scenarios]
    return record_validation_runs(model_path, val, progress, workers=recipe.workers, vehicle=recipe_vehicle(recipe))


def replay(
    calls: list[tuple[str, tuple[Any, ...]]], template: Any, threshold: float | None = None, **overrides: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Published mu, status and confidence per recorded cycle through a fresh arbiter with other parameters."""
    from trfcd.estimation.arbiter import Arbiter

    params = template.params
    if threshold is not None:
        params = replace(params, disagree_threshold=float(threshold))
    if overrides:
        params = replace(params, **overrides)
    arb = Arbiter(template.c_alpha, template.alpha_threshold_rad, template.mu0, params, template.n_wheels)
    mu = np.empty((len(calls), arb.n_wheels))
    status = np.empty((len(calls), arb.n_wheels), dtype=np.int64)
    conf = np.empty((len(calls), arb.n_wheels))
    for i, (name, args) in enumerate(calls):
        getattr(arb, name)(*args)
        mu[i] = arb.mu
        status[i] = arb.status
        conf[i] = arb.confidence
    return mu, status, conf


FIT_STD_REFS = (0.02, 0.05, 0.1, 0.2, 0.4)
AGREE_REFS = (0.05, 0.1, 0.2, 0.4)


def choose_confidence_params(runs: list[Any], threshold: float, workers: int = 1) -> dict[str, Any]:
    """The confidence scales (fit_std_ref, agree_ref) that make confidence rank the published error best on the
    validation runs: the largest Spearman anti-correlation of confidence and |mu error| over estimating cycles."""
    from trfcd.training.parallel import fork_map

    grid = [(fs, ar) for fs in FIT_STD_REFS for ar in AGREE_REFS]
    rhos = fork_map(lambda p: _confidence_rank(runs, threshold, *p), grid, workers)
    table: dict[str, float] = {}
    best: tuple[float, float, float] | None = None
    for (fs, ar), rho in zip(grid, rhos):
        table[f"fit_std_ref={fs:g},agree_ref={ar:g}"] = rho
        if best is None or rho < best[0]:
            best = (rho, fs, ar)
    assert best is not None
    return {
        "fit_std_ref": best[1],
        "agree_ref": best[2],
        "spearman_conf_vs_abs_error": best[0],
        "spearman_by_params": table,
    }


def _confidence_rank(runs: list[Any], threshold: float, fit_std_ref: float, agree_ref: float) -> float:
    """Spearman's rho of confidence against |published mu error| over the estimating cycles of the runs."""
    from scipy.stats import spearmanr

    errs, confs = [], []
    for run in runs:
        mu, status, conf = replay(run.calls, run.template, threshold, fit_std_ref=fit_std_ref, agree_ref=agree_ref)
        act = np.isin(status, ACTIVE)
        errs.append(np.abs(mu - run.mu_true[: len(run.calls)])[act])
        confs.append(conf[act])
    e, c = np.concatenate(errs), np.concatenate(confs)
    return float(spearmanr(c, e).statistic) if e.size > 10 and np.std(c) > 0 else 0.0


def _threshold_score(runs: list[Any], threshold: float) -> tuple[float, int, int]:
    """(sum of squared published-mu errors, estimating cycles, NLS_FALLBACK wheel-cycles) under `threshold`."""
    se, n, n_fb = 0.0, 0, 0
    for run in runs:
        mu, status, _ = replay(run.calls, run.template, threshold)
        act = np.isin(status, ACTIVE)
        e = (mu - run.mu_true[: len(run.calls)])[act]
        se += float(np.sum(e**2))
        n += int(e.size)
        n_fb += int(np.sum(status == int(Status.NLS_FALLBACK)))
    return se, n, n_fb


def choose_disagreement_threshold(runs: list[ValidationRun], workers: int = 1) -> dict[str, Any]:
    """Search the threshold on recorded validation runs (`validation_runs`, with the TDNN values the estimator
    will feed its arbiter: trfcd.training.fusion_select.fused_runs), over `workers` processes; returns the card's
    "arbiter" entry: the threshold, the domain margin and the confidence scales."""
    if not runs:
        log.warning("no validation scenario for the threshold search: keeping the default")
        return {"disagree_threshold": None, "selection": "no validation scenarios"}
    diffs = []
    for name, args in (c for run in runs for c in run.calls):
        if name == "step":
            mu_tdnn, mu_nls, fresh = args[3], args[5], args[6]
            d = np.abs(mu_tdnn - mu_nls)[fresh & np.isfinite(mu_tdnn)]
            diffs.append(d)
    d_all = np.concatenate(diffs) if diffs else np.zeros(0)
    tmpl = runs[0].template
    # the threshold at the recorded (default) margin, the margin at that threshold, then the threshold again at
    # the chosen margin: both send a wheel to the NLS, so each is chosen with the other in place
    chosen, _, _ = _choose_threshold(runs, workers)
    margins, margin_table, margin_fallback, margin_rms = _choose_margins(runs, chosen, workers)
    runs = [at_margins(run, margins) for run in runs]
    chosen, table, fallback_share = _choose_threshold(runs, workers)
    conf = choose_confidence_params(runs, chosen, workers)
    return {
        "disagree_threshold": chosen,
        **{f"domain_margin_{k}": v for k, v in margins.items()},
        "domain_selection": {
            "method": "RMS of the published mu over estimating cycles of the validation scenarios, per input with "
            "the other inputs' margins at the widest: the smallest margin within 1 % of the RMS with all at the "
            "widest; at the threshold chosen at the default margins",
            "rms_by_margin": margin_table,
            "fallback_share_by_margin": margin_fallback,
            "rms_chosen": margin_rms,
        },
        "disagree_cycles": int(tmpl.params.disagree_cycles),
        "fit_std_ref": conf["fit_std_ref"],
        "agree_ref": conf["agree_ref"],
        "confidence_selection": {
            "method": "max Spearman anti-correlation of confidence and |published mu error|, validation scenarios",
            "spearman_conf_vs_abs_error": conf["spearman_conf_vs_abs_error"],
            "spearman_by_params": conf["spearman_by_params"],
        },
        "selection": {
            "method": "min RMS of the published mu over estimating cycles of the validation scenarios "
            "(largest threshold within 2 % of the best), at the chosen domain margin",
            "scenarios": len(runs),
            "cycles": int(sum(len(run.calls) for run in runs)),
            "rms_by_threshold": table,
            "fallback_share_by_threshold": fallback_share,
            "abs_diff_tdnn_nls_quantiles": {
                q: float(np.quantile(d_all, float(q))) if d_all.size else None for q in ("0.5", "0.9", "0.95", "0.99")
            },
        },
    }


def _choose_threshold(runs: list[ValidationRun], workers: int) -> tuple[float, dict[str, float], dict[str, float]]:
    """(threshold, RMS by threshold, NLS_FALLBACK share by threshold): the largest within 2 % of the best."""
    from trfcd.training.parallel import fork_map

    thresholds = (*CANDIDATES, NEVER)
    scores = fork_map(lambda thr: _threshold_score(runs, thr), thresholds, workers)
    table: dict[str, float] = {}
    fallback_share: dict[str, float] = {}
    for thr, (se, n, n_fb) in zip(thresholds, scores):
        key = "never" if thr == NEVER else f"{thr:g}"
        table[key] = float(np.sqrt(se / max(n, 1)))
        fallback_share[key] = n_fb / max(n, 1)
    best = min(table.values())
    chosen_key = max(
        (k for k, v in table.items() if v <= 1.02 * best), key=lambda k: NEVER if k == "never" else float(k)
    )
    return (NEVER if chosen_key == "never" else float(chosen_key)), table, fallback_share


def _choose_margins(
    runs: list[ValidationRun], threshold: float, workers: int
) -> tuple[dict[str, float], dict[str, dict[str, float]], dict[str, dict[str, float]], float]:
    """The domain margins at `threshold`. Each input's own cost is measured with the other inputs' checks at the
    widest margin (a window often leaves the domain on several inputs at once, so one input's check alone
    decides little while the others stay tight); its margin is the smallest within 1 % of the RMS with every
    check at the widest. An input whose excursions cost the validation runs nothing keeps the tightest margin.
    Returns (margins, RMS by input and margin, NLS_FALLBACK share likewise, RMS with the chosen margins)."""
    from trfcd.training.parallel import fork_map

    widest = {k: MARGINS[-1] for k in DOMAIN_INPUTS}
    one = [(k, m) for k in DOMAIN_INPUTS for m in MARGINS[:-1]]  # one input's margin, the others at the widest
    grid = [widest] + [{**widest, k: m} for k, m in one]
    scores = fork_map(lambda mg: _threshold_score([at_margins(r, mg) for r in runs], threshold), grid, workers)
    by = dict(zip(one, scores[1:]))

    def score(k: str, m: float) -> tuple[float, int, int]:
        return scores[0] if m == MARGINS[-1] else by[(k, m)]

    def rms(sc: tuple[float, int, int]) -> float:
        return float(np.sqrt(sc[0] / max(sc[1], 1)))

    tables = {k: {f"{m:g}": rms(score(k, m)) for m in MARGINS} for k in DOMAIN_INPUTS}
    fallback = {k: {f"{m:g}": score(k, m)[2] / max(score(k, m)[1], 1) for m in MARGINS} for k in DOMAIN_INPUTS}
    ref = rms(scores[0])
    margins = {k: min(m for m in MARGINS if tables[k][f"{m:g}"] <= 1.01 * ref) for k in DOMAIN_INPUTS}
    return margins, tables, fallback, rms(_threshold_score([at_margins(r, margins) for r in runs], threshold))
