# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""TDNN against NLS-Dugoff below and just above the training's lowest speed (6 m/s): would a speed gate help?

    .venv/bin/python benchmarks/low_speed.py [--speeds 4,5,6.5,8] [--model M.npz]

The training runs drive at 6-30 m/s, while the estimator counts excitation from `MIN_SPEED_M_S` (3 m/s). This
drives four manoeuvres at each speed and prints the front-wheel RMS of mu (fl / fr, from each wheel's first active
cycle) of the TDNN and of NLS-Dugoff:
- a ramp to 32 degrees of road-wheel steer over 7.5 s, on mu 0.55 and on 0.95;
- a 0.25 Hz sine of 22 degrees on 0.7;
- a left turn ramped to 26 degrees in 2 s, with mu stepping from 0.85 to 0.5 at 10 s.
A gate that hands those speeds to the NLS would pay only if the NLS column were the lower one (docs/evaluation.md,
"Tried at stop 21").
"""

from __future__ import annotations

import argparse
from typing import Any

from sim_bridge.scenario import scenario_from_dict
from sim_bridge.simulate import simulate
from trfcd.estimation.tdnn import TdnnModel
from trfcd.evaluate import rms_from_first_active, run_chain
from trfcd.training.export import default_model_path, read_card


def _ramp(to_deg: float, end_s: float) -> dict[str, Any]:
    return {
        "input": "road_wheel",
        "unit": "deg",
        "type": "ramp",
        "from": 0.0,
        "to": to_deg,
        "start_s": 0.5,
        "end_s": end_s,
    }


MANOEUVRES: dict[str, tuple[dict[str, Any], Any]] = {
    "ramp, mu 0.55": (_ramp(32.0, 8.0), 0.55),
    "ramp, mu 0.95": (_ramp(32.0, 8.0), 0.95),
    "sine, mu 0.7": (
        {"input": "road_wheel", "unit": "deg", "type": "sine", "amplitude": 22.0, "frequency_hz": 0.25, "start_s": 1.0},
        0.7,
    ),
    "turn, mu 0.85 -> 0.5": (_ramp(-26.0, 2.5), [[0.0, 0.85], [10.0, 0.5]]),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", default="4,5,6.5,8", help="comma-separated cruise speeds, m/s")
    ap.add_argument("--model", default=str(default_model_path()))
    args = ap.parse_args()
    model, card = TdnnModel.load(args.model), read_card(args.model)
    print("| manoeuvre | speed, m/s | TDNN fl / fr | NLS-Dugoff fl / fr |")
    print("|---|---|---|---|")
    for k, (name, (steering, mu)) in enumerate(MANOEUVRES.items()):
        for j, speed in enumerate(float(s) for s in args.speeds.split(",")):
            sc = scenario_from_dict(
                {
                    "duration_s": 20.0,
                    "speed_m_s": speed,
                    "seed": 950 + 4 * j + k + 1,  # a noise seed of its own per run (fixed: the docs' figures)
                    "steering": steering,
                    "mu": {"all": mu},
                },
                name=f"low_speed_{k}_{speed:g}",
            )
            run = run_chain(sc, simulate(sc), model, card=card)
            cells = []
            for m in ("tdnn", "nls_dugoff"):
                fl, fr = rms_from_first_active(run.mu[m], run.mu_true, run.status)[:2]
                cells.append(f"{fl:.3f} / {fr:.3f}")
            print(f"| {name} | {speed:g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
