"""``trfcd bench [--json] [--plots DIR] [--quick]``: latency, throughput and load of trfcd, measured side by side.

Every figure is measured in one run on this machine over simulator data (scenarios recorded with sim_bridge, never
random arrays), so the ratios between methods hold even when the absolute times drift on a shared machine:

1. per-iteration latency for all four wheels per call: the TDNN in numpy (``TdnnModel.predict``), the same weights
   in torch (if torch imports), trfcd's NLS as the estimator runs it each cycle (``NlsEstimator.step``: warm start
   from the last fit, periodic global search; the global search ``NlsFitter.fit`` alone is reported beside it),
   the same cost minimised by ``scipy.optimize.least_squares`` on the same windows, and the whole
   ``Estimator.step``;
2. the daemon's cycle latency on python-can's ``virtual`` bus, from the cycle-closing input frame put on the bus to
   the last mu frame (TRFC_RR) of that cycle taken off the bus by a second receiver (the real ``Daemon`` as an
   asyncio task, in-process);
3. replay throughput (``trfcd.replay.replay``) over a 10-minute candump log, as a multiple of real time, and
   frames per second;
4. the daemon under a saturated virtual bus: 4,000 frames/s, half of them random IDs outside the DBC, the other
   half trfcd's own inputs (the recorded drive played at 2,000 / 700 = 2.86x real time, since trfcd's 7 inputs
   at 100 Hz alone are 700 frames/s);
5. training: wall time and samples per second, from the shipped model card (and a short timed torch run).

Timing: ``time.perf_counter_ns`` around each call, a warm-up first, the garbage collector off in the timed loop.
Percentiles (p50, p99, max) are in microseconds. The measurement functions are independent (``measure_*``), so a
part can be run alone (benchmarks/ has scripts) and a part whose code is missing reports an error, not a figure.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import hashlib
import json
import logging
import math
import os
import platform
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.errors import TrfcdError
from trfcd.estimation.types import CYCLE_S

log = logging.getLogger("trfcd.bench")

# Scenarios the latency figures run over (shipped manoeuvres: steady cornering, sine, slalom, ramp, lane change).
SCENARIOS: tuple[str, ...] = (
    "constant_steer_case1",
    "sine_steer",
    "slalom",
    "ramp_steer",
    "double_lane_change",
    "constant_steer_case2",
    "constant_steer_case1_right",
)
QUICK_SCENARIOS: tuple[str, ...] = ("double_lane_change",)
WINDOW = 50  # taps: the TDNN and NLS window (paper: N = 50, 0.5 s)
MIN_CYCLES = 10_000  # the issue's minimum sample count per figure
TRFC_RR_ID = 0x303
CYCLE_CLOSING_ID = 0x140  # Wheel_Torque: the last of the 7 input frames of a simulated cycle
DEFAULT_CACHE = Path("out") / "bench"

# Targets of issue 6, as (key, percentile, limit in us, description)
TARGETS: dict[str, tuple[str, float, str]] = {
    "tdnn_us": ("p50", 20.0, "<= 20 us"),
    "nls_us": ("p50", 200.0, "<= 200 us"),
    "step_us": ("p99", 1000.0, "p99 <= 1 ms"),
    "cycle_us": ("p99", 2000.0, "p99 <= 2 ms"),
}


def _say(text: str = "") -> None:
    """CLI output (this module is a command)."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


# ---------------------------------------------------------------------------------------------------------------
# statistics and timing


def percentiles_us(ns: np.ndarray) -> dict[str, float]:
    """{"p50", "p99", "max"} in microseconds of an array of durations in nanoseconds."""
    a = np.asarray(ns, dtype=float)
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    p50, p99 = np.percentile(a, [50.0, 99.0])
    return {"p50": round(float(p50) / 1e3, 2), "p99": round(float(p99) / 1e3, 2), "max": round(float(a.max()) / 1e3, 2)}


@contextlib.contextmanager
def gc_off() -> Iterator[None]:
    """Garbage collector collected, then disabled for the timed block."""
    was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def time_calls(
    n: int,
    make_args: Callable[[int], tuple],
    fn: Callable[..., Any],
    warmup: int = 200,
    info: dict[str, Any] | None = None,
    per_call_cpu: bool = False,
) -> np.ndarray:
    """Durations (ns) of ``fn(*make_args(i))`` for i in range(n); the argument set-up is not timed.

    The first `warmup` calls (on the first arguments) are run untimed; the GC is off in the timed loop. `info`
    (if given) gets the mean wall time per call and this thread's mean CPU time per loop iteration (us): on a
    shared machine a wall mean well above the CPU mean means the process was waiting for a core. With
    `per_call_cpu` (for calls of 100 us and more: the thread clock costs ~0.4 us a read) `info["cpu_us"]` gets the
    percentiles of each call's own CPU time, which other processes do not inflate.
    """
    for i in range(min(warmup, n)):
        fn(*make_args(i))
    out = np.empty(n, dtype=np.int64)
    cpu_calls = np.empty(n if per_call_cpu else 0, dtype=np.int64)
    clock = time.perf_counter_ns
    tclock = time.thread_time_ns
    with gc_off():
        cpu0 = tclock()
        if per_call_cpu:
            for i in range(n):
                args = make_args(i)
                c0 = tclock()
                t0 = clock()
                fn(*args)
                out[i] = clock() - t0
                cpu_calls[i] = tclock() - c0
        else:
            for i in range(n):
                args = make_args(i)
                t0 = clock()
                fn(*args)
                out[i] = clock() - t0
        cpu = tclock() - cpu0
    if info is not None and n:
        info["wall_mean_us"] = round(float(out.mean()) / 1e3, 2)
        info["cpu_mean_us"] = round(cpu / n / 1e3, 2)  # includes the (untimed) argument set-up
        if per_call_cpu:
            info["cpu_us"] = percentiles_us(cpu_calls)
            cpu_sink = info.pop("_cpu_ns_sink", None)
            if cpu_sink is not None:
                cpu_sink.append(cpu_calls)
    return out


# ---------------------------------------------------------------------------------------------------------------
# machine


