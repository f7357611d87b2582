"""``unit.toml``: one sensor unit's configuration, loaded with tomllib and validated.

Every error is a ``ConfigError`` naming the file, the line and the key (``unit.toml:12:
[camera.intrinsics] fx: must be > 0, got -1.0``; the reader is colloc.base.config's). Unknown
keys are errors too, so a typo never silently falls back to a default. Relative paths are
relative to the file's folder. docs/unit.example.toml documents every key, its unit and its
default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from colloc.base.config import (
    REQUIRED,
    UNIT_STYLE,
    Source,
    Table,
    parse_endpoint,
    read_fields,
    read_file,
)
from colloc.base.errors import ConfigError
from colloc.tracker.colours import NAMED, as_range
from colloc.unit.params import ControlParams


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class CameraConfig:
    device: int | str = 0  # index, /dev/videoN, a video file or an image folder
    width: int = 640
    height: int = 480
    fps: float = 30.0
    lock_exposure: bool = True
    exposure: float | None = None
    lock_white_balance: bool = True
    white_balance_k: float | None = None
    intrinsics: Intrinsics = field(default_factory=lambda: Intrinsics(530.0, 530.0, 320.0, 240.0))


@dataclass(frozen=True)
class ServoConfig:
    port: str = "/dev/ttyUSB0"
    baud: int = 57600
    id: int = 1
    zero_offset_rad: float = 0.0  # encoder angle at which the camera looks along the heading


@dataclass(frozen=True)
class LidarConfig:
    i2c_bus: int = 1
    address: int = 0x62
    bias_every: int = 100
    preset: str = "default"
    samples: int = 1  # readings averaged per observation (eq. 1-2)


@dataclass(frozen=True)
class TrackerConfig:
    particles: int = 4096
    backend: str = "c"
    seed: int = 0


@dataclass(frozen=True)
class MountConfig:
    """Where the unit's rotation axis sits on the robot (robot body frame, x forward)."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class MavlinkConfig:
    endpoints: tuple[str, ...] = ()  # empty = colloc.transport.bus default (broadcast)
    key_file: Path | None = None
    system_id: int | None = None  # None = the unit id
    pose_out: str | None = None  # autopilot link for this robot's pose, e.g. udpout:...:14550
    fusion: Path | None = None  # swarm.toml (anchors, fusion options) for fusing on this unit
    autopilot_type: str = "generic"  # pose_out.PROFILES (docs/autopilot.md)
    origin_lla: tuple[float, float, float] | None = None  # EKF origin sent to an ArduPilot


@dataclass(frozen=True)
class OdometryConfig:
    """The robot's wheel odometry in: MAVLink ODOMETRY from the base's driver (none: not read)."""

    endpoint: str | None = None  # udpin:HOST:PORT
    system_id: int = 1  # the sender (the robot base's driver), required with endpoint
    component_id: int | None = None  # None: any component of that system
    max_age_s: float = 0.5
    signed: bool | None = None  # None: signed with [mavlink] key_file when there is one


@dataclass(frozen=True)
class NoiseConfig:
    range_table: Path | None = None  # JSON noise table; None = PAPER_RANGE[paper_sensor]
    bearing_table: Path | None = None
    paper_sensor: int = 1


ControlConfig = ControlParams  # [control]: the UnitController's own parameter object

# [control] key -> (check, message when it fails); types and defaults are ControlParams' fields
_CONTROL_RULES = {
    "centre_tolerance_rad": (lambda v: v > 0, "must be > 0"),
    "sweep_step_rad": (lambda v: 0 < v <= 3.1416, "must be in (0, pi]"),
    "settle_frames": (lambda v: v >= 0, "must be >= 0"),
    "first_look_frames": (lambda v: v >= 0, "must be >= 0"),
    "measurements_per_visit": (lambda v: v > 0, "must be >= 1"),
    "max_attempts_per_visit": (lambda v: v > 0, "must be >= 1"),
    "visit_timeout_s": (lambda v: v > 0, "must be > 0"),
    "retry_lost_after_s": (lambda v: v >= 0, "must be >= 0"),
    "memory_s": (lambda v: v >= 0, "must be >= 0"),
    "frozen_limit": (lambda v: v > 0, "must be >= 1"),
    "max_bearing_jump_rad": (lambda v: v > 0, "must be > 0"),
    "max_bearing_rate_rad_s": (lambda v: v >= 0, "must be >= 0"),
}


