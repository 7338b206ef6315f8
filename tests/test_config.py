"""configs/trfcd.toml and the daemon config schema: every key documented, bad files fail with one line + exit 2."""

from __future__ import annotations

import dataclasses
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from trfcd.config import DEFAULT_CONFIG_FILE, Config, SignalMap, load_config
from trfcd.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "configs" / "trfcd.toml"
TRFCD = [sys.executable, "-m", "trfcd"]


def schema_keys() -> dict[str, list[str]]:
    return {
        f.name: [g.name for g in dataclasses.fields(f.type if not isinstance(f.type, str) else type(f.default))]
        for f in dataclasses.fields(Config)
    }


def test_shipped_config_is_the_defaults():
    assert DEFAULT_CONFIG_FILE == SHIPPED
    assert load_config(SHIPPED) == Config()
    assert load_config() == Config()


def test_every_key_is_in_the_shipped_file_with_a_comment():
    text = SHIPPED.read_text()
    lines = text.splitlines()
    for section, keys in schema_keys().items():
        start = lines.index(f"[{section}]")
        end = next((i for i in range(start + 1, len(lines)) if re.match(r"^\[[a-z]+\]$", lines[i])), len(lines))
        body = lines[start:end]
        for key in keys:
            if key == "mapping":
                assert "# [inputs.mapping]" in text  # documented with a commented example
                continue
            idx = next((i for i, ln in enumerate(body) if re.match(rf"^{key} = ", ln)), None)
            assert idx is not None, f"[{section}] {key} missing from {SHIPPED.name}"
            j = idx - 1
            while re.match(r"^[a-z_]+ = ", body[j]):  # a group of keys shares the comment above it
                j -= 1
            assert body[j].startswith("#"), f"[{section}] {key} has no comment above it"


def test_mapping_example_parses(tmp_path):
    """The commented [inputs.mapping] example, uncommented, is valid config."""
    text = SHIPPED.read_text()
    block = re.search(r"^# \[inputs\.mapping\]\n((?:# .+\n)+)", text, re.M)
    assert block
    lines = ["[inputs.mapping]"] + [ln[2:].split("  #")[0] for ln in block.group(1).splitlines()]
    f = tmp_path / "m.toml"
    f.write_text("\n".join(lines) + "\n")
    cfg = load_config(f)
    assert cfg.inputs.mapping["r"] == SignalMap("ESP_Yaw", "YawRate_degps", scale=0.017453292519943295)
    assert cfg.inputs.mapping["hz_fl"].offset == -0.150


def test_relative_paths_resolved_and_checked(tmp_path):
    (tmp_path / "car.dbc").write_text('VERSION ""\n')
    (tmp_path / "pw").write_text("x\n")
    f = tmp_path / "t.toml"
    f.write_text('[inputs]\ndbc = "car.dbc"\n[mqtt]\npassword_file = "pw"\n')
    cfg = load_config(f)
    assert cfg.inputs.dbc == str(tmp_path / "car.dbc")
    assert cfg.mqtt.password_file == str(tmp_path / "pw")
    assert cfg.outputs.dbc == ""  # empty stays the default


BAD_CASES = {
    # name: (file content, expected message after "<file>: ")
    "syntax": ("[bus\ninterface = 'x'\n", r"TOML syntax error"),
    "unknown_key": ("[bus]\nchanel = 'can0'\n", r"bus\.chanel: unknown key"),
    "unknown_section": ("[buss]\n", r"buss: unknown key"),
    "wrong_type": ("[mqtt]\nrate_hz = 'fast'\n", r"mqtt\.rate_hz: expected a number, got 'fast'"),
    "wrong_type_bool": ("[inputs]\ncheck_counters = 1\n", r"inputs\.check_counters: expected true or false"),
    "range": ("[outputs]\nrate_hz = 500\n", r"outputs\.rate_hz: must be within 0\.\.100"),
    "range_stale": ("[inputs]\nstale_periods = 0.5\n", r"inputs\.stale_periods: must be within 1\.\.1000"),
    "choice": ("[estimator]\nnls_model = 'pacejka'\n", r"estimator\.nls_model: expected one of 'dugoff', 'brush'"),
    "absent": ("[inputs]\nabsent = ['steering']\n", r"inputs\.absent: 'steering' is not an input the estimator"),
    "absent_speed": ("[inputs]\nabsent = ['gnss_velocity', 'wheel_speed']\n", r"inputs\.absent: not both"),
    "wheel_loads": ("[estimator]\nwheel_loads = 'springs'\n", r"estimator\.wheel_loads: expected one of 'suspension'"),
    "level": ("[logging]\nlevel = 'LOUD'\n", r"logging\.level: expected one of"),
    "mqtt_url": ("[mqtt]\nurl = 'http://broker'\n", r"mqtt\.url: must start with mqtt:// or mqtts://"),
    "mapping_target": ("[inputs.mapping]\nyaw = {message='A', signal='B'}\n", r"inputs\.mapping\.yaw: unknown trfcd"),
    "mapping_missing": ("[inputs.mapping]\nr = {message='A'}\n", r"inputs\.mapping\.r\.signal: missing required key"),
    "mapping_scale": ("[inputs.mapping]\nr = {message='A', signal='B', scale=0}\n", r"mapping\.r\.scale: must be"),
    "missing_dbc": ("[inputs]\ndbc = 'nope.dbc'\n", r"inputs\.dbc: file not found: .*nope\.dbc"),
    "missing_model": ("[estimator]\nmodel = '/nonexistent/tdnn.npz'\n", r"estimator\.model: file not found"),
    "missing_ca": ("[mqtt]\nca_file = 'ca.pem'\n", r"mqtt\.ca_file: file not found"),
    "dir_not_file": ("[estimator]\nvehicle = '.'\n", r"estimator\.vehicle: not a file"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_config_load(case, tmp_path):
    content, expected = BAD_CASES[case]
    f = tmp_path / "bad.toml"
    f.write_text(content)
    with pytest.raises(ConfigError) as exc:
        load_config(f)
    msg = str(exc.value)
    assert "\n" not in msg
    assert re.match(rf"^{re.escape(str(f))}: .*{expected}", msg), msg


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(tmp_path / 'none.toml'))}: file not found$"):
        load_config(tmp_path / "none.toml")


