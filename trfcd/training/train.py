"""``trfcd train``: generate the data set with the simulator, train the TDNN with torch, export .npz + model card.

The network is the paper's (section 4): 2 inputs x 50 taps (Fy/Fz and alpha, filtered, from the estimator's own
EKF chain), one hidden layer of 50 tanh neurons, a linear output; the recipe may add the current load and the
axle partner's inputs (trfcd.estimation.tdnn.INPUT_BLOCKS). The paper trained with Levenberg-Marquardt in
Matlab (1000 epochs, 7002 s). Full LM needs J^T J for 5051 weights over ~150k windows (~4e12 flop per step), far
over the 10-minute budget on 2 cores, so this trainer uses full-batch L-BFGS in float64 (a quasi-Newton method
that reaches the same kind of minimum), warm-started by a few epochs of Adam, with early stopping on the validation
split (as Matlab's trainlm does). torch is imported only here (the ``.[train]`` extra); the run time uses numpy.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.argtypes import positive_int
from trfcd.errors import TrfcdError
from trfcd.estimation.tdnn import DEFAULT_INPUTS, INPUT_BLOCKS, canonical_rows, input_layout, odd_columns
from trfcd.params import stiffness_mismatch

log = logging.getLogger(__name__)

SPLITS = ("training", "validation", "test")
LBFGS_INNER = 5  # L-BFGS iterations per validation check


def _say(msg: str) -> None:
    """CLI output (this is a CLI module)."""
    sys.stdout.write(msg + "\n")
    sys.stdout.flush()


PRECISIONS = ("float64", "float32")  # the optimiser's arithmetic (TrainConfig.precision)
LIMIT_SATURATION = 0.8  # truth |Fy| / (mu Fz) from which a window counts as near the limit (TrainConfig.limit_weight)


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser settings. Times in seconds."""

    hidden: int = 50
    seed: int = 0
    threads: int = 2
    adam_epochs: int = 30
    adam_batch: int = 1024
    adam_lr: float = 3e-3
    # outer L-BFGS steps of LBFGS_INNER iterations each: a cap on the work, the same on every machine. 150 since
    # stop 19: the 1000-scenario recipe's validation mse falls slowly up to step 251 (1.26e-2 at 150, 1.24e-2 at
    # 200, 1.23e-2 at 251), and patience stops it at 282, past the 10-minute budget; through the whole estimator
    # a net cut at 200 steps reads the held-out scenarios as the one run to 282 (within 0.0004)
    lbfgs_iters: int = 150
    patience: int = 30  # outer L-BFGS steps without a better validation mse before stopping
    # patience counts only after this many L-BFGS steps: on a new recipe the validation mse can sit flat for the
    # first 40 steps after the Adam warm start and then fall (speed_change_share 0.35: the optimiser stopped on
    # Adam's best state, step 27, with patience alone); the shipped run's best step is 272, so it is unchanged
    min_lbfgs_steps: int = 60
    weight_decay: float = 1e-6  # L2 on the weights (not biases), relative to the mse
    # an optional wall-time cap on the optimiser (Adam may use 0.3 of it). Off by default: a run it cuts depends on
    # the machine's load, while the epochs, lbfgs_iters and patience bound the work alike on every machine (the
    # recipe of stop 16: 248-288 s idle, and byte-identical weights in 683 s with the other core busy)
    time_budget_s: float | None = None
    # the optimiser's arithmetic: float32 halves the cost of each L-BFGS closure (0.23 against 0.51 s for the
    # 1000-scenario recipe's 301k windows, benchmarks/lbfgs_closure.py) and fits as well (stop 18: test mse
    # 1.448e-2 against 1.451e-2 on that recipe); the weights are exported as float64. float64 until stop 18
    precision: str = "float32"
    # the loss weight of windows whose tire works at or above LIMIT_SATURATION of its limit (truth |Fy| / (mu Fz)
    # at the window's last cycle: a training-time weight only, never an input), against 1 for the others
    limit_weight: float = 1.0

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if not self.limit_weight > 0:
            raise ValueError(f"limit_weight must be > 0, got {self.limit_weight!r}")


@dataclass
class Normalisation:
    """Affine input/output scaling, mapminmax-like (as Matlab's toolbox): x_n = (x - x_offset) / x_scale."""

    x_offset: np.ndarray  # (n_in,)
    x_scale: np.ndarray  # (n_in,)
    y_offset: float
    y_scale: float


