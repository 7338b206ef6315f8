"""Simulator scenarios: TOML files in configs/scenarios/, or dicts built in code.

A scenario says what the driver and the road do: duration, cruise set speed, a steering profile (at the steering
wheel with Ackermann, as a mean road-wheel angle with Ackermann, or per road wheel), a piecewise-constant friction
profile per wheel, the noise seed and scale, and overrides of any vehicle.toml parameter (same nested keys) so the
simulated car can differ from the estimator's data sheet. See README "Scenario files" for the format.

Every unknown or bad key raises ConfigError naming the file and the dotted key.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trfcd import resources
from trfcd.errors import ConfigError
from trfcd.estimation.types import WHEELS
from trfcd.params import DEFAULT_VEHICLE_FILE, VehicleParams, load_vehicle, vehicle_from_dict
from trfcd.tomlconfig import deep_update, load_dataclass, read_toml

SCENARIO_DIR = resources.SCENARIO_DIR
DEFAULT_T0_S = 1700000000.0

PROFILE_TYPES = ("constant", "ramp", "sine", "table")
STEERING_INPUTS = ("steering_wheel", "road_wheel", "per_wheel")


@dataclass(frozen=True)
class Profile:
    """A scalar signal of time (s): constant, ramp, sine or piecewise-linear table. Values in the steering unit.

    constant: value. ramp: from `start_value` at start_s to `end_value` at end_s, held outside.
    sine: offset + amplitude * sin(2 pi f (t - start_s) + phase) for t >= start_s (offset before), optionally for
    `cycles` whole periods only. table: piecewise-linear through points [[t_s, value], ...], held at both ends.
    """

    type: str = "constant"
    value: float = 0.0
    start_value: float = 0.0
    end_value: float = 0.0
    start_s: float = 0.0
    end_s: float = 0.0
    amplitude: float = 0.0
    frequency_hz: float = 0.0
    phase_deg: float = 0.0
    offset: float = 0.0
    cycles: float = 0.0
    points: tuple[tuple[float, float], ...] = ()

    def validate(self) -> list[tuple[str, str]]:
        if self.type not in PROFILE_TYPES:
            return [("type", f"must be one of {', '.join(PROFILE_TYPES)}, got {self.type!r}")]
        if self.type == "ramp" and not self.end_s > self.start_s:
            return [("end_s", f"must be > start_s ({self.start_s}), got {self.end_s}")]
        if self.type == "sine" and not self.frequency_hz > 0:
            return [("frequency_hz", f"must be > 0, got {self.frequency_hz}")]
        if self.type == "table":
            if len(self.points) < 1:
                return [("points", "needs at least one [t_s, value] pair")]
            ts = [p[0] for p in self.points]
            if any(b <= a for a, b in itertools.pairwise(ts)):
                return [("points", "times must be strictly increasing")]
        return []

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        """The profile at times t_s (s, scenario time), vectorised."""
        t = np.asarray(t_s, dtype=float)
        if self.type == "constant":
            return np.full_like(t, self.value)
        if self.type == "ramp":
            frac = np.clip((t - self.start_s) / (self.end_s - self.start_s), 0.0, 1.0)
            return self.start_value + frac * (self.end_value - self.start_value)
        if self.type == "sine":
            tau = t - self.start_s
            active = tau >= 0.0
            if self.cycles > 0:
                active &= tau <= self.cycles / self.frequency_hz
            wave = self.amplitude * np.sin(2 * math.pi * self.frequency_hz * tau + math.radians(self.phase_deg))
            base = self.offset + np.where(active, wave, 0.0)
            if self.cycles > 0 and self.phase_deg != 0.0:
                # Hold the end value after the last cycle rather than jumping back to the offset.
                end = self.offset + self.amplitude * math.sin(2 * math.pi * self.cycles + math.radians(self.phase_deg))
                base = np.where(tau > self.cycles / self.frequency_hz, end, base)
            return base
        pts = np.asarray(self.points, dtype=float)
        return np.interp(t, pts[:, 0], pts[:, 1])


@dataclass(frozen=True)
class Steering:
    """How the front (and optionally rear) road wheels are steered.

    input: "steering_wheel" (profile = steering-wheel angle; road wheels by the ratio and Ackermann),
    "road_wheel" (profile = mean front road-wheel angle; Ackermann split) or "per_wheel" (a profile per road wheel:
    fl, fr, rl, rr; missing rear wheels are 0). unit: "deg" or "rad". Negative = left turn (paper convention).
    """

    input: str = "road_wheel"
    unit: str = "deg"
    profile: Profile = Profile()
    fl: Profile | None = None
    fr: Profile | None = None
    rl: Profile | None = None
    rr: Profile | None = None

    def validate(self) -> list[tuple[str, str]]:
        if self.input not in STEERING_INPUTS:
            return [("input", f"must be one of {', '.join(STEERING_INPUTS)}, got {self.input!r}")]
        if self.unit not in ("deg", "rad"):
            return [("unit", f"must be 'deg' or 'rad', got {self.unit!r}")]
        if self.input == "per_wheel" and (self.fl is None or self.fr is None):
            return [("fl", "per_wheel steering needs profiles [steering.fl] and [steering.fr]")]
        return []


@dataclass(frozen=True)
class SensorParams:
    """Sensor noise model (Xsens MTi 100-series class IMU, GNSS/INS velocity, encoders). 1-sigma values, SI.

    White noise is given as a density (per sqrt(Hz)) and sampled at 100 Hz; biases are first-order Gauss-Markov
    processes (stationary sigma, correlation time), i.e. a slowly wandering bias. `noise_scale` of the scenario
    multiplies every sigma and the encoder's angular quantum.
    """

    accel_noise_density_m_s2_rthz: float = 60e-6 * 9.80665  # MTi-100: 60 ug/sqrt(Hz)
    accel_bias_sigma_m_s2: float = 0.003  # in-run 15 ug + temperature/mounting drift, conservative
    accel_bias_tau_s: float = 120.0
    gyro_noise_density_rad_s_rthz: float = math.radians(0.01)  # MTi-100: 0.01 deg/s/sqrt(Hz)
    gyro_bias_sigma_rad_s: float = math.radians(20.0 / 3600.0)  # in-run bias stability 10 deg/h, x2 margin
    gyro_bias_tau_s: float = 120.0
    # GNSS/INS velocity resolved in body axes: the navigation velocity error (MTi-G class 0.05 m/s per axis,
    # Gauss-Markov) plus the speed projected through the heading/pitch error (0.2 deg class): at 30 m/s the
    # lateral error is sqrt(0.05^2 + (30 * 0.0035)^2) = 0.12 m/s, DESIGN's "0.1 m/s (1 sigma at 30 m/s)".
    gnss_velocity_sigma_m_s: float = 0.05  # per horizontal axis
    gnss_velocity_vertical_sigma_m_s: float = 0.08
    gnss_velocity_tau_s: float = 1.0  # GNSS/INS velocity error correlation time
    gnss_velocity_white_m_s: float = 0.01  # uncorrelated part per 10 ms sample
    attitude_error_sigma_rad: float = math.radians(0.2)  # heading / pitch error of the INS (Gauss-Markov)
    attitude_error_tau_s: float = 20.0
    encoder_counts_per_rev: float = 2048.0  # wheel encoder / motor resolver counts per wheel revolution
    steering_sigma_rad: float = 1e-4  # road-wheel angle sensor noise (0.1 deg steering-wheel sensor / ratio)
    # each road-wheel angle sensor's zero offset (fl, fr, rl, rr), rad: a calibration error, not noise (noise_scale
    # leaves it); the wheels still steer as commanded
    steering_offset_rad: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    suspension_sigma_m: float = 1e-4  # suspension potentiometer noise
    torque_sigma_n_m: float = 2.0  # motor torque estimate noise
    torque_rel_sigma: float = 0.01  # plus 1 % of the torque (motor model error, white)

    def validate(self) -> list[tuple[str, str]]:
        bad = ["accel_bias_tau_s", "gyro_bias_tau_s", "gnss_velocity_tau_s", "attitude_error_tau_s"]
        bad.append("encoder_counts_per_rev")
        out = [(n, f"must be > 0, got {getattr(self, n)!r}") for n in bad if not getattr(self, n) > 0]
        if not all(math.isfinite(x) and abs(x) <= 0.1 for x in self.steering_offset_rad):
            out.append(
                ("steering_offset_rad", f"each must be finite and within +-0.1 rad, got {self.steering_offset_rad}")
            )
        # every other field but the offsets is a standard deviation (or a density of one)
        sigmas = [f.name for f in dataclasses.fields(self) if f.name not in (*bad, "steering_offset_rad")]
        return out + [(n, f"must be >= 0, got {getattr(self, n)!r}") for n in sigmas if getattr(self, n) < 0]


MuSchedule = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Scenario:
    """One simulated run. Times are scenario seconds from 0 (the bus clock adds t0_s)."""

    name: str
    duration_s: float
    speed_m_s: float
    steering: Steering
    mu: tuple[MuSchedule, MuSchedule, MuSchedule, MuSchedule]  # per wheel: ((t_start_s, mu), ...)
    seed: int = 0
    noise_scale: float = 1.0
    vehicle_overrides: dict[str, Any] = field(default_factory=dict, hash=False)
    sensors: SensorParams = SensorParams()
    settle_s: float | None = None  # hidden pre-roll before t = 0 (None: automatic)
    speed_profile: Profile | None = None  # cruise set speed over time (m/s); None: constant speed_m_s
    t0_s: float = DEFAULT_T0_S
    description: str = ""
    source: str = "<dict>"

    def mu_at(self, t_s: np.ndarray) -> np.ndarray:
        """Friction per wheel at times t_s: (N, 4), piecewise constant (the entry whose start <= t)."""
        t = np.asarray(t_s, dtype=float)
        out = np.empty((t.size, 4))
        for w, sched in enumerate(self.mu):
            starts = np.array([s[0] for s in sched])
            vals = np.array([s[1] for s in sched])
            idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(vals) - 1)
            out[:, w] = vals[idx]
        return out

    def set_speed_at(self, t_s: np.ndarray) -> np.ndarray:
        """Cruise set speed (m/s) at scenario times t_s."""
        t = np.asarray(t_s, dtype=float)
        if self.speed_profile is None:
            return np.full(t.shape, self.speed_m_s)
        return self.speed_profile.evaluate(t)

    def vehicle(self, base: VehicleParams | None = None) -> VehicleParams:
        """The simulated car: `base` (default configs/vehicle.toml) with this scenario's [vehicle] overrides."""
        if base is None and not self.vehicle_overrides:
            return load_vehicle()
        data = dataclasses.asdict(base) if base is not None else read_toml(DEFAULT_VEHICLE_FILE)
        if self.vehicle_overrides:
            data = deep_update(data, self.vehicle_overrides)
        return vehicle_from_dict(data, file=f"{self.source} [vehicle]")


