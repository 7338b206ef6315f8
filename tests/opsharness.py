"""Cross-process harness for the ops integration tests: the real `trfcd` daemon as an OS process.

Transport: a python-can-remote server (``python -m can_remote``) on 127.0.0.1 serving a python-can ``virtual``
channel; the daemon, a feeder (synthetic trfcd.dbc input frames paced at 100 Hz, see tests/busgen.py) and a
listener (the TRFC_* output frames) are its clients. The feeder's frames keep their bus timestamps
(preserve_timestamps), as a real bus's receive stamps would be. sd_notify goes to an abstract unix datagram socket
that the test binds and reads.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import aiomqtt
import can

from tests.busgen import FrameGen
from tests.conftest import free_port, stop_process
from trfcd.estimation.types import Status

TRFC_IDS = (0x300, 0x301, 0x302, 0x303)
TRFC_STATUS_ID = 0x310
# A late cycle (frame in -> frames out > 10 ms) is still a cycle sent; the ops tests bound them only loosely. A
# loaded 2-core VM makes a few all along a run, with no fault in the daemon: 2-4 % in the runs of stop 19 (32-62
# of 1500 in the MQTT outage test, before the outage as much as during it; 3 of 200 in the SIGTERM test), where
# stop 18's runs had fewer than 1 %. A loop that blocked on a retry would make whole runs of cycles late; the
# watchdog gaps bound any single stall. The cycle latency itself is measured by `trfcd bench`.
LATE_SHARE_MAX = 0.10
LAUNCHER = [sys.executable, "-m", "trfcd"]


def wait_port(host: str, port: int, proc: subprocess.Popen | None = None, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"process exited {proc.returncode} before listening on {port}")
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return
        time.sleep(0.02)
    raise RuntimeError(f"nothing listens on {host}:{port}")


class RemoteCanServer:
    """python-can-remote on 127.0.0.1:port serving virtual channel `channel`."""

    def __init__(self, workdir: Path, channel: str = "trfcd-ops") -> None:
        self.port = free_port()
        self.channel = channel
        self.log = workdir / "can_remote.log"
        cmd = [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", channel, "-H", "127.0.0.1"]
        with self.log.open("wb") as fh:
            self.proc = subprocess.Popen([*cmd, "-p", str(self.port)], stdout=fh, stderr=fh)
        wait_port("127.0.0.1", self.port, self.proc)

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/"

    def bus(self, **kwargs) -> can.BusABC:
        return can.Bus(interface="remote", channel=self.url, **kwargs)

    def stop(self) -> None:
        stop_process(self.proc)


class Feeder(threading.Thread):
    """Sends whole input cycles at 100 Hz of wall time; `cycles_sent` counts them. Stops after `n_cycles`."""

    def __init__(self, server: RemoteCanServer, n_cycles: int, t0: float | None = None) -> None:
        super().__init__(daemon=True, name="feeder")
        # filter that matches nothing we send: the feeder never has to read the daemon's output
        self.bus = server.bus(preserve_timestamps=True, can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF}])
        self.gen = FrameGen(t0=time.time() if t0 is None else t0)
        self.n_cycles = n_cycles
        self.cycles_sent = 0
        self.stop_event = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            start = time.monotonic()
            for k in range(self.n_cycles):
                if self.stop_event.is_set():
                    break
                delay = start + k * 0.01 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                for msg in self.gen.cycle(k):
                    self.bus.send(msg)
                self.cycles_sent += 1
        except BaseException as exc:  # surfaced by the test
            self.error = exc
        finally:
            self.bus.shutdown()


class Listener(threading.Thread):
    """Collects TRFC_* output frames: (arbitration_id, data, receive wall time)."""

    def __init__(self, server: RemoteCanServer) -> None:
        super().__init__(daemon=True, name="listener")
        self.bus = server.bus(can_filters=[{"can_id": 0x300, "can_mask": 0x7E0}])  # 0x300..0x31F
        self.frames: list[tuple[int, bytes, float]] = []
        self.stop_event = threading.Event()

    def run(self) -> None:
        try:
            while not self.stop_event.is_set():
                msg = self.bus.recv(0.1)
                if msg is not None:
                    self.frames.append((msg.arbitration_id, bytes(msg.data), time.monotonic()))
        finally:
            self.bus.shutdown()

    def of(self, arb_id: int) -> list[bytes]:
        return [d for i, d, _ in self.frames if i == arb_id]

    def close(self) -> None:
        self.stop_event.set()
        self.join(5)


class NotifySocket:
    """An abstract unix datagram socket collecting sd_notify datagrams as (monotonic time, [lines])."""

    def __init__(self) -> None:
        self.name = f"@trfcd-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + self.name[1:].encode())
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, list[str]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="notify")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode().split("\n")))

    def fields(self) -> list[str]:
        """All KEY=VALUE lines received, in order."""
        return [line for _, lines in self.messages for line in lines]

    def first(self, prefix: str) -> float | None:
        return next((t for t, lines in self.messages if any(ln.startswith(prefix) for ln in lines)), None)

    def wait_for(self, prefix: str, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            t = self.first(prefix)
            if t is not None:
                return t
            time.sleep(0.01)
        raise AssertionError(f"no {prefix!r} within {timeout_s} s; got {self.fields()}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


class DaemonProcess:
    """`python -m trfcd` on the remote CAN server, with NOTIFY_SOCKET / WATCHDOG_USEC set like systemd does."""

    def __init__(
        self,
        workdir: Path,
        server: RemoteCanServer,
        *,
        mqtt_url: str | None = None,
        notify: NotifySocket | None = None,
        watchdog_usec: int = 400_000,
        config_text: str = "",
        extra_args: tuple[str, ...] = (),
    ) -> None:
        self.config = workdir / "trfcd.toml"
        self.config.write_text(config_text)
        self.stderr_path = workdir / "trfcd.stderr"
        args = [*LAUNCHER, "--interface", "remote", "--channel", server.url]
        args += ["--config", str(self.config), *extra_args]
        if mqtt_url:
            args += ["--mqtt", mqtt_url]
        env = {k: v for k, v in os.environ.items() if not k.startswith(("TRFCD_MQTT_", "NOTIFY_", "WATCHDOG_"))}
        env.pop("CAN_INTERFACE", None)
        env.pop("CAN_CHANNEL", None)
        if notify is not None:
            env["NOTIFY_SOCKET"] = notify.name
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        with self.stderr_path.open("wb") as err:
            self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err, env=env)

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def signal(self, sig: signal.Signals) -> None:
        self.proc.send_signal(sig)

    def wait(self, timeout_s: float) -> int:
        return self.proc.wait(timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


# ---------------------------------------------------------------- MQTT observers


class Subscriber:
    """Collects (topic, payload, retain) from `<prefix>/#` in the background."""

    def __init__(self, port: int, prefix: str = "trfcd", **kw) -> None:
        self.port, self.prefix, self.kw = port, prefix, kw
        self.messages: list[tuple[str, bytes, bool]] = []
        self._task: asyncio.Task | None = None
        self._ready = asyncio.Event()

    async def __aenter__(self) -> Subscriber:
        self._task = asyncio.create_task(self._run())
        await asyncio.wait_for(self._ready.wait(), 5)
        return self

    async def __aexit__(self, *exc) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task

    async def _run(self) -> None:
        async with aiomqtt.Client("127.0.0.1", self.port, **self.kw) as c:
            await c.subscribe(f"{self.prefix}/#", qos=1)
            self._ready.set()
            async for m in c.messages:
                self.messages.append((str(m.topic), bytes(m.payload), bool(m.retain)))

    def on(self, topic: str) -> list[bytes]:
        return [p for t, p, _ in self.messages if t == f"{self.prefix}/{topic}"]

    async def wait_for(self, cond, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out; got {self.messages[-5:]}")
            await asyncio.sleep(0.01)


async def retained(port: int, topic: str, timeout_s: float = 3.0, **kw) -> bytes | None:
    """The retained payload of `topic`, as a new subscriber sees it."""
    async with aiomqtt.Client("127.0.0.1", port, **kw) as c:
        await c.subscribe(topic, qos=1)
        try:
            async with asyncio.timeout(timeout_s):
                async for m in c.messages:
                    if m.retain:
                        return bytes(m.payload)
        except TimeoutError:
            return None
    return None


def check_mu_message(m: dict) -> None:
    """One <prefix>/mu JSON object has the documented shape and physically sensible values."""
    assert set(m) == {"time", "fl", "fr", "rl", "rr"}
    for w in ("fl", "fr", "rl", "rr"):
        assert set(m[w]) == {"mu", "status", "confidence", "mu_nls"}
        assert m[w]["status"] in {s.name for s in Status}
        assert m[w]["mu"] is None or 0.0 <= m[w]["mu"] <= 2.0
        assert m[w]["confidence"] is None or 0.0 <= m[w]["confidence"] <= 1.0
