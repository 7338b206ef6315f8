"""``trfcd evaluate [--json] [--plots DIR] [SCENARIO ...]``: score the estimator against simulator truth.

Simulates the paper's three scenarios (ramp_steer, constant_steer_case1, constant_steer_case2) and any scenario
files or names given, runs the full chain on the bus signals (the Sample values the CAN decoder produces, or, with
``--bus``, the DBC-encoded frames through the daemon's decoder and cycle assembly), and prints tables shaped like
the paper's: RMS mu error per method (TDNN, NLS-Dugoff, NLS-Brush) per wheel, EKF force errors, and the TDNN's R and
mse per split from the model card. RMS of mu runs from each wheel's first active cycle (status TDNN or
NLS_FALLBACK) to the end of the scenario; a wheel that never became active reports null.

``--generalisation`` adds scenarios the TDNN was never trained on: the shipped extra manoeuvres and a set built
here (other speeds, seeds, off-grid mu, a vehicle whose parameters differ from the estimator's data sheet).
The confidence analysis pools every active cycle of every evaluated scenario and reports the RMS error of the
published mu per confidence bin.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.argtypes import optional_inputs
from trfcd.errors import TrfcdError
from trfcd.estimation.types import WHEELS, Status, input_names

log = logging.getLogger(__name__)

PAPER_SCENARIOS = ("ramp_steer", "constant_steer_case1", "constant_steer_case2")
SHIPPED_GENERALISATION = (
    "sine_steer",
    "double_lane_change",
    "slalom",
    "straight_line",
    "constant_steer_case1_right",
)
METHODS = ("tdnn", "nls_dugoff", "nls_brush")
METHOD_TITLES = {"tdnn": "TDNN", "nls_dugoff": "NLS-Dugoff", "nls_brush": "NLS-Brush"}
ACTIVE = (int(Status.TDNN), int(Status.NLS_FALLBACK))
CONFIDENCE_EDGES = (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0)


def _say(msg: str = "") -> None:
    """CLI output (this is a CLI module); stderr when stdout carries JSON."""
    sys.stdout.write(msg + "\n")


def generalisation_dicts() -> list[dict[str, Any]]:
    """Scenarios built in code that the TDNN never saw: other speeds, seeds, off-grid mu, a different car.

    They are not random: fixed settings chosen to probe one axis each, and none equals a paper scenario.
    """
    base_steer = {"input": "road_wheel", "unit": "deg"}
    return [
        {
            "name": "gen_offgrid_mu_right",
            "description": "right-hand constant steer, off-grid mu steps 0.73 -> 0.47 -> 1.08 (all wheels)",
            "duration_s": 30.0,
            "speed_m_s": 11.0,
            "seed": 1234,
            "steering": {**base_steer, "type": "ramp", "from": 0.0, "to": 11.0, "start_s": 0.5, "end_s": 2.5},
            "mu": {"all": [[0.0, 0.73], [10.0, 0.47], [20.0, 1.08]]},
        },
        {
            "name": "gen_fast_low_mu",
            "description": "left constant steer at 24 m/s on mu 0.35 -> 0.55, seed 99",
            "duration_s": 24.0,
            "speed_m_s": 24.0,
            "seed": 99,
            "steering": {**base_steer, "type": "ramp", "from": 0.0, "to": -5.5, "start_s": 0.5, "end_s": 3.0},
            "mu": {"all": [[0.0, 0.35], [12.0, 0.55]]},
        },
        {
            "name": "gen_heavy_car_split_mu",
            "description": "different car (mass +18 %, CG +16 %, yaw inertia +12 %, MF C 1.22 E -0.2 c1 -8 %), "
            "left turn, split mu left 0.95 / right 0.62",
            "duration_s": 25.0,
            "speed_m_s": 10.5,
            "seed": 4242,
            "noise_scale": 1.3,
            "steering": {**base_steer, "type": "ramp", "from": 0.0, "to": -13.5, "start_s": 0.5, "end_s": 3.5},
            "mu": {"fl": 0.95, "rl": 0.95, "fr": 0.62, "rr": 0.62},
            "vehicle": {
                "body": {"mass_kg": 1300.0, "cg_height_m": 0.58, "izz_kg_m2": 1510.0},
                "tire": {"lateral": {"C": 1.22, "E": -0.2, "stiffness_c1": 13.8}},
            },
        },
        {
            "name": "gen_sine_mu_step",
            "description": "0.3 Hz sine steer at 16 m/s, mu 1.0 -> 0.65 at t = 15 s, seed 7",
            "duration_s": 30.0,
            "speed_m_s": 16.0,
            "seed": 7,
            "steering": {**base_steer, "type": "sine", "amplitude": 7.0, "frequency_hz": 0.3, "start_s": 1.0},
            "mu": {"all": [[0.0, 1.0], [15.0, 0.65]]},
        },
    ]


@dataclass
class ChainRun:
    """One scenario through the chain: per-cycle arrays (N,4) unless noted."""

    name: str
    t: np.ndarray  # (N,) s from the scenario start
    mu_true: np.ndarray
    mu: dict[str, np.ndarray]  # method -> (N,4) the method's own estimate
    mu_published: np.ndarray
    status: np.ndarray
    status_brush: np.ndarray
    confidence: np.ndarray
    fy: np.ndarray
    fz: np.ndarray
    alpha: np.ndarray
    fy_true: np.ndarray
    fz_true: np.ndarray
    alpha_true: np.ndarray
    static_load_n: np.ndarray  # (4,)
    step_us: np.ndarray  # (N,) wall time of Estimator.step


def first_active(status: np.ndarray) -> np.ndarray:
    """Index of each wheel's first active cycle, -1 if never active. status (N,4)."""
    act = np.isin(status, ACTIVE)
    first = np.where(act.any(axis=0), act.argmax(axis=0), -1)
    return first.astype(int)


