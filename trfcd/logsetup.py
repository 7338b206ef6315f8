"""Logging set-up for the command line: journal-friendly under systemd (no timestamps), timestamps otherwise.

Under systemd with stderr connected to the journal (JOURNAL_STREAM names stderr's device:inode), each line is
prefixed with its syslog priority (``<3>`` error, ``<4>`` warning, ``<6>`` info, ``<7>`` debug), which journald
strips and records as the entry's priority (``journalctl -u trfcd -p warning`` works), and carries no timestamp:
the journal adds its own.
"""

from __future__ import annotations

import logging
import os
import sys

# logging level -> syslog priority (sd-daemon(3) prefixes)
_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


def stderr_is_journal(environ: dict[str, str] | None = None) -> bool:
    """True when stderr is the journal stream that systemd connected (JOURNAL_STREAM=<dev>:<inode>)."""
    env = os.environ if environ is None else environ
    value = env.get("JOURNAL_STREAM", "")
    if not value:
        return False
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat(sys.stderr.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


class JournalFormatter(logging.Formatter):
    """``<priority>LEVEL name: message``; each line of a multi-line record (a traceback) gets the prefix too."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        prio = _SYSLOG_PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)
        # journald makes one entry per line: give every line the record's priority
        return f"<{prio}>" + text.replace("\n", f"\n<{prio}>")


def setup_logging(verbosity: int = 0, level: str | None = None) -> None:
    """Configure the root logger once. Under systemd (journal on stderr) the journal adds the timestamp.

    `level` (a name, e.g. from the config's [logging] level) is used when `verbosity` is 0; -v gives DEBUG.
    """
    if verbosity > 0:
        level = "DEBUG"
    elif verbosity < 0:
        level = "WARNING"
    elif level is None:
        level = "INFO"
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    if stderr_is_journal():
        handler.setFormatter(JournalFormatter("%(levelname)s %(name)s: %(message)s"))
    elif os.environ.get("INVOCATION_ID"):  # under systemd, stderr redirected elsewhere: still no timestamps
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level.upper())
    # the MQTT client library logs every packet at DEBUG; keep it quiet unless asked for explicitly
    # (and not its per-attempt socket errors either: trfcd.io.mqtt logs a lost or refused broker once, with the cause)
    logging.getLogger("trfcd.io.mqtt.paho").setLevel(logging.CRITICAL if verbosity < 2 else logging.DEBUG)
