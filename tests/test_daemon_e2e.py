"""End to end on a virtual bus: the simulator bridge publishes, the daemon runs as an asyncio task, and the test
decodes the TRFC frames with cantools: mu against truth, counters, CRC, cycle time."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys

import cantools
import numpy as np
import pytest

from sim_bridge.frames import iter_frames
from tests.daemon_helpers import STATUS_ID, TRFC_IDS, components, has_real_model, run_live, short_drive
from trfcd.config import DEFAULT_DBC_FILE
from trfcd.estimation.types import Status
from trfcd.io.codec import check_crc

DB = cantools.database.load_file(str(DEFAULT_DBC_FILE))


@pytest.fixture(scope="module")
def drive():
    return short_drive(seconds=6.0, mu=0.8)


async def test_virtual_bus_end_to_end(drive):
    frames = list(iter_frames(drive))
    run = await run_live(frames, speed=10.0, record_latency=True)
    d = run.daemon
    n = len(run.estimates)
    assert d.health.cycles == n and n >= drive.n  # every cycle, plus the silent tail after the drive
    assert d.health.queue_drops == 0 and sum(d.health.bad_frames.values()) == 0
    # strict: every TRFC frame has a good CRC and a counter +1 per frame; 10 ms and 100 ms apart in bus time
    for fid, period in [*((i, 0.01) for i in TRFC_IDS), (STATUS_ID, 0.1)]:
        msgs = run.by_id(fid)
        assert len(msgs) >= (n if fid != STATUS_ID else n // 10)
        assert all(m.dlc == 8 and check_crc(m.data) for m in msgs)
        counters = [DB.decode_message(fid, m.data)["counter"] for m in msgs]
        assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(counters))
        # during the drive (before it, the status frames of a silent bus carry the wall clock)
        ts = np.array([m.timestamp for m in msgs])
        ts = ts[(ts >= drive.t[0]) & (ts <= drive.t[-1])]
        assert len(ts) >= drive.n // round(period / 0.01) - 1
        np.testing.assert_allclose(np.diff(ts), period, atol=1e-6)
    # the frames carry the estimates (to the DBC resolution)
    t0 = drive.t[0]
    fl = run.by_id(0x300)
    dec = [DB.decode_message(0x300, m.data, decode_choices=False) for m in fl[: drive.n]]
    est = run.estimates[: drive.n]
    assert [round((e.t - t0) / 0.01) for e in est] == list(range(drive.n))
    mu_bus = np.array([x["mu"] for x in dec])
    mu_est = np.clip(np.nan_to_num(np.array([e.mu[0] for e in est]), nan=0.0), 0, 2)
    np.testing.assert_allclose(mu_bus, mu_est, atol=0.0005 + 1e-9)
    assert [x["status"] for x in dec] == [int(e.status[0]) for e in est]
    # mu against truth: the NLS cross-check does not depend on the TDNN weights; the published mu only with the
    # shipped model (random test weights otherwise)
    truth = drive.truth["mu"][:, 0]
    late = slice(drive.n // 2, drive.n)  # after the windows filled and the fit settled
    mu_nls = np.array([x["mu_nls"] for x in dec])
    active = np.array([s in (Status.TDNN, Status.NLS_FALLBACK) for s in (x["status"] for x in dec)])
    assert active[late].mean() > 0.8, "the front-left wheel should be estimating in a steady turn"
    nls_err = mu_nls[late][active[late]] - truth[late][active[late]]
    assert np.sqrt(np.mean(nls_err**2)) < 0.15
    if has_real_model():
        # 0.2: the first shipped model measured 0.14 (fl) here, 0.07..0.17 over a few such drives; a broken
        # transport or the random weights land far outside (mu spans 0.3..1.2)
        err = mu_bus[late][active[late]] - truth[late][active[late]]
        assert np.sqrt(np.mean(err**2)) < 0.2
    # health/status frame
    st = DB.decode_message(STATUS_ID, run.by_id(STATUS_ID)[5].data, decode_choices=False)
    assert st["daemon_state"] == 1 and st["input_faults"] == 0
    # late cycles (frames out > 10 ms after the closing frame) can happen on a loaded CI machine; none fails
    assert st["dropped_cycles"] <= d.health.dropped_cycles == d.health.late_cycles
    assert 0 < st["cycle_time"] < 50.0  # ms, frame in to frames out
    assert len(d.latencies_us) > drive.n * 0.9
    # after the drive the bus is silent: the wall-clock timer keeps closing cycles, and they say STALE_INPUT
    assert d.health.timer_cycles > 0
    assert DB.decode_message(0x300, fl[-1].data)["status"] == "STALE_INPUT"
    assert DB.decode_message(STATUS_ID, run.by_id(STATUS_ID)[-1].data, decode_choices=False)["input_faults"] == 0x7F


def test_unopenable_interface_is_one_line_with_a_hint():
    proc = subprocess.run(
        # a vcan name no machine has up (where SocketCAN exists, that is "no such device"; here: no AF_CAN)
        [sys.executable, "-m", "trfcd", "--interface", "socketcan", "--channel", "vcantrfcdnone"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.startswith("trfcd:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr  # (log lines, e.g. "no TDNN model", may precede)
    assert lines[0].startswith("trfcd: cannot open CAN interface socketcan channel vcantrfcdnone")
    assert "ip link add dev vcantrfcdnone type vcan" in lines[0]


def test_channel_alone_means_socketcan_when_python_can_names_no_interface(tmp_path, monkeypatch):
    """`trfcd --channel vcan0`, as on a car: with no interface anywhere (no --interface, no [bus], no CAN_INTERFACE,
    no python-can config file) the interface is socketcan on Linux, not python-can's "Unknown interface"."""
    from trfcd.io.bus import default_interface

    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)  # no ~/.canrc or ~/can.conf
    proc = subprocess.run(
        [sys.executable, "-m", "trfcd", "--channel", "vcantrfcdnone"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=tmp_path,  # no can.ini
    )
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.startswith("trfcd:")]
    assert len(lines) == 1 and lines[0].startswith("trfcd: cannot open CAN interface socketcan channel vcantrfcdnone")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")  # python-can's own setting still wins
    assert default_interface() == ""


def test_settings_precedence_cli_then_config_then_python_can(monkeypatch):
    """--interface/--channel win over [bus], which wins over python-can's own config (CAN_INTERFACE/CAN_CHANNEL)."""
    from trfcd.config import BusConfig, Config
    from trfcd.daemon import Daemon
    from trfcd.io.bus import open_bus

    cfg = Config(bus=BusConfig(interface="virtual", channel="from-config"))
    comps = components()
    assert Daemon(cfg, components=comps).channel == "from-config"
    d = Daemon(cfg, interface="virtual", channel="from-cli", components=comps)
    assert (d.interface, d.channel) == ("virtual", "from-cli")
    # nothing given: python-can resolves its environment (and config file)
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    bus = open_bus()
    try:
        assert bus.channel_info == "Virtual bus channel from-env"
    finally:
        bus.shutdown()
