"""The estimator: one `Estimator.step(sample) -> Estimate` per 10 ms cycle, the paper's whole chain.

    Sample -> the IMU/INS signals turned to the body's axes and moved to the CG  trfcd.estimation.mounting
           -> ForceObserver (EKF cascade: Fx, Fy, Fz)       trfcd.estimation.forces
           -> slip angles (eq. 1, measured u, v, r, delta)  trfcd.estimation.slip
           -> 5 Hz low-pass on Fy, Fz and alpha             trfcd.estimation.lowpass   (Fy/Fz = Fy_f / Fz_f)
           -> 50-tap windows (ring buffer)                  (Fy/Fz, alpha, Fy, Fz) per wheel
           -> TDNN (numpy)                                  trfcd.estimation.tdnn
           -> fusion of the windows over time (Kalman)      trfcd.estimation.fusion
           -> arbiter: published mu, status, confidence     trfcd.estimation.arbiter
           -> NLS (Dugoff | Brush) + its residual           trfcd.estimation.nls       (warm-started per cycle)

Pure: no I/O (beyond loading the weights once), no clock, no asyncio; the state (observer, filter, ring,
counters, arbiter) is explicit and `reset()` clears it. `step` never raises on bad input values: a non-finite
sample or an invalid observer cycle is a FAULT cycle (nothing enters the filter or the windows), a stale required
input (types.REQUIRED_INPUTS: not the suspension, the GNSS/INS velocity, the wheel speeds or the torques, which the
observer does without, though it needs one of VELOCITY_INPUTS) is a STALE_INPUT cycle (the chain does not step and
resumes by itself), as are front steering angles the observer rejects (trfcd.estimation.steering: the observer steps,
the windows do not, and the arbiter holds what it published ROLLBACK_S before) and an IMU it rejects
(trfcd.estimation.imu: the same, but the observer pauses and starts over), and a gap in bus time longer than
`max_gap_s` restarts the signal chain (observer, filter, windows; the arbiter keeps its held values). Below
`min_speed_m_s` no slip angle counts as lateral excitation (eq. 1 divides by ~u: velocity noise would look like
slip), so a slow or standing car holds.

The NLS, the arbiter's checker, is fitted after the cycle's Estimate is made, on the cycle's windows, and the
arbiter of the next cycle uses that fit: the published mu never waits for the NLS. A live caller runs the fit
with `run_checker()` once the cycle's frames are out (the daemon does), off the latency path; otherwise `step`
runs it first thing in the next cycle. Either way the results are the same. The NLS value the arbiter compares
with is one cycle (10 ms, one of the window's 50 samples) older than the TDNN's.

A net trained for another car than the configured one (its card's data.vehicle) reads this car's slip angles and
loads scaled onto the trained car's by the two data sheets' C_alpha and static loads (`car_input_scales`); for the
car it was trained for nothing is scaled.

Batch helpers for training and evaluation run exactly this chain: `Estimator.run(samples)` (every output, per
cycle) and `Estimator.features(samples)` + `feature_windows(...)` (the TDNN inputs, through the same observer,
slip, filter and ring code path as `step`, with the TDNN and NLS skipped).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from trfcd.errors import ConfigError
from trfcd.estimation.alignment import StraightRunning
from trfcd.estimation.arbiter import DOMAIN_INPUTS, Arbiter, ArbiterParams
from trfcd.estimation.fusion import FusionParams, MuFusion
from trfcd.estimation.lowpass import LowPass
from trfcd.estimation.mounting import LeverArm
from trfcd.estimation.nls import NlsEstimator, NlsFitter, NlsModel
from trfcd.estimation.slip import SlipAngles
from trfcd.estimation.tdnn import DEFAULT_MODEL_FILE, PARTNER, TdnnModel, canonical_sign, card_path
from trfcd.estimation.types import CYCLE_S, REQUIRED_INPUTS, VELOCITY_INPUTS, Estimate, Input, Sample, Status
from trfcd.params import VehicleParams, static_wheel_loads_n, vehicle_digest
from trfcd.tomlconfig import load_dataclass

log = logging.getLogger(__name__)

MASS_TOLERANCE = 0.02  # of the data-sheet mass: the weighing's own spread beyond the trained mass range
_P = TypeVar("_P")

DEFAULT_TAPS = 50
FZ_MIN_N = 100.0  # Fy/Fz uses at least this load (a lifted wheel must not blow the ratio up)
MAX_GAP_S = 0.5  # a longer gap in bus time restarts the observer, the filter and the windows
MIN_SPEED_M_S = 3.0  # below this forward speed no slip angle counts as lateral excitation
# When the steering check rejects both front angles (or the IMU check the IMU) the estimate holds what it published
# ROLLBACK_S before: the signal failed before the check could tell (its low-pass, and a failure that starts on the
# side it cannot see), and the windows of that second may have moved the fused mu. Snapshots every SNAPSHOT_CYCLES
# estimating cycles.
ROLLBACK_S = 1.0
SNAPSHOT_CYCLES = 10
# the keys of `Estimator.sensor_report` that count the failed-signal checks' episodes (none on a sound drive)
FAILED_SIGNAL_KEYS = (
    "wheel_speed_faults",
    "torque_faults",
    "gnss_velocity_faults",
    "steering_faults",
    "steering_jumps",
    "imu_faults",
    "free_rolling_radii_taken",
)

_REQUIRED = int(REQUIRED_INPUTS)
_VELOCITY = int(VELOCITY_INPUTS)
_GNSS = int(Input.GNSS_VELOCITY)
_WHEEL_SPEED = int(Input.WHEEL_SPEED)
_IMU = int(Input.IMU_ACCEL | Input.IMU_GYRO)

# ring channels
_FYFZ, _ALPHA, _FY, _FZ = 0, 1, 2, 3


def resolve_model(model: TdnnModel | str | Path | bool | None) -> TdnnModel | None:
    """A TdnnModel from a model, a path, or None or True (the shipped trfcd/models/tdnn.npz); False: no TDNN (NLS
    only).

    An explicit path that is missing or bad raises ConfigError. If the *default* file does not exist (no model
    shipped yet), a warning is logged and None is returned: the estimator then runs NLS-only (NLS_FALLBACK).
    """
    if isinstance(model, TdnnModel):
        return model
    if model is False:
        return None
    if model is None or model is True or str(model) == "":
        if not DEFAULT_MODEL_FILE.exists():
            log.warning("no TDNN model at %s: running NLS-only (status NLS_FALLBACK)", DEFAULT_MODEL_FILE)
            return None
        return TdnnModel.load(DEFAULT_MODEL_FILE)
    return TdnnModel.load(model)


def _card_params(model: TdnnModel | None, key: str, cls: type[_P]) -> _P | None:
    """The model card's `key` object as the frozen dataclass `cls`; None without one, or when it holds only notes
    (e.g. a fusion the selection declined). Keys that are not fields of `cls` are the exporter's notes (how a
    value was chosen)."""
    if model is None or not isinstance(model.card.get(key), dict):
        return None
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]  (cls is a dataclass)
    given = {k: v for k, v in model.card[key].items() if k in known}
    if not given:
        return None
    where = card_path(model.path) if model.path else "<model card>"
    return load_dataclass(cls, given, file=where, prefix=key)


_WARNED_CARS: set[tuple[Any, str]] = set()  # (model path, configured car's digest) already logged


class Estimator:
    """The per-cycle friction estimator for one vehicle (see the module doc).

    model: a TdnnModel, a weights path, None (the shipped trfcd/models/tdnn.npz; NLS-only with a warning if none
    is shipped) or False (no TDNN: NLS only). arbiter_params: None = the model card's "arbiter" object, else
    defaults. fusion_params: None = the card's "fusion" object (the identity if it has none), False = the
    identity (the raw window estimate, held), or explicit FusionParams. observer: the force observer (default
    trfcd.estimation.forces.ForceObserver(vehicle)); tests may pass a stand-in with the same step/reset interface. extra_nls: further NLS models fitted on the same windows
    (their mu appears in `run()` as mu_nls_<model>).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        model: TdnnModel | str | Path | bool | None = None,
        nls_model: NlsModel = "dugoff",
        alpha_threshold_rad: float = float(np.deg2rad(1.0)),
        mu0: float = 0.5,
        *,
        arbiter_params: ArbiterParams | None = None,
        fusion_params: FusionParams | bool | None = None,
        observer: Any = None,
        extra_nls: Sequence[NlsModel] = (),
        taps: int | None = None,
        max_gap_s: float = MAX_GAP_S,
        min_speed_m_s: float = MIN_SPEED_M_S,
        car_scaling: bool = True,
        use_suspension: bool = True,
    ) -> None:
        if observer is None:
            from trfcd.estimation.forces import ForceObserver

            observer = ForceObserver(vehicle, use_suspension=use_suspension)
        self.vehicle = vehicle
        self.model = resolve_model(model)
        if self.model is not None and taps is not None and taps != self.model.taps:
            raise ConfigError(f"{self.model.path}: model has {self.model.taps} taps, estimator asked for {taps}")
        self.taps = self.model.taps if self.model is not None else int(taps or DEFAULT_TAPS)
        self.observer = observer
        self.alpha_threshold_rad = float(alpha_threshold_rad)
        self.mu0 = float(mu0)
        self.max_gap_s = float(max_gap_s)
        self.min_speed_m_s = float(min_speed_m_s)
        self._zeros4 = np.zeros(4)
        self._no_wheels = np.zeros(4, dtype=bool)
        body = vehicle.body
        est = vehicle.estimator
        cf, cr = est.cornering_stiffness_front_n_rad, est.cornering_stiffness_rear_n_rad
        self.c_alpha = np.array([cf, cf, cr, cr])
        self.slip = SlipAngles(body.a_m, body.b_m, body.half_track_m)
        self.lowpass = LowPass(12)
        mnt = vehicle.mounting
        self.mounting = None if mnt.neutral else LeverArm(mnt.imu_position_m, mnt.velocity_position_m, mnt.rotation())
        # straight running's check of the unit's yaw, the steer zeros and the rolling radii
        self.alignment = StraightRunning(body.wheelbase_m, vehicle.wheel.radius_m)
        self.nls_model = nls_model
        self.nls = NlsEstimator(NlsFitter(nls_model, self.c_alpha), self.alpha_threshold_rad, self.mu0)
        self.extra_nls = {
            m: NlsEstimator(NlsFitter(m, self.c_alpha), self.alpha_threshold_rad, self.mu0) for m in extra_nls
        }
        # the trained model's card carries the arbiter's thresholds and the fusion's noise table, chosen from data
        if arbiter_params is None:
            arbiter_params = _card_params(self.model, "arbiter", ArbiterParams)
        self.arbiter_params = arbiter_params or ArbiterParams()
        self.arbiter = Arbiter(self.c_alpha, self.alpha_threshold_rad, self.mu0, self.arbiter_params)
        self._low_mu_check = self.arbiter_params.mu_trained_min > 0  # the arbiter's evidence is computed only then
        if fusion_params is None:
            fusion_params = _card_params(self.model, "fusion", FusionParams)
        self.fusion_params = fusion_params or None
        self.fusion = MuFusion(self.fusion_params, self.mu0)
        T = self.taps
        self._ring = np.zeros((4, 4, 2 * T))  # (channel, wheel, 2T): each sample written twice -> views
        self._x12 = np.empty(12)
        m = self.model
        # the training domain: each input's (lo, hi, width) over the training windows; an input beyond it by more
        # than its margin (in widths) somewhere in the window sends that wheel to the NLS (arbiter.py)
        self._domain_margins = tuple(float(getattr(self.arbiter_params, f"domain_margin_{k}")) for k in DOMAIN_INPUTS)
        if m is not None:
            self._dom_fyfz_t = _domain(m.domain_fyfz)
            self._dom_alpha_t = _domain(m.domain_alpha)
            self._dom_fz_t = None if m.domain_fz is None else _domain(m.domain_fz)
        # the cars the net was trained on, as mass over the data sheet's (the card; older cards: no check)
        ms = ((m.card or {}).get("input_ranges") or {}).get("mass_scale") if m is not None else None
        m_nom = vehicle.body.mass_kg
        self._dom_mass_kg = (
            None if not ms else (m_nom * (float(ms[0]) - MASS_TOLERANCE), m_nom * (float(ms[1]) + MASS_TOLERANCE))
        )
        self._car_in_domain = True
        self._car_scales = car_input_scales(m, vehicle) if car_scaling else None
        self._same_car = self._trained_for(vehicle)
        self.features_only = False  # True: skip TDNN/NLS/arbiter (the training feature path)
        self.reset()

    @property
    def model_id(self) -> int:
        """The TDNN weights' 32-bit id (0 when running NLS-only)."""
        return self.model.model_id if self.model is not None else 0

    @classmethod
    def from_config(cls, cfg: Any, config_file: str | Path | None = None) -> Estimator:
        """Build from trfcd.config.Config ([estimator]: vehicle, model, nls_model, alpha_threshold_deg, mu0,
        wheel_loads).

        Relative paths are taken from the config file's folder when `config_file` is given.
        """
        from trfcd.config import resolve_path
        from trfcd.params import DEFAULT_VEHICLE_FILE, load_vehicle

        e = cfg.estimator
        base = Path(config_file).resolve().parent if config_file else None
        vehicle = load_vehicle(resolve_path(e.vehicle, DEFAULT_VEHICLE_FILE, base))
        model: Path | None = resolve_path(e.model, DEFAULT_MODEL_FILE, base) if e.model else None
        return cls(
            vehicle,
            model,
            e.nls_model,
            float(np.deg2rad(e.alpha_threshold_deg)),
            e.mu0,
            use_suspension=e.wheel_loads == "suspension",
        )

    # -- state -------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: observer, filter, windows, NLS latches and held values, arbiter."""
        self._reset_chain()
        self._t_last: float | None = None
        self.nls.reset()
        for e in self.extra_nls.values():
            e.reset()
        self.arbiter.reset()
        self.fusion.reset()
        # (bus time, published mu, confidence, fusion x, fusion P) every SNAPSHOT_CYCLES pushes (_roll_back)
        self._history: deque = deque(maxlen=int(2 * ROLLBACK_S / (SNAPSHOT_CYCLES * CYCLE_S)) + 1)
        self.alignment.reset()
        self._alignment_logged: set[str] = set()  # the checks already logged ("yaw", "steer", "radius")
        planar = getattr(self.observer, "planar", None)
        if planar is not None:
            planar.set_rolling_radius_scales(None)
        self.mu_tdnn = np.full(4, self.mu0)
        self.mu_window = np.full(4, self.mu0)
        self._last_forces = (np.zeros(4), np.zeros(4), np.full(4, np.nan))
        self.cycles = 0
        self.pushed = False  # this cycle's values entered the windows
        self._pushes = 0  # cycles that entered the windows so far
        self._nls_pushes = -2  # _pushes at the last NLS call
        self._checker_due: tuple[int, np.ndarray, np.ndarray, bool, int] | None = None  # see run_checker
        self._checked_push = -2  # _pushes of the windows the NLS last fitted

    def _reset_chain(self) -> None:
        """Restart the signal chain (observer, filter, windows) but keep what was estimated."""
        self.observer.reset()
        if self.mounting is not None:
            self.mounting.reset()
        self._restart_windows()

    def _snapshot(self, t: float) -> None:
        """Keep what the arbiter publishes and the fusion's state, for `_roll_back`."""
        arb, fu = self.arbiter, self.fusion
        self._history.append((t, arb.mu.copy(), arb.confidence.copy(), list(fu.x), list(fu.P)))

    def _roll_back(self, t: float) -> None:
        """Publish again, and fuse on from, the newest snapshot taken at bus time t or before (none: nothing)."""
        older = [h for h in self._history if h[0] <= t]
        if not older:
            return
        _, mu, conf, x, P = older[-1]
        arb, fu = self.arbiter, self.fusion
        arb.mu[:] = mu
        arb.confidence[:] = conf
        fu.x, fu.P = list(x), list(P)
        self.mu_tdnn = np.array(x)
        if hasattr(self.observer, "mu_road"):
            self.observer.mu_road = 0.5 * float(mu[0] + mu[1])
        self._history.clear()

    def _restart_windows(self) -> None:
        """Restart the 5 Hz filter and the windows (not the observer) but keep what was estimated."""
        self._required_held = False
        self.lowpass.reset()
        self._checker_due = None  # its windows are gone
        self.nls.cold_start()
        for e in self.extra_nls.values():
            e.cold_start()
        self._ring[...] = 0.0
        self._pos = 0
        self.fill = 0  # samples in the windows since the chain (re)started, up to taps
        self.segment = getattr(self, "segment", -1) + 1  # chain restarts so far (feature_windows splits on them)
        T = self.taps
        self._exc_age = [T] * 4  # cycles since |alpha| > alpha_thres, per wheel
        self._ood_age = [T] * 4  # cycles since an input left the training domain by more than its margin, per wheel
        # per window slot, each input's excursion outside its training range (DOMAIN_INPUTS x wheel, flat), in range
        # widths; the samples of the refill are not checked: the windows start clean (domain_excursion)
        self._excursion = [(0.0,) * 12] * T
        self._filtered = np.full(12, np.nan)

    @property
    def domain_excursion(self) -> np.ndarray:
        """(DOMAIN_INPUTS, wheel): how far each input of each wheel's current window (or of its axle partner's, for
        a net that reads it) reached outside the net's training range, in widths of the range; 0 inside. A wheel is
        in the domain while every input stays within its `domain_margin_*`. Built on demand (the recorder of
        trfcd.training.threshold reads it), not in the cycle."""
        e = np.array(self._excursion).max(axis=0).reshape(3, 4)
        if self.model is not None and self.model.uses_partner:
            e = np.maximum(e, e[:, PARTNER])
        return e

    def windows(self) -> np.ndarray:
        """The current windows (channel, wheel, taps) as a view, oldest first: Fy/Fz, alpha, Fy, Fz."""
        return self._ring[:, :, self._pos : self._pos + self.taps]

    # -- the cycle ---------------------------------------------------------------------------------------------
    def step(self, sample: Sample) -> Estimate:
        """One 10 ms cycle. Never raises on bad values (see the module doc)."""
        if self._checker_due is not None:
            self.run_checker()
        self.cycles += 1
        self.pushed = False
        arb = self.arbiter
        t = float(sample.t)
        stale = int(sample.stale)
        if stale & _REQUIRED or (stale & _VELOCITY) == _VELOCITY:
            arb.stale()
            return self._estimate(t, sample.stale, *self._last_forces)
        dt = CYCLE_S if self._t_last is None else t - self._t_last
        if not (dt > 0.0 and math.isfinite(dt)):
            dt = CYCLE_S
        self.fusion.predict(dt)  # the bus time since the last stepped cycle, gaps and stale cycles included
        if dt > self.max_gap_s:
            log.info("gap of %.3f s in bus time: restarting the signal chain", dt)
            self._reset_chain()
            dt = CYCLE_S
        self._t_last = t if math.isfinite(t) else self._t_last
        if self.mounting is not None:
            sample = self.mounting.to_cg(sample)
        vel, dl = sample.velocity, sample.delta
        # straight running: the GNSS/INS velocity, or without it (held) the wheels' speed and no v
        omega = None if stale & _WHEEL_SPEED else sample.omega.tolist()
        failed = getattr(self.observer, "failed_inputs", 0)
        gnss = not (stale | failed) & _GNSS  # a rejected GNSS/INS is out
        # straight running needs the yaw rate and the lateral specific force: not while the IMU is rejected
        if (
            (gnss or omega is not None)
            and not failed & _IMU
            and self.alignment.step(
                float(vel[0]) if gnss else self.alignment.wheel_radius_m * sum(omega) / 4.0,  # type: ignore[arg-type]
                float(vel[1]) if gnss else None,
                float(sample.gyro[2]),
                float(dl[0]),
                float(dl[1]),
                float(sample.accel[1]),
                omega,
            )
        ):
            self._alignment_check()
        forces = self.observer.step(sample, dt)
        fx, fy, fz = forces.fx, forces.fy, forces.fz
        held = getattr(self.observer, "required_held", False)
        if held or self._required_held:
            # both front angles rejected (trfcd.estimation.steering), or the IMU (trfcd.estimation.imu): a required
            # input failed
            if held:
                if not self._required_held:
                    self._roll_back(t - ROLLBACK_S)
                self._required_held = True
                self._last_forces = (fx, fy, fz)
                arb.stale()
                return self._estimate(t, sample.stale, fx, fy, fz)
            # the angles are right again: the windows hold samples from before the failure and from its onset
            self._restart_windows()  # (and clears _required_held)
        # Eq. 1 from the planar EKF's u, v, r (GNSS fused with the accelerometer and gyro) rather than the raw
        # GNSS velocity: measured on the simulator, 10-30 % lower slip-angle RMS error (ramp, slalom, sine, case 1).
        u, v, r = forces.velocity.tolist()
        if not (forces.valid and math.isfinite(u + v + r)):
            u, v, r = float(sample.velocity[0]), float(sample.velocity[1]), float(sample.gyro[2])
        alpha = self.slip.step(u, v, r, getattr(self.observer, "delta_used", sample.delta))
        x = self._x12
        x[0:4] = fy
        x[4:8] = fz
        x[8:12] = alpha
        finite = math.isfinite(x.sum())
        if not (forces.valid and finite):
            if finite and self.fill == 0:
                arb.init()  # the observer's initialising cycle at the start of the chain: not a fault
            else:
                arb.fault()
            self._last_forces = (fx, fy, fz)
            return self._estimate(t, sample.stale, fx, fy, fz)
        self._last_forces = (fx, fy, fz)
        y = self.lowpass.step(x)
        self._filtered[:] = y
        fyf = y[0:4]
        fzf = y[4:8]
        af = y[8:12]
        fyfz = fyf / np.maximum(fzf, FZ_MIN_N)
        # ring: write at pos and pos + T, so ring[..., pos+1 : pos+1+T] is the window, oldest first
        T = self.taps
        p = self._pos
        ring = self._ring
        ring[_FYFZ, :, p] = fyfz
        ring[_ALPHA, :, p] = af
        ring[_FY, :, p] = fyf
        ring[_FZ, :, p] = fzf
        ring[:, :, p + T] = ring[:, :, p]
        self._pos = p = (p + 1) % T
        self.pushed = True
        self._pushes += 1
        self.fill = min(self.fill + 1, T)
        # per-wheel bookkeeping in python floats (cheaper than a dozen numpy calls on (4,) arrays)
        thr = self.alpha_threshold_rad
        if u < self.min_speed_m_s:
            # slow: eq. 1 divides by ~u, so velocity noise alone would look like slip; not excitation
            af = self._zeros4
        afl = af.tolist()
        exc_now = [abs(a) > thr for a in afl]
        ages = self._exc_age
        for i in range(4):
            ages[i] = 0 if exc_now[i] else ages[i] + 1
        if self.features_only:
            return self._estimate(t, sample.stale, fx, fy, fz, fyfz)
        if self.fill < T:
            arb.init()
            return self._estimate(t, sample.stale, fx, fy, fz, fyfz)
        win = ring[:, :, p : p + T]
        wfz, wa = win[_FYFZ], win[_ALPHA]
        excited = np.array([a < T for a in ages])
        m = self.model
        if m is not None:
            sign = canonical_sign(wa) if m.sign_canonical else None
            sg = sign.tolist() if sign is not None else (1.0, 1.0, 1.0, 1.0)
            (flo, fhi, fw), (alo, ahi, aw) = self._dom_fyfz_t, self._dom_alpha_t
            wa_net, fz_net, al = wa, fzf, afl
            if self._car_scales is not None:  # the signals of another car, as the trained car's would read
                sa, sz = self._car_scales
                wa_net, fz_net = wa * sa[:, None], fzf * sz
                al = (af * sa).tolist()
            zl = fz_net.tolist() if self._dom_fz_t is not None else None
            zlo, zhi, zw = self._dom_fz_t or (0.0, 0.0, 1.0)
            # this sample's excursion outside the training domain per input (Fy/Fz, alpha, Fz), in range widths
            mf, ma, mz = self._domain_margins
            now = [0.0] * 12
            oods = self._ood_age
            for i, (q, a, si) in enumerate(zip(fyfz.tolist(), al, sg)):
                q *= si
                a *= si
                ef = max(0.0, (flo - q) / fw, (q - fhi) / fw)
                ea = max(0.0, (alo - a) / aw, (a - ahi) / aw)
                ez = 0.0
                if zl is not None:
                    ez = max(0.0, (zlo - zl[i]) / zw, (zl[i] - zhi) / zw)
                now[i], now[4 + i], now[8 + i] = ef, ea, ez
                oods[i] = 0 if (ef > mf or ea > ma or ez > mz) else oods[i] + 1
            self._excursion[p - 1 if p else T - 1] = tuple(now)  # the window slot this sample took (above)
            in_domain = np.array([o >= T for o in oods])
            if m.uses_partner:  # the net also reads the axle partner's windows: both must be in the domain
                in_domain &= in_domain[PARTNER]
            raw = m.predict(wfz, wa_net, sign, fz_net)
            # as the NLS: a window without a sample over alpha_thres is outside the net's training data (and
            # tells nothing about mu); the last estimate is held, mu0 before the first excitation
            self.mu_window = np.where(excited, raw, self.mu_window)
            self.mu_tdnn = self.fusion.step(raw, fyfz, excited)
        else:
            in_domain = np.zeros(4, dtype=bool)
            self.mu_tdnn = np.full(4, np.nan)
            self.mu_window = self.mu_tdnn
        nls = self.nls  # its fit of the last estimating cycle's windows (run_checker)
        # fresh only if those were the windows one sample before these (not before a chain restart)
        fresh = nls.fitted if self._checked_push == self._pushes - 1 else self._no_wheels
        fmax = np.abs(wfz).max(axis=1) if self._low_mu_check else None
        res = nls.residual_rms if self._low_mu_check else None
        arb.step(af, fzf, excited, self.mu_tdnn, in_domain, nls.mu, fresh, nls.mu_std, self._car_check(), fmax, res)
        if hasattr(self.observer, "mu_road"):  # for the stand-in steering angles (trfcd.estimation.steering)
            self.observer.mu_road = 0.5 * float(arb.mu[0] + arb.mu[1])
        # the NLS warm start needs to know whether the windows moved on by one sample since its last call
        shifted = self._pushes == self._nls_pushes + 1
        self._nls_pushes = self._pushes
        self._checker_due = (p, af.copy(), excited, shifted, self._pushes)
        if self._pushes % SNAPSHOT_CYCLES == 0:
            self._snapshot(t)
        return self._estimate(t, sample.stale, fx, fy, fz, fyfz)

    def sensor_report(self) -> dict[str, object]:
        """The sensors' checks as a JSON-ready dict (the daemon's MQTT health `sensor_checks`): straight running's
        (StraightRunning.report) and, once a wheel-speed reading was rejected as no wheel's, the episodes per wheel
        (`wheel_speed_faults`, WHEELS order), and once the torques or the GNSS/INS velocity were rejected, their
        episodes (`torque_faults`, `gnss_velocity_faults`), and once front road-wheel angles were rejected, their
        episodes (`steering_faults`) and the cycles a jumping angle was held (`steering_jumps`), and once the IMU was
        rejected its episodes (`imu_faults`), and once a wheel's
        radius was read from its free rolling, how often per wheel (`free_rolling_radii_taken`)."""
        out = self.alignment.report()
        faults = getattr(self.observer, "wheel_speed_faults", None)
        if faults is not None and any(faults):
            out["wheel_speed_faults"] = list(faults)
        planar = getattr(self.observer, "planar", None)
        if planar is not None and planar.torque_check.episodes:
            out["torque_faults"] = planar.torque_check.episodes
        if planar is not None and planar.gnss_check.episodes:
            out["gnss_velocity_faults"] = planar.gnss_check.episodes
        steering = getattr(self.observer, "steering_faults", 0)
        if steering:
            out["steering_faults"] = steering
        check = getattr(self.observer, "steering", None)
        if check is not None and check.jumps:
            out["steering_jumps"] = check.jumps
        imu = getattr(self.observer, "imu_faults", 0)
        if imu:
            out["imu_faults"] = imu
        rolling = getattr(self.observer, "rolling", None)
        if rolling is not None and any(rolling.taken):
            out["free_rolling_radii_taken"] = list(rolling.taken)
        return out

    def _alignment_check(self) -> None:
        """After each block of straight running: log once each check that looks off, and hand the rolling radii
        read so far to the observer (its speed while the GNSS/INS is out)."""
        al, done = self.alignment, self._alignment_logged
        radii = al.rolling_radius_scales()
        planar = getattr(self.observer, "planar", None)
        if radii is not None and planar is not None:
            planar.set_rolling_radius_scales(radii[0])
            if "radius" not in done:
                done.add("radius")
                rw = self.vehicle.wheel.radius_m
                log.log(
                    logging.WARNING if al.radius_suspect else logging.INFO,
                    "over %.0f s of straight running the wheels roll on radii of %s m (the vehicle file's "
                    "[wheel] radius_m: %.4f m)%s; they give the speed while the GNSS/INS velocity is out "
                    "(trfcd/estimation/alignment.py)",
                    al.straight_s,
                    " / ".join(f"{rw * k:.4f}" for k in radii[0]),
                    rw,
                    ": over 1 % off, worth correcting there" if al.radius_suspect else "",
                )
        if "yaw" not in done and al.yaw_suspect:
            done.add("yaw")
            yaw, se = al.estimate_deg()  # type: ignore[misc]
            now = self.vehicle.mounting.imu_rotation_deg
            log.warning(
                "over %.0f s of straight running the GNSS/INS velocity points %.2f deg (+- %.2f) off the body's x "
                "axis: if the IMU/INS unit is turned on the body, set [mounting] imu_rotation_deg = [%g, %g, %.2f] "
                "in the vehicle file (a turned unit reads lateral velocity that is not there; "
                "trfcd/estimation/alignment.py)",
                al.straight_s,
                yaw,
                se,
                now[0],
                now[1],
                now[2] + yaw,
            )
        if "steer" not in done and al.steer_suspect:
            done.add("steer")
            (fl, fr), (se_fl, se_fr) = al.steer_zero_deg()  # type: ignore[misc]
            log.warning(
                "over %.0f s of straight running the front road-wheel angles read %+.2f / %+.2f deg (fl / fr; +- "
                "%.2f / %.2f) beyond their kinematic angle: if those are the sensors' zero offsets, correct them "
                "(e.g. [inputs.mapping] delta_fl / delta_fr offset %+.5f / %+.5f rad); every 0.5 deg of it reads as "
                "front slip and costs about 0.015 in mu (trfcd/estimation/alignment.py)",
                al.straight_s,
                fl,
                fr,
                se_fl,
                se_fr,
                -math.radians(fl),
                -math.radians(fr),
            )

    def run_checker(self) -> None:
        """The NLS fits (and those of `extra_nls`) of the last estimating cycle's windows, for the next cycle's
        arbiter; nothing if they are done. step() defers them past its Estimate, so that a live caller can run
        them after the cycle's frames are sent, and runs them itself at the start of the next cycle otherwise."""
        due = self._checker_due
        if due is None:
            return
        self._checker_due = None
        p, af, excited, shifted, push = due
        win = self._ring[:, :, p : p + self.taps]
        wa, wy, wz = win[_ALPHA], win[_FY], win[_FZ]
        self.nls.step(wa, wy, wz, af, excited, shifted=shifted)
        for e in self.extra_nls.values():
            e.step(wa, wy, wz, af, excited, shifted=shifted)
        self._checked_push = push

    def _trained_for(self, vehicle: VehicleParams) -> bool:
        """Whether the net was trained for this car's data sheet (the card's data.vehicle digest; cards without
        one: not checked). A net for another car is logged here, once per process and car; its confidence is
        scaled as for a car outside its mass range (arbiter.py)."""
        m = self.model
        want = trained_car_record(m).get("digest")
        if not want:
            return True
        have = vehicle_digest(vehicle)
        if have == want:
            return True
        if (m.path, have) in _WARNED_CARS:  # once per process: evaluation builds an estimator per scenario
            return False
        _WARNED_CARS.add((m.path, have))
        sc = self._car_scales
        if sc is not None:
            (a_f, _, a_r, _), (z_f, _, z_r, _) = sc[0].tolist(), sc[1].tolist()
            scaled = (
                f"its slip angles are scaled by {a_f:.3f} / {a_r:.3f} and its loads by {z_f:.3f} / {z_r:.3f}"
                " (front / rear)"
            )
        elif trained_car_axles(m) is not None:
            scaled = "its inputs need no scaling (the same C_alpha and static loads)"
        else:
            scaled = "its inputs are not scaled (its card does not record the C_alpha and static loads of its car)"
        stale = stale_c_alpha(m, vehicle)
        if stale is not None:
            log.warning(
                "the configured car's C_alpha is the one %s was trained for, but its static wheel loads differ by up "
                "to %.0f %%: set [estimator] cornering_stiffness_front_n_rad / _rear_n_rad to this car's tire (the "
                "net's slip angles are scaled by C_alpha / load, and a C_alpha left from another car can make the "
                'estimates worse than not scaling them; docs/evaluation.md, "Another car")',
                m.path,
                100 * stale,
            )
        log.warning(
            "%s was trained for another car (data sheet %s) than the one configured (%s): %s, and its confidence "
            "by %.2f; train a TDNN for this car with `trfcd train --vehicle FILE`",
            m.path,
            want,
            have,
            scaled,
            self.arbiter_params.fallback_factor,
        )
        return False

    def _car_check(self) -> bool:
        """Whether the net was trained for this car and the mass the observer weighs lies in its training range;
        the mass is logged when that changes."""
        dom = self._dom_mass_kg
        if dom is None or not self._same_car:
            return self._same_car
        mass = getattr(self.observer, "mass_kg", None)  # (a stand-in observer may not weigh the car)
        if mass is None:
            return True
        ok = dom[0] <= mass <= dom[1]
        if ok != self._car_in_domain:
            self._car_in_domain = ok
            if ok:
                log.info("weighed mass %.0f kg is back inside the TDNN's training range", mass)
            else:
                log.warning(
                    "weighed mass %.0f kg is outside the TDNN's training range %.0f-%.0f kg: its confidence is scaled"
                    " by %.2f (not so loaded? the vehicle file's wheel rates or design position may be off: [estimator]"
                    ' wheel_loads = "quasi_static" does without the suspension)',
                    mass,
                    dom[0],
                    dom[1],
                    self.arbiter_params.fallback_factor,
                )
        return ok

    def _estimate(
        self, t: float, stale: int, fx: np.ndarray, fy: np.ndarray, fz: np.ndarray, fy_fz: np.ndarray | None = None
    ) -> Estimate:
        """The cycle's Estimate (copies of the state). fy_fz: this cycle's Fy/Fz if step computed it (same formula)."""
        arb = self.arbiter
        y = self._filtered
        if fy_fz is None:
            fy_fz = y[0:4] / np.maximum(y[4:8], FZ_MIN_N)
        # the float outputs copied in one call (rows of one new (11, 4) block) rather than eleven small copies
        nls = self.nls
        fus = self.fusion
        block = np.concatenate(
            (
                arb.mu,
                arb.confidence,
                self.mu_tdnn,
                nls.mu,
                nls.residual_rms,
                fx,
                fy,
                fz,
                y[8:12],
                self.mu_window,
                fus.variance,
            ),
            dtype=float,
        ).reshape(11, 4)
        np.sqrt(block[10], out=block[10])  # the fusion's variance -> standard deviation
        return Estimate(
            t=t,
            mu=block[0],
            status=arb.status.copy(),
            confidence=block[1],
            mu_tdnn=block[2],
            mu_nls=block[3],
            nls_residual=block[4],
            fx=block[5],
            fy=block[6],
            fz=block[7],
            alpha=block[8],
            fy_fz=fy_fz,
            stale=int(stale) | getattr(self.observer, "failed_inputs", 0),  # and inputs the observer rejects
            mu_window=block[9],
            mu_tdnn_std=block[10],
        )

    # -- batch helpers -----------------------------------------------------------------------------------------
    def run(self, samples: Iterable[Sample], progress: bool = False) -> dict[str, np.ndarray]:
        """Step through `samples` (from the current state) and stack every output.

        Returns (N,) `t` and (N, 4) arrays `mu`, `status`, `confidence`, `mu_tdnn`, `mu_nls`, `nls_residual`,
        `fx`, `fy`, `fz`, `alpha`, `fy_fz`, `mu_window`, `mu_tdnn_std`, plus `mu_nls_<model>` for each of
        `extra_nls`. `mu_nls` (and `nls_residual`, `mu_nls_<model>`) is each cycle's NLS fit of its own windows,
        the NLS method as the paper runs it; the Estimate's is the previous cycle's, which the arbiter used.
        """
        samples = list(samples)
        keys = (
            *("mu", "status", "confidence", "mu_tdnn", "mu_nls", "nls_residual", "fx", "fy", "fz", "alpha", "fy_fz"),
            *("mu_window", "mu_tdnn_std"),
        )
        n = len(samples)
        out: dict[str, np.ndarray] = {k: np.empty((n, 4)) for k in keys}
        out["status"] = np.empty((n, 4), dtype=np.int64)
        extra = {f"mu_nls_{m}": np.empty((n, 4)) for m in self.extra_nls}
        t = np.empty(n)
        it: Iterable[Any] = enumerate(samples)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=n, unit="cycle", desc="estimator")
        for i, s in it:
            e = self.step(s)
            self.run_checker()  # as the daemon does once the cycle's frames are out (the same results)
            t[i] = e.t
            for k in keys:
                out[k][i] = getattr(e, k)
            # the NLS method's own estimate at this cycle: its fit of this cycle's windows (the Estimate carries
            # the one the arbiter used, a cycle older)
            out["mu_nls"][i] = self.nls.mu
            out["nls_residual"][i] = self.nls.residual_rms
            for m, est in self.extra_nls.items():
                extra[f"mu_nls_{m}"][i] = est.mu
        out.update(extra)
        out["t"] = t
        return out

    def features(self, samples: Iterable[Sample], progress: bool = False) -> dict[str, np.ndarray]:
        """The TDNN inputs through the run-time chain (observer, slip, filter, ring), TDNN/NLS skipped.

        Returns (N,) `t`, `pushed` (the cycle entered the windows), `segment` (chain restarts: windows never
        span two segments), and (N, 4) filtered `fy_fz`, `alpha`, `fy`, `fz` (nan where not pushed) and raw EKF
        `fx_raw`, `fy_raw`, `fz_raw`. Continue with `feature_windows`.
        """
        samples = list(samples)
        n = len(samples)
        res = {k: np.full((n, 4), np.nan) for k in ("fy_fz", "alpha", "fy", "fz", "fx_raw", "fy_raw", "fz_raw")}
        pushed = np.zeros(n, dtype=bool)
        segment = np.zeros(n, dtype=np.int64)
        t = np.empty(n)
        it: Iterable[Any] = enumerate(samples)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, total=n, unit="cycle", desc="features")
        self.features_only = True
        try:
            for i, s in it:
                e = self.step(s)
                t[i] = e.t
                res["fx_raw"][i], res["fy_raw"][i], res["fz_raw"][i] = e.fx, e.fy, e.fz
                segment[i] = self.segment
                if self.pushed:
                    pushed[i] = True
                    y = self._filtered
                    res["fy_fz"][i] = e.fy_fz
                    res["alpha"][i] = y[8:12]
                    res["fy"][i] = y[0:4]
                    res["fz"][i] = y[4:8]
        finally:
            self.features_only = False
        res.update(t=t, pushed=pushed, segment=segment)
        return res


