"""``colloc replay LOG [--json]``: re-run fusion on a hub's tlog and check it reproduces itself.

The tlog holds, in processing order, every accepted observation frame and a COLLOC_FUSED_POSE
record of every estimate the hub's engine gave out. Replay builds a fresh engine from the
config saved beside the log (``LOG.json``, or ``--config swarm.toml``), feeds it the same
observations in the same order, asks it for the same estimates at the same times, and compares
each field bit for bit (as IEEE-754 doubles; NaN equals NaN of the same bits).

A log with a corrupt or truncated record (a bad byte, a hub killed mid-write) is replayed up to
that record; the result says where it stopped (``stopped_at_byte``, ``stop_reason``). Exit
status: 0 the whole log replayed bit-identical, 1 a mismatch, 2 identical up to where the log
stopped being readable.
"""

from __future__ import annotations

import argparse
import json
import struct
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

from colloc.base.errors import ConfigError, PacketError
from colloc.hub import swarm
from colloc.mavlink import codec, dialect
from colloc.mavlink.tlog import TlogCorrupt, read_records
from colloc.transport.bus import pack


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


@dataclass
class ReplayResult:
    observations: int = 0
    rejected: int = 0
    outputs: int = 0
    mismatches: int = 0
    first_mismatch: dict | None = None
    poses: int = 0
    pose_mismatches: int = 0
    other_frames: int = 0
    engine_counters: dict = field(default_factory=dict)
    stopped_at_byte: int | None = None  # the first unreadable record (None: read to the end)
    stop_reason: str | None = None
    bytes_not_replayed: int = 0

    @property
    def identical(self) -> bool:
        return self.mismatches == 0 and self.pose_mismatches == 0 and self.outputs > 0


_FIELDS = ("t_us", "x_m", "y_m", "phi_rad", "cov", "vel_x_mps", "vel_y_mps", "unit_id",
           "reset_counter", "valid")


def _fields(msg) -> tuple:
    return tuple(tuple(v) if isinstance(v, list) else v for v in
                 (getattr(msg, name) for name in _FIELDS))


def _same(a, b) -> bool:
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return _bits(float(a)) == _bits(float(b))
    return a == b


class _PoseCheck:
    """Rebuilds each streamed robot's ODOMETRY / VISION_POSITION_ESTIMATE from the replayed
    estimate and compares every field with the recorded frame."""

    def __init__(self, record: dict, res: ReplayResult):
        from colloc.transport import pose_out

        mod = dialect.load()
        self.ids = {mod.MAVLINK_MSG_ID_ODOMETRY, mod.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE}
        self._component = pose_out.COMPONENT_ID
        self._res = res
        self._streamers, self._encoders = {}, {}
        for uid, spec in record.get("streams", {}).items():
            u = int(uid)
            config = pose_out.PoseOutConfig(
                messages=tuple(spec["messages"]), mount_offset_m=spec["mount_offset_m"],
                mount_yaw_rad=spec.get("mount_yaw_rad", 0.0), z_m=spec["z_m"],
                autopilot_type=spec.get("autopilot_type", "generic"))
            self._streamers[u] = pose_out.PoseStreamer("", u, config, link=_NullLink())
            self._encoders[u] = mod.MAVLink(None, srcSystem=u, srcComponent=self._component)
        self._last: dict = {}
        self._pending: dict = {u: deque() for u in self._streamers}

    def estimate(self, uid: int, est) -> None:
        self._last[uid] = est

    def handles(self, sysid: int, msg) -> bool:
        return sysid in self._streamers and msg.get_srcComponent() == self._component

    def check(self, sysid: int, msg) -> None:
        res = self._res
        res.poses += 1
        pending = self._pending[sysid]
        if not pending:
            est = self._last.get(sysid)
            if est is not None:
                # time_usec as recorded: the autopilot's time base (TIMESYNC) is not replayed
                stamp = getattr(msg, "time_usec", getattr(msg, "usec", None))
                pending.extend(self._streamers[sysid].build_messages(est, stamp))
        expected = pending.popleft() if pending else None
        if expected is not None:
            enc = self._encoders[sysid]
            expected = codec.decode(pack(enc, expected))
        ok = expected is not None and expected.get_type() == msg.get_type() and all(
            _same(getattr(msg, f), getattr(expected, f)) for f in msg.get_fieldnames())
        if not ok:
            res.pose_mismatches += 1
            if res.first_mismatch is None:
                res.first_mismatch = {"recorded": str(msg), "replayed": str(expected)}