def machine_info() -> dict[str, Any]:
    """CPU model (from /proc/cpuinfo), cores, load average, and the versions that matter for the timings."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 0
    info: dict[str, Any] = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    with contextlib.suppress(OSError, AttributeError):
        info["load_avg_start"] = [round(x, 2) for x in os.getloadavg()]
    with contextlib.suppress(ImportError):
        import scipy

        info["scipy"] = scipy.__version__
    return info


# ---------------------------------------------------------------------------------------------------------------
# data: simulator scenarios through the run-time chain


@dataclass
class BenchData:
    """Simulated scenarios: their Samples, and every full window of the run-time chain (exactly as
    ``Estimator.step`` sees them: ``trfcd.estimation.pipeline.feature_windows``), (M, 4, taps) arrays per channel."""

    names: list[str]
    samples: list[list[Any]]  # per scenario
    fy_fz: np.ndarray  # filtered Fy/Fz (TDNN input)
    alpha: np.ndarray  # filtered slip angle, rad (TDNN and NLS input)
    fy: np.ndarray  # filtered lateral force, N (NLS input)
    fz: np.ndarray  # filtered normal load, N (NLS input)
    mu_true: np.ndarray  # (M, 4) simulator truth mu at each window's last cycle (training targets only)
    shift: np.ndarray  # (M,) bool: window m is window m - 1 moved on by one sample (same scenario and segment)
    first: np.ndarray  # (M,) bool: the first window of a scenario
    vehicle: Any
    sim_s: float = 0.0

    @property
    def cycles(self) -> int:
        return sum(len(s) for s in self.samples)

    @property
    def n_windows(self) -> int:
        return int(self.fy_fz.shape[0])

    def excited_all(self, threshold_rad: float) -> np.ndarray:
        """Indices of windows in which every wheel has |alpha| > threshold somewhere (the estimator then fits all
        four wheels; the linear region alone does not identify mu and the estimator holds there)."""
        ok = np.isfinite(self.alpha).all(axis=(1, 2)) & np.isfinite(self.fy).all(axis=(1, 2))
        ok &= np.isfinite(self.fz).all(axis=(1, 2))
        exc = (np.abs(self.alpha) > threshold_rad).any(axis=2).all(axis=1)
        return np.flatnonzero(ok & exc)


def load_data(names: Sequence[str], vehicle: Any = None) -> BenchData:
    """Simulate `names` (shipped scenarios) and take the chain's windows of their bus signals
    (``Estimator.features`` + ``feature_windows``: observer, eq. 1, 5 Hz filter, ring, as at run time)."""
    from sim_bridge.frames import samples as sim_samples
    from sim_bridge.scenario import load_scenario
    from sim_bridge.simulate import simulate
    from trfcd.estimation.pipeline import Estimator, feature_windows
    from trfcd.params import load_vehicle

    vehicle = vehicle or load_vehicle()
    t0 = time.perf_counter()
    all_samples = []
    chans: list[list[np.ndarray]] = [[], [], [], [], [], [], []]
    for name in names:
        result = simulate(load_scenario(name))
        smp = sim_samples(result)
        all_samples.append(smp)
        est = Estimator(vehicle, model=None)
        feats = est.features(smp)
        wins, ends = feature_windows(feats, est.taps, ("fy_fz", "alpha", "fy", "fz"))
        pos = (np.cumsum(feats["pushed"]) - 1)[ends]  # index of the window's last sample among pushed ones
        seg = np.asarray(feats["segment"])[ends]
        shift = np.zeros(ends.size, dtype=bool)
        shift[1:] = (pos[1:] == pos[:-1] + 1) & (seg[1:] == seg[:-1])
        first = np.zeros(ends.size, dtype=bool)
        first[:1] = True
        for c, w in zip(chans, [*wins, np.asarray(result.truth["mu"], dtype=float)[ends], shift, first]):
            c.append(w)
    fy_fz, alpha, fy, fz, mu, shift, first = (np.concatenate(c, axis=0) for c in chans)
    return BenchData(
        list(names), all_samples, fy_fz, alpha, fy, fz, mu, shift, first, vehicle, time.perf_counter() - t0
    )


# ---------------------------------------------------------------------------------------------------------------
# 1. per-iteration latency


def load_model(path: str | Path | None = None) -> Any:
    """The shipped TDNN (trfcd/models/tdnn.npz) or `path`."""
    from trfcd.estimation.tdnn import TdnnModel

    return TdnnModel.load(path)


def _idx(n: int, n_max: int | None) -> np.ndarray:
    return np.arange(n if n_max is None else min(n, n_max))


def measure_tdnn(
    data: BenchData, model: Any, n_max: int | None = None, info: dict[str, Any] | None = None
) -> tuple[dict[str, float], np.ndarray]:
    """``model.predict(fy_fz window (4,50), alpha window (4,50), None, fz now (4,))`` over every full window."""
    idx = _idx(data.n_windows, n_max)
    fyfz, alpha, fz_now = data.fy_fz, data.alpha, np.ascontiguousarray(data.fz[:, :, -1])
    ns = time_calls(idx.size, lambda i: (fyfz[i], alpha[i], None, fz_now[i]), model.predict, info=info)
    return percentiles_us(ns), ns


def torch_tdnn(model: Any) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], dict[str, Any]] | None:
    """The TdnnModel's forward pass in torch with the same weights (float64, one thread), or None without torch.

    Same arithmetic as ``TdnnModel.predict``: normalisation folded into the first layer, sign canonicalisation
    of each wheel's windows when the model asks for it. The input rows come from tdnn.build_inputs (the block
    rule of the run time and the training data). Returns (predict(fy_fz (4,T), alpha (4,T), fz (4,)) -> (4,),
    info).
    """
    from trfcd.estimation.tdnn import build_inputs, odd_columns

    try:
        import torch
    except ImportError:
        return None
    torch.set_num_threads(1)  # 4 x 202 inputs: threads only add overhead (and the daemon has 2 cores)
    T = int(model.taps)
    w1n = np.asarray(model.W1, dtype=float) / np.asarray(model.x_std, dtype=float)
    b1n = np.asarray(model.b1, dtype=float) - w1n @ np.asarray(model.x_mean, dtype=float)
    w2n = np.asarray(model.W2, dtype=float)[0] * float(model.y_std)
    b2n = float(np.asarray(model.b2, dtype=float)[0] * model.y_std + model.y_mean)
    tw1 = torch.from_numpy(np.ascontiguousarray(w1n.T))  # (2T, H)
    tb1 = torch.from_numpy(b1n)
    tw2 = torch.from_numpy(w2n)
    canon = bool(getattr(model, "sign_canonical", False))
    inputs = tuple(model.inputs)
    odd = torch.from_numpy(odd_columns(inputs, T))

    def predict(fy_fz: np.ndarray, alpha: np.ndarray, fz: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            a = torch.from_numpy(alpha)
            x = torch.from_numpy(build_inputs({"fy_fz": fy_fz, "alpha": alpha}, {"fz": fz}, inputs))
            if canon:
                x = torch.where(odd, x * torch.where(a.sum(dim=1, keepdim=True) >= 0.0, 1.0, -1.0), x)
            return (torch.tanh(x @ tw1 + tb1) @ tw2 + b2n).numpy()

    return predict, {"torch": torch.__version__, "threads": torch.get_num_threads(), "dtype": "float64", "taps": T}


def measure_tdnn_torch(
    data: BenchData, model: Any, n_max: int | None = None, info: dict[str, Any] | None = None
) -> tuple[dict[str, Any], np.ndarray] | None:
    """The torch forward pass over the same windows (None without torch); checks it equals the numpy output."""
    made = torch_tdnn(model)
    if made is None:
        return None
    predict, about = made
    idx = _idx(data.n_windows, n_max)
    fyfz, alpha, fz_now = data.fy_fz, data.alpha, np.ascontiguousarray(data.fz[:, :, -1])
    diff = 0.0
    for i in idx[:: max(1, idx.size // 200)]:
        ref = model.predict(fyfz[i], alpha[i], None, fz_now[i])
        diff = max(diff, float(np.max(np.abs(predict(fyfz[i], alpha[i], fz_now[i]) - ref))))
    ns = time_calls(idx.size, lambda i: (fyfz[i], alpha[i], fz_now[i]), predict, info=info)
    if info is not None:
        info.update(about, max_abs_diff_vs_numpy=diff)
    return percentiles_us(ns), ns


def measure_nls(
    data: BenchData, fitter: Any, idx: np.ndarray, info: dict[str, Any] | None = None
) -> tuple[dict[str, float], np.ndarray]:
    """``fitter.fit(alpha, fy, fz)`` on (4, 50) windows: trfcd's NLS, all four wheels per call."""
    a, fy, fz = data.alpha, data.fy, data.fz
    ns = time_calls(idx.size, lambda i: (a[idx[i]], fy[idx[i]], fz[idx[i]]), fitter.fit, info=info, per_call_cpu=True)
    return percentiles_us(ns), ns


def measure_nls_estimator(
    data: BenchData, idx: np.ndarray, info: dict[str, Any] | None = None
) -> tuple[dict[str, float], np.ndarray]:
    """trfcd's NLS as the estimator runs it each cycle: ``NlsEstimator.step`` (the Estimator's own instance and
    settings) over every window in order, so its warm start from the last cycle's fit and its periodic global
    search run as they do at run time; a fresh estimator per scenario, ``cold_start`` where the windows restart.
    The times of the windows in `idx` (all four wheels excited: all four are fitted) are reported."""
    from trfcd.estimation.pipeline import Estimator

    a, fy, fz, shift = data.alpha, data.fy, data.fz, data.shift
    thr = Estimator(data.vehicle, model=None).alpha_threshold_rad
    want = np.zeros(data.n_windows, dtype=bool)
    want[idx] = True
    clock = time.perf_counter_ns
    tclock = time.thread_time_ns
    warm = Estimator(data.vehicle, model=None).nls
    for m in range(min(200, data.n_windows)):
        am = a[m]
        warm.step(am, fy[m], fz[m], am[:, -1], (np.abs(am) > thr).any(axis=1), shifted=bool(shift[m]))
    ns = np.empty(int(want.sum()), dtype=np.int64)
    cpu = np.empty_like(ns)
    j = 0
    fits = {"warm": 0, "global": 0}
    nls = None
    with gc_off():
        for m in range(data.n_windows):
            am = a[m]
            exc = (np.abs(am) > thr).any(axis=1)
            sh = bool(shift[m])
            if nls is None or data.first[m]:
                if nls is not None:
                    fits["warm"] += nls.warm_fits
                    fits["global"] += nls.global_fits
                nls = Estimator(data.vehicle, model=None).nls  # a new drive
            elif not sh:
                nls.cold_start()  # the chain restarted (as the Estimator does)
            c0 = tclock()
            t0 = clock()
            nls.step(am, fy[m], fz[m], am[:, -1], exc, shifted=sh)
            t1 = clock()
            c1 = tclock()
            if want[m]:
                ns[j] = t1 - t0
                cpu[j] = c1 - c0
                j += 1
    if nls is not None:
        fits["warm"] += nls.warm_fits
        fits["global"] += nls.global_fits
    if info is not None and j:
        info["wall_mean_us"] = round(float(ns.mean()) / 1e3, 2)
        info["cpu_mean_us"] = round(float(cpu.mean()) / 1e3, 2)
        info["cpu_us"] = percentiles_us(cpu)
        info["warm_fits"] = fits["warm"]
        info["global_fits"] = fits["global"]
    return percentiles_us(ns), ns


class ScipyNls:
    """The same NLS as trfcd's (eq. 5: min over mu of sum (F(mu; alpha, Fz) - Fy)^2, mu in [mu_min, mu_max], same
    model and cornering stiffness, same sample mask) through ``scipy.optimize.least_squares``, one call per wheel.

    It gets its best case: the analytic Jacobian (dF/dmu, trfcd.estimation.tires) and a warm start from its own
    previous fit of the same wheel (as an online estimator would run it).
    """

    def __init__(self, fitter: Any) -> None:
        from scipy.optimize import least_squares

        from trfcd.estimation import tires

        self._ls = least_squares
        self.model = getattr(fitter, "model", "dugoff")
        self._f = tires.dugoff_fy if self.model == "dugoff" else tires.brush_fy
        self._df = tires.dugoff_dfy_dmu if self.model == "dugoff" else tires.brush_dfy_dmu
        c = np.atleast_1d(np.asarray(fitter.c_alpha, dtype=float))
        self.c = np.broadcast_to(c, (4,)).copy()
        self.bounds = (float(fitter.mu_min), float(fitter.mu_max))
        self.mu = np.full(4, 0.5)
        self.cost = np.zeros(4)

    def fit(self, alpha: np.ndarray, fy: np.ndarray, fz: np.ndarray) -> np.ndarray:
        f, df, ls = self._f, self._df, self._ls
        lo, hi = self.bounds
        for w in range(4):
            m = np.isfinite(alpha[w]) & np.isfinite(fy[w]) & np.isfinite(fz[w]) & (fz[w] > 1.0)
            a, y, z, c = alpha[w][m], fy[w][m], fz[w][m], self.c[w]
            if a.size < 3:
                continue
            x0 = min(max(self.mu[w], lo + 1e-6), hi - 1e-6)
            r = ls(
                lambda mu, a=a, y=y, z=z, c=c: f(a, z, mu[0], c) - y,
                [x0],
                jac=lambda mu, a=a, z=z, c=c: df(a, z, mu[0], c)[:, None],
                bounds=self.bounds,
            )
            self.mu[w] = r.x[0]
            self.cost[w] = 2.0 * r.cost
        return self.mu


