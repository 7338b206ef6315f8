"""Export a trained Network as the run time's TdnnModel (.npz, no pickle) plus its JSON model card."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.errors import ConfigError
from trfcd.estimation.tdnn import DEFAULT_MODEL_FILE, TdnnModel, card_path, input_layout
from trfcd.training.dataset import MASS_SCALE_RANGE
from trfcd.training.train import Network, canonicalise, predict_numpy

DOMAIN_QUANTILES = (0.0005, 0.9995)  # the training-domain box: robust to a few observer glitches
HIST_EDGES = np.linspace(-0.3, 0.3, 61)


def default_model_path() -> Path:
    return DEFAULT_MODEL_FILE


def read_card(path: str | Path) -> dict[str, Any]:
    """The JSON model card beside a weights file ({} when there is none)."""
    p = card_path(path)
    if not p.exists():
        return {}
    try:
        card = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{p}: unreadable model card: {str(exc).splitlines()[0]}") from None
    return card if isinstance(card, dict) else {}


def training_domain(net: Network, data: Any) -> dict[str, list[float]]:
    """[min, max] of the training windows' inputs as the net sees them (after canonicalisation), and of Fz."""
    tr = data.split == 0
    x = canonicalise(data.x[tr], net.sign_canonical, net.inputs)
    cols = dict(input_layout(net.inputs, net.taps))
    q = DOMAIN_QUANTILES
    dom = {
        "fyfz": [float(v) for v in np.quantile(x[:, cols["fy_fz"]], q)],
        "alpha": [float(v) for v in np.quantile(x[:, cols["alpha"]], q)],
    }
    fz = getattr(data, "fz", None)
    if fz is not None and np.size(fz):
        dom["fz"] = [float(v) for v in np.quantile(np.asarray(fz)[tr], q)]
    return dom


def to_model(net: Network, domain: dict[str, list[float]], card: dict[str, Any] | None = None) -> TdnnModel:
    """The run time's TdnnModel with exactly these weights (no folding: the npz keeps the normalisation)."""
    return TdnnModel(
        net.w1,
        net.b1,
        net.w2[None, :],
        np.array([net.b2]),
        net.norm.x_offset,
        net.norm.x_scale,
        net.norm.y_offset,
        net.norm.y_scale,
        taps=net.taps,
        inputs=net.inputs,
        sign_canonical=net.sign_canonical,
        domain_fyfz=domain["fyfz"],
        domain_alpha=domain["alpha"],
        domain_fz=domain.get("fz"),
        card=card,
    )


def error_histogram(net: Network, data: Any, edges: np.ndarray = HIST_EDGES) -> dict[str, Any]:
    """Counts of (target - output) per split over fixed bins (values outside are put in the end bins)."""
    err = data.y - predict_numpy(net, data.x)
    err = np.clip(err, edges[0], edges[-1])
    out: dict[str, Any] = {"edges": [float(e) for e in edges]}
    for k, name in enumerate(("training", "validation", "test")):
        out[name] = np.histogram(err[data.split == k], bins=edges)[0].astype(int).tolist()
    return out


def write_model(path: str | Path, net: Network, data: Any, card: dict[str, Any]) -> TdnnModel:
    """Write weights + card; the card gets the input ranges (the arbiter's domain check) and the model id."""
    domain = training_domain(net, data)
    card = dict(card)
    card["input_ranges"] = {"fy_fz": domain["fyfz"], "alpha_rad": domain["alpha"], "fz_n": domain.get("fz")}
    perturbed = card.get("data", {}).get("recipe", {}).get("perturb_vehicle", False)
    card["input_ranges"]["mass_scale"] = list(MASS_SCALE_RANGE) if perturbed else [1.0, 1.0]
    model = to_model(net, domain, card)
    model.save(path, card)
    return model
