"""colloc-ros2 in one process, a plain rclpy node in this one: values, frames, covariance
layout, rate, markers, observations, diagnostics and wheel odometry in, over Fast DDS on
loopback. Skipped when the ROS 2 extra (rclpy) is not installed."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="ROS 2 extra not installed: pip install "
                                             "'colloc[ros2]' (rclpy from the package index)")

from colloc.base.types import Observation  # noqa: E402
from colloc.ros2 import layout  # noqa: E402
from colloc.transport.bus import ObservationPublisher  # noqa: E402

KEY = bytes(range(32))
ANCHORS = {1: (0.0, 0.0, 0.0), 2: (4.0, 0.0, math.pi / 2)}
ROBOT, TRUTH = 3, (2.0, 1.5, 0.3)
RATE_HZ = 20.0
MOUNT_FORWARD_M = 0.1  # the unit sits 10 cm ahead of the robot's reference point

CONFIG = """
[swarm]
listen = "udpin:127.0.0.1:{port}"
key_file = "swarm.key"
tlog = "hub.tlog"
status_period_s = 0

[ros2]
rate_hz = {rate}
base_frame = "{{robot}}/base_link"

[[unit]]
id = 3
mount_offset_m = [{mount}, 0.0, 0.0]

[[anchor]]
id = 1
x_m = 0.0
y_m = 0.0
phi_rad = 0.0

[[anchor]]
id = 2
x_m = 4.0
y_m = 0.0
phi_rad = {phi2}
"""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sighting(a, b) -> tuple[float, float]:
    """Exact (range, bearing) from pose a to position b."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    return math.hypot(dx, dy), math.remainder(math.atan2(dy, dx) - a[2], 2 * math.pi)


def _observations(t_us: int):
    for aid, pose in ANCHORS.items():
        yield aid, Observation(aid, ROBOT, t_us, *_sighting(pose, TRUTH), 1e-4, 1e-5)
        # the robot sees the anchors too: that gives its heading
        yield ROBOT, Observation(ROBOT, aid, t_us, *_sighting(TRUTH, pose), 1e-4, 1e-5)


