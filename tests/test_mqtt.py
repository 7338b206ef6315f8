"""MQTT publisher against a real mosquitto broker on 127.0.0.1 (URL/credential resolution tested without one)."""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tests.opsharness import LATE_SHARE_MAX, Feeder, Subscriber, check_mu_message, retained
from trfcd.config import MqttConfig
from trfcd.errors import ConfigError
from trfcd.estimation.types import Estimate
from trfcd.io.mqtt import MqttPublisher, MqttSettings, estimate_payload, parse_mqtt_url

pytestmark = pytest.mark.usefixtures("clean_mqtt_env")


def make_estimate(t: float, mu: float = 0.8) -> Estimate:
    z = np.zeros(4)
    return Estimate(
        t=t,
        mu=np.array([mu, mu + 0.01, mu + 0.02, np.nan]),
        status=np.array([1, 2, 3, 4]),
        confidence=np.array([0.9, 0.5, 0.0, 0.0]),
        mu_tdnn=np.full(4, mu),
        mu_nls=np.array([mu - 0.01, np.nan, mu, mu]),
        nls_residual=z.copy(),
        fx=z.copy(),
        fy=z.copy(),
        fz=z.copy(),
        alpha=z.copy(),
        fy_fz=z.copy(),
    )


def settings_for(url: str, **cfg) -> MqttSettings:
    cfg.setdefault("reconnect_initial_s", 0.05)
    cfg.setdefault("reconnect_max_s", 0.2)
    s = MqttSettings.resolve(MqttConfig(**cfg), url, environ={})
    assert s is not None
    return s


# ---------------------------------------------------------------- URL and credentials (no broker)


def test_parse_url_defaults_and_forms():
    u = parse_mqtt_url("mqtt://broker.local")
    assert (u.tls, u.host, u.port, u.username, u.prefix) == (False, "broker.local", 1883, None, "trfcd")
    u = parse_mqtt_url("mqtts://car42@10.0.0.5:8884/fleet/car42/")
    assert (u.tls, u.host, u.port, u.username, u.prefix) == (True, "10.0.0.5", 8884, "car42", "fleet/car42")
    assert parse_mqtt_url("mqtts://h").port == 8883
    assert parse_mqtt_url("mqtt://[::1]:1999/x").host == "::1"
    assert parse_mqtt_url("mqtt://us%40er@h").username == "us@er"


@pytest.mark.parametrize(
    ("url", "fragment"),
    [
        ("mqtt://user:secret@host", "must not contain a password"),
        ("http://host", "mqtt:// or mqtts://"),
        ("mqtt://host?x=1", "no query"),
        ("mqtt:///prefix", "no host"),
        ("mqtt://host:99999", "bad MQTT URL"),
        ("mqtt://host/a/+/b", "must not contain"),
    ],
)
def test_parse_url_rejects(url, fragment):
    with pytest.raises(ConfigError, match="--mqtt") as exc:
        parse_mqtt_url(url)
    assert fragment in str(exc.value)
    assert "secret" not in str(exc.value)  # never echo a password


def test_resolve_off_without_url():
    assert MqttSettings.resolve(MqttConfig(), None, environ={}) is None


def test_resolve_url_precedence_and_config_errors(tmp_path):
    cfg = MqttConfig(url="mqtt://from-config/p1")
    assert MqttSettings.resolve(cfg, None, environ={}).url.host == "from-config"
    assert MqttSettings.resolve(cfg, "mqtt://from-cli/p2", environ={}).url.prefix == "p2"
    with pytest.raises(ConfigError, match=r"trfcd\.toml: mqtt\.url: .*password"):
        MqttSettings.resolve(MqttConfig(url="mqtt://u:pw@h"), None, config_file=tmp_path / "trfcd.toml", environ={})


