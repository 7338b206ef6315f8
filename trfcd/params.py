"""Vehicle parameters (configs/vehicle.toml) as frozen dataclasses, SI units.

One file describes the car: the estimator reads it as its data sheet, and the simulator builds the same car from
it, optionally with a scenario's overrides (so the simulated car can differ from the data sheet).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trfcd.resources import CONFIG_DIR
from trfcd.tomlconfig import deep_update, load_dataclass, read_toml

DEFAULT_VEHICLE_FILE = CONFIG_DIR / "vehicle.toml"


def _positive(obj: Any, *names: str) -> list[tuple[str, str]]:
    return [(n, f"must be > 0, got {getattr(obj, n)!r}") for n in names if not getattr(obj, n) > 0]


@dataclass(frozen=True)
class Body:
    mass_kg: float
    izz_kg_m2: float
    ixx_kg_m2: float
    iyy_kg_m2: float
    a_m: float
    b_m: float
    track_m: float
    cg_height_m: float
    drag_area_m2: float = 0.65
    air_density_kg_m3: float = 1.2
    gravity_m_s2: float = 9.81

    def validate(self) -> list[tuple[str, str]]:
        return _positive(
            self,
            "mass_kg",
            "izz_kg_m2",
            "ixx_kg_m2",
            "iyy_kg_m2",
            "a_m",
            "b_m",
            "track_m",
            "cg_height_m",
            "gravity_m_s2",
        )

    @property
    def wheelbase_m(self) -> float:
        return self.a_m + self.b_m

    @property
    def half_track_m(self) -> float:
        """c in the paper's eq. 1."""
        return 0.5 * self.track_m


@dataclass(frozen=True)
class Wheel:
    radius_m: float
    inertia_kg_m2: float
    unsprung_mass_front_kg: float = 35.0
    unsprung_mass_rear_kg: float = 40.0
    rolling_resistance: float = 0.012

    def validate(self) -> list[tuple[str, str]]:
        return _positive(self, "radius_m", "inertia_kg_m2", "unsprung_mass_front_kg", "unsprung_mass_rear_kg")


@dataclass(frozen=True)
class Suspension:
    spring_front_n_m: float
    spring_rear_n_m: float
    damper_front_n_s_m: float
    damper_rear_n_s_m: float
    antiroll_front_n_m: float = 0.0
    antiroll_rear_n_m: float = 0.0

    def validate(self) -> list[tuple[str, str]]:
        return _positive(self, "spring_front_n_m", "spring_rear_n_m", "damper_front_n_s_m", "damper_rear_n_s_m")


TIRE_LATERAL_MODELS = ("magic_formula", "brush", "dugoff")


@dataclass(frozen=True)
class TireLateral:
    C: float
    E: float
    stiffness_c1: float
    stiffness_c2: float
    # the cornering stiffness on a road of friction mu: K(Fz) (mu / 1.0)^p. 0 (the data sheet's): K does not change
    # with mu, the friction scales the Magic Formula's peak D alone; 1: K = B C mu Fz, the paper's eq. 2 with
    # D = mu Fz and B fixed, a tire as much softer on a slippery road as its grip is lower (simulator only)
    stiffness_mu_exponent: float = 0.0
    # the lateral force curve (simulator only): "magic_formula" (the data sheet's, with C and E above), "brush"
    # (the Fiala brush model) or "dugoff" (eq. 3), both with the same K(Fz) and mu Fz and C, E unused: a tire of
    # another shape
    model: str = "magic_formula"

    def validate(self) -> list[tuple[str, str]]:
        if self.model not in TIRE_LATERAL_MODELS:
            return [("model", f"must be one of {', '.join(map(repr, TIRE_LATERAL_MODELS))}, got {self.model!r}")]
        return _positive(self, "C", "stiffness_c1", "stiffness_c2")  # the Magic Formula divides by each


@dataclass(frozen=True)
class TireLongitudinal:
    C: float
    E: float
    stiffness_per_load: float

    def validate(self) -> list[tuple[str, str]]:
        return _positive(self, "C", "stiffness_per_load")


@dataclass(frozen=True)
class TireCombined:
    lateral_B: float = 8.0
    lateral_C: float = 1.0
    longitudinal_B: float = 10.0
    longitudinal_C: float = 1.0


@dataclass(frozen=True)
class Tire:
    vertical_stiffness_n_m: float
    vertical_damping_n_s_m: float
    nominal_load_n: float
    relaxation_length_lat_m: float
    relaxation_length_lon_m: float
    lateral: TireLateral
    longitudinal: TireLongitudinal
    combined: TireCombined = TireCombined()

    def validate(self) -> list[tuple[str, str]]:
        return _positive(
            self, "vertical_stiffness_n_m", "nominal_load_n", "relaxation_length_lat_m", "relaxation_length_lon_m"
        )