@dataclass
class Network:
    """The trained TDNN as plain numpy arrays, exactly the fields of trfcd.estimation.tdnn.TdnnModel.

    z = (x' - x_offset) / x_scale, h = tanh(w1 z + b1), mu = (w2 h + b2) * y_scale + y_offset, where x' = s x on
    the sign-odd columns and s = sign(sum of the own alpha taps) (+1 for 0) if sign_canonical, else 1. x is
    (n_in,), the blocks of `inputs` in order (tdnn.input_layout): [Fy/Fz taps oldest..newest, alpha taps
    oldest..newest, ...].
    """

    w1: np.ndarray  # (hidden, n_in)
    b1: np.ndarray  # (hidden,)
    w2: np.ndarray  # (hidden,)
    b2: float
    norm: Normalisation
    sign_canonical: bool = False
    inputs: tuple[str, ...] = DEFAULT_INPUTS
    taps: int = 0  # 0: the paper's layout, n_in / 2

    def __post_init__(self) -> None:
        if not self.taps:
            self.taps = self.w1.shape[1] // 2


def canonicalise(x: np.ndarray, enabled: bool = True, inputs: tuple[str, ...] = DEFAULT_INPUTS) -> np.ndarray:
    """Sign canonicalisation of input rows (n, n_in): the sign-odd blocks times the sign of the own alpha window's
    sum (+1 for 0; trfcd.estimation.tdnn.canonical_sign, the run time's rule), so left and right turns share
    one domain. The taps follow from the row length and the blocks."""
    if not enabled:
        return x
    taps = _taps(x.shape[1], inputs)
    return canonical_rows(x, odd_columns(inputs, taps), dict(input_layout(inputs, taps))["alpha"])


def _taps(n_in: int, inputs: tuple[str, ...]) -> int:
    """Taps of a window block from the row length: n_in = T * (window blocks) + (current-value blocks)."""
    windows = sum(INPUT_BLOCKS[n].window for n in inputs)
    return (n_in - (len(inputs) - windows)) // windows


def fit_normalisation(x: np.ndarray, y: np.ndarray, inputs: tuple[str, ...] = DEFAULT_INPUTS) -> Normalisation:
    """Per-block affine scaling (all taps of a window share it, so the window's shape is kept): mean and
    standard deviation of the block over the training windows; output to [-1, 1] over the targets."""
    n_in = x.shape[1]
    off = np.zeros(n_in)
    sc = np.ones(n_in)
    for _, cols in input_layout(inputs, _taps(n_in, inputs)):
        block = x[:, cols]
        off[cols] = float(np.mean(block))
        sc[cols] = max(float(np.std(block)), 1e-9)
    y_off = 0.5 * (float(y.max()) + float(y.min()))
    y_sc = max(0.5 * (float(y.max()) - float(y.min())), 1e-9)
    return Normalisation(off, sc, y_off, y_sc)


def predict_numpy(net: Network, x: np.ndarray) -> np.ndarray:
    """Reference numpy forward pass on raw windows, (n, n_in) -> (n,)."""
    z = (canonicalise(x, net.sign_canonical, net.inputs) - net.norm.x_offset) / net.norm.x_scale
    return (np.tanh(z @ net.w1.T + net.b1) @ net.w2 + net.b2) * net.norm.y_scale + net.norm.y_offset


def metrics(y: np.ndarray, yhat: np.ndarray) -> dict[str, float]:
    """R (Pearson correlation of output and target, as Matlab's regression plot) and mse."""
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    degenerate = y.size < 2 or np.std(y) == 0 or np.std(yhat) == 0
    r = float("nan") if degenerate else float(np.corrcoef(y, yhat)[0, 1])
    return {"R": r, "mse": float(np.mean((y - yhat) ** 2)) if y.size else float("nan"), "n": int(y.size)}


