"""numpy inference of the paper's time-delay neural network (section 4), all four wheels in one matmul.

Network (the paper's default): inputs Fy/Fz and alpha, `taps` delays each (50 = 0.5 s at 100 Hz), one hidden
layer of H tanh neurons (50), one linear output (mu):

    x = [fyfz[0..taps-1], alpha[0..taps-1]]           (oldest first; index taps-1 is the current cycle)
    z = (x - x_mean) / x_std
    h = tanh(W1 z + b1)
    mu = (W2 h + b2) * y_std + y_mean

A model may take more input blocks than the paper's two (the ``inputs`` key, `INPUT_BLOCKS`): the wheel's
current load Fz, and the other wheel of the same axle ("partner": fl <-> fr, rl <-> rr), whose force the
observer splits from the same axle total. x is then the blocks' values concatenated in the order of ``inputs``.

Weights file (``.npz``, loaded with ``allow_pickle=False``), ``format_version`` 1, keys:

    format_version  int, 1
    taps            int, delays per window input (T)
    inputs          optional str array, the input blocks in x order (default ["fy_fz", "alpha"], the paper's)
    W1 (H, n_in), b1 (H,), W2 (1, H), b2 (1,)   float64; n_in = T per window block + 1 per current-value block
    x_mean (n_in,), x_std (n_in,)               input normalisation (x_std > 0), same order as x above
    y_mean (), y_std ()                         output de-normalisation (y_std > 0)
    sign_canonical  bool: if true, the sign-odd blocks (Fy/Fz, alpha, own and partner) are multiplied by the
                    sign of the wheel's own mean window alpha (+1 when it is 0) before the net, so left and
                    right turns map onto one domain (mu is even in the mirror image; Fz is even)
    domain_fyfz (2,), domain_alpha (2,)         [min, max] of the training inputs, after canonicalisation;
                                                the arbiter falls back to NLS outside them
    domain_fz (2,)  optional [min, max] of the training loads (N)
    activation      optional str, "tanh" (the only one supported)

A JSON model card sits beside the weights (``tdnn.json`` next to ``tdnn.npz``): data recipe, seed, metrics;
`TdnnModel.load` reads it into ``.card`` (an empty dict when absent). An optional
``"arbiter"`` object in the card sets `trfcd.estimation.arbiter.ArbiterParams` (e.g. the disagreement threshold
chosen from data); the Estimator uses it unless given explicit parameters. Any problem with the weights file raises
ConfigError with one line naming the file.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.errors import ConfigError

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
DEFAULT_MODEL_FILE = Path(__file__).resolve().parent.parent / "models" / "tdnn.npz"
_REQUIRED = ("format_version", "taps", "W1", "b1", "W2", "b2", "x_mean", "x_std", "y_mean", "y_std")


@dataclass(frozen=True)
class InputBlock:
    """One input block of the net: a filtered signal of the wheel (or of its axle partner), windowed or current."""

    channel: str  # "fy_fz" (-), "alpha" (rad) or "fz" (N): the estimator's filtered signals
    window: bool  # True: the last T cycles, oldest first; False: the current cycle's value only
    partner: bool  # True: the other wheel of the same axle
    odd: bool  # changes sign in the mirror image (a left turn vs a right turn)


INPUT_BLOCKS: dict[str, InputBlock] = {
    "fy_fz": InputBlock("fy_fz", True, False, True),
    "alpha": InputBlock("alpha", True, False, True),
    "fz": InputBlock("fz", False, False, False),
    "fy_fz_partner": InputBlock("fy_fz", True, True, True),
    "alpha_partner": InputBlock("alpha", True, True, True),
    "fz_partner": InputBlock("fz", False, True, False),
}
DEFAULT_INPUTS = ("fy_fz", "alpha")
PARTNER = np.array([1, 0, 3, 2])  # fl <-> fr, rl <-> rr (WHEELS order)


def input_layout(inputs: Sequence[str], taps: int) -> list[tuple[str, slice]]:
    """(block name, columns of x) in x order. Raises ValueError on an unknown block or a missing alpha window."""
    out, c = [], 0
    for name in inputs:
        if name not in INPUT_BLOCKS:
            raise ValueError(f"unknown TDNN input block {name!r} (known: {', '.join(INPUT_BLOCKS)})")
        n = taps if INPUT_BLOCKS[name].window else 1
        out.append((name, slice(c, c + n)))
        c += n
    if "alpha" not in inputs or "fy_fz" not in inputs:
        raise ValueError("TDNN inputs must include the 'fy_fz' and 'alpha' windows")
    if len(set(inputs)) != len(inputs):
        raise ValueError(f"TDNN inputs repeat a block: {list(inputs)}")
    return out


def odd_columns(inputs: Sequence[str], taps: int) -> np.ndarray:
    """(n_in,) bool: the columns of x that change sign in the mirror image."""
    layout = input_layout(inputs, taps)
    mask = np.zeros(layout[-1][1].stop, dtype=bool)
    for name, sl in layout:
        mask[sl] = INPUT_BLOCKS[name].odd
    return mask


def build_inputs(windows: dict[str, np.ndarray], current: dict[str, np.ndarray], inputs: Sequence[str]) -> np.ndarray:
    """x (W, n_in) for four wheels in WHEELS order: windows[channel] (4, T), current[channel] (4,)."""
    cols = []
    for name in inputs:
        b = INPUT_BLOCKS[name]
        v = windows[b.channel] if b.window else current[b.channel][:, None]
        cols.append(v[PARTNER] if b.partner else v)
    return np.concatenate(cols, axis=1)


def card_path(path: str | Path) -> Path:
    """The model card beside a weights file: X.npz -> X.json."""
    return Path(path).with_suffix(".json")


def canonical_sign(window_alpha: np.ndarray) -> np.ndarray:
    """The sign-canonicalisation factor per window, (..., T) -> (...,): sign of the mean alpha, +1 for 0."""
    # The sum is np.sum's (add.reduce, pairwise), so the sign is the training's to the last bit; copysign of the
    # sum (+ 0.0 turns -0.0 into +0.0) costs 2.1 us on a (4, 50) window against 4.5 us for (sum >= 0) * 2 - 1.
    return np.copysign(1.0, np.add.reduce(window_alpha, axis=-1) + 0.0)


def canonical_rows(x: np.ndarray, odd: np.ndarray, alpha_cols: slice) -> np.ndarray:
    """Raw input rows (M, n_in) as a sign-canonical net sees them: the sign-odd columns `odd` (odd_columns) times
    canonical_sign of the row's own alpha window (columns `alpha_cols`). Returns a new array."""
    s = canonical_sign(x[:, alpha_cols])
    return np.where(odd, x * s[:, None], x)