def measure_nls_scipy(
    data: BenchData, fitter: Any, idx: np.ndarray, info: dict[str, Any] | None = None
) -> tuple[dict[str, float], np.ndarray, dict[str, Any]]:
    """scipy's least_squares on the same windows, timed per call of four wheels; and how its fits compare with
    trfcd's on a subset (the scipy results of the timed loop itself, so the warm starts are the timed ones)."""
    a, fy, fz = data.alpha, data.fy, data.fz
    warm = ScipyNls(fitter)
    for i in idx[:20]:
        warm.fit(a[i], fy[i], fz[i])
    ref = ScipyNls(fitter)
    mu_hist = np.empty((idx.size, 4))
    cost_hist = np.empty((idx.size, 4))

    def call(i: int, ai: np.ndarray, fyi: np.ndarray, fzi: np.ndarray) -> None:
        ref.fit(ai, fyi, fzi)
        mu_hist[i] = ref.mu  # 2 small copies (< 1 us) next to a fit of several ms
        cost_hist[i] = ref.cost

    ns = time_calls(
        idx.size, lambda i: (i, a[idx[i]], fy[idx[i]], fz[idx[i]]), call, warmup=0, info=info, per_call_cpu=True
    )
    n_cmp = close = not_worse = 0
    for j in range(0, idx.size, max(1, idx.size // 500)):
        i = idx[j]
        fit = fitter.fit(a[i], fy[i], fz[i])
        j_trfcd = fitter.objective(fit.mu, a[i], fy[i], fz[i])
        for w in range(4):
            if np.isfinite(fit.mu[w]):
                n_cmp += 1
                close += abs(fit.mu[w] - mu_hist[j, w]) < 1e-3
                not_worse += j_trfcd[w] <= cost_hist[j, w] * (1 + 1e-7) + 1e-9
    agree = {
        "wheel_fits_compared": n_cmp,
        "within_1e-3": close / n_cmp if n_cmp else None,
        "trfcd_cost_not_worse": not_worse / n_cmp if n_cmp else None,
        "scipy_options": "least_squares per wheel (trf, bounds), analytic jacobian, warm start, default tolerances",
    }
    return percentiles_us(ns), ns, agree


def measure_step(
    data: BenchData, model: Any, n_max: int | None = None, info: dict[str, Any] | None = None
) -> tuple[dict[str, float], np.ndarray]:
    """``Estimator.step(sample)`` over every cycle of every scenario (a fresh estimator per scenario, as a drive).

    Warm-up: the first 300 cycles of the first scenario on a throw-away estimator.
    """
    from trfcd.estimation.pipeline import Estimator

    warm = Estimator(data.vehicle, model=model)
    for s in data.samples[0][:300]:
        warm.step(s)
    chunks = []
    cpu_arrays: list[np.ndarray] = []
    cpu_us = 0.0
    left = n_max if n_max is not None else data.cycles
    for smp in data.samples:
        if left <= 0:
            break
        est = Estimator(data.vehicle, model=model)
        smp = smp[:left]
        left -= len(smp)
        part: dict[str, Any] = {"_cpu_ns_sink": cpu_arrays}
        chunks.append(
            time_calls(len(smp), lambda i, smp=smp: (smp[i],), est.step, warmup=0, info=part, per_call_cpu=True)
        )
        cpu_us += part.get("cpu_mean_us", 0.0) * len(smp)
    ns = np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.int64)
    if info is not None and ns.size:
        info["wall_mean_us"] = round(float(ns.mean()) / 1e3, 2)
        info["cpu_mean_us"] = round(cpu_us / ns.size, 2)
        info["cpu_us"] = percentiles_us(np.concatenate(cpu_arrays))
    return percentiles_us(ns), ns


def measure_step_split(data: BenchData, model: Any, n_max: int | None = None, period_s: float = 0.0) -> dict[str, Any]:
    """The step as the daemon runs it: ``Estimator.step`` (the cycle's frames wait for it) and then
    ``Estimator.run_checker`` (the cycle's NLS fit, after the frames are out), each timed, over the cycles of
    `measure_step` (a fresh estimator per scenario, GC off). period_s > 0: one cycle per period, sleeping in
    between, as at the bus cadence (benchmarks/step_cadence.py)."""
    from trfcd.estimation.pipeline import Estimator

    clock = time.perf_counter_ns
    step_ns, check_ns = [], []
    left = n_max if n_max is not None else data.cycles
    with gc_off():
        for smp in data.samples:
            if left <= 0:
                break
            est = Estimator(data.vehicle, model=model)
            for s in smp[:left]:
                t0 = clock()
                est.step(s)
                t1 = clock()
                est.run_checker()
                t2 = clock()
                step_ns.append(t1 - t0)
                check_ns.append(t2 - t1)
                if period_s > 0.0:
                    time.sleep(max(period_s - (t2 - t0) * 1e-9, 0.0))
            left -= len(smp)
    return {
        "what": "Estimator.step, then Estimator.run_checker (the NLS fit), timed apart, as the daemon runs them",
        "step_us": percentiles_us(np.asarray(step_ns)),
        "run_checker_us": percentiles_us(np.asarray(check_ns)),
    }


class _Timed:
    """Stands in for one stage object of the Estimator: its `method` is timed (ns summed), the rest passes through."""

    def __init__(self, obj: Any, method: str) -> None:
        object.__setattr__(self, "_obj", obj)
        object.__setattr__(self, "_fn", getattr(obj, method))
        object.__setattr__(self, "_method", method)
        object.__setattr__(self, "ns", 0)
        object.__setattr__(self, "calls", 0)

    def __getattr__(self, name: str) -> Any:
        if name == object.__getattribute__(self, "_method"):
            return self._timed
        return getattr(object.__getattribute__(self, "_obj"), name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(object.__getattribute__(self, "_obj"), name, value)

    def _timed(self, *args: Any, **kwargs: Any) -> Any:
        t0 = time.thread_time_ns()
        try:
            return object.__getattribute__(self, "_fn")(*args, **kwargs)
        finally:
            object.__setattr__(self, "ns", object.__getattribute__(self, "ns") + time.thread_time_ns() - t0)
            object.__setattr__(self, "calls", object.__getattribute__(self, "calls") + 1)


STAGES: tuple[tuple[str, str], ...] = (
    ("observer", "step"),  # EKF cascade (vertical + planar)
    ("slip", "step"),  # eq. 1
    ("lowpass", "step"),  # 5 Hz filter
    ("model", "predict"),  # TDNN
    ("fusion", "step"),  # the windows fused over time (predict: in "other")
    ("nls", "step"),  # NLS checker (fit when excited)
    ("arbiter", "step"),
)


def step_breakdown(data: BenchData, model: Any, n_max: int = 5000) -> dict[str, Any]:
    """Where one ``Estimator.step`` spends its time: mean CPU us per cycle (this thread's CPU clock, so other
    processes on the machine do not count) in each stage (the Estimator's own stage objects, wrapped in timers),
    the rest of ``step`` (ring, windows, Estimate) as ``other``; and how often the NLS fit ran. ``slowest_1pct``:
    the same means over the slowest 1 % of cycles, where the step's p99 comes from, and ``nls_global_share``: the
    share of NLS fits made by its global search rather than the warm start. Each wrapper costs about 1 us (two
    clock reads), which lands in the stage it wraps."""
    from trfcd.estimation.pipeline import Estimator

    names = [name for name, _ in STAGES]
    totals = dict.fromkeys(names, 0)
    step_ns = 0
    cycles = 0
    fits = 0
    warm = glob = 0
    per_cycle: list[list[int]] = []  # [step, *stages] ns of each cycle
    left = n_max
    with gc_off():
        for smp in data.samples:
            if left <= 0:
                break
            est = Estimator(data.vehicle, model=model)
            timers = {}
            for name, method in STAGES:
                obj = getattr(est, name, None)
                if obj is not None:
                    timers[name] = _Timed(obj, method)
                    setattr(est, name, timers[name])
            nls = getattr(est, "nls", None)
            timed = [timers.get(name) for name in names]
            before = [0] * len(names)
            for s in smp[:left]:
                t0 = time.thread_time_ns()
                est.step(s)
                dt = time.thread_time_ns() - t0
                step_ns += dt
                cycles += 1
                fits += bool(np.any(getattr(nls, "fitted", False)))
                now = [0 if t is None else object.__getattribute__(t, "ns") for t in timed]
                per_cycle.append([dt, *(a - b for a, b in zip(now, before))])
                before = now
            left -= len(smp)
            for name, t in timers.items():
                totals[name] += object.__getattribute__(t, "ns")
            warm += getattr(nls, "warm_fits", 0)
            glob += getattr(nls, "global_fits", 0)
    out: dict[str, Any] = {name: round(ns / cycles / 1e3, 1) for name, ns in totals.items()} if cycles else {}
    if cycles:
        out["other"] = round((step_ns - sum(totals.values())) / cycles / 1e3, 1)
        out["step"] = round(step_ns / cycles / 1e3, 1)
        out["cycles"] = cycles
        out["nls_fit_share"] = round(fits / cycles, 3)
        out["nls_global_share"] = round(glob / (warm + glob), 3) if warm + glob else None
        a = np.asarray(per_cycle, dtype=float) / 1e3
        slow = a[a[:, 0] >= np.percentile(a[:, 0], 99.0)].mean(axis=0)
        out["slowest_1pct"] = {
            "step": round(float(slow[0]), 1),
            **{name: round(float(v), 1) for name, v in zip(names, slow[1:])},
            "other": round(float(slow[0] - slow[1:].sum()), 1),
        }
    return out


# ---------------------------------------------------------------------------------------------------------------
# logs: a 10-minute drive recorded with the simulator (cached)


def drive_scenario_dict(duration_s: float = 600.0, seed: int = 600) -> dict[str, Any]:
    """A long mixed drive: 60 s blocks of sine steering, steady left/right turns, a slalom and straight running,
    at 15 m/s, on a surface whose mu changes every 40 s (0.5..1.0). Steering-wheel angles in degrees."""
    rng = np.random.default_rng(seed)
    pts: list[list[float]] = []
    t = 0.0
    block = 60.0
    kinds = ("sine", "left", "slalom", "right", "straight", "sine_fast")
    i = 0
    while t < duration_s:
        kind = kinds[i % len(kinds)]
        tt = np.arange(0.0, block, 0.1)
        if kind == "sine":
            v = 60.0 * np.sin(2 * np.pi * 0.3 * tt)
        elif kind == "sine_fast":
            v = 45.0 * np.sin(2 * np.pi * 0.6 * tt)
        elif kind == "slalom":
            v = 90.0 * np.sin(2 * np.pi * 0.4 * tt)
        elif kind in ("left", "right"):
            target = (-1.0 if kind == "left" else 1.0) * float(rng.uniform(60.0, 110.0))
            v = target * np.clip(np.minimum(tt, block - tt) / 3.0, 0.0, 1.0)
        else:
            v = np.zeros_like(tt)
        pts += [[round(t + a, 3), round(float(b), 3)] for a, b in zip(tt, v)]
        t += block
        i += 1
    levels = [0.9, 0.6, 1.0, 0.5, 0.8, 0.7, 0.95, 0.55, 0.85, 0.65, 0.75, 1.0, 0.6, 0.9, 0.7]
    mu = [[40.0 * j, levels[j % len(levels)]] for j in range(math.ceil(duration_s / 40.0))]
    return {
        "description": f"trfcd bench: {duration_s:.0f} s mixed drive (sine, turns, slalom, straight), mu steps every 40 s",
        "duration_s": float(duration_s),
        "speed_m_s": 15.0,
        "seed": seed,
        "steering": {"input": "steering_wheel", "unit": "deg", "type": "table", "points": pts},
        "mu": {"all": mu},
    }


def drive_log(cache_dir: Path, duration_s: float) -> tuple[Path, float]:
    """The candump log of `drive_scenario_dict(duration_s)`, recorded once with sim-bridge's recorder and cached
    (keyed by the scenario); returns (path, seconds spent recording now, 0 if cached)."""
    from sim_bridge.cli import record
    from sim_bridge.scenario import scenario_from_dict

    d = drive_scenario_dict(duration_s)
    key = hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]
    path = Path(cache_dir) / f"drive_{duration_s:.0f}s_{key}.log"
    if path.is_file() and path.stat().st_size > 0:
        return path, 0.0
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".part.log")
    t0 = time.perf_counter()
    record(scenario_from_dict(d, name=f"bench_drive_{duration_s:.0f}s"), None, tmp, None, progress=False)
    tmp.replace(path)
    return path, time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------------------------
