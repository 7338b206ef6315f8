"""Simulator speed figures: `sim-bridge record` of a 60 s scenario, and the batch API over 2,000 s of vehicle time."""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from sim_bridge.scenario import scenario_from_dict


def _bench_scenario(i: int, duration_s: float) -> dict:
    """A varied training-like scenario: sine steering of random amplitude/frequency, random speed and mu steps."""
    rng = np.random.default_rng(1000 + i)
    mu = [[0.0, float(rng.uniform(0.4, 1.1))], [duration_s / 2, float(rng.uniform(0.4, 1.1))]]
    return {
        "duration_s": duration_s,
        "speed_m_s": float(rng.uniform(8.0, 25.0)),
        "seed": i,
        "steering": {
            "input": "steering_wheel",
            "type": "sine",
            "amplitude": float(rng.uniform(20.0, 90.0)),
            "frequency_hz": float(rng.uniform(0.2, 0.8)),
            "start_s": 1.0,
        },
        "mu": {"all": mu},
    }


def run_bench(json_out: bool = False, batch_s: float = 2000.0, record_s: float = 60.0) -> str:
    """Measure and return a report (text or JSON). Compilation is warmed up first and not counted."""
    from sim_bridge.cli import record
    from sim_bridge.simulate import simulate, simulate_batch

    simulate(scenario_from_dict(_bench_scenario(0, 1.0), name="warmup"))  # JIT warm-up (cached on disk)
    rec = scenario_from_dict(_bench_scenario(1, record_s), name="bench_record")
    with tempfile.TemporaryDirectory() as tmp:
        figs = record(rec, None, Path(tmp) / "x.log", Path(tmp) / "x_truth.csv", progress=False)
        log_gz = record(rec, None, Path(tmp) / "x.log.gz", None, progress=False)
    n = max(1, round(batch_s / 40.0))
    scenarios = [scenario_from_dict(_bench_scenario(10 + i, batch_s / n), name=f"b{i}") for i in range(n)]
    t0 = time.perf_counter()
    results = simulate_batch(scenarios)
    batch_wall = time.perf_counter() - t0
    samples = sum(r.n for r in results)
    out = {
        "record_60s_wall_s": figs["total_s"],
        "record_x_realtime": record_s / figs["total_s"],
        "record_simulate_only_s": figs["simulate_s"],
        "record_gz_x_realtime": record_s / log_gz["total_s"],
        "batch_vehicle_s": batch_s,
        "batch_scenarios": n,
        "batch_samples": samples,
        "batch_wall_s": batch_wall,
        "batch_x_realtime": batch_s / batch_wall,
        "cpu_count": os.cpu_count(),
    }
    if json_out:
        return json.dumps(out)
    return (
        f"record {record_s:.0f} s scenario (log + truth CSV): {figs['total_s']:.2f} s wall = "
        f"{out['record_x_realtime']:.0f}x real time (simulation alone {figs['simulate_s']:.2f} s; "
        f".log.gz {out['record_gz_x_realtime']:.0f}x)\n"
        f"batch {batch_s:.0f} s of vehicle time ({n} scenarios, {samples} samples): {batch_wall:.1f} s wall = "
        f"{out['batch_x_realtime']:.0f}x real time"
    )