@dataclass(frozen=True)
class UnitConfig:
    path: Path
    unit_id: int
    pair: tuple[str, str]
    peers: dict[int, tuple[str, str]]
    landmark_radius_m: float = 0.053
    transition_above_camera_m: float | None = None
    camera: CameraConfig = field(default_factory=CameraConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    mount: MountConfig = field(default_factory=MountConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    colours: dict = field(default_factory=dict)  # name -> colloc.tracker.colours.HsvRange


def _positive(v) -> bool:
    return v > 0


def _origin_lla(table: Table) -> tuple[float, float, float] | None:
    """[mavlink] origin_lla = [lat_deg, lon_deg, alt_m]: the EKF origin sent to an ArduPilot."""
    value = table.get("origin_lla", list, None)
    if value is None:
        return None
    ok = len(value) == 3 and all(isinstance(v, int | float) and not isinstance(v, bool)
                                 and math.isfinite(v) for v in value)
    if not ok or not (-90 <= value[0] <= 90 and -180 <= value[1] <= 180) \
            or (value[0], value[1]) == (0, 0):
        raise table.error("origin_lla", f"must be [lat_deg, lon_deg, alt_m] (not 0, 0), "
                                        f"got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _pair(table: Table) -> tuple[str, str]:
    top = table.get("top", str, check=bool, why="must be a colour name")
    bottom = table.get("bottom", str, check=bool, why="must be a colour name")
    if top == bottom:
        raise table.error("bottom", f"must differ from top ({top!r})")
    return top, bottom


def _colours(table: Table) -> dict:
    """[colours] name = { h_lo, h_hi, s_lo, s_hi, v_lo, v_hi } (OpenCV HSV; what
    `colloc colours calibrate` prints), or name = [h_lo, h_hi(, s_lo, s_hi(, v_lo, v_hi))]."""
    out = {}
    for name in list(table.data):
        spec = table.get(name, (dict, list))
        try:
            out[name] = as_range(name, spec)
        except (ConfigError, TypeError, ValueError) as exc:
            raise table.error(name, str(exc)) from None
    return out


def _unit_id(v) -> bool:
    return 1 <= v <= 254


_XL430_BAUDS = (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000, 4500000)
# key -> (check, message when it fails); types and defaults are the dataclasses' fields
_CAMERA_RULES = {
    "width": (_positive, "must be > 0"), "height": (_positive, "must be > 0"),
    "fps": (_positive, "must be > 0"), "white_balance_k": (_positive, "must be > 0"),
}
_SERVO_RULES = {
    "port": (bool, "must not be empty"),
    "baud": (lambda v: v in _XL430_BAUDS,
             "must be an XL430 baud rate (9600, 57600, 115200, 1M..4.5M)"),
    "id": (lambda v: 0 <= v <= 252, "must be 0..252"),
}
_TRACKER_RULES = {
    "particles": (lambda v: 16 <= v <= 1 << 20, "must be 16..1048576"),
    "backend": (lambda v: v in ("c", "numpy", "warp"), "must be 'c', 'numpy' or 'warp'"),
    "seed": (lambda v: v >= 0, "must be >= 0"),
}
_ODOMETRY_RULES = {
    "system_id": (lambda v: 1 <= v <= 255, "must be 1..255"),
    "component_id": (lambda v: 0 <= v <= 255, "must be 0..255"),
    "max_age_s": (_positive, "must be > 0"),
}
_NOISE_RULES = {"paper_sensor": (lambda v: v in (1, 2), "must be 1 or 2")}


def _lidar_rules() -> dict:
    from colloc.drivers.lidar_lite import PRESETS

    return {
        "i2c_bus": (lambda v: v >= 0, "must be >= 0"),
        "address": (lambda v: 0x08 <= v <= 0x77, "must be a 7-bit address 0x08..0x77"),
        "bias_every": (_positive, "must be >= 1"),
        "preset": (lambda v: v in PRESETS, f"must be one of {sorted(PRESETS)}"),
        "samples": (lambda v: 1 <= v <= 1000, "must be 1..1000"),
    }


def load(path: str | Path) -> UnitConfig:
    """Read and validate ``unit.toml``; raises ConfigError naming the file, line and key."""
    data, text = read_file(path)
    return from_dict(data, path, text=text)


def _peers(root: Table, unit_id: int, pair: tuple[str, str]) -> dict[int, tuple[str, str]]:
    peers_table = root.sub("peers")
    peers: dict[int, tuple[str, str]] = {}
    for key in list(peers_table.data):
        if not key.isdigit() or not _unit_id(int(key)):
            raise peers_table.error(key, "peer keys are unit ids 1..254")
        peer_id = int(key)
        if peer_id == unit_id:
            raise peers_table.error(key, "a unit cannot be its own peer")
        entry = peers_table.sub(key)
        peers[peer_id] = _pair(entry)
        entry.finish()
        if peers[peer_id] == pair:
            raise peers_table.error(key, f"uses this unit's own colour pair {pair}")
    if not peers:
        raise root.error("peers", "at least one peer (id = {top, bottom}) is required")
    if len(set(peers.values())) != len(peers):
        raise root.error("peers", "two peers share a colour pair; they could not be told apart")
    return peers


def _camera(root: Table) -> CameraConfig:
    cam = root.sub("camera")
    fields = read_fields(cam, CameraConfig, _CAMERA_RULES, skip=("intrinsics",), finish=False)
    width, height = fields["width"], fields["height"]
    intr = cam.sub("intrinsics")
    intrinsics = Intrinsics(**read_fields(intr, Intrinsics, {
        "fx": (_positive, "must be > 0"), "fy": (_positive, "must be > 0"),
        "cx": (lambda v: 0 <= v <= width, f"must be 0..{width}"),
        "cy": (lambda v: 0 <= v <= height, f"must be 0..{height}"),
    }, defaults={"cx": width / 2.0, "cy": height / 2.0}))
    cam.finish()
    return CameraConfig(**fields, intrinsics=intrinsics)


def _mavlink(root: Table) -> MavlinkConfig:
    mav = root.sub("mavlink")
    endpoints = mav.get("endpoints", tuple, ())
    for i, url in enumerate(endpoints):
        try:
            # the old udp: meant listen in the bus, which a publisher cannot: refused
            parse_endpoint(url, ("udpout", "udpbcast", "mcast"), role="endpoint")
        except ConfigError as exc:
            raise mav.error(f"endpoints[{i}]", str(exc)) from None
    fields = read_fields(mav, MavlinkConfig, {
        "system_id": (lambda v: 1 <= v <= 255, "must be 1..255"),
        "autopilot_type": (lambda v: v in ("generic", "ardupilot", "px4"),
                           "must be 'ardupilot', 'px4' or 'generic'"),
    }, skip=("endpoints", "origin_lla", "pose_out"), finish=False)
    pose_out = mav.endpoint("pose_out", ("udpout", "tcp", "serial"), udp_means="udpout")
    mavlink = MavlinkConfig(**fields, endpoints=endpoints, pose_out=pose_out,
                            origin_lla=_origin_lla(mav))
    if mavlink.pose_out and mavlink.fusion is None:
        raise mav.error("pose_out", "needs fusion = \"swarm.toml\" (the anchors to fuse with)")
    mav.finish()
    return mavlink


def _odometry(root: Table, mavlink: MavlinkConfig) -> OdometryConfig:
    odo = root.sub("odometry")
    required = {} if "endpoint" not in odo.data else {"system_id": REQUIRED}
    endpoint = odo.endpoint("endpoint", ("udpin",), udp_means="udpin")
    odometry = OdometryConfig(endpoint=endpoint, **read_fields(
        odo, OdometryConfig, _ODOMETRY_RULES, skip=("endpoint",), defaults=required,
        finish=False))
    if odometry.signed and mavlink.key_file is None:
        raise odo.error("signed", "needs [mavlink] key_file (the key to check with)")
    odo.finish()
    return odometry


def from_dict(data: dict, path: str | Path = "<unit config>", *, text: str | None = None
              ) -> UnitConfig:
    """Validate a parsed unit.toml; ``text`` (the file's text) lets errors name the line."""
    path = Path(path)
    root = Table(Source(path, text, UNIT_STYLE), data)

    unit = root.sub("unit")
    unit_id = unit.get("id", int, check=_unit_id, why="must be 1..254")
    pair = _pair(unit)
    radius = unit.get("landmark_radius_m", float, UnitConfig.landmark_radius_m, _positive,
                      "must be > 0")
    transition_dz = unit.get("transition_above_camera_m", float, None,
                             lambda v: abs(v) < 5.0, "must be within +-5 m")
    unit.finish()
    peers = _peers(root, unit_id, pair)
    camera = _camera(root)
    servo = ServoConfig(**read_fields(root.sub("servo"), ServoConfig, _SERVO_RULES))
    lidar = LidarConfig(**read_fields(root.sub("lidar"), LidarConfig, _lidar_rules()))
    tracker = TrackerConfig(**read_fields(root.sub("tracker"), TrackerConfig, _TRACKER_RULES))
    mount = MountConfig(**read_fields(root.sub("mount"), MountConfig))
    mavlink = _mavlink(root)
    odometry = _odometry(root, mavlink)
    noise = NoiseConfig(**read_fields(root.sub("noise"), NoiseConfig, _NOISE_RULES))
    control = ControlConfig(**read_fields(root.sub("control"), ControlConfig, _CONTROL_RULES))
    colours_table = root.sub("colours")
    colours = _colours(colours_table)
    known = set(NAMED) | set(colours)
    for where, names in [(("unit",), pair)] + [(("peers", str(k)), v) for k, v in peers.items()]:
        for side, name in zip(("top", "bottom"), names, strict=True):
            if name not in known:
                raise Table(root.source, {}, where).error(
                    side, f"unknown colour {name!r}; define it in [colours] or use one of "
                          f"{sorted(NAMED)}")
    root.finish()

    return UnitConfig(path=path, unit_id=unit_id, pair=pair, peers=peers,
                      landmark_radius_m=radius, transition_above_camera_m=transition_dz,
                      camera=camera, servo=servo, lidar=lidar,
                      tracker=tracker, mount=mount, mavlink=mavlink, noise=noise,
                      odometry=odometry, control=control, colours=colours)


def noise_tables(config: UnitConfig):
    """(range NoiseTable, bearing NoiseTable) named by the config, or the paper's defaults."""
    from colloc.base.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable

    def one(p: Path | None, default, key: str):
        if p is None:
            return default
        try:
            table = NoiseTable.load(p)
        except ValueError as exc:
            raise ConfigError(f"{config.path}: [noise] {key}: {exc}") from exc
        expected = "range" if key == "range_table" else "bearing"
        if table.kind != expected:
            raise ConfigError(f"{config.path}: [noise] {key}: {p} is a {table.kind!r} table, "
                              f"expected {expected!r}")
        return table

    sensor = config.noise.paper_sensor
    return (one(config.noise.range_table, PAPER_RANGE[sensor], "range_table"),
            one(config.noise.bearing_table, PAPER_BEARING[sensor], "bearing_table"))
