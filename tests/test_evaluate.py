"""trfcd evaluate: the scoring rules and the DESIGN.md JSON on a short simulated scenario."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from trfcd import evaluate as ev
from trfcd.estimation.types import WHEELS, Status

H, S = int(Status.HOLD_LOW_EXCITATION), int(Status.TDNN)


def test_rms_runs_from_each_wheels_first_active_cycle():
    n = 100
    truth = np.full((n, 4), 0.8)
    est = np.full((n, 4), 0.5)  # mu0 while holding
    status = np.full((n, 4), H)
    status[40:, 0] = S  # fl active from cycle 40
    est[40:, 0] = 0.8 + 0.1 * (-1.0) ** np.arange(60)  # +-0.1 around the truth
    status[90:, 1] = int(Status.NLS_FALLBACK)  # fr active from 90: its held 0.5 counts from there on
    status[95:, 1] = H  # ... and after it loses excitation again (held value still scored)
    rms = ev.rms_from_first_active(est, truth, status)
    assert rms[0] == pytest.approx(0.1)
    assert rms[1] == pytest.approx(0.3)
    assert rms[2] is None and rms[3] is None


def test_confidence_analysis_bins_and_rank_correlation():
    rng = np.random.default_rng(0)
    n = 4000
    conf = rng.uniform(0, 1, (n, 4))
    err = rng.normal(0, 1, (n, 4)) * (0.2 * (1 - conf) + 0.01)  # error shrinks as confidence grows
    run = ev.ChainRun(
        name="x",
        t=np.arange(n) * 0.01,
        mu_true=np.full((n, 4), 0.8),
        mu={m: np.zeros((n, 4)) for m in ev.METHODS},
        mu_published=0.8 + err,
        status=np.full((n, 4), S),
        status_brush=np.full((n, 4), S),
        confidence=conf,
        fy=np.zeros((n, 4)),
        fz=np.zeros((n, 4)),
        alpha=np.zeros((n, 4)),
        fy_true=np.zeros((n, 4)),
        fz_true=np.zeros((n, 4)),
        alpha_true=np.zeros((n, 4)),
        static_load_n=np.full(4, 3000.0),
        step_us=np.zeros(n),
    )
    out = ev.confidence_analysis([run])
    rms = [b["rms"] for b in out["bins"]]
    assert all(a > b for a, b in itertools.pairwise(rms))
    assert sum(b["n"] for b in out["bins"]) == n * 4 == out["n"]
    assert out["spearman_conf_vs_abs_error"] < -0.3


SHORT = """
name = "short_left_turn"
duration_s = 4.0
speed_m_s = 9.0
seed = 3
[steering]
input = "road_wheel"
unit = "deg"
type = "constant"
value = -14.0
[mu]
all = [[0.0, 0.9], [2.0, 0.6]]
"""


@pytest.fixture
def tiny_model(tmp_path):
    """A small (untrained, seeded) network in the shipped file format, with a model card."""
    from trfcd.training.export import to_model
    from trfcd.training.train import Network, Normalisation

    rng = np.random.default_rng(0)
    T, Hn = 50, 6
    net = Network(
        w1=rng.normal(0, 0.1, (Hn, 2 * T)),
        b1=rng.normal(0, 0.1, Hn),
        w2=rng.normal(0, 0.1, Hn),
        b2=0.0,
        norm=Normalisation(np.zeros(2 * T), np.r_[np.full(T, 0.5), np.full(T, 0.05)], 0.75, 0.45),
        sign_canonical=True,
    )
    card = {"fit": {k: {"R": 0.9, "mse": 1e-3, "n": 10} for k in ("training", "validation", "test", "total")}}
    path = tmp_path / "tdnn.npz"
    to_model(net, {"fyfz": [-1.5, 1.5], "alpha": [-0.3, 0.3]}, card).save(path, card)
    return path


@pytest.mark.slow
def test_evaluate_json_has_the_design_shape(tmp_path, tiny_model, capsys):
    scen = tmp_path / "short_left_turn.toml"
    scen.write_text(SHORT)
    parser = __import__("argparse").ArgumentParser()
    ev.add_arguments(parser)
    args = parser.parse_args([str(scen), "--only", "--json", "--model", str(tiny_model), "--plots", str(tmp_path)])
    assert ev.run(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report) >= {"scenarios", "tdnn_fit"}
    sc = report["scenarios"]["short_left_turn"]
    assert set(sc) == {"rms", "forces"}
    assert set(sc["rms"]) == {"tdnn", "nls_dugoff", "nls_brush"}
    assert set(sc["forces"]) == {"fy_rms_pct", "fz_rms_pct"}
    for block in (*sc["rms"].values(), *sc["forces"].values()):
        assert list(block) == list(WHEELS)
        for v in block.values():
            assert v is None or (isinstance(v, float) and math.isfinite(v) and v >= 0)
    # a 14 deg left turn excites the front wheels: they are scored; mu stays within the DBC range
    for m in ("tdnn", "nls_dugoff", "nls_brush"):
        assert sc["rms"][m]["fl"] is not None and sc["rms"][m]["fl"] < 2.0
    assert sc["forces"]["fz_rms_pct"]["fl"] < 25.0  # the EKF's Fz is in the right place (static load ~2.7 kN)
    assert report["tdnn_fit"]["R"] == dict.fromkeys(("training", "validation", "test", "total"), 0.9)
    assert "bins" in report["confidence"]
    assert list(report["tdnn_window_rms"]["short_left_turn"]) == list(WHEELS)  # the net before its fusion
    act = report["activation"]["short_left_turn"]["fl"]
    assert act["start_s"] is not None and act["alpha_est_cross_s"] is not None
    assert abs(act["start_s"] - act["alpha_est_cross_s"]) <= 0.55  # starts with the crossing (window fill)
    for name in ("mu_short_left_turn.png", "forces_short_left_turn.png", "tdnn_error_histogram.png", "confidence.png"):
        assert (tmp_path / name).stat().st_size > 5000


@pytest.mark.slow
def test_bus_path_gives_the_same_estimates_as_samples(tmp_path, tiny_model):
    """Through DBC-encoded frames and the daemon's decoder/cycle assembly, the chain sees the same values."""
    import tomllib

    from sim_bridge.scenario import scenario_from_dict
    from sim_bridge.simulate import simulate
    from trfcd.estimation.tdnn import TdnnModel

    d = tomllib.loads(SHORT)
    d["duration_s"] = 2.0
    sc = scenario_from_dict(d, name="short")
    res = simulate(sc)
    model = TdnnModel.load(tiny_model)
    from trfcd.estimation.types import Input

    # and a car without GNSS/INS and suspension sensors: their frames never sent, or the Samples marked so
    for without in (0, int(Input.GNSS_VELOCITY | Input.SUSPENSION)):
        a = ev.run_chain(sc, res, model, bus=False, without=without)
        b = ev.run_chain(sc, res, model, bus=True, without=without)
        assert a.mu_true.shape == b.mu_true.shape
        assert np.allclose(a.fz, b.fz, atol=1e-6) and np.allclose(a.alpha, b.alpha, atol=1e-9, equal_nan=True)
        assert np.allclose(a.mu["tdnn"], b.mu["tdnn"], atol=1e-9, equal_nan=True)
        assert np.array_equal(a.status, b.status)
    assert not np.allclose(a.fz, ev.run_chain(sc, res, model).fz, atol=1.0)  # (the loads differ without the sensors)


