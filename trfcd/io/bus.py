"""Opening the CAN bus through python-can, non-blocking sending, and the bounded asyncio reader.

``open_bus`` passes only what was given to ``can.Bus(...)``: python-can resolves the rest from its own config
file and the CAN_INTERFACE / CAN_CHANNEL environment variables. When neither names an interface, it is socketcan
on Linux, so that ``trfcd --channel can0`` works as on a car. A bus that cannot be opened raises a one-line
InterfaceError that says what to do (exit 1, no traceback).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import errno
import logging
import sys
import time
from collections.abc import Callable
from typing import Any

import can

from trfcd.errors import InterfaceError
from trfcd.io.health import Health, RateLimitedLog

log = logging.getLogger("trfcd.bus")


def _hint(interface: str, channel: str, exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    iface = interface or "(python-can default)"
    chan = channel or "(python-can default)"
    if isinstance(exc, OSError) and exc.errno == errno.EAFNOSUPPORT and interface in ("socketcan", ""):
        todo = (
            "this kernel has no SocketCAN (AF_CAN): sudo modprobe can can_raw vcan; then e.g. "
            f"sudo ip link add dev {channel or 'vcan0'} type vcan; sudo ip link set up {channel or 'vcan0'} "
            "(or for a real bus: sudo ip link set can0 up type can bitrate 500000)"
        )
    elif interface in ("socketcan", "") and channel.startswith("vcan"):
        todo = f"create it: sudo modprobe vcan; sudo ip link add dev {channel} type vcan; sudo ip link set up {channel}"
    elif interface in ("socketcan", "") and channel:
        todo = f"bring it up: sudo ip link set {channel} up type can bitrate 500000 (and check the cable/adapter)"
    elif not interface and not channel:
        todo = (
            "give --interface and --channel (e.g. --interface socketcan --channel can0), or set CAN_INTERFACE / "
            "CAN_CHANNEL or a python-can config file"
        )
    elif isinstance(exc, PermissionError) or "permission" in text.lower():
        todo = "run with access to the device (group dialout/netdev, or the systemd unit)"
    else:
        todo = "check --interface/--channel (python-can names) and that the device exists"
    return f"cannot open CAN interface {iface} channel {chan}: {text}; {todo}"


def default_interface() -> str:
    """The interface when none is given: "" (python-can resolves it) if python-can's own configuration
    (CAN_INTERFACE, its config files) names one, else "socketcan" on Linux ("" elsewhere)."""
    try:
        if can.util.load_config().get("interface"):
            return ""
    except can.CanInterfaceNotImplementedError:  # python-can names none (or one it does not know: it says so)
        pass
    return "socketcan" if sys.platform.startswith("linux") else ""


def open_bus(
    interface: str = "",
    channel: str = "",
    bitrate: int = 0,
    can_filters: list[dict[str, Any]] | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """``can.Bus(interface=..., channel=..., bitrate=..., can_filters=...)`` with only the given arguments (the
    interface `default_interface()` if none is given)."""
    interface = interface or default_interface()
    args: dict[str, Any] = dict(kwargs)
    if interface:
        args["interface"] = interface
    if channel:
        args["channel"] = channel
    if bitrate:
        args["bitrate"] = bitrate
    if can_filters:
        args["can_filters"] = can_filters
    try:
        return can.Bus(**args)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, AttributeError, TypeError) as exc:
        raise InterfaceError(_hint(interface, channel, exc)) from None


class BusSender:
    """Sends frames without ever blocking the loop (timeout 0).

    A refused send because the transmit queue is full (can.CanOperationError / BufferError / ENOBUFS) is counted
    (health.tx_queue_full) and the frame kept in a small bounded retry queue; each later send first retries what
    is pending, at most ``retries`` times per frame, after which the frame is dropped and counted
    (health.queue_drops). Any other bus error is counted (health.bus_errors) and reported to ``on_bus_error``
    (the daemon reconnects).
    """

    def __init__(
        self,
        bus: can.BusABC | None,
        health: Health,
        *,
        retries: int = 3,
        pending_max: int = 32,
        on_bus_error: Callable[[BaseException], None] | None = None,
        rate_limit_s: float = 10.0,
    ) -> None:
        self.bus = bus
        self.health = health
        self.retries = retries
        self._pending: collections.deque[list[Any]] = collections.deque()
        self._pending_max = pending_max
        self.on_bus_error = on_bus_error
        self._log = RateLimitedLog(log, rate_limit_s)

    @staticmethod
    def _is_queue_full(exc: BaseException) -> bool:
        if isinstance(exc, BufferError):
            return True
        if isinstance(exc, OSError) and exc.errno in (errno.ENOBUFS, errno.EAGAIN):
            return True
        if isinstance(exc, can.CanOperationError):
            code = getattr(exc, "error_code", None)
            if code in (errno.ENOBUFS, errno.EAGAIN):
                return True
            text = str(exc).lower()
            return "buffer" in text or "queue" in text or "recipients" in text or "no buffer" in text
        return False

    def _try(self, msg: can.Message) -> str:
        """'ok', 'full', 'down' (no bus: reconnecting) or 'error'."""
        bus = self.bus
        if bus is None:
            self.health.tx_bus_down += 1
            return "down"
        try:
            bus.send(msg, timeout=0)
        except Exception as exc:
            if self._is_queue_full(exc):
                self.health.tx_queue_full += 1
                self._log("tx_queue_full", "transmit queue full (%s); retrying boundedly", exc)
                return "full"
            self.health.bus_errors += 1
            self._log("bus_send_error", "send failed: %s", exc)
            if self.on_bus_error is not None:
                self.on_bus_error(exc)
            return "error"
        self.health.frames_out += 1
        return "ok"

    def send(self, frames: list[can.Message]) -> int:
        """Send pending retries, then `frames`; returns how many went out now."""
        sent = 0
        while self._pending:
            entry = self._pending[0]
            result = self._try(entry[0])
            if result == "ok":
                self._pending.popleft()
                sent += 1
                continue
            entry[1] += 1
            if result == "down":
                self._pending.popleft()
                continue
            if entry[1] >= self.retries or result == "error":
                self._pending.popleft()
                self.health.queue_drops += 1
                continue
            break  # still full: keep order, do not hammer
        for msg in frames:
            result = "full" if self._pending else self._try(msg)
            if result == "ok":
                sent += 1
            elif result == "full" and self.retries > 0:
                if len(self._pending) >= self._pending_max:
                    self._pending.popleft()
                    self.health.queue_drops += 1
                self._pending.append([msg, 0])
            elif result == "down":
                pass  # counted as tx_bus_down; the bus is being reopened
            else:
                self.health.queue_drops += 1
        return sent

    @property
    def pending(self) -> int:
        return len(self._pending)


class BoundedReader(can.Listener):
    """A python-can listener feeding an asyncio queue of (frame, perf_counter arrival time), bounded.

    Called from the Notifier's thread (or the loop itself for buses with a fileno). When the queue is full the
    oldest frame is dropped and counted as health.bad_frames['rx_overflow'] and health.queue_drops: a consumer
    that falls behind must never grow memory without bound.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, health: Health, maxsize: int = 4096) -> None:
        self._loop = loop
        self.health = health
        self.queue: collections.deque[tuple[can.Message, float]] = collections.deque()
        self.maxsize = maxsize
        self.event = asyncio.Event()
        self.error: BaseException | None = None
        self._on_error_cb: Callable[[BaseException], None] | None = None

    def set_error_callback(self, cb: Callable[[BaseException], None]) -> None:
        self._on_error_cb = cb

    def on_message_received(self, msg: can.Message) -> None:
        # the Notifier calls this in the loop thread (call_soon_threadsafe / add_reader)
        if len(self.queue) >= self.maxsize:
            self.queue.popleft()
            self.health.bad_frames["rx_overflow"] += 1
            self.health.queue_drops += 1
        self.queue.append((msg, time.perf_counter()))
        self.event.set()

    def on_error(self, exc: Exception) -> None:
        self.health.bus_errors += 1  # a receive error (a send error is counted by BusSender)
        self.error = exc
        if self._on_error_cb is not None:
            self._on_error_cb(exc)
        self.event.set()

    def stop(self) -> None:
        self.event.set()


