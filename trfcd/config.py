"""The daemon's configuration (configs/trfcd.toml) as frozen dataclasses.

Precedence: command line, then this file, then python-can's own configuration (its config file and the
CAN_INTERFACE / CAN_CHANNEL environment variables), as python-can resolves them. A bad file exits 2 with one line
that names the file and the key (trfcd.tomlconfig).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from trfcd.errors import ConfigError
from trfcd.resources import CONFIG_DIR, DBC_FILE
from trfcd.tomlconfig import load_dataclass, read_toml

DEFAULT_CONFIG_FILE = CONFIG_DIR / "trfcd.toml"
DEFAULT_DBC_FILE = DBC_FILE
DEFAULT_MODEL_FILE = Path(__file__).resolve().parent / "models" / "tdnn.npz"


@dataclass(frozen=True)
class BusConfig:
    """[bus]: the CAN interface, in python-can's names. Empty strings mean: let python-can resolve it."""

    interface: str = ""
    channel: str = ""
    bitrate: int = 0  # bit/s; 0 = leave the interface's own setting
    reconnect_initial_s: float = 0.2
    reconnect_max_s: float = 5.0
    tx_retries: int = 3  # bounded retries for a full transmit queue before the frame is counted as dropped

    def validate(self) -> list[tuple[str, str]]:
        out = []
        if self.bitrate < 0:
            out.append(("bitrate", f"must be >= 0, got {self.bitrate}"))
        if not 0 < self.reconnect_initial_s <= self.reconnect_max_s:
            out.append(("reconnect_initial_s", "must be > 0 and <= reconnect_max_s"))
        if self.tx_retries < 0:
            out.append(("tx_retries", f"must be >= 0, got {self.tx_retries}"))
        return out


@dataclass(frozen=True)
class SignalMap:
    """One trfcd input signal taken from a message/signal of the car's own DBC: physical = raw_value * scale + offset."""

    message: str
    signal: str
    scale: float = 1.0
    offset: float = 0.0

    def validate(self) -> list[tuple[str, str]]:
        out = []
        if not self.message:
            out.append(("message", "must not be empty"))
        if not self.signal:
            out.append(("signal", "must not be empty"))
        if self.scale == 0 or not math.isfinite(self.scale):
            out.append(("scale", f"must be finite and non-zero, got {self.scale}"))
        if not math.isfinite(self.offset):
            out.append(("offset", f"must be finite, got {self.offset}"))
        return out


@dataclass(frozen=True)
class InputsConfig:
    """[inputs]: where trfcd's inputs come from and how old they may be."""

    dbc: str = ""  # the car's DBC for the inputs; empty = dbc/trfcd.dbc
    stale_periods: float = 3.0  # an input silent for more than this many DBC periods is stale
    check_counters: bool = True
    # trfcd signal name (ax, ay, ..., omega_fl, ..., torque_rr) -> where it comes from in the car's DBC
    mapping: dict[str, SignalMap] = field(default_factory=dict)
    # inputs this car does not have (suspension, gnss_velocity, wheel_speed, torque): never looked for in the DBC,
    # not counted or shown as stale, and the estimator does without them
    absent: tuple[str, ...] = ()

    def validate(self) -> list[tuple[str, str]]:
        out = []
        if not 1.0 <= self.stale_periods <= 1000.0:
            out.append(("stale_periods", f"must be within 1..1000, got {self.stale_periods}"))
        from trfcd.estimation.types import optional_input_bits

        try:
            optional_input_bits(self.absent)
        except ValueError as exc:
            out.append(("absent", str(exc)))
        from trfcd.io.codec import SIGNAL_NAMES  # lazy: codec imports this module

        for name in self.mapping:
            if name not in SIGNAL_NAMES:
                out.append((f"mapping.{name}", f"unknown trfcd input signal (known: {', '.join(SIGNAL_NAMES)})"))
        return out


@dataclass(frozen=True)
class OutputsConfig:
    """[outputs]: the trfcd frames on the bus."""

    dbc: str = ""  # DBC for the TRFC_* output frames; empty = dbc/trfcd.dbc
    rate_hz: float = 0.0  # 0 = each frame's GenMsgCycleTime from the DBC
    enabled: bool = True

    def validate(self) -> list[tuple[str, str]]:
        if not 0 <= self.rate_hz <= 100:
            return [("rate_hz", f"must be within 0..100, got {self.rate_hz}")]
        return []


@dataclass(frozen=True)
class EstimatorConfig:
    """[estimator]: the model files and the NLS checker."""

    vehicle: str = ""  # vehicle parameters file; empty = configs/vehicle.toml
    model: str = ""  # TDNN weights (.npz); empty = the shipped trfcd/models/tdnn.npz
    nls_model: Literal["dugoff", "brush"] = "dugoff"
    alpha_threshold_deg: float = 1.0
    mu0: float = 0.5
    # where the wheel loads come from: the suspension deflections through the data sheet's wheel rates, or the
    # quasi-static load transfer of the accelerometer (for a car whose wheel rates or design position are unsure)
    wheel_loads: Literal["suspension", "quasi_static"] = "suspension"

    def validate(self) -> list[tuple[str, str]]:
        out = []
        if not 0 < self.alpha_threshold_deg < 10:
            out.append(("alpha_threshold_deg", f"must be within (0, 10), got {self.alpha_threshold_deg}"))
        if not 0 < self.mu0 <= 2:
            out.append(("mu0", f"must be within (0, 2], got {self.mu0}"))
        return out


