"""`trfcd demo`: the simulator bridge and the daemon on an in-process virtual bus."""

from __future__ import annotations

import re

import pytest

from trfcd.cli import main as trfcd_main


def test_the_demo_of_a_car_without_gnss_and_suspension(tmp_path, capsys):
    sc = tmp_path / "turn.toml"
    sc.write_text(
        'description = "a short left turn"\nduration_s = 4.0\nspeed_m_s = 10.0\nseed = 7\n'
        '[steering]\ninput = "road_wheel"\nunit = "deg"\ntype = "constant"\nvalue = -8.0\n[mu]\nall = 0.8\n'
    )
    png = tmp_path / "d.png"
    args = ["demo", "--scenario", str(sc), "--speed", "4", "--no-table", "--png", str(png)]
    assert trfcd_main([*args, "--without", "gnss_velocity,suspension"]) == 0
    out = capsys.readouterr().out
    # five of the seven input messages are sent, and the daemon, told, counts none of the missing ones as stale
    sent = re.search(r"(\d+) frames sent, (\d+) cycles estimated", out)
    assert sent and int(sent.group(1)) == 5 * 400
    rms = re.findall(r"^\s+(fl|fr)\s+([0-9.]+)\s+([0-9.]+)$", out, flags=re.M)
    assert len(rms) == 2 and all(float(p) < 0.2 for _, p, _ in rms)
    assert png.exists()
    with pytest.raises(SystemExit) as exc:  # a usage error, one line
        trfcd_main([*args, "--without", "steering"])
    assert exc.value.code == 2
    assert "not an input the estimator can do without" in capsys.readouterr().err
