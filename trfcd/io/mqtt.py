"""MQTT publishing of the estimates (aiomqtt), decoupled from the 100 Hz loop by a bounded drop-oldest queue.

Topics (``<prefix>`` defaults to ``trfcd``):
- ``<prefix>/mu``: one JSON object per publish, at ``rate_hz`` per second of bus time (default 10 Hz):
  ``{"time": t_s, "fl": {"mu": .., "status": "TDNN", "confidence": .., "mu_nls": ..}, "fr": {..}, ...}``
  (non-finite numbers are ``null``).
- ``<prefix>/status``: retained ``online`` / ``offline``; the broker publishes the last will ``offline`` when the
  connection dies without a clean stop.
- ``<prefix>/health``: JSON counters from the daemon (cycles, stale inputs, bad frames, ...) plus this publisher's
  own ``mqtt_queue_drops``, ``mqtt_reconnects`` and ``mqtt_published``.

The caller (the estimation loop) only ever calls the synchronous, non-blocking ``submit(estimate)`` and
``submit_health(counters)``: they serialise and append to a deque and return. One asyncio task owns the connection,
drains the queue, and reconnects with exponential backoff. A broker that is down or slow therefore costs the loop
one dict/JSON build every 100 ms, and never delays estimation or CAN output; what does not fit is dropped oldest
first and counted.

Secrets never come from the command line: the URL carries at most a user name; the password, CA, client
certificate and key come from the config file ([mqtt]) or the environment (TRFCD_MQTT_PASSWORD,
TRFCD_MQTT_PASSWORD_FILE, TRFCD_MQTT_CA_FILE, TRFCD_MQTT_CERT_FILE, TRFCD_MQTT_KEY_FILE), or from a systemd
credential named ``mqtt-password`` (LoadCredential=, read from $CREDENTIALS_DIRECTORY).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import os
import random
import ssl
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import aiomqtt

from trfcd.config import MqttConfig
from trfcd.errors import ConfigError
from trfcd.estimation.types import WHEELS, Estimate, Status

log = logging.getLogger(__name__)

DEFAULT_PREFIX = "trfcd"
DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}
CREDENTIAL_NAME = "mqtt-password"  # systemd LoadCredential= name
CONNECT_TIMEOUT_S = 2.0  # TCP connect timeout to the broker


@dataclass(frozen=True)
class MqttUrl:
    """A parsed ``mqtt://[user@]host[:port][/prefix]`` (``mqtts://`` = TLS)."""

    tls: bool
    host: str
    port: int
    username: str | None
    prefix: str


