"""Run scenarios through the compiled vehicle model and the sensor models: simulate() and simulate_batch()."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sim_bridge import dynamics as dyn
from sim_bridge.scenario import Scenario, road_wheel_angles_rad
from sim_bridge.sensors import apply_sensors
from trfcd.estimation.types import CYCLE_S
from trfcd.params import TIRE_LATERAL_MODELS, VehicleParams, load_vehicle

log = logging.getLogger(__name__)

STEP_S = 0.001  # RK4 step (s): 10 steps per 100 Hz output sample
SUBSTEPS = round(CYCLE_S / STEP_S)
SETTLE_STRAIGHT_S = 3.0  # hidden pre-roll when the scenario starts straight
SETTLE_TURN_S = 5.0  # ... when it starts in a turn (steering eased in over SETTLE_RAMP_S, then held)
SETTLE_KI_BOOST = 10.0  # cruise integral gain multiplier during the pre-roll
SETTLE_RAMP_S = 2.0
SPIN_BETA_RAD = 0.35  # body slip angle (20 deg) beyond which a car counts as spun out

TRUTH_WHEEL_KEYS = ("mu", "fx", "fy", "fz", "alpha")


@dataclass
class SimResult:
    """One simulated scenario at 100 Hz.

    t: (N,) bus-clock time (s) = t0 + k * 0.01. truth: (N, 4) arrays mu, fx, fy (wheel frame, paper's eq. 3 sign),
    fz, alpha (kinematic slip angle, paper's eq. 1), alpha_relaxed, kappa, omega, delta, hz, torque; and (N,) body
    states u v w p q r (body axes), ax ay az (specific force, body axes), phi theta psi x y, U V yaw_rate ax_yaw
    ay_yaw (yaw frame). signals: (N,) arrays named as the DBC input signals, after sensor noise and DBC
    quantisation: exactly what goes on the bus.
    """

    scenario: Scenario
    vehicle: VehicleParams
    t: np.ndarray
    truth: dict[str, np.ndarray]
    signals: dict[str, np.ndarray]
    meta: dict[str, float | None] = field(default_factory=dict)  # settle_s; spin_s (see spin_time), None = no spin

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def scenario_time_s(self) -> np.ndarray:
        """Scenario time (s from 0) of each sample."""
        return self.t - self.scenario.t0_s


def pack_params(v: VehicleParams) -> np.ndarray:
    """The vehicle as the flat float64 parameter vector the compiled model reads (layout dynamics.P_NAMES)."""
    bd, wh, su, ti, dr = v.body, v.wheel, v.suspension, v.tire, v.drivetrain
    g = bd.gravity_m_s2
    m = bd.mass_kg
    mu_f, mu_r = wh.unsprung_mass_front_kg, wh.unsprung_mass_rear_kg
    ms = m - 2 * mu_f - 2 * mu_r
    if ms <= 0:
        from trfcd.errors import ConfigError

        raise ConfigError("vehicle: wheel: unsprung masses exceed the total mass")
    a, b = bd.a_m, bd.b_m
    L = a + b
    fz0_f = m * g * b / (2 * L)
    fz0_r = m * g * a / (2 * L)
    # sprung CG offset so that the total CG is at (a, b): ms xs + 2 mu_f a - 2 mu_r b = 0
    xs = -(2 * mu_f * a - 2 * mu_r * b) / ms
    vals = {
        "m": m,
        "ms": ms,
        "izz": bd.izz_kg_m2,
        "ixx": bd.ixx_kg_m2,
        "iyy": bd.iyy_kg_m2,
        "a": a,
        "b": b,
        "c": bd.half_track_m,
        "h": bd.cg_height_m,
        "cda_rho": 0.5 * bd.air_density_kg_m3 * bd.drag_area_m2,
        "g": g,
        "rw": wh.radius_m,
        "iw": wh.inertia_kg_m2,
        "mu_f": mu_f,
        "mu_r": mu_r,
        "f_roll": wh.rolling_resistance,
        "ks_f": su.spring_front_n_m,
        "ks_r": su.spring_rear_n_m,
        "cs_f": su.damper_front_n_s_m,
        "cs_r": su.damper_rear_n_s_m,
        "karb_f": su.antiroll_front_n_m,
        "karb_r": su.antiroll_rear_n_m,
        "kt": ti.vertical_stiffness_n_m,
        "ct": ti.vertical_damping_n_s_m,
        "fz0n": ti.nominal_load_n,
        "sig_y": ti.relaxation_length_lat_m,
        "sig_x": ti.relaxation_length_lon_m,
        "cy": ti.lateral.C,
        "ey": ti.lateral.E,
        "c1": ti.lateral.stiffness_c1,
        "c2": ti.lateral.stiffness_c2,
        "ky_mu_exp": ti.lateral.stiffness_mu_exponent,
        "ty_model": float(TIRE_LATERAL_MODELS.index(ti.lateral.model)),  # 0 Magic Formula, 1 brush, 2 Dugoff
        "cx": ti.longitudinal.C,
        "ex": ti.longitudinal.E,
        "kx_per_load": ti.longitudinal.stiffness_per_load,
        "rby": ti.combined.lateral_B,
        "rcy": ti.combined.lateral_C,
        "rbx": ti.combined.longitudinal_B,
        "rcx": ti.combined.longitudinal_C,
        "drive_mode": {"rear": 0.0, "front": 1.0, "all": 2.0}[dr.driven],
        "t_max": dr.max_wheel_torque_n_m,
        "kp": dr.cruise_kp_n_m_per_m_s,
        "ki": dr.cruise_ki_n_m_per_m,
        "kd": dr.cruise_kd_n_m_s2_per_m,
        "xs": xs,
        "fs0_f": fz0_f - mu_f * g,
        "fs0_r": fz0_r - mu_r * g,
        "fz0_f": fz0_f,
        "fz0_r": fz0_r,
        "brake_front_share": dr.brake_front_share,
        "t_brake_max": dr.max_brake_torque_n_m,
        "kappa_sc1": dr.slip_control_kappa,
        "kappa_sc2": dr.slip_control_kappa_max,
    }
    P = np.array([vals[name] for name in dyn.P_NAMES], dtype=np.float64)
    return P


def cornering_stiffness(v: VehicleParams, fz_n: float) -> float:
    """Magic Formula cornering stiffness K_y(Fz) = c1 Fz0 sin(2 atan(Fz / (c2 Fz0))) (N/rad), independent of mu."""
    lat = v.tire.lateral
    fz0 = v.tire.nominal_load_n
    return lat.stiffness_c1 * fz0 * math.sin(2 * math.atan(fz_n / (lat.stiffness_c2 * fz0)))


def initial_state(P: np.ndarray, speed_m_s: float) -> np.ndarray:
    """Straight-line equilibrium at speed: static loads, cruise torque for drag and rolling resistance, wheel spins
    with the matching longitudinal slip, relaxation states at their steady values."""
    x = np.zeros(dyn.N_STATE)
    g = P[dyn.PI["g"]]
    rw = P[dyn.PI["rw"]]
    fz = np.array([P[dyn.PI["fz0_f"]]] * 2 + [P[dyn.PI["fz0_r"]]] * 2)
    f_roll = P[dyn.PI["f_roll"]]
    drag = P[dyn.PI["cda_rho"]] * speed_m_s**2
    mode = P[dyn.PI["drive_mode"]]
    driven = np.array([mode != 0.0] * 2 + [mode != 1.0] * 2, dtype=float)
    # Undriven wheels: Fx = -f_roll Fz (rolling resistance); driven wheels share the rest.
    fx = -f_roll * fz * (1.0 - driven)
    fx_driven_total = drag - fx.sum()
    fx = fx + driven * fx_driven_total / driven.sum()
    torque = rw * fx + f_roll * fz * rw  # per wheel, 0 on undriven wheels
    kx = P[dyn.PI["kx_per_load"]] * fz
    kappa = fx / kx
    x[dyn.SU] = speed_m_s
    x[dyn.SOMEGA : dyn.SOMEGA + 4] = speed_m_s * (1.0 + kappa) / rw
    x[dyn.SKAP : dyn.SKAP + 4] = kappa
    x[dyn.SINT] = torque.sum() / P[dyn.PI["ki"]] if P[dyn.PI["ki"]] > 0 else 0.0
    del g
    return x


def _settle_time(scenario: Scenario, delta0: np.ndarray) -> float:
    if scenario.settle_s is not None:
        return scenario.settle_s
    return SETTLE_TURN_S if np.any(np.abs(delta0) > 1e-6) else SETTLE_STRAIGHT_S


def _inputs(scenario: Scenario, vehicle: VehicleParams, settle_s: float, n_steps: int):
    """Road-wheel angles, friction and set speed on the half-step grid, including the settling pre-roll."""
    n_settle = round(settle_s / STEP_S)
    j = np.arange(2 * (n_settle + n_steps) + 1)
    t = (j * 0.5 - n_settle) * STEP_S  # scenario time of each half-step
    delta = road_wheel_angles_rad(scenario, vehicle, np.maximum(t, 0.0))
    mu = scenario.mu_at(np.maximum(t, 0.0))
    u_set = scenario.set_speed_at(np.maximum(t, 0.0))
    if n_settle:
        pre = t < 0.0
        delta0 = delta[np.argmax(~pre)] if np.any(~pre) else delta[-1]
        ramp_s = min(SETTLE_RAMP_S, 0.5 * settle_s)
        frac = np.clip((t[pre] + settle_s) / ramp_s, 0.0, 1.0)
        ease = frac * frac * (3.0 - 2.0 * frac)  # smoothstep
        delta[pre] = ease[:, None] * delta0[None, :]
    return np.ascontiguousarray(delta), np.ascontiguousarray(mu), np.ascontiguousarray(u_set)


def _run(x0, P, delta_half, mu_half, u_half, n_settle_out: int, n_out: int) -> np.ndarray:
    """Pre-roll with a boosted cruise integral gain (the PID's slow pole would otherwise need ~10 s to settle),
    then the scenario with the car's own gains; the integral state is rescaled at the switch so the drive torque
    is continuous."""
    if n_settle_out == 0:
        out, _ = dyn.integrate(x0, P, delta_half, mu_half, u_half, STEP_S, SUBSTEPS, 0, n_out)
        return out
    ki = dyn.PI["ki"]
    P_pre = P.copy()
    P_pre[ki] = P[ki] * SETTLE_KI_BOOST
    x_pre = x0.copy()
    x_pre[dyn.SINT] /= SETTLE_KI_BOOST
    n_half = 2 * n_settle_out * SUBSTEPS
    _, x1 = dyn.integrate(
        x_pre,
        P_pre,
        delta_half[: n_half + 1],
        mu_half[: n_half + 1],
        u_half[: n_half + 1],
        STEP_S,
        SUBSTEPS,
        n_settle_out,
        0,
    )
    if P[ki] > 0:
        x1[dyn.SINT] *= SETTLE_KI_BOOST
    out, _ = dyn.integrate(x1, P, delta_half[n_half:], mu_half[n_half:], u_half[n_half:], STEP_S, SUBSTEPS, 0, n_out)
    return out


def static_compression_m(v: VehicleParams) -> np.ndarray:
    """Static spring compression per corner (m, fl fr rl rr) of a car at rest: its sprung corner load / spring rate."""
    P = pack_params(v)
    fs = np.array([P[dyn.P_NAMES.index("fs0_f")]] * 2 + [P[dyn.P_NAMES.index("fs0_r")]] * 2)
    k = np.array([v.suspension.spring_front_n_m] * 2 + [v.suspension.spring_rear_n_m] * 2)
    return fs / k


def simulate(scenario: Scenario, vehicle: VehicleParams | None = None) -> SimResult:
    """Simulate one scenario: dynamics at 1 kHz (RK4), outputs at 100 Hz, sensors and DBC quantisation applied.

    vehicle: the base car (default configs/vehicle.toml); the scenario's [vehicle] overrides apply on top.
    """
    v = scenario.vehicle(vehicle)
    P = pack_params(v)
    n_out = round(scenario.duration_s / CYCLE_S)
    delta0 = road_wheel_angles_rad(scenario, v, np.zeros(1))[0]
    settle_s = _settle_time(scenario, delta0)
    n_settle_out = round(settle_s / CYCLE_S)
    settle_s = n_settle_out * CYCLE_S
    n_steps = n_out * SUBSTEPS
    delta_half, mu_half, u_half = _inputs(scenario, v, settle_s, n_steps)
    x0 = initial_state(P, scenario.speed_m_s)
    out = _run(x0, P, delta_half, mu_half, u_half, n_settle_out, n_out)
    if not np.all(np.isfinite(out)):
        log.warning("scenario %s: non-finite states in the simulation output", scenario.name)
    truth: dict[str, np.ndarray] = {}
    for name, col in dyn.DI.items():
        truth[name] = out[:, col].copy()
    for name, col in dyn.DI4.items():
        truth[name] = out[:, col : col + 4].copy()
    t = scenario.t0_s + np.arange(n_out) * CYCLE_S
    # The suspension sensors are zeroed at the data-sheet car's static position (as a real car's are at the
    # factory), so a scenario whose car is heavier or sprung differently reads its extra static compression.
    base = vehicle if vehicle is not None else load_vehicle()
    hz_zero_m = static_compression_m(v) - static_compression_m(base) if scenario.vehicle_overrides else None
    signals = apply_sensors(truth, scenario, v, hz_offset_m=hz_zero_m)
    meta: dict[str, float | None] = {"settle_s": settle_s, "spin_s": spin_time(truth)}
    if meta["spin_s"] is not None:
        log.info("scenario %s: the car spins out at t = %.2f s", scenario.name, meta["spin_s"])
    return SimResult(scenario=scenario, vehicle=v, t=t, truth=truth, signals=signals, meta=meta)


def spin_time(truth: dict[str, np.ndarray], beta_max_rad: float = SPIN_BETA_RAD) -> float | None:
    """Scenario time (s) at which the car first spins out (body slip angle |atan(V/U)| > beta_max_rad, or it rolls
    backwards), 0.0 if it had already spun in the settling pre-roll, None if it never does."""
    beta = np.arctan2(np.abs(truth["V"]), truth["U"])
    hit = np.nonzero(np.abs(beta) > beta_max_rad)[0]
    return float(hit[0] * CYCLE_S) if hit.size else None


def simulate_batch(
    scenarios: Sequence[Scenario], vehicle: VehicleParams | None = None, progress: bool = False
) -> list[SimResult]:
    """Simulate many scenarios (compiled model, one after the other on this core); a tqdm bar if progress."""
    items = list(scenarios)
    if progress:
        from tqdm import tqdm

        total = sum(s.duration_s for s in items)
        results = []
        with tqdm(total=total, unit="sim-s", desc="simulate", leave=False) as bar:
            for s in items:
                results.append(simulate(s, vehicle))
                bar.update(s.duration_s)
        return results
    return [simulate(s, vehicle) for s in items]
