"""The one pipeline shared by the live daemon, replay and the demo: frames -> decode -> cycles -> Estimator -> sinks.

They differ only in where frames come from (a bus, a log, the simulator) and in the sinks. Bus time drives it:
the same frames give the same Samples and so the same Estimates, whatever the source.

The estimator runs in this thread, once per cycle, since the whole step fits the cycle budget (trfcd bench: p99
about 1 ms against the 10 ms cycle). The NLS checker's fit of a cycle's windows is deferred past the cycle's
estimate (``run_checker``: the live daemon runs it after the frames are out; otherwise the next step runs it
first, with the same results). A worker thread would not help the live loop: the NLS is many small numpy calls
that hold the GIL, and a process would add an IPC hop to every cycle. (A replay, which has no deadline, reads and
assembles its log in a second process: trfcd.replay.) If a step ever runs over, the cycle is counted late
(health.late_cycles) and frames keep being read and queued meanwhile (bounded reader). A step that raises is
counted as a dropped cycle, the estimator is reset, and a FAULT estimate goes out instead, so the consumers still
see the cycle.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from trfcd.config import DEFAULT_DBC_FILE, Config, resolve_path
from trfcd.errors import ConfigError, TrfcdError
from trfcd.estimation.types import Estimate, Sample, Status, optional_input_bits
from trfcd.io.codec import InputDecoder, OutputEncoder, load_dbc
from trfcd.io.cycles import CycleAssembler
from trfcd.io.health import Health, RateLimitedLog

log = logging.getLogger("trfcd.pipeline")


def fault_estimate(sample: Sample) -> Estimate:
    """The estimate of a cycle the estimator could not compute: every wheel FAULT, confidence 0."""
    nan4 = np.full(4, np.nan)
    return Estimate(
        t=sample.t,
        mu=nan4.copy(),
        status=np.full(4, int(Status.FAULT)),
        confidence=np.zeros(4),
        mu_tdnn=nan4.copy(),
        mu_nls=nan4.copy(),
        nls_residual=nan4.copy(),
        fx=nan4.copy(),
        fy=nan4.copy(),
        fz=nan4.copy(),
        alpha=nan4.copy(),
        fy_fz=nan4.copy(),
        stale=sample.stale,
    )


class Pipeline:
    """Feeds frames through the cycle assembler and the estimator into the sinks, synchronously."""

    def __init__(
        self,
        assembler: CycleAssembler,
        estimator: Any,
        sinks: Iterable[Any] = (),
        health: Health | None = None,
        *,
        rate_limit_s: float = 10.0,
    ) -> None:
        self.assembler = assembler
        self.estimator = estimator
        self.sinks = list(sinks)
        self.health = health if health is not None else assembler.health
        self._log = RateLimitedLog(log, rate_limit_s)
        self.last_estimate: Estimate | None = None
        self.on_cycle: Callable[[Estimate, Sample], None] | None = None

    def feed(self, msg: can.Message, max_forward_s: float | None = None) -> int:
        """One frame in; returns the number of cycles it closed (each stepped and sent to the sinks).

        max_forward_s: live, how far ahead of the last frame's its bus time may be (CycleAssembler.feed)."""
        samples = self.assembler.feed(msg, max_forward_s)
        for sample in samples:
            self._step(sample)
        return len(samples)

    def tick(self, bus_now: float) -> int:
        """Live timer: close cycles no frame closed, up to bus time `bus_now`."""
        samples = self.assembler.close_due(bus_now)
        for sample in samples:
            self._step(sample)
        return len(samples)

    def step(self, sample: Sample) -> None:
        """One cycle assembled elsewhere (a replay's reader process): stepped and sent to the sinks."""
        self._step(sample)

    def flush(self) -> int:
        """End of the frames: close the open cycle."""
        samples = self.assembler.flush()
        for sample in samples:
            self._step(sample)
        return len(samples)

    def run_checker(self) -> None:
        """The estimator's deferred checker fit of the last cycle (Estimator.run_checker), for a live caller to run
        once the cycle's frames are out. Without it the next step runs it; the results are the same."""
        run = getattr(self.estimator, "run_checker", None)
        if run is None:
            return
        try:
            run()
        except Exception as exc:  # as a failed step: the next cycle starts from a reset estimator
            self.health.dropped_cycles += 1
            self._log("estimator_error", "Estimator.run_checker failed: %r; estimator reset", exc)
            self._reset_estimator()

    def _reset_estimator(self) -> None:
        try:
            self.estimator.reset()
        except Exception:
            log.exception("Estimator.reset failed")

    def _step(self, sample: Sample) -> None:
        try:
            est = self.estimator.step(sample)
        except Exception as exc:  # the estimator is pure; a bug there must not stop the daemon
            self.health.dropped_cycles += 1
            self._log("estimator_error", "Estimator.step failed: %r; estimator reset, cycle sent as FAULT", exc)
            self._reset_estimator()
            est = fault_estimate(sample)
        self.last_estimate = est
        # an input the estimator found failed (a wheel speed no wheel can give, torques, a GNSS/INS velocity or
        # steering angles the other sensors contradict) is an input fault of the cycle too
        self.health.input_faults |= int(est.stale) & ~int(sample.stale)
        for sink in self.sinks:
            try:
                sink.on_estimate(est, sample)
            except Exception as exc:
                self._log(f"sink_error_{type(sink).__name__}", "%s failed: %r", type(sink).__name__, exc)
        if self.on_cycle is not None:
            self.on_cycle(est, sample)

    def close(self) -> None:
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:
                log.warning("closing %s: %s", type(sink).__name__, exc)


