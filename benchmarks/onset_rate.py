# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""What the net reads at the onset of a steer step: the steer rate, not the road (docs/evaluation.md, "Measured at
stop 24: why the J-turn's first windows read high").

    .venv/bin/python benchmarks/onset_rate.py [--model M.npz]

The J-turn probe (`benchmarks/scenarios/j_turn.toml`: 25 m/s, a road-wheel step from straight running at 2 s)
with other step sizes, ramp times and roads. For each it prints the raw window estimate (`tdnn_window`) of the
front-left wheel at its first excited cycle and 10 and 20 cycles later, and the truth's saturation |Fy| / (mu Fz)
there. Two rates, 16 and 4 degrees per second, each with three step sizes on mu 0.55, and the 4 degree step on
mu 0.3 and 1.0.
"""

from __future__ import annotations

import argparse

from sim_bridge.scenario import load_scenario, scenario_from_dict
from sim_bridge.simulate import simulate
from trfcd.estimation.tdnn import TdnnModel
from trfcd.evaluate import first_active, run_chain
from trfcd.params import load_vehicle
from trfcd.training.export import default_model_path

BASE = "benchmarks/scenarios/j_turn.toml"
START_S = 2.0
# (road-wheel step deg, ramp s, mu)
CASES = (
    (2.5, 0.15625, 0.55),
    (4.0, 0.25, 0.55),
    (6.0, 0.375, 0.55),
    (4.0, 0.25, 0.3),
    (4.0, 0.25, 1.0),
    (2.5, 0.625, 0.55),
    (4.0, 1.0, 0.55),
    (6.0, 1.5, 0.55),
    (4.0, 1.0, 0.3),
    (4.0, 1.0, 1.0),
)
LATER = (0, 10, 20)  # cycles after the first excited one


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(default_model_path()))
    args = ap.parse_args(argv)
    model = TdnnModel.load(args.model)
    vehicle = load_vehicle()
    base = load_scenario(BASE)
    print(
        "| step (deg) in ramp (s) | rate (deg/s) | mu | window fl at the first excited cycle, +10, +20 | saturation |"
    )
    print("|---|---|---|---|---|")
    for step, ramp, mu in CASES:
        d = {
            "duration_s": 5.0,
            "speed_m_s": base.speed_m_s,
            "seed": base.seed,
            "steering": {
                "input": "road_wheel",
                "unit": "deg",
                "type": "ramp",
                "from": 0.0,
                "to": step,
                "start_s": START_S,
                "end_s": START_S + ramp,
            },
            "mu": {"all": mu},
        }
        sc = scenario_from_dict(d, name=f"onset_{step:g}deg_{ramp:g}s_mu{mu:g}")
        res = simulate(sc, vehicle)
        run = run_chain(sc, res, model, vehicle=vehicle)
        k0 = int(first_active(run.status)[0])
        ks = [k0 + k for k in LATER if 0 <= k0 + k < run.t.size]
        win = run.mu["tdnn_window"][:, 0]
        sat = abs(run.fy_true[:, 0]) / (run.mu_true[:, 0] * run.fz_true[:, 0])
        print(
            f"| {step:g} in {ramp:g} | {step / ramp:.0f} | {mu:g} | {' / '.join(f'{win[k]:.2f}' for k in ks)} "
            f"| {' / '.join(f'{sat[k]:.2f}' for k in ks)} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