_TOP_KEYS = {
    "name",
    "description",
    "duration_s",
    "speed_m_s",
    "seed",
    "noise_scale",
    "settle_s",
    "t0_s",
    "steering",
    "mu",
    "vehicle",
    "sensors",
    "speed_profile",
}


MAX_SETTLE_S = 600.0  # a longer hidden pre-roll is a typo: its arrays would not fit in memory


def _num(d: dict[str, Any], key: str, file: str, where: str, default: float | None = None) -> float:
    if key not in d:
        if default is None:
            raise ConfigError(f"{file}: {where}{key}: missing required key")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{file}: {where}{key}: expected a number, got {v!r}")
    return float(v)


def _mu_schedule(value: Any, file: str, where: str) -> MuSchedule:
    if isinstance(value, bool):
        raise ConfigError(f"{file}: {where}: expected a number or a list of [t_s, mu] pairs, got {value!r}")
    if isinstance(value, int | float):
        pairs: list[tuple[float, float]] = [(0.0, float(value))]
    elif isinstance(value, list | tuple) and value:
        pairs = []
        for i, item in enumerate(value):
            if (
                not isinstance(item, list | tuple)
                or len(item) != 2
                or any(isinstance(x, bool) or not isinstance(x, int | float) for x in item)
            ):
                raise ConfigError(f"{file}: {where}[{i}]: expected a [t_s, mu] pair of numbers, got {item!r}")
            pairs.append((float(item[0]), float(item[1])))
    else:
        raise ConfigError(f"{file}: {where}: expected a number or a list of [t_s, mu] pairs, got {value!r}")
    for i, (t, mu) in enumerate(pairs):
        if not 0.0 < mu <= 2.0:
            raise ConfigError(f"{file}: {where}[{i}]: mu must be in (0, 2], got {mu}")
        if i and t <= pairs[i - 1][0]:
            raise ConfigError(f"{file}: {where}[{i}]: times must be strictly increasing")
    return tuple(pairs)


