"""DBC codec: CAN frames <-> trfcd's physical signals, and the TRFC_* output frames.

Inputs are decoded with cantools, numeric values only (``decode_choices=False``, scaling on), so no choice
objects enter the 100 Hz path. A car with its own DBC maps its messages/signals onto trfcd's inputs in the config
(``[inputs.mapping]``: ``ax = {message = "...", signal = "...", scale = 1.0, offset = 0.0}``, physical =
decoded * scale + offset); unmapped signals are looked up by their trfcd name in the input DBC.

Outputs (TRFC_FL..TRFC_RR, TRFC_Status) carry a 4-bit rolling counter and a CRC-8/SAE-J1850 (poly 0x1D, init 0xFF,
xorout 0xFF) over bytes 0..6 in byte 7, as the DBC comment names it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np

from trfcd.config import DEFAULT_DBC_FILE, SignalMap
from trfcd.errors import ConfigError
from trfcd.estimation.types import WHEELS, Estimate, Input, Sample, Status

# trfcd's input signals, in the order of the flat value vector a Sample is built from.
SIGNAL_NAMES: tuple[str, ...] = (
    "ax",
    "ay",
    "az",
    "p",
    "q",
    "r",
    "u",
    "v",
    "w",
    *tuple(f"omega_{w}" for w in WHEELS),
    *tuple(f"delta_{w}" for w in WHEELS),
    *tuple(f"hz_{w}" for w in WHEELS),
    *tuple(f"torque_{w}" for w in WHEELS),
)
SIGNAL_INDEX: dict[str, int] = {name: i for i, name in enumerate(SIGNAL_NAMES)}

# trfcd input message -> (Input bit, its signals)
INPUT_MESSAGES: dict[str, tuple[Input, tuple[str, ...]]] = {
    "IMU_Accel": (Input.IMU_ACCEL, ("ax", "ay", "az")),
    "IMU_Gyro": (Input.IMU_GYRO, ("p", "q", "r")),
    "GNSS_Velocity": (Input.GNSS_VELOCITY, ("u", "v", "w")),
    "Wheel_Speed": (Input.WHEEL_SPEED, tuple(f"omega_{w}" for w in WHEELS)),
    "Steering_Angle": (Input.STEERING, tuple(f"delta_{w}" for w in WHEELS)),
    "Suspension_Deflection": (Input.SUSPENSION, tuple(f"hz_{w}" for w in WHEELS)),
    "Wheel_Torque": (Input.TORQUE, tuple(f"torque_{w}" for w in WHEELS)),
}
SIGNAL_INPUT: dict[str, Input] = {s: bit for bit, sigs in INPUT_MESSAGES.values() for s in sigs}
OUTPUT_WHEEL_MESSAGES: tuple[str, ...] = tuple(f"TRFC_{w.upper()}" for w in WHEELS)
STATUS_MESSAGE = "TRFC_Status"

DEFAULT_CYCLE_S = 0.1  # DBC default GenMsgCycleTime when a message has none (ms 100)


def _crc8_table() -> bytes:
    table = bytearray(256)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return bytes(table)


_CRC8_TABLE = _crc8_table()


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xorout 0xFF (check value of b"123456789" is 0x4B)."""
    crc = 0xFF
    table = _CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def load_dbc(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load a DBC file (None = dbc/trfcd.dbc); a missing or broken file is a ConfigError naming it."""
    path = Path(path) if path else DEFAULT_DBC_FILE
    try:
        return cantools.database.load_file(str(path), strict=True)
    except FileNotFoundError:
        raise ConfigError(f"{path}: DBC file not found") from None
    except Exception as exc:  # cantools raises several parser error types
        raise ConfigError(f"{path}: cannot parse DBC: {str(exc).splitlines()[0] if str(exc) else exc}") from None


def cycle_time_s(message: cantools.database.can.Message) -> float:
    """The message's GenMsgCycleTime in seconds (the DBC default if unset)."""
    ms = message.cycle_time
    return DEFAULT_CYCLE_S if not ms else ms / 1000.0


def _counter_signal(message: cantools.database.can.Message) -> Any:
    for sig in message.signals:
        if sig.name.lower().endswith("counter"):
            return sig
    return None


@dataclass(frozen=True)
class SourceFrame:
    """One CAN frame of the input DBC that carries trfcd inputs.

    targets: (signal name in the DBC, index in the flat value vector, scale, offset, minimum, maximum) where
    minimum/maximum are the physical range from the DBC (after the mapping's scale/offset), None = unbounded.
    """

    frame_id: int
    extended: bool
    name: str
    length: int
    period_s: float
    inputs: Input  # the trfcd Input bits this frame feeds
    targets: tuple[tuple[str, int, float, float, float | None, float | None], ...]
    counter: str | None  # name of its rolling counter signal, if the DBC defines one
    counter_modulo: int


class DecodeError(Exception):
    """A frame that cannot be used; `cause` is the counter key (dlc, decode, nan, range, ...)."""

    def __init__(self, cause: str, detail: str) -> None:
        super().__init__(detail)
        self.cause = cause


class InputDecoder:
    """Decodes input frames into (SourceFrame, {flat index: physical value}, counter or None).

    Built from the input DBC and the config's signal mapping; raises ConfigError when a trfcd signal cannot be
    found (naming the ``inputs.mapping.<signal>`` key to set). The signals of `absent` inputs ([inputs] absent) are
    not looked for, and their frames, if any, are foreign.
    """

    def __init__(
        self,
        db: cantools.database.can.Database,
        mapping: dict[str, SignalMap] | None = None,
        *,
        dbc_name: str = "dbc",
        absent: int = 0,
    ) -> None:
        mapping = dict(mapping or {})
        self.absent = int(absent)  # Input bits the car has no sensor for: not looked for, always stale
        for key in mapping:
            if key not in SIGNAL_INDEX:
                raise ConfigError(f"inputs.mapping.{key}: unknown trfcd signal (known: {', '.join(SIGNAL_NAMES)})")
        by_msg: dict[str, list[tuple[str, int, float, float, float | None, float | None]]] = {}
        bits: dict[str, Input] = {}
        default_msg = {s: m for m, (_, sigs) in INPUT_MESSAGES.items() for s in sigs}
        for name in SIGNAL_NAMES:
            if SIGNAL_INPUT[name] & self.absent:
                continue
            src = mapping.get(name) or SignalMap(message=default_msg[name], signal=name)
            try:
                message = db.get_message_by_name(src.message)
            except KeyError:
                raise ConfigError(
                    f"inputs.mapping.{name}: message {src.message!r} is not in the input DBC {dbc_name}"
                ) from None
            try:
                sig = message.get_signal_by_name(src.signal)
            except KeyError:
                raise ConfigError(
                    f"inputs.mapping.{name}: signal {src.signal!r} is not in message {src.message!r} of {dbc_name}"
                ) from None
            lo, hi = sig.minimum, sig.maximum
            if lo is not None:
                lo = lo * src.scale + src.offset
            if hi is not None:
                hi = hi * src.scale + src.offset
            if lo is not None and hi is not None and lo > hi:
                lo, hi = hi, lo
            by_msg.setdefault(message.name, []).append((sig.name, SIGNAL_INDEX[name], src.scale, src.offset, lo, hi))
            bits[message.name] = bits.get(message.name, Input(0)) | SIGNAL_INPUT[name]
        self.frames: dict[int, SourceFrame] = {}
        self._messages: dict[int, Any] = {}
        self._checks: dict[int, tuple[tuple[str, int, float, float, float, float], ...]] = {}
        self._unpack: dict[int, Any] = {}  # integer shifts instead of cantools' decode (see _unpack_plan)
        for msg_name, targets in by_msg.items():
            message = db.get_message_by_name(msg_name)
            frame_key = message.frame_id | 2147483648 if message.is_extended_frame else message.frame_id
            counter = _counter_signal(message)
            self.frames[frame_key] = SourceFrame(
                frame_id=message.frame_id,
                extended=bool(message.is_extended_frame),
                name=message.name,
                length=message.length,
                period_s=cycle_time_s(message),
                inputs=bits[msg_name],
                targets=tuple(targets),
                counter=counter.name if counter is not None else None,
                counter_modulo=(1 << counter.length) if counter is not None else 16,
            )
            self._messages[frame_key] = message
            checks = []
            for sig_name, index, scale, offset, lo, hi in targets:
                lo_c = -math.inf if lo is None else lo - 1e-9 * max(1.0, abs(lo))
                hi_c = math.inf if hi is None else hi + 1e-9 * max(1.0, abs(hi))
                checks.append((sig_name, index, scale, offset, lo_c, hi_c))
            self._checks[frame_key] = tuple(checks)
            self._unpack[frame_key] = _unpack_plan(message, checks, counter)

    @staticmethod
    def key(msg: can.Message) -> int:
        """Lookup key of a frame: the arbitration id, with bit 31 set for extended ids."""
        return msg.arbitration_id | 0x8000_0000 if msg.is_extended_id else msg.arbitration_id

    def can_filters(self) -> list[dict[str, Any]]:
        """python-can filters for the input IDs (kernel filters on SocketCAN)."""
        return [
            {"can_id": src.frame_id, "can_mask": 0x1FFF_FFFF if src.extended else 0x7FF, "extended": src.extended}
            for src in self.frames.values()
        ]

    def decode(self, msg: can.Message) -> tuple[SourceFrame, dict[int, float], int | None]:
        """Decode one frame; raises KeyError for an unknown id and DecodeError for an unusable frame."""
        key = msg.arbitration_id | 0x8000_0000 if msg.is_extended_id else msg.arbitration_id
        src = self.frames[key]
        data = msg.data
        if msg.dlc != src.length or len(data) != src.length:
            raise DecodeError("dlc", f"{src.name}: DLC {msg.dlc}, expected {src.length}")
        plan = self._unpack[key]
        if plan is not None:
            fields, counter_field = plan
            word = int.from_bytes(data, "little")
            values = {}
            for sig_name, index, start, mask, sign, conv_scale, conv_offset, scale, offset, lo, hi in fields:
                r = (word >> start) & mask
                if r & sign:
                    r -= sign << 1
                # the DBC conversion exactly as cantools (raw * scale + offset), then the mapping's
                value = (r * conv_scale + conv_offset) * scale + offset
                if not lo <= value <= hi:
                    if value != value or value in (math.inf, -math.inf):
                        raise DecodeError("nan", f"{src.name}.{sig_name}: non-finite value {value}")
                    raise DecodeError("range", f"{src.name}.{sig_name}: {value:g} outside the DBC range")
                values[index] = float(value)
            if counter_field is None:
                return src, values, None
            c_start, c_mask, c_sign = counter_field
            c = (word >> c_start) & c_mask
            return src, values, c - (c_sign << 1) if c & c_sign else c
        try:
            raw = self._messages[key].decode(bytes(data), decode_choices=False, scaling=True)
        except Exception as exc:
            raise DecodeError("decode", f"{src.name}: {exc}") from None
        values: dict[int, float] = {}
        for sig_name, index, scale, offset, lo, hi in self._checks[key]:
            value = raw[sig_name] * scale + offset
            # lo/hi: the DBC's physical range widened by a rounding tolerance; NaN fails both comparisons
            if not lo <= value <= hi:
                if value != value or value in (math.inf, -math.inf):
                    raise DecodeError("nan", f"{src.name}.{sig_name}: non-finite value {value}")
                raise DecodeError("range", f"{src.name}.{sig_name}: {value:g} outside the DBC range")
            values[index] = float(value)
        counter = int(raw[src.counter]) if src.counter is not None else None
        return src, values, counter


def _unpack_plan(message: Any, checks: list[tuple[str, int, float, float, float, float]], counter: Any) -> Any:
    """Shift/mask decoding of a message's input signals and counter, or None where cantools must decode it.

    Hand-written because cantools' Message.decode is about half of the per-frame decode cost (pyinstrument on a
    replay of constant_steer_case1: 0.48 s of 1.22 s for 35,000 frames); Intel-order integer signals with a
    linear conversion decode as (word >> start) & mask, sign-extended, then raw * scale + offset, the same
    arithmetic as cantools (tests/test_codec.py checks them value for value).
    """
    from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion

    linear = (IdentityConversion, LinearConversion, LinearIntegerConversion)

    def field(sig: Any) -> tuple[int, int, int] | None:
        if sig.byte_order != "little_endian" or sig.is_multiplexer or sig.multiplexer_ids:
            return None
        if sig.conversion.is_float or not isinstance(sig.conversion, linear):
            return None
        sign = 1 << (sig.length - 1) if sig.is_signed else 0
        return sig.start, (1 << sig.length) - 1, sign

    if message.is_multiplexed():
        return None
    fields = []
    for sig_name, index, scale, offset, lo, hi in checks:
        sig = message.get_signal_by_name(sig_name)
        f = field(sig)
        if f is None:
            return None
        conv = sig.conversion
        conv_scale = getattr(conv, "scale", 1)
        conv_offset = getattr(conv, "offset", 0)
        fields.append((sig_name, index, *f, conv_scale, conv_offset, scale, offset, lo, hi))
    counter_field = None
    if counter is not None:
        f = field(counter)
        conv = counter.conversion
        if f is None or getattr(conv, "scale", 1) != 1 or getattr(conv, "offset", 0) != 0:
            return None
        counter_field = f
    return tuple(fields), counter_field


def sample_from_values(t: float, values: np.ndarray, stale: int) -> Sample:
    """A Sample from the flat value vector in SIGNAL_NAMES order (copies the slices)."""
    return Sample(
        t=t,
        accel=values[0:3].copy(),
        gyro=values[3:6].copy(),
        velocity=values[6:9].copy(),
        omega=values[9:13].copy(),
        delta=values[13:17].copy(),
        hz=values[17:21].copy(),
        torque=values[21:25].copy(),
        stale=int(stale),
    )


def values_from_sample(sample: Sample) -> np.ndarray:
    """The flat value vector (SIGNAL_NAMES order) of a Sample."""
    return np.concatenate(
        [sample.accel, sample.gyro, sample.velocity, sample.omega, sample.delta, sample.hz, sample.torque]
    ).astype(float)


def _clip(value: float, lo: float, hi: float) -> float:
    """Clamp to [lo, hi]; NaN -> lo (the status/confidence tell the consumer the value is not usable)."""
    if not value >= lo:  # also catches NaN
        return lo
    return hi if value > hi else value


class _Packer:
    """Packs one DBC message's signals (Intel byte order) into 8 bytes with integer shifts.

    Hand-written because cantools' encode costs ~35 us per frame here (benchmarks/daemon_latency.py), a fifth of
    the whole cycle budget for the four TRFC frames; this is ~3 us and is checked bit-for-bit against cantools
    in tests/test_codec.py. Values must already be clamped to the DBC range (OutputEncoder does it).
    """

    def __init__(self, message: Any) -> None:
        for sig in message.signals:
            if sig.byte_order != "little_endian" or getattr(sig, "is_float", False) or sig.is_multiplexer:
                raise ConfigError(f"output DBC: {message.name}.{sig.name}: only Intel integer signals are supported")
        self.length = message.length
        self.fields = {
            sig.name: (sig.start, sig.length, float(sig.scale), float(sig.offset), bool(sig.is_signed))
            for sig in message.signals
        }

    def pack(self, values: dict[str, float]) -> bytearray:
        word = 0
        for name, value in values.items():
            start, length, scale, offset, signed = self.fields[name]
            raw = round((value - offset) / scale)
            mask = (1 << length) - 1
            if not signed:
                raw = min(max(raw, 0), mask)
            word |= (raw & mask) << start
        return bytearray(word.to_bytes(self.length, "little"))


class OutputEncoder:
    """Encodes Estimates into TRFC_FL..TRFC_RR and the health into TRFC_Status, with rolling counters and CRC.

    Non-finite mu / mu_nls are sent as 0 (the status and confidence say the value is unusable); values are
    clamped into the DBC range.
    """

    def __init__(self, db: cantools.database.can.Database | None = None) -> None:
        db = db if db is not None else load_dbc(None)
        try:
            self.wheel_messages = [db.get_message_by_name(n) for n in OUTPUT_WHEEL_MESSAGES]
            self.status_message = db.get_message_by_name(STATUS_MESSAGE)
        except KeyError as exc:
            raise ConfigError(f"outputs DBC: missing message {exc}") from None
        self.wheel_period_s = cycle_time_s(self.wheel_messages[0])
        self.status_period_s = cycle_time_s(self.status_message)
        self._wheel_packers = [_Packer(m) for m in self.wheel_messages]
        self._status_packer = _Packer(self.status_message)
        self._wheel_ids = [m.frame_id for m in self.wheel_messages]
        self._counters = [0] * (len(self.wheel_messages) + 1)

    @staticmethod
    def _finish(data: bytearray) -> bytearray:
        data[7] = crc8_sae_j1850(data[:7])
        return data

    def encode_wheels(self, est: Estimate, timestamp: float = 0.0) -> list[can.Message]:
        """The four TRFC_<wheel> frames of one estimate (counter +1 per frame of each id)."""
        out = []
        mu, mu_nls, conf, status_arr = est.mu, est.mu_nls, est.confidence, est.status
        for i, packer in enumerate(self._wheel_packers):
            counter = self._counters[i]
            self._counters[i] = (counter + 1) & 0x0F
            status = int(status_arr[i])
            if not 0 <= status <= 15:
                status = int(Status.FAULT)
            data = packer.pack(
                {
                    "mu": _clip(float(mu[i]), 0.0, 2.0),
                    "mu_nls": _clip(float(mu_nls[i]), 0.0, 2.0),
                    "confidence": _clip(float(conf[i]), 0.0, 1.0),
                    "status": status,
                    "counter": counter,
                }
            )
            out.append(
                can.Message(
                    timestamp=timestamp,
                    arbitration_id=self._wheel_ids[i],
                    is_extended_id=False,
                    data=self._finish(data),
                    check=False,
                )
            )
        return out

    def encode_status(
        self,
        *,
        cycle_time_ms: float,
        input_faults: int,
        dropped_cycles: int,
        model_id: int,
        daemon_state: int,
        timestamp: float = 0.0,
    ) -> can.Message:
        """The TRFC_Status frame: daemon health (cycle time ms, input fault bits, dropped cycles, model id, state)."""
        counter = self._counters[-1]
        self._counters[-1] = (counter + 1) & 0x0F
        data = self._status_packer.pack(
            {
                "cycle_time": _clip(float(cycle_time_ms), 0.0, 655.35),
                "input_faults": int(input_faults) & 0xFF,
                "dropped_cycles": int(dropped_cycles) % 65536,
                "model_id": int(model_id) & 0xFF,
                "counter": counter,
                "daemon_state": int(daemon_state) & 0x0F,
            }
        )
        return can.Message(
            timestamp=timestamp,
            arbitration_id=self.status_message.frame_id,
            is_extended_id=False,
            data=self._finish(data),
        )


def check_crc(data: bytes | bytearray) -> bool:
    """True if byte 7 is the CRC-8/SAE-J1850 of bytes 0..6."""
    return len(data) == 8 and crc8_sae_j1850(data[:7]) == data[7]