@dataclass(frozen=True)
class Steering:
    ratio: float = 16.0
    ackermann: float = 1.0

    def validate(self) -> list[tuple[str, str]]:
        return _positive(self, "ratio")


@dataclass(frozen=True)
class Drivetrain:
    driven: str = "rear"
    max_wheel_torque_n_m: float = 1200.0
    cruise_kp_n_m_per_m_s: float = 1500.0
    cruise_ki_n_m_per_m: float = 400.0
    cruise_kd_n_m_s2_per_m: float = 0.0
    brake_front_share: float = 0.6  # share of a braking demand on the front friction brakes (simulator)
    max_brake_torque_n_m: float = 1500.0  # per wheel (simulator)
    slip_control_kappa: float = 0.10  # ABS/TCS: wheel torque fades out from this |kappa| ... (simulator)
    slip_control_kappa_max: float = 0.20  # ... to zero at this |kappa|

    def validate(self) -> list[tuple[str, str]]:
        if self.driven not in ("rear", "front", "all"):
            return [("driven", f"must be 'rear', 'front' or 'all', got {self.driven!r}")]
        if not 0.0 <= self.brake_front_share <= 1.0:
            return [("brake_front_share", f"must be in [0, 1], got {self.brake_front_share!r}")]
        if not 0.0 < self.slip_control_kappa < self.slip_control_kappa_max:
            return [("slip_control_kappa", "must satisfy 0 < slip_control_kappa < slip_control_kappa_max")]
        return []


@dataclass(frozen=True)
class EstimatorTire:
    """Tire data the estimator's simplified models (Dugoff, Brush) use."""

    cornering_stiffness_front_n_rad: float
    cornering_stiffness_rear_n_rad: float
    longitudinal_stiffness_n: float
    ekf_mu: float = 0.8

    def validate(self) -> list[tuple[str, str]]:
        return _positive(
            self,
            "cornering_stiffness_front_n_rad",
            "cornering_stiffness_rear_n_rad",
            "longitudinal_stiffness_n",
            "ekf_mu",
        )


MOUNTING_MAX_M = 5.0  # no point of a road car's body is farther than this from its CG


@dataclass(frozen=True)
class Mounting:
    """Where the motion sensors sit, from the CG in body axes (SAE: x forward, y right, z down), m, and how the
    IMU/INS unit is turned on the body.

    imu_position_m: the IMU's accelerometer (its specific force depends on where it is: ax, ay, az). The gyro reads
    the same rates anywhere on the body. velocity_position_m: the point whose velocity the GNSS/INS reports (u, v,
    w); an INS usually reports it at its own IMU unless it is configured with a lever arm to another point.
    imu_rotation_deg: the unit's axes against the body's as roll, pitch, yaw (deg; yaw-pitch-roll order, the
    aerospace convention): its accelerations, rates and velocity are read in its own axes. The estimator turns and
    moves them to the body's axes at the CG (trfcd.estimation.mounting); the simulator puts its sensors there.
    """

    imu_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def validate(self) -> list[tuple[str, str]]:
        out = []
        for name in ("imu_position_m", "velocity_position_m"):
            v = getattr(self, name)
            if not all(np.isfinite(c) and abs(c) <= MOUNTING_MAX_M for c in v):
                out.append((name, f"each component must be finite and within +-{MOUNTING_MAX_M:g} m, got {list(v)}"))
        if not all(np.isfinite(c) and abs(c) <= 180.0 for c in self.imu_rotation_deg):
            out.append(
                (
                    "imu_rotation_deg",
                    f"each angle must be finite and within +-180 deg, got {list(self.imu_rotation_deg)}",
                )
            )
        return out

    @property
    def neutral(self) -> bool:
        """The sensors at the CG and the unit aligned with the body: nothing to turn or move."""
        return not any(self.imu_position_m) and not any(self.velocity_position_m) and not any(self.imu_rotation_deg)

    def rotation(self) -> np.ndarray:
        """R (3, 3): body-axis vector = R @ the unit's vector (scipy's intrinsic "ZYX" Euler angles: yaw, pitch,
        roll)."""
        from scipy.spatial.transform import Rotation

        roll, pitch, yaw = self.imu_rotation_deg
        return Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()


@dataclass(frozen=True)
class VehicleParams:
    body: Body
    wheel: Wheel
    suspension: Suspension
    tire: Tire
    steering: Steering
    drivetrain: Drivetrain
    estimator: EstimatorTire
    mounting: Mounting = Mounting()