def test_password_sources(tmp_path):
    (tmp_path / "pw.txt").write_text("from-file\n")
    (tmp_path / "creds").mkdir()
    (tmp_path / "creds" / "mqtt-password").write_text("from-credential")
    conf = tmp_path / "trfcd.toml"
    url = "mqtt://car@h"
    env_pw = {"TRFCD_MQTT_PASSWORD": "from-env"}
    assert MqttSettings.resolve(MqttConfig(), url, environ=env_pw).password == "from-env"
    env_file = {"TRFCD_MQTT_PASSWORD_FILE": str(tmp_path / "pw.txt")}
    assert MqttSettings.resolve(MqttConfig(), url, environ=env_file).password == "from-file"
    # relative to the config file's folder
    cfg = MqttConfig(password_file="pw.txt")
    assert MqttSettings.resolve(cfg, url, config_file=conf, environ={}).password == "from-file"
    assert MqttSettings.resolve(MqttConfig(password="inline"), url, environ={}).password == "inline"
    creds = {"CREDENTIALS_DIRECTORY": str(tmp_path / "creds")}
    assert MqttSettings.resolve(MqttConfig(), url, environ=creds).password == "from-credential"
    assert MqttSettings.resolve(MqttConfig(), url, environ={}).password is None
    with pytest.raises(ConfigError, match=r"trfcd\.toml: mqtt\.password_file: file not found"):
        MqttSettings.resolve(MqttConfig(password_file="nope.txt"), url, config_file=conf, environ={})
    with pytest.raises(ConfigError, match="TRFCD_MQTT_PASSWORD_FILE: file not found"):
        MqttSettings.resolve(MqttConfig(), url, environ={"TRFCD_MQTT_PASSWORD_FILE": "/nonexistent/pw"})
    with pytest.raises(ConfigError, match="no user name"):
        MqttSettings.resolve(MqttConfig(), "mqtt://h", environ=env_pw)


def test_tls_file_errors(tmp_path):
    conf = tmp_path / "trfcd.toml"
    with pytest.raises(ConfigError, match=r"trfcd\.toml: mqtt\.ca_file: file not found"):
        MqttSettings.resolve(MqttConfig(ca_file="ca.pem"), "mqtts://h", config_file=conf, environ={})
    with pytest.raises(ConfigError, match="TRFCD_MQTT_CA_FILE: file not found"):
        MqttSettings.resolve(MqttConfig(), "mqtts://h", environ={"TRFCD_MQTT_CA_FILE": "/nonexistent.pem"})
    (tmp_path / "ca.pem").write_text("not a certificate")
    with pytest.raises(ConfigError, match=r"mqtt\.ca_file: cannot load CA"):
        MqttSettings.resolve(MqttConfig(ca_file="ca.pem"), "mqtts://h", config_file=conf, environ={})
    with pytest.raises(ConfigError, match="use mqtts://"):
        MqttSettings.resolve(MqttConfig(ca_file="ca.pem"), "mqtt://h", config_file=conf, environ={})
    s = MqttSettings.resolve(MqttConfig(), "mqtts://h", environ={})  # system CAs
    assert s.tls_context is not None and s.tls_context.check_hostname


def test_payload_shape():
    p = estimate_payload(make_estimate(1700000000.25, 0.8))
    assert p["time"] == 1700000000.25
    assert p["fl"] == {"mu": 0.8, "status": "TDNN", "confidence": 0.9, "mu_nls": 0.79}
    assert p["fr"]["status"] == "NLS_FALLBACK" and p["fr"]["mu_nls"] is None
    assert p["rl"]["status"] == "HOLD_LOW_EXCITATION"
    assert p["rr"] == {"mu": None, "status": "STALE_INPUT", "confidence": 0.0, "mu_nls": 0.8}
    json.dumps(p, allow_nan=False)  # strict JSON: no NaN


