# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Where the TDNN's error comes from: the net fed the observer's inputs, or the simulator's true ones.

    .venv/bin/python benchmarks/truth_inputs.py [SCENARIO] [--model M.npz]

Per constant-mu segment of the scenario (from 1 s after each change, excited cycles of fl), the bias of the net's
raw window output (before the fusion) on fl / fr, with its input channels taken from:

- `observer`: the estimator's own chain (EKF forces, eq. 1 slip, 5 Hz filter), as at run time;
- `truth`: the simulator's true Fy, Fz and slip angle, through the same 5 Hz filter;
- `true alpha`, `true Fy/Fz`, `true Fz`: one channel true, the others the observer's.

If the bias stays when every input is true, the error is not the observer's: the window does not tell mu (below
saturation the tire's curve does not depend on it), and the net answers with what its training data makes likely.
Then the true front saturation |Fy| / (mu Fz) and the observer's error of alpha (deg) and Fy/Fz per segment.
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.lowpass import LowPass
    from trfcd.estimation.pipeline import FZ_MIN_N, Estimator
    from trfcd.estimation.tdnn import TdnnModel
    from trfcd.params import load_vehicle
    from trfcd.training.dataset import ScenarioFeatures, window_inputs
    from trfcd.training.export import default_model_path

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="constant_steer_case1")
    ap.add_argument("--model", default=str(default_model_path()))
    args = ap.parse_args(argv)
    model = TdnnModel.load(args.model)
    sc = load_scenario(args.scenario)
    res = simulate(sc)
    f = Estimator(load_vehicle(), model=model).features(samples(res))
    n, t, taps = f["t"].size, f["t"], model.taps
    tr = {k: np.asarray(res.truth[k], dtype=float)[:n] for k in ("mu", "fy", "fz", "alpha")}
    y = LowPass(12).filter_batch(np.concatenate([tr["fy"], tr["fz"], tr["alpha"]], axis=1))
    true = {"fy_fz": y[:, :4] / np.maximum(y[:, 4:8], FZ_MIN_N), "alpha": y[:, 8:12], "fz": y[:, 4:8]}
    est = {"fy_fz": f["fy_fz"], "alpha": f["alpha"], "fz": f["fz"]}
    sources = {
        "observer": est,
        "truth": true,
        "true alpha": {**est, "alpha": true["alpha"]},
        "true Fy/Fz": {**est, "fy_fz": true["fy_fz"]},
        "true Fz": {**est, "fz": true["fz"]},
    }
    mu = tr["mu"]
    change = np.flatnonzero((np.diff(mu[:, :2], axis=0) != 0).any(axis=1)) + 1
    bounds = list(itertools.pairwise([0, *change.tolist(), n]))
    k = np.arange(taps - 1, n)
    k = k[f["pushed"][k]]
    idx = k[:, None] + np.arange(-taps + 1, 1)[None, :]
    excited = np.abs(f["alpha"][:, 0]) > np.deg2rad(1.0)
    print(f"{args.scenario}: bias of the net's window output, fl / fr, per segment (from 1 s after each change)")
    print("| inputs | " + " | ".join(f"mu {mu[a, 0]:.2f}" for a, _ in bounds) + " |")
    print("|---|" + "---|" * len(bounds))
    for label, src in sources.items():
        feats = ScenarioFeatures(
            name=sc.name, fy_fz=src["fy_fz"], alpha=src["alpha"], mu=mu, fz=src["fz"], valid=f["pushed"],
            segment=f["segment"], sat_true=None,
        )  # fmt: skip
        out = np.full((n, 4), np.nan)
        for w in range(4):
            x = window_inputs(feats, k, idx, np.full(k.size, w), model.inputs)
            ok = np.isfinite(x).all(axis=1)
            out[k[ok], w] = model.predict_x(x[ok])
        cells = []
        for a, b in bounds:
            m = np.zeros(n, dtype=bool)
            m[a:b] = True
            m &= (t >= t[a] + 1.0) & np.isfinite(out[:, 0]) & excited
            e = (out[m, :2] - mu[m, :2]).mean(axis=0)
            cells.append(f"{e[0]:+.3f} / {e[1]:+.3f}")
        print(f"| {label} | " + " | ".join(cells) + " |")
    sat = np.abs(tr["fy"]) / np.maximum(mu * tr["fz"], 1.0)
    print("\n| segment | true saturation fl / fr | observer alpha error, deg | observer Fy/Fz error |")
    print("|---|---|---|---|")
    for a, b in bounds:
        m = slice(a + 100, b)
        ea = np.rad2deg(np.nanmean(est["alpha"][m, :2] - true["alpha"][m, :2], axis=0))
        ef = np.nanmean(est["fy_fz"][m, :2] - true["fy_fz"][m, :2], axis=0)
        s = sat[m, :2].mean(axis=0)
        print(
            f"| mu {mu[a, 0]:.2f} | {s[0]:.2f} / {s[1]:.2f} | {ea[0]:+.3f} / {ea[1]:+.3f} | {ef[0]:+.4f} / {ef[1]:+.4f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