class BusLink:
    """The open bus, its Notifier and reader; reopened with exponential backoff when it fails.

    `factory` opens a new bus (raising InterfaceError when it cannot). ``down`` is True between a failure and a
    successful reopen; the daemon keeps closing cycles (timer) and tries to send the status frame meanwhile.
    """

    def __init__(
        self,
        factory: Callable[[], can.BusABC],
        health: Health,
        *,
        reconnect_initial_s: float = 0.2,
        reconnect_max_s: float = 5.0,
        queue_size: int = 4096,
    ) -> None:
        self.factory = factory
        self.health = health
        self.initial_s = reconnect_initial_s
        self.max_s = reconnect_max_s
        self.queue_size = queue_size
        self.bus: can.BusABC | None = None
        self.notifier: can.Notifier | None = None
        self.reader: BoundedReader | None = None
        self.down = True
        self._reconnect_task: asyncio.Task[None] | None = None
        self._closing = False
        self.on_change: Callable[[can.BusABC | None], None] | None = None

    def open(self, loop: asyncio.AbstractEventLoop) -> None:
        """Open the bus now (InterfaceError if impossible) and start reading."""
        bus = self.factory()
        reader = self.reader if self.reader is not None else BoundedReader(loop, self.health, self.queue_size)
        reader.error = None
        reader.set_error_callback(self.fail)
        self.bus = bus
        self.reader = reader
        self.notifier = can.Notifier(bus, [reader], timeout=0.1, loop=loop)
        self.down = False
        if self.on_change is not None:
            self.on_change(bus)

    def _close_bus(self) -> None:
        if self.notifier is not None:
            with contextlib.suppress(Exception):
                self.notifier.stop(timeout=0.2)
            self.notifier = None
        if self.bus is not None:
            with contextlib.suppress(Exception):
                self.bus.shutdown()
            self.bus = None

    def fail(self, exc: BaseException) -> None:
        """The bus failed (receive or send error): close it and reconnect in the background (not once closing)."""
        if self.down or self._closing:
            return
        log.warning("CAN bus failed: %s; reconnecting", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        self.down = True
        self._close_bus()
        if self.on_change is not None:
            self.on_change(None)
        loop = asyncio.get_running_loop()
        if self._reconnect_task is None or self._reconnect_task.done():
            self._reconnect_task = loop.create_task(self._reconnect(loop), name="trfcd-reconnect")

    async def _reconnect(self, loop: asyncio.AbstractEventLoop) -> None:
        delay = self.initial_s
        failed = 0
        while self.down:
            await asyncio.sleep(delay)
            try:
                self.open(loop)
            except Exception as exc:  # InterfaceError and anything the interface raises
                failed += 1
                if failed == 1:  # once per outage: the attempts go on every reconnect_max_s at most
                    log.warning("CAN bus still down: %s; retrying with backoff up to %.1f s", exc, self.max_s)
                delay = min(delay * 2, self.max_s)
                continue
            self.health.reconnects += 1
            after = f", after {failed} failed attempts" if failed else ""
            log.warning("CAN bus reopened (reconnect %d%s)", self.health.reconnects, after)

    async def close(self) -> None:
        self._closing = True
        if self._reconnect_task is not None:
            self._reconnect_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._reconnect_task
        self.down = True
        self._close_bus()