def test_health_goes_out_at_health_rate_hz():
    """The sink offers the health counters whenever they are due, so health_rate_hz above 2 Hz is kept (it used to
    offer them every 50th estimate: 2 Hz at 100 Hz at most)."""
    from trfcd.io.health import Health
    from trfcd.io.outputs import MqttSink

    pub = MqttPublisher(settings_for("mqtt://127.0.0.1:1", queue_size=10_000, rate_hz=100, health_rate_hz=10))
    sink = MqttSink(pub, Health())
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < 1.0:
        sink.on_estimate(make_estimate(1700000000.0 + k * 0.01), None)
        k += 1
        time.sleep(0.01)
    n_health = sum(1 for topic, _ in pub._queue if topic == pub.topic_health)
    assert 8 <= n_health <= 11  # 10 Hz over 1 s of wall clock


async def test_queue_bounded_drop_oldest_without_broker():
    # nothing listens on this port: submit must still be instant and bounded
    from tests.conftest import free_port

    pub = MqttPublisher(settings_for(f"mqtt://127.0.0.1:{free_port()}", queue_size=5, rate_hz=100))
    pub.start()
    for k in range(50):
        assert pub.submit(make_estimate(1700000000.0 + k * 0.01))
    assert len(pub._queue) == 5 and pub.drops == 45
    newest = json.loads(pub._queue[-1][1])["time"]
    oldest = json.loads(pub._queue[0][1])["time"]
    assert newest == pytest.approx(1700000000.49) and oldest == pytest.approx(1700000000.45)
    await asyncio.sleep(0.3)
    assert not pub.connected and pub.connect_failures >= 2  # retried with backoff
    t0 = time.monotonic()
    await pub.stop()
    assert time.monotonic() - t0 < 0.6


# ---------------------------------------------------------------- against mosquitto


async def test_publishes_mu_status_health(broker):
    async with Subscriber(broker.port) as sub:
        pub = MqttPublisher(settings_for(broker.url))  # default 10 Hz of bus time
        pub.start()
        await sub.wait_for(lambda: sub.on("status") == [b"online"])
        t0 = 1700000000.0
        queued = sum(pub.submit(make_estimate(t0 + k * 0.01, 0.5 + k * 1e-3)) for k in range(100))  # 1 s at 100 Hz
        assert queued == 10
        assert pub.submit_health({"cycles": 100, "stale_inputs": 2, "bad_frames": 1}, force=True)
        await sub.wait_for(lambda: len(sub.on("mu")) == 10 and sub.on("health"))
        mus = [json.loads(p) for p in sub.on("mu")]
        times = [m["time"] for m in mus]
        assert np.allclose(np.diff(times), 0.1, atol=1e-6)  # 10 Hz of bus time
        assert mus[3]["fl"]["mu"] == pytest.approx(0.53, abs=1e-4)
        assert set(mus[0]) == {"time", "fl", "fr", "rl", "rr"}
        health = json.loads(sub.on("health")[0])
        assert health["cycles"] == 100 and health["stale_inputs"] == 2 and health["bad_frames"] == 1
        assert health["mqtt_queue_drops"] == 0 and health["mqtt_reconnects"] == 0 and health["mqtt_connected"]
        await pub.stop()
        await sub.wait_for(lambda: sub.on("status")[-1:] == [b"offline"])
    assert await retained(broker.port, "trfcd/status") == b"offline"


async def test_status_retained_online(broker):
    pub = MqttPublisher(settings_for(broker.url + "/car7"))
    pub.start()
    try:
        for _ in range(200):
            if pub.connected:
                break
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        assert await retained(broker.port, "car7/status") == b"online"
    finally:
        await pub.stop()
    assert await retained(broker.port, "car7/status") == b"offline"


def test_last_will_on_sigkill(broker, tmp_path):
    """A publisher process killed with SIGKILL: the broker publishes the retained will `offline`."""
    script = tmp_path / "pub.py"
    script.write_text(
        textwrap.dedent(f"""
        import asyncio, sys
        from trfcd.config import MqttConfig
        from trfcd.io.mqtt import MqttPublisher, MqttSettings

        async def main():
            pub = MqttPublisher(MqttSettings.resolve(MqttConfig(keepalive_s=5), {broker.url!r}, environ={{}}))
            pub.start()
            while not pub.connected:
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.1)
            print("connected", flush=True)
            await asyncio.sleep(60)

        asyncio.run(main())
        """)
    )
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "connected"

        async def check():
            assert await retained(broker.port, "trfcd/status") == b"online"
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
            # the broker sees the TCP reset at once and publishes the will (retained)
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                if await retained(broker.port, "trfcd/status", timeout_s=0.5) == b"offline":
                    return
                await asyncio.sleep(0.05)
            raise AssertionError("no offline will after SIGKILL")

        asyncio.run(check())
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


