"""The hub's ROS 2 face: ``colloc-ros2 --config swarm.toml`` (or ``colloc-hub --ros2``).

A :class:`Ros2Bridge` wraps a running :class:`colloc.hub.node.Hub`: after each turn of the hub's
loop it publishes, per robot (every unit that is not an anchor),

- ``/<robot>/colloc/odom`` nav_msgs/Odometry and ``/<robot>/colloc/pose``
  geometry_msgs/PoseWithCovarianceStamped: frame ``map`` (the anchors' frame, REP-105), child
  ``<robot>/base_link``, the fused covariance in ROS's 6x6 layout, stamped with the estimate's
  time; reliable QoS;
- ``/tf`` (tf2_msgs/TFMessage, map -> <robot>/base_link) when the tf2_msgs wheel is installed;

and for the swarm ``/colloc/markers`` (visualization_msgs/MarkerArray: every unit's landmark and
each robot's 2-sigma ellipse, for RViz), ``/colloc/observations`` (std_msgs/Float64MultiArray,
one row per observation, columns ``layout.OBSERVATION_FIELDS``; sensor-data QoS) and
``/diagnostics`` (diagnostic_msgs/DiagnosticArray: each unit's state, fps, faults, last fix age).
It subscribes each robot's wheel odometry (``/<robot>/odom``, nav_msgs/Odometry) and passes it to
fusion as the MAVLink path does (recorded in the tlog as COLLOC_ODOMETRY, so replay sees it).
"""

from __future__ import annotations

import math
import sys
import time

from colloc.base.errors import ConfigError
from colloc.ros2 import layout

LANDMARK_RADIUS_M = 0.053
LANDMARK_HEIGHT_M = 0.2
MARKER_PERIOD_S = 0.5
DIAGNOSTIC_PERIOD_S = 1.0
STALE_FIX_S = 5.0  # a robot without a fix for this long is reported as WARN


def import_rclpy():
    """rclpy, or a ConfigError that says how to get it."""
    try:
        import rclpy
    except ImportError as exc:
        raise ConfigError("ROS 2 output needs rclpy: pip install 'colloc[ros2]' (ROS 2 wheels "
                          f"from the package index; docs/ros2.md) -- {exc}") from None
    return rclpy