def _profile(d: Any, file: str, where: str) -> Profile:
    if not isinstance(d, dict):
        raise ConfigError(f"{file}: {where}: expected a table, got {d!r}")
    data = dict(d)
    # TOML-friendly aliases: `from`/`to` for ramps.
    if "from" in data:
        data["start_value"] = data.pop("from")
    if "to" in data:
        data["end_value"] = data.pop("to")
    return load_dataclass(Profile, data, file=file, prefix=where)


def scenario_from_dict(data: dict[str, Any], *, name: str = "scenario", source: str | Path = "<dict>") -> Scenario:
    """Build a Scenario from a TOML-shaped dict (the format of configs/scenarios/*.toml)."""
    file = str(source)
    for key in data:
        if key not in _TOP_KEYS:
            raise ConfigError(f"{file}: {key}: unknown key (known keys: {', '.join(sorted(_TOP_KEYS))})")
    name = data.get("name", name)
    if not isinstance(name, str):
        raise ConfigError(f"{file}: name: expected a string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"{file}: description: expected a string, got {description!r}")
    duration = _num(data, "duration_s", file, "")
    if not 0.0 < duration <= 36000.0:
        raise ConfigError(f"{file}: duration_s: must be in (0, 36000], got {duration}")
    speed = _num(data, "speed_m_s", file, "")
    if not 0.5 <= speed <= 70.0:
        raise ConfigError(f"{file}: speed_m_s: must be in [0.5, 70], got {speed}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{file}: seed: expected a non-negative integer, got {seed!r}")
    noise_scale = _num(data, "noise_scale", file, "", 1.0)
    if noise_scale < 0:
        raise ConfigError(f"{file}: noise_scale: must be >= 0, got {noise_scale}")
    settle = data.get("settle_s")
    if settle is not None:
        settle = _num(data, "settle_s", file, "")
        if not 0 <= settle <= MAX_SETTLE_S:
            raise ConfigError(f"{file}: settle_s: must be in [0, {MAX_SETTLE_S:g}] s, got {settle}")
    t0 = _num(data, "t0_s", file, "", DEFAULT_T0_S)
    if t0 < 0:  # a candump log's timestamps are seconds since the epoch, never negative
        raise ConfigError(f"{file}: t0_s: must be >= 0, got {t0}")

    speed_profile = None
    if "speed_profile" in data:
        speed_profile = _profile(data["speed_profile"], file, "speed_profile")
        v0 = float(speed_profile.evaluate(np.zeros(1))[0])
        if abs(v0 - speed) > 1e-9:
            raise ConfigError(f"{file}: speed_profile: starts at {v0} m/s, but speed_m_s is {speed}")
        probe = speed_profile.evaluate(np.linspace(0.0, duration, 2001))
        if probe.min() < 0.5 or probe.max() > 70.0:
            raise ConfigError(f"{file}: speed_profile: set speed must stay in [0.5, 70] m/s")

    # steering
    st = data.get("steering", {"input": "road_wheel", "type": "constant", "value": 0.0})
    if not isinstance(st, dict):
        raise ConfigError(f"{file}: steering: expected a table, got {st!r}")
    st = dict(st)
    kw: dict[str, Any] = {}
    for key in ("input", "unit"):
        if key in st:
            v = st.pop(key)
            if not isinstance(v, str):
                raise ConfigError(f"{file}: steering.{key}: expected a string, got {v!r}")
            kw[key] = v
    for w in WHEELS:
        if w in st:
            kw[w] = _profile(st.pop(w), file, f"steering.{w}")
    if kw.get("input", "road_wheel") == "per_wheel":
        if st:
            key = next(iter(st))
            raise ConfigError(f"{file}: steering.{key}: unknown key for per_wheel steering (use [steering.fl] etc.)")
    else:
        if any(w in kw for w in WHEELS):
            w = next(w for w in WHEELS if w in kw)
            raise ConfigError(f"{file}: steering.{w}: per-wheel profiles need steering.input = 'per_wheel'")
        kw["profile"] = _profile(st, file, "steering")
    steering = Steering(**kw)
    for key, message in steering.validate():
        raise ConfigError(f"{file}: steering.{key}: {message}")

    # mu
    mu_d = data.get("mu", 1.0)
    if isinstance(mu_d, dict):
        for key in mu_d:
            if key not in ("all", *WHEELS):
                raise ConfigError(f"{file}: mu.{key}: unknown key (known keys: all, fl, fr, rl, rr)")
        default = _mu_schedule(mu_d["all"], file, "mu.all") if "all" in mu_d else None
        scheds = []
        for w in WHEELS:
            if w in mu_d:
                scheds.append(_mu_schedule(mu_d[w], file, f"mu.{w}"))
            elif default is not None:
                scheds.append(default)
            else:
                raise ConfigError(f"{file}: mu.{w}: missing (give mu.all or every wheel)")
        mu = tuple(scheds)
    else:
        sched = _mu_schedule(mu_d, file, "mu")
        mu = (sched, sched, sched, sched)

    # vehicle overrides: check now, so a typo names the scenario file and the key.
    overrides = data.get("vehicle", {})
    if not isinstance(overrides, dict):
        raise ConfigError(f"{file}: vehicle: expected a table, got {overrides!r}")
    if overrides:
        base = read_toml(DEFAULT_VEHICLE_FILE)
        load_dataclass(VehicleParams, deep_update(base, overrides), file=file, prefix="vehicle")
    sensors_d = data.get("sensors", {})
    if not isinstance(sensors_d, dict):
        raise ConfigError(f"{file}: sensors: expected a table, got {sensors_d!r}")
    sensors = load_dataclass(SensorParams, sensors_d, file=file, prefix="sensors")

    return Scenario(
        name=name,
        duration_s=duration,
        speed_m_s=speed,
        steering=steering,
        mu=mu,  # type: ignore[arg-type]
        seed=seed,
        noise_scale=noise_scale,
        vehicle_overrides=overrides,
        sensors=sensors,
        settle_s=settle,
        speed_profile=speed_profile,
        t0_s=t0,
        description=description,
        source=file,
    )


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A bare name looks in configs/scenarios/NAME.toml; anything else is a path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.parent != Path(".") or p.exists():
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a scenario by name (configs/scenarios/NAME.toml) or path."""
    path = resolve_scenario_path(name_or_path)
    if not path.exists():
        known = ", ".join(list_scenarios())
        raise ConfigError(f"{path}: scenario not found (shipped scenarios: {known})")
    return scenario_from_dict(read_toml(path), name=path.stem, source=path)


def list_scenarios() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def road_wheel_angles_rad(scenario: Scenario, vehicle: VehicleParams, t_s: np.ndarray) -> np.ndarray:
    """Road-wheel steer angles (N, 4) in rad at scenario times t_s (paper convention: negative = left)."""
    t = np.asarray(t_s, dtype=float)
    k = math.pi / 180.0 if scenario.steering.unit == "deg" else 1.0
    st = scenario.steering
    out = np.zeros((t.size, 4))
    if st.input == "per_wheel":
        for w, prof in enumerate((st.fl, st.fr, st.rl, st.rr)):
            if prof is not None:
                out[:, w] = k * prof.evaluate(t)
        return out
    mean = k * st.profile.evaluate(t)
    if st.input == "steering_wheel":
        mean = mean / vehicle.steering.ratio
    fl, fr = ackermann_split(mean, vehicle)
    out[:, 0] = fl
    out[:, 1] = fr
    return out


def ackermann_split(mean_rad: np.ndarray, vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Left and right front road-wheel angles (rad) for a mean angle, by Ackermann geometry.

    The turn centre lies on the rear-axle line at radius R = L / tan|delta| from the vehicle centreline; the inner
    wheel steers atan(L / (R - c)), the outer atan(L / (R + c)). `steering.ackermann` blends from parallel (0) to
    full Ackermann (1). (Paper: delta_fl -18.36, delta_fr -15.82 deg for L = 3.4 m, track 1.8 m.)
    """
    mean = np.asarray(mean_rad, dtype=float)
    L = vehicle.body.wheelbase_m
    c = vehicle.body.half_track_m
    A = vehicle.steering.ackermann
    mag = np.abs(mean)
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = np.where(mag > 1e-9, L / np.tan(np.maximum(mag, 1e-9)), np.inf)
        inner = np.where(mag > 1e-9, np.arctan(L / np.maximum(radius - c, 1e-6)), 0.0)
        outer = np.where(mag > 1e-9, np.arctan(L / (radius + c)), 0.0)
    inner = mag + A * (inner - mag)
    outer = mag + A * (outer - mag)
    sgn = np.sign(mean)
    # Left turn (mean < 0): the left wheel is the inner one.
    left = np.where(mean < 0, -inner, sgn * outer)
    right = np.where(mean < 0, -outer, sgn * inner)
    return left, right
