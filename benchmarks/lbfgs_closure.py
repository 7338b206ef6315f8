"""The L-BFGS closure of `trfcd train`: the hand-written full-batch loss and gradient (train.FullBatchLoss) against
the same loss through autograd, on the default recipe's training windows, per call.

    .venv/bin/python benchmarks/lbfgs_closure.py [--calls 5] [--threads 2] [--precision float32] [--scenarios N]
        [--ops]

--ops also times the closure's three large operations alone, in torch and in numpy on the same arrays: the forward
product x W1^T, tanh over the (windows, hidden) activations, and the backward product dh^T x (why FullBatchLoss
runs in numpy: docs/evaluation.md, "Shipped at stop 26").

Uses the recipe's cached features (out/cache; any entry of the recipe, the features do not depend on the NLS,
the TDNN or the arbiter), simulated first if there is none (about 70 s).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from trfcd.training import dataset as ds
    from trfcd.training import train as tr  # torch is imported later, by _setup_torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=tr.PRECISIONS, default=tr.TrainConfig().precision)
    ap.add_argument("--scenarios", type=int, default=ds.DatasetRecipe().n_scenarios, help="the recipe's scenario count")
    ap.add_argument("--ops", action="store_true", help="also time the three large operations, torch against numpy")
    args = ap.parse_args(argv)

    torch = tr._setup_torch(0, args.threads)
    blas = tr._blas_threads(args.threads)  # FullBatchLoss runs in numpy, on its BLAS: torch's thread count
    recipe = ds.DatasetRecipe(n_scenarios=args.scenarios)
    data = ds.build_dataset(recipe, progress=False, reuse_stale_cache=True)
    data = data.subset(~data.mirrored)
    tr_rows = data.split == 0
    x = tr.canonicalise(data.x, True, recipe.inputs)
    norm = tr.fit_normalisation(x[tr_rows], data.y[tr_rows], recipe.inputs)
    xt = torch.from_numpy(np.ascontiguousarray(((x - norm.x_offset) / norm.x_scale)[tr_rows]))
    yt = torch.from_numpy(np.ascontiguousarray(((data.y - norm.y_offset) / norm.y_scale)[tr_rows]))
    w = np.asarray(data.weight, dtype=float)[tr_rows]
    wt = torch.from_numpy(w / w.mean())
    cfg = tr.TrainConfig()
    dt = getattr(torch, args.precision)
    xt, yt, wt = xt.to(dt), yt.to(dt), wt.to(dt)
    model = torch.nn.Sequential(
        torch.nn.Linear(xt.shape[1], cfg.hidden, dtype=dt), torch.nn.Tanh(), torch.nn.Linear(cfg.hidden, 1, dtype=dt)
    )

    def autograd() -> None:
        model.zero_grad()
        out = model(xt).squeeze(-1)
        loss = torch.sum(wt * (out - yt) ** 2) / torch.sum(wt)
        loss = loss + cfg.weight_decay * (model[0].weight.pow(2).sum() + model[2].weight.pow(2).sum())
        loss.backward()

    by_hand = tr.FullBatchLoss(model, xt, yt, wt, cfg.weight_decay)
    sys.stdout.write(f"{xt.shape[0]} training windows x {xt.shape[1]} inputs, {cfg.hidden} hidden, {args.precision}, ")
    sys.stdout.write(f"{args.threads} threads\n")
    for name, fn in (("autograd", autograd), ("FullBatchLoss", by_hand), ("autograd", autograd)):
        sys.stdout.write(f"  {name:>14}: {_per_call(fn, args.calls):.3f} s per call\n")
    if args.ops:
        _ops(torch, xt, model[0].weight.detach(), args.calls)
    blas.restore_original_limits()
    return 0


def _per_call(fn, calls: int) -> float:
    """Seconds per call of fn(), after one warm-up call."""
    fn()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls


def _ops(torch, xt, w1, calls: int) -> None:
    """The closure's three large operations, each in torch and in numpy (OpenBLAS) on the same memory, ms per call."""
    x, w = xt.numpy(), w1.numpy()
    a_t = torch.empty(xt.shape[0], w1.shape[0], dtype=xt.dtype)
    a = a_t.numpy()  # the same buffer for both
    xT = np.ascontiguousarray(x.T)  # the layout FullBatchLoss keeps for the backward product
    rows = (
        ("x W1^T", lambda: torch.mm(xt, w1.T, out=a_t), lambda: np.matmul(x, w.T, out=a)),
        ("tanh (windows x hidden)", lambda: torch.tanh(a_t, out=a_t), lambda: np.tanh(a, out=a)),
        ("dh^T x", lambda: torch.mm(a_t.T, xt), lambda: np.matmul(xT, a)),
    )
    sys.stdout.write("  operation, ms per call: torch / numpy\n")
    for name, in_torch, in_numpy in rows:
        a[:] = 0.1  # finite activations for tanh
        t, n = _per_call(in_torch, calls), _per_call(in_numpy, calls)
        sys.stdout.write(f"  {name:>24}: {t * 1e3:7.1f} / {n * 1e3:7.1f}\n")


if __name__ == "__main__":
    raise SystemExit(main())
