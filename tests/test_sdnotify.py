"""sd_notify against a real unix datagram socket, on the filesystem and in the abstract namespace."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from trfcd.io.sdnotify import SdNotifier


def _recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


@pytest.fixture
def fs_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield path, sock
    sock.close()


@pytest.fixture
def abstract_socket():
    name = f"trfcd-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(2.0)
    yield "@" + name, sock
    sock.close()


def test_filesystem_socket_sequence(fs_socket):
    path, sock = fs_socket
    n = SdNotifier.from_env({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready()
    assert _recv(sock) == "READY=1"
    assert n.watchdog()
    assert _recv(sock) == "WATCHDOG=1"
    assert n.status("cycles=12 stale=0\nsecond line")
    assert _recv(sock) == "STATUS=cycles=12 stale=0 second line"  # a newline would start a new field
    assert n.stopping()
    assert _recv(sock) == "STOPPING=1"
    assert n.sent == 4
    n.close()


def test_abstract_socket(abstract_socket):
    name, sock = abstract_socket
    with SdNotifier.from_env({"NOTIFY_SOCKET": name}) as n:
        assert n.ready(status="bus open")
        assert _recv(sock).split("\n") == ["READY=1", "STATUS=bus open"]
        assert n.notify(errno=5, status="x")
        assert _recv(sock).split("\n") == ["ERRNO=5", "STATUS=x"]


def test_noop_without_socket():
    n = SdNotifier.from_env({})
    assert not n.enabled
    assert n.ready() is False
    assert n.watchdog() is False
    assert n.watchdog_interval_s is None


def test_unreachable_socket_never_raises(tmp_path, caplog):
    n = SdNotifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "missing.sock")})
    assert n.enabled
    assert n.ready() is False
    assert n.watchdog() is False
    warnings = [r for r in caplog.records if "sd_notify" in r.getMessage()]
    assert len(warnings) == 1  # logged once, not per call


def test_bad_notify_socket_value_disables():
    n = SdNotifier.from_env({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled
    assert n.ready() is False


def test_watchdog_interval():
    pid = str(os.getpid())
    assert SdNotifier.from_env({"WATCHDOG_USEC": "10000000"}).watchdog_interval_s == pytest.approx(5.0)
    assert SdNotifier.from_env({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": pid}).watchdog_interval_s == 2.0
    # meant for another process (e.g. a parent shell that execs us later): not ours
    assert SdNotifier.from_env({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}).watchdog_interval_s is None
    assert SdNotifier.from_env({"WATCHDOG_USEC": "0"}).watchdog_interval_s is None
    assert SdNotifier.from_env({"WATCHDOG_USEC": "garbage"}).watchdog_interval_s is None


def test_unset_environment(monkeypatch, fs_socket):
    path, sock = fs_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    n = SdNotifier.from_env(unset=True)
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
    assert n.watchdog_interval_s == 1.0
    assert n.watchdog()
    assert _recv(sock) == "WATCHDOG=1"
