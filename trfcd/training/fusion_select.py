"""The fusion's noise model (trfcd.estimation.fusion), measured on the validation scenarios.

The validation runs are recorded with the fusion off (threshold.validation_runs): every call the estimator makes
into its fusion holds the net's raw window estimate, the filtered Fy/Fz and the excitation flag, and its cycle, so
the true mu of the call is known. Then:

1. measurement noise: the windows' estimates (raised to |Fy/Fz| by the friction-circle floor) are grouped by the
   saturation proxy s = |Fy/Fz| / mu_window; each band's standard deviation is the RMS error of its windows against
   the true mu (a band with fewer than MIN_BAND windows takes the RMS of all windows);
2. process noise: the fusion is replayed over the recorded calls for each candidate; the one with the lowest RMS
   error of the fused mu over each wheel's cycles from its first excited window on (as `trfcd evaluate` scores)
   wins, and of those within 1 % of the best the quickest to follow a change of road (the largest q_per_s +
   q_common_per_s, then the largest p0). The candidates: four independent wheels (q_per_s from Q_CANDIDATES,
   p0 = P0_TOTAL), and wheels on one road (mu_i = m + d_i: q_common_per_s from Q_COMMON, the wheel's own
   part d_i with a prior sd from SD_OWN and a rate from Q_OWN, p0_common = P0_TOTAL - sd^2). The raw window
   estimate held between excitations (no fusion) is a candidate as well, so the search can decline;
3. the reported standard deviation: std_scale is the RMS of (fused mu - true mu) / (the filter's std) over the
   same cycles, so that the reported std is right on average (the filter's own P treats overlapping windows as
   independent and is several times too small).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from trfcd.estimation.fusion import FusionParams, MuFusion, window_measurement
from trfcd.training.parallel import fork_map

log = logging.getLogger(__name__)

S_EDGES = (0.2, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0)
Q_CANDIDATES = (0.0001, 0.0003, 0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0)  # 1/s
SD_OWN = (0.05, 0.2)  # prior sd of a wheel's own part of mu, d_i (-): split-mu roads differ by 0.1-0.3
Q_COMMON = Q_CANDIDATES[:4]  # random-walk rate of the common part m (1/s); 0.01 and above never came close
Q_OWN = (1e-5, 1e-4)  # random-walk rate of d_i (1/s)
P0_TOTAL = 0.09  # the prior variance of a wheel's mu before its first window: sd 0.3 around mu0
MIN_BAND = 200  # windows for a band's own standard deviation


def _windows(runs: list[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Over all excited window calls: (floored window estimate, s, true mu), flattened over wheels."""
    zs, ss, ys = [], [], []
    for run in runs:
        for (name, args), k in zip(run.fusion_calls, run.fusion_cycles):
            if name != "step":
                continue
            mu_window, fy_fz, exc = args
            ok = np.asarray(exc, dtype=bool) & np.isfinite(mu_window) & np.isfinite(fy_fz)
            if not ok.any():
                continue
            z, s = window_measurement(mu_window, fy_fz)
            zs.append(z[ok])
            ss.append(s[ok])
            ys.append(run.mu_true[k][ok])
    if not zs:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    return np.concatenate(zs), np.concatenate(ss), np.concatenate(ys)


def _steps(run: Any) -> list[tuple[tuple[Any, ...], int]]:
    """The recorded fusion step calls of `run` with their cycles."""
    return [(args, k) for (name, args), k in zip(run.fusion_calls, run.fusion_cycles) if name == "step"]


