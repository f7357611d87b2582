"""The fusion node behind ``colloc-hub`` (colloc.apps.hub): listen to every unit, fuse, stream
each robot's pose.

One thread, one loop: poll the observation bus (waiting at most until the next pose deadline),
feed the fusion engine, send what the pose streamers have due, refresh the status lines. Every
frame received and sent goes to the tlog, and so does every estimate the engine gives out
(COLLOC_FUSED_POSE, full precision), so ``colloc replay`` can re-run fusion and check the
outputs bit for bit. The engine config goes beside the tlog as ``<tlog>.json``.

Hostile or faulty input never stops the loop: the listener drops (and counts by reason) frames
that are not genuine, values no unit can measure, capture times outside a window around the
hub's clock and message types the hub does not use, before they reach the tlog or fusion; an
error inside fusion is counted (``fusion_errors``) and the input dropped; a pose that is not
finite is never sent (the streamer withholds it and counts it). An existing tlog is never
appended to: a new session gets a new file (``hub-1.tlog``...), named on stderr. The signing
timestamps of every stream persist beside the configured tlog (``<tlog>.signing``), so frames
captured before a restart stay refused after it.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import deque
from pathlib import Path

from colloc.base.errors import CollocError
from colloc.base.types import Observation, PoseEstimate, TrackState
from colloc.hub import swarm
from colloc.mavlink import dialect
from colloc.mavlink.signing import FUTURE_TOLERANCE_S
from colloc.mavlink.tlog import TlogWriter, fresh_path
from colloc.transport.bus import DROP_NAMES, ListenerConfig, ObservationListener, UnitStatus, pack
from colloc.transport.pose_out import PoseStreamer

HUB_SYSTEM_ID = 245  # records of the hub's own estimates in the tlog
HUB_COMPONENT_ID = 191
NO_ESTIMATE = 2  # COLLOC_FUSED_POSE.valid when the engine had no estimate yet
# capture times accepted around the hub's clock (units are NTP-synchronised: milliseconds
# apart); older input would be rejected by fusion as out of order, newer would hold up the
# reorder buffer and every later observation behind it
CAPTURE_PAST_S = 10.0
CAPTURE_FUTURE_S = 2.0
POLL_BUDGET_S = 0.005  # at most about this much receiving per turn


def state_name(state: TrackState) -> str:
    """A unit's TrackState as status lines and diagnostics show it: the enum's name in lower
    case, but FAULT in capitals, so that it stands out."""
    return state.name if state is TrackState.FAULT else state.name.lower()


def _hub_types() -> frozenset[int]:
    mod = dialect.load()
    return frozenset({mod.MAVLINK_MSG_ID_COLLOC_OBSERVATION, mod.MAVLINK_MSG_ID_COLLOC_UNIT_STATUS,
                      mod.MAVLINK_MSG_ID_COLLOC_ODOMETRY})


def fused_pose_message(mav, uid: int, t_us: int, *, est: PoseEstimate | None):
    if est is None:
        nan = math.nan
        return mav.colloc_fused_pose_encode(t_us, t_us, nan, nan, nan, [nan] * 6, nan, nan, uid,
                                            0, NO_ESTIMATE)
    c = est.cov
    tri = [float(c[0][0]), float(c[0][1]), float(c[0][2]), float(c[1][1]), float(c[1][2]),
           float(c[2][2])]
    return mav.colloc_fused_pose_encode(
        int(est.t_us), t_us, float(est.pose.x_m), float(est.pose.y_m), float(est.pose.phi_rad), tri,
        float(est.vel_mps[0]), float(est.vel_mps[1]), uid, int(est.reset_counter) % 256,
        1 if est.valid else 0,
    )


class _Rate:
    """Events per second over a sliding window."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self._t: deque = deque()

    def add(self, now: float, n: int = 1) -> None:
        for _ in range(n):
            self._t.append(now)
        if self._t[0] < now - 2 * self.window_s:  # trimmed here too: --quiet never asks rate()
            self.rate(now)

    def rate(self, now: float) -> float:
        while self._t and self._t[0] < now - self.window_s:
            self._t.popleft()
        return len(self._t) / self.window_s


def feed_odometry(engine, msg) -> bool:
    """A unit's COLLOC_ODOMETRY into the engine (used by the hub and by replay alike)."""
    return engine.add_odometry(msg.unit_id, msg.t_us, msg.v_mps, msg.omega_radps)