class FullBatchLoss:
    """The training loss (train_network's loss_fn) over the whole split, its gradient written to the parameters' .grad.

    Hand-written rather than autograd: the L-BFGS closure is nearly all of the training time. It works in place on
    one (n, hidden) buffer, and in numpy rather than torch: on the AMD EPYC VM of stops 18-26 torch's MKL runs the
    two big products on a generic code path (MKL keeps its AVX2/AVX-512 branches for Intel processors) and torch's
    float32 tanh is five times numpy's. Measured at stop 26 on the recipe's 301,384 training windows x 202 inputs x
    50 hidden, float32, 2 threads: 0.31 s per call in torch, 0.16 s here, back to back (benchmarks/lbfgs_closure.py;
    numpy's OpenBLAS picks its kernels by CPU feature). It equals autograd's loss and gradient to rounding
    (tests/test_training.py). The BLAS thread count is the caller's (`_blas_threads`): fixed, for determinism.

    Model: Sequential(Linear(n_in, hidden), Tanh(), Linear(hidden, 1)); x (n, n_in), y (n,), w (n,) weights
    (torch tensors or numpy arrays, all of the parameters' dtype). Loss: sum(w (out - y)^2) / sum(w) +
    weight_decay (|W1|^2 + |W2|^2), the biases not decayed; the loss's sums in float64.
    """

    def __init__(self, model: Any, x: Any, y: Any, w: Any, weight_decay: float) -> None:
        self.w1, self.b1 = model[0].weight, model[0].bias
        self.w2, self.b2 = model[2].weight, model[2].bias
        dt = self.w1.detach().numpy().dtype
        x = _as_numpy(x)
        n, n_in = x.shape
        hidden = self.w1.shape[0]
        # x with a column of ones, in both layouts: the first layer's bias rides in its product, and each product
        # reads its operands in the layout OpenBLAS is fastest with (x1 @ W.T forward, x1.T @ dh backward)
        self.x1 = np.empty((n, n_in + 1), dtype=dt)
        self.x1[:, :n_in] = x
        self.x1[:, n_in] = 1.0
        self.x1t = np.ascontiguousarray(self.x1.T)
        self.y, self.w = (np.ascontiguousarray(_as_numpy(v), dtype=dt) for v in (y, w))
        self.w_sum = float(self.w.sum(dtype=np.float64))
        self.weight_decay = float(weight_decay)
        self._wb = np.empty((hidden, n_in + 1), dtype=dt)  # [W1 b1]
        self._a = np.empty((n, hidden), dtype=dt)  # activations, then d loss / d (W1 x + b1) without its W2 factor
        self._r = np.empty(n, dtype=dt)

    def __call__(self) -> Any:
        import torch

        lam = self.weight_decay
        w1, b1, w2, b2 = (p.detach().numpy() for p in (self.w1, self.b1, self.w2, self.b2))  # views, no copies
        a, r, wb = self._a, self._r, self._wb
        wb[:, :-1] = w1
        wb[:, -1] = b1
        np.matmul(self.x1, wb.T, out=a)
        np.tanh(a, out=a)  # hidden activations (n, hidden)
        np.matmul(a, w2[0], out=r)
        r += b2[0]
        r -= self.y  # residual (n,)
        wr = r * self.w
        reg = float(np.square(w1, dtype=np.float64).sum()) + float(np.square(w2, dtype=np.float64).sum())
        loss = float(np.dot(wr.astype(np.float64), r.astype(np.float64))) / self.w_sum + lam * reg
        g = np.multiply(wr, 2.0 / self.w_sum, out=wr)  # d loss / d out
        gw2 = (g @ a)[None, :] + (2.0 * lam) * w2
        gb2 = np.array([g.sum()], dtype=g.dtype)
        np.multiply(a, a, out=a)
        np.subtract(1.0, a, out=a)
        a *= g[:, None]  # d loss / d (W1 x + b1) is this times W2 (per column): W2 is applied to the small product
        gwb = np.matmul(self.x1t, a).T  # (hidden, n_in + 1)
        gwb *= w2.T
        gw1 = gwb[:, :-1] + (2.0 * lam) * w1
        for p, grad in ((self.w1, gw1), (self.b1, gwb[:, -1]), (self.w2, gw2), (self.b2, gb2)):
            p.grad = torch.from_numpy(np.ascontiguousarray(grad, dtype=a.dtype))
        return torch.tensor(loss, dtype=torch.float64)


def _blas_threads(threads: int) -> Any:
    """Fix numpy's BLAS (OpenBLAS) to `threads` threads for FullBatchLoss, as torch's are fixed: its products then
    sum in the same order on every run. Returns threadpoolctl's limiter (`restore_original_limits()` undoes it)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise TrfcdError("trfcd train needs threadpoolctl: pip install -e '.[train]'") from exc
    return threadpool_limits(limits=max(1, threads), user_api="blas")


def _as_numpy(v: Any) -> np.ndarray:
    """A CPU torch tensor's memory as numpy (no copy), or the array itself."""
    return v.detach().numpy() if hasattr(v, "detach") else np.asarray(v)


def _setup_torch(seed: int, threads: int) -> Any:
    # MKL picks its kernels and thread split at run time; on a loaded machine a dynamic split changed the
    # summation order between two runs of the same seed. Fixed threads and a fixed code path (read when MKL
    # loads, i.e. before the first torch import) make the float64 results reproducible on one machine.
    if "torch" not in sys.modules:
        os.environ.setdefault("MKL_DYNAMIC", "FALSE")
        os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")
    import torch

    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(max(1, threads))
    with contextlib.suppress(RuntimeError):  # already set (or parallel work started) in this process
        torch.set_num_interop_threads(1)
    return torch