class TdnnModel:
    """A loaded TDNN. ``predict(window_fyfz (W, T), window_alpha (W, T)) -> (W,) mu``; W is usually 4."""

    def __init__(
        self,
        W1: np.ndarray,
        b1: np.ndarray,
        W2: np.ndarray,
        b2: np.ndarray,
        x_mean: np.ndarray,
        x_std: np.ndarray,
        y_mean: float,
        y_std: float,
        *,
        taps: int,
        inputs: Sequence[str] = DEFAULT_INPUTS,
        sign_canonical: bool = False,
        domain_fyfz: tuple[float, float] | np.ndarray = (-np.inf, np.inf),
        domain_alpha: tuple[float, float] | np.ndarray = (-np.inf, np.inf),
        domain_fz: tuple[float, float] | np.ndarray | None = None,
        card: dict[str, Any] | None = None,
        path: Path | None = None,
        sha256: str = "",
    ) -> None:
        where = str(path) if path is not None else "<TDNN weights>"
        self.taps = int(taps)
        T = self.taps
        self.W1 = _arr(W1, "W1", where, ndim=2)
        H = self.W1.shape[0]
        self.hidden = H
        self.b1 = _arr(b1, "b1", where, shape=(H,))
        self.W2 = _arr(W2, "W2", where, shape=(1, H))
        self.b2 = _arr(b2, "b2", where, shape=(1,))
        if T < 1:
            raise ConfigError(f"{where}: taps must be >= 1, got {T}")
        self.inputs = tuple(str(i) for i in inputs)
        try:
            layout = input_layout(self.inputs, T)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        n_in = layout[-1][1].stop
        self.n_in = n_in
        self.x_mean = _arr(x_mean, "x_mean", where, shape=(n_in,))
        self.x_std = _arr(x_std, "x_std", where, shape=(n_in,))
        self.y_mean = float(_arr(y_mean, "y_mean", where, shape=()))
        self.y_std = float(_arr(y_std, "y_std", where, shape=()))
        if self.W1.shape != (H, n_in):
            raise ConfigError(
                f"{where}: W1 has shape {self.W1.shape}, expected ({H}, {n_in}) for taps={T} and inputs {list(inputs)}"
            )
        if not (np.all(self.x_std > 0) and self.y_std > 0):
            raise ConfigError(f"{where}: x_std and y_std must be > 0")
        self.sign_canonical = bool(sign_canonical)
        self.domain_fyfz = _domain(domain_fyfz, "domain_fyfz", where)
        self.domain_alpha = _domain(domain_alpha, "domain_alpha", where)
        self.domain_fz = None if domain_fz is None else _domain(domain_fz, "domain_fz", where)
        self.card: dict[str, Any] = dict(card or {})
        self.path = path
        self.sha256 = sha256
        # folded weights for the 100 Hz path: normalisation inside W1/b1 and W2/b2, W1 split per input block
        w1n = self.W1 / self.x_std
        self._b1n = self.b1 - w1n @ self.x_mean
        blocks = {name: np.ascontiguousarray(w1n[:, sl].T) for name, sl in layout}  # (len, H)
        # A channel the axle partner also reads runs in pair form: the two wheels of an axle side by side,
        # (W/2, 2 len) @ [[own, partner], [partner, own]] (2 len, 2H) -> (W/2, 2H) = (W, H), so one matmul
        # serves both wheels and both blocks. Hand-written because the 4-wheel call is bound by numpy's
        # per-call overhead (~1 us per operation): this keeps the extended net within the 20 us budget.
        self._w_fyfz, self._pair_fyfz = _channel_weights(blocks.get("fy_fz"), blocks.get("fy_fz_partner"))
        self._w_alpha, self._pair_alpha = _channel_weights(blocks.get("alpha"), blocks.get("alpha_partner"))
        self._w_fz, self._pair_fz = _channel_weights(blocks.get("fz"), blocks.get("fz_partner"))
        self.uses_fz = self._w_fz is not None
        self.uses_partner = self._pair_fyfz or self._pair_alpha or self._pair_fz
        # Both window channels in pair form (the shipped inputs): one matmul for both, (2, 4T) @ (4T, 2H), on a
        # preallocated row buffer the windows are copied into. It saves a matmul and an add per call: p50 24.3 ->
        # 20.2 us, the mean of five interleaved `trfcd bench --only tdnn` runs each on the AMD VM of stop 22.
        self._w_odd: np.ndarray | None = None
        if self._pair_fyfz and self._pair_alpha:
            self._w_odd = np.ascontiguousarray(np.vstack([self._w_fyfz, self._w_alpha]))  # (4T, 2H)
            x_odd = np.empty((2, 4 * T))
            self._x_odd = x_odd
            # views of the buffer as (axle, side, tap) per channel: row k = [fyfz L, fyfz R, alpha L, alpha R]
            self._x_odd_fyfz = x_odd[:, : 2 * T].reshape(2, 2, T)
            self._x_odd_alpha = x_odd[:, 2 * T :].reshape(2, 2, T)
        self._odd = odd_columns(self.inputs, T)
        self._alpha_cols = dict(layout)["alpha"]
        self._w2n = np.ascontiguousarray(self.W2[0] * self.y_std)  # (H,)
        self._b2n = float(self.b2[0] * self.y_std + self.y_mean)
        self._bufs: tuple[np.ndarray, ...] | None = None

    @property
    def model_id(self) -> int:
        """A 32-bit id of the weights (first bytes of the file's SHA-256; 0 for an unsaved model)."""
        return int(self.sha256[:8], 16) if self.sha256 else 0

    # -- inference ---------------------------------------------------------------------------------------------
    def predict(
        self,
        window_fyfz: np.ndarray,
        window_alpha: np.ndarray,
        sign: np.ndarray | None = None,
        fz: np.ndarray | None = None,
    ) -> np.ndarray:
        """mu per wheel from (W, T) windows of Fy/Fz and alpha (rad), oldest first. Returns a new (W,) array.

        sign: canonical_sign(window_alpha) when the caller has it already (the estimator: saves ~3 us).
        fz: (W,) current filtered loads (N), needed when the model takes a "fz" block. A model with partner
        blocks needs the four wheels in WHEELS order (W = 4)."""
        W = window_fyfz.shape[0]
        H = self.hidden
        bufs = self._bufs
        if bufs is None or bufs[0].shape[0] != W:  # preallocated for the usual 4 wheels; batches reallocate
            bufs = self._bufs = (np.empty((W, H)), np.empty((W, H)))
        h, h2 = bufs
        if self.uses_partner and W % 4:
            raise ValueError("this TDNN takes the axle partner's inputs: pass whole cars (4 wheels, WHEELS order)")
        half = W // 2
        if self._w_odd is not None and W == 4:
            np.copyto(self._x_odd_fyfz, window_fyfz.reshape(2, 2, -1))
            np.copyto(self._x_odd_alpha, window_alpha.reshape(2, 2, -1))
            np.matmul(self._x_odd, self._w_odd, out=h.reshape(2, 2 * H))
        else:
            if self._pair_fyfz:
                np.matmul(window_fyfz.reshape(half, -1), self._w_fyfz, out=h.reshape(half, 2 * H))
            else:
                np.matmul(window_fyfz, self._w_fyfz, out=h)
            if self._pair_alpha:
                np.matmul(window_alpha.reshape(half, -1), self._w_alpha, out=h2.reshape(half, 2 * H))
            else:
                np.matmul(window_alpha, self._w_alpha, out=h2)
            h += h2
        if self.sign_canonical:
            if sign is None:
                sign = canonical_sign(window_alpha)
            h *= sign[:, None]  # (s x) W = s (x W): the sign is applied after the matmul
        if self._w_fz is not None:  # the loads are even in the mirror image: added after the sign
            if fz is None:
                raise ValueError("this TDNN takes the current Fz: pass fz")
            if self._pair_fz:
                np.matmul(fz.reshape(half, 2), self._w_fz, out=h2.reshape(half, 2 * H))
            else:
                np.multiply.outer(fz, self._w_fz[0], out=h2)
            h += h2
        h += self._b1n
        np.tanh(h, out=h)
        out = np.dot(h, self._w2n)  # np.dot: ~0.4 us less call overhead than @ on (4, H) @ (H,)
        out += self._b2n
        return out

    def predict_batch(self, windows_fyfz: np.ndarray, windows_alpha: np.ndarray, chunk: int = 16384) -> np.ndarray:
        """mu for many windows of a paper-input model: (M, T), (M, T) -> (M,). Same arithmetic as `predict`."""
        windows_fyfz = np.asarray(windows_fyfz, dtype=float)
        windows_alpha = np.asarray(windows_alpha, dtype=float)
        T = self.taps
        return self.predict_x(np.concatenate([windows_fyfz[:, :T], windows_alpha[:, :T]], axis=1), chunk)

    def predict_x(self, x: np.ndarray, chunk: int = 16384) -> np.ndarray:
        """mu for many raw input rows (M, n_in) in this model's ``inputs`` order (training/evaluation layout)."""
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.n_in:
            raise ValueError(f"x must be (M, {self.n_in}) for inputs {list(self.inputs)}, got {x.shape}")
        w1n = (self.W1 / self.x_std).T
        out = np.empty(x.shape[0])
        for s in range(0, out.size, chunk):
            xs = x[s : s + chunk]
            if self.sign_canonical:
                xs = canonical_rows(xs, self._odd, self._alpha_cols)
            h = np.tanh(xs @ w1n + self._b1n)
            out[s : s + chunk] = h @ self._w2n + self._b2n
        return out

    def canonical(self, window_fyfz: np.ndarray, window_alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The windows as the net sees them (sign-canonicalised if the model says so), for domain checks."""
        if not self.sign_canonical:
            return window_fyfz, window_alpha
        s = canonical_sign(window_alpha)[..., None]
        return window_fyfz * s, window_alpha * s

    # -- files -------------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None) -> TdnnModel:
        """Load weights (.npz, no pickle) and the JSON card beside them. Default: trfcd/models/tdnn.npz."""
        path = Path(path) if path is not None else DEFAULT_MODEL_FILE
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise ConfigError(f"{path}: TDNN weights file not found") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read TDNN weights: {exc.strerror or exc}") from None
        if not zipfile.is_zipfile(io.BytesIO(raw)):  # (numpy would guess at a pickle and say so)
            raise ConfigError(f"{path}: not a valid TDNN weights file: not an .npz (zip) archive")
        try:
            with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(f"{path}: not a valid TDNN weights file (.npz without pickles): {msg}") from None
        missing = [k for k in _REQUIRED if k not in data]
        if missing:
            raise ConfigError(f"{path}: TDNN weights file lacks key(s) {', '.join(missing)}")
        try:
            version = int(data["format_version"])
            taps = int(data["taps"])
        except (TypeError, ValueError):
            raise ConfigError(f"{path}: format_version and taps must be integers") from None
        if version != FORMAT_VERSION:
            raise ConfigError(f"{path}: unsupported TDNN format_version {version} (this trfcd reads {FORMAT_VERSION})")
        activation = str(data["activation"]) if "activation" in data else "tanh"
        if activation != "tanh":
            raise ConfigError(f"{path}: unsupported activation {activation!r} (only 'tanh')")
        card: dict[str, Any] = {}
        cpath = card_path(path)
        if cpath.exists():
            try:
                card = json.loads(cpath.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ConfigError(f"{cpath}: unreadable model card: {str(exc).splitlines()[0]}") from None
            if not isinstance(card, dict):
                raise ConfigError(f"{cpath}: the model card must be a JSON object")
            for section in CARD_SECTIONS:  # the estimator reads these as objects
                if section in card and not isinstance(card[section], dict):
                    raise ConfigError(f"{cpath}: {section} must be a JSON object, got {card[section]!r:.40}")
            ranges = card.get("input_ranges", {})
            if "mass_scale" in ranges and not (
                isinstance(ranges["mass_scale"], list)
                and len(ranges["mass_scale"]) == 2
                and all(isinstance(v, int | float) and math.isfinite(v) for v in ranges["mass_scale"])
            ):
                raise ConfigError(f"{cpath}: input_ranges.mass_scale must be [low, high], got {ranges['mass_scale']!r}")
        else:
            log.debug("no model card beside %s", path)
        return cls(
            data["W1"],
            data["b1"],
            data["W2"],
            data["b2"],
            data["x_mean"],
            data["x_std"],
            data["y_mean"],
            data["y_std"],
            taps=taps,
            inputs=_inputs(data, path),
            sign_canonical=_flag(data, "sign_canonical", path),
            domain_fyfz=data.get("domain_fyfz", (-np.inf, np.inf)),
            domain_alpha=data.get("domain_alpha", (-np.inf, np.inf)),
            domain_fz=data.get("domain_fz"),
            card=card,
            path=path,
            sha256=hashlib.sha256(raw).hexdigest(),
        )

    def save(self, path: str | Path, card: dict[str, Any] | None = None) -> Path:
        """Write the weights (.npz) and the model card (JSON, beside it; `card` or this model's own)."""
        path = Path(path)
        arrays: dict[str, Any] = {
            "format_version": np.int64(FORMAT_VERSION),
            "taps": np.int64(self.taps),
            "inputs": np.array(self.inputs, dtype=np.str_),
            "W1": self.W1,
            "b1": self.b1,
            "W2": self.W2,
            "b2": self.b2,
            "x_mean": self.x_mean,
            "x_std": self.x_std,
            "y_mean": np.float64(self.y_mean),
            "y_std": np.float64(self.y_std),
            "sign_canonical": np.bool_(self.sign_canonical),
            "domain_fyfz": np.asarray(self.domain_fyfz, dtype=float),
            "domain_alpha": np.asarray(self.domain_alpha, dtype=float),
            "activation": np.str_("tanh"),
        }
        if self.domain_fz is not None:
            arrays["domain_fz"] = np.asarray(self.domain_fz, dtype=float)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as fh:
            np.savez(fh, **arrays)
        card = dict(self.card if card is None else card)
        card_path(path).write_text(json.dumps(card, indent=2, sort_keys=True, default=_json_default) + "\n")
        self.path = path
        self.sha256 = hashlib.sha256(path.read_bytes()).hexdigest()
        self.card = card
        return path


def _channel_weights(own: np.ndarray | None, partner: np.ndarray | None) -> tuple[np.ndarray | None, bool]:
    """The folded first-layer weights of one input channel and whether they are in pair form (see __init__).

    own, partner: (len, H) or None. Pair form: [[own, partner], [partner, own]] (2 len, 2H), zeros for a
    missing block: row block k is the input of wheel k of the pair, column block j the hidden layer of wheel j."""
    if partner is None:
        return own, False
    if own is None:
        own = np.zeros_like(partner)
    return np.ascontiguousarray(np.block([[own, partner], [partner, own]])), True


# the model card's objects the estimator reads (trfcd/estimation/pipeline.py, arbiter.py, fusion.py)
CARD_SECTIONS = ("data", "input_ranges", "arbiter", "fusion")


def _flag(data: dict[str, np.ndarray], key: str, path: Path) -> bool:
    """A boolean scalar of the weights file (False when absent)."""
    if key not in data:
        return False
    value = np.asarray(data[key])
    if value.shape != () or value.dtype.kind not in "biu":
        raise ConfigError(f"{path}: {key} must be a boolean scalar, got shape {value.shape} of {value.dtype}")
    return bool(value)


def _inputs(data: dict[str, np.ndarray], path: Path) -> tuple[str, ...]:
    if "inputs" not in data:
        return DEFAULT_INPUTS
    a = data["inputs"]
    if a.dtype.kind != "U" or a.ndim != 1:
        raise ConfigError(f"{path}: inputs must be a 1-D string array, got dtype {a.dtype} shape {a.shape}")
    return tuple(str(v) for v in a)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _arr(value: Any, key: str, where: str, *, ndim: int | None = None, shape: tuple[int, ...] | None = None):
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {key} is not a numeric array") from None
    if shape is not None and a.shape != shape:
        raise ConfigError(f"{where}: {key} has shape {a.shape}, expected {shape}")
    if ndim is not None and a.ndim != ndim:
        raise ConfigError(f"{where}: {key} must be {ndim}-D, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: {key} contains non-finite values")
    return a.copy()


def _domain(value: Any, key: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {key} is not numeric") from None
    if a.shape != (2,) or np.isnan(a).any() or not a[0] <= a[1]:
        raise ConfigError(f"{where}: {key} must be [min, max] with min <= max, got {a.tolist()}")
    return a