# ---------------------------------------------------------------- through the command line

needs_daemon = pytest.mark.skipif(importlib.util.find_spec("trfcd.daemon") is None, reason="trfcd.daemon not yet")


def _has_estimator() -> bool:
    try:
        return importlib.util.find_spec("trfcd.estimation.pipeline") is not None
    except ImportError:
        return False


needs_estimator = pytest.mark.skipif(not _has_estimator(), reason="trfcd.estimation.pipeline not yet")


def cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    """trfcd.cli.main in-process: the exit code and the stderr lines."""
    from trfcd.cli import main

    code = main(argv)
    return code, capsys.readouterr().err.strip().splitlines()


@needs_daemon
@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_config_cli_exit_2(case, tmp_path, capsys):
    content, expected = BAD_CASES[case]
    f = tmp_path / "bad.toml"
    f.write_text(content)
    code, lines = cli(["--config", str(f), "--interface", "virtual", "--channel", "x"], capsys)
    assert code == 2, lines
    assert len(lines) == 1, lines
    assert re.match(rf"^trfcd: {re.escape(str(f))}: .*{expected}", lines[0]), lines[0]


@needs_daemon
def test_bad_config_subprocess_no_traceback(tmp_path):
    """The real process: exit status 2 and exactly one line on stderr."""
    f = tmp_path / "bad.toml"
    f.write_text("[bus]\nchanel = 'can0'\n")
    res = subprocess.run([*TRFCD, "--config", str(f)], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [f"trfcd: {f}: bus.chanel: unknown key (known keys: bitrate, channel, "
                                       "interface, reconnect_initial_s, reconnect_max_s, tx_retries)"]  # fmt: skip
    res = subprocess.run([*TRFCD, "--config", str(tmp_path / "none.toml")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [f"trfcd: {tmp_path / 'none.toml'}: file not found"]


@needs_daemon
@needs_estimator
def test_password_in_url_cli_exit_2(capsys):
    code, lines = cli(["--mqtt", "mqtt://car:hunter2@127.0.0.1/x", "--interface", "virtual", "--channel", "x"], capsys)
    assert code == 2, lines
    # the daemon may log start-up warnings (e.g. no TDNN model shipped yet) before it resolves the MQTT settings
    errors = [ln for ln in lines if ln.startswith("trfcd: ")]
    assert len(errors) == 1 and "must not contain a password" in errors[0], lines
    assert not any("hunter2" in ln or "Traceback" in ln for ln in lines)


def test_a_config_that_is_not_utf8_text_is_a_one_line_error(tmp_path):
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\xff\xfe[bus]\n")
    with pytest.raises(ConfigError, match="not a UTF-8 text file"):
        load_config(bad)


def test_file_keys_of_a_relative_config_path_resolve_once(tmp_path, monkeypatch):
    """`--config rel/a.toml` naming `vehicle = "myveh.toml"` beside it: the key is made absolute from the config's
    folder, so the estimator does not join that folder a second time (rel/rel/myveh.toml)."""
    import shutil

    from trfcd.params import DEFAULT_VEHICLE_FILE

    (tmp_path / "rel").mkdir()
    shutil.copy(DEFAULT_VEHICLE_FILE, tmp_path / "rel" / "myveh.toml")
    (tmp_path / "rel" / "a.toml").write_text('[estimator]\nvehicle = "myveh.toml"\n')
    monkeypatch.chdir(tmp_path)
    cfg = load_config("rel/a.toml")
    assert Path(cfg.estimator.vehicle) == (tmp_path / "rel" / "myveh.toml")
    from trfcd.io.pipeline import build_components

    build_components(cfg, config_file=Path("rel/a.toml"))  # used to fail: rel/rel/myveh.toml not found


@pytest.mark.parametrize(
    ("old", "new", "word"),
    [
        ("mass_kg = 1100.0", "mass_kg = inf", "body.mass_kg: expected a finite number"),
        ("relaxation_length_lat_m = 0.45", "relaxation_length_lat_m = nan", "expected a finite number"),
        ("stiffness_c2 = 1.6", "stiffness_c2 = 0.0", "tire.lateral.stiffness_c2: must be > 0"),
        ("ratio = 16.0", "ratio = 0.0", "steering.ratio: must be > 0"),
    ],
)
def test_a_vehicle_file_with_non_finite_or_zero_divisors_is_refused(tmp_path, old, new, word):
    """inf and nan pass a "> 0" check, and C, c2 or the steering ratio of 0 divide by zero in the simulator."""
    from trfcd.params import DEFAULT_VEHICLE_FILE, load_vehicle

    text = DEFAULT_VEHICLE_FILE.read_text()
    assert old in text
    bad = tmp_path / "car.toml"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError, match=re.escape(word)):
        load_vehicle(bad)
