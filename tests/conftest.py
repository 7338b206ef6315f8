"""Shared fixtures: a real mosquitto broker on 127.0.0.1 (skipped with a reason when the binary is missing)."""

from __future__ import annotations

import contextlib
import os
import pwd
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

MOSQUITTO_HINT = "mosquitto not installed (apt-get install mosquitto; `make deb` and .ci/run install it)"


def find_mosquitto() -> str | None:
    """The mosquitto binary; Debian installs it in /usr/sbin, which a non-root PATH may lack."""
    return shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/usr/local/sbin")


def stop_process(proc: subprocess.Popen | None, grace_s: float = 5.0) -> None:
    """Terminate a test's child process, killing it if it does not exit within grace_s."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MosquittoBroker:
    """A mosquitto process on 127.0.0.1:port with a generated config; stop() / start() keep the port."""

    host = "127.0.0.1"

    def __init__(self, binary: str, workdir: Path, *, extra_conf: str = "", port: int | None = None) -> None:
        self.binary = binary
        self.workdir = workdir
        self.port = port or free_port()
        self.conf = workdir / "mosquitto.conf"
        self.logfile = workdir / "mosquitto.log"
        self.extra_conf = extra_conf
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"mqtt://{self.host}:{self.port}"

    def _write_conf(self) -> None:
        lines = [
            "per_listener_settings false",
            f"listener {self.port} {self.host}",
            "persistence false",
            # as root, mosquitto would drop to user `mosquitto`, which cannot read pytest's 0700 temp dirs
            f"user {pwd.getpwuid(os.geteuid()).pw_name}",
            "log_dest stderr",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "log_type information",
            "connection_messages true",
        ]
        if "allow_anonymous" not in self.extra_conf and "password_file" not in self.extra_conf:
            lines.append("allow_anonymous true")
        self.conf.write_text("\n".join(lines) + "\n" + self.extra_conf + "\n")

    def start(self, timeout_s: float = 5.0) -> None:
        self._write_conf()
        log = self.logfile.open("ab")
        self.proc = subprocess.Popen([self.binary, "-c", str(self.conf)], stdout=log, stderr=log, cwd=self.workdir)
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited {self.proc.returncode}: {self.log_text()[-2000:]}")
            with contextlib.suppress(OSError), socket.create_connection((self.host, self.port), timeout=0.2):
                return
            time.sleep(0.02)
        raise RuntimeError(f"mosquitto did not listen on {self.host}:{self.port}: {self.log_text()[-2000:]}")

    def stop(self) -> None:
        stop_process(self.proc)
        self.proc = None

    def log_text(self) -> str:
        return self.logfile.read_text(errors="replace") if self.logfile.exists() else ""


@pytest.fixture
def mosquitto_bin() -> str:
    binary = find_mosquitto()
    if binary is None:
        pytest.skip(MOSQUITTO_HINT)
    return binary


@pytest.fixture
def broker(mosquitto_bin, tmp_path):
    """A fresh anonymous broker on a free port for one test."""
    b = MosquittoBroker(mosquitto_bin, tmp_path)
    b.start()
    yield b
    b.stop()


@pytest.fixture
def make_broker(mosquitto_bin, tmp_path):
    """Factory for brokers with extra config (passwords, TLS listeners); all stopped at the end."""
    made: list[MosquittoBroker] = []

    def factory(extra_conf: str = "", name: str = "b") -> MosquittoBroker:
        workdir = tmp_path / f"broker-{name}-{len(made)}"
        workdir.mkdir()
        b = MosquittoBroker(mosquitto_bin, workdir, extra_conf=extra_conf)
        made.append(b)
        b.start()
        return b

    yield factory
    for b in made:
        b.stop()


@pytest.fixture
def clean_mqtt_env(monkeypatch):
    """No TRFCD_MQTT_* / CREDENTIALS_DIRECTORY from the caller's environment leaks into a test."""
    for key in list(os.environ):
        if key.startswith("TRFCD_MQTT_") or key == "CREDENTIALS_DIRECTORY":
            monkeypatch.delenv(key)


@pytest.fixture
def ops(tmp_path):
    """CAN server + output listener + sd_notify socket; torn down whatever happens."""
    pytest.importorskip("can_remote", reason="python-can-remote not installed (the cross-process CAN transport)")
    import importlib.util

    if importlib.util.find_spec("trfcd.estimation.pipeline") is None:  # until the estimator lands
        pytest.skip("trfcd.estimation.pipeline not there yet: the daemon cannot start")
    from tests.opsharness import DaemonProcess, Listener, NotifySocket, RemoteCanServer

    server = RemoteCanServer(tmp_path)
    listener = Listener(server)
    listener.start()
    notify = NotifySocket()
    made: list[DaemonProcess] = []

    class Ops:
        def __init__(self) -> None:
            self.server, self.listener, self.notify, self.tmp = server, listener, notify, tmp_path

        def daemon(self, **kw) -> DaemonProcess:
            d = DaemonProcess(tmp_path, server, notify=notify, **kw)
            made.append(d)
            return d

    yield Ops()
    for d in made:
        d.kill()
    listener.close()
    notify.close()
    server.stop()