class Hub:
    """The hub's state: listener, engine, one PoseStreamer per robot with an autopilot link."""

    def __init__(self, cfg: swarm.SwarmConfig, *, engine=None, key: bytes | None = None,
                 clock_us=None, out=sys.stdout, tlog_path: str | None = None):
        if engine is None:
            from colloc.fusion.engine import FusionEngine

            engine = FusionEngine(cfg.unit_ids, cfg.anchors, **cfg.fusion)
        self.cfg = cfg
        self.engine = engine
        self.clock_us = clock_us or (lambda: time.time_ns() // 1000)
        self._out = out
        tlog_path = tlog_path or cfg.tlog
        self.tlog = None
        signing_state = None
        if tlog_path:
            # a new session never appends to an old one (replay could check neither)
            chosen = fresh_path(tlog_path)
            if chosen != tlog_path:
                print(f"colloc-hub: {tlog_path} exists: this session's tlog is {chosen}",
                      file=sys.stderr)
            self.tlog = TlogWriter(chosen)
            Path(chosen + ".json").write_text(json.dumps(swarm.to_record(cfg), indent=1))
            signing_state = tlog_path + ".signing"  # one per configured log, across sessions
        # a small batch per step keeps pose deadlines while a burst is drained: 32
        # observations cost the engine a few ms (256 took longer than a 30 Hz period)
        try:
            self.listener = ObservationListener(
                cfg.listen, key, ListenerConfig(
                    max_datagrams=32, accept_types=_hub_types(),
                    capture_window_s=(CAPTURE_PAST_S, CAPTURE_FUTURE_S),
                    future_tolerance_s=FUTURE_TOLERANCE_S),
                tlog=self.tlog, clock_us=self.clock_us, signing_state=signing_state)
        except CollocError:
            if self.tlog is not None:
                self.tlog.close()
            raise
        self.fusion_errors = 0
        self._mav = dialect.load().MAVLink(None, srcSystem=HUB_SYSTEM_ID,
                                           srcComponent=HUB_COMPONENT_ID)
        self.streamers: dict[int, PoseStreamer] = {}
        for u in cfg.units:
            if u.autopilot:
                self.streamers[u.unit_id] = PoseStreamer(
                    u.autopilot, u.unit_id, u.pose_config(),
                    key=key if u.sign_autopilot else None, source=self._source(u.unit_id),
                    clock_us=self.clock_us, tlog=self.tlog,
                )
        self.last_fix_us: dict[int, int] = {}
        self.last_est: dict[int, PoseEstimate | None] = {}
        self._obs_rate = {uid: _Rate() for uid in cfg.unit_ids}
        self.observations = 0
        self.rejected = 0
        self._next_status = time.monotonic()
        self._status_lines = 0
        self.unit_status: dict[int, UnitStatus] = {}  # latest COLLOC_UNIT_STATUS per unit
        self._pose_rate = {uid: _Rate() for uid in self.streamers}

    def _source(self, uid: int):
        return lambda t_us: self.estimate(uid, t_us)

    def estimate(self, uid: int, t_us: int) -> PoseEstimate | None:
        """The engine's estimate, recorded in the tlog (replay makes the same call)."""
        est = self.engine.estimate(uid, t_us)
        if self.tlog is not None:
            self.tlog.write(pack(self._mav, fused_pose_message(self._mav, uid, t_us, est=est)))
        self.last_est[uid] = est
        return est

    def step(self, max_wait_s: float = 0.05) -> int:
        """One turn of the loop; returns the number of observations fused."""
        deadlines = [d for s in self.streamers.values() if (d := s.next_deadline()) is not None]
        now = time.monotonic()
        wait = max(0.0, min([max_wait_s, *(d - now for d in deadlines)]))
        fused = 0
        # what is due goes out before the receiving: a flood must not make a pose late
        self.listener.wait(wait)
        self._send_due()
        self.listener.poll(0.0, budget_s=POLL_BUDGET_S)
        # in arrival order, which is the tlog's: replay feeds the engine the same sequence
        for obs in self.listener.arrivals:
            if not isinstance(obs, Observation):
                self._message(obs)
                continue
            self.observations += 1
            now = time.monotonic()
            if obs.observer_id in self._obs_rate:
                self._obs_rate[obs.observer_id].add(now)
            try:
                ok = self.engine.add_observation(obs)
            except (ArithmeticError, ValueError, IndexError) as exc:
                # a numerical corner inside fusion must not stop every robot's pose stream
                self.fusion_errors += 1
                if self.fusion_errors == 1:
                    print(f"colloc-hub: fusion failed on {obs}: {type(exc).__name__}: {exc} "
                          f"(dropped, counted as fusion_errors)", file=sys.stderr)
                ok = False
            if ok:
                fused += 1
                for uid in (obs.observer_id, obs.target_id):
                    self.last_fix_us[uid] = max(self.last_fix_us.get(uid, 0), obs.t_capture_us)
            else:
                self.rejected += 1
        now = self._send_due()
        if self.tlog is not None:
            self.tlog.maybe_flush()  # a kill -9 loses at most the flush period
        if self.cfg.status_period_s > 0 and now >= self._next_status:
            self._next_status = now + self.cfg.status_period_s
            self.print_status(now)
        return fused

    def _send_due(self) -> float:
        now = time.monotonic()
        for uid, streamer in self.streamers.items():
            if streamer.run_pending(now):
                self._pose_rate[uid].add(now)
        return now

    def _message(self, msg) -> None:
        kind, sender = msg.get_type(), msg.get_srcSystem()
        if kind == "COLLOC_UNIT_STATUS" and msg.unit_id == sender:
            self.unit_status[msg.unit_id] = UnitStatus.from_message(msg)
        elif kind == "COLLOC_ODOMETRY" and msg.unit_id == sender:
            try:
                feed_odometry(self.engine, msg)
            except (ArithmeticError, ValueError, IndexError):
                self.fusion_errors += 1

    def status_lines(self, now: float) -> list[str]:
        t_us = self.clock_us()
        lines = []
        for uid in self.cfg.unit_ids:
            fix = self.last_fix_us.get(uid)
            age = "   never" if fix is None else f"{(t_us - fix) * 1e-6:7.2f}s"
            est = self.last_est.get(uid)
            if uid in self.cfg.anchors:
                sigma = "  anchor"
            elif est is None:
                sigma = "       -"
            else:
                var = 0.5 * (float(est.cov[0][0]) + float(est.cov[1][1]))
                sigma = f"{math.sqrt(max(var, 0.0)):7.3f}m" + ("" if est.valid else " LOST")
            rate = self._pose_rate.get(uid)
            out = "     -" if rate is None else f"{rate.rate(now):6.1f}/s"
            line = (f"unit {uid:3d}  last fix {age}  sigma {sigma}  "
                    f"obs {self._obs_rate[uid].rate(now):6.1f}/s  pose out {out}")
            st = self.unit_status.get(uid)
            if st is not None:
                line += (f"  [{state_name(st.state)} {st.frame_rate_hz:4.1f} fps"
                         f" faults lidar {st.lidar_faults} servo {st.servo_faults}"
                         f" camera {st.camera_faults}]")
            lines.append(line)
        lines.append(self.bus_line())
        return lines

    def drops(self) -> dict[str, int]:
        """Every input dropped, by reason: the listener's, the kernel's and fusion's."""
        c = self.listener.counters
        out = {name: c[name] for name in DROP_NAMES if c[name]}
        kernel = self.listener.kernel_drops()
        if kernel:
            out["kernel"] = kernel
        if self.fusion_errors:
            out["fusion_errors"] = self.fusion_errors
        return out

    def withheld(self) -> int:
        """Pose sends withheld because a value was not finite (never sent to an autopilot)."""
        return sum(getattr(s, "withheld", 0) for s in self.streamers.values())

    def bus_line(self) -> str:
        c = self.listener.counters
        # the historic five always, then any other drop reason that happened
        line = (f"bus: accepted {c['accepted']} unsigned {c['unsigned']} bad_sig "
                f"{c['bad_signature']} replayed {c['replayed']} malformed {c['malformed']}")
        shown = {"unsigned", "bad_signature", "replayed", "malformed"}
        for name, n in self.drops().items():
            if name not in shown:
                line += f" {name} {n}"
        line += f"  fusion rejected {self.rejected}"
        withheld = self.withheld()
        if withheld:
            line += f"  poses withheld {withheld}"
        return line

    def print_status(self, now: float) -> None:
        if self._out is None:
            return
        for uid in self.cfg.unit_ids:
            if uid not in self.cfg.anchors and uid not in self.streamers:
                self.estimate(uid, self.clock_us())  # streamed units refresh on their own
        lines = self.status_lines(now)
        tty = getattr(self._out, "isatty", lambda: False)()
        if tty and self._status_lines:
            self._out.write(f"\x1b[{self._status_lines}F\x1b[J")  # redraw in place
        self._out.write("\n".join(lines) + "\n")
        self._out.flush()
        self._status_lines = len(lines)

    def run(self, duration_s: float | None = None) -> None:
        end = None if duration_s is None else time.monotonic() + duration_s
        while end is None or time.monotonic() < end:
            self.step()

    def finish(self) -> None:
        """Fuse what is still queued, then print a last status line (the final counts)."""
        for _ in range(100):
            before = sum(self.listener.counters.values())
            self.step()
            if sum(self.listener.counters.values()) == before:
                break
        self.print_status(time.monotonic())

    def close(self) -> None:
        for s in self.streamers.values():
            s.close()
        self.listener.close()  # saves the signing timestamps
        if self.tlog is not None:
            self.tlog.close()