# 3. replay throughput


def _components() -> Any:
    from trfcd.config import DEFAULT_CONFIG_FILE, load_config
    from trfcd.io.pipeline import build_components

    cfg = load_config(None)
    cfile = DEFAULT_CONFIG_FILE if DEFAULT_CONFIG_FILE.exists() else None
    return cfg, build_components(cfg, config_file=cfile)


def measure_replay(log_path: Path) -> dict[str, Any]:
    """``trfcd.replay.replay`` over the log (no sinks kept): bus seconds per wall second, frames per second; plus
    the log reader alone and the DBC decoder alone, to say where the time goes."""
    from trfcd.replay import iter_log, reader_process_default, replay

    _, comp = _components()
    keep: list[Any] = []
    n_read = 0
    t0 = time.perf_counter()
    for msg in iter_log(log_path):
        n_read += 1
        if len(keep) < 70_000:
            keep.append(msg)
    read_s = time.perf_counter() - t0
    dec = comp.decoder
    t0 = time.perf_counter()
    for msg in keep:
        with contextlib.suppress(Exception):
            dec.decode(msg)
    decode_s = time.perf_counter() - t0
    n_decoded = len(keep)
    keep.clear()
    _, comp = _components()  # a fresh estimator
    two_stages = reader_process_default()
    res = replay(log_path, comp, keep=False)  # as `trfcd replay` runs: the log read in a second process if it can
    one = res
    if two_stages:  # and in one process, for comparison
        _, comp = _components()
        one = replay(log_path, comp, keep=False, reader_process=False)
    return {
        "log": str(log_path),
        "log_s": round(res.bus_s, 2),
        "frames": res.stats.frames,
        "cycles": res.health.cycles,
        "wall_s": round(res.wall_s, 3),
        "x_realtime": round(res.x_realtime, 2),
        "frames_per_s": round(res.stats.frames / res.wall_s, 1) if res.wall_s > 0 else None,
        "reader_process": two_stages,
        "one_process_x_realtime": round(one.x_realtime, 2),
        "read_only_frames_per_s": round(n_read / read_s, 1) if read_s > 0 else None,
        "decode_only_frames_per_s": round(n_decoded / decode_s, 1) if decode_s > 0 else None,
        "bad_frames": dict(res.health.bad_frames),
    }


# ---------------------------------------------------------------------------------------------------------------
# 2 and 4. the daemon on the virtual bus


class _HandedToBus:
    """A sink after the daemon's CAN output (the method of benchmarks/daemon_latency.py): perf_counter_ns when the
    daemon has handed a cycle's TRFC frames to its bus, per cycle index (the daemon side of the latency)."""

    def __init__(self, t0: float, n: int) -> None:
        self.t0 = t0
        self.ns = np.zeros(n, dtype=np.int64)

    def on_estimate(self, est: Any, sample: Any) -> None:
        k = round((float(est.t) - self.t0) / CYCLE_S)
        if 0 <= k < self.ns.size and self.ns[k] == 0:
            self.ns[k] = time.perf_counter_ns()

    def close(self) -> None:
        pass


class _NoNotify:
    """sd_notify stand-in: the daemon under test is not a systemd service."""

    watchdog_interval_s = None

    def ready(self, status: str | None = None) -> bool:
        return False

    def watchdog(self) -> bool:
        return False

    def status(self, text: str) -> bool:
        return False

    def stopping(self, status: str | None = None) -> bool:
        return False


@dataclass
class Schedule:
    """Frames to inject: due times (s from the start, wall clock), messages, and the cycle index each frame closes
    (-1 if it closes none)."""

    due_s: list[float]
    msgs: list[Any]
    closes: list[int]
    t0: float  # bus time of cycle 0
    n_cycles: int
    input_frames: int = 0
    foreign_frames: int = 0
    duration_s: float = 0.0


def _input_cycles(log_path: Path, n_cycles: int) -> tuple[list[list[Any]], float]:
    """The first n_cycles cycles of a recorded drive: lists of its 7 input frames, and cycle 0's bus time."""
    from trfcd.replay import iter_log

    cycles: list[list[Any]] = []
    t0 = None
    for msg in iter_log(log_path):
        if t0 is None:
            t0 = msg.timestamp
        k = round((msg.timestamp - t0) / CYCLE_S - 0.01)
        if k >= n_cycles:
            break
        while len(cycles) <= k:
            cycles.append([])
        cycles[k].append(msg)
    return cycles, float(t0 or 0.0)


def make_schedule(
    log_path: Path, n_cycles: int, speed: float = 1.0, foreign_fps: float = 0.0, seed: int = 6
) -> Schedule:
    """Cycles of the recorded drive at `speed` x real time (each cycle's 7 frames as one burst, as the simulator's
    bus), merged with `foreign_fps` frames/s of IDs that trfcd does not use (random payloads, evenly spaced)."""
    import can

    cycles, t0 = _input_cycles(log_path, n_cycles)
    n_cycles = len(cycles)
    period = CYCLE_S / speed
    events: list[tuple[float, int, Any, int]] = []
    n_in = 0
    for k, frames in enumerate(cycles):
        for j, msg in enumerate(frames):
            closes = k if msg.arbitration_id == CYCLE_CLOSING_ID else -1
            events.append((k * period, j, msg, closes))
            n_in += 1
    duration = n_cycles * period
    n_foreign = int(foreign_fps * duration)
    if n_foreign:
        rng = np.random.default_rng(seed)
        # IDs outside the DBC (inputs 0x100-0x140, outputs 0x300-0x310)
        pool = np.array([i for i in range(0x080, 0x7F0) if not (0x0F0 <= i <= 0x150 or 0x2F0 <= i <= 0x320)])
        ids = rng.choice(pool, size=n_foreign)
        payload = rng.integers(0, 256, size=(n_foreign, 8), dtype=np.uint8)
        for j in range(n_foreign):
            due = (j + 0.5) / foreign_fps
            bus_t = t0 + due * speed
            m = can.Message(
                timestamp=bus_t, arbitration_id=int(ids[j]), is_extended_id=False, data=payload[j].tobytes()
            )
            events.append((due, 100, m, -1))
    events.sort(key=lambda e: (e[0], e[1]))
    return Schedule(
        due_s=[e[0] for e in events],
        msgs=[e[2] for e in events],
        closes=[e[3] for e in events],
        t0=t0,
        n_cycles=n_cycles,
        input_frames=n_in,
        foreign_frames=n_foreign,
        duration_s=duration,
    )


