"""Scenario files: the built-ins load; mistakes name the key and the file."""

import pytest

from colloc.base.errors import ConfigError
from colloc.sim.scenario import available, load

GOOD = """
name = "mine"
[area]
x_m = [0.0, 5.0]
y_m = [0.0, 5.0]
[[unit]]
id = 1
top = "green"
bottom = "red"
trajectory = { kind = "static", pose = [1.0, 1.0, 0.0] }
[[unit]]
id = 2
top = "blue"
bottom = "yellow"
trajectory = { kind = "waypoints", speed_mps = 0.2 }
"""


def test_builtin_scenarios_load():
    names = available()
    assert {"paper-stationary", "paper-zigzag", "intercal", "swarm"} <= set(names)
    for name in names:
        sc = load(name)
        assert sc.units and sc.evaluation["kind"]
    swarm = load("swarm")
    assert sum(not u.anchor for u in swarm.units) >= 8 and sum(u.anchor for u in swarm.units) >= 2
    st = load("paper-stationary")
    assert len(st.unit(3).trajectory["positions"]) == 90
    assert st.landmark.radius_m == 0.053 and st.landmark.height_m == 0.2


def test_a_file_by_path(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(GOOD)
    sc = load(p)
    assert sc.name == "mine" and [u.id for u in sc.units] == [1, 2]


@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace('x_m = [0.0, 5.0]', 'x_m = [5.0, 0.0]'), "area.x_m"),
    (lambda t: t.replace('top = "green"', 'top = 3'), "unit[0].top"),
    (lambda t: t.replace('pose = [1.0, 1.0, 0.0]', 'pose = [1.0, 1.0]'), "unit[0].trajectory.pose"),
    (lambda t: t.replace('kind = "waypoints"', 'kind = "teleport"'), "unit[1].trajectory.kind"),
    (lambda t: t.replace('speed_mps = 0.2', 'speed_mps = -0.2'),
     "unit[1].trajectory.speed_mps"),
    (lambda t: t.replace('id = 2', 'id = 1'), "unit"),
    (lambda t: t + '\n[camera]\nwidht_px = 320\n', "camera.widht_px"),
    (lambda t: t + '\n[lidar]\ndivergence_rad = 0\n', "lidar.divergence_rad"),
    (lambda t: t + '\n[[fault]]\nkind = "lidar_bus_error"\nunit = 9\nrate = 0.1\n',
     "fault[0].unit"),
    (lambda t: t.replace('bottom = "red"', 'bottom = "green"'), "unit[0].bottom"),
    (lambda t: t.replace('[area]', '[areaa]'), "areaa"),
])
def test_errors_name_the_key_and_the_file(tmp_path, edit, key):
    p = tmp_path / "bad.toml"
    p.write_text(edit(GOOD))
    with pytest.raises(ConfigError) as err:
        load(p)
    assert str(p) in str(err.value) and f"'{key}'" in str(err.value)


def test_missing_key_and_bad_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(GOOD.replace('bottom = "red"\n', ""))
    with pytest.raises(ConfigError, match=r"unit\[0\]\.bottom': missing"):
        load(p)
    p.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(p)


def test_unknown_name_lists_the_builtins():
    with pytest.raises(ConfigError, match="paper-stationary"):
        load("no-such-scenario")
