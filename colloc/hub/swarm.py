"""``swarm.toml``: what a fusion node (the hub) needs to know about the swarm.

```toml
[swarm]
key_file = "swarm.key"            # absent: unsigned (only on a closed bench)
listen = "udpin:0.0.0.0:14660"
tlog = "hub.tlog"                 # optional
status_period_s = 1.0

[fusion]                          # FusionEngine options (see colloc.fusion.engine.DEFAULTS)
gate = 9.21

[[unit]]
id = 2
autopilot = "udpout:127.0.0.1:14551"   # or "serial:/dev/ttyTHS1:921600"; absent: not streamed
rate_hz = 30.0
messages = ["odometry"]                # and/or "vision_position_estimate"
mount_offset_m = [0.10, 0.0, 0.25]     # forward, left, up of the sensor axis on the robot
mount_yaw_rad = 0.0                    # the sensor's zero direction vs the robot's forward (CCW)
z_m = 0.0
sign_autopilot = false
autopilot_type = "generic"             # "ardupilot" | "px4" | "generic" (docs/autopilot.md)
origin_lla = [-35.363262, 149.165237, 584.0]  # optional: EKF origin sent to an ArduPilot

[[anchor]]                             # units of known pose
id = 1
x_m = 0.0
y_m = 0.0
phi_rad = 0.0
sigma_xy_m = 0.01
sigma_phi_rad = 0.005
```
"""

from __future__ import annotations

import math
import os
import socket
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colloc.base.errors import ConfigError
from colloc.base.types import Pose2, PoseEstimate
from colloc.transport.bus import DEFAULT_BIND, parse_endpoint
from colloc.transport.pose_out import AUTOPILOT_TYPES, MESSAGES

# UDP delivers observations from several units slightly out of capture order: a short reorder
# buffer puts them back in order instead of rejecting them (saved with the tlog, so replay agrees).
HUB_FUSION_DEFAULTS = {"reorder_lag_s": 0.2}
MAX_RATE_HZ = 500.0  # a pose stream faster than this only floods the autopilot link


@dataclass
class UnitOut:
    unit_id: int
    autopilot: str | None = None
    rate_hz: float = 30.0
    messages: tuple[str, ...] = ("odometry",)
    mount_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    z_m: float = 0.0
    sign_autopilot: bool = False
    mount_yaw_rad: float = 0.0
    autopilot_type: str = "generic"  # pose_out.PROFILES: message set, frames, time base
    origin_lla: tuple[float, float, float] | None = None  # EKF origin for an ArduPilot


@dataclass
class SwarmConfig:
    units: list[UnitOut]
    anchors: dict[int, PoseEstimate] = field(default_factory=dict)
    fusion: dict = field(default_factory=dict)
    key_file: str | None = None
    listen: str = DEFAULT_BIND
    tlog: str | None = None
    status_period_s: float = 1.0

    @property
    def unit_ids(self) -> list[int]:
        return sorted({u.unit_id for u in self.units} | set(self.anchors))


def anchor_estimate(uid: int, x_m: float, y_m: float, phi_rad: float, sigma_xy_m: float,
                    sigma_phi_rad: float) -> PoseEstimate:
    cov = np.diag([sigma_xy_m**2, sigma_xy_m**2, sigma_phi_rad**2])
    return PoseEstimate(uid, 0, Pose2(x_m, y_m, phi_rad), cov)


def _num(table: dict, key: str, default, where: str) -> float:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def _str(table: dict, key: str, where: str) -> str | None:
    value = table.get(key)
    if value is not None and not (isinstance(value, str) and value):
        raise ConfigError(f"{where}: {key} must be a non-empty string, got {value!r}")
    return value


def _offset(table: dict, where: str) -> tuple[float, float, float]:
    value = table.get("mount_offset_m", [0.0, 0.0, 0.0])
    if not (isinstance(value, list) and len(value) == 3 and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value)):
        raise ConfigError(f"{where}: mount_offset_m must be [forward, left, up], three finite "
                          f"numbers in metres, got {value!r}")
    return tuple(float(v) for v in value)


def _autopilot(table: dict, where: str) -> str | None:
    url = _str(table, "autopilot", where)
    if url is None:
        return None
    if url.startswith(("udpout:", "udp:")):
        try:
            parse_endpoint("udpout:" + url.split(":", 1)[1])
        except ConfigError as exc:
            raise ConfigError(f"{where}: autopilot: {exc}") from None
    elif not url.startswith(("serial:", "/dev/")):
        raise ConfigError(f"{where}: autopilot {url!r}: use udpout:HOST:PORT or "
                          f"serial:/dev/PATH:BAUD")
    return url