@dataclass
class BusRun:
    """What one daemon run on the virtual bus measured."""

    sent_ns: np.ndarray  # per cycle: perf_counter_ns just before its cycle-closing frame went on the bus (0: none)
    out_ns: np.ndarray  # per cycle: perf_counter_ns when a receiver took its TRFC_RR frame off the bus (0: none)
    handed_ns: np.ndarray  # per cycle: perf_counter_ns when the daemon had handed its TRFC frames to its bus
    wall_s: float
    frames_sent: int
    health: dict[str, Any]
    internal_us: np.ndarray  # the daemon's own frame-dequeued-to-frames-sent latencies
    late_sends: int  # frames the injector sent more than 5 ms after their due time
    extra: dict[str, Any] = field(default_factory=dict)

    def latency_ns(self) -> np.ndarray:
        """Cycle latencies: the cycle-closing frame's send to the TRFC_RR frame's reception. A cycle whose output
        came before its closing frame was sent (the daemon's silent-bus timer closed it first, after this process
        stalled) has no latency; `out_before_sent` counts those."""
        ok = (self.sent_ns > 0) & (self.out_ns > self.sent_ns)
        return (self.out_ns[ok] - self.sent_ns[ok]).astype(np.int64)

    def out_before_sent(self) -> int:
        return int(np.count_nonzero((self.sent_ns > 0) & (self.out_ns > 0) & (self.out_ns <= self.sent_ns)))

    def handed_ns_latency(self) -> np.ndarray:
        ok = (self.sent_ns > 0) & (self.handed_ns > self.sent_ns)
        return (self.handed_ns[ok] - self.sent_ns[ok]).astype(np.int64)

    def decomposition(self) -> dict[str, dict[str, float]] | None:
        """Percentiles (us) of the three legs of the cycle latency: frame sent -> dequeued by the daemon (python-can
        Notifier thread -> asyncio loop), dequeued -> TRFC frames handed to the daemon's bus (the daemon's own
        figure), handed -> received by the other node. None unless every cycle has all stamps (the daemon's own
        figures are per cycle, in order)."""
        ok = (self.sent_ns > 0) & (self.out_ns > 0) & (self.handed_ns > 0)
        if not ok.all() or self.internal_us.size < ok.size:
            return None
        internal_ns = self.internal_us[: ok.size] * 1e3
        handed = (self.handed_ns - self.sent_ns).astype(float)
        return {
            "sent_to_dequeued_us": percentiles_us(handed - internal_ns),
            "dequeued_to_handed_us": percentiles_us(internal_ns),
            "handed_to_received_us": percentiles_us((self.out_ns - self.handed_ns).astype(float)),
        }

    def lost_cycles(self) -> int:
        return int(np.count_nonzero((self.sent_ns > 0) & (self.out_ns == 0)))


def _inject(bus: Any, sched: Schedule, sent_ns: np.ndarray, stop: threading.Event, stats: dict[str, int]) -> None:
    """Send the schedule's frames at their due times (wall clock from now), recording the cycle-closing sends."""
    clock = time.perf_counter
    clock_ns = time.perf_counter_ns
    start = clock()
    late = 0
    sent = 0
    due_s, msgs, closes = sched.due_s, sched.msgs, sched.closes
    for i in range(len(msgs)):
        if stop.is_set():
            break
        due = start + due_s[i]
        now = clock()
        if due - now > 0.0002:
            time.sleep(due - now)
        elif now - due > 0.005:
            late += 1
        k = closes[i]
        if k >= 0:
            sent_ns[k] = clock_ns()
        bus.send(msgs[i])
        sent += 1
    stats["sent"] = sent
    stats["late"] = late


def _observe(bus: Any, t0: float, out_ns: np.ndarray, stop: threading.Event) -> None:
    """Take TRFC_RR frames off the bus and stamp them (this receiver's clock: perf_counter_ns at reception)."""
    clock_ns = time.perf_counter_ns
    n = out_ns.size
    while not stop.is_set():
        msg = bus.recv(timeout=0.05)
        if msg is None:
            continue
        if msg.arbitration_id != TRFC_RR_ID:
            continue
        t = clock_ns()
        k = round((msg.timestamp - t0) / CYCLE_S)
        if 0 <= k < n and out_ns[k] == 0:
            out_ns[k] = t


async def run_daemon_on_bus(sched: Schedule, drain_s: float = 0.5) -> BusRun:
    """Start the real Daemon (default config, virtual interface) as an asyncio task, play `sched` onto its bus from
    a thread, receive its mu frames on a second bus from another thread, then stop it."""
    import can

    from trfcd.daemon import Daemon

    cfg, comp = _components()
    channel = f"trfcd-bench-{os.getpid()}-{time.monotonic_ns()}"
    handed = _HandedToBus(sched.t0, sched.n_cycles)
    daemon = Daemon(
        cfg,
        interface="virtual",
        channel=channel,
        components=comp,
        notifier=_NoNotify(),
        record_latency=True,
        extra_sinks=[handed],
    )
    task = asyncio.get_running_loop().create_task(daemon.run(), name="bench-daemon")
    ready = asyncio.get_running_loop().create_task(daemon.ready.wait())
    done, _ = await asyncio.wait({task, ready}, timeout=10.0, return_when=asyncio.FIRST_COMPLETED)
    if task in done:
        task.result()  # raises the daemon's start-up error
        raise TrfcdError("the daemon stopped before it was ready")
    if ready not in done:
        ready.cancel()
        daemon.stop()
        raise TrfcdError("the daemon did not become ready within 10 s")
    # one peer bus for the injector (send) and the receiver (recv, TRFC_RR only) threads: every frame is copied
    # to exactly one other queue, as on a two-node bus; receive_own_messages=False, so it never reads its own
    peer = can.Bus(
        interface="virtual",
        channel=channel,
        preserve_timestamps=True,
        can_filters=[{"can_id": TRFC_RR_ID, "can_mask": 0x7FF}],
    )
    sent_ns = np.zeros(sched.n_cycles, dtype=np.int64)
    out_ns = np.zeros(sched.n_cycles, dtype=np.int64)
    stop_obs = threading.Event()
    stop_inj = threading.Event()
    stats: dict[str, int] = {}
    obs_thread = threading.Thread(target=_observe, args=(peer, sched.t0, out_ns, stop_obs), daemon=True)
    obs_thread.start()
    t_start = time.perf_counter()
    try:
        await asyncio.to_thread(_inject, peer, sched, sent_ns, stop_inj, stats)
        wall = time.perf_counter() - t_start
        # wait for the last cycle's mu frame (or give up after drain_s), then snapshot the counters before the
        # silent-bus timer starts closing (stale) cycles of its own
        t_end = time.perf_counter() + drain_s
        last = int(np.flatnonzero(sent_ns)[-1]) if sent_ns.any() else 0
        while out_ns[last] == 0 and time.perf_counter() < t_end:
            await asyncio.sleep(0.002)
        health = daemon.health.as_dict()
        internal = np.asarray(list(daemon.latencies_us or ()), dtype=float)
    finally:
        stop_inj.set()
        daemon.stop()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, 10.0)
        stop_obs.set()
        obs_thread.join(2.0)
        peer.shutdown()
    return BusRun(sent_ns, out_ns, handed.ns, wall, stats.get("sent", 0), health, internal, stats.get("late", 0))


def daemon_breakdown(log_path: Path, n_cycles: int = 3000) -> dict[str, Any]:
    """Mean CPU us per cycle of each stage of the daemon's per-cycle work, run synchronously in this thread on the
    recorded drive: decode alone (InputDecoder.decode, 7 frames), assemble (CycleAssembler.feed incl. decode),
    Estimator.step, encode (CanOutput.frames_for: 4 wheel frames, TRFC_Status every 10th cycle), and send (python-can
    virtual bus with one receiver: it deep-copies every frame per receiver; socketcan would be one syscall each)."""
    import can

    from trfcd.io.health import Health
    from trfcd.io.outputs import CanOutput

    cycles, _ = _input_cycles(log_path, n_cycles)
    _, comp = _components()
    health = Health()
    asm = comp.assembler(health)
    est = comp.estimator
    channel = f"trfcd-bench-bd-{os.getpid()}-{time.monotonic_ns()}"
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    pending: list[Any] = []
    out = CanOutput(comp.encoder, pending.extend, health, model_id=comp.model_id)
    clock = time.thread_time_ns
    tot = dict.fromkeys(("decode", "assemble", "step", "encode", "send"), 0)
    n = 0
    try:
        with gc_off():
            for frames in cycles:
                t0 = clock()
                for msg in frames:
                    with contextlib.suppress(Exception):
                        comp.decoder.decode(msg)
                t1 = clock()
                samples = []
                for msg in frames:
                    samples += asm.feed(msg)
                t2 = clock()
                tot["decode"] += t1 - t0
                tot["assemble"] += t2 - t1
                for sample in samples:
                    t2 = clock()
                    e = est.step(sample)
                    t3 = clock()
                    pending.clear()
                    out.on_estimate(e, sample)
                    t4 = clock()
                    for m in pending:
                        tx.send(m, timeout=0)
                    t5 = clock()
                    tot["step"] += t3 - t2
                    tot["encode"] += t4 - t3
                    tot["send"] += t5 - t4
                    n += 1
                while rx.recv(0) is not None:  # keep the receiver's queue short (untimed)
                    pass
    finally:
        tx.shutdown()
        rx.shutdown()
    res: dict[str, Any] = {k: round(v / max(n, 1) / 1e3, 1) for k, v in tot.items()}
    res["cycles"] = n
    return res


def measure_cycle(log_path: Path, n_cycles: int) -> tuple[dict[str, Any], BusRun]:
    """2. The daemon's cycle latency at real time (100 cycles/s, 7 frames each) on an otherwise idle virtual bus."""
    sched = make_schedule(log_path, n_cycles, speed=1.0)
    run = asyncio.run(run_daemon_on_bus(sched))
    lat = run.latency_ns()
    out = percentiles_us(lat)
    extra = {
        "cycles": sched.n_cycles,
        "measured": int(lat.size),
        "lost_cycles": run.lost_cycles(),
        "out_before_sent": run.out_before_sent(),
        "cycles_later_than_10ms": int(np.count_nonzero(lat > 10_000_000)),
        "daemon_late_cycles": run.health.get("late_cycles"),
        "handed_to_bus_us": percentiles_us(run.handed_ns_latency()),
        "internal_us": percentiles_us(run.internal_us * 1e3),
        "legs": run.decomposition(),
        "dropped_cycles": run.health.get("dropped_cycles"),
        "wall_s": round(run.wall_s, 2),
    }
    return {**out, **{"_extra": extra}}, run