async def test_broker_restart_reconnects_and_resumes(broker, caplog):
    caplog.set_level(logging.INFO, logger="trfcd.io.mqtt")
    pub = MqttPublisher(settings_for(broker.url, queue_size=20))
    pub.start()
    t = 1700000000.0
    for _ in range(300):
        if pub.connected:
            break
        await asyncio.sleep(0.01)
    assert pub.connected
    broker.stop()
    # while the broker is down, the 100 Hz caller keeps submitting; nothing blocks, the queue stays bounded
    for k in range(2000):
        pub.submit(make_estimate(t))
        t += 0.01
        await asyncio.sleep(0.002)
        if k >= 100 and not pub.connected:  # a loaded machine can take longer to notice the loss
            break
    assert not pub.connected
    assert len(pub._queue) <= 20
    broker.start()
    async with Subscriber(broker.port) as sub:
        for _ in range(200):
            pub.submit(make_estimate(t))
            t += 0.01
            await asyncio.sleep(0.005)
            if sub.on("mu") and pub.reconnects:
                break
        await sub.wait_for(lambda: len(sub.on("mu")) >= 1)
    assert pub.reconnects == 1
    lost = [r for r in caplog.records if "lost" in r.getMessage()]
    back = [r for r in caplog.records if "reconnected" in r.getMessage()]
    assert len(lost) == 1 and len(back) == 1  # each state change logged once, not per attempt
    await pub.stop()


async def test_starts_before_broker(mosquitto_bin, tmp_path, caplog):
    """The broker comes up after trfcd: failures are logged once, then the newest queued messages go out."""
    from tests.conftest import MosquittoBroker

    caplog.set_level(logging.DEBUG, logger="trfcd.io.mqtt")
    b = MosquittoBroker(mosquitto_bin, tmp_path)
    pub = MqttPublisher(settings_for(b.url, queue_size=3))
    pub.start()
    for k in range(10):
        pub.submit(make_estimate(1700000000.0 + k * 0.1))
    await asyncio.sleep(0.3)
    assert pub.connect_failures >= 2
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING and "unreachable" in r.getMessage()]
    assert len(warnings) == 1
    b.start()
    try:
        async with Subscriber(b.port) as sub:
            await sub.wait_for(lambda: pub.connected, timeout_s=5)
            await pub.stop()
            await sub.wait_for(lambda: sub.on("status")[-1:] == [b"offline"])
        # the subscriber may have joined after some were published; the queue kept only the newest 3
        assert pub.drops == 7 and pub.published >= 3
    finally:
        b.stop()


async def test_password_auth(make_broker, tmp_path):
    passwd = shutil.which("mosquitto_passwd")
    if passwd is None:
        pytest.skip("mosquitto_passwd not installed")
    pwfile = tmp_path / "passwd"
    subprocess.run([passwd, "-c", "-b", str(pwfile), "car42", "s3cret"], check=True, capture_output=True)
    pwfile.chmod(0o600)
    b = make_broker(f"allow_anonymous false\npassword_file {pwfile}\n", name="auth")
    url = f"mqtt://car42@127.0.0.1:{b.port}"
    good = MqttSettings.resolve(MqttConfig(), url, environ={"TRFCD_MQTT_PASSWORD": "s3cret"})
    bad = MqttSettings.resolve(MqttConfig(reconnect_initial_s=0.05), url, environ={"TRFCD_MQTT_PASSWORD": "wrong"})
    p_good, p_bad = MqttPublisher(good), MqttPublisher(bad)
    p_good.start()
    p_bad.start()
    try:
        await asyncio.sleep(0.5)
        assert p_good.connected
        assert not p_bad.connected and p_bad.connect_failures >= 1
        kw = {"username": "car42", "password": "s3cret"}
        assert await retained(b.port, "trfcd/status", **kw) == b"online"
    finally:
        await p_good.stop()
        await p_bad.stop()


