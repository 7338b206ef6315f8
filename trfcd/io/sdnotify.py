"""sd_notify(3) in pure Python: readiness, watchdog keep-alives and status lines to systemd over NOTIFY_SOCKET.

The protocol is one datagram of newline-separated ``KEY=VALUE`` lines to the unix datagram socket named by
``$NOTIFY_SOCKET``; a leading ``@`` names a Linux abstract socket (the ``@`` becomes a NUL byte). Without
NOTIFY_SOCKET (not run by systemd, or not Type=notify) every call is a no-op. No call ever raises: a notifier
that cannot reach systemd logs it once and carries on, because the daemon's estimation must never depend on it.

The watchdog: systemd sets ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``) when the unit has ``WatchdogSec=``; the daemon
must send ``WATCHDOG=1`` at least that often. ``watchdog_interval_s`` is half of it, as sd_watchdog_enabled(3)
recommends, or None when the watchdog is off or meant for another process.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


def _socket_address(value: str) -> str | bytes | None:
    """The address to sendto() for a NOTIFY_SOCKET value: a path, or bytes starting with NUL for '@abstract'."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None  # vsock and other forms are not used by trfcd


class SdNotifier:
    """Sends sd_notify messages; a no-op when `address` is None."""

    def __init__(self, address: str | bytes | None = None, watchdog_usec: int | None = None) -> None:
        self.address = address
        self._watchdog_usec = watchdog_usec if watchdog_usec and watchdog_usec > 0 else None
        self._sock: socket.socket | None = None
        self._failed_logged = False
        self.sent: int = 0  # datagrams sent successfully (for tests and STATUS lines)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, *, unset: bool = False) -> SdNotifier:
        """Build from NOTIFY_SOCKET / WATCHDOG_USEC / WATCHDOG_PID; `unset` removes them from os.environ
        (so child processes do not notify on our behalf), as sd_notify's unset_environment does."""
        env = os.environ if environ is None else environ
        address = _socket_address(env.get("NOTIFY_SOCKET", ""))
        if env.get("NOTIFY_SOCKET") and address is None:
            log.warning(
                "NOTIFY_SOCKET=%r is not a unix socket path or @abstract name; sd_notify disabled",
                env.get("NOTIFY_SOCKET"),
            )
        watchdog_usec: int | None = None
        try:
            usec = int(env.get("WATCHDOG_USEC", "0"))
            pid = env.get("WATCHDOG_PID", "")
            if usec > 0 and (not pid or int(pid) == os.getpid()):
                watchdog_usec = usec
        except ValueError:
            log.warning("ignoring malformed WATCHDOG_USEC/WATCHDOG_PID")
        if unset and environ is None:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)
        return cls(address, watchdog_usec)

    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify."""
        return self.address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1, s: half of WATCHDOG_USEC; None when no watchdog is armed for us."""
        if self._watchdog_usec is None:
            return None
        return self._watchdog_usec / 2e6

    def notify(self, **fields: object) -> bool:
        """Send one datagram of KEY=VALUE lines (keyword names are upper-cased); True if it was sent."""
        if self.address is None or not fields:
            return False
        lines = []
        for key, value in fields.items():
            text = str(value).replace("\n", " ")  # one value per line: a newline would start a new field
            lines.append(f"{key.upper()}={text}")
        payload = "\n".join(lines).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)  # a full receive queue must never stall the event loop
            self._sock.sendto(payload, self.address)
        except OSError as exc:
            if not self._failed_logged:
                log.warning("sd_notify to %r failed: %s (further failures not logged)", self.address, exc)
                self._failed_logged = True
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1: start-up is complete (bus open, model loaded)."""
        return self.notify(ready=1, status=status) if status else self.notify(ready=1)

    def watchdog(self) -> bool:
        """WATCHDOG=1: the event loop is alive."""
        return self.notify(watchdog=1)

    def status(self, text: str) -> bool:
        """STATUS=<one line> shown by `systemctl status`."""
        return self.notify(status=text)

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: shutdown has begun."""
        return self.notify(stopping=1, status=status) if status else self.notify(stopping=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> SdNotifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
