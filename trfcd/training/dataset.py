"""The TDNN data set: random scenarios -> simulator batch API -> the estimator's own chain -> windows.

Recipe (issue 3, section 5): many short scenarios, each with a random manoeuvre (constant steer, ramps, sines,
slaloms, lane changes, random steer steps with straight parts), speed, turn direction, piecewise-constant mu per
wheel (grid values 0.3..1.2 and values between, left/right different in part of them; with `low_mu_share`, a share
of runs on ice and snow, 0.1-0.3), noise seed and scale, and a
perturbed vehicle (mass, CG height, inertias, Magic Formula C/E/stiffness) the estimator does not know about.
The inputs are what the run time sees: filtered Fy/Fz and alpha from the EKF cascade + eq. 1 + 5 Hz low-pass,
computed from the bus signals (never simulator truth). The target is the true mu of the wheel at the window's last
cycle. Windows are taken where the run time would use the TDNN (|alpha| over the threshold), every `stride` cycles,
from all four wheels, and mirrored (left/right turn: both channels change sign, mu does not).
The split is by scenario (70/15/15), so no window (and no overlapping neighbour) leaks between splits.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from trfcd.estimation.tdnn import INPUT_BLOCKS, PARTNER, input_layout, odd_columns

if TYPE_CHECKING:
    from trfcd.params import VehicleParams

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent.parent
DEFAULT_CACHE_DIR = Path(os.environ.get("TRFCD_CACHE", str(REPO_ROOT / "out" / "cache")))
MU_GRID = tuple(round(0.3 + 0.1 * i, 1) for i in range(10))  # 0.3 .. 1.2
# the roads of a low-mu run (DatasetRecipe.low_mu_share): glare ice 0.1 to packed snow, below the paper's range
LOW_MU_RANGE = (0.1, 0.3)
# The paper's evaluation scenarios: never trained on (their files are not even read here).
EVALUATION_SCENARIOS = ("ramp_steer", "constant_steer_case1", "constant_steer_case2")
G = 9.81


@dataclass(frozen=True)
class DatasetRecipe:
    """Everything that determines the data set (its hash names the cache entry). Angles rad, speeds m/s, times s."""

    # 600 until stop 16; 800 at stops 17 and 18, when a share of the tires became other kinds (below); 1000 since
    # stop 19, when the float32 optimiser paid for more
    n_scenarios: int = 1000
    duration_s: float = 12.0
    seed: int = 0
    taps: int = 50
    stride: int = 5
    alpha_threshold_rad: float = math.radians(1.0)
    alpha_max_rad: float = 0.25  # windows with any |alpha| beyond this are dropped (spin-outs, off any tire chart)
    mirror: bool = True
    fractions: tuple[float, float, float] = (0.70, 0.15, 0.15)
    speed_range_m_s: tuple[float, float] = (6.0, 30.0)
    max_steer_rad: float = math.radians(26.0)
    perturb_vehicle: bool = True
    near_limit_share: float = 0.85  # share of scenarios driven at or past the limit (demand ratio 0.6-1.6)
    tire_spread: float = 1.0  # width of the simulated tires' perturbation, in units of TIRE_SPREAD (_vehicle_overrides)
    speed_change_share: float = 0.0  # share of scenarios that brake or accelerate once mid-run (_speed_change)
    # share of scenarios on a tire whose cornering stiffness follows mu (_stiffness_mu_exponent), and on a
    # brush-model tire instead of the Magic Formula (_brush_tire): the net learns mu on more than one kind of tire
    # (docs/evaluation.md, "Tires of other kinds")
    stiffness_mu_share: float = 0.25
    brush_share: float = 0.2
    # each run's sensor noise scale (every sigma of sim_bridge.scenario.SensorParams times it) is drawn in
    # [0.7, noise_scale_max], log-uniform (noise_scale_log; else uniform, as before stop 26, when the range was
    # 0.7-1.5): up to three times the MTi-100 class the simulator models, since a car's sensors may be noisier
    # (docs/evaluation.md, "Shipped at stop 26")
    noise_scale_max: float = 3.0
    noise_scale_log: bool = True  # the same one number from the plan's stream either way
    # share of scenarios on ice and packed snow (LOW_MU_RANGE), below the paper's 0.3-1.2, with patches of that
    # range (_low_mu_level): the net learns those roads instead of the arbiter replacing it there
    low_mu_share: float = 0.0
    # the shortest steer ramp into a constant turn or a new step level, s (0: 0.8 s and 0.2 s, as before the knob)
    steer_ramp_min_s: float = 0.0
    # > 0: those ramps run at a road-wheel steer rate drawn log-uniform within 5x either side of this (rad/s), so
    # that their rate no longer follows the road's mu (the amplitude does: each run steers to a demand ratio of
    # its mu); 0: their durations are drawn as above, whatever the amplitude (_ramp_time)
    steer_rate_rad_s: float = 0.0
    # share of scenarios whose tire's lateral relaxation length is drawn log-uniform in RELAXATION_RANGE_M instead
    # of the data sheet's (_relaxation_length): how far the force lags the slip angle differs between tires,
    # loads and tire models, and a net trained on one length learns that one lag
    relaxation_share: float = 0.0
    vehicle_file: str = ""  # the car's data sheet (vehicle.toml format); "" = configs/vehicle.toml
    workers: int = 2
    # the net's input blocks (trfcd.estimation.tdnn.INPUT_BLOCKS); they select columns of the cached features,
    # so they are not part of the cache key
    inputs: tuple[str, ...] = ("fy_fz", "alpha", "fz", "fy_fz_partner", "alpha_partner", "fz_partner")

    def key(self) -> str:
        d = asdict(self)
        # the cache holds per-cycle features; the stride and the input blocks apply only when the windows are cut
        # (the taps and the alpha limits do too, but stay in the key so that the cache entries of stop 18 hold)
        for window_only in ("workers", "inputs", "stride"):
            d.pop(window_only)
        if d["tire_spread"] == 1.0:  # the recipes before the knob existed keep their cache entries
            d.pop("tire_spread")
        for knob in (
            "speed_change_share",
            "stiffness_mu_share",
            "brush_share",
            "low_mu_share",
            "steer_ramp_min_s",
            "steer_rate_rad_s",
            "relaxation_share",
        ):
            if d[knob] == 0.0:
                d.pop(knob)
        if d["noise_scale_max"] == 1.5:  # likewise (the range was fixed before stop 22)
            d.pop("noise_scale_max")
        if not d["noise_scale_log"]:
            d.pop("noise_scale_log")
        if d["vehicle_file"]:  # the car by its parameters: the file may move, or its comments change
            from trfcd.params import vehicle_digest

            car = recipe_vehicle(self)
            d["vehicle_file"] = vehicle_digest(car)
            if not car.mounting.neutral:  # the digest leaves the sensors' place out; the simulated signals do not
                d["mounting"] = asdict(car.mounting)
        else:
            d.pop("vehicle_file")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class ScenarioFeatures:
    """Per-cycle chain outputs of one simulated scenario, arrays (N,4) in wheel order unless noted."""

    name: str
    fy_fz: np.ndarray  # filtered Fy/Fz (estimator)
    alpha: np.ndarray  # filtered alpha, rad (estimator)
    mu: np.ndarray  # true mu
    fz: np.ndarray  # filtered estimated Fz, N
    valid: np.ndarray  # (N,) the cycle entered the run-time windows (observer valid, inputs finite)
    segment: np.ndarray | None = None  # (N,) signal-chain restarts so far; a window never spans two
    sat_true: np.ndarray | None = None  # (N,4) |Fy| / (mu Fz) of the truth: a diagnostic, never a network input


@dataclass
class Dataset:
    """Windows ready for training. x: (n, n_in), the recipe's input blocks in order (tdnn.input_layout), e.g.
    [Fy/Fz taps oldest..newest, alpha taps oldest..newest, Fz now, ...]."""

    x: np.ndarray
    y: np.ndarray
    split: np.ndarray  # 0 training, 1 validation, 2 test
    scenario: np.ndarray  # index of the source scenario
    wheel: np.ndarray  # 0..3
    mirrored: np.ndarray  # bool
    weight: np.ndarray
    recipe: DatasetRecipe
    fz: np.ndarray = field(default_factory=lambda: np.zeros(0))  # filtered Fz at the window's last cycle, N
    sat: np.ndarray = field(default_factory=lambda: np.zeros(0))  # true |Fy|/(mu Fz) there (diagnostic only)
    scenario_names: list[str] = field(default_factory=list)
    scenario_splits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    n_cycles: int = 0
    scenario_kinds: dict[str, int] = field(default_factory=dict)
    mu_hist: dict[str, int] = field(default_factory=dict)
    source: dict[str, str] = field(default_factory=dict)  # which simulator/estimator code made the features

    def subset(self, mask: np.ndarray) -> Dataset:
        """The windows where mask is true (same recipe and scenario bookkeeping)."""
        m = np.asarray(mask, dtype=bool)
        return dataclasses.replace(
            self,
            x=self.x[m],
            y=self.y[m],
            split=self.split[m],
            scenario=self.scenario[m],
            wheel=self.wheel[m],
            mirrored=self.mirrored[m],
            weight=self.weight[m],
            fz=self.fz[m] if self.fz.size else self.fz,
            sat=self.sat[m] if self.sat.size else self.sat,
        )

    @property
    def n_scenarios(self) -> int:
        return len(self.scenario_names)

    def input_ranges(self) -> dict[str, list[float]]:
        """Training-domain box of the inputs (0.1 % and 99.9 % quantiles over the training windows)."""
        cols = dict(input_layout(self.recipe.inputs, self.recipe.taps))
        tr = self.split == 0
        fy = self.x[tr, cols["fy_fz"]]
        al = self.x[tr, cols["alpha"]]
        q = (0.001, 0.999)
        return {
            "fy_fz": [float(v) for v in np.quantile(fy, q)],
            "alpha_rad": [float(v) for v in np.quantile(al, q)],
            "abs_fy_fz_max": float(np.quantile(np.abs(fy), 0.999)),
            "abs_alpha_rad_max": float(np.quantile(np.abs(al), 0.999)),
            "mu": [float(self.y.min()), float(self.y.max())],
        }

    def saturation_share(self) -> dict[str, float]:
        """Share of windows by how close the tire works to its limit (truth |Fy| / (mu Fz) at the last cycle)."""
        s = self.sat[np.isfinite(self.sat)] if self.sat.size else np.zeros(0)
        if not s.size:
            return {}
        return {
            "below_0.5": float(np.mean(s < 0.5)),
            "0.5-0.8": float(np.mean((s >= 0.5) & (s < 0.8))),
            "0.8-0.95": float(np.mean((s >= 0.8) & (s < 0.95))),
            "0.95_and_above": float(np.mean(s >= 0.95)),
        }

    def card(self) -> dict[str, Any]:
        counts = {name: int(np.sum(self.split == k)) for k, name in enumerate(("training", "validation", "test"))}
        scen = {
            name: int(np.sum(self.scenario_splits == k)) for k, name in enumerate(("training", "validation", "test"))
        }
        return {
            "recipe": asdict(self.recipe),
            "generator": "trfcd.training.dataset.random_scenario (sim_bridge.simulate.simulate_batch)",
            "n_scenarios": self.n_scenarios,
            "scenarios_per_split": scen,
            "vehicle_time_s": self.n_cycles * 0.01,
            "cycles": self.n_cycles,
            "windows": int(self.y.size),
            "windows_per_split": counts,
            "manoeuvres": self.scenario_kinds,
            "mu_levels_in_windows": self.mu_hist,
            "saturation_share": self.saturation_share(),
            "inputs": "estimator chain (EKF forces -> Fy/Fz, eq. 1 alpha -> 5 Hz low-pass), never simulator truth",
            "excluded_scenarios": list(EVALUATION_SCENARIOS),
            "source": self.source,
            "vehicle": vehicle_card(self.recipe),
        }


# ----------------------------------------------------------------------------------------------------------------
# Scenario generation


def _mu_level(rng: np.random.Generator) -> float:
    """One road's mu in the paper's range: on its 0.1 grid (60 %) or anywhere in 0.3-1.2."""
    if rng.random() < 0.6:
        return float(rng.choice(MU_GRID))
    return float(np.round(rng.uniform(0.3, 1.2), 3))


def _low_mu_level(rng: np.random.Generator) -> float:
    """One road's mu in a low-mu run: ice to packed snow (LOW_MU_RANGE, 70 %), else a road of the usual range, so
    the run also holds the steps between an icy patch and asphalt."""
    if rng.random() < 0.7:
        return float(np.round(rng.uniform(*LOW_MU_RANGE), 3))
    return _mu_level(rng)


def _mu_profile(
    rng: np.random.Generator, duration_s: float, low: bool = False
) -> tuple[list[list[tuple[float, float]]], str]:
    """Piecewise-constant mu per wheel: [(t_start_s, mu), ...] for fl, fr, rl, rr, and a short description.
    low: a low-mu run's roads (_low_mu_level); the other wheels of a split-mu segment stay within the same range."""
    level = _low_mu_level if low else _mu_level
    lo = LOW_MU_RANGE[0] if low else min(MU_GRID)

    n_seg = int(rng.choice([1, 2, 3, 4], p=[0.3, 0.35, 0.25, 0.1]))
    cuts = np.sort(rng.uniform(0.15, 0.9, size=n_seg - 1)) * duration_s
    starts = [0.0]
    for c in cuts:  # strictly increasing, at least 0.5 s apart
        c = float(np.round(c, 2))
        if c >= starts[-1] + 0.5:
            starts.append(c)
    # split friction (left/right, per wheel) is a minority: the force observer cannot split an axle's force
    # between two tires of different grip (it models both with one mu), so those windows carry biased Fy/Fz
    mode = rng.choice(["all", "left_right", "per_wheel", "front_rear"], p=[0.65, 0.2, 0.05, 0.1])
    wheels: list[list[tuple[float, float]]] = [[], [], [], []]
    for t in starts:
        base = level(rng)
        if mode == "all":
            mus = [base] * 4
        elif mode == "left_right":
            other = float(np.clip(base + rng.choice([-1, 1]) * rng.uniform(0.05, 0.25), lo, 1.2))
            mus = [base, other, base, other]
        elif mode == "front_rear":
            other = float(np.clip(base + rng.choice([-1, 1]) * rng.uniform(0.05, 0.35), lo, 1.2))
            mus = [base, base, other, other]
        else:
            mus = [float(np.clip(base + rng.uniform(-0.15, 0.15), lo, 1.2)) for _ in range(4)]
        for w in range(4):
            wheels[w].append((t, round(mus[w], 3)))
    return wheels, str(mode)