def parse_mqtt_url(url: str, *, where: str = "--mqtt") -> MqttUrl:
    """Parse the broker URL; a password, query or fragment in it is rejected (ConfigError naming `where`)."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ConfigError(f"{where}: bad MQTT URL {url!r}: {exc}") from None
    scheme = parts.scheme.lower()
    if scheme not in DEFAULT_PORTS:
        raise ConfigError(f"{where}: MQTT URL must start with mqtt:// or mqtts://, got {url!r}")
    if parts.password is not None:
        raise ConfigError(
            f"{where}: the MQTT URL must not contain a password (it would show in the process list); "
            "use TRFCD_MQTT_PASSWORD, TRFCD_MQTT_PASSWORD_FILE or mqtt.password_file in the config file"
        )
    if parts.query or parts.fragment:
        raise ConfigError(f"{where}: MQTT URL takes no query or fragment, got {url!r}")
    if not parts.hostname:
        raise ConfigError(f"{where}: MQTT URL has no host: {url!r}")
    prefix = unquote(parts.path).strip("/") or DEFAULT_PREFIX
    if any(c in prefix for c in "+#\0") or "//" in prefix:
        raise ConfigError(f"{where}: MQTT topic prefix {prefix!r} must not contain '+', '#', NUL or empty levels")
    return MqttUrl(
        tls=scheme == "mqtts",
        host=parts.hostname,
        port=port if port is not None else DEFAULT_PORTS[scheme],
        username=unquote(parts.username) if parts.username else None,
        prefix=prefix,
    )


@dataclass(frozen=True)
class MqttSettings:
    """Everything the publisher needs, resolved from the URL, the [mqtt] config and the environment."""

    url: MqttUrl
    password: str | None = None
    tls_context: ssl.SSLContext | None = None
    client_id: str | None = None
    rate_hz: float = 10.0
    health_rate_hz: float = 1.0
    queue_size: int = 100
    keepalive_s: int = 30
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0

    @property
    def broker(self) -> str:
        """host:port, for log lines (no credentials)."""
        host = f"[{self.url.host}]" if ":" in self.url.host else self.url.host
        return f"{'mqtts' if self.url.tls else 'mqtt'}://{host}:{self.url.port}/{self.url.prefix}"

    @classmethod
    def resolve(
        cls,
        cfg: MqttConfig,
        url: str | None = None,
        *,
        config_file: str | Path | None = None,
        environ: Mapping[str, str] | None = None,
    ) -> MqttSettings | None:
        """Settings from the config section, `url` (--mqtt; wins over mqtt.url) and the environment.

        Returns None when no URL is configured (MQTT off). Relative file paths in the config are taken from the
        config file's folder. Errors name the config key or the environment variable.
        """
        env = os.environ if environ is None else environ
        cfile = str(config_file) if config_file is not None else "<config>"
        base = Path(config_file).parent if config_file is not None else None
        if url:
            parsed = parse_mqtt_url(url, where="--mqtt")
        elif cfg.url:
            parsed = parse_mqtt_url(cfg.url, where=f"{cfile}: mqtt.url")
        else:
            return None

        def cfg_path(key: str, value: str) -> tuple[Path, str]:
            path = Path(value).expanduser()
            if not path.is_absolute() and base is not None:
                path = base / path
            return path, f"{cfile}: mqtt.{key}"

        def pick(env_name: str, key: str) -> tuple[Path, str] | None:
            if env.get(env_name):
                return Path(env[env_name]), env_name
            value = getattr(cfg, key)
            return cfg_path(key, value) if value else None

        def read_secret(src: tuple[Path, str]) -> str:
            path, where = src
            try:
                return path.read_text().rstrip("\r\n")
            except FileNotFoundError:
                raise ConfigError(f"{where}: file not found: {path}") from None
            except OSError as exc:
                raise ConfigError(f"{where}: cannot read {path}: {exc.strerror or exc}") from None

        # password: environment, then the config file, then a systemd credential
        password: str | None = None
        if env.get("TRFCD_MQTT_PASSWORD"):
            password = env["TRFCD_MQTT_PASSWORD"]
        elif env.get("TRFCD_MQTT_PASSWORD_FILE"):
            password = read_secret((Path(env["TRFCD_MQTT_PASSWORD_FILE"]), "TRFCD_MQTT_PASSWORD_FILE"))
        elif cfg.password:
            password = cfg.password
        elif cfg.password_file:
            password = read_secret(cfg_path("password_file", cfg.password_file))
        elif env.get("CREDENTIALS_DIRECTORY"):
            cred = Path(env["CREDENTIALS_DIRECTORY"]) / CREDENTIAL_NAME
            if cred.is_file():
                password = read_secret((cred, "$CREDENTIALS_DIRECTORY"))
        if password is not None and parsed.username is None:
            raise ConfigError(
                "an MQTT password is configured but the URL has no user name (mqtt://USER@host...); "
                "MQTT sends a password only with a user name"
            )

        ca = pick("TRFCD_MQTT_CA_FILE", "ca_file")
        cert = pick("TRFCD_MQTT_CERT_FILE", "cert_file")
        key = pick("TRFCD_MQTT_KEY_FILE", "key_file")
        tls_context = None
        if parsed.tls:
            tls_context = _tls_context(ca, cert, key)
        elif ca or cert or key:
            src = (ca or cert or key)[1]  # type: ignore[index]
            raise ConfigError(f"{src}: TLS files are set but the MQTT URL is mqtt://; use mqtts:// for TLS")

        return cls(
            url=parsed,
            password=password,
            tls_context=tls_context,
            client_id=cfg.client_id or None,
            rate_hz=cfg.rate_hz,
            health_rate_hz=cfg.health_rate_hz,
            queue_size=cfg.queue_size,
            keepalive_s=cfg.keepalive_s,
            reconnect_initial_s=cfg.reconnect_initial_s,
            reconnect_max_s=cfg.reconnect_max_s,
        )


def _tls_context(
    ca: tuple[Path, str] | None, cert: tuple[Path, str] | None, key: tuple[Path, str] | None
) -> ssl.SSLContext:
    """A verifying client TLS context: the given CA (else the system's), and the client certificate if set."""
    for src in (ca, cert, key):
        if src is not None and not src[0].is_file():
            raise ConfigError(f"{src[1]}: file not found: {src[0]}")
    if key is not None and cert is None:
        raise ConfigError(f"{key[1]}: a client key needs a client certificate (cert_file / TRFCD_MQTT_CERT_FILE)")
    try:
        ctx = ssl.create_default_context(cafile=str(ca[0]) if ca else None)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(f"{ca[1] if ca else 'TLS'}: cannot load CA: {exc}") from None
    if cert is not None:
        try:
            ctx.load_cert_chain(str(cert[0]), str(key[0]) if key else None)
        except (ssl.SSLError, OSError) as exc:
            raise ConfigError(f"{cert[1]}: cannot load client certificate/key: {exc}") from None
    return ctx


def _num(x: float, digits: int = 4) -> float | None:
    x = float(x)
    return round(x, digits) if math.isfinite(x) else None


def estimate_payload(est: Estimate) -> dict[str, Any]:
    """The ``<prefix>/mu`` JSON object for one Estimate."""
    out: dict[str, Any] = {"time": round(float(est.t), 6)}
    for i, w in enumerate(WHEELS):
        try:
            status = Status(int(est.status[i])).name
        except ValueError:
            status = str(int(est.status[i]))
        out[w] = {
            "mu": _num(est.mu[i]),
            "status": status,
            "confidence": _num(est.confidence[i], 3),
            "mu_nls": _num(est.mu_nls[i]),
        }
    return out


class MqttPublisher:
    """Publishes estimates and health to MQTT from its own asyncio task; never blocks the caller.

    Use: ``pub = MqttPublisher(settings); pub.start()`` inside a running loop; ``pub.submit(est)`` every cycle;
    ``pub.submit_health(counters)`` whenever convenient (rate-limited here); ``await pub.stop()`` on shutdown.
    """

    def __init__(self, settings: MqttSettings) -> None:
        self.settings = settings
        prefix = settings.url.prefix
        self.topic_mu = f"{prefix}/mu"
        self.topic_status = f"{prefix}/status"
        self.topic_health = f"{prefix}/health"
        self._queue: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=settings.queue_size)
        self._wake = asyncio.Event()
        self._stop = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._mu_period_s = 1.0 / settings.rate_hz
        self._health_period_s = 1.0 / settings.health_rate_hz
        self._last_mu_t = -math.inf
        self._last_health_mono = -math.inf
        self.connected = False
        self.drops = 0  # queued messages dropped (oldest first) because the queue was full
        self.reconnects = 0  # successful connections after the first one
        self.connect_failures = 0  # failed connection attempts
        self.published = 0  # messages handed to the broker connection
        self._dropping_logged = False

    # ----- called from the estimation loop: synchronous, O(1)-ish, never blocks -----

    def submit(self, est: Estimate) -> bool:
        """Queue the estimate if its (bus) time is due at rate_hz; True if queued."""
        t = float(est.t)
        if t < self._last_mu_t:  # the bus clock went backwards (a new log, a restarted simulator): resync
            self._last_mu_t = -math.inf
        if t - self._last_mu_t < self._mu_period_s - 1e-6:
            return False
        self._last_mu_t = t
        self._put(self.topic_mu, json.dumps(estimate_payload(est), separators=(",", ":")).encode())
        return True

    def health_due(self) -> bool:
        """Whether health counters would go out now (health_rate_hz of wall clock)."""
        return time.monotonic() - self._last_health_mono >= self._health_period_s

    def submit_health(self, counters: Mapping[str, Any], *, force: bool = False) -> bool:
        """Queue the health counters, at most health_rate_hz per second of wall clock; True if queued."""
        now = time.monotonic()
        if not force and now - self._last_health_mono < self._health_period_s:
            return False
        self._last_health_mono = now
        self._put(self.topic_health, json.dumps(self._health(counters), separators=(",", ":")).encode())
        return True

    def counters(self) -> dict[str, Any]:
        """This publisher's own counters (also merged into every health message)."""
        return {
            "mqtt_connected": self.connected,
            "mqtt_connect_failures": self.connect_failures,
            "mqtt_queue_drops": self.drops,
            "mqtt_reconnects": self.reconnects,
            "mqtt_published": self.published,
        }

    def _health(self, counters: Mapping[str, Any]) -> dict[str, Any]:
        out = {"time": round(time.time(), 3)}
        out.update(counters)
        out.update(self.counters())
        return out

    def _put(self, topic: str, payload: bytes) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.drops += 1  # deque(maxlen) drops the oldest on append
            if not self._dropping_logged:
                log.warning("MQTT queue full (%d): dropping the oldest messages", self._queue.maxlen)
                self._dropping_logged = True
        self._queue.append((topic, payload))
        self._wake.set()

    # ----- the connection task -----

    def start(self) -> asyncio.Task[None]:
        """Start the connection task in the running loop (idempotent)."""
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="trfcd-mqtt")
        return self._task

    async def stop(self, timeout_s: float = 0.5) -> None:
        """Flush what is queued, publish the retained ``offline`` and disconnect, within `timeout_s`."""
        if self._task is None:
            return
        self._stop.set()
        self._wake.set()
        try:
            await asyncio.wait_for(asyncio.shield(self._task), timeout_s)
        except (TimeoutError, asyncio.CancelledError):
            if self.connected:
                log.warning(
                    "MQTT: clean stop did not finish within %.1f s; the broker will publish the last will", timeout_s
                )
            else:  # never connected (or lost): there is no session, so no will either
                log.warning("MQTT: stopped while not connected to the broker; nothing more was sent")
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        except Exception:  # the task's own failure was logged there
            pass
        self._task = None
        self.connected = False

    def _client(self) -> aiomqtt.Client:
        s = self.settings
        client = aiomqtt.Client(
            s.url.host,
            s.url.port,
            username=s.url.username,
            password=s.password,
            identifier=s.client_id,
            will=aiomqtt.Will(self.topic_status, b"offline", qos=1, retain=True),
            keepalive=s.keepalive_s,
            tls_context=s.tls_context,
            timeout=5.0,
            logger=logging.getLogger("trfcd.io.mqtt.paho"),
        )
        # aiomqtt runs paho's blocking TCP connect in the loop's default executor; asyncio.run() joins that thread
        # at exit, so a broker host that drops SYNs would hold a shutdown for paho's 5 s default. 2 s bounds it.
        paho = getattr(client, "_client", None)
        if paho is not None and hasattr(paho, "connect_timeout"):
            paho.connect_timeout = CONNECT_TIMEOUT_S
        return client

    async def _run(self) -> None:
        s = self.settings
        backoff = s.reconnect_initial_s
        ever_connected = False
        lost_at: float | None = None
        failures_logged = False
        while not self._stop.is_set():
            try:
                async with self._client() as client:
                    self.connected = True
                    if ever_connected:
                        self.reconnects += 1
                        down = time.monotonic() - lost_at if lost_at is not None else 0.0
                        log.info(
                            "MQTT reconnected to %s after %.1f s (%d messages dropped so far)",
                            s.broker,
                            down,
                            self.drops,
                        )
                    else:
                        log.info("MQTT connected to %s", s.broker)
                    ever_connected = True
                    failures_logged = False
                    backoff = s.reconnect_initial_s
                    await client.publish(self.topic_status, b"online", qos=1, retain=True)
                    await self._drain_until_lost(client)
                    # clean stop: what is still queued, then offline (retained), then DISCONNECT (no will)
                    await self._flush(client)
                    await client.publish(self.topic_status, b"offline", qos=1, retain=True, timeout=1.0)
                    self.connected = False
                log.info("MQTT: published offline and disconnected from %s", s.broker)
                return
            except aiomqtt.MqttError as exc:
                was_connected = self.connected
                self.connected = False
                if self._stop.is_set():
                    log.info("MQTT: stopping while the broker is unreachable (%s)", exc)
                    return
                if was_connected:
                    lost_at = time.monotonic()
                    failures_logged = True  # the failed attempts that follow are part of this one state change
                    log.warning(
                        "MQTT connection to %s lost (%s); reconnecting with backoff up to %.1f s",
                        s.broker,
                        exc,
                        s.reconnect_max_s,
                    )
                else:
                    self.connect_failures += 1
                    if lost_at is None:
                        lost_at = time.monotonic()
                    if not failures_logged:
                        log.warning(
                            "MQTT broker %s unreachable (%s); retrying with backoff up to %.1f s",
                            s.broker,
                            exc,
                            s.reconnect_max_s,
                        )
                        failures_logged = True
                    else:
                        log.debug("MQTT connect to %s failed again: %s", s.broker, exc)
            delay = backoff * random.uniform(0.8, 1.2)
            backoff = min(backoff * 2.0, s.reconnect_max_s)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), delay)

    async def _drain_until_lost(self, client: aiomqtt.Client) -> None:
        """Drain until stop, or raise MqttError as soon as the connection drops.

        A QoS 0 publish on a connection that died a moment ago would otherwise wait for aiomqtt's timeout (5 s)
        before anyone noticed; aiomqtt 2.x exposes the disconnection only as the private future
        ``Client._disconnected``, so we race the drain against it (and fall back to the publish errors alone).
        """
        drain = asyncio.ensure_future(self._drain(client))
        lost = getattr(client, "_disconnected", None)
        if not isinstance(lost, asyncio.Future):
            await drain
            return
        try:
            await asyncio.wait({drain, lost}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            if not drain.done():
                drain.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await drain
        if drain.done() and not drain.cancelled():
            drain.result()  # re-raise a publish error
            return
        exc = lost.exception() if lost.done() else None
        raise aiomqtt.MqttError(f"disconnected: {exc}" if exc else "disconnected by the broker")

    async def _drain(self, client: aiomqtt.Client) -> None:
        """Publish queued messages until stop; a publish that fails leaves the message at the head of the queue."""
        while not self._stop.is_set():
            if not self._queue:
                self._wake.clear()
                await self._wake.wait()
                continue
            await self._publish_head(client)

    async def _flush(self, client: aiomqtt.Client) -> None:
        while self._queue:
            await self._publish_head(client)

    async def _publish_head(self, client: aiomqtt.Client) -> None:
        topic, payload = self._queue[0]
        await client.publish(topic, payload, qos=0)
        # drop what we sent, unless the drop-oldest queue already pushed it out while we were awaiting
        if self._queue and self._queue[0][1] is payload:
            self._queue.popleft()
        self.published += 1
        if self._dropping_logged and len(self._queue) < self._queue.maxlen // 2:
            log.info("MQTT queue draining again (%d dropped in total)", self.drops)
            self._dropping_logged = False