def feature_windows(
    features: dict[str, np.ndarray], taps: int = DEFAULT_TAPS, channels: Sequence[str] = ("fy_fz", "alpha")
) -> tuple[list[np.ndarray], np.ndarray]:
    """The TDNN input windows exactly as `Estimator.step` sees them, from `Estimator.features(...)`.

    Returns ([one (M, 4, taps) array per channel, oldest first], idx (M,)): window m ends at cycle idx[m] and
    holds the last `taps` pushed cycles of the same segment. A full window exists from the taps-th pushed cycle on.
    """
    pushed = np.flatnonzero(features["pushed"])
    seg = features["segment"][pushed]
    arrays = [features[c][pushed] for c in channels]  # (P, 4)
    n_pushed = pushed.size
    if n_pushed < taps:
        return [np.empty((0, 4, taps)) for _ in channels], np.empty(0, dtype=np.int64)
    ends = np.arange(taps - 1, n_pushed)
    ok = seg[ends] == seg[ends - taps + 1]
    ends = ends[ok]
    out = []
    for a in arrays:
        v = np.lib.stride_tricks.sliding_window_view(a, taps, axis=0)  # (P - taps + 1, 4, taps)
        out.append(np.ascontiguousarray(v[ends - taps + 1]))
    return out, pushed[ends]