def train_network(
    x: np.ndarray,
    y: np.ndarray,
    split: np.ndarray,
    cfg: TrainConfig,
    sample_weight: np.ndarray | None = None,
    progress: bool = True,
    sign_canonical: bool = False,
    inputs: tuple[str, ...] = DEFAULT_INPUTS,
) -> tuple[Network, dict[str, Any]]:
    """Train on rows with split == 0, early-stop on split == 1. Returns the network and the history.

    x: (n, n_in) raw inputs; y: (n,) target mu; split: (n,) 0 training, 1 validation, 2 test.
    Deterministic for cfg.seed and cfg.threads (torch deterministic algorithms, fixed thread count).
    """
    try:
        torch = _setup_torch(cfg.seed, cfg.threads)
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise TrfcdError("trfcd train needs torch: pip install -e '.[train]'") from exc
    from tqdm import tqdm

    t_start = time.perf_counter()
    tr = split == 0
    va = split == 1
    if not tr.any() or not va.any():
        raise TrfcdError("training needs non-empty training and validation splits")
    x = canonicalise(x, sign_canonical, inputs)
    norm = fit_normalisation(x[tr], y[tr], inputs)
    xn = (x - norm.x_offset) / norm.x_scale
    yn = (y - norm.y_offset) / norm.y_scale
    dt = getattr(torch, cfg.precision)
    xt = torch.from_numpy(np.ascontiguousarray(xn[tr])).to(dt)
    yt = torch.from_numpy(np.ascontiguousarray(yn[tr])).to(dt)
    xv = torch.from_numpy(np.ascontiguousarray(xn[va])).to(dt)
    yv = torch.from_numpy(np.ascontiguousarray(yn[va])).to(dt)
    sw = np.ones(int(tr.sum())) if sample_weight is None else np.asarray(sample_weight, dtype=float)[tr]
    wt = torch.from_numpy(sw / sw.mean()).to(dt)

    gen = torch.Generator().manual_seed(cfg.seed)
    n_in = x.shape[1]
    model = torch.nn.Sequential(
        torch.nn.Linear(n_in, cfg.hidden, dtype=dt), torch.nn.Tanh(), torch.nn.Linear(cfg.hidden, 1, dtype=dt)
    )
    with torch.no_grad():  # Nguyen-Widrow-like small init, seeded
        for layer in (model[0], model[2]):
            bound = 1.0 / np.sqrt(layer.in_features)
            layer.weight.copy_(torch.empty_like(layer.weight).uniform_(-bound, bound, generator=gen))
            layer.bias.copy_(torch.empty_like(layer.bias).uniform_(-bound, bound, generator=gen))

    def loss_fn(xb: Any, yb: Any, wb: Any) -> Any:
        out = model(xb).squeeze(-1)
        mse = torch.sum(wb * (out - yb) ** 2) / torch.sum(wb)
        l2 = model[0].weight.pow(2).sum() + model[2].weight.pow(2).sum()
        return mse + cfg.weight_decay * l2

    def val_mse() -> float:
        with torch.no_grad():
            return float(torch.mean((model(xv).squeeze(-1) - yv) ** 2))

    best = {"val": float("inf"), "state": None, "iter": -1}

    def snapshot(it: int) -> bool:
        v = val_mse()
        if v < best["val"]:
            best.update(val=v, state={k: t.detach().clone() for k, t in model.state_dict().items()}, iter=it)
            return True
        return False

    # the best validation mse (mu^2) after each tenth L-BFGS step: where a step cap would have cut
    curve: dict[str, list[float]] = {"lbfgs_step": [], "best_mse": []}
    adam_epochs_run = 0
    n_tr = xt.shape[0]
    total_steps = cfg.adam_epochs + cfg.lbfgs_iters
    bar = tqdm(total=total_steps, desc="train", unit="it", disable=not progress, dynamic_ncols=True)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.adam_lr)
    for epoch in range(cfg.adam_epochs):
        perm = torch.randperm(n_tr, generator=gen)
        for i0 in range(0, n_tr, cfg.adam_batch):
            idx = perm[i0 : i0 + cfg.adam_batch]
            opt.zero_grad()
            loss = loss_fn(xt[idx], yt[idx], wt[idx])
            loss.backward()
            opt.step()
        snapshot(epoch)
        adam_epochs_run += 1
        bar.update(1)
        bar.set_postfix(val_mse=f"{best['val'] * norm.y_scale**2:.2e}", phase="adam")
        if cfg.time_budget_s is not None and time.perf_counter() - t_start > 0.3 * cfg.time_budget_s:
            bar.update(cfg.adam_epochs - epoch - 1)
            break

    if best["state"] is not None:
        model.load_state_dict(best["state"])
    # max_iter > 1: torch's LBFGS keeps its history only within one step() call's loop; one iteration per call
    # stalls after the first failed line search. Each outer step = LBFGS_INNER iterations, then a validation check.
    lbfgs = torch.optim.LBFGS(
        model.parameters(),
        lr=1.0,
        max_iter=LBFGS_INNER,
        history_size=50,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-15,
    )

    full_batch = FullBatchLoss(model, xt, yt, wt, cfg.weight_decay)

    def closure() -> Any:
        return full_batch()

    stale = 0
    stop_reason = "iterations"
    steps_run = 0
    blas = _blas_threads(cfg.threads)
    try:
        for it in range(cfg.lbfgs_iters):
            steps_run = it + 1
            loss = lbfgs.step(closure)
            improved = snapshot(cfg.adam_epochs + it)
            stale = 0 if improved else stale + 1
            if it % 10 == 9 or it == 0:
                curve["lbfgs_step"].append(it + 1)
                curve["best_mse"].append(best["val"] * norm.y_scale**2)
            bar.update(1)
            bar.set_postfix(val_mse=f"{best['val'] * norm.y_scale**2:.2e}", phase="lbfgs")
            if stale >= cfg.patience and it + 1 >= cfg.min_lbfgs_steps:
                stop_reason = "validation patience"
                break
            if cfg.time_budget_s is not None and time.perf_counter() - t_start > cfg.time_budget_s:
                stop_reason = "time budget"
                break
            if not np.isfinite(float(loss.detach())):
                stop_reason = "non-finite loss"
                break
    finally:
        blas.restore_original_limits()
    bar.close()
    model.load_state_dict(best["state"])
    w1n = model[0].weight.detach().numpy().astype(np.float64)
    b1n = model[0].bias.detach().numpy().astype(np.float64)
    w2n = model[2].weight.detach().numpy()[0].astype(np.float64)
    b2n = float(model[2].bias.detach().numpy()[0])
    net = Network(w1n, b1n, w2n, b2n, norm, sign_canonical, tuple(inputs), _taps(n_in, tuple(inputs)))
    history: dict[str, Any] = {
        "best_iteration": int(best["iter"]),
        "stop_reason": stop_reason,
        "train_seconds": time.perf_counter() - t_start,
        "adam_epochs_run": adam_epochs_run,
        "lbfgs_steps_run": steps_run,
        "validation_curve": curve,
    }
    return net, history


