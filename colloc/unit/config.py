"""``unit.toml``: one sensor unit's configuration, loaded with tomllib and validated.

Every error is a ``ConfigError`` naming the file and the key (``unit.toml: [camera.intrinsics]
fx: must be > 0, got -1.0``). Unknown keys are errors too, so a typo never silently falls back
to a default. Relative paths are relative to the file's folder. docs/unit.example.toml
documents every key, its unit and its default.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from colloc.base.errors import ConfigError
from colloc.tracker.colours import NAMED, as_range
from colloc.unit.params import DEFAULT_CONTROL, ControlParams

_MISSING = object()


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

# [control] key -> (type, check, message when it fails); the defaults are ControlParams' fields
_CONTROL_RULES = {
    "centre_tolerance_rad": (float, lambda v: v > 0, "must be > 0"),
    "sweep_step_rad": (float, lambda v: 0 < v <= 3.1416, "must be in (0, pi]"),
    "settle_frames": (int, lambda v: v >= 0, "must be >= 0"),
    "first_look_frames": (int, lambda v: v >= 0, "must be >= 0"),
    "measurements_per_visit": (int, lambda v: v > 0, "must be >= 1"),
    "max_attempts_per_visit": (int, lambda v: v > 0, "must be >= 1"),
    "visit_timeout_s": (float, lambda v: v > 0, "must be > 0"),
    "retry_lost_after_s": (float, lambda v: v >= 0, "must be >= 0"),
    "memory_s": (float, lambda v: v >= 0, "must be >= 0"),
    "frozen_limit": (int, lambda v: v > 0, "must be >= 1"),
    "max_bearing_jump_rad": (float, lambda v: v > 0, "must be > 0"),
    "max_bearing_rate_rad_s": (float, lambda v: v >= 0, "must be >= 0"),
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


class _Table:
    """A TOML table being read: typed getters whose errors name the file and the key."""

    def __init__(self, path: Path, data: dict, name: str):
        self.path, self.data, self.name = path, data, name
        self.used: set[str] = set()

    def error(self, key: str, message: str) -> ConfigError:
        where = f"[{self.name}] {key}" if self.name else key
        return ConfigError(f"{self.path}: {where}: {message}")

    def get(self, key: str, kinds, default=_MISSING, check=None, why: str = ""):
        self.used.add(key)
        if key not in self.data:
            if default is _MISSING:
                raise self.error(key, "required key is missing")
            return default
        value = self.data[key]
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if not ok:
            names = " or ".join(k.__name__ for k in kinds)
            raise self.error(key, f"expected {names}, got {type(value).__name__} {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            # TOML has nan and inf; no unit.toml number means either (a NaN mount offset
            # would reach the autopilot as a NaN pose)
            raise self.error(key, f"must be a finite number, got {value!r}")
        if check is not None and not check(value):
            raise self.error(key, f"{why}, got {value!r}")
        return value

    def path_value(self, key: str) -> Path | None:
        value = self.get(key, str, None)
        if value is None:
            return None
        p = Path(value).expanduser()
        return p if p.is_absolute() else self.path.parent / p

    def sub(self, key: str) -> _Table:
        value = self.get(key, dict, {})
        return _Table(self.path, value, f"{self.name}.{key}" if self.name else key)

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.error(extra[0], "unknown key (typo?)")


def _positive(v) -> bool:
    return v > 0


def _origin_lla(table: _Table) -> tuple[float, float, float] | None:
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


def _pair(table: _Table) -> tuple[str, str]:
    top = table.get("top", str, check=bool, why="must be a colour name")
    bottom = table.get("bottom", str, check=bool, why="must be a colour name")
    if top == bottom:
        raise table.error("bottom", f"must differ from top ({top!r})")
    return top, bottom


def _colours(table: _Table) -> dict:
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


def load(path: str | Path) -> UnitConfig:
    """Read and validate ``unit.toml``; raises ConfigError naming the key and the file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return from_dict(data, path)


