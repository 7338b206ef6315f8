# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""The paper's three scenarios over sensor-noise seeds: how much of a front-wheel RMS is the one shipped seed.

    .venv/bin/python benchmarks/paper_seeds.py [--seeds 0,1,2,3,4] [--model M.npz] [SCENARIO ...]

`trfcd evaluate` scores each scenario with the seed in its file. The sensor noise (GNSS error, IMU bias) of
that one draw moves the slip angles and so the estimate. This runs the same scenarios with other noise seeds
through the same chain (`trfcd.evaluate.run_chain`, from the bus signals) and prints the TDNN, NLS-Dugoff and
NLS-Brush RMS of mu from each wheel's first active cycle, fl / fr, per seed, then the range over the seeds.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from sim_bridge.scenario import load_scenario
from sim_bridge.simulate import simulate
from trfcd.estimation.tdnn import TdnnModel
from trfcd.evaluate import rms_from_first_active, run_chain
from trfcd.training.export import default_model_path, read_card

PAPER = ("ramp_steer", "constant_steer_case1", "constant_steer_case2")
METHODS = ("tdnn", "nls_dugoff", "nls_brush")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=list(PAPER))
    ap.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated noise seeds")
    ap.add_argument("--model", default=str(default_model_path()))
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    model, card = TdnnModel.load(args.model), read_card(args.model)
    print("| scenario | seed | " + " | ".join(f"{m} fl / fr" for m in METHODS) + " |")
    print("|---|---|" + "---|" * len(METHODS))
    for name in args.scenarios:
        base = load_scenario(name)
        per_method: dict[str, list[list[float]]] = {m: [] for m in METHODS}
        for seed in seeds:
            sc = dataclasses.replace(base, seed=seed)
            run = run_chain(sc, simulate(sc), model, card=card)
            cells = []
            for m in METHODS:
                fl, fr = rms_from_first_active(run.mu[m], run.mu_true, run.status)[:2]
                per_method[m].append([fl, fr])
                cells.append(f"{fl:.3f} / {fr:.3f}")
            print(f"| {name} | {seed} | " + " | ".join(cells) + " |")
        rng = []
        for m in METHODS:
            a = np.array(per_method[m], dtype=float)
            rng.append(f"{a[:, 0].min():.3f}-{a[:, 0].max():.3f} / {a[:, 1].min():.3f}-{a[:, 1].max():.3f}")
        print(f"| {name} | range | " + " | ".join(rng) + " |")


if __name__ == "__main__":
    main()
