"""The daemon and the simulator bridge as two OS processes, as a user starts them in two terminals, over
python-can-remote on 127.0.0.1 (a python-can `virtual` channel served over a websocket)."""

from __future__ import annotations

import itertools
import signal
import subprocess
import sys
import time
from pathlib import Path

import cantools
import numpy as np
import pytest

from trfcd.config import DEFAULT_DBC_FILE
from trfcd.io.codec import check_crc
from trfcd.resources import SCENARIO_DIR

pytest.importorskip("can_remote", reason="python-can-remote not installed (the cross-process CAN transport)")

DB = cantools.database.load_file(str(DEFAULT_DBC_FILE))
SIM_BRIDGE = [sys.executable, "-c", "import sys; from sim_bridge.cli import main; sys.exit(main())"]


def _drive(tmp_path: Path, stall_s: float = 0.0) -> tuple[dict[int, list[bytes]], str]:
    """The daemon, then the bridge driving a 4 s turn at mu 0.75 at twice real time; the bridge is stopped
    (SIGSTOP) for `stall_s` once the daemon has sent 150 cycles. Returns the frames heard and the notify fields."""
    from tests.opsharness import DaemonProcess, Listener, NotifySocket, RemoteCanServer

    base = (SCENARIO_DIR / "constant_steer_case1.toml").read_text()
    text = base.replace("duration_s = 50.0", "duration_s = 4.0").replace("speed_m_s = 8.5", "speed_m_s = 10.0")
    text = text.split("[mu]")[0] + "[mu]\nall = 0.75\n"
    scenario = tmp_path / "xproc_turn.toml"
    scenario.write_text(text)

    server = RemoteCanServer(tmp_path)
    listener = Listener(server)
    listener.start()
    notify = NotifySocket()
    daemon = DaemonProcess(tmp_path, server, notify=notify)
    try:
        notify.wait_for("READY=1", 60)  # bus open, model loaded
        cmd = [*SIM_BRIDGE, "run", str(scenario), "--interface", "remote", "--channel", server.url, "--speed", "2"]
        bridge = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if stall_s > 0:
            deadline = time.monotonic() + 60
            while len(listener.of(0x300)) < 150 and time.monotonic() < deadline:
                time.sleep(0.005)
            bridge.send_signal(signal.SIGSTOP)
            time.sleep(stall_s)
            bridge.send_signal(signal.SIGCONT)
        out, err = bridge.communicate(timeout=120)
        assert bridge.returncode == 0, err
        assert "sent 2800 frames" in out
        time.sleep(0.3)
        daemon.signal(signal.SIGTERM)
        assert daemon.wait(5) == 0, daemon.stderr()
    finally:
        daemon.kill()
        listener.close()
        notify.close()
        server.stop()
    heard = {fid: listener.of(fid) for fid in (0x300, 0x301, 0x302, 0x303, 0x310)}
    return heard, notify.fields()


@pytest.mark.slow
def test_daemon_and_bridge_as_two_processes(tmp_path: Path):
    heard, fields = _drive(tmp_path)
    assert "STOPPING=1" in fields
    for fid, frames in heard.items():
        assert all(check_crc(d) for d in frames)
        counters = [DB.decode_message(fid, d)["counter"] for d in frames]
        assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(counters))
    fl = [DB.decode_message(0x300, d, decode_choices=False) for d in heard[0x300]]
    assert len(fl) >= 400  # every one of the 400 cycles (plus the silent-bus ones around the drive)
    est = [x for x in fl if x["status"] in (1, 2)]  # TDNN or NLS_FALLBACK
    assert len(est) > 200
    mu_nls = np.array([x["mu_nls"] for x in est[len(est) // 2 :]])
    assert np.sqrt(np.mean((mu_nls - 0.75) ** 2)) < 0.15  # the NLS cross-check, whatever TDNN weights
    last_status = DB.decode_message(0x310, heard[0x310][-1], decode_choices=False)
    assert last_status["daemon_state"] == 3  # STOPPING: the offline status went out


@pytest.mark.slow
def test_a_sender_that_stalls_loses_no_cycle(tmp_path: Path):
    """The bridge stopped for 0.3 s mid-drive, then sending its backlog at once: the daemon's receive timestamps
    of those frames are microseconds apart. Every one of the 400 driven cycles still goes out as its own cycle,
    and the silent time shows as STALE_INPUT cycles, during the stall and after the drive."""
    heard, _ = _drive(tmp_path, stall_s=0.3)
    status = [DB.decode_message(0x300, d, decode_choices=False)["status"] for d in heard[0x300]]
    stale = [s == 4 for s in status]  # STALE_INPUT: the silent-bus cycles
    assert len(status) - sum(stale) >= 400
    runs = [len(list(g)) for is_stale, g in itertools.groupby(stale) if is_stale]
    during = runs[:-1]  # the last run is the silent bus after the drive
    assert sum(r >= 15 for r in during) == 1  # the stall, 0.3 s: at least half of its 30 cycles found silent
    # any other silent run is the bridge's own scheduling on a loaded 2-core machine (one CI run saw a single
    # stale cycle mid-drive): short, and the cycles around it were all still sent (the count above)
    assert all(r <= 3 for r in during if r < 15)