def rms_from_first_active(est: np.ndarray, truth: np.ndarray, status: np.ndarray) -> list[float | None]:
    """RMS of est - truth per wheel, from the wheel's first active cycle to the end; None if never active."""
    first = first_active(status)
    out: list[float | None] = []
    for w in range(4):
        if first[w] < 0:
            out.append(None)
            continue
        e = est[first[w] :, w] - truth[first[w] :, w]
        e = e[np.isfinite(e)]
        out.append(float(np.sqrt(np.mean(e**2))) if e.size else None)
    return out


def force_errors(run: ChainRun) -> dict[str, dict[str, float]]:
    """Fy RMS error in % of the scenario's peak |Fy| per wheel; Fz RMS error in % of the wheel's static load."""
    fy_pct, fz_pct = {}, {}
    for w, name in enumerate(WHEELS):
        ok = np.isfinite(run.fy[:, w]) & np.isfinite(run.fz[:, w])
        peak = float(np.max(np.abs(run.fy_true[:, w]))) if run.fy_true.size else float("nan")
        fy_rms = float(np.sqrt(np.mean((run.fy[ok, w] - run.fy_true[ok, w]) ** 2)))
        fz_rms = float(np.sqrt(np.mean((run.fz[ok, w] - run.fz_true[ok, w]) ** 2)))
        fy_pct[name] = 100.0 * fy_rms / peak if peak > 0 else float("nan")
        fz_pct[name] = 100.0 * fz_rms / float(run.static_load_n[w])
    return {"fy_rms_pct": fy_pct, "fz_rms_pct": fz_pct}


def scenario_report(run: ChainRun) -> dict[str, Any]:
    """The DESIGN.md object of one scenario."""
    rms: dict[str, dict[str, float | None]] = {}
    for m in METHODS:
        status = run.status_brush if m == "nls_brush" else run.status
        vals = rms_from_first_active(run.mu[m], run.mu_true, status)
        rms[m] = dict(zip(WHEELS, vals))
    return {"rms": rms, "forces": force_errors(run)}


def activation(run: ChainRun, threshold_rad: float) -> dict[str, dict[str, float | None]]:
    """Per wheel: when estimation started, and when |alpha| first crossed the threshold (estimated and true)."""
    first = first_active(run.status)
    out: dict[str, dict[str, float | None]] = {}
    for w, name in enumerate(WHEELS):

        def cross(a: np.ndarray) -> float | None:
            idx = np.flatnonzero(np.abs(a) > threshold_rad)
            return float(run.t[idx[0]]) if idx.size else None

        out[name] = {
            "start_s": float(run.t[first[w]]) if first[w] >= 0 else None,
            "alpha_est_cross_s": cross(run.alpha[:, w]),
            "alpha_true_cross_s": cross(run.alpha_true[:, w]),
        }
    return out