@pytest.mark.timeout(120)
def test_ros2_node_publishes_poses_frames_covariance_rate(tmp_path, monkeypatch):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data
    from std_msgs.msg import Float64MultiArray
    from visualization_msgs.msg import MarkerArray

    port = _free_port()
    (tmp_path / "swarm.key").write_text(KEY.hex())
    (tmp_path / "swarm.toml").write_text(CONFIG.format(port=port, rate=RATE_HZ,
                                                       phi2=ANCHORS[2][2],
                                                       mount=MOUNT_FORWARD_M))
    # a DDS domain of its own: other ROS tests on this machine must not cross-talk
    env = dict(os.environ, ROS_DOMAIN_ID=str(1 + os.getpid() % 100),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    for name in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(name, env[name])
    hub = subprocess.Popen([sys.executable, "-m", "colloc.apps.hub", "--ros2", "--config",
                            str(tmp_path / "swarm.toml"), "--quiet", "--duration", "90"],
                           cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    pubs = {uid: ObservationPublisher([f"udpout:127.0.0.1:{port}"], KEY, system_id=uid)
            for uid in (1, 2, ROBOT)}
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("colloc_test_listener", context=context)
    got = {"odom": [], "pose": [], "markers": [], "obs": [], "diag": []}
    node.create_subscription(Odometry, f"/robot{ROBOT}/colloc/odom",
                             got["odom"].append, 50)
    node.create_subscription(PoseWithCovarianceStamped, f"/robot{ROBOT}/colloc/pose",
                             got["pose"].append, 50)
    node.create_subscription(MarkerArray, "/colloc/markers", got["markers"].append, 10)
    node.create_subscription(Float64MultiArray, "/colloc/observations", got["obs"].append,
                             qos_profile_sensor_data)
    node.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 10)
    wheel = node.create_publisher(Odometry, f"/robot{ROBOT}/odom", 10)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        deadline, next_send = time.monotonic() + 80, 0.0
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_send:
                next_send = now + 0.05
                t_us = time.time_ns() // 1000
                for uid, obs in _observations(t_us):
                    pubs[uid].send(obs)
                odo = Odometry()  # standing still: v = 0, omega = 0
                odo.header.stamp.sec, odo.header.stamp.nanosec = divmod(t_us, 1_000_000)
                odo.header.stamp.nanosec *= 1000
                wheel.publish(odo)
            executor.spin_once(timeout_sec=0.01)
            diag_odo = [int(kv.value) for d in got["diag"] for s in d.status
                        if s.name == f"colloc: unit {ROBOT}" for kv in s.values
                        if kv.key == "odometry_in"]
            if len(got["odom"]) >= 60 and got["markers"] and got["obs"] and diag_odo and \
                    max(diag_odo) > 0:
                break
            assert hub.poll() is None, hub.communicate()[0][-3000:]
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        for p in pubs.values():
            p.close()
        hub.send_signal(signal.SIGINT)
        out, _ = hub.communicate(timeout=30)
    assert hub.returncode == 0, out[-3000:]
    assert "tf2_msgs is not installed" in out or "tf2" not in out  # said once when absent
    odom = got["odom"]
    assert len(odom) >= 60, (len(odom), out[-2000:])
    last = odom[-1]
    # REP-105 frames, as configured
    assert last.header.frame_id == "map" and last.child_frame_id == f"robot{ROBOT}/base_link"
    # values: exact sightings from two anchors put the unit at its true pose; the message
    # carries the robot's reference point, the mount offset behind it
    p = last.pose.pose
    robot_xy = (TRUTH[0] - MOUNT_FORWARD_M * math.cos(TRUTH[2]),
                TRUTH[1] - MOUNT_FORWARD_M * math.sin(TRUTH[2]))
    assert math.hypot(p.position.x - robot_xy[0], p.position.y - robot_xy[1]) < 0.03
    yaw = 2 * math.atan2(p.orientation.z, p.orientation.w)
    assert abs(math.remainder(yaw - TRUTH[2], 2 * math.pi)) < 0.05
    # the fused covariance in ROS's 6x6 layout over (x, y, z, roll, pitch, yaw)
    c = np.array(last.pose.covariance).reshape(6, 6)
    assert np.allclose(c, c.T)
    assert 0 < c[0, 0] < 0.01 and 0 < c[1, 1] < 0.01 and 0 < c[5, 5] < math.pi ** 2
    assert [c[k, k] for k in (2, 3, 4)] == [layout.UNESTIMATED_VAR] * 3
    assert np.all(c[2:5, [0, 1, 5]] == 0)
    assert np.all(np.linalg.eigvalsh(c[np.ix_([0, 1, 5], [0, 1, 5])]) > 0)
    # the pose topic carries the same pose and covariance, stamped alike
    def key(m):
        return m.header.stamp.sec, m.header.stamp.nanosec

    poses = {key(m): m for m in got["pose"]}
    both = [m for m in odom if key(m) in poses]
    assert len(both) >= len(odom) - 5  # the last few may still be in flight
    for m in both:
        twin = poses[key(m)]
        assert twin.header.frame_id == "map"
        assert twin.pose.pose == m.pose.pose
        assert list(twin.pose.covariance) == list(m.pose.covariance)
    # rate: from the stamps (capture times), not this loaded machine's delivery times
    t = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in odom])
    period = float(np.median(np.diff(t)))
    assert 0.5 / RATE_HZ < period < 2.0 / RATE_HZ, period
    # RViz markers: every unit's landmark, the robot's 2-sigma ellipse
    ns = {(m.ns, m.id) for arr in got["markers"] for m in arr.markers}
    assert {("colloc_landmarks", u) for u in (1, 2, ROBOT)} <= ns
    assert ("colloc_2sigma", ROBOT) in ns
    # raw observations: the documented columns
    msg = got["obs"][-1]
    assert msg.layout.dim[1].label == ",".join(layout.OBSERVATION_FIELDS)
    rows = np.array(msg.data).reshape(-1, len(layout.OBSERVATION_FIELDS))
    assert set(rows[:, 0].astype(int)) <= {1, 2, ROBOT} and np.all(rows[:, 3] > 0)
    # diagnostics per unit; the wheel odometry published here reached fusion
    names = {s.name for d in got["diag"] for s in d.status}
    assert {f"colloc: unit {u}" for u in (1, 2, ROBOT)} <= names
    assert diag_odo and max(diag_odo) > 0
    # the odometry went through the tlog: replay re-runs this session bit for bit
    replay = subprocess.run([sys.executable, "-m", "colloc", "replay", "hub.tlog"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0 and "bit-identical" in replay.stdout, replay.stdout
