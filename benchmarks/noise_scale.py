# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""The TDNN and NLS-Dugoff as the sensor noise grows beyond the training's (noise scale 0.7-1.5 per run).

    .venv/bin/python benchmarks/noise_scale.py [--scales 1,1.5,2,3] [--scenarios sine_steer,...] [--model M.npz]

Each scenario is driven with its own seed and every sensor sigma (and the encoder's quantum) times the scale
(`noise_scale`, sim_bridge.scenario.SensorParams); front-wheel RMS of mu fl / fr from the first active cycle, as
`trfcd evaluate` scores (docs/evaluation.md, "Shipped at stop 22").
"""

from __future__ import annotations

import argparse
import dataclasses


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.tdnn import TdnnModel
    from trfcd.evaluate import rms_from_first_active, run_chain
    from trfcd.params import load_vehicle
    from trfcd.training.export import default_model_path

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", default="1,1.5,2,3")
    ap.add_argument("--scenarios", default="sine_steer,double_lane_change,constant_steer_case1,ramp_steer")
    ap.add_argument("--model", default=str(default_model_path()))
    args = ap.parse_args(argv)
    vehicle = load_vehicle()
    model = TdnnModel.load(args.model)
    print("| scenario | noise scale | TDNN fl / fr | NLS-Dugoff fl / fr |")
    print("|---|---|---|---|")
    for name in args.scenarios.split(","):
        for k in (float(x) for x in args.scales.split(",")):
            sc = dataclasses.replace(load_scenario(name), noise_scale=k)
            run = run_chain(sc, simulate(sc, vehicle), model, vehicle=vehicle)
            a = rms_from_first_active(run.mu["tdnn"], run.mu_true, run.status)[:2]
            b = rms_from_first_active(run.mu["nls_dugoff"], run.mu_true, run.status)[:2]
            print(f"| {name} | {k:g} | {a[0]:.3f} / {a[1]:.3f} | {b[0]:.3f} / {b[1]:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
