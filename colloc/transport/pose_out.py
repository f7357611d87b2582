"""Pose out to a robot's autopilot: a steady, deadline-scheduled MAVLink stream.

Per robot, ODOMETRY (#331) and/or VISION_POSITION_ESTIMATE (#102) at ``rate_hz`` (default 30),
each stamped with the time the estimate is predicted to, plus HEARTBEAT at 1 Hz as
MAV_TYPE_ONBOARD_CONTROLLER from a companion component. Between fixes the stream keeps going:
at every send the streamer asks its ``source`` (the fusion engine) for the estimate at that
instant, or extrapolates the last ``update()`` at constant velocity.

Autopilot profiles (``autopilot_type``), each following how that autopilot's own source
consumes the messages (docs/autopilot.md has the parameters that go with them):

- ``"ardupilot"``: ODOMETRY with frame_id MAV_FRAME_LOCAL_FRD (20) and child_frame_id
  MAV_FRAME_BODY_FRD (12): ArduPilot's ``GCS_MAVLINK::handle_odometry`` returns silently for any
  other pair. It reduces the covariance to posErr = sqrt(c[0] + c[6] + c[11]) and angErr =
  sqrt(c[15] + c[18] + c[20]), clamped below by VISO_POS_M_NSE / VISO_YAW_M_NSE, and passes
  ``quality`` to ``AP_VisualOdom_MAV::handle_pose_estimate``, which drops a sample below
  VISO_QUAL_MIN. ``NavEKF3_core::writeExtNavData`` stores the position and skips the yaw when the
  quaternion is NaN, so an unknown heading goes out as a NaN quaternion. ``handle_odometry``
  always forwards the velocity too (``handle_vision_speed_estimate``): it goes out NaN unless
  ``send_velocity`` (ours lags truth; see the docs). ``time_usec`` is put in the autopilot's boot
  time base once TIMESYNC knows the offset; SET_GPS_GLOBAL_ORIGIN is sent (``origin_lla``) until
  the autopilot reports an origin (``GCS_MAVLINK::set_ekf_origin`` refuses a second one).
- ``"px4"``: ODOMETRY with frame_id MAV_FRAME_LOCAL_FRD (PX4 ``MavlinkReceiver::
  handle_message_odometry`` maps it to POSE_FRAME_FRD: a world frame whose heading is not north,
  which EKF2 rotates into its own) or ``frame="local_ned"`` (POSE_FRAME_NED: colloc's +y *is*
  north), child BODY_FRD, estimator_type VISION (-> vehicle_visual_odometry), NaN velocity and
  NaN quaternion where unknown (EKF2 checks each part for finiteness). Stamps stay in our time
  base: PX4's ``Timesync::sync_stamp`` adds the offset it estimates from our TIMESYNC answers.
- ``"generic"`` (default, unchanged behaviour): frame_id MAV_FRAME_LOCAL_NED (or
  ``frame="vision_ned"``), velocity sent, a placeholder heading while it is unknown, quality -1
  whenever the engine marks the estimate invalid. MAVSDK's Telemetry reports frame ids other
  than BODY_NED / VISION_NED / ESTIM_NED as UNDEF, but keeps position, quaternion and covariance
  intact (tests/mavlink/test_mavsdk.py).

Quality (ardupilot, px4): 2..100 from the horizontal sigma for a valid estimate; 1 for a coasted
one the engine withdrew (no fix for a while, sigma above its ``max_pos_std_m``) that is still
within ``coast_max_sigma_m`` and follows a valid one without a reset: the honest covariance
lets the EKF weigh it, and VISO_QUAL_MIN / EKF2_EV_QMIN = 2 refuses it; -1 when there is no
usable estimate.

All links are read as well as written (TIMESYNC, the autopilot's HEARTBEAT and
GPS_GLOBAL_ORIGIN); ``tcp:HOST:PORT`` connects to a TCP server such as ArduPilot SITL's ports.
"""

from __future__ import annotations

import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from colloc.base.config import parse_endpoint
from colloc.base.errors import ConfigError
from colloc.base.types import Pose2, PoseEstimate, wrap_angle
from colloc.mavlink import dialect
from colloc.mavlink.signing import setup_signing
from colloc.transport.bus import pack
from colloc.transport.timesync import TimeSync

COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER: the companion computer
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_VISION_NED = 16
MAV_FRAME_LOCAL_FRD = 20
MAV_ESTIMATOR_TYPE_VISION = 2
MAV_CMD_REQUEST_MESSAGE = 512
FRAMES = {"local_ned": MAV_FRAME_LOCAL_NED, "vision_ned": MAV_FRAME_VISION_NED,
          "local_frd": MAV_FRAME_LOCAL_FRD}
MESSAGES = ("odometry", "vision_position_estimate")
HEARTBEAT_PERIOD_S = 1.0
TIMESYNC_FAST_PERIOD_S = 0.2  # the first TIMESYNC_FAST_COUNT requests: converge in a second
TIMESYNC_FAST_COUNT = 8
TIMESYNC_PERIOD_S = 2.0
ORIGIN_PERIOD_S = 2.0  # SET_GPS_GLOBAL_ORIGIN repeated until the autopilot reports one
ORIGIN_WAIT_S = 3.0  # on a link nothing is heard from, send the origin after this anyway


@dataclass(frozen=True)
class AutopilotProfile:
    """What one autopilot family gets (see the module docstring for the sources)."""

    name: str
    messages: tuple[str, ...]
    frame: str  # key of FRAMES
    frames_allowed: tuple[str, ...]
    send_velocity: bool  # ODOMETRY vx/vy; False sends NaN (unknown)
    nan_unknown_yaw: bool  # NaN quaternion / yaw while the heading is unknown
    coast_quality: bool  # quality 1 for a coasted estimate instead of -1
    autopilot_time: bool  # time_usec in the autopilot's time base once TIMESYNC knows it
    timesync: bool  # originate TIMESYNC (answering is always on)
    set_origin: bool  # SET_GPS_GLOBAL_ORIGIN when origin_lla is given


PROFILES = {
    "generic": AutopilotProfile("generic", ("odometry",), "local_ned",
                                ("local_ned", "vision_ned"), True, False, False, False, False,
                                False),
    "ardupilot": AutopilotProfile("ardupilot", ("odometry",), "local_frd", ("local_frd",),
                                  False, True, True, True, True, True),
    "px4": AutopilotProfile("px4", ("odometry",), "local_frd", ("local_frd", "local_ned"),
                            False, True, True, False, True, False),
}
AUTOPILOT_TYPES = tuple(PROFILES)


def profile(autopilot_type: str) -> AutopilotProfile:
    try:
        return PROFILES[autopilot_type]
    except (KeyError, TypeError):
        raise ConfigError(f"autopilot_type must be one of {list(AUTOPILOT_TYPES)}, "
                          f"got {autopilot_type!r}") from None


