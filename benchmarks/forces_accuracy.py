# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""Force-observer accuracy against simulator truth: per-wheel Fz, Fy (and Fx) RMS errors, and the step time.

    .venv/bin/python benchmarks/forces_accuracy.py            # paper scenarios + generalisation set
    .venv/bin/python benchmarks/forces_accuracy.py --json     # machine-readable
    .venv/bin/python benchmarks/forces_accuracy.py ramp_steer slalom
    .venv/bin/python benchmarks/forces_accuracy.py --paper-only --markdown   # README table

The observer is always configured with the data-sheet car (configs/vehicle.toml); scenarios with vehicle overrides
simulate a different car than the one the observer knows. Only bus signals (sim_bridge.frames.samples) enter the
observer; truth is used only to score. Fz error is in % of the simulated car's static wheel load, Fy error in %
of the scenario's peak |Fy| on that wheel (as DESIGN.md's evaluate JSON). Targets (issue 3): front wheels
Fz <= 3 %, Fy <= 8 % on the paper scenarios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from sim_bridge.frames import samples
from sim_bridge.scenario import load_scenario, scenario_from_dict
from sim_bridge.simulate import simulate
from trfcd.estimation.forces import ForceObserver
from trfcd.estimation.types import CYCLE_S, WHEELS
from trfcd.params import load_vehicle

PAPER = ["ramp_steer", "constant_steer_case1", "constant_steer_case2"]
MF_OVERRIDE = {"tire": {"lateral": {"C": 1.45, "E": -0.2, "stiffness_c1": 13.0, "stiffness_c2": 1.3}}}
MASS_OVERRIDE = {"body": {"mass_kg": 1210.0, "izz_kg_m2": 1485.0}}


def generalisation_set() -> list:
    """Unseen manoeuvres, another noise seed, and cars that differ from the data sheet."""
    out = [load_scenario(n) for n in ("sine_steer", "slalom", "double_lane_change", "constant_steer_case1_right")]
    c2 = load_scenario("constant_steer_case2")
    out.append(dataclasses.replace(c2, name="constant_steer_case2@seed1234", seed=1234))
    ramp = load_scenario("ramp_steer")
    c1 = load_scenario("constant_steer_case1")
    for base in (ramp, c1):
        out.append(dataclasses.replace(base, name=f"{base.name}+mass10", vehicle_overrides=MASS_OVERRIDE))
        out.append(dataclasses.replace(base, name=f"{base.name}+mf", vehicle_overrides=MF_OVERRIDE))
    return out + extra_set()


def _per_wheel(fl_deg: float, fr_deg: float) -> dict:
    return {
        "input": "per_wheel",
        "unit": "deg",
        "fl": {"type": "constant", "value": fl_deg},
        "fr": {"type": "constant", "value": fr_deg},
    }


def extra_set() -> list:
    """Off-grid and edge-of-domain mu, other speeds, braking in a turn (no noise value was chosen on these)."""
    table = [
        ("cs_mu0.35_7mps", 7.0, _per_wheel(-18.36, -15.82), 0.35, None),
        ("cs_mu1.15_10mps", 10.0, _per_wheel(-12.0, -10.5), 1.15, None),
        ("cs_mu0.55_15mps", 15.0, _per_wheel(-6.0, -5.6), 0.55, None),
        ("gentle_turn_25mps", 25.0, _per_wheel(-1.0, -1.0), 0.8, None),
        (
            "sine_mu1.05_25mps",
            25.0,
            {
                "input": "steering_wheel",
                "unit": "deg",
                "type": "sine",
                "amplitude": 40,
                "frequency_hz": 1.0,
                "start_s": 2.0,
            },
            1.05,
            None,
        ),
        (
            "brake_in_turn",
            12.0,
            {"input": "road_wheel", "unit": "deg", "type": "constant", "value": -8.0},
            0.8,
            {"type": "table", "points": [[0, 12], [4, 12], [7, 8], [10, 8], [13, 12]]},
        ),
    ]
    out = []
    for i, (name, speed, steering, mu, profile) in enumerate(table):
        d = {"duration_s": 15.0, "speed_m_s": speed, "seed": 100 + i, "steering": steering, "mu": {"all": mu}}
        if profile is not None:
            d["speed_profile"] = profile
        out.append(scenario_from_dict(d, name=name))
    return out


