"""unit.toml loading: the shipped example loads; every error names the key and the file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from colloc.base.errors import ConfigError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE
from colloc.unit.config import load, noise_tables

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "unit.example.toml"

MINIMAL = """
[unit]
id = 4
top = "green"
bottom = "red"
[peers]
7 = { top = "blue", bottom = "yellow" }
[camera.intrinsics]
fx = 500
fy = 500
"""


def _write(tmp_path, text, name="unit.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_example_config_loads_with_every_section():
    cfg = load(EXAMPLE)
    assert cfg.unit_id == 1 and cfg.pair == ("green", "red")
    assert cfg.peers == {2: ("blue", "yellow"), 3: ("magenta", "green")}
    assert cfg.camera.intrinsics.fx == 530.0
    assert cfg.lidar.address == 0x62 and cfg.servo.baud == 57600
    assert cfg.mavlink.key_file == EXAMPLE.parent / "swarm.key"  # relative to the file
    assert cfg.control.sweep_step_rad == 0.5


def test_minimal_config_takes_the_documented_defaults(tmp_path):
    cfg = load(_write(tmp_path, MINIMAL))
    assert cfg.landmark_radius_m == 0.053
    assert cfg.camera.intrinsics.cx == 320.0 and cfg.camera.intrinsics.cy == 240.0
    assert (cfg.tracker.particles, cfg.tracker.backend) == (4096, "c")
    assert cfg.lidar.bias_every == 100 and cfg.mavlink.endpoints == ()
    rng, brg = noise_tables(cfg)
    assert rng is PAPER_RANGE[1] and brg is PAPER_BEARING[1]


@pytest.mark.parametrize("edit, key", [
    (("fx = 500", "fx = -1.0"), "[camera.intrinsics] fx"),
    (("fx = 500", "fx = 'big'"), "[camera.intrinsics] fx"),
    (("fy = 500\n", ""), "[camera.intrinsics] fy"),
    (("id = 4", "id = 0"), "[unit] id"),
    (('bottom = "red"', 'bottom = "green"'), "[unit] bottom"),
    (("7 = {", "4 = {"), "[peers] 4"),
    (("7 = {", "x = {"), "[peers] x"),
    (('top = "blue", bottom = "yellow"', 'top = "green", bottom = "red"'), "[peers] 7"),
    (("[camera.intrinsics]", "[camera]\nwdith = 5\n[camera.intrinsics]"), "[camera] wdith"),
    (("[peers]", "[lidar]\naddress = 0x99\n[peers]"), "[lidar] address"),
    (("[peers]", "[servo]\nbaud = 12345\n[peers]"), "[servo] baud"),
    (("[peers]", "[tracker]\nbackend = 'gpu'\n[peers]"), "[tracker] backend"),
    (("[peers]", "[mavlink]\nendpoints = ['nowhere']\n[peers]"), "[mavlink] endpoints[0]"),
    (("[peers]", "[control]\nsweep_step_rad = 0\n[peers]"), "[control] sweep_step_rad"),
    (("[peers]", "[odometry]\nendpoint = 'udpin:0.0.0.0:14580'\n[peers]"),
     "[odometry] system_id"),
    (("[peers]", "[odometry]\nendpoint = 'serial:/dev/ttyS0'\nsystem_id = 2\n[peers]"),
     "[odometry] endpoint"),
    (("[peers]", "[odometry]\nsigned = true\n[peers]"), "[odometry] signed"),
    (("[peers]", "[unit_typo]\n[peers]"), "unit_typo"),
    (("[peers]", "[mount]\nx_m = nan\n[peers]"), "[mount] x_m"),
    (("[peers]", "[mount]\nyaw_rad = inf\n[peers]"), "[mount] yaw_rad"),
    (("fx = 500", "fx = nan"), "[camera.intrinsics] fx"),
])
def test_errors_name_the_key_and_the_file(tmp_path, edit, key):
    old, new = edit
    assert old in MINIMAL
    path = _write(tmp_path, MINIMAL.replace(old, new))
    with pytest.raises(ConfigError) as err:
        load(path)
    message = str(err.value)
    assert str(path) in message
    assert key in message


def test_odometry_input(tmp_path):
    assert load(_write(tmp_path, MINIMAL)).odometry.endpoint is None  # default: not read
    cfg = load(_write(tmp_path, MINIMAL + "[odometry]\nendpoint = 'udpin:0.0.0.0:14580'\n"
                                          "system_id = 2\nmax_age_s = 0.2\n"))
    odo = cfg.odometry
    assert (odo.endpoint, odo.system_id, odo.component_id, odo.max_age_s, odo.signed) == (
        "udpin:0.0.0.0:14580", 2, None, 0.2, None)


def test_no_peers_and_shared_pairs_are_errors(tmp_path):
    no_peers = MINIMAL.replace('7 = { top = "blue", bottom = "yellow" }', "")
    with pytest.raises(ConfigError, match="peers"):
        load(_write(tmp_path, no_peers))
    twins = MINIMAL.replace('[peers]', '[peers]\n8 = { top = "blue", bottom = "yellow" }')
    with pytest.raises(ConfigError, match="share a colour pair"):
        load(_write(tmp_path, twins))


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(_write(tmp_path, "[unit\nid = "))


def test_noise_table_paths(tmp_path):
    PAPER_RANGE[2].save(tmp_path / "range.json")
    (tmp_path / "bad.json").write_text(json.dumps({"kind": "range"}))
    cfg = load(_write(tmp_path, MINIMAL + '[noise]\nrange_table = "range.json"\n'))
    rng, _ = noise_tables(cfg)
    assert rng.sigma_at(5.0) == pytest.approx(PAPER_RANGE[2].sigma_at(5.0))
    cfg = load(_write(tmp_path, MINIMAL + '[noise]\nbearing_table = "range.json"\n'))
    with pytest.raises(ConfigError, match=r"\[noise\] bearing_table.*'range' table"):
        noise_tables(cfg)
    cfg = load(_write(tmp_path, MINIMAL + '[noise]\nrange_table = "bad.json"\n'))
    with pytest.raises(ConfigError, match=r"\[noise\] range_table"):
        noise_tables(cfg)


def test_colours_table_from_colloc_colours_calibrate(tmp_path):
    """What `colloc colours calibrate` prints pastes into unit.toml and reaches the tracker."""
    from colloc.unit import config as unit_config
    from colloc.unit.loop import build_tracker

    path = tmp_path / "unit.toml"
    path.write_text('[unit]\nid = 1\ntop = "mygreen"\nbottom = "red"\n'
                    '[peers]\n2 = { top = "teal", bottom = "wine" }\n'
                    '[camera.intrinsics]\nfx = 500.0\nfy = 500.0\n'
                    '[colours]\nmygreen = { h_lo = 45, h_hi = 80, s_lo = 90, s_hi = 255, '
                    'v_lo = 50, v_hi = 255 }\nteal = [86, 99]\n'
                    'wine = { h_lo = 172, h_hi = 5, s_lo = 120, s_hi = 255, v_lo = 60, '
                    'v_hi = 255 }\n')
    cfg = unit_config.load(path)
    assert cfg.colours["wine"].h_lo == 172 and cfg.colours["teal"].h_hi == 99
    tracker = build_tracker(list(cfg.peers.values()), 256, backend="numpy", seed=0,
                            colours=cfg.colours)
    assert [c.name for c in tracker.colours] == ["teal", "wine"]
    path.write_text(path.read_text().replace("teal = [86, 99]", "teal = [86, 999]"))
    with pytest.raises(ConfigError, match=r"unit.toml:12: \[colours\] teal"):
        unit_config.load(path)
    path.write_text(path.read_text().replace("teal = [86, 999]", "teal = [86, 99]")
                    .replace('top = "teal"', 'top = "pink"'))
    with pytest.raises(ConfigError, match=r"\[peers.2\] top: unknown colour 'pink'"):
        unit_config.load(path)


def test_control_defaults_are_written_once():
    """unit.toml [control] is ControlParams, whose defaults are the loop's parts' defaults."""
    import dataclasses

    from colloc.unit import config as unit_config
    from colloc.unit.params import ControlParams, UnitParams

    assert unit_config.ControlConfig is ControlParams
    assert UnitParams.of(**dataclasses.asdict(ControlParams())) == UnitParams()


def test_reading_the_config_files_loads_no_device_or_vision_library():
    import subprocess
    import sys

    # a config check runs on a laptop or in CI with none of the robot's libraries in use
    swarm_example = EXAMPLE.parent / "swarm.example.toml"
    code = (f"import sys; from colloc.unit.config import load; load({str(EXAMPLE)!r}); "
            f"from colloc.hub import swarm; swarm.load({str(swarm_example)!r}); "
            "from colloc.sim import scenario; scenario.load('paper-stationary'); "
            "heavy = {'cv2', 'smbus2', 'serial', 'cffi', 'dynamixel_sdk', 'warp'}; "
            "loaded = heavy & {m.split('.')[0] for m in sys.modules}; "
            "assert not loaded, sorted(loaded)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