def _listen(swarm: dict, where: str) -> str:
    url = _str(swarm, "listen", where) or DEFAULT_BIND
    try:
        ep = parse_endpoint(url)
    except ConfigError as exc:
        raise ConfigError(f"{where}: listen: {exc}") from None
    if ep.kind not in ("udpin", "mcast"):
        raise ConfigError(f"{where}: listen {url!r}: use udpin:HOST:PORT or mcast:GROUP:PORT")
    if ep.kind == "udpin":
        # an address this host does not have fails at bind: say so here, naming the key
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind((ep.host, 0))
            except (OSError, OverflowError) as exc:
                raise ConfigError(f"{where}: listen {url!r}: not an address of this host "
                                  f"({getattr(exc, 'strerror', None) or exc})") from None
    return url


def _path(swarm: dict, key: str, where: str, base: Path | None, *, writable: bool) -> str | None:
    value = _str(swarm, key, where)
    if value is None:
        return None
    path = Path(value) if base is None else base / value
    if writable:
        if path.is_dir():
            raise ConfigError(f"{where}: {key} {str(path)!r} is a directory, not a file")
        if not path.parent.is_dir():
            raise ConfigError(f"{where}: {key} {str(path)!r}: folder {str(path.parent)!r} "
                              f"does not exist")
    return str(path)


def _unit_id(table: dict, where: str) -> int:
    uid = table.get("id")
    if isinstance(uid, bool) or not isinstance(uid, int) or not 0 < uid < 256:
        raise ConfigError(f"{where}: id must be an integer 1..255 (the MAVLink system id)")
    return uid


_KEYS = {
    "": {"swarm", "fusion", "unit", "anchor", "ros2"},  # [ros2]: colloc.ros2.layout
    "swarm": {"key_file", "listen", "tlog", "status_period_s"},
    "unit": {"id", "autopilot", "rate_hz", "messages", "mount_offset_m", "mount_yaw_rad", "z_m",
             "sign_autopilot", "autopilot_type", "origin_lla"},
    "anchor": {"id", "x_m", "y_m", "phi_rad", "sigma_xy_m", "sigma_phi_rad", "cov"},
}


def _autopilot_type(table: dict, where: str) -> str:
    value = table.get("autopilot_type", "generic")
    if value not in AUTOPILOT_TYPES:
        raise ConfigError(f"{where}: autopilot_type must be one of {list(AUTOPILOT_TYPES)}, "
                          f"got {value!r}")
    return value