def measure_load(log_path: Path, duration_s: float, total_fps: float = 4000.0, foreign_share: float = 0.5):
    """4. The daemon under a saturated bus: `total_fps` frames/s for `duration_s`, `foreign_share` of them IDs
    trfcd does not use (dropped by its filters); the rest are trfcd's own inputs, i.e. the recorded drive played
    at (1 - share) * total / 700 times real time so that trfcd's IDs also carry their half of the load."""
    input_fps = (1.0 - foreign_share) * total_fps
    speed = input_fps / (7.0 / CYCLE_S)
    n_cycles = int(duration_s * speed / CYCLE_S)
    sched = make_schedule(log_path, n_cycles, speed=speed, foreign_fps=foreign_share * total_fps)
    run = asyncio.run(run_daemon_on_bus(sched, drain_s=2.0))
    lat = run.latency_ns()
    h = run.health
    rx_over = int((h.get("bad_frames_by_cause") or {}).get("rx_overflow", 0))
    achieved = run.frames_sent / run.wall_s if run.wall_s > 0 else 0.0
    out = {
        "frames_per_s": round(achieved, 1),
        # never sent, or the estimate failed (the daemon's dropped_cycles also counts late ones: reported apart)
        "lost_cycles": run.lost_cycles() + max(int(h.get("dropped_cycles") or 0) - int(h.get("late_cycles") or 0), 0),
        "queue_overflows": rx_over + int(h.get("tx_queue_full") or 0),
        "cycle_p99_us": percentiles_us(lat)["p99"],
    }
    extra = {
        "duration_s": round(run.wall_s, 2),
        "target_frames_per_s": total_fps,
        "input_frames": sched.input_frames,
        "foreign_frames": sched.foreign_frames,
        "input_speed_x_realtime": round(speed, 3),
        "cycles": sched.n_cycles,
        "cycles_estimated": h.get("cycles"),
        "cycle_us": percentiles_us(lat),
        "internal_us": percentiles_us(run.internal_us * 1e3),
        "rx_overflow": rx_over,
        "tx_queue_full": h.get("tx_queue_full"),
        "queue_drops": h.get("queue_drops"),
        "stale_cycles": h.get("stale_cycles"),
        "bad_frames": h.get("bad_frames_by_cause"),
        "injector_late_frames": run.late_sends,
        "cycles_later_than_10ms": int(np.count_nonzero(lat > 10_000_000)),
        "cycles_later_than_100ms": int(np.count_nonzero(lat > 100_000_000)),
        "daemon_late_cycles": h.get("late_cycles"),
        "daemon_dropped_cycles": h.get("dropped_cycles"),
    }
    return {**out, "_extra": extra}, run


# ---------------------------------------------------------------------------------------------------------------
# 5. training


def model_card(model_path: Path | None = None) -> dict[str, Any] | None:
    """The shipped model card (trfcd/models/tdnn.json), or None."""
    path = model_path or Path(__file__).resolve().parent / "models" / "tdnn.json"
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _num(*values: Any) -> float | None:
    """The first value that is a finite number."""
    for v in values:
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
            return float(v)
    return None


def training_from_card(card: dict[str, Any]) -> dict[str, Any]:
    """Wall time of the training run that produced the shipped model (`trfcd train`: data generation through the
    run-time chain, optimiser, threshold selection), as its card records it, and the test R it reached."""
    tr = card.get("training", {}) or {}
    fit = card.get("fit", {}) or {}
    timing = card.get("timing_s", {}) or {}
    out: dict[str, Any] = {"source": "model card trfcd/models/tdnn.json"}
    out["wall_s"] = _num(card.get("training_seconds"), timing.get("total"), card.get("wall_seconds"))
    out["optimiser_s"] = _num(timing.get("optimiser"), tr.get("train_seconds"))
    out["data_s"] = _num(timing.get("data"), card.get("data_seconds"))
    out["test_R"] = _num((fit.get("test") or {}).get("R"))
    out["training_windows"] = (fit.get("training") or {}).get("n")
    out["stop_reason"] = tr.get("stop_reason")
    out["adam_epochs_run"] = tr.get("adam_epochs_run")
    n, opt = out["training_windows"], out["optimiser_s"]
    epochs = tr.get("adam_epochs_run")
    if isinstance(n, int) and opt and isinstance(epochs, int):
        # a floor: the Adam epochs alone (the L-BFGS iterations process the training set again, uncounted)
        out["samples_per_s_floor"] = round(n * epochs / opt, 1)
    return out


def measure_training_run(data: BenchData, epochs: int = 3) -> dict[str, Any] | None:
    """Training throughput: a timed run of the trainer (trfcd.training.train.train_network, torch) for `epochs`
    Adam epochs (no L-BFGS) on the bench's own windows (simulated scenarios through the run-time chain, truth mu as
    target). Samples per second = training windows x epochs / wall time (each window one forward and backward
    pass per epoch, plus one validation pass per epoch). None without torch."""
    try:
        import torch  # noqa: F401
    except ImportError:
        return None
    import dataclasses

    from trfcd.training.train import TrainConfig, train_network

    # one row per wheel window: [Fy/Fz taps, alpha taps] -> truth mu, as the trainer's data set is laid out
    x = np.concatenate([data.fy_fz, data.alpha], axis=2).reshape(-1, 2 * data.fy_fz.shape[2])
    y = data.mu_true.reshape(-1)
    ok = np.isfinite(x).all(axis=1) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.shape[0] < 100:
        return None
    rng = np.random.default_rng(0)
    split = np.where(rng.random(x.shape[0]) < 0.85, 0, 1)
    n_tr = int((split == 0).sum())
    if n_tr > 30_000:  # enough for a steady rate; keeps the bench short
        keep = np.flatnonzero(split == 0)[30_000:]
        split[keep] = 2  # rows the trainer ignores
        n_tr = 30_000

    def timed(n_epochs: int) -> tuple[float, int]:
        cfg = dataclasses.replace(TrainConfig(), adam_epochs=n_epochs, lbfgs_iters=0, time_budget_s=1e6)
        t0 = time.perf_counter()
        res = train_network(x, y, split, cfg, progress=False)
        wall = time.perf_counter() - t0
        hist = res[-1] if isinstance(res, tuple) and isinstance(res[-1], dict) else {}
        return wall, int(hist.get("adam_epochs_run", n_epochs))

    # the fixed cost (torch set-up, tensors, model) cancels in the difference of two runs
    timed(1)  # warm-up: imports, first allocations
    w1, e1 = timed(1)
    w2, e2 = timed(1 + epochs)
    per_epoch = (w2 - w1) / max(e2 - e1, 1)
    if not per_epoch > 0:  # early stopping ran no more epochs in the longer run: fall back to the whole run
        per_epoch = w2 / max(e2, 1)
    cfg = TrainConfig()
    return {
        "source": "timed here: trfcd.training.train.train_network, Adam epochs (1 and 1 + n runs, difference)",
        "windows": n_tr,
        "epochs": e2 - e1,
        "batch": cfg.adam_batch,
        "threads": cfg.threads,
        "epoch_s": round(per_epoch, 3),
        "samples_per_s": round(n_tr / per_epoch, 1) if per_epoch > 0 else None,
        "wall_s": round(w1 + w2, 2),
    }


# ---------------------------------------------------------------------------------------------------------------
# histogram


def plot_latency_histogram(path: str | Path, series: dict[str, np.ndarray], title: str) -> Path:
    """Normalised histogram of per-iteration times (us, log axis), one series per method, like the paper's
    computation-time figure. Style as trfcd.plots (Agg backend, grid, small legend, 100 dpi)."""
    from trfcd.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    us = {k: np.asarray(v, dtype=float) / 1e3 for k, v in series.items() if v is not None and len(v)}
    lo = min(float(np.percentile(v, 0.1)) for v in us.values())
    hi = max(float(np.percentile(v, 99.9)) for v in us.values())
    edges = np.geomspace(max(lo * 0.8, 0.1), hi * 1.25, 120)
    for j, (label, v) in enumerate(us.items()):
        v = np.clip(v, edges[0], edges[-1])
        w = np.full(v.size, 1.0 / v.size)  # normalised: each series sums to 1
        ax.hist(v, bins=edges, weights=w, histtype="stepfilled", alpha=0.35, color=f"C{j}")
        ax.hist(
            v,
            bins=edges,
            weights=w,
            histtype="step",
            lw=1.4,
            color=f"C{j}",
            label=f"{label}: median {np.median(v):.1f} us (n={v.size})",
        )
    ax.set_xscale("log")
    ax.set_xlabel("computation time per iteration, 4 wheels [us]")
    ax.set_ylabel("fraction of iterations")
    ax.set_title(title)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    from trfcd.plots import save_figure

    return save_figure(fig, path, dpi=100)


# ---------------------------------------------------------------------------------------------------------------
# the whole bench


@dataclass
class Plan:
    """Sizes of one bench run."""

    scenarios: tuple[str, ...]
    tdnn_n: int | None
    nls_n: int | None
    scipy_n: int | None
    step_n: int | None
    cycle_n: int
    replay_s: float
    load_s: float
    train_iters: int
    quick: bool


FULL = Plan(SCENARIOS, None, None, MIN_CYCLES, None, MIN_CYCLES, 600.0, 60.0, 3, False)
QUICK = Plan(QUICK_SCENARIOS, 1000, 500, 100, None, 300, 20.0, 3.0, 0, True)


