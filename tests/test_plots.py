"""The figures: each function writes a real PNG, validates its array shapes, and the daemon never imports matplotlib."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from trfcd import plots
from trfcd.estimation.types import Status

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _is_png(path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(8) == PNG_MAGIC


def test_plot_mu_writes_png_with_status_and_truth(tmp_path):
    n = 300
    t = 1_700_000_000.0 + 0.01 * np.arange(n)
    mu_true = np.full((n, 4), 0.8)
    mu_est = mu_true + 0.02 * np.sin(np.arange(n))[:, None]
    status = np.full((n, 4), int(Status.HOLD_LOW_EXCITATION))
    status[100:] = int(Status.TDNN)
    status[250:, 2] = int(Status.NLS_FALLBACK)
    out = plots.plot_mu(tmp_path / "sub" / "mu.png", t, mu_est, status, mu_true, title="test")
    assert out.exists() and _is_png(out)
    assert out.stat().st_size > 10_000  # a real 2x2 figure, not an empty canvas


def test_plot_mu_optional_inputs_and_shape_check(tmp_path):
    n = 50
    t = np.arange(n) * 0.01
    out = plots.plot_mu(tmp_path / "mu.png", t, np.full((n, 4), 0.5))
    assert _is_png(out)
    with pytest.raises(ValueError, match="status"):
        plots.plot_mu(tmp_path / "bad.png", t, np.zeros((n, 4)), status=np.zeros((n, 3)))


def test_other_figures(tmp_path):
    n = 200
    t = np.arange(n) * 0.01
    rng = np.random.default_rng(0)
    fy = rng.normal(size=(n, 4)) * 1000
    fz = 3000 + rng.normal(size=(n, 4)) * 100
    assert _is_png(plots.plot_forces(tmp_path / "f.png", t, {"fy": fy, "fz": fz}, {"fy": fy * 0.9, "fz": fz}))
    errs = {"training": rng.normal(0, 0.03, 1000), "test": rng.normal(0, 0.04, 300)}
    assert _is_png(plots.plot_error_histogram(tmp_path / "h.png", errs))
    binned = {"edges": np.linspace(-0.2, 0.2, 11).tolist(), "training": [0, 1, 5, 20, 50, 60, 20, 5, 1, 0]}
    assert _is_png(plots.plot_error_histogram(tmp_path / "h2.png", errs, binned=binned))
    edges = np.linspace(0, 1, 6)
    assert _is_png(plots.plot_confidence(tmp_path / "c.png", edges, np.array([0.1, 0.08, np.nan, 0.03, 0.02]), [5] * 5))


def test_importing_plots_does_not_import_matplotlib():
    code = "import sys, trfcd.plots; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
