"""The shipped systemd units and networkd files: `systemd-analyze verify` silent, exposure <= 2.0, keys known.

`systemd-analyze verify` checks that ExecStart= exists and is executable. The units point at the install location
/opt/trfcd/venv/bin/trfcd, so the check runs with --root= on a temporary root that holds a copy of the host's
system units (sysinit.target etc.), a stub executable at that path and our units in /etc/systemd/system.
"""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SYSTEMD_DIR = REPO / "systemd"
UNITS = ["trfcd.service", "trfcd@.service"]
EXEC = "/opt/trfcd/venv/bin/trfcd"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed")


def host_unit_dir() -> Path | None:
    for d in ("/usr/lib/systemd/system", "/lib/systemd/system"):
        if Path(d, "sysinit.target").exists():
            return Path(d)
    return None


@pytest.fixture(scope="module")
def verify_root(tmp_path_factory) -> Path:
    src = host_unit_dir()
    if src is None:
        pytest.skip("no system unit directory with sysinit.target to verify against")
    root = tmp_path_factory.mktemp("root")
    shutil.copytree(src, root / "usr/lib/systemd/system", symlinks=True)
    stub = root / EXEC.lstrip("/")
    stub.parent.mkdir(parents=True)
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    for unit in UNITS:
        shutil.copy(SYSTEMD_DIR / unit, etc / unit)
    return root


def run_verify(root: Path, unit: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [ANALYZE, "verify", "--man=no", f"--root={root}", unit], capture_output=True, text=True, timeout=60
    )


def unit_ini(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str  # keys are case-sensitive
    cp.read(SYSTEMD_DIR / name)
    return cp


@needs_analyze
@pytest.mark.parametrize("unit", ["trfcd.service", "trfcd@can0.service"])
def test_verify_silent(verify_root, unit):
    res = run_verify(verify_root, unit)
    assert res.returncode == 0 and res.stdout + res.stderr == "", res.stdout + res.stderr


@needs_analyze
def test_verify_catches_a_broken_unit(verify_root, tmp_path):
    """The check can fail: a misspelt key and a missing executable are both reported."""
    bad = verify_root / "etc/systemd/system/trfcd-bad.service"
    text = (SYSTEMD_DIR / "trfcd.service").read_text()
    bad.write_text(text.replace("WatchdogSec=", "WatchDogSec=").replace(EXEC, "/opt/trfcd/venv/bin/missing"))
    try:
        res = run_verify(verify_root, "trfcd-bad.service")
        out = res.stdout + res.stderr
        assert "Unknown key 'WatchDogSec'" in out
        assert "is not executable" in out
    finally:
        bad.unlink()


@needs_analyze
@pytest.mark.parametrize("unit", UNITS)
def test_exposure_at_most_2(unit, tmp_path):
    path = SYSTEMD_DIR / unit
    if "@" in unit:  # --offline analyses a file; give the template an instance name
        inst = tmp_path / "trfcd@can0.service"
        shutil.copy(path, inst)
        path = inst
    res = subprocess.run(
        [ANALYZE, "security", "--offline=yes", "--threshold=20", "--no-pager", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", res.stdout + res.stderr)
    assert m, res.stdout + res.stderr
    assert float(m.group(1)) <= 2.0, res.stdout


@pytest.mark.parametrize("unit", UNITS)
def test_unit_contract(unit):
    s = unit_ini(unit)["Service"]
    assert s["Type"] == "notify" and s["NotifyAccess"] == "main"
    assert s["Restart"] == "on-failure"
    assert s["DynamicUser"] == "yes"
    assert 1 <= int(s["WatchdogSec"]) <= 30
    assert s["ExecStart"].startswith(EXEC)
    assert "2" in s["RestartPreventExitStatus"].split()  # bad config: no restart loop
    families = set(s["RestrictAddressFamilies"].split())
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN"}  # sd_notify, MQTT, socketcan
    assert "--mqtt" not in s["ExecStart"] and "PASSWORD=" not in s.get("Environment", "")


def test_template_runs_channel_instance():
    s = unit_ini("trfcd@.service")["Service"]
    assert s["ExecStart"].split()[-2:] == ["--channel", "%i"]


def _networkd_keys(path: Path) -> list[str]:
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str
    cp.read(path)
    return [f"{sec}.{key}" for sec in cp.sections() for key in cp[sec]]


NETWORK_FILES = sorted((SYSTEMD_DIR / "network").glob("*.net*"))


def test_can0_network_500k():
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str
    cp.read(SYSTEMD_DIR / "network/80-can0.network")
    assert cp["Match"]["Name"] == "can0"
    assert int(cp["CAN"]["BitRate"]) == 500000


@pytest.mark.parametrize("path", NETWORK_FILES, ids=lambda p: p.name)
def test_networkd_keys_known(path):
    """Every Section.Key we use is in systemd-networkd's own parser table (its gperf strings)."""
    binary = next((p for p in (Path("/lib/systemd/systemd-networkd"), Path("/usr/lib/systemd/systemd-networkd"))
                   if p.exists()), None)  # fmt: skip
    if binary is None:
        pytest.skip("systemd-networkd not installed")
    table = binary.read_bytes()
    keys = _networkd_keys(path)
    assert keys
    unknown = [k for k in keys if k.encode() not in table]
    assert not unknown, f"{path.name}: keys networkd does not know: {unknown}"
    assert b"CAN.NoSuchKey" not in table  # the check can fail


# ---------------------------------------------------------------- journal-friendly logging

_LOG_SNIPPET = (
    "import logging; from trfcd.logsetup import setup_logging; setup_logging(0, 'INFO'); "
    "lg = logging.getLogger('trfcd.x'); lg.debug('hidden'); lg.info('hello'); lg.warning('careful')"
)


def _log_lines(tmp_path: Path, journal: bool) -> list[str]:
    import os
    import sys

    out = tmp_path / "stderr.txt"
    with out.open("w") as fh:
        env = {k: v for k, v in os.environ.items() if k not in ("JOURNAL_STREAM", "INVOCATION_ID")}
        if journal:
            st = os.fstat(fh.fileno())
            env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        subprocess.run([sys.executable, "-c", _LOG_SNIPPET], stderr=fh, env=env, check=True, timeout=30)
    return out.read_text().splitlines()


def test_journal_lines_have_priority_and_no_timestamp(tmp_path):
    assert _log_lines(tmp_path, journal=True) == ["<6>INFO trfcd.x: hello", "<4>WARNING trfcd.x: careful"]


def test_terminal_lines_have_timestamps(tmp_path):
    lines = _log_lines(tmp_path, journal=False)
    assert len(lines) == 2
    assert re.match(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} INFO trfcd\.x: hello$", lines[0])
