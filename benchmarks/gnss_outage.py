# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""A tunnel: 70 s of straight running with the GNSS/INS, then a manoeuvre without it, on a car whose wheels roll on
another radius than the data sheet's.

    .venv/bin/python benchmarks/gnss_outage.py [--radius 0.255] [--seeds 1,2,3]

The simulated car's `[wheel] radius_m` is --radius; the estimator keeps configs/vehicle.toml (0.25 m). Without the
GNSS/INS the wheel speeds give the car's speed (trfcd.estimation.planar), so their radius matters. Straight running
reads the radii against the GNSS/INS (trfcd.estimation.alignment) and hands them to the observer for the outage.
Three variants per scenario and seed, front RMS of the published mu from the first active cycle:
- the GNSS/INS throughout;
- out from 70 s, the radii read in straight running;
- out from 70 s, the data sheet's radius (the hand-over switched off).

Scenarios: benchmarks/scenarios/tunnel_sine.toml and tunnel_turn.toml. docs/evaluation.md, "Shipped at stop 28",
has the table.
"""

from __future__ import annotations

import argparse
import dataclasses
from concurrent.futures import ProcessPoolExecutor

import numpy as np

SCENARIOS = ("benchmarks/scenarios/tunnel_sine.toml", "benchmarks/scenarios/tunnel_turn.toml")
OUTAGE_FROM_S = 70.0
VARIANTS = ("gnss throughout", "out, radii read", "out, data sheet's radius")


def _one(job: tuple[str, str, int, float]) -> float | None:
    from sim_bridge.frames import samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.pipeline import Estimator
    from trfcd.estimation.types import Input
    from trfcd.evaluate import rms_from_first_active
    from trfcd.params import load_vehicle

    variant, path, seed, radius = job
    sc = dataclasses.replace(load_scenario(path), seed=seed, vehicle_overrides={"wheel": {"radius_m": radius}})
    res = simulate(sc)
    smp = samples(res)
    t0 = smp[0].t
    if variant != VARIANTS[0]:
        smp = [s.without(Input.GNSS_VELOCITY) if s.t - t0 >= OUTAGE_FROM_S else s for s in smp]
    est = Estimator(load_vehicle())
    if variant == VARIANTS[2]:
        planar = est.observer.planar
        planar.set_rolling_radius_scales = lambda scales: None  # the hand-over switched off (this benchmark only)
    rec = est.run(smp)
    mu_true = np.asarray(res.truth["mu"], dtype=float)[: len(smp)]
    r = rms_from_first_active(rec["mu"], mu_true, rec["status"])
    return None if r[0] is None else float(np.mean(r[:2]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radius", type=float, default=0.255, help="the simulated wheels' rolling radius, m")
    ap.add_argument("--seeds", default="1,2,3")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    jobs = [(v, p, s, args.radius) for v in VARIANTS for p in SCENARIOS for s in seeds]
    with ProcessPoolExecutor(2) as ex:  # this machine's two cores
        res = list(ex.map(_one, jobs))
    print(f"wheels on {args.radius} m (data sheet 0.25 m); front RMS of the published mu, seeds {args.seeds}")
    print("| scenario | " + " | ".join(VARIANTS) + " |")
    print("|---|" + "---|" * len(VARIANTS))
    for p in SCENARIOS:
        cells = []
        for v in VARIANTS:
            vals = [r for (vv, pp, _, _), r in zip(jobs, res) if vv == v and pp == p and r is not None]
            cells.append(f"{np.mean(vals):.4f}")
        print(f"| {p.split('/')[-1]} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