def torch_module(net: Network) -> Any:
    """The network as a float64 torch module on raw windows (canonicalisation and normalisation inside)."""
    import torch

    class Tdnn(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            f = lambda a: torch.nn.Parameter(torch.from_numpy(np.array(a, dtype=np.float64)), requires_grad=False)  # noqa: E731
            self.hidden = torch.nn.Linear(net.w1.shape[1], net.w1.shape[0], dtype=torch.float64)
            self.out = torch.nn.Linear(net.w1.shape[0], 1, dtype=torch.float64)
            self.hidden.weight, self.hidden.bias = f(net.w1), f(net.b1)
            self.out.weight, self.out.bias = f(net.w2[None, :]), f([net.b2])
            self.x_offset, self.x_scale = f(net.norm.x_offset), f(net.norm.x_scale)
            self.y_offset, self.y_scale = net.norm.y_offset, net.norm.y_scale
            self.alpha_cols = dict(input_layout(net.inputs, net.taps))["alpha"]
            self.odd = torch.from_numpy(odd_columns(net.inputs, net.taps))

        def forward(self, x: Any) -> Any:
            if net.sign_canonical:
                s = torch.where(x[:, self.alpha_cols].sum(dim=1) >= 0.0, 1.0, -1.0).to(x.dtype)
                x = torch.where(self.odd, x * s[:, None], x)
            z = (x - self.x_offset) / self.x_scale
            return self.out(torch.tanh(self.hidden(z))).squeeze(-1) * self.y_scale + self.y_offset

    return Tdnn().eval()


def torch_predict(net: Network, x: np.ndarray) -> np.ndarray:
    """Forward pass in torch (float64): the reference the numpy runtime must match to 1e-6."""
    import torch

    with torch.no_grad():
        return torch_module(net)(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))).numpy()