@dataclass
class Components:
    """What every command builds from the config: the codecs and the estimator."""

    decoder: InputDecoder
    encoder: OutputEncoder
    estimator: Any
    stale_periods: float
    check_counters: bool
    rate_limit_s: float
    model_id: int = 0

    def assembler(self, health: Health) -> CycleAssembler:
        return CycleAssembler(
            self.decoder,
            health,
            stale_periods=self.stale_periods,
            check_counters=self.check_counters,
            rate_limit_s=self.rate_limit_s,
        )


def make_estimator(cfg: Config, config_file: str | Path | None = None) -> Any:
    """``Estimator.from_config(cfg)`` (loads the vehicle parameters and the TDNN model)."""
    from trfcd.estimation.pipeline import Estimator

    return Estimator.from_config(cfg, config_file)


def model_id_of(estimator: Any) -> int:
    """The model id for TRFC_Status.model_id (from the model card, if the estimator exposes one)."""
    for obj in (estimator, getattr(estimator, "model", None)):
        for name in ("model_id", "id"):
            value = getattr(obj, name, None)
            if isinstance(value, int):
                return value & 0xFF
        card = getattr(obj, "card", None)
        if isinstance(card, dict) and isinstance(card.get("model_id"), int):
            return int(card["model_id"]) & 0xFF
    return 0


def build_components(
    cfg: Config,
    *,
    config_file: str | Path | None = None,
    dbc: str | Path | None = None,
    estimator: Any = None,
) -> Components:
    """Decoder (input DBC + [inputs.mapping]), encoder (output DBC) and estimator from the config.

    `dbc` (the --dbc option) overrides [inputs].dbc: the DBC of the input frames. Relative paths in the config
    are taken from the config file's folder.
    """
    base = Path(config_file).resolve().parent if config_file else None
    in_path = Path(dbc) if dbc else resolve_path(cfg.inputs.dbc, DEFAULT_DBC_FILE, base)
    out_path = resolve_path(cfg.outputs.dbc, DEFAULT_DBC_FILE, base)
    in_db = load_dbc(in_path)
    try:
        decoder = InputDecoder(
            in_db, cfg.inputs.mapping, dbc_name=str(in_path), absent=optional_input_bits(cfg.inputs.absent)
        )
    except ConfigError as exc:  # a mapping problem: the key is in the config file, so name it first
        if config_file is None or str(exc).startswith(str(config_file)):
            raise
        raise ConfigError(f"{config_file}: {exc}") from None
    encoder = OutputEncoder(in_db if out_path == in_path else load_dbc(out_path))
    if estimator is None:
        try:
            estimator = make_estimator(cfg, config_file)
        except TrfcdError:
            raise
        except FileNotFoundError as exc:
            raise TrfcdError(f"cannot load the estimator: {exc}") from None
    return Components(
        decoder=decoder,
        encoder=encoder,
        estimator=estimator,
        stale_periods=cfg.inputs.stale_periods,
        check_counters=cfg.inputs.check_counters,
        rate_limit_s=cfg.logging.rate_limit_s,
        model_id=model_id_of(estimator),
    )