@dataclass(frozen=True)
class PoseOutConfig:
    """The autopilot-facing settings of one robot's pose stream (swarm.toml's ``[[unit]]``).

    Parameters
    ----------
    rate_hz : float
        Pose message rate; deadlines are t0 + k / rate_hz, so there is no drift.
    autopilot_type : {"generic", "ardupilot", "px4"}
        The profile (module docstring): frames, velocity, unknown yaw, quality, time base.
    messages : tuple of {"odometry", "vision_position_estimate"}, optional
        Default: the profile's (ODOMETRY).
    mount_offset_m : (3,) forward, left, up of the sensor axis on the robot [m].
    mount_yaw_rad : float
        The sensor's zero direction relative to the robot's forward axis (CCW) [rad].
    z_m : float
        Height of the robot's reference point (up) in the local frame [m]; sent as down = -z_m.
    var_z_m2, var_tilt_rad2 : float
        Variances for the unmeasured z and roll/pitch of a ground robot (small, never 9999:
        ArduPilot folds them into its horizontal trust).
    frame : str, optional
        "local_ned", "vision_ned" or "local_frd"; default the profile's; the profile limits it.
    send_velocity : bool, optional
        ODOMETRY velocity (default: the profile's; NaN when off).
    origin_lla : (lat_deg, lon_deg, alt_m), optional
        Sent as SET_GPS_GLOBAL_ORIGIN (ardupilot profile) until the autopilot reports an origin.
    coast_max_sigma_m : float
        ardupilot/px4: a withdrawn (coasted) estimate up to this horizontal sigma still goes out,
        with quality 1.
    unknown_yaw_sigma_rad : float
        ardupilot/px4: a heading sigma above this is "unknown" and goes out as NaN.
    jump_m : float
        A sent position jumping by more than this between two sends bumps reset_counter.
    quality_scale_m : float
        The horizontal sigma at which quality falls to 100 / e (:func:`quality_from_sigma`).
    component_id, link_id : int
        Our MAVLink component id, and the signing link id when the link is signed.
    """

    rate_hz: float = 30.0
    autopilot_type: str = "generic"
    messages: tuple[str, ...] | None = None
    mount_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_yaw_rad: float = 0.0
    z_m: float = 0.0
    var_z_m2: float = 1e-4
    var_tilt_rad2: float = 1e-4
    frame: str | None = None
    send_velocity: bool | None = None
    origin_lla: tuple[float, float, float] | None = None
    coast_max_sigma_m: float = 1.0
    unknown_yaw_sigma_rad: float = 1.0
    jump_m: float = 0.5
    quality_scale_m: float = 0.5
    component_id: int = COMPONENT_ID
    link_id: int = 0

    def __post_init__(self):
        prof = self.profile
        if not self.rate_hz > 0.0 or not math.isfinite(self.rate_hz):
            raise ConfigError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.messages is not None:
            self._set("messages", tuple(self.messages))
        messages = self.resolved_messages
        if set(messages) - set(MESSAGES) or not messages:
            raise ConfigError(f"messages must be a non-empty subset of {MESSAGES}, got {messages}")
        frame = self.resolved_frame
        if frame not in FRAMES:
            raise ConfigError(f"frame must be one of {sorted(FRAMES)}, got {frame!r}")
        if frame not in prof.frames_allowed:
            raise ConfigError(f"autopilot_type {prof.name!r} takes frame "
                              f"{' or '.join(prof.frames_allowed)}, not {frame!r}")
        if len(self.mount_offset_m) != 3:
            raise ConfigError("mount_offset_m is (forward, left, up) in metres")
        self._set("mount_offset_m", tuple(float(v) for v in self.mount_offset_m))
        if self.origin_lla is not None:
            self._set("origin_lla", _checked_origin(self.origin_lla))
        for name in ("coast_max_sigma_m", "unknown_yaw_sigma_rad"):
            v = getattr(self, name)
            if not v > 0.0 or not math.isfinite(v):
                raise ConfigError(f"{name} must be > 0, got {v}")
        if not math.isfinite(self.mount_yaw_rad):
            raise ConfigError(f"mount_yaw_rad must be finite, got {self.mount_yaw_rad}")
        for name in ("mount_yaw_rad", "z_m", "var_z_m2", "var_tilt_rad2", "coast_max_sigma_m",
                     "unknown_yaw_sigma_rad", "jump_m", "quality_scale_m"):
            self._set(name, float(getattr(self, name)))

    def _set(self, name: str, value) -> None:
        object.__setattr__(self, name, value)  # normalising a frozen instance once, at birth

    @property
    def profile(self) -> AutopilotProfile:
        return profile(self.autopilot_type)

    @property
    def resolved_messages(self) -> tuple[str, ...]:
        """The messages sent: as given, else the profile's."""
        return self.profile.messages if self.messages is None else self.messages

    @property
    def resolved_frame(self) -> str:
        """The FRAMES key of ODOMETRY's frame_id: as given, else the profile's."""
        return self.profile.frame if self.frame is None else self.frame

    @property
    def resolved_send_velocity(self) -> bool:
        """ODOMETRY velocity sent: as given, else the profile's."""
        given = self.send_velocity
        return self.profile.send_velocity if given is None else bool(given)


def _checked_origin(origin_lla) -> tuple[float, float, float]:
    origin = tuple(float(v) for v in origin_lla)
    if (len(origin) != 3 or not all(math.isfinite(v) for v in origin)
            or not -90.0 <= origin[0] <= 90.0 or not -180.0 <= origin[1] <= 180.0
            or origin[:2] == (0.0, 0.0)):
        raise ConfigError(f"origin_lla is [lat_deg, lon_deg, alt_m] (not 0, 0), got {origin}")
    return origin


def enu_to_ned(x_m, y_m, z_m, *, phi_rad):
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


LINK_KINDS = ("udpout", "tcp", "serial")
DEFAULT_SERIAL_BAUD = 921600  # a Pixhawk TELEM port's usual rate


def parse_link(url: str):
    """An autopilot link URL (colloc.base.config's grammar: udpout, tcp, serial; a bare
    /dev/PATH is serial). The old ``udp:`` meant send here: accepted as ``udpout:`` with a
    FutureWarning. Raises ConfigError naming the URL."""
    return parse_endpoint(url, LINK_KINDS, udp_means="udpout", role="autopilot link")