def confidence_analysis(runs: list[ChainRun], edges: tuple[float, ...] = CONFIDENCE_EDGES) -> dict[str, Any]:
    """RMS error of the published mu per confidence bin over every active cycle of every run (all wheels)."""
    errs, confs = [], []
    for r in runs:
        act = np.isin(r.status, ACTIVE)
        e = (r.mu_published - r.mu_true)[act]
        c = r.confidence[act]
        ok = np.isfinite(e) & np.isfinite(c)
        errs.append(e[ok])
        confs.append(c[ok])
    e = np.concatenate(errs) if errs else np.zeros(0)
    c = np.concatenate(confs) if confs else np.zeros(0)
    bins = []
    for lo, hi in itertools.pairwise(edges):
        sel = (c >= lo) & ((c < hi) if hi < edges[-1] else (c <= hi))
        n = int(sel.sum())
        bins.append(
            {
                "lo": lo,
                "hi": hi,
                "n": n,
                "rms": float(np.sqrt(np.mean(e[sel] ** 2))) if n else None,
                "p90_abs": float(np.quantile(np.abs(e[sel]), 0.9)) if n else None,
            }
        )
    rho = None
    if e.size > 10 and np.std(c) > 0:
        from scipy.stats import spearmanr

        rho = float(spearmanr(c, np.abs(e)).statistic)
    return {"bins": bins, "spearman_conf_vs_abs_error": rho, "n": int(e.size)}


def confidence_split(run: ChainRun, lo: float = 0.4, hi: float = 0.8) -> dict[str, Any]:
    """RMS error of the published mu over one run's active cycles with confidence < lo and >= hi."""
    act = np.isin(run.status, ACTIVE)
    e = run.mu_published - run.mu_true
    out: dict[str, Any] = {}
    for key, sel in ((f"below_{lo:g}", act & (run.confidence < lo)), (f"from_{hi:g}", act & (run.confidence >= hi))):
        n = int(sel.sum())
        out[key] = {"n": n, "rms": float(np.sqrt(np.mean(e[sel] ** 2))) if n else None}
    return out


# ----------------------------------------------------------------------------------------------------------------
# Running the chain


def _load_scenarios(names: list[str], generalisation: bool) -> list[Any]:
    from sim_bridge.scenario import list_scenarios, load_scenario, scenario_from_dict

    out = [load_scenario(n) for n in names]
    if generalisation:
        shipped = set(list_scenarios())
        out += [load_scenario(n) for n in SHIPPED_GENERALISATION if n in shipped and n not in names]
        out += [scenario_from_dict(d, name=d["name"], source="trfcd.evaluate") for d in generalisation_dicts()]
    return out


def _samples_from_bus(result: Any, without: int = 0) -> list[Any]:
    """The run's DBC-encoded CAN frames, decoded and assembled into Samples by the daemon's own code; the frames of
    the `without` inputs' messages (Input bits) are left out, as on a car without those sensors."""
    from sim_bridge.frames import iter_frames
    from trfcd.io.codec import InputDecoder, load_dbc
    from trfcd.io.cycles import CycleAssembler

    assembler = CycleAssembler(InputDecoder(load_dbc()))
    out: list[Any] = []
    for msg in iter_frames(result, without=without):
        out.extend(assembler.feed(msg))
    out.extend(assembler.flush())
    return out