def trained_car_record(model: TdnnModel | None) -> dict[str, Any]:
    """The model card's record of the car the net was trained for (data.vehicle: file, digest, C_alpha, static
    loads; `params.vehicle_record`), {} without one."""
    rec = (((model.card or {}).get("data") or {}).get("vehicle") or {}) if model is not None else {}
    return rec if isinstance(rec, dict) else {}


STALE_LOAD_CHANGE = 0.05  # relative change of a static wheel load beyond which an unchanged C_alpha is suspect


def trained_car_axles(model: TdnnModel | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The trained car's C_alpha (N/rad) and static wheel loads (N), front and rear, from the card's record; None
    for a card from before stop 16 (no record). A broken record is a ConfigError naming the card."""
    rec = trained_car_record(model)
    if "c_alpha_n_rad" not in rec and "static_load_n" not in rec:
        return None
    try:
        c_t = np.asarray(rec["c_alpha_n_rad"], dtype=float)
        z_t = np.asarray(rec["static_load_n"], dtype=float)
        ok = c_t.shape == z_t.shape == (2,) and bool(
            np.all(np.isfinite(c_t) & np.isfinite(z_t) & (c_t > 0) & (z_t > 0))
        )
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        where = card_path(model.path) if model is not None and model.path else "the TDNN's card"
        raise ConfigError(
            f"{where}: data.vehicle.c_alpha_n_rad and static_load_n must each be two positive numbers (front, rear)"
        )
    return c_t, z_t


def _car_axles(vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """The configured car's C_alpha (N/rad) and static wheel loads (N), front and rear."""
    est = vehicle.estimator
    c = np.array([est.cornering_stiffness_front_n_rad, est.cornering_stiffness_rear_n_rad])
    return c, np.array(static_wheel_loads_n(vehicle))


def stale_c_alpha(model: TdnnModel | None, vehicle: VehicleParams) -> float | None:
    """The largest relative change of a static wheel load against the trained car's, when the configured C_alpha is
    exactly the trained car's and a load moved by more than STALE_LOAD_CHANGE (a data sheet edited for another
    car's mass or geometry, its C_alpha left as it was); None otherwise."""
    trained = trained_car_axles(model)
    if trained is None:
        return None
    (c_t, z_t), (c, z) = trained, _car_axles(vehicle)
    if not np.array_equal(c, c_t):
        return None
    change = float(np.max(np.abs(z / z_t - 1.0)))
    return change if change > STALE_LOAD_CHANGE else None


def car_input_scales(model: TdnnModel | None, vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray] | None:
    """How a net trained for one car reads another's signals: (alpha scale, Fz scale), each (4,) in WHEELS order;
    None when there is nothing to scale (the same car, or a card without the record of `params.vehicle_record`).

    Below its limit a tire's Fy/Fz rises with alpha at the slope C_alpha / Fz, and the net reads mu from where the
    tire sits on that curve. On a car whose data sheet gives another slope, the slip angles the net sees are scaled
    by (C_alpha / Fz0)_car / (C_alpha / Fz0)_trained per axle (Fz0 the static wheel load), so that the car's linear
    region lands on the trained car's; the loads by Fz0_trained / Fz0_car, so that they keep their meaning relative
    to the static load. What this cannot map is the shape of the curve beyond the linear region: that stays the
    trained tire's (docs/evaluation.md, "Another car")."""
    if model is None or trained_car_record(model).get("digest") == vehicle_digest(vehicle):
        return None
    trained = trained_car_axles(model)
    if trained is None:
        return None
    (c_t, z_t), (c, z) = trained, _car_axles(vehicle)
    sa = (c / z) / (c_t / z_t)
    sz = z_t / z
    if np.allclose(sa, 1.0, rtol=1e-9, atol=0.0) and np.allclose(sz, 1.0, rtol=1e-9, atol=0.0):
        return None
    axle = np.array([0, 0, 1, 1])
    return sa[axle], sz[axle]


def _domain(dom: np.ndarray) -> tuple[float, float, float]:
    """An input's training range as (lo, hi, width); a range that is not finite and positive is not checked."""
    lo, hi = float(dom[0]), float(dom[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        return -math.inf, math.inf, 1.0
    return lo, hi, hi - lo


__all__ = ["Estimator", "Status", "feature_windows", "resolve_model"]