@pytest.mark.slow
def test_evaluate_drives_and_configures_the_car_of_the_vehicle_file(tmp_path, tiny_model):
    from trfcd.params import DEFAULT_VEHICLE_FILE, load_vehicle, vehicle_digest, vehicle_record

    scen = tmp_path / "short_left_turn.toml"
    scen.write_text(SHORT)
    text = DEFAULT_VEHICLE_FILE.read_text()
    assert "mass_kg = 1100.0" in text
    car = tmp_path / "heavy.toml"
    car.write_text(text.replace("mass_kg = 1100.0", "mass_kg = 1400.0"))
    card_file = tiny_model.with_suffix(".json")
    card = json.loads(card_file.read_text())
    card.setdefault("data", {})["vehicle"] = vehicle_record(None, load_vehicle())  # trained for the data sheet
    card_file.write_text(json.dumps(card))
    loads, scales = {}, {}
    for label, vehicle in (("default", None), ("heavy", car)):
        report, runs, _ = ev.evaluate([str(scen)], model_path=tiny_model, progress=False, vehicle_file=vehicle)
        fz = runs[0].fz[50:100].sum(axis=1)  # the observer's four loads add up to the car's weight
        loads[label] = float(np.nanmean(fz))
        assert report["estimator"]["vehicle"]["digest"] == vehicle_digest(load_vehicle(vehicle))
        scales[label] = report["estimator"]["model"]["input_scales"]
    assert scales["default"] is None
    # the same C_alpha on 1400/1100 of the load: the net reads alpha and Fz scaled by 1100/1400
    assert scales["heavy"]["alpha"] == pytest.approx([1100 / 1400] * 2, rel=1e-9)
    assert scales["heavy"]["fz"] == pytest.approx([1100 / 1400] * 2, rel=1e-9)
    plain, plain_runs, _ = ev.evaluate(
        [str(scen)], model_path=tiny_model, progress=False, vehicle_file=car, car_scaling=False
    )
    assert plain["estimator"]["model"]["input_scales"] is None  # --no-car-scaling: the net reads the car as it is
    assert not np.array_equal(plain_runs[0].mu["tdnn_window"], runs[0].mu["tdnn_window"], equal_nan=True)
    g = 9.81
    assert loads["default"] == pytest.approx(1100 * g, rel=0.03)
    assert loads["heavy"] == pytest.approx(1400 * g, rel=0.03)  # the file's car was simulated