# ----------------------------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from trfcd.training.dataset import DEFAULT_CACHE_DIR, DatasetRecipe

    d = DatasetRecipe()
    c = TrainConfig()
    parser.add_argument("--out", type=Path, default=None, help="weights .npz (default trfcd/models/tdnn.npz)")
    parser.add_argument(
        "--seed", type=int, default=c.seed, help="seed of the data recipe (and of the training, unless --init-seed)"
    )
    parser.add_argument(
        "--init-seed",
        type=int,
        default=None,
        metavar="N",
        help="seed of the weights' initialisation and the Adam batches alone (default: --seed); the data set stays "
        "that of --seed",
    )
    parser.add_argument("--scenarios", type=int, default=d.n_scenarios, help="number of generated scenarios")
    parser.add_argument("--duration", type=float, default=d.duration_s, help="seconds per generated scenario")
    parser.add_argument(
        "--stride", type=positive_int, default=d.stride, help="cycles between the windows taken from a scenario"
    )
    for field, high, text in RECIPE_KNOBS:
        flag = "--" + field.replace("_", "-")
        parser.add_argument(flag, type=_bounded(0.0, high), default=getattr(d, field), help=text)
    parser.add_argument(
        "--noise-scale-uniform",
        dest="noise_scale_log",
        action="store_false",
        help="draw each run's noise scale uniform in 0.7 to --noise-scale-max (before stop 26: uniform in 0.7-1.5)",
    )
    parser.add_argument(
        "--vehicle",
        type=Path,
        default=None,
        metavar="FILE",
        help="the car's data sheet, vehicle.toml format (default configs/vehicle.toml): the estimator's parameters "
        "and the nominal car the training scenarios perturb",
    )
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE_DIR, help="dataset cache folder")
    parser.add_argument("--no-cache", action="store_true", help="regenerate the data set even if cached")
    parser.add_argument(
        "--reuse-stale-cache", action="store_true", help="use this recipe's newest cache even if the sources changed"
    )
    parser.add_argument(
        "--inputs",
        type=_inputs_arg,
        default=d.inputs,
        metavar="BLOCK,...",
        help=f"input blocks, in order (default {','.join(d.inputs)}; the paper's: fy_fz,alpha)",
    )
    parser.add_argument("--hidden", type=int, default=c.hidden, help="hidden tanh neurons")
    parser.add_argument(
        "--threads", type=int, default=c.threads, help="torch and numpy BLAS threads (fixed for determinism)"
    )
    parser.add_argument(
        "--workers", type=int, default=d.workers, help="processes for data generation and the run-time tuning searches"
    )
    parser.add_argument("--adam-epochs", type=int, default=c.adam_epochs)
    parser.add_argument(
        "--lbfgs-iters",
        type=positive_int,
        default=c.lbfgs_iters,
        metavar="N",
        help=f"at most N L-BFGS steps (default {c.lbfgs_iters}): a cap on the work, the same on every machine",
    )
    parser.add_argument(
        "--patience",
        type=positive_int,
        default=c.patience,
        help="L-BFGS steps without a better validation mse before stopping",
    )
    parser.add_argument(
        "--time-budget",
        type=_bounded(1.0, 1e7),
        default=c.time_budget_s,
        metavar="S",
        help="cap the optimiser's wall time at S seconds (default: no cap; a run the cap cuts depends on the "
        "machine's load and is not reproducible)",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=c.precision,
        help="the optimiser's arithmetic (float32: about half the time; the weights are saved as float64)",
    )
    parser.add_argument("--weight-decay", type=float, default=c.weight_decay, help="L2 on the weights (x mse)")
    parser.add_argument(
        "--limit-weight",
        type=_bounded(0.01, 100.0),
        default=c.limit_weight,
        metavar="K",
        help=f"loss weight of the windows whose tire works at >= {LIMIT_SATURATION} of its limit (truth), against 1",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--no-sign-canonical", action="store_true", help="the paper's plain input (mirror-trained)")
    parser.add_argument(
        "--no-threshold", action="store_true", help="skip the run-time tuning (fusion, arbiter) on validation runs"
    )
    parser.add_argument(
        "--select-only",
        action="store_true",
        help="keep the weights of --out (default: the shipped model); choose its fusion and arbiter tuning again",
    )


# the data recipe's shares and spreads, each a `trfcd train --FIELD-WITH-DASHES` option bounded to [0, high]:
# (DatasetRecipe field, high, help)
RECIPE_KNOBS = (
    (
        "near_limit_share",
        1.0,
        "share of scenarios driven at or past the limit (demand ratio 0.6-1.6; the rest 0.3-0.6)",
    ),
    (
        "tire_spread",
        4.0,
        "width of the simulated tires' departure from the data sheet (1: C +-5 %%, E +-0.25, c1 +-8 %%)",
    ),
    (
        "speed_change_share",
        1.0,
        "share of scenarios that brake (1-4 m/s^2, to 0.45-0.85 of their speed) or accelerate once mid-run",
    ),
    (
        "stiffness_mu_share",
        1.0,
        "share of scenarios on a tire whose cornering stiffness follows mu (K mu^p, p 0.3-1; the data sheet's: 0)",
    ),
    (
        "brush_share",
        1.0,
        "share of scenarios on a brush-model tire (the same K(Fz) and peak mu Fz, another curve between)",
    ),
    (
        "noise_scale_max",
        10.0,
        "each run's sensor noise scale is drawn in 0.7 to this (3: up to three times the simulator's MTi-100 "
        "class), log-uniform unless --noise-scale-uniform",
    ),
    (
        "low_mu_share",
        1.0,
        "share of scenarios on ice and packed snow (mu 0.1-0.3, with patches of the usual 0.3-1.2; default 0)",
    ),
    (
        "steer_ramp_min_s",
        0.8,
        "the shortest steer ramp into a constant turn or to a new step level, s (0: 0.8 and 0.2 s; a J-turn: 0.1)",
    ),
    (
        "steer_rate_rad_s",
        2.0,
        "those ramps at a road-wheel steer rate drawn within 5x either side of this, rad/s, instead of a drawn "
        "duration (0: off), so that the rate does not follow the road's mu",
    ),
    (
        "relaxation_share",
        1.0,
        "share of scenarios whose tire's lateral relaxation length is drawn log-uniform in 0.05-1 m instead of the "
        "data sheet's (default 0)",
    ),
)


def _bounded(lo: float, hi: float) -> Callable[[str], float]:
    """An argparse type: a number in [lo, hi]."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo:g}, {hi:g}], got {text}")
        return v

    return parse


def loss_weights(data: Any, limit_weight: float) -> np.ndarray:
    """Per-window loss weights: the data set's, times `limit_weight` where the tire worked at or above
    LIMIT_SATURATION of its limit (the truth's |Fy| / (mu Fz), `Dataset.sat`; a window without it counts as below)."""
    if limit_weight == 1.0:
        return data.weight
    near = np.nan_to_num(data.sat, nan=0.0) >= LIMIT_SATURATION
    return np.where(near, limit_weight, 1.0) * data.weight


def _inputs_arg(text: str) -> tuple[str, ...]:
    blocks = tuple(b.strip() for b in text.split(",") if b.strip())
    try:
        input_layout(blocks, 1)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return blocks


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The optimiser's settings from `trfcd train`'s options; its seed is --init-seed, else the recipe's --seed."""
    return TrainConfig(
        hidden=args.hidden,
        seed=args.seed if args.init_seed is None else args.init_seed,
        threads=args.threads,
        adam_epochs=args.adam_epochs,
        lbfgs_iters=args.lbfgs_iters,
        patience=args.patience,
        time_budget_s=args.time_budget,
        weight_decay=args.weight_decay,
        precision=args.precision,
        limit_weight=args.limit_weight,
    )


def recipe_from_args(args: argparse.Namespace) -> Any:
    """The data recipe (trfcd.training.dataset.DatasetRecipe) from `trfcd train`'s options; its seed is --seed."""
    from trfcd.training.dataset import DatasetRecipe

    return DatasetRecipe(
        n_scenarios=args.scenarios,
        duration_s=args.duration,
        stride=args.stride,
        seed=args.seed,
        workers=args.workers,
        inputs=args.inputs,
        **{field: getattr(args, field) for field, _, _ in RECIPE_KNOBS},
        noise_scale_log=args.noise_scale_log,
        vehicle_file=str(args.vehicle.resolve()) if args.vehicle else "",
    )


def run(args: argparse.Namespace) -> int:
    if args.select_only:
        return run_select_only(args)
    from trfcd.training import dataset as ds
    from trfcd.training.export import default_model_path, error_histogram, write_model

    t0 = time.perf_counter()
    recipe = recipe_from_args(args)
    vehicle = ds.recipe_vehicle(recipe)  # a bad vehicle file fails here, in one line, before any simulation
    for problem in stiffness_mismatch(vehicle):  # the simulated tire and the estimator's prior would disagree
        log.warning("%s: %s", recipe.vehicle_file or "configs/vehicle.toml", problem)
    data = ds.build_dataset(
        recipe,
        cache_dir=None if args.no_cache else args.cache,
        progress=not args.no_progress,
        reuse_stale_cache=args.reuse_stale_cache,
    )
    t_data = time.perf_counter() - t0
    cfg = train_config(args)
    canonical = not args.no_sign_canonical
    if canonical:  # a mirrored window canonicalises to its original: train on each once
        data = data.subset(~data.mirrored)
    _say(
        f"data set: {data.y.size} windows from {data.n_scenarios} scenarios, {data.n_cycles * 0.01:.0f} s of "
        f"vehicle time ({t_data:.1f} s)"
    )
    net, history = train_network(
        data.x,
        data.y,
        data.split,
        cfg,
        loss_weights(data, cfg.limit_weight),
        progress=not args.no_progress,
        sign_canonical=canonical,
        inputs=recipe.inputs,
    )
    fit = evaluate_fit(net, data)
    out = Path(args.out) if args.out else default_model_path()
    card: dict[str, Any] = {
        "model": "TDNN (paper section 4): Fy/Fz and alpha windows (+ the blocks of architecture.inputs), "
        "1 hidden layer of tanh, linear output",
        "architecture": {
            "taps": net.taps,
            "hidden": int(net.w1.shape[0]),
            "sign_canonical": canonical,
            "inputs": list(net.inputs),
            "n_in": int(net.w1.shape[1]),
        },
        "seed": args.seed,
        "data": data.card(),
        "training": {
            **asdict(cfg),
            "optimiser": f"Adam warm start + full-batch L-BFGS (strong Wolfe), {cfg.precision}, early stop on validation",
            **history,
        },
        "fit": fit,
        "fit_test_by_saturation": fit_by_saturation(net, data),
        "error_histogram": error_histogram(net, data),
        "timing_s": {"data": t_data, "optimiser": history["train_seconds"]},
    }
    if not args.no_threshold:
        write_model(out, net, data, card)  # the selection runs the estimator with this model
        t1 = time.perf_counter()
        card.update(select_run_time_tuning(out, recipe, progress=not args.no_progress))
        card["timing_s"]["threshold"] = time.perf_counter() - t1
    card["timing_s"]["total"] = time.perf_counter() - t0
    card["training_seconds"] = card["timing_s"]["total"]
    write_model(out, net, data, card)
    _say(f"wrote {out} and {out.with_suffix('.json')}")
    _say(f"{'split':<11} {'R':>8} {'mse':>10} {'n':>8}")
    for split in (*SPLITS, "total"):
        m = fit[split]
        _say(f"{split:<11} {m['R']:8.4f} {m['mse']:10.3e} {m['n']:8d}")
    if "arbiter" in card:
        _say_tuning(card)
    t = card["timing_s"]
    _say(
        f"data {t['data']:.1f} s, optimiser {t['optimiser']:.1f} s ({history['stop_reason']}), total {t['total']:.1f} s"
    )
    return 0


def select_run_time_tuning(model_path: Path, recipe: Any, progress: bool = False) -> dict[str, Any]:
    """The card's "fusion" and "arbiter" entries, chosen on the recipe's validation scenarios with this model: the
    fusion's noise model first (trfcd.training.fusion_select), then the arbiter's threshold and confidence scales
    on what the arbiter sees with that fusion (trfcd.training.threshold)."""
    from trfcd.training.dataset import mu_trained_min
    from trfcd.training.fusion_select import choose_fusion, fused_runs
    from trfcd.training.threshold import choose_disagreement_threshold, validation_runs

    runs = validation_runs(model_path, recipe, progress)
    params, fusion = choose_fusion(runs, recipe.workers)
    arbiter = choose_disagreement_threshold(fused_runs(runs, params), recipe.workers)
    arbiter["mu_trained_min"] = mu_trained_min(recipe)  # the lowest road of the training runs: the low-mu check
    return {"fusion": fusion, "arbiter": arbiter}


def _say_tuning(card: dict[str, Any]) -> None:
    fusion = card.get("fusion", {})
    if "q_per_s" in fusion:
        sel = fusion["selection"]
        chosen = sel.get("chosen", f"{fusion['q_per_s']:g}")
        rms = sel["rms_by_q"]
        _say(f"fusion (validation scenarios): {chosen}, RMS {rms[chosen]:.4f} against {rms['none']:.4f} without")
    _say(f"disagreement threshold (validation scenarios): {card['arbiter']['disagree_threshold']:.3f}")


def run_select_only(args: argparse.Namespace) -> int:
    """`trfcd train --select-only`: choose the run-time tuning of an existing model again and rewrite its card."""
    from trfcd.estimation.tdnn import TdnnModel, card_path
    from trfcd.training import dataset as ds
    from trfcd.training.export import default_model_path

    out = Path(args.out) if args.out else default_model_path()
    model = TdnnModel.load(out)
    card = dict(model.card)
    rec = card.get("data", {}).get("recipe")
    if not isinstance(rec, dict):
        raise TrfcdError(f"{card_path(out)}: the card has no data.recipe: train the model with `trfcd train`")
    known = {f.name for f in fields(ds.DatasetRecipe)}
    recipe = ds.DatasetRecipe(**{k: tuple(v) if isinstance(v, list) else v for k, v in rec.items() if k in known})
    t1 = time.perf_counter()
    card.update(select_run_time_tuning(out, recipe, progress=not args.no_progress))
    card["data"]["vehicle"] = ds.vehicle_card(recipe)  # cards older than the record get it
    # the training run's own timing stays as it was measured; the re-selection's time is kept beside it
    card.setdefault("timing_s", {})["select_only"] = time.perf_counter() - t1
    model.save(out, card)
    _say(f"rewrote {card_path(out)}")
    _say_tuning(card)
    return 0


def evaluate_fit(net: Network, data: Any) -> dict[str, dict[str, float]]:
    """R and mse per split and in total, on raw (unweighted) windows."""
    yhat = predict_numpy(net, data.x)
    fit = {name: metrics(data.y[data.split == k], yhat[data.split == k]) for k, name in enumerate(SPLITS)}
    fit["total"] = metrics(data.y, yhat)
    return fit


SAT_CLASSES = (("below_0.5", 0.0, 0.5), ("0.5-0.8", 0.5, 0.8), ("0.8-0.95", 0.8, 0.95), ("0.95_and_above", 0.95, 9.0))


def fit_by_saturation(net: Network, data: Any) -> dict[str, Any]:
    """Test-split R and mse by how close the tire worked to its limit (truth |Fy|/(mu Fz), diagnostic only): mu is
    observable only near saturation, so this separates what the data cannot tell from what the net gets wrong."""
    sat = getattr(data, "sat", np.zeros(0))
    if not np.size(sat):
        return {}
    yhat = predict_numpy(net, data.x)
    te = data.split == 2
    out: dict[str, Any] = {}
    for name, lo, hi in SAT_CLASSES:
        m = te & (sat >= lo) & (sat < hi)
        out[name] = metrics(data.y[m], yhat[m])
    m = te & (sat >= 0.8)
    out["identifiable_0.8_and_above"] = metrics(data.y[m], yhat[m])
    return out


def dumps(obj: Any) -> str:
    return json.dumps(obj, indent=2, sort_keys=False, default=float)