def _origin(table: dict, where: str) -> tuple[float, float, float] | None:
    value = table.get("origin_lla")
    if value is None:
        return None
    ok = (isinstance(value, list) and len(value) == 3
          and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                  for v in value))
    if not ok or not (-90 <= value[0] <= 90 and -180 <= value[1] <= 180) \
            or (value[0], value[1]) == (0, 0):
        raise ConfigError(f"{where}: origin_lla must be [lat_deg, lon_deg, alt_m] "
                          f"(not 0, 0), got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _pose_cov(value, where: str) -> np.ndarray:
    """An anchor's ``cov``: 3x3 over (x_m, y_m, phi_rad), symmetric positive semi-definite."""
    try:
        c = np.array(value, dtype=float)
    except (TypeError, ValueError):
        c = None
    if c is None or c.shape != (3, 3) or not np.all(np.isfinite(c)) \
            or np.any(np.abs(c - c.T) > 1e-9 * (1.0 + np.abs(c))) \
            or np.linalg.eigvalsh(0.5 * (c + c.T))[0] < -1e-12 * (1.0 + np.abs(c).max()):
        raise ConfigError(f"{where}: cov must be a symmetric positive semi-definite 3x3 "
                          f"(x_m, y_m, phi_rad) of finite numbers, got {value!r}")
    return 0.5 * (c + c.T)


def _known_keys(table, kind: str, where: str) -> dict:
    """A typo must not fall back to a default silently (e.g. [[anchors]] = no anchors)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table")
    extra = sorted(set(table) - _KEYS[kind])
    if extra:
        raise ConfigError(f"{where}: unknown key {extra[0]!r} (known: {sorted(_KEYS[kind])})")
    return table


def from_dict(data: dict, source: str = "swarm config", base: Path | None = None) -> SwarmConfig:
    _known_keys(data, "", source)
    swarm = _known_keys(data.get("swarm", {}), "swarm", f"{source}: [swarm]")
    units = []
    for i, t in enumerate(data.get("unit", [])):
        where = f"{source}: unit[{i}]"
        _known_keys(t, "unit", where)
        sign = t.get("sign_autopilot", False)
        if not isinstance(sign, bool):
            raise ConfigError(f"{where}: sign_autopilot must be true or false, got {sign!r}")
        messages = tuple(t.get("messages", ["odometry"]))
        if not messages or set(messages) - set(MESSAGES):
            raise ConfigError(f"{where}: messages must be a non-empty subset of {MESSAGES}")
        offset = _offset(t, where)
        rate = _num(t, "rate_hz", 30.0, where)
        if not 0 < rate <= MAX_RATE_HZ:
            raise ConfigError(f"{where}: rate_hz must be > 0 and at most {MAX_RATE_HZ:g}, "
                              f"got {rate!r}")
        units.append(UnitOut(
            unit_id=_unit_id(t, where), autopilot=_autopilot(t, where), rate_hz=rate,
            messages=messages, mount_offset_m=offset,
            z_m=_num(t, "z_m", 0.0, where), sign_autopilot=sign,
            mount_yaw_rad=_num(t, "mount_yaw_rad", 0.0, where),
            autopilot_type=_autopilot_type(t, where), origin_lla=_origin(t, where),
        ))
    anchors = {}
    for i, t in enumerate(data.get("anchor", [])):
        where = f"{source}: anchor[{i}]"
        _known_keys(t, "anchor", where)
        uid = _unit_id(t, where)
        if uid in anchors:
            raise ConfigError(f"{where}: anchor id {uid} appears twice")
        anchors[uid] = anchor_estimate(
            uid, _num(t, "x_m", None, where), _num(t, "y_m", None, where),
            _num(t, "phi_rad", None, where), _num(t, "sigma_xy_m", 0.01, where),
            _num(t, "sigma_phi_rad", 0.005, where),
        )
        if "cov" in t:  # the full 3x3 (colloc calibrate-pose): position-heading cross terms
            anchors[uid] = PoseEstimate(uid, 0, anchors[uid].pose, _pose_cov(t["cov"], where))
    ids = [u.unit_id for u in units]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{source}: a unit id appears twice")
    if (units or anchors) and not anchors:
        raise ConfigError(f"{source}: no [[anchor]]: fusion needs at least one unit of known "
                          f"pose to place the others")
    where = f"{source}: [swarm]"
    key_file = _path(swarm, "key_file", where, base, writable=False)
    tlog = _path(swarm, "tlog", where, base, writable=True)
    listen = _listen(swarm, where)
    status_period_s = _num(swarm, "status_period_s", 1.0, where)
    if status_period_s < 0:
        raise ConfigError(f"{where}: status_period_s must be >= 0 (0: no status lines)")
    extra = data.get("fusion", {})
    if not isinstance(extra, dict):
        raise ConfigError(f"{source}: [fusion] must be a table")
    fusion = {**HUB_FUSION_DEFAULTS, **extra}
    from colloc.fusion.engine import DEFAULTS as ENGINE_DEFAULTS
    from colloc.fusion.engine import FusionEngine

    unknown = sorted(set(fusion) - set(ENGINE_DEFAULTS))
    if unknown:
        raise ConfigError(f"{source}: [fusion] unknown key {unknown[0]!r} "
                          f"(see colloc.fusion.engine.DEFAULTS)")
    try:  # the engine's own checks (types, ranges), reported against this file
        FusionEngine([1, 2], {}, **fusion)
    except ConfigError as exc:
        raise ConfigError(f"{source}: [fusion] {str(exc).removeprefix('FusionEngine: ')}") \
            from None
    return SwarmConfig(
        units=units, anchors=anchors, fusion=fusion,
        key_file=key_file, listen=listen, tlog=tlog, status_period_s=status_period_s,
    )


def load(path: str | os.PathLike) -> SwarmConfig:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return from_dict(data, str(path), base=path.parent)


def to_record(cfg: SwarmConfig) -> dict:
    """What replay needs to rebuild the engine (JSON-able)."""
    return {
        "unit_ids": cfg.unit_ids,
        "fusion": cfg.fusion,
        "anchors": {
            str(uid): {"x_m": a.pose.x_m, "y_m": a.pose.y_m, "phi_rad": a.pose.phi_rad,
                       "t_us": a.t_us, "cov": np.asarray(a.cov).tolist()}
            for uid, a in cfg.anchors.items()
        },
        # how each streamed robot's pose messages were built (replay rebuilds them)
        "streams": {
            str(u.unit_id): {"messages": list(u.messages), "mount_offset_m": list(u.mount_offset_m),
                             "mount_yaw_rad": u.mount_yaw_rad, "z_m": u.z_m,
                             "autopilot_type": u.autopilot_type}
            for u in cfg.units if u.autopilot
        },
    }


def anchors_from_record(record: dict) -> dict[int, PoseEstimate]:
    return {
        int(uid): PoseEstimate(int(uid), int(a["t_us"]), Pose2(a["x_m"], a["y_m"], a["phi_rad"]),
                               np.array(a["cov"], dtype=float))
        for uid, a in record.get("anchors", {}).items()
    }
