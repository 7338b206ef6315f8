"""All trfcd figures (matplotlib, imported lazily inside each function so the daemon never loads it).

Every function writes one PNG to ``path`` and returns the path. Arrays of 4 columns are in wheel order
fl, fr, rl, rr (trfcd.estimation.types.WHEELS). Times are seconds; a bus-clock time axis (t0 = 1.7e9) is shown
relative to its first sample.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.estimation.types import WHEELS, Status

# One colour per status (value table of DESIGN.md), used to shade the background of mu plots.
_STATUS_COLOURS: dict[int, str] = {
    int(Status.INIT): "#dddddd",
    int(Status.TDNN): "#ffffff",
    int(Status.NLS_FALLBACK): "#ffe6b3",
    int(Status.HOLD_LOW_EXCITATION): "#d9e8ff",
    int(Status.STALE_INPUT): "#f4c2c2",
    int(Status.FAULT): "#ff9999",
}


def _pyplot() -> Any:
    """Import pyplot with a non-interactive backend (safe headless, in tests and CI)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _relative_time(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.size and t[0] > 1e6:  # bus clock (t0 + k*0.01): show seconds since the start
        return t - t[0]
    return t


def _as4(name: str, x: Any, n: int) -> np.ndarray | None:
    if x is None:
        return None
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 4 or arr.shape[0] != n:
        raise ValueError(f"{name} must have shape ({n}, 4), got {arr.shape}")
    return arr


def _shade_status(ax: Any, t: np.ndarray, status: np.ndarray) -> None:
    """Shade the background of one axis by the wheel's status, one span per run of equal status."""
    if status.size == 0:
        return
    s = status.astype(int)
    edges = np.flatnonzero(np.diff(s)) + 1
    starts = np.concatenate(([0], edges))
    ends = np.concatenate((edges, [s.size]))
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.01
    for i0, i1 in zip(starts, ends):
        colour = _STATUS_COLOURS.get(int(s[i0]), "#ffffff")
        if colour != "#ffffff":
            ax.axvspan(t[i0], t[i1 - 1] + dt, color=colour, lw=0, zorder=0)


def _status_legend_handles(statuses: set[int]) -> list[Any]:
    from matplotlib.patches import Patch

    return [
        Patch(facecolor=_STATUS_COLOURS[s], edgecolor="#999999", label=Status(s).name)
        for s in sorted(statuses)
        if s in _STATUS_COLOURS and _STATUS_COLOURS[s] != "#ffffff"
    ]


def save_figure(fig: Any, path: str | Path, dpi: int = 100) -> Path:
    """Write a matplotlib figure as PNG (creating the folder) and close it; returns the path."""
    import matplotlib.pyplot as plt

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def plot_mu(
    path: str | Path,
    t: Sequence[float] | np.ndarray,
    mu_est: np.ndarray,
    status: np.ndarray | None = None,
    mu_true: np.ndarray | None = None,
    title: str = "",
    extra: Mapping[str, np.ndarray] | None = None,
    est_label: str = "estimate",
) -> Path:
    """Published mu per wheel against time (2x2 panels), with the truth and the status as background shading.

    t: (N,) s; mu_est: (N,4); status: (N,4) Status values or None; mu_true: (N,4) or None;
    extra: more (N,4) estimates to overlay, by label (e.g. {"NLS-Dugoff": mu_nls}); est_label: legend of mu_est.
    """
    plt = _pyplot()
    tt = _relative_time(np.asarray(t, dtype=float))
    n = tt.size
    est = _as4("mu_est", mu_est, n)
    st = _as4("status", status, n)
    tru = _as4("mu_true", mu_true, n)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True, sharey=True)
    seen: set[int] = set()
    for i, (ax, wheel) in enumerate(zip(axes.ravel(), WHEELS)):
        if st is not None:
            _shade_status(ax, tt, st[:, i])
            seen.update(int(v) for v in np.unique(st[:, i]))
        ax.plot(tt, est[:, i], color="C0", lw=1.2, label=est_label, zorder=4)
        if tru is not None:
            ax.plot(tt, tru[:, i], color="k", lw=1.3, ls="--", label="truth", zorder=5)
        for j, (label, arr) in enumerate((extra or {}).items()):
            a = _as4(label, arr, n)
            ax.plot(tt, a[:, i], color=f"C{j + 1}", lw=0.9, alpha=0.85, label=label)
        ax.set_title(wheel)
        ax.grid(True, alpha=0.3)
        ax.set_ylim(0.0, 1.5)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    for ax in axes[:, 0]:
        ax.set_ylabel("mu [-]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    handles += _status_legend_handles(seen)
    labels += [h.get_label() for h in handles[len(labels) :]]
    fig.legend(handles, labels, loc="lower center", ncol=min(len(handles), 7), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.06, 1, 0.96 if title else 1))
    return save_figure(fig, path, dpi=110)