def _make_tls_files(d: Path) -> None:
    """A throwaway CA and a server certificate for 127.0.0.1 (openssl CLI)."""

    def ossl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    ossl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", "ca.key")
    ossl("req", "-x509", "-new", "-key", "ca.key", "-subj", "/CN=trfcd test CA", "-days", "2", "-out", "ca.pem")
    ossl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", "server.key")
    ossl("req", "-new", "-key", "server.key", "-subj", "/CN=127.0.0.1", "-out", "server.csr")
    (d / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    ossl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
         "-days", "2", "-extfile", "ext.cnf", "-out", "server.pem")  # fmt: skip


async def test_tls(make_broker, tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl CLI not installed (needed to make test certificates)")
    _make_tls_files(tmp_path)
    from tests.conftest import free_port

    tls_port = free_port()
    b = make_broker(
        f"listener {tls_port} 127.0.0.1\ncafile {tmp_path}/ca.pem\ncertfile {tmp_path}/server.pem\n"
        f"keyfile {tmp_path}/server.key\n",
        name="tls",
    )
    cfg = MqttConfig(ca_file=str(tmp_path / "ca.pem"), reconnect_initial_s=0.05)
    s = MqttSettings.resolve(cfg, f"mqtts://127.0.0.1:{tls_port}/sec", environ={})
    pub = MqttPublisher(s)
    async with Subscriber(b.port, prefix="sec") as sub:  # plain listener of the same broker
        pub.start()
        await sub.wait_for(lambda: sub.on("status") == [b"online"])
        pub.submit(make_estimate(1700000000.0))
        await sub.wait_for(lambda: len(sub.on("mu")) == 1)
        await pub.stop()
    # without our CA, verification fails: never connected
    s2 = MqttSettings.resolve(MqttConfig(reconnect_initial_s=0.05), f"mqtts://127.0.0.1:{tls_port}", environ={})
    pub2 = MqttPublisher(s2)
    pub2.start()
    await asyncio.sleep(0.3)
    assert not pub2.connected and pub2.connect_failures >= 1
    await pub2.stop()


# ---------------------------------------------------------------- the real daemon as an OS process
# (estimates on MQTT in a normal run: tests/test_signals.py::test_daemon_run_sdnotify_mqtt_sigterm)

READY_TIMEOUT_S = 20.0


async def _until(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def _ready(ops, d) -> None:
    try:
        await asyncio.to_thread(ops.notify.wait_for, "READY=1", READY_TIMEOUT_S)
    except AssertionError:
        raise AssertionError(f"daemon never READY; stderr:\n{d.stderr()[-3000:]}") from None


@pytest.mark.slow
async def test_daemon_survives_broker_outage(ops, broker):
    """Broker down 10 s mid-run: no CAN cycle lost, the loop never stalls (watchdog), MQTT resumes."""
    cfg = "[mqtt]\nqueue_size = 20\nreconnect_initial_s = 0.2\nreconnect_max_s = 1.0\n"
    d = ops.daemon(mqtt_url=broker.url + "/out", config_text=cfg)
    await _ready(ops, d)
    n = 1500  # 15 s at 100 Hz
    feeder = Feeder(ops.server, n_cycles=n)
    async with Subscriber(broker.port, prefix="out") as sub:
        feeder.start()
        await asyncio.sleep(2.0)
        assert len(sub.on("mu")) >= 15
    await asyncio.to_thread(broker.stop)
    t_down = time.monotonic()
    await asyncio.sleep(10.0)
    await asyncio.to_thread(broker.start)
    t_up = time.monotonic()
    async with Subscriber(broker.port, prefix="out") as sub:
        await _until(lambda: sub.on("status")[-1:] == [b"online"], 5, "online again")
        t_resumed = time.monotonic()
        await _until(lambda: len(sub.on("mu")) >= 5, 3, "mu after the outage")
        await asyncio.to_thread(feeder.join, 20)
        assert feeder.error is None and feeder.cycles_sent == n
        await asyncio.sleep(0.1)
        d.signal(signal.SIGTERM)
        assert await asyncio.to_thread(d.wait, 5) == 0
        await _until(lambda: sub.on("status")[-1:] == [b"offline"], 2, "offline")
    print(f"outage {t_up - t_down:.1f} s; MQTT online again {t_resumed - t_up:.2f} s after the broker restarted")
    assert t_resumed - t_up < 3.0  # backoff capped at 1 s
    health = json.loads(sub.on("health")[-1])
    # every fed cycle assembled and estimated (a feeder stall > 50 ms on a loaded machine lets the timer close one)
    assert health["cycles"] >= n and n - n // 100 <= health["cycles"] - health["timer_cycles"] <= n
    # none lost: no failed estimate and no frame given up. A late cycle (frames out > 10 ms after the closing frame,
    # on a 2-core machine running the broker, the feeder and the daemon) is still a cycle sent; it is counted apart.
    assert health["dropped_cycles"] == health["late_cycles"] and health["queue_drops"] == 0
    assert health["late_cycles"] <= LATE_SHARE_MAX * n
    assert health["mqtt_reconnects"] >= 1
    assert health["mqtt_queue_drops"] >= 50  # ~100 mu messages did not fit the 20-slot queue
    for arb in (0x300, 0x301, 0x302, 0x303):  # CAN output was never interrupted
        assert len(ops.listener.of(arb)) == health["cycles"]
    watchdogs = [t for t, lines in ops.notify.messages if "WATCHDOG=1" in lines]
    during = [t for t in watchdogs if t_down <= t <= t_up]
    assert len(during) >= 40  # 0.2 s interval over 10 s
    assert max(b - a for a, b in itertools.pairwise(watchdogs)) < 0.4
    mus = [json.loads(p) for p in sub.on("mu")]
    for m in mus:
        check_mu_message(m)
    stderr = d.stderr()
    assert stderr.count("MQTT connection to") == 1 and "lost" in stderr  # logged once, not per retry
    assert stderr.count("MQTT reconnected") == 1
    assert "unreachable" not in stderr  # the failed attempts while down are not logged one by one


async def test_stalled_broker_never_blocks_the_caller():
    """A broker that accepts the connection, says CONNACK and then never answers (never PUBACKs, stops reading):
    submit() stays non-blocking, the queue stays bounded and counts its drops, the event loop keeps its 10 ms tick."""
    connected = asyncio.Event()
    release = asyncio.Event()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.read(1024)  # CONNECT
        writer.write(b"\x20\x02\x00\x00")  # CONNACK, session present 0, accepted
        await writer.drain()
        connected.set()
        await release.wait()  # then silence: no PUBACK, no reads
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    pub = MqttPublisher(settings_for(f"mqtt://127.0.0.1:{port}", queue_size=10, rate_hz=100))
    pub.start()
    try:
        await asyncio.wait_for(connected.wait(), 5)
        gaps: list[float] = []
        last = time.monotonic()
        t = 1700000000.0
        for _ in range(100):  # 1 s of the 100 Hz loop
            assert pub.submit(make_estimate(t))
            t += 0.01
            await asyncio.sleep(0.01)
            now = time.monotonic()
            gaps.append(now - last)
            last = now
        assert len(pub._queue) == 10 and pub.drops == 90
        assert pub.published == 0  # stuck behind the unacknowledged `online`
        assert max(gaps) < 0.1  # the loop never waited for the broker
        t0 = time.monotonic()
        await pub.stop(timeout_s=0.5)
        assert time.monotonic() - t0 < 0.7  # stop is bounded even against a broker that never answers
    finally:
        release.set()
        server.close()
        await server.wait_closed()