def run_chain(
    scenario: Any,
    result: Any,
    model: Any,
    bus: bool = False,
    card: dict[str, Any] | None = None,
    vehicle: Any = None,
    car_scaling: bool = True,
    without: int = 0,
) -> ChainRun:
    """The full estimator (TDNN + Dugoff NLS, with a Brush NLS beside it) over one simulated scenario.

    vehicle: the estimator's data sheet (default configs/vehicle.toml); never the scenario's overrides.
    car_scaling: scale the net's inputs for a car it was not trained for (`Estimator`'s, the default).
    without: Input bits of sensors the car lacks (`Sample.without`; on the bus path their frames are not sent)."""
    from sim_bridge.frames import samples
    from trfcd.estimation.pipeline import Estimator
    from trfcd.params import load_vehicle

    if vehicle is None:
        vehicle = load_vehicle()
    sim_vehicle = result.vehicle
    smp = _samples_from_bus(result, without) if bus else samples(result)
    if without and not bus:
        smp = [s.without(without) for s in smp]
    spin_s = (getattr(result, "meta", None) or {}).get("spin_s")
    if spin_s is not None:  # a spinning car tells nothing about the estimator: score up to the spin only
        log.warning("%s: the car spins out at t = %.2f s; scored up to there", scenario.name, spin_s)
        smp = smp[: max(1, round(float(spin_s) / 0.01))]
    # arbiter tuning as at run time: from the model card's "arbiter" object (the data-chosen threshold)
    est = Estimator(vehicle, model=model, nls_model="dugoff", extra_nls=("brush",), car_scaling=car_scaling)
    t_start = time.perf_counter()
    rec = est.run(smp)
    wall = time.perf_counter() - t_start
    n = len(smp)
    truth = result.truth
    m = sim_vehicle.body.mass_kg * sim_vehicle.body.gravity_m_s2
    L = sim_vehicle.body.wheelbase_m
    front = m * sim_vehicle.body.b_m / (2 * L)
    rear = m * sim_vehicle.body.a_m / (2 * L)
    t = np.asarray(result.t, dtype=float)[:n]
    status = rec["status"].astype(int)
    return ChainRun(
        name=scenario.name,
        t=t - t[0],
        mu_true=np.asarray(truth["mu"], dtype=float)[:n],
        mu={
            "tdnn": rec["mu_tdnn"],
            "nls_dugoff": rec["mu_nls"],
            "nls_brush": rec["mu_nls_brush"],
            "tdnn_window": rec["mu_window"],  # the net on the latest window alone, before the fusion
        },
        mu_published=rec["mu"],
        status=status,
        status_brush=status,  # one arbiter: both NLS variants start at the same alpha threshold crossing
        confidence=rec["confidence"],
        fy=rec["fy"],
        fz=rec["fz"],
        alpha=rec["alpha"],
        fy_true=np.asarray(truth["fy"], dtype=float)[:n],
        fz_true=np.asarray(truth["fz"], dtype=float)[:n],
        alpha_true=np.asarray(truth["alpha"], dtype=float)[:n],
        static_load_n=np.array([front, front, rear, rear]),
        step_us=np.full(n, wall / max(n, 1) * 1e6),
    )


def evaluate(
    scenario_names: list[str],
    model_path: Path | None = None,
    generalisation: bool = False,
    bus: bool = False,
    progress: bool = True,
    vehicle_file: Path | None = None,
    car_scaling: bool = True,
    without: int = 0,
) -> tuple[dict[str, Any], list[ChainRun], dict[str, Any]]:
    """Simulate, run, score. Returns (the DESIGN.md report + extras, the runs, the model card).

    vehicle_file: the car's data sheet (default configs/vehicle.toml): the estimator's parameters, and the car
    each scenario's [vehicle] overrides apply to. car_scaling, without: see `run_chain`."""
    from sim_bridge.simulate import simulate_batch
    from trfcd.estimation.pipeline import car_input_scales, trained_car_record
    from trfcd.estimation.tdnn import TdnnModel
    from trfcd.params import load_vehicle, vehicle_record
    from trfcd.training.export import default_model_path, read_card

    path = Path(model_path) if model_path else default_model_path()
    if not path.exists():
        raise TrfcdError(f"{path}: model file not found (train one with `trfcd train`)")
    model = TdnnModel.load(path)
    card = read_card(path)
    vehicle = load_vehicle(vehicle_file)
    scenarios = _load_scenarios(scenario_names, generalisation)
    results = simulate_batch(scenarios, vehicle, progress=progress)
    runs = []
    from tqdm import tqdm

    for sc, res in tqdm(
        list(zip(scenarios, results)), desc="evaluate", unit="scenario", disable=not progress, leave=False
    ):
        runs.append(
            run_chain(sc, res, model, bus=bus, card=card, vehicle=vehicle, car_scaling=car_scaling, without=without)
        )
    report: dict[str, Any] = {"scenarios": {r.name: scenario_report(r) for r in runs}}
    if without:  # beside the contract: the sensors the evaluated car lacks
        report["without"] = input_names(without)
    # beside the contract: the TDNN on its latest window alone, without the fusion over time
    report["tdnn_window_rms"] = {
        r.name: dict(zip(WHEELS, rms_from_first_active(r.mu["tdnn_window"], r.mu_true, r.status))) for r in runs
    }
    # beside the contract: the published mu, the arbiter's choice (the TDNN's, or the NLS's in NLS_FALLBACK)
    report["published_rms"] = {
        r.name: dict(zip(WHEELS, rms_from_first_active(r.mu_published, r.mu_true, r.status))) for r in runs
    }
    fit = card.get("fit", {})
    report["tdnn_fit"] = {
        "R": {k: fit.get(k, {}).get("R") for k in ("training", "validation", "test", "total")},
        "mse": {k: fit.get(k, {}).get("mse") for k in ("training", "validation", "test", "total")},
    }
    thr = math.radians(1.0)
    report["activation"] = {r.name: activation(r, thr) for r in runs}
    report["confidence"] = confidence_analysis(runs)
    report["confidence"]["by_scenario"] = {r.name: confidence_split(r) for r in runs}
    # beside the contract: which car and net were scored (the car's parameter digest, as the model card's)
    # and how the net's inputs were scaled for this car (null: not scaled; car_input_scales)
    scales = car_input_scales(model, vehicle) if car_scaling else None
    report["estimator"] = {
        "vehicle": vehicle_record(vehicle_file, vehicle),
        "model": {
            "file": str(path),
            "trained_for": trained_car_record(model).get("digest"),
            "input_scales": None
            if scales is None
            else {"alpha": [scales[0][0], scales[0][2]], "fz": [scales[1][0], scales[1][2]]},
        },
    }
    return report, runs, card