def _steer_demand(rng: np.random.Generator, mu: float, speed: float, wheelbase: float, rho: float) -> float:
    """Mean road-wheel angle (rad, > 0) demanding a lateral acceleration rho * mu * g at this speed.

    Kinematic (Ackermann) angle plus the front slip angle the demand needs: in the linear region
    alpha = ay m_front / C_alpha (per wheel ~ mu rho Fz / C_alpha), and past the limit (rho > 1) the driver
    steers further into saturation, scaled by a random factor. The car is rear-driven and oversteers at the
    limit, so large demands can spin it: the generator cuts a scenario where that happens (see simulate_features).
    """
    kinematic = rho * mu * G * wheelbase / speed**2
    fz_over_ca = 3000.0 / 45000.0  # static front load / cornering stiffness of the data-sheet car, rad
    slip = min(rho, 1.0) * mu * fz_over_ca + max(rho - 1.0, 0.0) * mu * fz_over_ca * rng.uniform(1.0, 3.0)
    return kinematic + slip


def _steer_table(
    rng: np.random.Generator,
    kind: str,
    duration_s: float,
    amp: float,
    ramp_min_s: float = 0.0,
    rate_rad_s: float = 0.0,
) -> list[tuple[float, float]]:
    """Mean road-wheel steer angle as a piecewise-linear table [(t_s, delta_rad)], delta > 0 here (turn sign later).
    ramp_min_s > 0: the shortest ramp into a constant turn or to a new step level (else 0.8 s and 0.2 s; _ramp);
    rate_rad_s > 0: those ramps at a drawn steer rate instead of a drawn duration (_ramp_time)."""
    T = duration_s
    if kind == "constant":
        if rng.random() < 0.5:  # already in the turn at t = 0 (the simulator settles it there)
            return [(0.0, amp), (T, amp)]
        t0 = rng.uniform(0.3, 3.0)
        t1 = t0 + _ramp_time(rng.uniform(0.8, 3.0), 0.8, 3.0, ramp_min_s, rate_rad_s, amp)
        return [(0.0, 0.0), (t0, 0.0), (t1, amp), (T, amp)]
    if kind == "ramp":
        t0 = rng.uniform(0.5, 3.0)
        t1 = rng.uniform(0.5, 1.0) * T
        pts = [(0.0, 0.0), (t0, 0.0), (t1, amp)]
        return [*pts, (T, amp)] if t1 < T else pts
    if kind == "ramp_down":
        t0 = rng.uniform(1.0, 3.0)
        t1 = t0 + rng.uniform(0.3, 0.7) * (T - t0)
        return [(0.0, 0.0), (t0 * 0.5, amp), (t0, amp), (t1, amp * rng.uniform(0.0, 0.4)), (T, 0.0)]
    if kind in ("sine", "slalom"):
        f = rng.uniform(0.1, 0.5) if kind == "sine" else rng.uniform(0.5, 1.1)
        a = amp * (1.0 if kind == "sine" else rng.uniform(0.5, 0.9))
        bias = rng.uniform(0.0, 0.4) * a if rng.random() < 0.4 else 0.0
        t_on = rng.uniform(0.3, 2.0)
        ts = np.arange(0.0, T + 1e-9, 0.05)
        env = np.clip((ts - t_on) / 1.0, 0.0, 1.0)
        d = env * (bias + a * np.sin(2 * np.pi * f * np.maximum(ts - t_on, 0.0)))
        return [(float(t), float(v)) for t, v in zip(ts, d)]
    if kind == "lane_change":
        pts = [(0.0, 0.0)]
        t = rng.uniform(0.5, 2.0)
        while t < T - 1.0:
            pts.append((t, 0.0))
            seg = rng.uniform(0.6, 1.5)
            sign = 1.0
            for _ in range(int(rng.choice([2, 4]))):  # single (2 lobes) or double lane change (4 lobes)
                pts.append((min(t + 0.5 * seg, T), sign * amp))
                pts.append((min(t + seg, T), 0.0))
                t += seg
                sign = -sign
            t += rng.uniform(1.0, 4.0)
        pts.append((T, 0.0))
        return _monotone(pts)
    if kind == "steps":
        pts = [(0.0, 0.0)]
        t = rng.uniform(0.2, 2.0)
        level = 0.0
        while t < T:
            new = 0.0 if rng.random() < 0.25 else float(rng.choice([-1, 1]) * amp * rng.uniform(0.3, 1.0))
            ramp = rng.uniform(0.2, 2.0)
            pts.append((t, level))
            pts.append((min(t + _ramp_time(ramp, 0.2, 2.0, ramp_min_s, rate_rad_s, abs(new - level)), T), new))
            level = new
            t += ramp + rng.uniform(1.0, 5.0)  # the next step where it was before the knob: the same draws follow
        pts.append((T, level))
        return _monotone(pts)
    if kind == "straight":
        ts = np.arange(0.0, T + 1e-9, 0.5)
        d = np.cumsum(rng.normal(0.0, math.radians(0.05), ts.size))  # lane keeping: tiny corrections
        return [(float(t), float(v)) for t, v in zip(ts, np.clip(d, -0.004, 0.004))]
    raise ValueError(f"unknown manoeuvre {kind!r}")