class _Link:
    """Where frames go and where the autopilot's answers come from: a UDP endpoint (replies come
    back to our socket), a TCP server (``tcp:HOST:PORT``, e.g. ArduPilot SITL's serial ports;
    reconnected after a drop) or a serial port (pyserial)."""

    RECONNECT_S = 1.0

    def __init__(self, url: str):
        self.url = url
        self._sock = self._serial = self._tcp = None
        self._tcp_addr: tuple[str, int] | None = None
        self._next_connect = 0.0
        ep = parse_link(url)
        if ep.kind == "udpout":
            import socket

            self._target = (ep.host, ep.port)
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        elif ep.kind == "tcp":
            self._tcp_addr = (ep.host, ep.port)
            self._connect()
        else:
            import serial

            try:
                self._serial = serial.Serial(ep.host, ep.port or DEFAULT_SERIAL_BAUD, timeout=0,
                                             write_timeout=0)
            except (serial.SerialException, ValueError) as exc:
                raise ConfigError(f"autopilot link {url!r}: {exc}") from None

    def _connect(self) -> bool:
        import socket

        now = time.monotonic()
        if self._tcp is not None or now < self._next_connect:
            return self._tcp is not None
        self._next_connect = now + self.RECONNECT_S
        try:
            sock = socket.create_connection(self._tcp_addr, timeout=1.0)
        except OSError:
            return False
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._tcp = sock
        return True

    def _drop_tcp(self) -> None:
        if self._tcp is not None:
            self._tcp.close()
            self._tcp = None

    def write(self, frame: bytes) -> bool:
        try:
            if self._sock is not None:
                self._sock.sendto(frame, self._target)
            elif self._tcp_addr is not None:
                if not self._connect():
                    return False
                self._tcp.sendall(frame)  # small frames; a full buffer raises, counted below
            else:
                self._serial.write(frame)
            return True
        except BlockingIOError:
            return False
        except OSError:
            self._drop_tcp()
            return False
        except Exception as exc:  # pyserial's SerialTimeoutException is not an OSError
            if type(exc).__name__.startswith("Serial"):
                return False
            raise

    def read(self) -> bytes:
        """Whatever has arrived (non-blocking; b"" when nothing)."""
        out = b""
        try:
            if self._sock is not None:
                while True:
                    try:
                        data, _ = self._sock.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    out += data
            elif self._tcp_addr is not None:
                if not self._connect():
                    return b""
                while True:
                    try:
                        data = self._tcp.recv(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    if not data:  # the server closed: reconnect later
                        self._drop_tcp()
                        break
                    out += data
            elif self._serial is not None:
                n = self._serial.in_waiting
                if n:
                    out = self._serial.read(n)
        except OSError:
            self._drop_tcp()
        except Exception as exc:
            if type(exc).__name__.startswith("Serial"):
                return out
            raise
        return out

    def fileno(self) -> int | None:
        for obj in (self._sock, self._tcp, self._serial):
            if obj is not None:
                try:
                    return obj.fileno()
                except Exception:  # noqa: BLE001 - a closed or fd-less port: no select
                    return None
        return None

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._drop_tcp()
        if self._serial is not None:
            self._serial.close()


class PoseStreamer:
    """One robot's pose stream to its autopilot.

    Parameters
    ----------
    url : str
        ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` or ``serial:/dev/ttyTHS1:921600``.
    system_id : int
        The robot's MAVLink system id (= its colloc unit id).
    config : PoseOutConfig, optional
        The autopilot-facing settings (rate, profile, messages, mount, frame ...); default
        ``PoseOutConfig()``.
    key : bytes or None
        Signs the autopilot link when set (the autopilot must hold the same key).
    source : callable(t_us) -> PoseEstimate | None, optional
        Asked for the estimate at each send (the fusion engine's ``estimate``).
    clock_us : callable() -> int
        Time base of the estimates (UNIX us by default; the simulator passes its own).
    tlog : TlogWriter, optional
        Every frame sent is also written there.
    link : object with ``write(frame) -> bool``, optional
        Replaces the link ``url`` names (tests, a link shared by several streamers).
    """

    def __init__(
        self,
        url: str,
        system_id: int,
        config: PoseOutConfig | None = None,
        *,
        key: bytes | None = None,
        source: Callable[[int], PoseEstimate | None] | None = None,
        clock_us: Callable[[], int] | None = None,
        tlog=None,
        link=None,
    ):
        config = PoseOutConfig() if config is None else config
        if not 0 < system_id < 256:
            raise ConfigError(f"system_id must be 1..255, got {system_id}")
        self.config = config
        self.profile = config.profile
        self._open_mavlink(system_id, key)
        self._link = link if link is not None else _Link(url)
        self.system_id = system_id
        self.period_s = 1.0 / config.rate_hz
        self.messages = config.resolved_messages
        self.mount_offset_m = config.mount_offset_m
        self.mount_yaw_rad = config.mount_yaw_rad
        self.z_m = config.z_m
        self.var_z_m2 = config.var_z_m2
        self.var_tilt_rad2 = config.var_tilt_rad2
        self.frame_id = FRAMES[config.resolved_frame]
        self.send_velocity = config.resolved_send_velocity
        self.origin_lla = config.origin_lla
        self.coast_max_sigma_m = config.coast_max_sigma_m
        self.unknown_yaw_var = config.unknown_yaw_sigma_rad ** 2
        self._source = source
        self._clock_us = clock_us or (lambda: time.time_ns() // 1000)
        self.jump_m = config.jump_m
        self.quality_scale_m = config.quality_scale_m
        self._tlog = tlog
        self._last: PoseEstimate | None = None
        self._lock = threading.Lock()
        self._t0: float | None = None
        self._k = 0
        self._next_hb: float | None = None
        self._prev_sent: tuple[float, float] | None = None
        self._prev_valid = False
        self._was_valid_reset: int | None = None  # engine reset_counter of the last valid one
        self._jumps = 0
        self.timesync = TimeSync()
        self._ts_sent = 0
        self._next_ts: float | None = None
        self._next_origin: float | None = None
        self._origin_start: float | None = None
        self.autopilot_sysid: int | None = None  # from the autopilot's HEARTBEAT
        self.autopilot_origin = None  # GPS_GLOBAL_ORIGIN as heard, (lat_deg, lon_deg, alt_m)
        self.received: dict[str, int] = {}
        self.sent = {"odometry": 0, "vision_position_estimate": 0, "heartbeat": 0,
                     "timesync": 0, "set_gps_global_origin": 0}
        self.missed_deadlines = 0
        self.write_errors = 0
        self.withheld = 0  # sends withheld: a value not finite (never sent to the autopilot)
        self.lateness_s: list[float] = []  # send time - deadline, for the jitter benchmark
        self.keep_lateness = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def _open_mavlink(self, system_id: int, key: bytes | None) -> None:
        """The encoder of what we send (signed with ``key``) and the parser of what the
        autopilot sends back."""
        mod = dialect.load()
        self._mod = mod
        self._mav = mod.MAVLink(None, srcSystem=system_id, srcComponent=self.config.component_id)
        if key is not None:
            setup_signing(self._mav, key, self.config.link_id)
        self._rx = mod.MAVLink(None)
        self._rx.robust_parsing = True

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
    def quality(self, est: PoseEstimate, sigma_m: float) -> int:
        """-1 (no usable estimate), 1 (coasted, ardupilot/px4) or 1/2..100 from sigma."""
        if est.valid:
            q = quality_from_sigma(sigma_m, self.quality_scale_m)
            return max(2, q) if self.profile.coast_quality else q
        if (self.profile.coast_quality and self._was_valid_reset == est.reset_counter
                and math.isfinite(sigma_m) and sigma_m <= self.coast_max_sigma_m):
            return 1
        return -1

    def build_messages(self, est: PoseEstimate, stamp_us: int | None = None) -> list:
        """The pose messages for one estimate (pure apart from the reset counter and quality
        state). ``stamp_us`` replaces ``est.t_us`` as time_usec (the autopilot's time base)."""
        pose, cov3 = robot_pose_from_sensor(est, self.mount_offset_m, self.mount_yaw_rad)
        north, east, down, yaw = enu_to_ned(pose.x_m, pose.y_m, self.z_m, phi_rad=pose.phi_rad)
        cov_ne_yaw = planar_cov_to_ned(cov3)
        cov6 = np.zeros((6, 6))
        idx = [0, 1, 5]  # x(north), y(east), yaw in (x, y, z, roll, pitch, yaw)
        cov6[np.ix_(idx, idx)] = cov_ne_yaw
        cov6[2, 2] = self.var_z_m2
        cov6[3, 3] = cov6[4, 4] = self.var_tilt_rad2
        tri = upper_triangle_6x6(cov6)
        if not all(math.isfinite(v) and abs(v) < 3e38 for v in tri):  # float32 on the wire
            tri = [math.nan] + [0.0] * 20  # MAVLink: NaN in [0] = covariance unknown
        # a heading the engine has not observed (or lost): NaN keeps position, skips yaw
        # (NavEKF3_core::writeExtNavData; PX4 EKF2 checks the quaternion's finiteness)
        yaw_unknown = self.profile.nan_unknown_yaw and not cov3[2, 2] <= self.unknown_yaw_var
        if not _sendable(north, east, down, yaw=None if yaw_unknown else yaw,
                         vel=est.vel_mps if self.send_velocity else (0.0, 0.0),
                         t_us=est.t_us if stamp_us is None else stamp_us):
            # the last guard: a NaN or absurd pose never reaches an autopilot (state untouched)
            self.withheld += 1
            return []
        if self._prev_sent is not None:
            jump = math.hypot(north - self._prev_sent[0], east - self._prev_sent[1])
            if jump > self.jump_m or (est.valid and not self._prev_valid):
                self._jumps += 1
        self._prev_sent = (north, east)
        self._prev_valid = est.valid
        reset = (est.reset_counter + self._jumps) % 256
        sigma = math.sqrt(max(0.0, 0.5 * (cov3[0, 0] + cov3[1, 1])))
        quality = self.quality(est, sigma)
        if est.valid:
            self._was_valid_reset = est.reset_counter
        elif quality < 0:
            self._was_valid_reset = None  # lost: only a new valid estimate re-opens coasting
        out = []
        t_us = int(est.t_us) if stamp_us is None else int(stamp_us)
        if "odometry" in self.messages:
            q = [math.nan] * 4 if yaw_unknown else _yaw_quaternion(yaw)
            if self.send_velocity:
                # body velocity (forward, right, down) from the world-frame velocity
                vx, vy = est.vel_mps
                c, s = math.cos(pose.phi_rad), math.sin(pose.phi_rad)
                v_fwd, v_right, v_down = c * vx + s * vy, s * vx - c * vy, 0.0
            else:
                v_fwd = v_right = v_down = math.nan
            vel_cov = [math.nan] + [0.0] * 20  # velocity covariance not estimated
            out.append(
                self._mav.odometry_encode(
                    t_us, self.frame_id, MAV_FRAME_BODY_FRD, north, east, down, q,
                    v_fwd, v_right, v_down, math.nan, math.nan, math.nan, tri, vel_cov,
                    reset, MAV_ESTIMATOR_TYPE_VISION, quality,
                )
            )
        if "vision_position_estimate" in self.messages and quality >= (
                1 if self.profile.coast_quality else 0):
            # no quality field here: while lost, send nothing rather than a stale position
            out.append(
                self._mav.vision_position_estimate_encode(
                    t_us, north, east, down, 0.0, 0.0, math.nan if yaw_unknown else yaw, tri,
                    reset,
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

    def stamp_us(self, t_us: int) -> int:
        """time_usec for an estimate at our ``t_us``: in the autopilot's time base when the
        profile wants it and TIMESYNC has converged, else ours."""
        if self.profile.autopilot_time:
            t_ap = self.timesync.to_autopilot_us(t_us)
            if t_ap is not None and t_ap > 0:
                return t_ap
        return int(t_us)

    # -- the way back -----------------------------------------------------------------------
    def poll_link(self) -> int:
        """Read what the autopilot sent: answer TIMESYNC at once, note its HEARTBEAT and
        GPS_GLOBAL_ORIGIN, use answers to our TIMESYNC. Returns the messages read."""
        reader = getattr(self._link, "read", None)
        if reader is None:
            return 0
        data = reader()
        if not data:
            return 0
        now_ns = int(self._clock_us()) * 1000
        try:
            msgs = self._rx.parse_buffer(data) or []
        except self._mod.MAVError:
            msgs = []
        for m in msgs:
            kind = m.get_type()
            self.received[kind] = self.received.get(kind, 0) + 1
            if kind == "TIMESYNC":
                reply = self.timesync.handle(m.tc1, m.ts1, now_ns)
                if reply is not None:
                    self._send(self._mav.timesync_encode(*reply))
                    self.sent["timesync"] += 1
            elif kind == "HEARTBEAT" and m.get_srcComponent() == 1 and m.type != \
                    MAV_TYPE_ONBOARD_CONTROLLER and m.autopilot != MAV_AUTOPILOT_INVALID:
                self.autopilot_sysid = m.get_srcSystem()
            elif kind == "GPS_GLOBAL_ORIGIN":
                self.autopilot_origin = (m.latitude * 1e-7, m.longitude * 1e-7,
                                         m.altitude * 1e-3)
        return len(msgs)

    def _maintenance(self, now: float) -> None:
        """TIMESYNC requests and the EKF origin, on their own slow schedules."""
        if self.profile.timesync:
            if self._next_ts is None:
                self._next_ts = now
            if now >= self._next_ts:
                ts1 = self.timesync.request(int(self._clock_us()) * 1000)
                self._send(self._mav.timesync_encode(0, ts1))
                self.sent["timesync"] += 1
                self._ts_sent += 1
                fast = self._ts_sent < TIMESYNC_FAST_COUNT
                self._next_ts = now + (TIMESYNC_FAST_PERIOD_S if fast else TIMESYNC_PERIOD_S)
        if self.profile.set_origin and self.origin_lla is not None \
                and self.autopilot_origin is None:
            if self._origin_start is None:
                self._origin_start = now
            heard = self.autopilot_sysid is not None
            due = self._next_origin is None or now >= self._next_origin
            # a link nothing comes back on (udpout to a radio): send after a wait anyway
            if due and (heard or now - self._origin_start >= ORIGIN_WAIT_S):
                self._send_origin()
                self._next_origin = now + ORIGIN_PERIOD_S

    def _send_origin(self) -> None:
        lat, lon, alt = self.origin_lla
        target = self.autopilot_sysid or 0
        self._send(self._mav.set_gps_global_origin_encode(
            target, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
            int(self._clock_us())))
        self.sent["set_gps_global_origin"] += 1
        # ask for the origin back: ArduPilot answers only when it has one
        self._send(self._mav.command_long_encode(
            target, 1, MAV_CMD_REQUEST_MESSAGE, 0,
            float(self._mod.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN), 0, 0, 0, 0, 0, 0))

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
        self.poll_link()
        sends = 0
        if now >= self._next_hb:
            est = self._estimate(self._clock_us())
            self._send(self.heartbeat(None if est is None else est.valid))
            self.sent["heartbeat"] += 1
            self._next_hb += HEARTBEAT_PERIOD_S * max(1, math.floor(
                (now - self._next_hb) / HEARTBEAT_PERIOD_S) + 1)
        self._maintenance(now)
        deadline = self._t0 + self._k * self.period_s
        if now >= deadline:
            if self.keep_lateness:
                self.lateness_s.append(now - deadline)
            est = self._estimate(self._clock_us())
            if est is not None:
                for msg in self.build_messages(est, self.stamp_us(est.t_us)):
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
        fileno = getattr(self._link, "fileno", None)
        while not self._stop.is_set():
            wait = self.next_deadline() - time.monotonic()
            fd = fileno() if fileno is not None else None
            if wait > 0 and fd is not None:
                # wake for the autopilot's TIMESYNC too: a late answer biases its offset
                try:
                    ready, _, _ = select.select([fd], [], [], min(wait, 0.1))
                except (OSError, ValueError):
                    fileno = None  # no select on this link (closed, no fd): plain waits
                    continue
                if ready:
                    self.poll_link()
                    continue
                if self._stop.is_set():
                    break
                if self.next_deadline() > time.monotonic():
                    continue
            elif wait > 0 and self._stop.wait(wait):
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


MAX_ABS_POSITION_M = 1e6  # a ground robot's local frame; beyond, the estimate has diverged


def _sendable(north, east, down, *, yaw, vel, t_us) -> bool:
    """Position (and yaw, velocity where sent) finite and in range, time_usec a uint64."""
    values = (north, east, down, *vel) + (() if yaw is None else (yaw,))
    return (all(math.isfinite(v) for v in values)
            and max(abs(north), abs(east), abs(down)) <= MAX_ABS_POSITION_M
            and max(abs(vel[0]), abs(vel[1])) <= MAX_ABS_POSITION_M
            and 0 <= int(t_us) < 2**64)


def _yaw_quaternion(yaw_rad: float) -> list[float]:
    """(w, x, y, z) of a rotation by yaw about the down axis (roll = pitch = 0)."""
    return [math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0)]