# ----------------------------------------------------------------------------------------------------------------
# Output


def _fmt(x: float | None, spec: str = ".4f") -> str:
    return "   -  " if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def format_tables(report: dict[str, Any]) -> str:
    lines: list[str] = []
    for name, sc in report["scenarios"].items():
        lines.append(f"RMS error of the estimated friction - {name}")
        lines.append(f"  {'Methodology':<12}" + "".join(f"{'mu_' + w:>9}" for w in WHEELS))
        for m in METHODS:
            vals = sc["rms"][m]
            lines.append(f"  {METHOD_TITLES[m]:<12}" + "".join(f"{_fmt(vals[w]):>9}" for w in WHEELS))
        for key, title in (("tdnn_window_rms", "(window)"), ("published_rms", "published")):
            if name in report.get(key, {}):
                vals = report[key][name]
                lines.append(f"  {title:<12}" + "".join(f"{_fmt(vals[w]):>9}" for w in WHEELS))
        f = sc["forces"]
        lines.append(f"  {'Fy RMS %pk':<12}" + "".join(f"{_fmt(f['fy_rms_pct'][w], '.2f'):>9}" for w in WHEELS))
        lines.append(f"  {'Fz RMS %st':<12}" + "".join(f"{_fmt(f['fz_rms_pct'][w], '.2f'):>9}" for w in WHEELS))
        act = report.get("activation", {}).get(name)
        if act:
            lines.append(
                "  start [s]   "
                + "".join(f"{_fmt(act[w]['start_s'], '.2f'):>9}" for w in WHEELS)
                + "   (|alpha| > 1 deg at "
                + ", ".join(f"{_fmt(act[w]['alpha_est_cross_s'], '.2f')}" for w in WHEELS[:2])
                + " s, fl fr)"
            )
        lines.append("")
    fit = report["tdnn_fit"]
    lines.append("TDNN fit (model card)")
    lines.append(f"  {'':<11}{'R':>9}{'mse':>12}")
    for k in ("training", "validation", "test", "total"):
        lines.append(f"  {k:<11}{_fmt(fit['R'][k]):>9}{_fmt(fit['mse'][k], '.3e'):>12}")
    conf = report.get("confidence")
    if conf:
        lines.append("")
        lines.append("Published mu error by confidence (all active cycles, all wheels, all scenarios)")
        lines.append(f"  {'confidence':<12}{'n':>8}{'RMS':>9}{'p90 |e|':>9}")
        for b in conf["bins"]:
            lines.append(f"  {b['lo']:.1f}-{b['hi']:.1f}    {b['n']:>8}{_fmt(b['rms']):>9}{_fmt(b['p90_abs']):>9}")
        lines.append(f"  Spearman(confidence, |error|) = {_fmt(conf['spearman_conf_vs_abs_error'], '.3f')}")
    return "\n".join(lines)