def run_one(scenario, vehicle) -> dict:
    """Simulate, observe, score one scenario."""
    res = simulate(scenario)
    obs = ForceObserver(vehicle)
    ss = samples(res)
    n = len(ss)
    est = {k: np.zeros((n, 4)) for k in ("fx", "fy", "fz")}
    valid = np.zeros(n, dtype=bool)
    dts = np.empty(n)
    cpu = np.empty(n)
    for k, s in enumerate(ss):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        f = obs.step(s, CYCLE_S)
        dts[k] = time.perf_counter_ns() - t0
        cpu[k] = time.thread_time_ns() - c0
        est["fx"][k], est["fy"][k], est["fz"][k] = f.fx, f.fy, f.fz
        valid[k] = f.valid
    tr = res.truth
    spin_s = res.meta.get("spin_s")
    if spin_s is not None:  # the car spun out: forces after that are not a tire-estimation problem; score before
        valid &= (res.t - res.t[0]) < float(spin_s)
    sim_v = res.vehicle
    L = sim_v.body.wheelbase_m
    mg = sim_v.body.mass_kg * sim_v.body.gravity_m_s2
    static = np.array([mg * sim_v.body.b_m / (2 * L)] * 2 + [mg * sim_v.body.a_m / (2 * L)] * 2)
    peak_fy = np.abs(tr["fy"][valid]).max(axis=0)
    row = {"name": scenario.name, "valid_frac": float(valid.mean()), "spin_s": spin_s}
    for key in ("fx", "fy", "fz"):
        err = est[key][valid] - tr[key][valid]
        row[f"{key}_rms_n"] = np.sqrt(np.mean(err**2, axis=0))
    row["fz_rms_pct"] = 100.0 * row["fz_rms_n"] / static
    row["fy_rms_pct"] = 100.0 * row["fy_rms_n"] / np.maximum(peak_fy, 1.0)
    row["peak_fy_n"] = peak_fy
    row["step_us"] = dts * 1e-3
    row["cpu_us"] = cpu * 1e-3
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenarios", nargs="*", help="scenario names/paths (default: paper + generalisation set)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--paper-only", action="store_true", help="only the paper's three scenarios")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table (for the README)")
    args = ap.parse_args(argv)
    vehicle = load_vehicle()
    if args.scenarios:
        scen = [load_scenario(s) for s in args.scenarios]
    else:
        scen = [load_scenario(s) for s in PAPER] + ([] if args.paper_only else generalisation_set())
    rows = [run_one(s, vehicle) for s in scen]
    steps = np.concatenate([r["step_us"] for r in rows])
    cpu = np.concatenate([r["cpu_us"] for r in rows])
    timing = {p: float(np.percentile(steps, q)) for p, q in (("p50", 50), ("p99", 99))} | {"max": float(steps.max())}
    cpu_timing = {p: float(np.percentile(cpu, q)) for p, q in (("p50", 50), ("p99", 99))} | {"max": float(cpu.max())}
    if args.json:
        out = {
            "scenarios": {
                r["name"]: {
                    k: dict(zip(WHEELS, np.round(r[k], 3).tolist()))
                    for k in ("fz_rms_n", "fz_rms_pct", "fy_rms_n", "fy_rms_pct", "fx_rms_n", "peak_fy_n")
                }
                | {"spin_s": r["spin_s"]}
                for r in rows
            },
            "step_us": timing,
            "step_cpu_us": cpu_timing,
        }
        print(json.dumps(out, indent=1))
        return 0
    if args.markdown:
        print(
            "| scenario | "
            + " | ".join(f"Fz {w}" for w in WHEELS)
            + " | "
            + " | ".join(f"Fy {w}" for w in WHEELS)
            + " |"
        )
        print("|---" * 9 + "|")
        for r in rows:
            fz = " | ".join(f"{n:.0f} N ({p:.1f} %)" for n, p in zip(r["fz_rms_n"], r["fz_rms_pct"]))
            fy = " | ".join(f"{n:.0f} N ({p:.1f} %)" for n, p in zip(r["fy_rms_n"], r["fy_rms_pct"]))
            print(f"| {r['name']} | {fz} | {fy} |")
        print(
            f"\nRMS error vs simulator truth (Fz in % of the static load, Fy in % of the peak |Fy|); one step "
            f"{cpu_timing['p50']:.0f} us p50 / {cpu_timing['p99']:.0f} us p99 thread CPU time."
        )
        return 0
    hdr = f"{'scenario':34s} {'':6s}" + "".join(f"{w:>15s}" for w in WHEELS)
    print(hdr)
    for r in rows:
        for key, unit in (("fz", "Fz"), ("fy", "Fy")):
            cells = "".join(f"{n:8.0f}N {p:4.1f}%" for n, p in zip(r[f"{key}_rms_n"], r[f"{key}_rms_pct"]))
            label = r["name"] if key == "fz" else ("" if r["spin_s"] is None else f"  (spun at {r['spin_s']:.1f} s)")
            print(f"{label:34s} {unit:6s}{cells}")
    print(
        f"step (one ForceObserver.step, all four wheels): p50 {timing['p50']:.0f} us, p99 {timing['p99']:.0f} us, "
        f"max {timing['max']:.0f} us over {steps.size} steps (wall clock)"
    )
    print(
        f"                                      thread CPU time: p50 {cpu_timing['p50']:.0f} us, "
        f"p99 {cpu_timing['p99']:.0f} us (excludes time the process was preempted on this shared machine)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