def from_dict(data: dict, path: str | Path = "<unit config>") -> UnitConfig:
    path = Path(path)
    root = _Table(path, data, "")

    unit = root.sub("unit")
    unit_id = unit.get("id", int, check=_unit_id, why="must be 1..254")
    pair = _pair(unit)
    radius = unit.get("landmark_radius_m", float, 0.053, _positive, "must be > 0")
    transition_dz = unit.get("transition_above_camera_m", float, None,
                             lambda v: abs(v) < 5.0, "must be within +-5 m")
    unit.finish()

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

    cam = root.sub("camera")
    device = cam.get("device", (int, str), 0)
    width = cam.get("width", int, 640, _positive, "must be > 0")
    height = cam.get("height", int, 480, _positive, "must be > 0")
    intr = cam.sub("intrinsics")
    intrinsics = Intrinsics(
        fx=intr.get("fx", float, check=_positive, why="must be > 0"),
        fy=intr.get("fy", float, check=_positive, why="must be > 0"),
        cx=intr.get("cx", float, width / 2.0, lambda v: 0 <= v <= width, f"must be 0..{width}"),
        cy=intr.get("cy", float, height / 2.0, lambda v: 0 <= v <= height,
                    f"must be 0..{height}"),
    )
    intr.finish()
    camera = CameraConfig(
        device=device, width=width, height=height,
        fps=cam.get("fps", float, 30.0, _positive, "must be > 0"),
        lock_exposure=cam.get("lock_exposure", bool, True),
        exposure=cam.get("exposure", float, None),
        lock_white_balance=cam.get("lock_white_balance", bool, True),
        white_balance_k=cam.get("white_balance_k", float, None, _positive, "must be > 0"),
        intrinsics=intrinsics,
    )
    cam.finish()

    srv = root.sub("servo")
    servo = ServoConfig(
        port=srv.get("port", str, "/dev/ttyUSB0", bool, "must not be empty"),
        baud=srv.get("baud", int, 57600, lambda v: v in (9600, 57600, 115200, 1000000, 2000000,
                                                          3000000, 4000000, 4500000),
                     "must be an XL430 baud rate (9600, 57600, 115200, 1M..4.5M)"),
        id=srv.get("id", int, 1, lambda v: 0 <= v <= 252, "must be 0..252"),
        zero_offset_rad=srv.get("zero_offset_rad", float, 0.0),
    )
    srv.finish()

    lid = root.sub("lidar")
    from colloc.drivers.lidar_lite import PRESETS

    lidar = LidarConfig(
        i2c_bus=lid.get("i2c_bus", int, 1, lambda v: v >= 0, "must be >= 0"),
        address=lid.get("address", int, 0x62, lambda v: 0x08 <= v <= 0x77,
                        "must be a 7-bit address 0x08..0x77"),
        bias_every=lid.get("bias_every", int, 100, _positive, "must be >= 1"),
        preset=lid.get("preset", str, "default", lambda v: v in PRESETS,
                       f"must be one of {sorted(PRESETS)}"),
        samples=lid.get("samples", int, 1, lambda v: 1 <= v <= 1000, "must be 1..1000"),
    )
    lid.finish()

    trk = root.sub("tracker")
    tracker = TrackerConfig(
        particles=trk.get("particles", int, 4096, lambda v: 16 <= v <= 1 << 20,
                          "must be 16..1048576"),
        backend=trk.get("backend", str, "c", lambda v: v in ("c", "numpy", "warp"),
                        "must be 'c', 'numpy' or 'warp'"),
        seed=trk.get("seed", int, 0, lambda v: v >= 0, "must be >= 0"),
    )
    trk.finish()

    mnt = root.sub("mount")
    mount = MountConfig(**{k: mnt.get(k, float, 0.0) for k in ("x_m", "y_m", "z_m", "yaw_rad")})
    mnt.finish()

    mav = root.sub("mavlink")
    endpoints = mav.get("endpoints", list, [])
    for i, url in enumerate(endpoints):
        if not isinstance(url, str) or ":" not in url:
            raise mav.error(f"endpoints[{i}]", f"expected 'udpout:HOST:PORT'-like, got {url!r}")
    mavlink = MavlinkConfig(
        endpoints=tuple(endpoints),
        key_file=mav.path_value("key_file"),
        system_id=mav.get("system_id", int, None, lambda v: 1 <= v <= 255, "must be 1..255"),
        pose_out=mav.get("pose_out", str, None, lambda v: ":" in v, "must be an endpoint URL"),
        fusion=mav.path_value("fusion"),
        autopilot_type=mav.get("autopilot_type", str, "generic",
                               lambda v: v in ("generic", "ardupilot", "px4"),
                               "must be 'ardupilot', 'px4' or 'generic'"),
        origin_lla=_origin_lla(mav),
    )
    if mavlink.pose_out and mavlink.fusion is None:
        raise mav.error("pose_out", "needs fusion = \"swarm.toml\" (the anchors to fuse with)")
    mav.finish()

    odo = root.sub("odometry")
    odo_endpoint = odo.get("endpoint", str, None, lambda v: v.startswith("udpin:"),
                           "must be 'udpin:HOST:PORT'")
    odometry = OdometryConfig(
        endpoint=odo_endpoint,
        system_id=odo.get("system_id", int, 1 if odo_endpoint is None else _MISSING,
                          lambda v: 1 <= v <= 255, "must be 1..255"),
        component_id=odo.get("component_id", int, None, lambda v: 0 <= v <= 255,
                             "must be 0..255"),
        max_age_s=odo.get("max_age_s", float, 0.5, _positive, "must be > 0"),
        signed=odo.get("signed", bool, None),
    )
    if odometry.signed and mavlink.key_file is None:
        raise odo.error("signed", "needs [mavlink] key_file (the key to check with)")
    odo.finish()

    nse = root.sub("noise")
    noise = NoiseConfig(
        range_table=nse.path_value("range_table"),
        bearing_table=nse.path_value("bearing_table"),
        paper_sensor=nse.get("paper_sensor", int, 1, lambda v: v in (1, 2), "must be 1 or 2"),
    )
    nse.finish()

    ctl = root.sub("control")
    control = ControlConfig(**{key: ctl.get(key, kind, getattr(DEFAULT_CONTROL, key), ok, why)
                               for key, (kind, ok, why) in _CONTROL_RULES.items()})
    ctl.finish()
    colours = _colours(root.sub("colours"))
    known = set(NAMED) | set(colours)
    for where, names in [("unit", pair)] + [(f"peers.{k}", v) for k, v in peers.items()]:
        for side, name in zip(("top", "bottom"), names, strict=True):
            if name not in known:
                raise ConfigError(f"{path}: [{where}] {side}: unknown colour {name!r}; define it "
                                  f"in [colours] or use one of {sorted(NAMED)}")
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
