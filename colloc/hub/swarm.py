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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colloc.base.config import (
    SWARM_STYLE,
    Source,
    Table,
    parse_endpoint,
    read_fields,
    read_file,
)
from colloc.base.errors import ConfigError
from colloc.base.types import Pose2, PoseEstimate
from colloc.transport.bus import DEFAULT_BIND
from colloc.transport.pose_out import AUTOPILOT_TYPES, MESSAGES, PoseOutConfig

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

    def pose_config(self) -> PoseOutConfig:
        """The settings of this robot's pose stream to its autopilot."""
        return PoseOutConfig(rate_hz=self.rate_hz, autopilot_type=self.autopilot_type,
                             messages=self.messages, mount_offset_m=self.mount_offset_m,
                             mount_yaw_rad=self.mount_yaw_rad, z_m=self.z_m,
                             origin_lla=self.origin_lla)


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


def anchor_estimate(uid: int, x_m: float, y_m: float, *, phi_rad: float, sigma_xy_m: float,
                    sigma_phi_rad: float) -> PoseEstimate:
    cov = np.diag([sigma_xy_m**2, sigma_xy_m**2, sigma_phi_rad**2])
    return PoseEstimate(uid, 0, Pose2(x_m, y_m, phi_rad), cov)


_KEYS = {
    "": {"swarm", "fusion", "unit", "anchor", "ros2"},  # [ros2]: colloc.ros2.layout
    "swarm": {"key_file", "listen", "tlog", "status_period_s"},
    "unit": {"id", "autopilot", "rate_hz", "messages", "mount_offset_m", "mount_yaw_rad", "z_m",
             "sign_autopilot", "autopilot_type", "origin_lla"},
    "anchor": {"id", "x_m", "y_m", "phi_rad", "sigma_xy_m", "sigma_phi_rad", "cov"},
}


def _three_numbers(v) -> bool:
    return len(v) == 3 and all(isinstance(x, int | float) and not isinstance(x, bool)
                               and math.isfinite(x) for x in v)


def _origin_ok(v) -> bool:
    return _three_numbers(v) and -90 <= v[0] <= 90 and -180 <= v[1] <= 180 \
        and (v[0], v[1]) != (0, 0)


# [[unit]] key -> (check, message when it fails); types and defaults are UnitOut's fields
_UNIT_RULES = {
    "rate_hz": (lambda v: 0 < v <= MAX_RATE_HZ, f"must be > 0 and at most {MAX_RATE_HZ:g}"),
    "messages": (lambda v: bool(v) and not set(v) - set(MESSAGES),
                 f"must be a non-empty subset of {MESSAGES}"),
    "mount_offset_m": (_three_numbers,
                       "must be [forward, left, up], three finite numbers in metres"),
    "autopilot_type": (lambda v: v in AUTOPILOT_TYPES,
                       f"must be one of {list(AUTOPILOT_TYPES)}"),
    "origin_lla": (_origin_ok, "must be [lat_deg, lon_deg, alt_m] (not 0, 0)"),
}


def _unit_id(table: Table) -> int:
    return table.get("id", int, check=lambda v: 0 < v < 256,
                     why="must be an integer 1..255 (the MAVLink system id)")


def _unit_out(t: Table) -> UnitOut:
    t.only(_KEYS["unit"])
    uid = _unit_id(t)
    fields = read_fields(t, UnitOut, _UNIT_RULES, skip=("unit_id", "autopilot"), finish=False)
    autopilot = t.endpoint("autopilot", ("udpout", "serial"), udp_means="udpout")
    t.finish()
    fields["mount_offset_m"] = tuple(float(v) for v in fields["mount_offset_m"])
    if fields["origin_lla"] is not None:
        fields["origin_lla"] = tuple(float(v) for v in fields["origin_lla"])
    return UnitOut(unit_id=uid, autopilot=autopilot, **fields)


def _listen(swarm: Table) -> str:
    url = swarm.endpoint("listen", ("udpin", "mcast"), DEFAULT_BIND, udp_means="udpin")
    ep = parse_endpoint(url, ("udpin", "mcast"), udp_means="udpin")
    if ep.kind == "udpin":
        # an address this host does not have fails at bind: say so here, naming the key
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind((ep.host, 0))
            except (OSError, OverflowError) as exc:
                raise swarm.error("listen", f"{url!r}: not an address of this host "
                                            f"({getattr(exc, 'strerror', None) or exc})") from None
    return url