def vehicle_from_dict(data: dict[str, Any], *, file: str | Path = "<vehicle>") -> VehicleParams:
    return load_dataclass(VehicleParams, data, file=file)


def static_wheel_loads_n(vehicle: VehicleParams) -> tuple[float, float]:
    """The static load of a front and of a rear wheel (N): m g b / 2L and m g a / 2L."""
    body = vehicle.body
    weight = body.mass_kg * body.gravity_m_s2
    return weight * body.b_m / (2 * body.wheelbase_m), weight * body.a_m / (2 * body.wheelbase_m)


def tire_stiffness_at_load_n_rad(vehicle: VehicleParams, fz_n: Any) -> Any:
    """The Magic Formula tire's cornering stiffness K(Fz) = c1 Fz0 sin(2 atan(Fz / (c2 Fz0))) (N/rad) at the
    load(s) fz_n (N): a float for a float, an array for an array."""
    lat, fz0 = vehicle.tire.lateral, vehicle.tire.nominal_load_n
    return lat.stiffness_c1 * fz0 * np.sin(2.0 * np.arctan(np.asarray(fz_n) / (lat.stiffness_c2 * fz0)))


def tire_cornering_stiffness_n_rad(vehicle: VehicleParams) -> tuple[float, float]:
    """The tire's K(Fz) (tire_stiffness_at_load_n_rad) at the static load of a front and of a rear wheel (m g b / 2L,
    m g a / 2L): what the estimator's C_alpha should be for this tire ([estimator] cornering_stiffness_*), so that
    the observer's Dugoff prior and the NLS share the tire."""
    front, rear = (float(tire_stiffness_at_load_n_rad(vehicle, fz)) for fz in static_wheel_loads_n(vehicle))
    return front, rear


def stiffness_mismatch(vehicle: VehicleParams, tolerance: float = 0.10) -> list[str]:
    """What is wrong with a data sheet whose estimator C_alpha is more than `tolerance` (relative) away from its
    own tire's K(Fz) at the static loads (tire_cornering_stiffness_n_rad); [] when they agree."""
    out = []
    for axle, k in zip(("front", "rear"), tire_cornering_stiffness_n_rad(vehicle)):
        c = getattr(vehicle.estimator, f"cornering_stiffness_{axle}_n_rad")
        if abs(c / k - 1.0) > tolerance:
            out.append(
                f"estimator.cornering_stiffness_{axle}_n_rad = {c:.0f}, but the tire's K(Fz) at the static "
                f"{axle} load is {k:.0f} N/rad ({100 * (c / k - 1):+.0f} %)"
            )
    return out


# parameters added after cards were written, left out of the digest at their default so that an older card's
# digest still names the same car: (section path, key, default)
_DIGEST_LATER = (
    (("tire", "lateral"), "stiffness_mu_exponent", 0.0),
    (("tire", "lateral"), "model", "magic_formula"),
)


def vehicle_digest(vehicle: VehicleParams) -> str:
    """A short hash of every parameter of a car's data sheet: a TDNN's card names the car it was trained for.

    How its sensors are mounted ([mounting]) is left out: the estimator turns and moves their signals to the body's
    axes at the CG, so a net trained for the car serves it however its unit is mounted (and older cards, written
    before the section, keep their digest).
    """
    d = dataclasses.asdict(vehicle)
    del d["mounting"]
    for path, key, default in _DIGEST_LATER:
        sec = d
        for name in path:
            sec = sec[name]
        if sec.get(key) == default:
            del sec[key]
    text = json.dumps(d, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def vehicle_record(path: str | Path | None, vehicle: VehicleParams) -> dict[str, Any]:
    """Which car: the data sheet's file (configs/vehicle.toml when None or "") and its parameter digest, as the
    model card (data.vehicle) and `trfcd evaluate --json` (estimator.vehicle) record it, with the two figures a
    TDNN's inputs are scaled by on another car (trfcd.estimation.pipeline.car_input_scales): the estimator's
    C_alpha and the static wheel load, front and rear."""
    est = vehicle.estimator
    return {
        "file": str(path) if path else "configs/vehicle.toml",
        "digest": vehicle_digest(vehicle),
        "c_alpha_n_rad": [est.cornering_stiffness_front_n_rad, est.cornering_stiffness_rear_n_rad],
        "static_load_n": list(static_wheel_loads_n(vehicle)),
    }


def load_vehicle(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> VehicleParams:
    """Load vehicle parameters from TOML (default configs/vehicle.toml), with optional nested overrides."""
    path = Path(path) if path is not None else DEFAULT_VEHICLE_FILE
    data = read_toml(path)
    if overrides:
        data = deep_update(data, overrides)
    return vehicle_from_dict(data, file=path)