def _stamp(msg_stamp, t_us: int) -> None:
    msg_stamp.sec = int(t_us // 1_000_000)
    msg_stamp.nanosec = int(t_us % 1_000_000) * 1000


def _t_us(stamp) -> int:
    return int(stamp.sec) * 1_000_000 + int(stamp.nanosec) // 1000


class Ros2Bridge:
    """Publishes what ``hub`` fuses; call :meth:`poll` after every ``hub.step()``."""

    def __init__(self, hub, cfg: layout.Ros2Config | None = None, out=sys.stderr):
        rclpy = import_rclpy()
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import (
            DurabilityPolicy,
            HistoryPolicy,
            QoSProfile,
            ReliabilityPolicy,
            qos_profile_sensor_data,
        )
        from std_msgs.msg import Float64MultiArray
        from visualization_msgs.msg import MarkerArray

        self.hub, self.cfg = hub, cfg or layout.Ros2Config()
        self._out = out
        self._own_context = not rclpy.ok()
        if self._own_context:
            rclpy.init(args=None)
        self.node = rclpy.create_node(self.cfg.node_name)
        self._rclpy = rclpy
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        anchors = hub.cfg.anchors
        self.robots = [uid for uid in hub.cfg.unit_ids if uid not in anchors]
        self._odom_pub = {uid: self.node.create_publisher(
            Odometry, self.cfg.topic(uid, "odom"), reliable) for uid in self.robots}
        self._pose_pub = {uid: self.node.create_publisher(
            PoseWithCovarianceStamped, self.cfg.topic(uid, "pose"), reliable)
            for uid in self.robots}
        self._markers = self.node.create_publisher(MarkerArray, "/colloc/markers", reliable)
        # observations are sensor data: a late one is worth nothing, best effort
        self._obs_pub = self.node.create_publisher(Float64MultiArray, "/colloc/observations",
                                                   qos_profile_sensor_data)
        self._diag = self.node.create_publisher(DiagnosticArray, "/diagnostics", reliable)
        self._tf = None
        if self.cfg.tf:
            try:
                from tf2_msgs.msg import TFMessage
            except ImportError:
                print("colloc-ros2: tf2_msgs is not installed (no wheel on the package index): "
                      "no /tf; the poses are on /<robot>/colloc/odom and .../pose",
                      file=self._out)
            else:
                tf_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                                    reliability=ReliabilityPolicy.RELIABLE,
                                    durability=DurabilityPolicy.VOLATILE)
                self._tf = self.node.create_publisher(TFMessage, "/tf", tf_qos)
        # best effort subscribers hear reliable and best-effort publishers alike
        self._odom_subs = []
        self.odometry_in = dict.fromkeys(self.robots, 0)
        for uid in self.robots:
            topic = self.cfg.odometry_topic(uid)
            if topic:
                self._odom_subs.append(self.node.create_subscription(
                    Odometry, topic, self._odometry_callback(uid), qos_profile_sensor_data))
        from colloc.mavlink import dialect

        self._dialect = dialect.load()
        self._encoders: dict[int, object] = {}
        self.published = dict.fromkeys(self.robots, 0)
        self._period_s = 1.0 / self.cfg.rate_hz
        self._next_pose = self._next_markers = self._next_diag = time.monotonic()
        self._last: dict[int, object] = {}
        # as the autopilot streams: the robot's reference point, not the sensor's axis
        self._mounts = {u.unit_id: (u.mount_offset_m, u.mount_yaw_rad, u.z_m)
                        for u in hub.cfg.units}

    # wheel odometry in ---------------------------------------------------------------------
    def _odometry_callback(self, uid: int):
        def on_odometry(msg) -> None:
            t_us = _t_us(msg.header.stamp) or self.hub.clock_us()
            self.feed_odometry(uid, t_us, msg.twist.twist.linear.x, msg.twist.twist.angular.z)
        return on_odometry

    def feed_odometry(self, uid: int, t_us: int, v_mps: float, omega_radps: float) -> None:
        """As a unit's COLLOC_ODOMETRY: through the tlog first (float32 fields, as replay will
        decode them), then the engine."""
        from colloc.hub.node import feed_odometry
        from colloc.mavlink import codec
        from colloc.transport.bus import pack

        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            return
        mav = self._encoders.get(uid)
        if mav is None:  # the robot's own system id: replay checks unit_id == sender
            mav = self._encoders[uid] = self._dialect.MAVLink(None, srcSystem=uid,
                                                              srcComponent=191)
        frame = pack(mav, mav.colloc_odometry_encode(int(t_us), float(v_mps),
                                                     float(omega_radps), uid))
        if self.hub.tlog is not None:
            self.hub.tlog.write(frame)
        feed_odometry(self.hub.engine, codec.decode(frame))
        self.odometry_in[uid] += 1

    # out ---------------------------------------------------------------------------------
    def poll(self) -> None:
        self._rclpy.spin_once(self.node, timeout_sec=0.0)
        arrivals = getattr(self.hub.listener, "arrivals", [])
        obs = [o for o in arrivals if hasattr(o, "range_m")]
        if obs:
            self.publish_observations(obs)
        now = time.monotonic()
        if now >= self._next_pose:
            self._next_pose = max(self._next_pose + self._period_s, now)
            self.publish_poses(self.hub.clock_us())
        if now >= self._next_markers:
            self._next_markers = now + MARKER_PERIOD_S
            self.publish_markers(self.hub.clock_us())
        if now >= self._next_diag:
            self._next_diag = now + DIAGNOSTIC_PERIOD_S
            self.publish_diagnostics(self.hub.clock_us())

    def publish_poses(self, t_us: int) -> None:
        from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
        from nav_msgs.msg import Odometry

        from colloc.transport.pose_out import robot_pose_from_sensor

        transforms = []
        for uid in self.robots:
            est = self.hub.estimate(uid, t_us)  # recorded in the tlog: replay makes it too
            if est is None or not est.valid:
                continue  # no fix, or lost: nothing a ROS consumer should fuse
            self._last[uid] = est  # the sensor's pose: where its landmark is (markers)
            offset, mount_yaw, z_m = self._mounts.get(uid, ((0.0, 0.0, 0.0), 0.0, 0.0))
            pose2, cov3 = robot_pose_from_sensor(est, offset, mount_yaw)
            phi = float(pose2.phi_rad)
            qx, qy, qz, qw = layout.yaw_quaternion(phi)
            cov = layout.covariance_6x6(cov3)
            odo = Odometry()
            _stamp(odo.header.stamp, est.t_us)
            odo.header.frame_id = self.cfg.map_frame
            odo.child_frame_id = self.cfg.frame(uid)
            p = odo.pose.pose
            p.position.x, p.position.y, p.position.z = (float(pose2.x_m), float(pose2.y_m),
                                                        float(z_m))
            p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = qx, qy, qz, qw
            odo.pose.covariance = cov
            vx, vy = layout.body_velocity(est.vel_mps, phi)
            odo.twist.twist.linear.x, odo.twist.twist.linear.y = vx, vy
            # the twist is a by-product of the track, not a measurement: marked unestimated
            odo.twist.covariance = [layout.UNESTIMATED_VAR if i % 7 == 0 else 0.0
                                    for i in range(36)]
            self._odom_pub[uid].publish(odo)
            pose = PoseWithCovarianceStamped()
            pose.header = odo.header
            pose.pose = odo.pose
            self._pose_pub[uid].publish(pose)
            self.published[uid] += 1
            if self._tf is not None:
                tf = TransformStamped()
                tf.header = odo.header
                tf.child_frame_id = odo.child_frame_id
                tf.transform.translation.x = p.position.x
                tf.transform.translation.y = p.position.y
                tf.transform.translation.z = p.position.z
                tf.transform.rotation = p.orientation
                transforms.append(tf)
        if transforms:
            from tf2_msgs.msg import TFMessage

            self._tf.publish(TFMessage(transforms=transforms))

    def publish_observations(self, observations) -> None:
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension

        n, k = len(observations), len(layout.OBSERVATION_FIELDS)
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label="observation", size=n, stride=n * k),
                          MultiArrayDimension(label=",".join(layout.OBSERVATION_FIELDS), size=k,
                                              stride=k)]
        data = []
        for o in observations:
            data += [float(o.observer_id), float(o.target_id), o.t_capture_us / 1e6,
                     float(o.range_m), float(o.bearing_rad), float(o.var_range_m2),
                     float(o.var_bearing_rad2)]
        msg.data = data
        self._obs_pub.publish(msg)

    def _unit_poses(self):
        """(uid, Pose2, 3x3 cov or None, anchor?) of every unit with a known pose."""
        for uid, a in self.hub.cfg.anchors.items():
            yield uid, a.pose, None, True
        for uid in self.robots:
            est = self._last.get(uid)
            if est is not None:
                yield uid, est.pose, est.cov, False

    def publish_markers(self, t_us: int) -> None:
        import numpy as np
        from visualization_msgs.msg import Marker, MarkerArray

        markers = []
        for uid, pose, cov, anchor in self._unit_poses():
            grey = 0.6 if anchor else 0.0
            base = dict(frame_id=self.cfg.map_frame, x=float(pose.x_m), y=float(pose.y_m))
            m = self._marker(Marker.CYLINDER, "colloc_landmarks", uid, t_us, **base)
            m.pose.position.z = LANDMARK_HEIGHT_M / 2
            m.scale.x = m.scale.y = 2 * LANDMARK_RADIUS_M
            m.scale.z = LANDMARK_HEIGHT_M
            m.color.r, m.color.g, m.color.b, m.color.a = grey, grey, 1.0 - 0.4 * grey, 1.0
            markers.append(m)
            label = self._marker(Marker.TEXT_VIEW_FACING, "colloc_labels", uid, t_us, **base)
            label.pose.position.z = LANDMARK_HEIGHT_M + 0.15
            label.scale.z = 0.15
            label.color.r = label.color.g = label.color.b = label.color.a = 1.0
            label.text = f"{'anchor' if anchor else self.cfg.robot(uid)} {uid}"
            markers.append(label)
            if cov is not None:
                major, minor, angle = layout.ellipse_2sigma(np.asarray(cov)[:2, :2])
                e = self._marker(Marker.CYLINDER, "colloc_2sigma", uid, t_us, **base)
                e.pose.orientation.z, e.pose.orientation.w = math.sin(angle / 2), math.cos(
                    angle / 2)
                e.scale.x, e.scale.y, e.scale.z = max(major, 1e-3), max(minor, 1e-3), 0.01
                e.color.r, e.color.g, e.color.b, e.color.a = 1.0, 0.5, 0.0, 0.4
                markers.append(e)
        self._markers.publish(MarkerArray(markers=markers))

    @staticmethod
    def _marker(kind, ns, uid, t_us, frame_id, x, y):
        from visualization_msgs.msg import Marker

        m = Marker()
        _stamp(m.header.stamp, t_us)
        m.header.frame_id = frame_id
        m.ns, m.id, m.type, m.action = ns, uid, kind, Marker.ADD
        m.pose.position.x, m.pose.position.y = x, y
        m.pose.orientation.w = 1.0
        return m

    def publish_diagnostics(self, t_us: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        from colloc.base.types import TrackState
        from colloc.hub.node import state_name

        statuses = []
        for uid in self.hub.cfg.unit_ids:
            st = self.hub.unit_status.get(uid)
            fix = self.hub.last_fix_us.get(uid)
            age_s = None if fix is None else (t_us - fix) / 1e6
            values = {"last_fix_age_s": "never" if age_s is None else f"{age_s:.2f}",
                      "anchor": str(uid in self.hub.cfg.anchors).lower()}
            level, message = DiagnosticStatus.OK, "ok"
            if uid in self.odometry_in:
                values["odometry_in"] = str(self.odometry_in[uid])
                values["poses_published"] = str(self.published[uid])
                if age_s is None or age_s > STALE_FIX_S:
                    level, message = DiagnosticStatus.WARN, "no recent fix"
            if st is None:
                level, message = max(level, DiagnosticStatus.WARN), "no unit status received"
            else:
                values.update(state=state_name(st.state), fps=f"{st.frame_rate_hz:.1f}",
                              lidar_faults=str(st.lidar_faults),
                              servo_faults=str(st.servo_faults),
                              camera_faults=str(st.camera_faults))
                if st.state is TrackState.FAULT:
                    level, message = DiagnosticStatus.ERROR, "unit reports a fault"
            statuses.append(DiagnosticStatus(
                level=level, name=f"colloc: unit {uid}", message=message,
                hardware_id=f"colloc-unit-{uid}",
                values=[KeyValue(key=k, value=v) for k, v in values.items()]))
        msg = DiagnosticArray(status=statuses)
        _stamp(msg.header.stamp, t_us)
        self._diag.publish(msg)

    def close(self) -> None:
        self.node.destroy_node()
        if self._own_context and self._rclpy.ok():
            self._rclpy.shutdown()