class _NullLink:
    def write(self, frame: bytes) -> bool:
        return True

    def close(self) -> None:
        pass


def load_record(log: Path, config: str | None) -> dict:
    if config is not None:
        cfg = swarm.load(config)
        return swarm.to_record(cfg)
    side = Path(str(log) + ".json")
    if not side.is_file():
        raise ConfigError(f"{side} not found: pass --config swarm.toml (the hub's config)")
    return json.loads(side.read_text())


def replay(log: str | Path, record: dict, engine_factory=None) -> ReplayResult:
    """Re-run fusion over ``log`` with the engine described by ``record``."""
    from colloc.hub.node import HUB_COMPONENT_ID, HUB_SYSTEM_ID, feed_odometry, fused_pose_message

    if engine_factory is None:
        from colloc.fusion.engine import FusionEngine as engine_factory
    engine = engine_factory(record["unit_ids"], swarm.anchors_from_record(record),
                            **record.get("fusion", {}))
    mod = dialect.load()
    encoder = mod.MAVLink(None, srcSystem=HUB_SYSTEM_ID, srcComponent=HUB_COMPONENT_ID)
    res = ReplayResult()
    poses = _PoseCheck(record, res)
    records = read_records(log)
    offset = 0
    while True:
        try:
            offset, _t, frame = next(records)
            msg = codec.decode(frame)
            mid = msg.get_msgId()
            sysid = msg.get_srcSystem()
            obs = codec.observation_from_message(msg, sysid) \
                if mid == mod.MAVLINK_MSG_ID_COLLOC_OBSERVATION else None
        except StopIteration:
            break
        except PacketError as exc:  # what is before it was replayed; say where it stopped
            res.stopped_at_byte = exc.offset if isinstance(exc, TlogCorrupt) else offset
            res.stop_reason = str(exc)
            res.bytes_not_replayed = Path(log).stat().st_size - res.stopped_at_byte
            break
        if obs is not None:
            res.observations += 1
            if not engine.add_observation(obs):
                res.rejected += 1
        elif mid == mod.MAVLINK_MSG_ID_COLLOC_ODOMETRY and msg.unit_id == sysid:
            feed_odometry(engine, msg)
        elif mid == mod.MAVLINK_MSG_ID_COLLOC_FUSED_POSE and sysid == HUB_SYSTEM_ID:
            recorded = _fields(msg)
            est = engine.estimate(msg.unit_id, msg.t_request_us)
            # through the same encoder and decoder as the hub's record: doubles stay exact
            again = _fields(codec.decode(pack(encoder, fused_pose_message(
                encoder, msg.unit_id, msg.t_request_us, est=est))))
            res.outputs += 1
            poses.estimate(msg.unit_id, est)
            if not _same(recorded, again):
                res.mismatches += 1
                if res.first_mismatch is None:
                    res.first_mismatch = {"recorded": repr(recorded), "replayed": repr(again)}
        elif mid in poses.ids and poses.handles(sysid, msg):
            poses.check(sysid, msg)
        else:
            res.other_frames += 1
    res.engine_counters = dict(getattr(engine, "counters", {}))
    return res


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="colloc replay", description=__doc__.split("\n\n")[0])
    parser.add_argument("log", help="a hub tlog")
    parser.add_argument("--config", help="swarm.toml, if LOG.json is missing")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    log = Path(args.log)
    if not log.is_file():  # before the sidecar: the tlog is what the user named
        raise ConfigError(f"{log}: no such tlog")
    try:
        result = replay(log, load_record(log, args.config))
    except PacketError as exc:
        raise ConfigError(f"{log}: {exc}") from None
    if args.json:
        print(json.dumps({**asdict(result), "identical": result.identical}))
        if result.stopped_at_byte is not None:
            return 2 if result.identical else 1
    else:
        print(f"{log}: {result.observations} observations ({result.rejected} rejected), "
              f"{result.outputs} estimates and {result.poses} pose frames re-computed, "
              f"{result.mismatches + result.pose_mismatches} mismatches"
              + (" -> bit-identical" if result.identical else ""))
        if result.first_mismatch:
            print(f"first mismatch: {result.first_mismatch}")
        if result.stopped_at_byte is not None:
            print(f"{log}: stopped at byte {result.stopped_at_byte} ({result.stop_reason}): "
                  f"the last {result.bytes_not_replayed} bytes were not replayed")
            return 2 if result.identical else 1
    return 0 if result.identical else 1
