# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Where the NLS fit's error comes from: its inputs (the observer's or the simulator's true ones) and its C_alpha.

    .venv/bin/python benchmarks/nls_inputs.py [SCENARIO] [--vehicle benchmarks/cars/brush_tire.toml]

The fit (trfcd.estimation.nls.NlsFitter, the global search, both models) on every 10th full window of the
scenario in which a front wheel's |alpha| exceeds 1 degree, against the true mu at the window's last cycle. Its
(alpha, Fy, Fz) windows come from:

- `observer`: the estimator's own chain (EKF forces, eq. 1 slip, 5 Hz filter), as at run time;
- `truth`: the simulator's true Fy, Fz and kinematic slip angle (eq. 1), through the same 5 Hz filter;
- `true alpha`, `true forces`: one of the two true, the other the observer's.

and its C_alpha is either the data sheet's at the static load (`[estimator]`, as at run time) or the data sheet
tire's K(Fz) at the window's mean load (each wheel, each window). On a car whose tire is the fit's own model
(`--vehicle benchmarks/cars/brush_tire.toml` for NLS-Brush), the `truth` row with K(Fz) is the fit's own error.
Prints the front RMS and mean error fl / fr per model, source and C_alpha.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate_batch
    from trfcd.estimation.lowpass import LowPass
    from trfcd.estimation.nls import MODELS, NlsFitter
    from trfcd.estimation.pipeline import DEFAULT_TAPS, Estimator
    from trfcd.params import load_vehicle, tire_stiffness_at_load_n_rad

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="ramp_steer")
    ap.add_argument("--vehicle", type=Path, default=None, help="the simulated car (default configs/vehicle.toml)")
    ap.add_argument("--every", type=int, default=10, help="cycles between the windows scored")
    args = ap.parse_args(argv)
    estimator_car = load_vehicle()  # the estimator knows the data sheet only, as at run time
    res = simulate_batch([load_scenario(args.scenario)], load_vehicle(args.vehicle), progress=False)[0]
    estimator = Estimator(estimator_car, model=None)
    f = estimator.features(samples(res))
    n = f["t"].size
    tr = {k: np.asarray(res.truth[k], dtype=float)[:n] for k in ("mu", "fy", "fz", "alpha")}
    y = LowPass(12).filter_batch(np.concatenate([tr["fy"], tr["fz"], tr["alpha"]], axis=1))
    true = {"alpha": y[:, 8:12], "fy": y[:, :4], "fz": y[:, 4:8]}
    obs = {"alpha": f["alpha"], "fy": f["fy"], "fz": f["fz"]}
    sources = {
        "observer": obs,
        "truth": true,
        "true alpha": {**obs, "alpha": true["alpha"]},
        "true forces": {**obs, "fy": true["fy"], "fz": true["fz"]},
    }
    taps, thr = DEFAULT_TAPS, estimator.alpha_threshold_rad
    ends = [
        k
        for k in range(taps, n + 1, args.every)
        if f["pushed"][k - taps : k].all() and np.max(np.abs(obs["alpha"][k - taps : k, :2])) > thr
    ]
    mu_true = tr["mu"][np.array(ends) - 1, :2]
    print(f"{args.scenario} on {args.vehicle or 'configs/vehicle.toml'}: NLS front RMS fl / fr (mean error), "
          f"{len(ends)} windows")  # fmt: skip
    print("| inputs | C_alpha | " + " | ".join(f"NLS-{m.capitalize()}" for m in MODELS) + " |")
    print("|---|---|" + "---|" * len(MODELS))
    for label, src in sources.items():
        for c_label in ("static", "K(Fz)"):
            cells = []
            for model in MODELS:
                mu = np.empty((len(ends), 2))
                for j, k in enumerate(ends):
                    a, fy, fz = (src[c][k - taps : k].T for c in ("alpha", "fy", "fz"))
                    c = (
                        estimator.c_alpha
                        if c_label == "static"
                        else tire_stiffness_at_load_n_rad(estimator_car, fz.mean(axis=1))
                    )
                    mu[j] = NlsFitter(model, c).fit(a, fy, fz).mu[:2]
                e = mu - mu_true
                rms, bias = np.sqrt(np.mean(e**2, axis=0)), e.mean(axis=0)
                cells.append(f"{rms[0]:.3f} / {rms[1]:.3f} ({bias[0]:+.3f} / {bias[1]:+.3f})")
            print(f"| {label} | {c_label} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