def write_plots(out_dir: Path, runs: list[ChainRun], card: dict[str, Any], report: dict[str, Any]) -> list[Path]:
    from trfcd import plots

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    errors: dict[str, np.ndarray] = {}
    for r in runs:
        extra = {"NLS-Dugoff": r.mu["nls_dugoff"], "NLS-Brush": r.mu["nls_brush"]}
        written.append(
            plots.plot_mu(
                out_dir / f"mu_{r.name}.png",
                r.t,
                r.mu["tdnn"],
                r.status,
                r.mu_true,
                title=f"{r.name}: TDNN vs NLS and truth (background: published status)",
                extra=extra,
                est_label="TDNN",
            )
        )
        written.append(
            plots.plot_forces(
                out_dir / f"forces_{r.name}.png",
                r.t,
                {"fy": r.fy, "fz": r.fz, "alpha": r.alpha},
                {"fy": r.fy_true, "fz": r.fz_true, "alpha": r.alpha_true},
                title=f"{r.name}: EKF forces and filtered slip angle vs truth",
            )
        )
        act = np.isin(r.status, ACTIVE)
        key = r.name if r.name in PAPER_SCENARIOS else "other scenarios (pooled)"
        errors[key] = np.concatenate([errors.get(key, np.zeros(0)), (r.mu_true - r.mu["tdnn"])[act]])
    hist = card.get("error_histogram")
    written.append(
        plots.plot_error_histogram(
            out_dir / "tdnn_error_histogram.png",
            errors,
            binned=hist,
            title="TDNN error (target - output): data set splits and evaluation scenarios",
        )
    )
    conf = report["confidence"]
    edges = np.array([b["lo"] for b in conf["bins"]] + [conf["bins"][-1]["hi"]])
    series = {"all scenarios": np.array([np.nan if b["rms"] is None else b["rms"] for b in conf["bins"]])}
    paper = [r for r in runs if r.name in PAPER_SCENARIOS]
    if paper and len(paper) < len(runs):
        pc = confidence_analysis(paper)
        series["the paper's three"] = np.array([np.nan if b["rms"] is None else b["rms"] for b in pc["bins"]])
    written.append(
        plots.plot_confidence(
            out_dir / "confidence.png",
            edges,
            series,
            np.array([b["n"] for b in conf["bins"]]),
            title="RMS error of the published mu by confidence (active wheel-cycles)",
        )
    )
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenarios", nargs="*", metavar="SCENARIO", help="more scenario names or TOML files")
    parser.add_argument("--json", action="store_true", help="print the DESIGN.md JSON object only")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write PNG figures into DIR")
    parser.add_argument("--model", type=Path, help="TDNN weights .npz (default trfcd/models/tdnn.npz)")
    parser.add_argument(
        "--generalisation", action="store_true", help="add unseen manoeuvres, speeds, seeds, mu and vehicle"
    )
    parser.add_argument("--only", action="store_true", help="evaluate only the SCENARIOs given (not the paper's)")
    parser.add_argument(
        "--vehicle",
        type=Path,
        metavar="FILE",
        help="the car's data sheet (default configs/vehicle.toml): the estimator's, and the car the scenarios drive",
    )
    parser.add_argument(
        "--no-car-scaling",
        action="store_true",
        help="hand a net trained for another car this car's slip angles and loads unscaled (as before stop 16)",
    )
    parser.add_argument("--bus", action="store_true", help="go through DBC-encoded CAN frames and the decoder")
    parser.add_argument(
        "--without",
        type=optional_inputs,
        default=0,
        metavar="INPUT[,INPUT]",
        help="a car without these sensors: suspension, gnss_velocity, wheel_speed, torque (never received)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    names = list(args.scenarios) if args.only else [*PAPER_SCENARIOS, *(s for s in args.scenarios)]
    if not names and not args.generalisation:
        raise TrfcdError("no scenario to evaluate")
    if args.plots:  # before the scenarios run, not after
        from trfcd.io.outputs import check_output_paths

        check_output_paths({}, {"--plots": args.plots}, folders=("--plots",))
    t0 = time.perf_counter()
    report, runs, card = evaluate(
        names,
        model_path=args.model,
        generalisation=args.generalisation,
        bus=args.bus,
        progress=not args.no_progress and not args.json,
        vehicle_file=args.vehicle,
        car_scaling=not args.no_car_scaling,
        without=args.without,
    )
    if args.plots:
        paths = write_plots(Path(args.plots), runs, card, report)
        log.info("wrote %d figures to %s", len(paths), args.plots)
    if args.json:
        _say(json.dumps(clean_json(report), indent=2, allow_nan=False))
    else:
        _say(format_tables(report))
        _say(f"\n({len(runs)} scenarios in {time.perf_counter() - t0:.1f} s)")
    return 0


def clean_json(o: Any) -> Any:
    """Plain JSON types: numpy scalars to Python, non-finite floats to null."""
    if isinstance(o, dict):
        return {str(k): clean_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean_json(v) for v in o]
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, float | np.floating):
        return float(o) if math.isfinite(float(o)) else None
    return o
