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


@pytest.mark.slow
def test_daemon_and_bridge_as_two_processes(tmp_path: Path):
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
        bridge = subprocess.run(
            [*SIM_BRIDGE, "run", str(scenario), "--interface", "remote", "--channel", server.url, "--speed", "2"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert bridge.returncode == 0, bridge.stderr
        assert "sent 2800 frames" in bridge.stdout
        time.sleep(0.3)
        daemon.signal(signal.SIGTERM)
        assert daemon.wait(5) == 0, daemon.stderr()
    finally:
        daemon.kill()
        listener.close()
        notify.close()
        server.stop()
    assert "STOPPING=1" in notify.fields()
    for fid in (0x300, 0x301, 0x302, 0x303, 0x310):
        frames = listener.of(fid)
        assert all(check_crc(d) for d in frames)
        counters = [DB.decode_message(fid, d)["counter"] for d in frames]
        assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(counters))
    fl = [DB.decode_message(0x300, d, decode_choices=False) for d in listener.of(0x300)]
    assert len(fl) >= 400  # every one of the 400 cycles (plus the silent-bus ones around the drive)
    est = [x for x in fl if x["status"] in (1, 2)]  # TDNN or NLS_FALLBACK
    assert len(est) > 200
    mu_nls = np.array([x["mu_nls"] for x in est[len(est) // 2 :]])
    assert np.sqrt(np.mean((mu_nls - 0.75) ** 2)) < 0.15  # the NLS cross-check, whatever TDNN weights
    last_status = DB.decode_message(0x310, listener.of(0x310)[-1], decode_choices=False)
    assert last_status["daemon_state"] == 3  # STOPPING: the offline status went out
