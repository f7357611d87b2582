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
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colloc.errors import ConfigError
from colloc.mavlink.bus import DEFAULT_BIND
from colloc.mavlink.pose_out import MESSAGES
from colloc.types import Pose2, PoseEstimate

# UDP delivers observations from several units slightly out of capture order: a short reorder
# buffer puts them back in order instead of rejecting them (saved with the tlog, so replay agrees).
HUB_FUSION_DEFAULTS = {"reorder_lag_s": 0.2}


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


def _unit_id(table: dict, where: str) -> int:
    uid = table.get("id")
    if not isinstance(uid, int) or not 0 < uid < 256:
        raise ConfigError(f"{where}: id must be an integer 1..255 (the MAVLink system id)")
    return uid


_KEYS = {
    "": {"swarm", "fusion", "unit", "anchor"},
    "swarm": {"key_file", "listen", "tlog", "status_period_s"},
    "unit": {"id", "autopilot", "rate_hz", "messages", "mount_offset_m", "mount_yaw_rad", "z_m",
             "sign_autopilot"},
    "anchor": {"id", "x_m", "y_m", "phi_rad", "sigma_xy_m", "sigma_phi_rad"},
}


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
        offset = t.get("mount_offset_m", [0.0, 0.0, 0.0])
        if len(offset) != 3:
            raise ConfigError(f"{where}: mount_offset_m is [forward, left, up]")
        rate = _num(t, "rate_hz", 30.0, where)
        if rate <= 0:
            raise ConfigError(f"{where}: rate_hz must be > 0")
        units.append(UnitOut(
            unit_id=_unit_id(t, where), autopilot=t.get("autopilot"), rate_hz=rate,
            messages=messages, mount_offset_m=tuple(float(v) for v in offset),
            z_m=_num(t, "z_m", 0.0, where), sign_autopilot=sign,
            mount_yaw_rad=_num(t, "mount_yaw_rad", 0.0, where),
        ))
    anchors = {}
    for i, t in enumerate(data.get("anchor", [])):
        where = f"{source}: anchor[{i}]"
        _known_keys(t, "anchor", where)
        uid = _unit_id(t, where)
        anchors[uid] = anchor_estimate(
            uid, _num(t, "x_m", None, where), _num(t, "y_m", None, where),
            _num(t, "phi_rad", None, where), _num(t, "sigma_xy_m", 0.01, where),
            _num(t, "sigma_phi_rad", 0.005, where),
        )
    ids = [u.unit_id for u in units]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{source}: a unit id appears twice")
    key_file = swarm.get("key_file")
    tlog = swarm.get("tlog")
    if base is not None:
        key_file = None if key_file is None else str(base / key_file)
        tlog = None if tlog is None else str(base / tlog)
    fusion = {**HUB_FUSION_DEFAULTS, **data.get("fusion", {})}
    from colloc.fusion.engine import DEFAULTS as ENGINE_DEFAULTS

    unknown = sorted(set(fusion) - set(ENGINE_DEFAULTS))
    if unknown:
        raise ConfigError(f"{source}: [fusion] unknown key {unknown[0]!r} "
                          f"(see colloc.fusion.engine.DEFAULTS)")
    return SwarmConfig(
        units=units, anchors=anchors, fusion=fusion,
        key_file=key_file,
        listen=swarm.get("listen", DEFAULT_BIND), tlog=tlog,
        status_period_s=_num(swarm, "status_period_s", 1.0, source),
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
                             "mount_yaw_rad": u.mount_yaw_rad, "z_m": u.z_m}
            for u in cfg.units if u.autopilot
        },
    }


def anchors_from_record(record: dict) -> dict[int, PoseEstimate]:
    return {
        int(uid): PoseEstimate(int(uid), int(a["t_us"]), Pose2(a["x_m"], a["y_m"], a["phi_rad"]),
                               np.array(a["cov"], dtype=float))
        for uid, a in record.get("anchors", {}).items()
    }
