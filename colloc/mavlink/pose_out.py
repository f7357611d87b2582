"""Pose out to a robot's autopilot: a steady, deadline-scheduled MAVLink stream.

Per robot, ODOMETRY (#331) and/or VISION_POSITION_ESTIMATE (#102) at ``rate_hz`` (default 30),
each stamped with the time the estimate is predicted to, plus HEARTBEAT at 1 Hz as
MAV_TYPE_ONBOARD_CONTROLLER from a companion component. Between fixes the stream keeps going:
at every send the streamer asks its ``source`` (the fusion engine) for the estimate at that
instant, or extrapolates the last ``update()`` at constant velocity.

Frames: ODOMETRY goes out with frame_id MAV_FRAME_LOCAL_NED and child_frame_id
MAV_FRAME_BODY_FRD, what PX4 (>= 1.14) and ArduPilot accept from an external source. MAVSDK's
Telemetry reports frame ids other than BODY_NED / VISION_NED / ESTIM_NED as UNDEF, but keeps
position, quaternion and covariance intact (tests/mavlink/test_mavsdk.py); ``frame="vision_ned"``
sends MAV_FRAME_VISION_NED instead for older PX4 builds and tools that want a named frame.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np

from colloc.errors import ConfigError
from colloc.mavlink import dialect
from colloc.mavlink.bus import pack
from colloc.mavlink.signing import setup_signing
from colloc.types import Pose2, PoseEstimate, wrap_angle

COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER: the companion computer
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_VISION_NED = 16
MAV_ESTIMATOR_TYPE_VISION = 2
FRAMES = {"local_ned": MAV_FRAME_LOCAL_NED, "vision_ned": MAV_FRAME_VISION_NED}
MESSAGES = ("odometry", "vision_position_estimate")
HEARTBEAT_PERIOD_S = 1.0


def enu_to_ned(x_m, y_m, z_m, phi_rad):
    """colloc world (x east, y north, z up, phi CCW from east) -> MAVLink local NED.

    Returns (north_m, east_m, down_m, yaw_rad) with north = y, east = x, down = -z and
    yaw = pi/2 - phi wrapped to (-pi, pi] (clockwise from north).
    """
    return y_m, x_m, -z_m, wrap_angle(math.pi / 2.0 - phi_rad)


def planar_cov_to_ned(cov_xyphi: np.ndarray) -> np.ndarray:
    """3x3 covariance over (x, y, phi) ENU -> over (north, east, yaw): J C J^T, J = d(n,e,yaw)."""
    J = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return J @ np.asarray(cov_xyphi, dtype=float) @ J.T


def upper_triangle_6x6(cov6: np.ndarray) -> list[float]:
    """Row-major upper triangle of a 6x6 matrix: the 21 floats MAVLink expects."""
    iu = np.triu_indices(6)
    return [float(v) for v in np.asarray(cov6)[iu]]


def robot_pose_from_sensor(est: PoseEstimate, mount_offset_m,
                           mount_yaw_rad: float = 0.0) -> tuple[Pose2, np.ndarray]:
    """The robot's reference point and heading from the sensor's fused pose.

    ``mount_offset_m`` = (forward, left, up) of the sensor's rotation axis in the robot body
    frame; ``mount_yaw_rad`` = the sensor's zero direction (encoder 0) relative to the robot's
    forward axis, counter-clockwise. phi = phi_sensor - mount_yaw; p_robot = p_sensor -
    R(phi) [fx, fy]; its covariance is J C J^T with J = [[1, 0, dpx/dphi], [0, 1, dpy/dphi],
    [0, 0, 1]] (a constant yaw offset does not change the covariance).
    """
    fx, fy = float(mount_offset_m[0]), float(mount_offset_m[1])
    phi = wrap_angle(est.pose.phi_rad - float(mount_yaw_rad))
    c, s = math.cos(phi), math.sin(phi)
    x = est.pose.x_m - (c * fx - s * fy)
    y = est.pose.y_m - (s * fx + c * fy)
    J = np.array([[1.0, 0.0, s * fx + c * fy], [0.0, 1.0, -(c * fx - s * fy)], [0.0, 0.0, 1.0]])
    cov = J @ np.asarray(est.cov, dtype=float) @ J.T
    return Pose2(x, y, phi), cov


def quality_from_sigma(sigma_m: float, scale_m: float = 0.5) -> int:
    """ODOMETRY quality: 1 (worst) .. 100 (best) from the horizontal sigma (0 means unknown)."""
    if not math.isfinite(sigma_m):
        return 0
    return int(min(100, max(1, round(100.0 * math.exp(-sigma_m / scale_m)))))


def _extrapolate(est: PoseEstimate, t_us: int) -> PoseEstimate:
    dt = (t_us - est.t_us) * 1e-6
    vx, vy = est.vel_mps
    pose = Pose2(est.pose.x_m + vx * dt, est.pose.y_m + vy * dt, est.pose.phi_rad)
    return PoseEstimate(
        est.unit_id, t_us, pose, est.cov, est.vel_mps, est.reset_counter, est.valid
    )


class _Link:
    """Where frames go: a UDP endpoint or a serial port (pyserial)."""

    def __init__(self, url: str):
        self.url = url
        self._sock = self._serial = None
        if url.startswith(("udpout:", "udp:")):
            import socket

            from colloc.mavlink.bus import parse_endpoint

            ep = parse_endpoint("udpout:" + url.split(":", 1)[1])
            self._target = (ep.host, ep.port)
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        elif url.startswith(("serial:", "/dev/")):
            import serial

            spec = url.split(":", 1)[1] if url.startswith("serial:") else url
            path, _, baud = spec.partition(":")
            try:
                self._serial = serial.Serial(path, int(baud or 921600), timeout=0, write_timeout=0)
            except (serial.SerialException, ValueError) as exc:
                raise ConfigError(f"autopilot link {url!r}: {exc}") from None
        else:
            raise ConfigError(
                f"autopilot link {url!r}: use udpout:HOST:PORT or serial:/dev/PATH:BAUD"
            )

    def write(self, frame: bytes) -> bool:
        try:
            if self._sock is not None:
                self._sock.sendto(frame, self._target)
            else:
                self._serial.write(frame)
            return True
        except OSError:
            return False
        except Exception as exc:  # pyserial's SerialTimeoutException is not an OSError
            if type(exc).__name__.startswith("Serial"):
                return False
            raise

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        if self._serial is not None:
            self._serial.close()


class PoseStreamer:
    """One robot's pose stream to its autopilot.

    Parameters
    ----------
    url : str
        ``udpout:HOST:PORT`` or ``serial:/dev/ttyTHS1:921600``.
    system_id : int
        The robot's MAVLink system id (= its colloc unit id).
    rate_hz : float
        Pose message rate; deadlines are t0 + k / rate_hz, so there is no drift.
    messages : tuple of {"odometry", "vision_position_estimate"}
    key : bytes or None
        Signs the autopilot link when set (the autopilot must hold the same key).
    mount_offset_m : (3,) forward, left, up of the sensor axis on the robot [m].
    mount_yaw_rad : float
        The sensor's zero direction relative to the robot's forward axis (CCW) [rad].
    z_m : float
        Height of the robot's reference point (up) in the local frame [m]; sent as down = -z_m.
    var_z_m2, var_tilt_rad2 : float
        Variances for the unmeasured z and roll/pitch of a ground robot (small, never 9999:
        ArduPilot folds them into its horizontal trust).
    source : callable(t_us) -> PoseEstimate | None, optional
        Asked for the estimate at each send (the fusion engine's ``estimate``).
    clock_us : callable() -> int
        Time base of the estimates (UNIX us by default; the simulator passes its own).
    jump_m : float
        A sent position jumping by more than this between two sends bumps reset_counter.
    """

    def __init__(
        self,
        url: str,
        system_id: int,
        *,
        rate_hz: float = 30.0,
        messages=("odometry",),
        key: bytes | None = None,
        mount_offset_m=(0.0, 0.0, 0.0),
        mount_yaw_rad: float = 0.0,
        z_m: float = 0.0,
        var_z_m2: float = 1e-4,
        var_tilt_rad2: float = 1e-4,
        frame: str = "local_ned",
        source: Callable[[int], PoseEstimate | None] | None = None,
        clock_us: Callable[[], int] | None = None,
        component_id: int = COMPONENT_ID,
        link_id: int = 0,
        jump_m: float = 0.5,
        quality_scale_m: float = 0.5,
        tlog=None,
        link=None,
    ):
        if not rate_hz > 0.0 or not math.isfinite(rate_hz):
            raise ConfigError(f"rate_hz must be > 0, got {rate_hz}")
        unknown = set(messages) - set(MESSAGES)
        if unknown or not messages:
            raise ConfigError(f"messages must be a non-empty subset of {MESSAGES}, got {messages}")
        if frame not in FRAMES:
            raise ConfigError(f"frame must be one of {sorted(FRAMES)}, got {frame!r}")
        if not 0 < system_id < 256:
            raise ConfigError(f"system_id must be 1..255, got {system_id}")
        if len(mount_offset_m) != 3:
            raise ConfigError("mount_offset_m is (forward, left, up) in metres")
        mod = dialect.load()
        self._mod = mod
        self._mav = mod.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if key is not None:
            setup_signing(self._mav, key, link_id)
        self._link = link if link is not None else _Link(url)
        self.system_id = system_id
        self.period_s = 1.0 / rate_hz
        self.messages = tuple(messages)
        self.mount_offset_m = tuple(float(v) for v in mount_offset_m)
        if not math.isfinite(mount_yaw_rad):
            raise ConfigError(f"mount_yaw_rad must be finite, got {mount_yaw_rad}")
        self.mount_yaw_rad = float(mount_yaw_rad)
        self.z_m = float(z_m)
        self.var_z_m2 = float(var_z_m2)
        self.var_tilt_rad2 = float(var_tilt_rad2)
        self.frame_id = FRAMES[frame]
        self._source = source
        self._clock_us = clock_us or (lambda: time.time_ns() // 1000)
        self.jump_m = float(jump_m)
        self.quality_scale_m = float(quality_scale_m)
        self._tlog = tlog
        self._last: PoseEstimate | None = None
        self._lock = threading.Lock()
        self._t0: float | None = None
        self._k = 0
        self._next_hb: float | None = None
        self._prev_sent: tuple[float, float] | None = None
        self._prev_valid = False
        self._jumps = 0
        self.sent = {"odometry": 0, "vision_position_estimate": 0, "heartbeat": 0}
        self.missed_deadlines = 0
        self.write_errors = 0
        self.lateness_s: list[float] = []  # send time - deadline, for the jitter benchmark
        self.keep_lateness = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- input ------------------------------------------------------------------------------
    def update(self, est: PoseEstimate) -> None:
        """Give the latest fused estimate (used when no ``source`` is set)."""
        if est.unit_id != self.system_id:
            raise ConfigError(f"streamer of robot {self.system_id} got unit {est.unit_id}")
        with self._lock:
            self._last = est

    def _estimate(self, t_us: int) -> PoseEstimate | None:
        if self._source is not None:
            return self._source(t_us)
        with self._lock:
            last = self._last
        return None if last is None else _extrapolate(last, t_us)

    # -- encoding ---------------------------------------------------------------------------
    def build_messages(self, est: PoseEstimate) -> list:
        """The pose messages for one estimate (pure apart from the reset counter state)."""
        pose, cov3 = robot_pose_from_sensor(est, self.mount_offset_m, self.mount_yaw_rad)
        north, east, down, yaw = enu_to_ned(pose.x_m, pose.y_m, self.z_m, pose.phi_rad)
        cov_ne_yaw = planar_cov_to_ned(cov3)
        cov6 = np.zeros((6, 6))
        idx = [0, 1, 5]  # x(north), y(east), yaw in (x, y, z, roll, pitch, yaw)
        cov6[np.ix_(idx, idx)] = cov_ne_yaw
        cov6[2, 2] = self.var_z_m2
        cov6[3, 3] = cov6[4, 4] = self.var_tilt_rad2
        tri = upper_triangle_6x6(cov6)
        if not all(math.isfinite(v) for v in tri):
            tri = [math.nan] + [0.0] * 20  # MAVLink: NaN in [0] = covariance unknown
        if self._prev_sent is not None:
            jump = math.hypot(north - self._prev_sent[0], east - self._prev_sent[1])
            if jump > self.jump_m or (est.valid and not self._prev_valid):
                self._jumps += 1
        self._prev_sent = (north, east)
        self._prev_valid = est.valid
        reset = (est.reset_counter + self._jumps) % 256
        sigma = math.sqrt(max(0.0, 0.5 * (cov3[0, 0] + cov3[1, 1])))
        quality = quality_from_sigma(sigma, self.quality_scale_m) if est.valid else -1
        out = []
        t_us = int(est.t_us)
        if "odometry" in self.messages:
            # body velocity (forward, right, down) from the world-frame velocity
            vx, vy = est.vel_mps
            c, s = math.cos(pose.phi_rad), math.sin(pose.phi_rad)
            v_fwd, v_right = c * vx + s * vy, s * vx - c * vy
            q = _yaw_quaternion(yaw)
            vel_cov = [math.nan] + [0.0] * 20  # velocity covariance not estimated
            out.append(
                self._mav.odometry_encode(
                    t_us, self.frame_id, MAV_FRAME_BODY_FRD, north, east, down, q,
                    v_fwd, v_right, 0.0, math.nan, math.nan, math.nan, tri, vel_cov,
                    reset, MAV_ESTIMATOR_TYPE_VISION, quality,
                )
            )
        if "vision_position_estimate" in self.messages and est.valid:
            # no quality field here: while lost, send nothing rather than a stale position
            out.append(
                self._mav.vision_position_estimate_encode(
                    t_us, north, east, down, 0.0, 0.0, yaw, tri, reset
                )
            )
        return out

    def heartbeat(self, active: bool | None):
        state = MAV_STATE_STANDBY if active is None else (
            MAV_STATE_ACTIVE if active else MAV_STATE_CRITICAL)
        return self._mav.heartbeat_encode(
            MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, state
        )

    def _send(self, msg) -> None:
        frame = pack(self._mav, msg)
        if not self._link.write(frame):
            self.write_errors += 1
        if self._tlog is not None:  # logged even if the write failed: replay rebuilds it
            self._tlog.write(frame)

    # -- scheduling -------------------------------------------------------------------------
    def next_deadline(self) -> float | None:
        if self._t0 is None:
            return None
        return min(self._t0 + self._k * self.period_s, self._next_hb)

    def run_pending(self, now: float | None = None) -> int:
        """Send whatever is due at monotonic time ``now``; returns the number of pose sends."""
        now = time.monotonic() if now is None else now
        if self._t0 is None:
            self._t0, self._k, self._next_hb = now, 0, now
        sends = 0
        if now >= self._next_hb:
            est = self._estimate(self._clock_us())
            self._send(self.heartbeat(None if est is None else est.valid))
            self.sent["heartbeat"] += 1
            self._next_hb += HEARTBEAT_PERIOD_S * max(1, math.floor(
                (now - self._next_hb) / HEARTBEAT_PERIOD_S) + 1)
        deadline = self._t0 + self._k * self.period_s
        if now >= deadline:
            if self.keep_lateness:
                self.lateness_s.append(now - deadline)
            est = self._estimate(self._clock_us())
            if est is not None:
                for msg in self.build_messages(est):
                    self._send(msg)
                    self.sent[msg.get_type().lower()] += 1
                sends = 1
            # skip (and count) deadlines already past, rather than bursting to catch up
            behind = math.floor((now - deadline) / self.period_s)
            self.missed_deadlines += behind
            self._k += behind + 1
        return sends

    def start(self) -> None:
        """Run the schedule on a background thread (the hub calls run_pending itself)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name=f"pose-{self.system_id}",
                                        daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        self.run_pending()
        while not self._stop.is_set():
            wait = self.next_deadline() - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                break
            self.run_pending()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _yaw_quaternion(yaw_rad: float) -> list[float]:
    """(w, x, y, z) of a rotation by yaw about the down axis (roll = pitch = 0)."""
    return [math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0)]
