"""What the ROS 2 messages carry, without rclpy: the ``[ros2]`` table of swarm.toml, frame and
topic names, the 6x6 covariance layout and the observation array's columns (docs/ros2.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colloc.base.config import SWARM_STYLE, Source, Table, read_fields, read_file
from colloc.base.errors import ConfigError

# variance given to what a planar estimate does not estimate (z, roll, pitch): large, the ROS
# convention for "do not use" (REP-145 style consumers such as robot_localization ignore it)
UNESTIMATED_VAR = 1e6
# the columns of one row of /colloc/observations (std_msgs/Float64MultiArray, row-major)
OBSERVATION_FIELDS = ("observer_id", "target_id", "t_capture_s", "range_m", "bearing_rad",
                      "var_range_m2", "var_bearing_rad2")


@dataclass
class Ros2Config:
    """The ``[ros2]`` table; every key optional. ``{robot}`` and ``{id}`` are substituted."""

    node_name: str = "colloc"
    map_frame: str = "map"  # REP-105: fixed world frame, here the anchors' frame
    base_frame: str = "{robot}/base_link"
    robot_name: str = "robot{id}"
    rate_hz: float = 10.0  # poses per robot per second
    odometry_in: str = "/{robot}/odom"  # wheel odometry topic; "" for none
    tf: bool = True  # /tf (needs the tf2_msgs wheel; else said once on stderr)

    def robot(self, uid: int) -> str:
        return self.robot_name.format(id=uid)

    def frame(self, uid: int) -> str:
        return self.base_frame.format(robot=self.robot(uid), id=uid)

    def topic(self, uid: int, leaf: str) -> str:
        return f"/{self.robot(uid)}/colloc/{leaf}"

    def odometry_topic(self, uid: int) -> str | None:
        if not self.odometry_in:
            return None
        return self.odometry_in.format(robot=self.robot(uid), id=uid)


def load(path: str | Path) -> Ros2Config:
    """The ``[ros2]`` table of a swarm.toml (absent: the defaults)."""
    data, text = read_file(path)
    return from_dict(data.get("ros2", {}), str(path), text=text)


def from_dict(table: dict, source: str = "", *, text: str | None = None) -> Ros2Config:
    """Validate a ``[ros2]`` table (colloc.base.config's reader, swarm.toml's wording);
    ``source`` names the file in errors, ``text`` lets them name the line."""
    root = Table(Source(Path(source or "swarm.toml"), text, SWARM_STYLE, name=source),
                 {"ros2": table})
    cfg = Ros2Config(**read_fields(root.sub("ros2"), Ros2Config, {
        "rate_hz": (lambda v: 0 < v <= 200, "must be > 0 and at most 200")}))
    where = f"{source}: [ros2]" if source else "[ros2]"
    try:
        cfg.frame(1), cfg.odometry_topic(1)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"{where}: a name may use {{robot}} and {{id}} only: {exc}") from None
    if not cfg.map_frame or not cfg.frame(1):
        raise ConfigError(f"{where}: frame names must not be empty")
    return cfg


def covariance_6x6(cov3: np.ndarray) -> list[float]:
    """The fused 3x3 over (x, y, phi) as ROS's row-major 6x6 over (x, y, z, roll, pitch, yaw):
    x, y and yaw rows/columns 0, 1 and 5; z, roll, pitch unestimated (large variance)."""
    c = np.asarray(cov3, dtype=float)
    out = np.zeros((6, 6))
    idx = (0, 1, 5)
    for i, a in enumerate(idx):
        for j, b in enumerate(idx):
            out[a, b] = c[i, j]
    for k in (2, 3, 4):
        out[k, k] = UNESTIMATED_VAR
    return out.reshape(-1).tolist()


def yaw_quaternion(phi_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by phi about z (REP-103: z up, yaw counter-clockwise)."""
    return 0.0, 0.0, math.sin(phi_rad / 2.0), math.cos(phi_rad / 2.0)


def body_velocity(vel_world_mps, phi_rad: float) -> tuple[float, float]:
    """A world-frame velocity in the robot's own frame (Odometry's twist is in child_frame_id)."""
    vx, vy = float(vel_world_mps[0]), float(vel_world_mps[1])
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    return c * vx + s * vy, -s * vx + c * vy


def ellipse_2sigma(cov_xy: np.ndarray) -> tuple[float, float, float]:
    """(diameter along the major axis, along the minor axis, major axis angle) of the 2-sigma
    ellipse of a 2x2 position covariance, in metres and radians."""
    vals, vecs = np.linalg.eigh(np.asarray(cov_xy, dtype=float))
    vals = np.maximum(vals, 0.0)
    major = vecs[:, 1]
    return (4.0 * math.sqrt(vals[1]), 4.0 * math.sqrt(vals[0]),
            math.atan2(float(major[1]), float(major[0])))