def plot_forces(
    path: str | Path,
    t: np.ndarray,
    est: Mapping[str, np.ndarray],
    truth: Mapping[str, np.ndarray],
    title: str = "",
) -> Path:
    """EKF force estimates against truth: rows Fy, Fz (and alpha if given), columns wheels. Forces in kN.

    est / truth: dicts with keys "fy", "fz" and optionally "alpha", each (N,4) (N, rad).
    """
    plt = _pyplot()
    tt = _relative_time(np.asarray(t, dtype=float))
    keys = [k for k in ("fy", "fz", "alpha") if k in est and k in truth]
    units = {"fy": ("Fy [kN]", 1e-3), "fz": ("Fz [kN]", 1e-3), "alpha": ("alpha [deg]", 180.0 / np.pi)}
    fig, axes = plt.subplots(len(keys), 4, figsize=(14, 2.6 * len(keys) + 0.8), sharex=True, squeeze=False)
    for r, key in enumerate(keys):
        label, scale = units[key]
        e = _as4(f"est[{key}]", est[key], tt.size)
        g = _as4(f"truth[{key}]", truth[key], tt.size)
        for c, wheel in enumerate(WHEELS):
            ax = axes[r, c]
            ax.plot(tt, g[:, c] * scale, color="k", lw=1.4, label="truth")
            ax.plot(tt, e[:, c] * scale, color="C1", lw=1.0, label="estimate")
            ax.grid(True, alpha=0.3)
            if r == 0:
                ax.set_title(wheel)
            if c == 0:
                ax.set_ylabel(label)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_error_histogram(
    path: str | Path,
    errors: Mapping[str, np.ndarray],
    title: str = "TDNN error histogram",
    bins: int = 41,
    binned: Mapping[str, Any] | None = None,
) -> Path:
    """Normalised histogram of the TDNN error (target - output), as the paper's figure.

    errors: raw errors per series (e.g. per evaluation scenario); binned: pre-binned counts from the model card,
    {"edges": [...], "training": [...], "validation": [...], "test": [...]} (drawn as filled steps).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    raw = [np.asarray(v, dtype=float).ravel() for v in errors.values()]
    all_err = np.concatenate(raw) if raw else np.zeros(0)
    if binned and "edges" in binned:
        edges = np.asarray(binned["edges"], dtype=float)
    else:
        lim = float(np.quantile(np.abs(all_err), 0.995)) if all_err.size else 0.1
        edges = np.linspace(-max(lim, 1e-3), max(lim, 1e-3), bins + 1)
    lim = float(max(abs(edges[0]), abs(edges[-1])))
    widths = np.diff(edges)
    if binned:
        for j, (label, counts) in enumerate((k, v) for k, v in binned.items() if k != "edges"):
            c = np.asarray(counts, dtype=float)
            if c.sum() <= 0:
                continue
            dens = c / (c.sum() * widths)
            ax.stairs(dens, edges, fill=True, alpha=0.25, color=f"C{j}", label=f"{label} split (n={int(c.sum())})")
    for j, (label, err) in enumerate(errors.items()):
        e = np.clip(np.asarray(err, dtype=float).ravel(), -lim, lim)
        if e.size == 0:
            continue
        ax.hist(e, bins=edges, density=True, histtype="step", lw=1.4, color=f"C{j + 3}", label=f"{label} (n={e.size})")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel("error = target - output [-]")
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_confidence(
    path: str | Path,
    bin_edges: np.ndarray,
    rms_error: np.ndarray | Mapping[str, np.ndarray],
    counts: np.ndarray,
    title: str = "|mu error| against confidence",
) -> Path:
    """RMS mu error per confidence bin (bars; one group per series if a dict is given) with the sample count of
    the first series (line, right axis)."""
    plt = _pyplot()
    edges = np.asarray(bin_edges, dtype=float)
    series = dict(rms_error) if isinstance(rms_error, Mapping) else {"RMS error": rms_error}
    cnt = np.asarray(counts, dtype=float)
    centres = 0.5 * (edges[:-1] + edges[1:])
    k = len(series)
    widths = np.diff(edges) * 0.9 / k
    fig, ax = plt.subplots(figsize=(7.5, 4))
    for j, (label, vals) in enumerate(series.items()):
        rms = np.asarray(vals, dtype=float)
        ok = np.isfinite(rms)
        x = edges[:-1] + np.diff(edges) * 0.05 + widths * (j + 0.5)
        ax.bar(x[ok], rms[ok], width=widths[ok], color=f"C{j}", alpha=0.85, label=label)
    ax.set_xlabel("confidence [-]")
    ax.set_ylabel("RMS mu error [-]")
    ax.set_xlim(edges[0], edges[-1])
    ax.grid(True, alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(centres, cnt, "o-", color="C3", ms=3, lw=1, label="wheel-cycles")
    ax2.set_ylabel("wheel-cycles")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper right")
    ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)