def cpu_pressure_us() -> int | None:
    """Linux PSI: total microseconds in which at least one runnable task waited for a CPU (/proc/pressure/cpu)."""
    try:
        for line in Path("/proc/pressure/cpu").read_text().splitlines():
            if line.startswith("some"):
                return int(line.rsplit("total=", 1)[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _try(report: dict[str, Any], errors: dict[str, str], name: str, fn: Callable[[], Any]) -> Any:
    """Run one measurement; a part whose code is missing or fails is reported in `errors`, not as a figure.

    Records the part's wall time (`bench_s`) and the machine's CPU pressure during it (`cpu_pressure_pct`: share
    of the time some task was waiting for a CPU, Linux PSI; this bench's own threads count too)."""
    t0 = time.perf_counter()
    p0 = cpu_pressure_us()
    try:
        value = fn()
    except Exception as exc:  # a bench part must not hide the others
        log.debug("bench part %s failed", name, exc_info=True)
        errors[name] = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        return None
    wall = time.perf_counter() - t0
    report.setdefault("bench_s", {})[name] = round(wall, 2)
    p1 = cpu_pressure_us()
    if p0 is not None and p1 is not None and wall > 0:
        report.setdefault("cpu_pressure_pct", {})[name] = round(100.0 * (p1 - p0) / 1e6 / wall, 1)
    return value


PARTS: tuple[str, ...] = ("tdnn", "tdnn_torch", "nls", "nls_scipy", "step", "cycle", "replay", "load", "training")


def _spread(idx: np.ndarray, n: int | None) -> np.ndarray:
    """`n` of the indices, evenly spread over all of them (so every scenario is represented), in order."""
    if n is None or idx.size <= n:
        return idx
    return idx[np.unique(np.linspace(0, idx.size - 1, n).astype(np.int64))]


def run_bench(
    plan: Plan,
    cache_dir: Path,
    plots: Path | None = None,
    model_path: Path | None = None,
    parts: Sequence[str] = PARTS,
) -> dict[str, Any]:
    """Measure the `parts` of `plan`; returns the DESIGN.md report (plus extra keys: machine, ratios, targets,
    detail, errors)."""
    report: dict[str, Any] = {key: None for key in ("tdnn_us", "tdnn_torch_us", "nls_us", "nls_scipy_us", "step_us")}
    report.update(cycle_us=None, replay_x_realtime=None, frames_per_s=None, load=None, training_s=None)
    errors: dict[str, str] = {}
    report["machine"] = machine_info()
    report["quick"] = plan.quick
    detail: dict[str, Any] = {}
    raw: dict[str, np.ndarray] = {}
    want = set(parts)

    micro = want & {"tdnn", "tdnn_torch", "nls", "nls_scipy", "step", "training"}
    data = _try(report, errors, "data", lambda: load_data(plan.scenarios)) if micro else None
    model = _try(report, errors, "model", lambda: load_model(model_path)) if micro else None
    if data is not None:
        detail["data"] = {"scenarios": data.names, "cycles": data.cycles, "windows": data.n_windows}
    if data is not None and model is not None:
        if "tdnn" in want:
            info: dict[str, Any] = {}
            r = _try(report, errors, "tdnn", lambda: measure_tdnn(data, model, plan.tdnn_n, info))
            if r:
                report["tdnn_us"], raw["tdnn"] = r
                detail["tdnn"] = {"n": int(r[1].size), **info}
        if "tdnn_torch" in want:
            info = {}
            r = _try(report, errors, "tdnn_torch", lambda: measure_tdnn_torch(data, model, plan.tdnn_n, info))
            if r:
                report["tdnn_torch_us"], raw["tdnn_torch"] = r
                detail["tdnn_torch"] = {"n": int(r[1].size), **info}
    if data is not None:
        from trfcd.estimation.pipeline import Estimator

        est = Estimator(data.vehicle, model=model)  # its own NLS fitter and threshold
        fitter = est.nls.fitter
        idx = data.excited_all(est.alpha_threshold_rad)
        detail["nls"] = {"windows_all_wheels_excited": int(idx.size), "model": fitter.model}
        if "nls" in want:
            info = {}
            n_idx = _spread(idx, plan.nls_n)
            r = _try(report, errors, "nls", lambda: measure_nls_estimator(data, n_idx, info))
            if r:
                report["nls_us"], raw["nls"] = r
                detail["nls"].update(n=int(r[1].size), what="NlsEstimator.step per cycle (warm start + global)", **info)
            info = {}
            r = _try(report, errors, "nls_global", lambda: measure_nls(data, fitter, n_idx, info))
            if r:
                detail["nls_global"] = {
                    "what": "NlsFitter.fit alone: the global search from scratch on each window",
                    "n": int(r[1].size),
                    **r[0],
                    **info,
                }
        if "nls_scipy" in want:
            info = {}
            r = _try(
                report, errors, "nls_scipy", lambda: measure_nls_scipy(data, fitter, _spread(idx, plan.scipy_n), info)
            )
            if r:
                report["nls_scipy_us"], raw["nls_scipy"], agree = r
                detail["nls_scipy"] = {"n": int(r[1].size), **info, **agree}
        if "step" in want:
            info = {}
            r = _try(report, errors, "step", lambda: measure_step(data, model, plan.step_n, info))
            if r:
                report["step_us"], raw["step"] = r
                detail["step"] = {"n": int(r[1].size), "tdnn_model": model is not None, **info}
                split = _try(report, errors, "step_split", lambda: measure_step_split(data, model, plan.step_n))
                if split:
                    detail["step"]["daemon_split"] = split
            r = _try(
                report, errors, "step_breakdown", lambda: step_breakdown(data, model, 2000 if plan.quick else 5000)
            )
            if r:
                detail["step_breakdown_mean_us"] = r

    card = model_card() if "training" in want else None
    training: dict[str, Any] = {}
    if "training" not in want:
        pass
    elif card is not None:
        training["card"] = training_from_card(card)
        report["training_s"] = training["card"].get("wall_s")
    else:
        errors["training_card"] = "no model card trfcd/models/tdnn.json"
    if "training" in want and plan.train_iters and data is not None:
        r = _try(report, errors, "training_run", lambda: measure_training_run(data, plan.train_iters))
        if r:
            training["timed_run"] = r
    detail["training"] = training
    data = None  # the daemon runs below should not share the process with ~100 MB of windows
    gc.collect()

    log_path = None
    if want & {"cycle", "replay", "load"}:
        log_path = _try(report, errors, "drive_log", lambda: drive_log(cache_dir, plan.replay_s))
    if log_path is not None:
        log_path, rec_s = log_path
        detail["drive_log"] = {"path": str(log_path), "recorded_now_s": round(rec_s, 1)}
        if "cycle" in want:
            bd = _try(
                report, errors, "daemon_breakdown", lambda: daemon_breakdown(log_path, 500 if plan.quick else 3000)
            )
            if bd:
                detail["daemon_breakdown_mean_us"] = bd
            r = _try(report, errors, "cycle", lambda: measure_cycle(log_path, plan.cycle_n))
            if r:
                stats, run = r
                detail["cycle"] = stats.pop("_extra")
                report["cycle_us"] = stats
                raw["cycle"] = run.latency_ns()
        if "replay" in want:
            r = _try(report, errors, "replay", lambda: measure_replay(log_path))
            if r:
                report["replay_x_realtime"] = r["x_realtime"]
                report["frames_per_s"] = r["frames_per_s"]
                detail["replay"] = r
        if "load" in want:
            r = _try(report, errors, "load", lambda: measure_load(log_path, plan.load_s))
            if r:
                stats, _run = r
                detail["load"] = stats.pop("_extra")
                report["load"] = stats

    report["ratios"] = ratios(report)
    report["targets"] = targets(report)
    report["detail"] = detail
    with contextlib.suppress(OSError, AttributeError):
        report["machine"]["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    if errors:
        report["errors"] = errors
    if plots is not None:
        hist = {k: raw[k] for k in ("tdnn", "tdnn_torch", "nls", "nls_scipy") if k in raw}
        names = {"tdnn": "TDNN numpy", "tdnn_torch": "TDNN torch", "nls": "NLS trfcd", "nls_scipy": "NLS scipy"}
        if hist:
            p = plot_latency_histogram(
                Path(plots) / "bench_latency_hist.png",
                {names[k]: v for k, v in hist.items()},
                "Computation time per iteration: TDNN vs NLS (normalised)",
            )
            report["plots"] = [str(p)]
    return report


def _p(report: dict[str, Any], key: str, pct: str = "p50") -> float | None:
    v = report.get(key)
    return None if not isinstance(v, dict) else v.get(pct)


def ratios(report: dict[str, Any]) -> dict[str, float | None]:
    """Ratios of medians (p50), all measured in this run."""

    def r(a: str, b: str) -> float | None:
        x, y = _p(report, a), _p(report, b)
        return round(x / y, 2) if x and y else None

    return {
        "nls_over_tdnn": r("nls_us", "tdnn_us"),
        "scipy_over_trfcd_nls": r("nls_scipy_us", "nls_us"),
        "torch_over_numpy_tdnn": r("tdnn_torch_us", "tdnn_us"),
        "step_over_tdnn": r("step_us", "tdnn_us"),
        "paper_nls_over_tdnn": round(3.379 / 0.594, 2),
    }


def targets(report: dict[str, Any]) -> dict[str, bool | None]:
    """Issue 6's targets: True met, False missed, None not measured."""
    out: dict[str, bool | None] = {}
    for key, (pct, limit, _) in TARGETS.items():
        v = _p(report, key, pct)
        out[key] = None if v is None else bool(v <= limit)
    rat = report.get("ratios") or ratios(report)
    s = rat.get("scipy_over_trfcd_nls")
    out["nls_10x_faster_than_scipy"] = None if s is None else bool(s >= 10.0)
    x = report.get("replay_x_realtime")
    out["replay_x_realtime"] = None if x is None else bool(x >= 20.0)
    load = report.get("load")
    out["load_no_lost_cycles"] = None if not load else bool(load.get("lost_cycles") == 0)
    return out


def _mark(ok: bool | None) -> str:
    return "" if ok is None else ("ok" if ok else "MISSED")


def format_table(report: dict[str, Any]) -> str:
    m = report.get("machine", {})
    la = m.get("load_avg_start")
    lines = [
        f"trfcd bench{' --quick' if report.get('quick') else ''} on {m.get('cpu')}, {m.get('cores')} cores "
        f"({m.get('cores_usable')} usable); load average at start {la}, at end {m.get('load_avg_end')}",
        f"python {m.get('python')}, numpy {m.get('numpy')}, scipy {m.get('scipy')}",
        "CPU pressure during the parts (share of time some task waited for a CPU, PSI): "
        + (", ".join(f"{k} {v} %" for k, v in (report.get("cpu_pressure_pct") or {}).items()) or "n/a"),
        "",
        f"{'per call, 4 wheels':<30} {'n':>6} {'p50 us':>9} {'p99 us':>9} {'max us':>9} {'mean/cpu us':>13}  target",
    ]
    det = report.get("detail", {})
    tg = report.get("targets", {})
    rows = [
        ("tdnn_us", "TDNN numpy", "tdnn"),
        ("tdnn_torch_us", "TDNN torch (same weights)", "tdnn_torch"),
        ("nls_us", "NLS trfcd (per cycle)", "nls"),
        ("nls_scipy_us", "NLS scipy least_squares", "nls_scipy"),
        ("step_us", "Estimator.step", "step"),
        ("cycle_us", "daemon cycle, virtual bus", "cycle"),
    ]
    for key, label, dkey in rows:
        v = report.get(key)
        n = (det.get(dkey) or {}).get("n", (det.get(dkey) or {}).get("measured", ""))
        target = TARGETS.get(key, ("", 0, ""))[2]
        if key == "nls_scipy_us":
            target, mark = ">= 10x trfcd NLS", _mark(tg.get("nls_10x_faster_than_scipy"))
        else:
            mark = _mark(tg.get(key))
        if v is None:
            lines.append(f"{label:<30} {'':>6} {'n/a':>9} {'':>9} {'':>9} {'':>13}  {target} {mark}".rstrip())
            continue
        d = det.get(dkey) or {}
        mc = f"{d['wall_mean_us']:.0f}/{d['cpu_mean_us']:.0f}" if "cpu_mean_us" in d else ""
        lines.append(
            f"{label:<30} {n!s:>6} {v['p50']:>9.1f} {v['p99']:>9.1f} {v['max']:>9.1f} {mc:>13}  {target} {mark}".rstrip()
        )
    cpu_rows = [
        (label, (det.get(dkey) or {}).get("cpu_us"))
        for _, label, dkey in rows
        if isinstance((det.get(dkey) or {}).get("cpu_us"), dict)
    ]
    if cpu_rows:
        lines.append(
            "same calls in thread CPU time (not inflated by other processes): "
            + "; ".join(f"{lab} p50 {c['p50']:.0f} / p99 {c['p99']:.0f} / max {c['max']:.0f} us" for lab, c in cpu_rows)
        )
    rat = report.get("ratios", {})
    lines.append("")
    lines.append(
        f"ratios (p50, same run): NLS/TDNN {_x(rat.get('nls_over_tdnn'))} (paper {_x(rat.get('paper_nls_over_tdnn'))}); "
        f"scipy/trfcd NLS {_x(rat.get('scipy_over_trfcd_nls'))}; torch/numpy TDNN {_x(rat.get('torch_over_numpy_tdnn'))}"
    )
    ng = det.get("nls_global") or {}
    nl = det.get("nls") or {}
    if ng:
        lines.append(
            f"NLS trfcd per cycle = NlsEstimator.step ({nl.get('warm_fits')} warm-started fits, {nl.get('global_fits')} "
            f"global searches); the global search alone (NlsFitter.fit): p50 {ng['p50']} / p99 {ng['p99']} / max "
            f"{ng['max']} us"
        )
    ns = det.get("nls_scipy") or {}
    if ns:
        lines.append(
            f"NLS agreement on {ns.get('wheel_fits_compared')} wheel fits: |mu trfcd - mu scipy| < 1e-3 in "
            f"{_pct(ns.get('within_1e-3'))}, trfcd cost <= scipy's in {_pct(ns.get('trfcd_cost_not_worse'))}"
        )
    sp = (det.get("step") or {}).get("daemon_split") or {}
    if sp:
        a, c = sp["step_us"], sp["run_checker_us"]
        lines.append(
            f"as the daemon runs it: Estimator.step p50 {a['p50']} / p99 {a['p99']} us before the frames go out, "
            f"then Estimator.run_checker (the NLS) p50 {c['p50']} / p99 {c['p99']} us"
        )
    bd = det.get("step_breakdown_mean_us") or {}
    if bd:
        lines.append(
            f"Estimator.step mean CPU time by stage (us, {bd.get('cycles')} cycles, NLS fit in "
            f"{_pct(bd.get('nls_fit_share'))} of them): {_stage_list(bd)}; total {bd.get('step')}"
        )
        slow = bd.get("slowest_1pct") or {}
        if slow:
            lines.append(
                f"  the slowest 1 % of those cycles: {_stage_list(slow)}; total {slow.get('step')} "
                f"(the NLS's global search made {_pct(bd.get('nls_global_share'))} of its fits, the warm start the rest)"
            )
    cyc = det.get("cycle") or {}
    if cyc:
        lines.append(
            f"daemon: {cyc.get('measured')} of {cyc.get('cycles')} cycles at real time, lost {cyc.get('lost_cycles')}, "
            f"later than 10 ms {cyc.get('cycles_later_than_10ms')}; "
            f"to frames handed to the daemon's bus p50 {cyc['handed_to_bus_us']['p50']} / p99 "
            f"{cyc['handed_to_bus_us']['p99']} us; in-daemon (frame dequeued -> frames sent) p50 "
            f"{cyc['internal_us']['p50']} / p99 {cyc['internal_us']['p99']} us"
        )
    legs = (det.get("cycle") or {}).get("legs")
    if legs:
        lines.append(
            "daemon cycle legs p50 / p99 us: frame sent -> dequeued by the loop (Notifier thread) "
            f"{legs['sent_to_dequeued_us']['p50']} / {legs['sent_to_dequeued_us']['p99']}; dequeued -> frames handed "
            f"to the bus {legs['dequeued_to_handed_us']['p50']} / {legs['dequeued_to_handed_us']['p99']}; handed -> "
            f"received {legs['handed_to_received_us']['p50']} / {legs['handed_to_received_us']['p99']}"
        )
    dbd = det.get("daemon_breakdown_mean_us") or {}
    if dbd:
        lines.append(
            f"daemon work per cycle, mean CPU us ({dbd.get('cycles')} cycles, one thread, no bus wait): assemble "
            f"{dbd['assemble']} (of which decode {dbd['decode']}), step {dbd['step']}, encode {dbd['encode']}, "
            f"virtual-bus send {dbd['send']}"
        )
    rp = det.get("replay")
    if rp:
        lines.append(
            f"replay: {rp['log_s']:.0f} s log, {rp['frames']} frames in {rp['wall_s']:.1f} s = "
            f"{rp['x_realtime']:.1f}x real time ({_mark(tg.get('replay_x_realtime'))} >= 20x), "
            f"{rp['frames_per_s']:.0f} frames/s (log reader alone {rp['read_only_frames_per_s']:.0f}/s, "
            f"decoder alone {rp['decode_only_frames_per_s']:.0f}/s); "
            + (
                f"the log read in a second process; in one process {rp['one_process_x_realtime']:.1f}x"
                if rp.get("reader_process")
                else "in one process"
            )
        )
    ld = report.get("load")
    if ld:
        e = det.get("load", {})
        lines.append(
            f"load: {ld['frames_per_s']:.0f} frames/s for {e.get('duration_s')} s (half foreign IDs; trfcd inputs at "
            f"{e.get('input_speed_x_realtime')}x real time): lost cycles {ld['lost_cycles']} "
            f"({_mark(tg.get('load_no_lost_cycles'))}), queue overflows {ld['queue_overflows']}, "
            f"cycle p99 {ld['cycle_p99_us']} us; {e.get('cycles_later_than_10ms')} of {e.get('cycles')} cycles "
            f"later than 10 ms"
        )
    tr = det.get("training") or {}
    if tr.get("card"):
        c = tr["card"]
        lines.append(
            f"training (model card): {_f(c.get('wall_s'), '.0f')} s wall for `trfcd train` ({_f(c.get('data_s'), '.0f')} "
            f"s data, {_f(c.get('optimiser_s'), '.0f')} s optimiser) to test R {_f(c.get('test_R'), '.4f')} (paper: 7002 s, "
            f"R 0.9406), {c.get('training_windows')} training windows"
        )
    if tr.get("timed_run"):
        t = tr["timed_run"]
        lines.append(
            f"training throughput (timed run here, Adam, batch {t['batch']}, {t['threads']} threads): "
            f"{_f(t.get('samples_per_s'), '.0f')} samples/s ({t['windows']} windows, {t['epoch_s']} s per epoch)"
        )
    if report.get("plots"):
        lines.append(f"plots: {', '.join(report['plots'])}")
    for k, v in (report.get("errors") or {}).items():
        lines.append(f"not measured: {k}: {v}")
    return "\n".join(lines)


def _f(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _x(r: float | None) -> str:
    return "n/a" if r is None else f"{r:.1f}x"


def _stage_list(d: dict[str, Any]) -> str:
    """'observer 183.7, slip 11.6, ...': the step's stages in STAGES order, then "other", those present in d."""
    return ", ".join(f"{k} {d[k]}" for k in (*(n for n, _ in STAGES), "other") if k in d)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def clean_json(o: Any) -> Any:
    """NaN/inf -> null, numpy scalars -> python."""
    if isinstance(o, dict):
        return {str(k): clean_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean_json(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object (DESIGN.md keys) instead of a table")
    parser.add_argument("--plots", type=Path, default=None, help="write the TDNN vs NLS time histogram PNG here")
    parser.add_argument("--quick", action="store_true", help="small sample counts, a few seconds of load (< 60 s)")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="folder for the recorded drive log")
    parser.add_argument("--only", default=None, help=f"comma-separated parts to run (default all): {','.join(PARTS)}")
    parser.add_argument("--model", type=Path, default=None, help="TDNN weights .npz (default trfcd/models/tdnn.npz)")


def run(args: argparse.Namespace) -> int:
    plan = QUICK if args.quick else FULL
    if getattr(args, "verbose", 0) == 0:
        # the daemon under test logs its start/stop lines at INFO: keep them out of the table
        logging.getLogger("trfcd.daemon").setLevel(logging.WARNING)
    parts = PARTS
    if args.only:
        parts = tuple(p.strip() for p in args.only.split(",") if p.strip())
        unknown = [p for p in parts if p not in PARTS]
        if unknown:
            raise TrfcdError(f"--only: unknown part(s) {', '.join(unknown)} (parts: {', '.join(PARTS)})")
    report = run_bench(plan, args.cache, args.plots, model_path=args.model, parts=parts)
    if args.json:
        _say(json.dumps(clean_json(report)))
    else:
        _say(format_table(clean_json(report)))
    return 0
