"""`trfcd bench --quick --json`: the DESIGN.md report shape (no timing assertions: speed is the bench's output)."""

import json
import math

import pytest

from trfcd import bench
from trfcd.cli import main

LATENCY_KEYS = ("tdnn_us", "tdnn_torch_us", "nls_us", "nls_scipy_us", "step_us", "cycle_us")


def _is_stats(v):
    return (
        isinstance(v, dict)
        and set(v) >= {"p50", "p99", "max"}
        and all(isinstance(v[k], float | int) and math.isfinite(v[k]) and v[k] > 0 for k in ("p50", "p99", "max"))
        and v["p50"] <= v["p99"] <= v["max"]
    )


@pytest.mark.slow
def test_quick_json_has_the_design_keys(tmp_path, capsys):
    rc = main(["bench", "--quick", "--json", "--cache", str(tmp_path / "cache"), "--plots", str(tmp_path / "png")])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    for key in (*LATENCY_KEYS, "replay_x_realtime", "frames_per_s", "load", "training_s"):
        assert key in report, key
    try:
        import torch  # noqa: F401

        has_torch = True
    except ImportError:
        has_torch = False
    for key in LATENCY_KEYS:
        if key == "tdnn_torch_us" and not has_torch:
            assert report[key] is None
            continue
        if key in ("tdnn_us", "tdnn_torch_us") and "model" in report.get("errors", {}):
            continue  # no shipped model in this checkout: the TDNN figures are null, with the reason
        assert _is_stats(report[key]), (key, report[key], report.get("errors"))
    assert report["replay_x_realtime"] > 0
    assert report["frames_per_s"] > 0
    load = report["load"]
    assert set(load) >= {"frames_per_s", "lost_cycles", "queue_overflows", "cycle_p99_us"}
    assert isinstance(load["lost_cycles"], int) and load["lost_cycles"] >= 0
    assert isinstance(load["queue_overflows"], int) and load["queue_overflows"] >= 0
    assert load["frames_per_s"] > 1000  # the injector really loaded the bus
    assert report["training_s"] is None or report["training_s"] > 0
    assert report["machine"]["cores"] >= 1 and report["machine"]["cpu"]
    # the same-windows NLS comparison: both minimisers of the same cost agree on real windows
    agree = report["detail"]["nls_scipy"]
    assert agree["wheel_fits_compared"] > 0 and agree["trfcd_cost_not_worse"] > 0.95
    if "tdnn" in report["detail"]:
        assert (tmp_path / "png" / "bench_latency_hist.png").stat().st_size > 1000
    # where the step's tail comes from: the slowest 1 % of cycles by stage, at least the mean cycle
    bd = report["detail"]["step_breakdown_mean_us"]
    slow = bd["slowest_1pct"]
    assert slow["step"] >= bd["step"] and slow["nls"] >= 0
    assert sum(v for k, v in slow.items() if k != "step") == pytest.approx(slow["step"], abs=1.0)
    assert 0.0 <= bd["nls_global_share"] <= 1.0


def test_percentiles_in_microseconds():
    ns = [1000] * 98 + [5000, 9000]
    p = bench.percentiles_us(ns)
    assert p["p50"] == 1.0 and p["max"] == 9.0 and 1.0 < p["p99"] <= 9.0
    assert math.isnan(bench.percentiles_us([])["p50"])


def test_drive_scenario_is_ten_minutes_of_mixed_driving():
    from sim_bridge.scenario import scenario_from_dict

    sc = scenario_from_dict(bench.drive_scenario_dict(600.0), name="drive")
    assert sc.duration_s == 600.0
    assert len({m for _, m in sc.mu[0]}) > 5  # several surfaces