def _ramp_time(u: float, lo: float, hi: float, ramp_min_s: float, rate_rad_s: float, step_rad: float) -> float:
    """A ramp's duration (s) from its draw u, uniform in [lo, hi]. rate_rad_s 0: _ramp. Else the ramp of step_rad
    runs at a rate log-uniform in [rate / 5, 5 rate] (the same quantile of u: a long draw is a slow ramp), so that
    the rate does not follow the amplitude, which follows the road's mu; its duration is kept within
    [max(ramp_min_s, 0.1), hi] s, so that the schedule of the table stays as it was."""
    if not rate_rad_s:
        return _ramp(u, lo, hi, ramp_min_s)
    q = (u - lo) / (hi - lo)
    rate = rate_rad_s * 5.0 ** (1.0 - 2.0 * q)
    return min(max(step_rad / rate, ramp_min_s, 0.1), hi)


def _ramp(u: float, lo: float, hi: float, ramp_min_s: float) -> float:
    """A ramp duration u drawn uniform in [lo, hi] s, moved to the same quantile of [ramp_min_s, hi] (ramp_min_s 0:
    u itself). The draw stays the same, so the knob changes no other draw of the recipe."""
    return u if not ramp_min_s else ramp_min_s + (u - lo) * (hi - ramp_min_s) / (hi - lo)


