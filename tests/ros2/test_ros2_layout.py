"""The ROS 2 layout without rclpy: the [ros2] table, names, the 6x6 covariance, ellipses."""

import math

import numpy as np
import pytest

from colloc.base.errors import ConfigError
from colloc.ros2 import layout


def test_covariance_6x6_places_x_y_yaw_and_marks_the_rest_unestimated():
    cov3 = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, 0.003], [0.002, 0.003, 0.25]])
    c = np.array(layout.covariance_6x6(cov3)).reshape(6, 6)
    assert c[0, 0] == 0.04 and c[1, 1] == 0.09 and c[5, 5] == 0.25
    assert c[0, 1] == c[1, 0] == 0.01 and c[0, 5] == c[5, 0] == 0.002 and c[1, 5] == 0.003
    # z, roll, pitch: a large variance on the diagonal, nothing off it
    assert np.array_equal(c[2:5], np.eye(6)[2:5] * layout.UNESTIMATED_VAR)
    assert np.array_equal(c, c.T)


def test_frames_topics_and_quaternion():
    cfg = layout.from_dict({"robot_name": "bot{id}", "map_frame": "world"})
    assert cfg.frame(3) == "bot3/base_link" and cfg.topic(3, "odom") == "/bot3/colloc/odom"
    assert cfg.odometry_topic(3) == "/bot3/odom"
    assert layout.from_dict({"odometry_in": ""}).odometry_topic(3) is None
    x, y, z, w = layout.yaw_quaternion(math.pi / 2)
    assert (x, y) == (0.0, 0.0) and z == pytest.approx(w) == pytest.approx(math.sqrt(0.5))
    vx, vy = layout.body_velocity((0.0, 1.0), math.pi / 2)  # driving north, facing north
    assert vx == pytest.approx(1.0) and vy == pytest.approx(0.0, abs=1e-12)


def test_ellipse_2sigma():
    major, minor, angle = layout.ellipse_2sigma(np.diag([0.01, 0.04]))
    assert major == pytest.approx(0.8) and minor == pytest.approx(0.4)
    assert abs(math.cos(angle)) == pytest.approx(0.0, abs=1e-9)  # the long axis along y


@pytest.mark.parametrize("table, text", [({"rate": 5}, "unknown key 'rate'"),
                                         ({"rate_hz": 0}, "rate_hz"),
                                         ({"tf": "yes"}, "tf must be"),
                                         ({"base_frame": "{robot}/{x}"}, "{robot} and {id}"),
                                         ({"map_frame": ""}, "must not be empty")])
def test_bad_ros2_tables(table, text):
    with pytest.raises(ConfigError, match=text.replace("{", r"\{").replace("}", r"\}")):
        layout.from_dict(table)


def test_swarm_toml_with_a_ros2_table_loads(tmp_path):
    from colloc.hub import swarm

    path = tmp_path / "swarm.toml"
    path.write_text('[ros2]\nrate_hz = 5.0\n\n[[anchor]]\nid = 1\nx_m = 0.0\ny_m = 0.0\n'
                    'phi_rad = 0.0\n\n[[unit]]\nid = 2\n')
    assert swarm.load(path).unit_ids
    assert layout.load(path).rate_hz == 5.0


def test_the_core_never_imports_rclpy():
    import subprocess
    import sys

    code = ("import sys, colloc.hub.node, colloc.apps.hub, colloc.apps.hub_extras, "
            "colloc.ros2.layout, colloc.apps.cli; "
            "assert 'rclpy' not in sys.modules and 'rerun' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_without_the_extras_the_hub_says_what_to_install(monkeypatch, tmp_path):
    import sys
    import types

    from colloc.apps import hub_extras

    monkeypatch.setitem(sys.modules, "rclpy", None)  # import rclpy -> ImportError
    monkeypatch.setitem(sys.modules, "rerun", None)
    (tmp_path / "swarm.toml").write_text("")
    hub = types.SimpleNamespace()
    with pytest.raises(ConfigError, match=r"pip install 'colloc\[ros2\]'"):
        hub_extras.attach(hub, types.SimpleNamespace(ros2=True, view=None, record=None,
                                                     config=str(tmp_path / "swarm.toml")))
    with pytest.raises(ConfigError, match=r"pip install 'colloc\[view\]'"):
        hub_extras.attach(hub, types.SimpleNamespace(ros2=False, view="9090", record=None,
                                                     config=str(tmp_path / "swarm.toml")))