@dataclass(frozen=True)
class MqttConfig:
    """[mqtt]: optional publishing. The URL may be given here or with --mqtt; secrets never on the command line."""

    url: str = ""  # mqtt://[user@]host[:port][/prefix] or mqtts://...; empty = MQTT off
    rate_hz: float = 10.0  # <prefix>/mu publishes per second of bus time
    queue_size: int = 100
    password: str = ""  # prefer password_file, TRFCD_MQTT_PASSWORD(_FILE) or a systemd credential
    password_file: str = ""  # or the TRFCD_MQTT_PASSWORD / TRFCD_MQTT_PASSWORD_FILE environment variables
    ca_file: str = ""  # or TRFCD_MQTT_CA_FILE
    cert_file: str = ""  # client certificate, or TRFCD_MQTT_CERT_FILE
    key_file: str = ""  # client key, or TRFCD_MQTT_KEY_FILE
    client_id: str = ""
    keepalive_s: int = 30
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0
    health_rate_hz: float = 1.0  # <prefix>/health publishes per second (wall clock)

    def validate(self) -> list[tuple[str, str]]:
        out = []
        if self.url and not self.url.startswith(("mqtt://", "mqtts://")):
            out.append(("url", f"must start with mqtt:// or mqtts://, got {self.url!r}"))
        if not 0 < self.rate_hz <= 100:
            out.append(("rate_hz", f"must be within (0, 100], got {self.rate_hz}"))
        if self.queue_size < 1:
            out.append(("queue_size", f"must be >= 1, got {self.queue_size}"))
        if not 5 <= self.keepalive_s <= 65535:
            out.append(("keepalive_s", f"must be within 5..65535, got {self.keepalive_s}"))
        if not 0 < self.reconnect_initial_s <= self.reconnect_max_s:
            out.append(("reconnect_initial_s", "must be > 0 and <= reconnect_max_s"))
        if not 0 < self.health_rate_hz <= 10:
            out.append(("health_rate_hz", f"must be within (0, 10], got {self.health_rate_hz}"))
        return out


@dataclass(frozen=True)
class LoggingConfig:
    """[logging]"""

    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    rate_limit_s: float = 10.0  # a repeated fault of one cause is logged at most once per this interval

    def validate(self) -> list[tuple[str, str]]:
        if not 0 < self.rate_limit_s <= 3600:
            return [("rate_limit_s", f"must be within (0, 3600], got {self.rate_limit_s}")]
        return []


@dataclass(frozen=True)
class Config:
    bus: BusConfig = BusConfig()
    inputs: InputsConfig = InputsConfig()
    outputs: OutputsConfig = OutputsConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    mqtt: MqttConfig = MqttConfig()
    logging: LoggingConfig = LoggingConfig()


def resolve_path(value: str, default: Path, base: Path | None = None) -> Path:
    """A config path: empty means the default; a relative path is taken from the config file's folder."""
    if not value:
        return default
    path = Path(value).expanduser()
    if not path.is_absolute() and base is not None:
        path = base / path
    return path


# (section, key) of every config value that names a file; load_config makes them absolute and checks they exist
PATH_KEYS: tuple[tuple[str, str], ...] = (
    ("inputs", "dbc"),
    ("outputs", "dbc"),
    ("estimator", "vehicle"),
    ("estimator", "model"),
    ("mqtt", "password_file"),
    ("mqtt", "ca_file"),
    ("mqtt", "cert_file"),
    ("mqtt", "key_file"),
)


def _resolve_files(cfg: Config, file: Path) -> Config:
    """Relative paths are taken from the config file's folder; a named file that does not exist is an error."""
    sections: dict[str, Any] = {}
    for section, key in PATH_KEYS:
        value = getattr(getattr(cfg, section), key)
        if not value:
            continue  # empty = the built-in default
        path = resolve_path(value, Path(), file.parent).absolute()  # absolute, as load_config promises
        if not path.is_file():
            what = "not a file" if path.exists() else "file not found"
            raise ConfigError(f"{file}: {section}.{key}: {what}: {path}")
        sections.setdefault(section, {})[key] = str(path)
    for section, changes in sections.items():
        cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **changes)})
    return cfg


def load_config(path: str | Path | None = None) -> Config:
    """Load the daemon config; None = configs/trfcd.toml if it exists, else all defaults.

    File-valued keys come back as absolute paths (relative ones are taken from the config file's folder), and each
    named file must exist; every problem raises ConfigError naming the file and the key.
    """
    if path is None:
        if not DEFAULT_CONFIG_FILE.exists():
            return Config()
        path = DEFAULT_CONFIG_FILE
    path = Path(path)
    cfg = load_dataclass(Config, read_toml(path), file=path)
    return _resolve_files(cfg, path)
