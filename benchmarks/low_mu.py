# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Roads below the net's training range (ice, packed snow): the TDNN, and the published mu after the low-mu check.

    .venv/bin/python benchmarks/low_mu.py [--mu 0.1,0.15,0.2,0.25,0.28] [--model M.npz]
    .venv/bin/python benchmarks/low_mu.py --held-out [--brush-share S] [--stiffness-mu-share S] [--model M.npz]

The shipped net was trained on roads of mu 0.3-1.2. The first form drives three manoeuvres on each mu (a turn
ramped to 6 degrees of road-wheel steer at 11 m/s, a 0.3 Hz sine of 4 degrees at 13 m/s, a tight turn to 12
degrees at 7 m/s; 16 s each) and prints the front-wheel RMS of the fused TDNN and of the published mu (from each
wheel's first active cycle), and the share of front-wheel cycles in NLS_FALLBACK.

The second form looks for false alarms. It runs the held-out test scenarios of `trfcd train`'s recipe (those no
recipe of 600, 800 or 1000 scenarios trains or validates on) whose lowest mu is under 0.45. In each it counts the
front-wheel cycles where the NLS reads under 0.25 and the TDNN higher, the candidates of the low-mu check
(`trfcd.estimation.arbiter`). For those it prints two quantiles, p10 / p50 / p90:
- the NLS mu over the window's largest |Fy/Fz| (the check needs >= LOW_MU_FIT_RATIO);
- the fit's residual RMS over mu Fz (the check needs <= LOW_MU_RESIDUAL_SHARE).

The same is printed for three scenario files in benchmarks/scenarios (ice_turn, snow_sine, ice_patch_turn). The
check itself is off in this count: the model's card's arbiter runs with `mu_trained_min = 0`.
docs/evaluation.md, "Shipped at stop 22", has the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter1d

from trfcd.estimation.types import Status
from trfcd.training.export import default_model_path

MANOEUVRES: dict[str, tuple[dict[str, Any], float]] = {  # steer (road wheel, deg), speed m/s
    "turn": ({"type": "ramp", "from": 0.0, "to": 6.0, "start_s": 0.5, "end_s": 4.0}, 11.0),
    "sine": ({"type": "sine", "amplitude": 4.0, "frequency_hz": 0.3, "start_s": 1.0}, 13.0),
    "tight": ({"type": "ramp", "from": 0.0, "to": -12.0, "start_s": 0.5, "end_s": 5.0}, 7.0),
}
SCENARIO_FILES = ("ice_turn", "snow_sine", "ice_patch_turn")
CANDIDATE_BELOW = 0.25  # the shipped card's mu_trained_min 0.3 less the default low_mu_margin 0.05


def _front_rms(mu: np.ndarray, truth: np.ndarray, status: np.ndarray) -> str:
    from trfcd.evaluate import rms_from_first_active

    r = rms_from_first_active(mu, truth, status)[:2]
    return " / ".join("-" if x is None else f"{x:.3f}" for x in r)


def ice_table(mus: list[float], model: str) -> None:
    from sim_bridge.frames import samples
    from sim_bridge.scenario import scenario_from_dict
    from sim_bridge.simulate import simulate
    from trfcd.estimation.pipeline import Estimator
    from trfcd.params import load_vehicle

    vehicle = load_vehicle()
    print("| mu | manoeuvre | TDNN fl / fr | published fl / fr | NLS_FALLBACK share |")
    print("|---|---|---|---|---|")
    for k, mu in enumerate(mus):
        for j, (name, (steer, speed)) in enumerate(MANOEUVRES.items()):
            d = {
                "duration_s": 16.0,
                "speed_m_s": speed,
                "seed": 3000 + 10 * k + j,
                "steering": {"input": "road_wheel", "unit": "deg", **steer},
                "mu": {"all": mu},
            }
            res = simulate(scenario_from_dict(d, name=f"low_mu_{name}_{mu}"), vehicle)
            rec = Estimator(vehicle, model=model).run(samples(res))
            truth = np.asarray(res.truth["mu"], dtype=float)[: rec["mu"].shape[0]]
            fb = float(np.mean(rec["status"][:, :2] == int(Status.NLS_FALLBACK)))
            print(
                f"| {mu:g} | {name} | {_front_rms(rec['mu_tdnn'], truth, rec['status'])} "
                f"| {_front_rms(rec['mu'], truth, rec['status'])} | {fb:.3f} |",
                flush=True,
            )


def _candidates(name: str, smp: list[Any], model: Any) -> None:
    from trfcd.estimation.pipeline import Estimator
    from trfcd.params import load_vehicle

    vehicle = load_vehicle()
    est = Estimator(vehicle, model=model)  # the card's arbiter with the check off: what the check would see
    est = Estimator(
        vehicle, model=est.model, arbiter_params=dataclasses.replace(est.arbiter_params, mu_trained_min=0.0)
    )
    rec = est.run(smp)
    fyfz = np.abs(np.nan_to_num(rec["fy_fz"][:, :2]))
    window_max = maximum_filter1d(fyfz, size=50, axis=0, origin=24)  # over the 50 cycles up to each one
    mn, res, fz, mt = (rec[k][:, :2] for k in ("mu_nls", "nls_residual", "fz", "mu_tdnn"))
    cand = (mn < CANDIDATE_BELOW) & (mt > mn) & np.isfinite(res)
    if not cand.any():
        return
    ratio = mn[cand] / np.maximum(window_max[cand], 1e-6)
    share = res[cand] / (mn[cand] * fz[cand])
    q = (10, 50, 90)
    print(
        f"| {name} | {cand.mean():.3f} | {' / '.join(f'{x:.2f}' for x in np.percentile(ratio, q))} "
        f"| {' / '.join(f'{x:.3f}' for x in np.percentile(share, q))} |",
        flush=True,
    )


def held_out_table(model: str, brush_share: float, stiffness_mu_share: float) -> None:
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.tdnn import TdnnModel
    from trfcd.params import load_vehicle
    from trfcd.training import dataset as ds

    net = TdnnModel.load(model)
    print("| scenario | candidate share | NLS mu / window max abs(Fy/Fz) | residual / (mu Fz) |")
    print("|---|---|---|---|")
    vehicle = load_vehicle()
    for name in SCENARIO_FILES:
        path = Path(__file__).resolve().parent / "scenarios" / f"{name}.toml"
        _candidates(name, samples(simulate(load_scenario(path), vehicle)), net)
    recipe = dataclasses.replace(
        ds.DatasetRecipe(),
        n_scenarios=1000,
        brush_share=brush_share,
        stiffness_mu_share=stiffness_mu_share,
        **ds.HELD_OUT_NOISE,
    )
    for i, plan in ds.held_out_plans(recipe, (800, 600)):
        res, smp = ds.simulate_plan(plan, source="benchmark")
        mu = np.asarray(res.truth["mu"][: len(smp)], dtype=float)
        if len(smp) >= 100 and mu.min() < 0.45:
            _candidates(f"held-out {i} ({plan['kind']}, lowest mu {mu.min():.2f})", smp, net)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mu", default="0.1,0.15,0.2,0.25,0.28")
    ap.add_argument("--model", default=str(default_model_path()))
    ap.add_argument("--held-out", action="store_true", help="the false-alarm count instead of the ice table")
    ap.add_argument("--brush-share", type=float, default=0.0)
    ap.add_argument("--stiffness-mu-share", type=float, default=0.0)
    args = ap.parse_args(argv)
    if args.held_out:
        held_out_table(args.model, args.brush_share, args.stiffness_mu_share)
    else:
        ice_table([float(x) for x in args.mu.split(",")], args.model)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
