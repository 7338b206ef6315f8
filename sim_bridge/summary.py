"""A short text summary of a SimResult: per-wheel ranges of slip angle and forces, and where each wheel saturates."""

from __future__ import annotations

import numpy as np

from sim_bridge.simulate import SimResult
from trfcd.estimation.types import WHEELS

SATURATION_FRACTION = 0.95  # a wheel counts as saturated when |Fy| >= 95 % of mu Fz


def wheel_ranges(result: SimResult) -> dict[str, dict[str, tuple[float, float]]]:
    """{wheel: {"alpha": (min, max) rad, "fy": (min, max) N, "fz": (min, max) N}}."""
    tr = result.truth
    out = {}
    for i, w in enumerate(WHEELS):
        out[w] = {q: (float(np.min(tr[q][:, i])), float(np.max(tr[q][:, i]))) for q in ("alpha", "fy", "fz", "fx")}
    return out


def saturation_times(result: SimResult, fraction: float = SATURATION_FRACTION) -> dict[str, float | None]:
    """Scenario time (s) at which each wheel first uses `fraction` of its friction (|F| >= fraction mu Fz)."""
    tr = result.truth
    used = np.hypot(tr["fx"], tr["fy"]) / np.maximum(tr["mu"] * tr["fz"], 1.0)
    ts = result.scenario_time_s
    out: dict[str, float | None] = {}
    for i, w in enumerate(WHEELS):
        hit = np.nonzero(used[:, i] >= fraction)[0]
        out[w] = float(ts[hit[0]]) if hit.size else None
    return out


def summarize(result: SimResult) -> str:
    sc = result.scenario
    lines = [f"{sc.name}: {sc.duration_s:.1f} s at {sc.speed_m_s:.1f} m/s, seed {sc.seed}, noise x{sc.noise_scale:g}"]
    tr = result.truth
    lines.append(
        f"  speed {tr['U'].min():.2f}..{tr['U'].max():.2f} m/s, ay {tr['ay_yaw'].min():.2f}..{tr['ay_yaw'].max():.2f}"
        f" m/s^2, yaw rate {tr['yaw_rate'].min():.3f}..{tr['yaw_rate'].max():.3f} rad/s"
    )
    lines.append("  wheel  alpha [rad]          Fy [N]               Fz [N]            saturates (|F|>=95% mu Fz)")
    sat = saturation_times(result)
    used = np.hypot(tr["fx"], tr["fy"]) / np.maximum(tr["mu"] * tr["fz"], 1.0)
    for i, (w, r) in enumerate(wheel_ranges(result).items()):
        s = sat[w]
        where = f"at t = {s:.2f} s" if s is not None else f"never (max {used[:, i].max():.0%} of mu Fz)"
        lines.append(
            f"  {w:<5}  {r['alpha'][0]:+.4f}..{r['alpha'][1]:+.4f}   {r['fy'][0]:+7.0f}..{r['fy'][1]:+7.0f}"
            f"     {r['fz'][0]:6.0f}..{r['fz'][1]:6.0f}     {where}"
        )
    return "\n".join(lines)