def _monotone(pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for t, v in pts:
        if out and t <= out[-1][0]:
            continue
        out.append((float(t), float(v)))
    return out


MASS_SCALE_RANGE = (0.88, 1.15)  # the simulated cars' mass over the data sheet's (_vehicle_overrides)

MANOEUVRES = ("constant", "ramp", "ramp_down", "sine", "slalom", "lane_change", "steps", "straight")
MANOEUVRE_P = (0.40, 0.14, 0.03, 0.10, 0.07, 0.07, 0.16, 0.03)


TIRE_SPREAD = {"C": 0.05, "E": 0.25, "stiffness_c1": 0.08}  # half-widths at tire_spread 1: C, c1 relative; E absolute


def recipe_vehicle(recipe: DatasetRecipe) -> VehicleParams:
    """The data sheet of the recipe's car: the estimator's parameters, and the nominal car the scenarios perturb."""
    from trfcd.params import load_vehicle

    return load_vehicle(recipe.vehicle_file or None)


def vehicle_card(recipe: DatasetRecipe) -> dict[str, Any]:
    """The card's record of the car a net is trained for: its data sheet's file and parameter digest (the
    estimator compares the digest with the car it is configured for), its C_alpha and static loads (by which the
    net's inputs are scaled on another car)."""
    from trfcd.params import vehicle_record

    return vehicle_record(recipe.vehicle_file, recipe_vehicle(recipe))


def _vehicle_overrides(rng: np.random.Generator, base: VehicleParams, tire_spread: float = 1.0) -> dict[str, Any]:
    """Perturb the simulated car away from the data sheet `base` the estimator uses (nested vehicle.toml keys).

    Body (mass, CG height, inertias) always; the tire's Magic Formula shape (C, E, cornering stiffness c1) in half
    the scenarios, by amounts a real tire differs from its data sheet (wear, pressure, temperature): TIRE_SPREAD
    times `tire_spread`. The random draws do not depend on `tire_spread`, so two spreads give the same scenarios
    with their tires further from or closer to the data sheet.
    """

    def f(lo: float, hi: float) -> float:
        return float(np.round(rng.uniform(lo, hi), 4))

    body, lat = base.body, base.tire.lateral
    out: dict[str, Any] = {
        "body": {
            "mass_kg": body.mass_kg * f(*MASS_SCALE_RANGE),
            "cg_height_m": body.cg_height_m * f(0.85, 1.2),
            "izz_kg_m2": body.izz_kg_m2 * f(0.85, 1.15),
            "ixx_kg_m2": body.ixx_kg_m2 * f(0.85, 1.15),
            "iyy_kg_m2": body.iyy_kg_m2 * f(0.85, 1.15),
        },
    }
    if rng.random() < 0.5:
        c, e, k = (TIRE_SPREAD[n] * tire_spread for n in ("C", "E", "stiffness_c1"))
        out["tire"] = {
            "lateral": {
                "C": lat.C * f(1.0 - c, 1.0 + c),
                "E": lat.E + f(-e, e),
                "stiffness_c1": lat.stiffness_c1 * f(1.0 - k, 1.0 + k),
            }
        }
    return out


STIFFNESS_MU_EXPONENT_RANGE = (0.3, 1.0)  # p of K(Fz) mu^p in the share of stiffness_mu_share (1: K = B C mu Fz)


def _stiffness_mu_exponent(rng: np.random.Generator, recipe: DatasetRecipe) -> float | None:
    """The tire's tire.lateral.stiffness_mu_exponent in `recipe.stiffness_mu_share` of the scenarios, else None.

    A real tire is softer on a slippery road too, by an amount no data sheet gives, and a simulator written with
    the paper's eq. 2 (D = mu Fz, B fixed) has K proportional to mu. `rng` is the scenario's own stream for this
    draw (random_scenario): both draws are made whatever the share, so the share only decides which scenarios."""
    r, p = float(rng.random()), float(np.round(rng.uniform(*STIFFNESS_MU_EXPONENT_RANGE), 3))
    return p if r < recipe.stiffness_mu_share else None


def _brush_tire(rng: np.random.Generator, recipe: DatasetRecipe) -> bool:
    """Whether the scenario's tire is the brush model (tire.lateral.model = "brush"), in `recipe.brush_share` of
    the scenarios.

    The brush curve has the data sheet's K(Fz) and peak mu Fz, but bends from the start and holds its peak: a tire
    of another shape than the Magic Formula's, as another simulator or a real tire may have. `rng` is the
    scenario's own stream for this draw (random_scenario), so the share only decides which scenarios."""
    return float(rng.random()) < recipe.brush_share


RELAXATION_RANGE_M = (0.05, 1.0)  # lateral relaxation lengths drawn in `relaxation_share` of the scenarios


def _relaxation_length(rng: np.random.Generator, recipe: DatasetRecipe) -> float | None:
    """The tire's lateral relaxation length (m) in `recipe.relaxation_share` of the scenarios, else None (the
    data sheet's).

    Log-uniform over RELAXATION_RANGE_M: from a steady-state tire, as many simulators model it, to a long carcass
    lag; a real tire's length also moves with its load and pressure. `rng` is the scenario's own stream for this
    draw (random_scenario): both draws are made whatever the share, so the share only decides which scenarios."""
    lo, hi = RELAXATION_RANGE_M
    r, length = float(rng.random()), float(np.round(np.exp(rng.uniform(np.log(lo), np.log(hi))), 4))
    return length if r < recipe.relaxation_share else None


SPEED_CHANGE_BRAKE_P = 0.65  # of the speed changes, the share that brake (the rest accelerate)


def _speed_change(
    rng: np.random.Generator, speed_m_s: float, recipe: DatasetRecipe
) -> tuple[list[tuple[float, float]] | None, str]:
    """One mid-run change of the cruise set speed in `recipe.speed_change_share` of the scenarios, else None.

    Returns the set speed over time [(t_s, v_m_s), ...] (held, changed linearly, held) and "brake" / "accelerate"
    / "". Braking takes the speed to 0.45-0.85 of its start at 1-4 m/s^2 (the friction circle then leaves the
    tires less lateral force at the same mu: combined slip); accelerating to 1.15-1.5 of it (bounded by the
    recipe's top speed), as far as the rear motors can. `rng` is the scenario's own stream for this draw
    (random_scenario), so the share changes only which scenarios change speed, never the other draws.
    """
    # every draw is made whatever the share, so a scenario that changes speed at one share does so alike at another
    r, t_start, frac_brake, frac_accel, rate, brake = (
        float(rng.random()),
        float(rng.uniform(0.5, 0.55 * recipe.duration_s)),
        float(rng.uniform(0.45, 0.85)),
        float(rng.uniform(1.15, 1.5)),
        float(rng.uniform(1.0, 4.0)),  # m/s^2
        bool(rng.random() < SPEED_CHANGE_BRAKE_P),
    )
    if not r < recipe.speed_change_share:
        return None, ""
    v0 = speed_m_s
    v1 = v0 * frac_brake if brake else min(v0 * frac_accel, recipe.speed_range_m_s[1])
    if abs(v1 - v0) < 0.5:  # already at the top speed: nothing to accelerate to
        return None, ""
    t0 = round(t_start, 2)
    t1 = round(min(t0 + abs(v1 - v0) / rate, recipe.duration_s), 2)
    if t1 <= t0 + 0.1:
        return None, ""
    # the set speed actually reached at t1 if the duration cut the change short
    v1 = v0 + (v1 - v0) * min(1.0, (t1 - t0) * rate / abs(v1 - v0))
    pts = [(0.0, v0), (t0, v0), (t1, round(float(v1), 2))]
    if t1 < recipe.duration_s:
        pts.append((recipe.duration_s, round(float(v1), 2)))
    return pts, "brake" if brake else "accelerate"


def random_scenario(
    rng: np.random.Generator, index: int, recipe: DatasetRecipe, base: VehicleParams
) -> tuple[dict[str, Any], str]:
    """One random training scenario of the car `base` as a plain description (converted to the simulator's format
    by to_sim_dict)."""
    T = recipe.duration_s
    kind = str(rng.choice(MANOEUVRES, p=MANOEUVRE_P))
    mu_wheels, mu_mode = _mu_profile(rng, T)
    mu_front = float(np.mean([m for w in mu_wheels[:2] for _, m in w]))
    lo, hi = recipe.speed_range_m_s
    mid = min(max(16.0, lo), hi)  # most of the data where a stable car can be held at the limit
    speed = float(np.round(rng.uniform(lo, mid) if rng.random() < 0.6 else rng.uniform(mid, hi), 2))
    # demand ratio: mostly at or past the limit (where mu is observable), some moderate
    rho = float(rng.uniform(0.6, 1.6) if rng.random() < recipe.near_limit_share else rng.uniform(0.3, 0.6))
    if kind == "straight":
        rho = 0.0
    wheelbase = base.body.wheelbase_m
    demand = _steer_demand(rng, mu_front, speed, wheelbase, rho) if rho > 0 else 0.0  # rad, linear in mu_front
    amp = min(demand, recipe.max_steer_rad)
    table = _steer_table(rng, kind, T, amp, recipe.steer_ramp_min_s, recipe.steer_rate_rad_s)
    turn = -1.0 if rng.random() < 0.5 else 1.0  # negative steer = left turn
    plan = {
        "name": f"train_{recipe.seed}_{index:05d}_{kind}",
        "duration_s": T,
        "speed_m_s": speed,
        "steer_table": [(t, turn * d) for t, d in table],
        "mu": mu_wheels,
        "seed": int(rng.integers(0, 2**31 - 1)),
        "noise_scale": _noise_scale(rng, recipe),
        "vehicle": _vehicle_overrides(rng, base, recipe.tire_spread) if recipe.perturb_vehicle else {},
        "kind": kind,
        "mu_mode": mu_mode,
        "rho": rho,
    }
    # its own stream (seeded from the main one's seed for the scenario, drawn above): the default recipe's plans
    # are those from before the knob existed, and a share only decides which scenarios change speed
    speed_table, change = _speed_change(np.random.default_rng([plan["seed"], 0x5BEED]), speed, recipe)
    if speed_table is not None:
        plan["speed_table"] = speed_table
        plan["speed_change"] = change
    other_tire: dict[str, Any] = {}  # a tire of another kind, each from its own stream likewise
    p = _stiffness_mu_exponent(np.random.default_rng([plan["seed"], 0x57F0]), recipe)
    if p is not None:
        other_tire["stiffness_mu_exponent"] = p
    if _brush_tire(np.random.default_rng([plan["seed"], 0xB205]), recipe):
        other_tire["model"] = "brush"
    if other_tire:  # plan["vehicle"] is this scenario's own dict (_vehicle_overrides, or a fresh {})
        plan["vehicle"].setdefault("tire", {}).setdefault("lateral", {}).update(other_tire)
    relax = _relaxation_length(np.random.default_rng([plan["seed"], 0x5E1A]), recipe)
    if relax is not None:
        plan["vehicle"].setdefault("tire", {})["relaxation_length_lat_m"] = relax
    low_rng = np.random.default_rng([plan["seed"], 0x1CE])  # likewise its own stream
    if float(low_rng.random()) < recipe.low_mu_share:
        plan["mu"], mode = _mu_profile(low_rng, T, low=True)
        plan["mu_mode"] = "low_" + mode
        # the same demand ratio on the new road: the steer table is linear in its amplitude, and the demand in mu
        low_front = float(np.mean([m for w in plan["mu"][:2] for _, m in w]))
        gain = min(demand * low_front / mu_front, recipe.max_steer_rad) / amp if amp > 0 else 0.0
        plan["steer_table"] = [(t, d * gain) for t, d in plan["steer_table"]]
    return plan, kind


def mu_trained_min(recipe: DatasetRecipe) -> float:
    """The lowest road mu of the recipe's training runs."""
    return LOW_MU_RANGE[0] if recipe.low_mu_share > 0 else min(MU_GRID)


def to_sim_dict(plan: dict[str, Any]) -> dict[str, Any]:
    """The plan in the simulator's scenario format (sim_bridge.scenario.scenario_from_dict, TOML-shaped)."""
    manoeuvre = plan["kind"] + (f" + {plan['speed_change']}" if plan.get("speed_change") else "")
    d: dict[str, Any] = {
        "name": plan["name"],
        "description": f"generated training scenario ({manoeuvre}, mu {plan['mu_mode']}, rho {plan['rho']:.2f})",
        "duration_s": plan["duration_s"],
        "speed_m_s": plan["speed_m_s"],
        "seed": plan["seed"],
        "noise_scale": plan["noise_scale"],
        "steering": {
            "input": "road_wheel",
            "unit": "rad",
            "type": "table",
            "points": [[float(t), float(v)] for t, v in plan["steer_table"]],
        },
        "mu": {w: [[float(t), float(m)] for t, m in sched] for w, sched in zip(("fl", "fr", "rl", "rr"), plan["mu"])},
    }
    if plan.get("speed_table"):
        d["speed_profile"] = {"type": "table", "points": [[float(t), float(v)] for t, v in plan["speed_table"]]}
    if plan["vehicle"]:
        d["vehicle"] = plan["vehicle"]
    return d


# The sensor noise the held-out benchmarks drive their scenarios at (benchmarks/chain_test_split.py and its kin):
# the recipe's range before stop 26, so that their figures compare across recipes and stops.
HELD_OUT_NOISE = {"noise_scale_max": 1.5, "noise_scale_log": False}


def _noise_scale(rng: np.random.Generator, recipe: DatasetRecipe) -> float:
    """A run's sensor noise scale: uniform in [0.7, noise_scale_max], or log-uniform there (noise_scale_log), from
    one draw of the plan's stream either way (the rest of the plan is the same)."""
    lo, hi = 0.7, recipe.noise_scale_max
    if recipe.noise_scale_log:
        return float(np.round(math.exp(rng.uniform(math.log(lo), math.log(hi))), 3))
    return float(np.round(rng.uniform(lo, hi), 3))


def generate_plans(recipe: DatasetRecipe) -> list[dict[str, Any]]:
    """The recipe's scenarios, deterministic for its seed."""
    rng = np.random.default_rng(recipe.seed)
    base = recipe_vehicle(recipe)
    return [random_scenario(rng, i, recipe, base)[0] for i in range(recipe.n_scenarios)]


def split_plans(recipe: DatasetRecipe, split: int) -> list[dict[str, Any]]:
    """The recipe's plans of one split (0 training, 1 validation, 2 test), in order."""
    plans = generate_plans(recipe)
    return [p for p, s in zip(plans, split_scenarios(len(plans), recipe.fractions, recipe.seed)) if s == split]


def held_out_plans(recipe: DatasetRecipe, also_at: Sequence[int] = ()) -> list[tuple[int, dict[str, Any]]]:
    """(index, plan) of the recipe's test-split scenarios that recipes of `also_at` scenario counts do not train or
    validate on either: scenario i is the same plan in a recipe of any count, only the split differs."""
    plans = generate_plans(recipe)
    splits = [split_scenarios(n, recipe.fractions, recipe.seed) for n in (len(plans), *also_at)]
    return [(i, p) for i, p in enumerate(plans) if all(i >= s.size or s[i] == 2 for s in splits)]


def split_scenarios(n: int, fractions: Sequence[float], seed: int) -> np.ndarray:
    """Assign each scenario (not window) to a split: 0 training, 1 validation, 2 test, in the given fractions."""
    rng = np.random.default_rng(seed + 7919)
    order = rng.permutation(n)
    n_val = round(fractions[1] * n)
    n_test = round(fractions[2] * n)
    out = np.zeros(n, dtype=int)
    out[order[:n_val]] = 1
    out[order[n_val : n_val + n_test]] = 2
    return out


# ----------------------------------------------------------------------------------------------------------------
# Windows


def window_indices(
    feat: ScenarioFeatures, taps: int, stride: int, alpha_threshold_rad: float, alpha_max_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """(cycle, wheel) pairs whose window would be used at run time: some |alpha| in the window over the threshold,
    the observer valid over the whole window, and no |alpha| beyond alpha_max_rad in it."""
    n = feat.alpha.shape[0]
    if n < taps:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    ks = np.arange(taps - 1, n, stride)
    abs_a = np.abs(feat.alpha)
    # windowed max via a sliding view (n, 4) -> (n - taps + 1, 4, taps)
    view = np.lib.stride_tricks.sliding_window_view(abs_a, taps, axis=0)
    wmax = view.max(axis=-1)  # row i covers cycles i .. i+taps-1
    valid_all = np.lib.stride_tricks.sliding_window_view(feat.valid.astype(bool), taps).all(axis=-1)
    if feat.segment is not None:
        seg = np.asarray(feat.segment)
        valid_all &= seg[taps - 1 :] == seg[: n - taps + 1]
    rows = ks - (taps - 1)
    # the run-time gate (as the NLS estimator's): the window holds a sample with |alpha| over the threshold
    ok = (wmax[rows] > alpha_threshold_rad) & (wmax[rows] <= alpha_max_rad) & valid_all[rows][:, None]
    ok &= np.isfinite(feat.fy_fz[ks]) & np.isfinite(feat.alpha[ks])
    kk, ww = np.nonzero(ok)
    return ks[kk], ww


def window_inputs(
    f: ScenarioFeatures, k: np.ndarray, idx: np.ndarray, w: np.ndarray, inputs: Sequence[str]
) -> np.ndarray:
    """x (M, n_in) for the windows ending at cycles k (M,) of wheels w (M,), idx (M, T) their cycles: the
    blocks of `inputs` in order, as the run time builds them (tdnn.build_inputs). Rows may hold nan."""
    cols = []
    for name in inputs:
        b = INPUT_BLOCKS[name]
        src = getattr(f, b.channel)  # (N, 4)
        ww = PARTNER[w] if b.partner else w
        cols.append(src[idx, ww[:, None]] if b.window else src[k, ww][:, None])
    return np.concatenate(cols, axis=1)


def windows_from_features(
    feats: Sequence[ScenarioFeatures], recipe: DatasetRecipe, scenario_splits: np.ndarray
) -> Dataset:
    taps = recipe.taps
    odd = odd_columns(recipe.inputs, taps)
    xs, ys, sc, wh, mi, fzs, sats = [], [], [], [], [], [], []
    n_cycles = 0
    for i, f in enumerate(feats):
        n_cycles += f.alpha.shape[0]
        k, w = window_indices(f, taps, recipe.stride, recipe.alpha_threshold_rad, recipe.alpha_max_rad)
        if k.size == 0:
            continue
        offs = np.arange(-taps + 1, 1)
        idx = k[:, None] + offs[None, :]
        x = window_inputs(f, k, idx, w, recipe.inputs)
        keep = np.isfinite(x).all(axis=1)  # a partner wheel's window may hold a cycle the own one does not
        k, idx, w, x = k[keep], idx[keep], w[keep], x[keep]
        xs.append(x)
        ys.append(f.mu[k, w])
        sc.append(np.full(k.size, i))
        wh.append(w)
        mi.append(np.zeros(k.size, dtype=bool))
        fzs.append(f.fz[k, w])
        sat = f.sat_true[k, w] if f.sat_true is not None else np.full(k.size, np.nan)
        sats.append(sat)
        if recipe.mirror:  # the mirror manoeuvre: the odd blocks (Fy/Fz, alpha) change sign, Fz and mu do not
            xs.append(np.where(odd, -x, x))
            ys.append(f.mu[k, w])
            sc.append(np.full(k.size, i))
            wh.append(w ^ 1)  # fl <-> fr, rl <-> rr
            mi.append(np.ones(k.size, dtype=bool))
            fzs.append(f.fz[k, w])
            sats.append(sat)
    if not xs:
        raise ValueError("no windows: no scenario excited the tires past the threshold")
    scen = np.concatenate(sc)
    y = np.concatenate(ys)
    mu_hist: dict[str, int] = {}
    for lo in np.arange(0.3, 1.2, 0.1):
        mu_hist[f"{lo:.1f}-{lo + 0.1:.1f}"] = int(np.sum((y >= lo - 1e-9) & (y < lo + 0.1 - 1e-9)))
    mu_hist["1.2"] = int(np.sum(y >= 1.2 - 1e-9))
    return Dataset(
        x=np.concatenate(xs),
        y=y,
        split=scenario_splits[scen],
        scenario=scen,
        wheel=np.concatenate(wh),
        mirrored=np.concatenate(mi),
        weight=np.ones(y.size),
        recipe=recipe,
        fz=np.concatenate(fzs),
        sat=np.concatenate(sats),
        scenario_names=[f.name for f in feats],
        scenario_splits=scenario_splits,
        n_cycles=n_cycles,
        mu_hist=mu_hist,
    )


# ----------------------------------------------------------------------------------------------------------------
# Simulation + estimator chain (filled in against sim_bridge / trfcd.estimation)


def source_fingerprint() -> str:
    """Hash of the code and data the features depend on (simulator, estimator chain, vehicle file)."""
    h = hashlib.sha256()
    skip = {"tdnn.py", "nls.py", "arbiter.py", "fusion.py"}  # do not change the TDNN inputs
    paths = sorted((REPO_ROOT / "sim_bridge").rglob("*.py")) + sorted(
        (REPO_ROOT / "trfcd" / "estimation").rglob("*.py")
    )
    for p in paths:
        if p.name in skip:
            continue
        h.update(p.name.encode())
        h.update(p.read_bytes())
    h.update((REPO_ROOT / "configs" / "vehicle.toml").read_bytes())
    h.update(Path(__file__).read_bytes())
    return h.hexdigest()[:16]


def build_dataset(
    recipe: DatasetRecipe,
    cache_dir: Path | None = DEFAULT_CACHE_DIR,
    progress: bool = True,
    simulate_fn: Callable[[list[dict[str, Any]], bool], list[ScenarioFeatures]] | None = None,
    reuse_stale_cache: bool = False,
) -> Dataset:
    """Generate (or load from the cache) the features of every scenario of the recipe and cut the windows.

    The cache entry is named by the recipe and by a fingerprint of the simulator and estimator sources, so a
    changed EKF regenerates the features. reuse_stale_cache: take the newest entry of this recipe even if the
    sources changed since (for quick experiments; never for the shipped model).
    """
    plans = generate_plans(recipe)
    splits = split_scenarios(len(plans), recipe.fractions, recipe.seed)
    feats = None
    cache_file = None
    if cache_dir is not None:
        cache_file = Path(cache_dir) / f"features_{recipe.key()}_{source_fingerprint()}.npz"
        if not cache_file.exists() and reuse_stale_cache:
            older = sorted(Path(cache_dir).glob(f"features_{recipe.key()}_*.npz"), key=lambda p: p.stat().st_mtime)
            if older:
                log.warning("reusing %s: built from older simulator/estimator sources", older[-1])
                cache_file = older[-1]
        if cache_file.exists():
            feats = load_features(cache_file)
            log.info("loaded %d cached scenarios from %s", len(feats), cache_file)
    if feats is None:
        if simulate_fn is not None:
            feats = simulate_fn(plans, progress)
        else:
            feats = simulate_features(plans, progress, workers=recipe.workers, vehicle=recipe_vehicle(recipe))
        if cache_file is not None:
            save_features(cache_file, feats)
    data = windows_from_features(feats, recipe, splits)
    data.source = {"features_file": cache_file.name if cache_file is not None else "", "git_head": _git_head()}
    kinds: dict[str, int] = {}
    for p in plans:
        kinds[p["kind"]] = kinds.get(p["kind"], 0) + 1
        if p.get("speed_change"):  # counted on top of the steer manoeuvres
            k = "speed_" + p["speed_change"]
            kinds[k] = kinds.get(k, 0) + 1
    data.scenario_kinds = kinds
    return data


def _git_head() -> str:
    """The checkout's commit (for the model card), '' outside a git checkout."""
    import subprocess

    try:
        out = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip()


def save_features(path: Path, feats: Sequence[ScenarioFeatures]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lengths = np.array([f.alpha.shape[0] for f in feats])
    arrays = {
        "lengths": lengths,
        "names": np.array([f.name for f in feats]),
        "fy_fz": np.concatenate([f.fy_fz for f in feats]),
        "alpha": np.concatenate([f.alpha for f in feats]),
        "mu": np.concatenate([f.mu for f in feats]),
        "fz": np.concatenate([f.fz for f in feats]),
        "valid": np.concatenate([f.valid for f in feats]),
        "segment": np.concatenate(
            [f.segment if f.segment is not None else np.zeros(f.alpha.shape[0], int) for f in feats]
        ),
        "sat_true": np.concatenate(
            [f.sat_true if f.sat_true is not None else np.full(f.alpha.shape, np.nan) for f in feats]
        ),
    }
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def load_features(path: Path) -> list[ScenarioFeatures]:
    with np.load(path, allow_pickle=False) as z:
        lengths = z["lengths"]
        edges = np.concatenate([[0], np.cumsum(lengths)])
        keys = ("fy_fz", "alpha", "mu", "fz", "valid", "segment", "sat_true")
        arr = {k: z[k] if k in z.files else np.full((int(lengths.sum()), 4), np.nan) for k in keys}
        names = [str(s) for s in z["names"]]
    return [ScenarioFeatures(names[i], *(arr[k][edges[i] : edges[i + 1]] for k in keys)) for i in range(len(names))]


SPIN_BETA_RAD = 0.12  # body slip beyond which the (driverless) car is taken to be spinning
SPIN_MARGIN_S = 0.3


def usable_cycles(truth: dict[str, np.ndarray]) -> int:
    """Cycles before the car spins out (|beta| > SPIN_BETA_RAD or u < 3 m/s), minus a margin.

    The generator has no driver to catch a slide; a real data set would not contain spins either. This uses the
    truth only to choose which part of a run to keep, never as a network input.
    """
    u = np.asarray(truth["u"], dtype=float)
    beta = np.abs(np.arctan2(np.asarray(truth["v"], dtype=float), np.maximum(np.abs(u), 1e-3)))
    bad = np.flatnonzero((beta > SPIN_BETA_RAD) | (u < 3.0) | ~np.isfinite(beta))
    if bad.size == 0:
        return int(u.size)
    return max(0, int(bad[0]) - round(SPIN_MARGIN_S / 0.01))


def chain_features(smp: list[Any], vehicle: Any, taps: int = 50) -> dict[str, np.ndarray]:
    """Filtered Fy/Fz, alpha, Fz, the pushed flag and the chain segment per cycle: `Estimator.features`, i.e. the
    run-time observer, slip, filter and ring code path of `Estimator.step` (TDNN and NLS skipped)."""
    from trfcd.estimation.pipeline import Estimator

    est = Estimator(vehicle, model=_placeholder_model(taps), taps=taps)
    f = est.features(smp)
    return {
        "fy_fz": f["fy_fz"],
        "alpha": f["alpha"],
        "fz": f["fz"],
        "valid": f["pushed"],
        "segment": f["segment"],
    }


def _placeholder_model(taps: int) -> Any:
    """A zero network, so the feature path never loads (or warns about) the shipped weights: the features do
    not depend on the network (Estimator.features skips it)."""
    from trfcd.estimation.tdnn import TdnnModel

    h = 1
    return TdnnModel(
        np.zeros((h, 2 * taps)),
        np.zeros(h),
        np.zeros((1, h)),
        np.zeros(1),
        np.zeros(2 * taps),
        np.ones(2 * taps),
        0.0,
        1.0,
        taps=taps,
    )


@contextlib.contextmanager
def quiet_spin_outs() -> Iterator[None]:
    """The simulator's spin-out notes (INFO) held back while generated runs are simulated: a generated run may spin
    out (the generator has no driver to catch a slide), and the run is cut there (`usable_cycles`)."""
    sim_log = logging.getLogger("sim_bridge.simulate")
    level = sim_log.level
    sim_log.setLevel(logging.WARNING)
    try:
        yield
    finally:
        sim_log.setLevel(level)


def simulate_plan(plan: dict[str, Any], vehicle: Any = None, source: str = "trfcd.training") -> tuple[Any, list[Any]]:
    """The plan simulated (vehicle: the base car, default configs/vehicle.toml) and its bus samples up to a
    spin-out (`usable_cycles`): (SimResult, samples); the truth arrays run longer than the samples."""
    from sim_bridge.frames import samples
    from sim_bridge.scenario import scenario_from_dict
    from sim_bridge.simulate import simulate

    res = simulate(scenario_from_dict(to_sim_dict(plan), name=plan["name"], source=source), vehicle)
    return res, samples(res)[: usable_cycles(res.truth)]


def _simulate_one(plan: dict[str, Any], vehicle: Any) -> ScenarioFeatures:
    """One plan simulated and run through the estimator chain (`chain_features`); cut at a spin-out."""
    res, smp = simulate_plan(plan, vehicle)
    n = len(smp)
    if n < 60:
        f = {k: np.zeros((0, 4)) for k in ("fy_fz", "alpha", "fz")}
        f["valid"] = np.zeros(0, dtype=bool)
        f["segment"] = np.zeros(0, dtype=np.int64)
        n = 0
    else:
        f = chain_features(smp, vehicle)
    return ScenarioFeatures(
        name=plan["name"],
        fy_fz=np.asarray(f["fy_fz"], dtype=float),
        alpha=np.asarray(f["alpha"], dtype=float),
        mu=np.asarray(res.truth["mu"][:n], dtype=float),
        fz=np.asarray(f["fz"], dtype=float),
        valid=np.asarray(f["valid"], dtype=bool),
        segment=np.asarray(f["segment"], dtype=np.int64),
        sat_true=np.abs(res.truth["fy"][:n]) / np.maximum(res.truth["mu"][:n] * res.truth["fz"][:n], 1.0),
    )


def simulate_features(
    plans: list[dict[str, Any]], progress: bool = True, workers: int = 1, vehicle: VehicleParams | None = None
) -> list[ScenarioFeatures]:
    """Simulate the plans (the simulator's compiled model) and run the estimator chain on their bus signals, over
    `workers` processes (trfcd.training.parallel.fork_map); the features come back in the plans' order.

    vehicle: the car's data sheet (default configs/vehicle.toml): the estimator's parameters, and the nominal car
    that each plan's [vehicle] overrides perturb."""
    from trfcd.params import load_vehicle
    from trfcd.training.parallel import fork_map

    if vehicle is None:
        vehicle = load_vehicle()
    with quiet_spin_outs():
        return fork_map(
            lambda plan: _simulate_one(plan, vehicle), plans, workers, "simulate+chain" if progress else None
        )
