# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Body-velocity accuracy of the planar EKF against simulator truth: v (and u) RMS error per scenario.

    .venv/bin/python benchmarks/velocity_accuracy.py                      # five paper-type scenarios
    .venv/bin/python benchmarks/velocity_accuracy.py --bank 0.2           # + a banked road from t = 5 s
    .venv/bin/python benchmarks/velocity_accuracy.py --legacy [--bank 0.2] # the tuning before the offset states
    .venv/bin/python benchmarks/velocity_accuracy.py --gnss-sigma 0.1 --gnss-tau 0.01   # another GNSS error
    .venv/bin/python benchmarks/velocity_accuracy.py --vehicle '{"body": {"mass_kg": 1300.0}}'  # another car

Slip angles (eq. 1) take v / u: 0.05 m/s of v error at 10 m/s is 0.3 degree of slip, so v is what limits the
slip angle and, through it, the TDNN's inputs. `--bank A` adds A m/s^2 to the lateral accelerometer from t = 5 s
(taken in over 2 s), what a road banked by A / g rad does to a car that does not know the bank (0.2 m/s^2 = 2 %).
`--legacy` runs the filter as it was tuned before (GNSS velocity as white noise of 0.1 m/s, u and v process noise
3e-3 m/s per step, no specific-force offset states) for comparison. Only bus signals (sim_bridge.frames.samples)
enter the estimator; truth scores. The first second is left out (initialisation). `--gnss-sigma` / `--gnss-tau`
replace the simulated GNSS/INS velocity error (Gauss-Markov sigma per axis, m/s, and correlation time, s; the
heading part is left as it is): the filter's tuning assumes 0.05 m/s over 1 s, a real receiver may differ.
`--without-gnss` marks the GNSS/INS velocity stale on every cycle: u then comes from the wheel speeds and v from
the accelerometer and the Fy prior (planar.PlanarEKF). `--vehicle JSON` simulates a car that differs from the data sheet the estimator knows (scenario [vehicle]
overrides, e.g. `{"tire": {"lateral": {"C": 1.45, "E": -0.2, "stiffness_c1": 13.0, "stiffness_c2": 1.3}}}`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from sim_bridge.frames import samples
from sim_bridge.scenario import load_scenario
from sim_bridge.simulate import simulate
from trfcd.estimation import planar
from trfcd.estimation.pipeline import Estimator
from trfcd.estimation.types import Input
from trfcd.params import load_vehicle

SCENARIOS = ("constant_steer_case1", "slalom", "double_lane_change", "ramp_steer", "sine_steer")


def _legacy(pf: planar.PlanarEKF) -> None:
    """The tuning before the offset states (benchmark only): their covariance zero, so they stay 0."""
    pf.R[0, 0] = pf.R[1, 1] = 0.1**2
    pf._qdiag[planar.U] = pf._qdiag[planar.V] = 3e-3**2
    pf._qdiag[planar.BX] = pf._qdiag[planar.BY] = 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=list(SCENARIOS))
    ap.add_argument("--bank", type=float, default=0.0, help="lateral specific-force offset from t = 5 s, m/s^2")
    ap.add_argument("--legacy", action="store_true", help="the tuning before the specific-force offset states")
    ap.add_argument("--gnss-sigma", type=float, default=None, help="GNSS velocity Gauss-Markov sigma, m/s")
    ap.add_argument("--gnss-tau", type=float, default=None, help="GNSS velocity error correlation time, s")
    ap.add_argument("--vehicle", type=json.loads, default=None, help="simulated car's overrides (JSON)")
    ap.add_argument(
        "--without-gnss", action="store_true", help="the GNSS/INS velocity stale on every cycle (never received)"
    )
    args = ap.parse_args()
    if args.legacy:
        planar.P0_SIGMA[planar.BX] = planar.P0_SIGMA[planar.BY] = 0.0
    vehicle = load_vehicle()
    v_rms = []
    print(f"{'scenario':28s} {'v RMS m/s':>10s} {'v max':>7s} {'u RMS m/s':>10s} {'b_y end':>8s}")
    for name in args.scenarios:
        sc = load_scenario(name)
        changes = {}
        if args.gnss_sigma is not None:
            changes["gnss_velocity_sigma_m_s"] = args.gnss_sigma
        if args.gnss_tau is not None:
            changes["gnss_velocity_tau_s"] = args.gnss_tau
        if changes:
            sc = dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, **changes))
        if args.vehicle:
            sc = dataclasses.replace(sc, vehicle_overrides=args.vehicle)
        res = simulate(sc)
        truth = res.truth
        if args.bank:
            t = np.arange(len(res.signals["ay"])) * 0.01
            res.signals["ay"] = res.signals["ay"] + args.bank * np.clip((t - 5.0) / 2.0, 0.0, 1.0)
        est = Estimator(vehicle)
        pf = est.observer.planar
        if args.legacy:
            _legacy(pf)
        xs = []
        for s in samples(res):
            if args.without_gnss:
                s.stale = int(s.stale) | int(Input.GNSS_VELOCITY)
            est.step(s)
            xs.append(pf.x[[planar.U, planar.V, planar.BY]].copy())
        x = np.array(xs)[100:]
        n = len(xs)
        ev = x[:, 1] - truth["v"][100:n]
        eu = x[:, 0] - truth["u"][100:n]
        v_rms.append(float(np.sqrt(np.mean(ev**2))))
        print(f"{name:28s} {v_rms[-1]:10.4f} {np.abs(ev).max():7.3f} {np.sqrt(np.mean(eu**2)):10.4f} {x[-1, 2]:+8.3f}")
    print(f"mean v RMS {np.mean(v_rms):.4f} m/s")


if __name__ == "__main__":
    main()