def _path(swarm: Table, key: str, base: Path | None, *, writable: bool) -> str | None:
    value = swarm.get(key, str, None, bool, "must be a non-empty string")
    if value is None:
        return None
    path = Path(value) if base is None else base / value
    if writable:
        if path.is_dir():
            raise swarm.error(key, f"{str(path)!r} is a directory, not a file")
        if not path.parent.is_dir():
            raise swarm.error(key, f"{str(path)!r}: folder {str(path.parent)!r} does not exist")
    return str(path)


def _pose_cov(table: Table) -> np.ndarray:
    """An anchor's ``cov``: 3x3 over (x_m, y_m, phi_rad), symmetric positive semi-definite."""
    value = table.get("cov", list)
    try:
        c = np.array(value, dtype=float)
    except (TypeError, ValueError):
        c = None
    if c is None or c.shape != (3, 3) or not np.all(np.isfinite(c)) \
            or np.any(np.abs(c - c.T) > 1e-9 * (1.0 + np.abs(c))) \
            or np.linalg.eigvalsh(0.5 * (c + c.T))[0] < -1e-12 * (1.0 + np.abs(c).max()):
        raise table.error("cov", f"must be a symmetric positive semi-definite 3x3 "
                                 f"(x_m, y_m, phi_rad) of finite numbers, got {value!r}")
    return 0.5 * (c + c.T)


def _anchor(t: Table) -> PoseEstimate:
    t.only(_KEYS["anchor"])
    uid = _unit_id(t)
    est = anchor_estimate(uid, t.get("x_m", float), t.get("y_m", float),
                          phi_rad=t.get("phi_rad", float),
                          sigma_xy_m=t.get("sigma_xy_m", float, 0.01),
                          sigma_phi_rad=t.get("sigma_phi_rad", float, 0.005))
    if "cov" in t.data:  # the full 3x3 (colloc calibrate-pose): position-heading cross terms
        est = PoseEstimate(uid, 0, est.pose, _pose_cov(t))
    t.finish()
    return est


def from_dict(data: dict, source: str = "swarm config", base: Path | None = None, *,
              text: str | None = None) -> SwarmConfig:
    """Validate a parsed swarm.toml (``source`` names it in errors; ``base``: the folder that
    relative paths start from; ``text``: the file's text, so errors name the line)."""
    root = Table(Source(Path(source), text, SWARM_STYLE, name=source), data)
    root.only(_KEYS[""])
    swarm = root.sub("swarm")
    swarm.only(_KEYS["swarm"])
    units = [_unit_out(t) for t in root.array("unit")]
    anchors: dict[int, PoseEstimate] = {}
    for t in root.array("anchor"):
        est = _anchor(t)
        if est.unit_id in anchors:
            raise t.error("id", f"{est.unit_id} appears twice (one [[anchor]] per unit)")
        anchors[est.unit_id] = est
    ids = [u.unit_id for u in units]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{source}: a unit id appears twice")
    if (units or anchors) and not anchors:
        raise ConfigError(f"{source}: no [[anchor]]: fusion needs at least one unit of known "
                          f"pose to place the others")
    key_file = _path(swarm, "key_file", base, writable=False)
    tlog = _path(swarm, "tlog", base, writable=True)
    listen = _listen(swarm)
    status_period_s = swarm.get("status_period_s", float, SwarmConfig.status_period_s,
                                lambda v: v >= 0, "must be >= 0 (0: no status lines)")
    extra = root.get("fusion", dict, {})
    fusion = {**HUB_FUSION_DEFAULTS, **extra}
    from colloc.fusion.engine import DEFAULTS as ENGINE_DEFAULTS
    from colloc.fusion.engine import FusionEngine

    unknown = sorted(set(fusion) - set(ENGINE_DEFAULTS))
    if unknown:
        raise root.source.error(("fusion",), unknown[0], f"[fusion] unknown key {unknown[0]!r} "
                                                         f"(see colloc.fusion.engine.DEFAULTS)")
    try:  # the engine's own checks (types, ranges), reported against this file
        FusionEngine([1, 2], {}, **fusion)
    except ConfigError as exc:
        raise root.source.error(("fusion",), None, "[fusion] "
                                + str(exc).removeprefix("FusionEngine: ")) from None
    return SwarmConfig(
        units=units, anchors=anchors, fusion=fusion,
        key_file=key_file, listen=listen, tlog=tlog, status_period_s=status_period_s,
    )


def load(path: str | os.PathLike) -> SwarmConfig:
    path = Path(path)
    data, text = read_file(path)
    return from_dict(data, str(path), base=path.parent, text=text)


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