def _replay(
    run: Any, params: FusionParams | None, mu0: float = 0.5, with_std: bool = False
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The recorded predict and step calls of `run` replayed under `params`: after each step, the fused mu (M, 4),
    the reported std (M, 4) if with_std, and whether that wheel had had an excited window by then (M, 4)."""
    f = MuFusion(params, mu0)
    mu, sd, exc = [], [], []
    for name, args in run.fusion_calls:
        if name == "step":
            mu.append(f.step(*args))
            exc.append(np.asarray(args[2], dtype=bool))
            if with_std:
                sd.append(f.std)
        else:
            f.predict(*args)
    w = f.n_wheels
    started = np.cumsum(np.array(exc).reshape(-1, w), axis=0) > 0
    return np.array(mu).reshape(-1, w), (np.array(sd).reshape(-1, w) if with_std else None), started


def fuse(run: Any, params: FusionParams | None, mu0: float = 0.5) -> np.ndarray:
    """The fused mu (M, 4) after each recorded fusion step of `run` under `params` (None: the identity), the
    recorded predict calls replayed between them."""
    return _replay(run, params, mu0)[0]


def _scored(runs: list[Any], params: FusionParams | None, with_std: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Over all runs, each wheel's steps from its first excited window to the end (as `trfcd evaluate` scores):
    the fused mu's error against the truth, and the reported std (empty unless with_std)."""
    errs, sds = [np.zeros(0)], [np.zeros(0)]
    for run in runs:
        steps = _steps(run)
        if not steps:
            continue
        mu, sd, started = _replay(run, params, with_std=with_std)
        truth = run.mu_true[np.asarray([k for _, k in steps])]
        errs.append((mu - truth)[started])
        if sd is not None:
            sds.append(sd[started])
    return np.concatenate(errs), np.concatenate(sds)


def scored_rms(runs: list[Any], params: FusionParams | None) -> float:
    """RMS error of the fused mu over each wheel's calls from its first excited window to the end."""
    e, _ = _scored(runs, params)
    return float(np.sqrt(np.mean(e**2))) if e.size else 0.0


def std_ratio(runs: list[Any], params: FusionParams) -> float:
    """RMS of (fused mu - true mu) / (the filter's own std) over the cycles `scored_rms` scores: the factor that
    calibrates the reported std (FusionParams.std_scale)."""
    e, sd = _scored(runs, replace(params, std_scale=1.0), with_std=True)
    return float(np.sqrt(np.mean((e / sd) ** 2))) if e.size else 1.0


def choose_fusion(runs: list[Any], workers: int = 1) -> tuple[FusionParams | None, dict[str, Any]]:
    """The fusion parameters (None: no fusion) and the card's "fusion" entry (the parameters and how they were
    chosen); the candidates are replayed over `workers` processes."""
    z, s, y = _windows(runs)
    if z.size < MIN_BAND:
        log.warning("too few validation windows (%d) to measure the fusion's noise: no fusion", z.size)
        return None, {"selection": f"too few validation windows ({z.size})"}
    err = z - y
    overall = float(np.sqrt(np.mean(err**2)))
    band = np.searchsorted(np.asarray(S_EDGES), s, side="right")
    sd, counts = [], []
    for b in range(len(S_EDGES) + 1):
        m = band == b
        counts.append(int(m.sum()))
        sd.append(float(np.sqrt(np.mean(err[m] ** 2))) if m.sum() >= MIN_BAND else overall)
    base = FusionParams(s_edges=S_EDGES, sd=tuple(sd), q_per_s=Q_CANDIDATES[0], p0=P0_TOTAL)
    candidates = {f"{q:g}": replace(base, q_per_s=q) for q in Q_CANDIDATES}
    for qc in Q_COMMON:
        for sd_own in SD_OWN:
            for q_own in Q_OWN:
                candidates[f"common {qc:g}, own sd {sd_own:g} q {q_own:g}"] = replace(
                    base, q_per_s=q_own, p0=sd_own**2, q_common_per_s=qc, p0_common=P0_TOTAL - sd_own**2
                )
    keys = ["none", *candidates]
    rms = fork_map(lambda key: scored_rms(runs, candidates.get(key)), keys, workers)
    table = dict(zip(keys, rms))
    best = min(table.values())
    within = [key for key in candidates if table[key] <= 1.01 * best]
    selection = {
        "method": "validation scenarios: sd per band of s = |Fy/Fz| / mu_window from the windows' RMS error; the "
        "process noise (independent wheels, or wheels on one road: a common part and each wheel's own) of the "
        "lowest RMS of the fused mu from each wheel's first excited window (of those within 1 %, the quickest: "
        "largest q_per_s + q_common_per_s, then largest p0)",
        "scenarios": len(runs),
        "windows": int(z.size),
        "windows_per_band": counts,
        "window_rms": overall,
        "rms_by_q": table,
    }
    if not within:  # the raw, held window estimate is the best: no fusion
        return None, {"selection": selection}
    chosen = max(within, key=lambda k: (candidates[k].q_per_s + candidates[k].q_common_per_s, candidates[k].p0))
    params = candidates[chosen]
    params = replace(params, std_scale=std_ratio(runs, params))
    selection["chosen"] = chosen
    entry = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(params).items()}
    return params, {**entry, "selection": selection}


def fused_runs(runs: list[Any], params: FusionParams | None) -> list[Any]:
    """The runs with each arbiter step's TDNN value replaced by the fusion's output under `params`: what the
    arbiter sees at run time with this fusion (the arbiter's inputs do not depend on the fusion otherwise)."""
    out = []
    for run in runs:
        mu = fuse(run, params)
        steps = sum(1 for name, _ in run.calls if name == "step")
        if steps != len(mu):
            raise RuntimeError(f"{steps} arbiter steps against {len(mu)} fusion calls: the recording is inconsistent")
        calls, i = [], 0
        for name, args in run.calls:
            if name == "step":
                args = (*args[:3], mu[i].copy(), *args[4:])
                i += 1
            calls.append((name, args))
        out.append(replace(run, calls=calls))
    return out
