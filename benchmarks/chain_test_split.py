# ruff: noqa: T201  (a CLI benchmark: printing its table is its job)
"""The whole estimator on the held-out test scenarios of the training recipe: the measure for a model change.

    .venv/bin/python benchmarks/chain_test_split.py [--model A.npz,B.npz] [--near-limit-share 0.85] [--speed-change-share S] [--stiffness-mu-share S]
        [--brush-share S] [--low-mu-share S] [--scenarios N [--also-held-out-at M[,M2...]]] [--no-low-mu-check] [--json]

The TDNN's R and mse are per window. What a driver sees is the published mu over a drive, after the hold and the
fusion over time. This runs every test-split scenario of `trfcd train`'s recipe (90 generated scenarios, never
trained on, never used to stop or tune) through `Estimator.run` for each model, and reports the mean over
scenarios of the per-wheel RMS of mu from the wheel's first active cycle (as `trfcd evaluate` scores), for the
fused TDNN (`mu_tdnn`), the net's latest window alone (`mu_window`) and the published mu (`mu`, with the share
of front-wheel cycles in NLS_FALLBACK), overall and per manoeuvre, and how well the
published confidence ranks the published mu's error (Spearman over every active wheel-cycle). Models trained
on another recipe share its scenarios: a recipe's knobs change how a scenario is driven, not which scenarios
exist or how they are split, so the same held-out scenarios (driven either way, `--near-limit-share`) serve
both. The scenario count is the exception: a recipe of N scenarios splits them anew, so a net trained on 800
scenarios has trained or validated on 72 of the 600-scenario recipe's 90 test scenarios. `--scenarios 800
--also-held-out-at 600` keeps the 800-scenario recipe's test scenarios that neither recipe trained or validated
on (49); `--scenarios 1000 --also-held-out-at 800,600` those that none of the three did. `--vehicle CAR.toml
[--car-only]` drives them on another car (e.g. `benchmarks/cars/imu_boot.toml`, the unit off the CG), with the
estimator told or not. `--without suspension[,gnss_velocity]` runs the estimator as on a car without those
sensors (`Sample.without`; as `trfcd evaluate --without`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from scipy.stats import spearmanr

    from trfcd.argtypes import optional_inputs
    from trfcd.estimation.pipeline import FAILED_SIGNAL_KEYS, Estimator
    from trfcd.estimation.types import Status
    from trfcd.evaluate import ACTIVE, rms_from_first_active
    from trfcd.params import load_vehicle
    from trfcd.training import dataset as ds
    from trfcd.training.export import default_model_path
    from trfcd.training.train import RECIPE_KNOBS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(default_model_path()), help="weights files, comma-separated")
    # the recipe's knobs, as `trfcd train` takes them; the sensor noise at ds.HELD_OUT_NOISE unless asked
    base = dataclasses.replace(ds.DatasetRecipe(), **ds.HELD_OUT_NOISE)
    for field, _, text in RECIPE_KNOBS:
        ap.add_argument("--" + field.replace("_", "-"), type=float, default=getattr(base, field), help=text)
    ap.add_argument(
        "--noise-scale-log", action="store_true", help="draw the noise scale log-uniform, as the recipe since stop 26"
    )
    ap.add_argument(
        "--scenarios",
        type=int,
        default=ds.DatasetRecipe().n_scenarios,
        help="the recipe's scenario count: its test split is another set of scenarios for another count",
    )
    ap.add_argument(
        "--also-held-out-at",
        type=lambda text: [int(x) for x in text.split(",") if x],
        default=[],
        metavar="N[,M...]",
        help="keep only the test scenarios that recipes of N (M, ...) scenarios do not train or validate on either",
    )
    ap.add_argument(
        "--no-low-mu-check",
        action="store_true",
        help="run each model with its card's arbiter but mu_trained_min = 0 (the arbiter's low-mu check off)",
    )
    ap.add_argument(
        "--vehicle",
        help="drive the held-out scenarios on this data sheet's car (its [mounting] too) instead of "
        "configs/vehicle.toml, and give it to the estimator unless --car-only",
    )
    ap.add_argument(
        "--car-only", action="store_true", help="with --vehicle: the estimator keeps configs/vehicle.toml (not told)"
    )
    ap.add_argument(
        "--without",
        type=optional_inputs,
        default=0,
        metavar="INPUT[,INPUT...]",
        help="a car without these sensors (never received): suspension, gnss_velocity, wheel_speed, torque",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    if args.car_only and not args.vehicle:
        ap.error("--car-only needs --vehicle")
    models = [m for m in args.model.split(",") if m]
    knobs = {field: getattr(args, field) for field, _, _ in RECIPE_KNOBS}  # how the held-out scenarios are driven
    recipe = dataclasses.replace(base, **knobs, noise_scale_log=args.noise_scale_log, n_scenarios=args.scenarios)
    test = [p for _, p in ds.held_out_plans(recipe, args.also_held_out_at)]
    car = load_vehicle(args.vehicle) if args.vehicle else None  # the simulated base car (None: the data sheet's)
    vehicle = load_vehicle() if car is None or args.car_only else car  # the estimator's data sheet
    rms: dict[str, dict[str, list[list[float]]]] = {m: defaultdict(list) for m in models}
    conf: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {m: [] for m in models}  # (confidence, |error|)
    fallback: dict[str, list[float]] = {m: [] for m in models}  # share of front-wheel cycles in NLS_FALLBACK
    checks: dict[str, dict[str, int]] = {m: dict.fromkeys(FAILED_SIGNAL_KEYS, 0) for m in models}
    kinds: list[str] = []
    changes: list[str] = []  # the cruise set speed: steady, brake, accelerate
    # the tire: "K fixed" (the data sheet's kind), "K(mu)" (--stiffness-mu-share), "brush" (--brush-share)
    tires: list[str] = []
    for plan in test:
        res, smp = ds.simulate_plan(plan, car, source="benchmark")
        n = len(smp)
        if n < 100:  # spun out at once: nothing to score
            continue
        mu = np.asarray(res.truth["mu"][:n], dtype=float)
        if args.without:  # never received: zeros, marked stale on every cycle
            smp = [q.without(args.without) for q in smp]
        kinds.append(plan["kind"])
        changes.append(plan.get("speed_change") or "steady")
        lat = plan["vehicle"].get("tire", {}).get("lateral", {})
        brush = "brush " if lat.get("model") == "brush" else ""
        tires.append(brush + ("K(mu)" if lat.get("stiffness_mu_exponent") else "K fixed"))
        for m in models:
            est = Estimator(vehicle, model=m)
            if args.no_low_mu_check:
                off = dataclasses.replace(est.arbiter_params, mu_trained_min=0.0)
                est = Estimator(vehicle, model=est.model, arbiter_params=off)
            rec = est.run(smp)
            for key, n_ep in est.sensor_report().items():  # the failed-signal checks' episodes
                if key in FAILED_SIGNAL_KEYS:
                    checks[m][key] += int(np.sum(n_ep))
            for key in ("mu_tdnn", "mu_window", "mu"):
                v = rms_from_first_active(rec[key], mu, rec["status"])
                rms[m][key].append([np.nan if x is None else x for x in v])
            act = np.isin(rec["status"], ACTIVE)
            conf[m].append((rec["confidence"][act], np.abs(rec["mu"] - mu)[act]))
            fallback[m].append(float(np.mean(rec["status"][:, :2] == int(Status.NLS_FALLBACK))))
    kind_arr, change_arr, tire_arr = np.array(kinds), np.array(changes), np.array(tires)
    report: dict[str, object] = {**knobs, "scenarios": len(kinds), "models": {}}
    for m in models:
        fused, window, published = (np.array(rms[m][k]) for k in ("mu_tdnn", "mu_window", "mu"))
        c, e = (np.concatenate(x) for x in zip(*conf[m]))
        per_kind = {
            k: float(np.nanmean(fused[kind_arr == k][:, :2])) for k in sorted(set(kinds)) if (kind_arr == k).any()
        }
        report["models"][m] = {  # type: ignore[index]
            "front_rms": float(np.nanmean(fused[:, :2])),
            "all_rms": float(np.nanmean(fused)),
            "front_rms_window": float(np.nanmean(window[:, :2])),
            # the arbiter's choice, what goes on the bus: the fused TDNN, or the NLS in NLS_FALLBACK
            "front_rms_published": float(np.nanmean(published[:, :2])),
            "front_nls_fallback_share": float(np.mean(fallback[m])),
            "front_rms_by_manoeuvre": per_kind,
            "front_rms_by_speed": {k: float(np.nanmean(fused[change_arr == k][:, :2])) for k in sorted(set(changes))},
            "front_rms_by_tire": {k: float(np.nanmean(fused[tire_arr == k][:, :2])) for k in sorted(set(tires))},
            "failed_signal_episodes": checks[m],  # summed over the scenarios (Estimator.sensor_report)
            "confidence_spearman": float(spearmanr(c, e).statistic),
            "rms_by_confidence": {
                f"{lo:g}-{hi:g}": float(np.sqrt(np.mean(e[(c >= lo) & (c < hi)] ** 2)))
                for lo, hi in ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.01))
                if ((c >= lo) & (c < hi)).any()
            },
        }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{len(kinds)} held-out test scenarios, " + ", ".join(f"{k} {v:g}" for k, v in knobs.items()))
    print(
        "| model | front RMS (fused) | all wheels | front RMS (window alone) | front RMS published (NLS_FALLBACK share) "
        "| front by manoeuvre | front by speed | confidence Spearman, RMS by confidence |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for m, r in report["models"].items():  # type: ignore[union-attr]
        by = ", ".join(f"{k} {v:.3f} ({int(np.sum(kind_arr == k))})" for k, v in r["front_rms_by_manoeuvre"].items())
        sp = ", ".join(f"{k} {v:.3f} ({int(np.sum(change_arr == k))})" for k, v in r["front_rms_by_speed"].items())
        if len(r["front_rms_by_tire"]) > 1:
            sp += "; " + ", ".join(
                f"{k} {v:.3f} ({int(np.sum(tire_arr == k))})" for k, v in r["front_rms_by_tire"].items()
            )
        cb = ", ".join(f"{k} {v:.3f}" for k, v in r["rms_by_confidence"].items())
        print(
            f"| {m} | {r['front_rms']:.4f} | {r['all_rms']:.4f} | {r['front_rms_window']:.4f} "
            f"| {r['front_rms_published']:.4f} ({r['front_nls_fallback_share']:.3f}) | {by} | {sp} "
            f"| {r['confidence_spearman']:.3f}; {cb} |"
        )
    for m, r in report["models"].items():  # type: ignore[union-attr]
        ep = ", ".join(f"{k} {v}" for k, v in r["failed_signal_episodes"].items())
        print(f"{Path(m).name}: failed-signal episodes over the {len(kinds)} scenarios (the sensors are sound): {ep}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
