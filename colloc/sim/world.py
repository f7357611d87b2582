"""The simulated world: units' poses as a pure function of (seed, time).

No integration state: ``World(scenario, seed).pose(unit_id, t_s)`` is the same in every process
that builds the world from the same scenario and seed, whatever it asked before, so several
``colloc-unit --sim`` processes can each simulate their own sensors of one shared world.
Random waypoints are drawn from a generator keyed on (seed, unit id, waypoint index); their
prefix times are memoised, which is a cache of a pure function, not state. The exception is
``kind = "external"``: its pose is fed in live (``World.set_pose``), e.g. from an autopilot
simulator's truth by ``colloc demo --autopilot``; such a world lives in one process.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from colloc.base.errors import ConfigError
from colloc.base.types import Pose2, wrap_angle
from colloc.sim.scenario import Scenario, UnitSpec


def _lerp_angle(a, b, f):
    return wrap_angle(a + f * wrap_angle(b - a))


class _Polyline:
    """Drive along waypoints at a fixed speed, turning in place at each corner."""

    def __init__(self, points, speed_mps, *, turn_rate_rad_s, pause_s, initial_phi=None):
        self.points = [np.asarray(p, dtype=float) for p in points]
        self.speed, self.turn, self.pause = speed_mps, turn_rate_rad_s, pause_s
        self.initial_phi = initial_phi
        self.segments = []  # (t_start, kind, payload)
        self.t_end = 0.0
        self._extended_to = 0

    def _heading(self, i):
        d = self.points[i + 1] - self.points[i]
        return math.atan2(d[1], d[0])

    def extend(self, upto_index):
        """Add segments for legs up to ``upto_index`` (points must exist)."""
        while self._extended_to < min(upto_index, len(self.points) - 1):
            i = self._extended_to
            prev = (self.initial_phi if i == 0 else self._heading(i - 1))
            new = self._heading(i)
            if prev is None:
                prev = new
            dphi = wrap_angle(new - prev)
            if self.pause > 0 and i > 0:
                self.segments.append((self.t_end, "hold", (self.points[i], prev)))
                self.t_end += self.pause
            if abs(dphi) > 1e-9:
                self.segments.append((self.t_end, "turn", (self.points[i], prev, dphi)))
                self.t_end += abs(dphi) / self.turn
            length = float(np.linalg.norm(self.points[i + 1] - self.points[i]))
            self.segments.append((self.t_end, "drive", (self.points[i], self.points[i + 1], new)))
            self.t_end += length / self.speed
            self._extended_to += 1

    def pose(self, t_s) -> Pose2:
        starts = [s[0] for s in self.segments]
        k = max(0, int(np.searchsorted(starts, t_s, side="right")) - 1)
        t0, kind, p = self.segments[k]
        dt = max(0.0, t_s - t0)
        if kind == "hold":
            return Pose2(float(p[0][0]), float(p[0][1]), float(p[1]))
        if kind == "turn":
            point, prev, dphi = p
            f = min(1.0, dt * self.turn / abs(dphi))
            return Pose2(float(point[0]), float(point[1]), wrap_angle(prev + f * dphi))
        a, b, phi = p
        length = float(np.linalg.norm(b - a))
        f = min(1.0, dt * self.speed / length) if length > 0 else 1.0
        xy = a + f * (b - a)
        return Pose2(float(xy[0]), float(xy[1]), float(phi))


class _External:
    """A pose fed from outside (``World.set_pose``: e.g. an autopilot simulator's truth), the
    one kind that is not a pure function of (seed, time). Between samples it interpolates;
    after the last one it carries on at the last velocity for up to ``EXTRAPOLATE_S`` (the
    feed comes at 10-50 Hz, a camera frame between two samples should not see the robot stand
    still), then holds. Before the first sample it is the scenario's ``pose``. Thread-safe: the
    feeder and the units' threads share it."""

    EXTRAPOLATE_S = 0.2
    KEEP = 2000  # samples: ~100 s at 20 Hz, far more than any unit looks back

    def __init__(self, initial: Pose2):
        self.initial = initial
        self._t: deque[float] = deque(maxlen=self.KEEP)
        self._p: deque[Pose2] = deque(maxlen=self.KEEP)
        self._lock = threading.Lock()

    def set(self, t_s: float, pose: Pose2) -> None:
        with self._lock:
            if self._t and t_s <= self._t[-1]:
                if t_s < self._t[-1]:
                    raise ConfigError(f"external pose at t={t_s:.6f} s is older than the last "
                                      f"one ({self._t[-1]:.6f} s): samples must come in order")
                self._p[-1] = pose  # same instant: the newer value wins
                return
            self._t.append(float(t_s))
            self._p.append(pose)

    def pose(self, t_s: float) -> Pose2:
        with self._lock:
            if not self._t:
                return self.initial
            ts, ps = self._t, self._p
            if t_s <= ts[0]:
                return ps[0]
            if t_s >= ts[-1]:
                if len(ts) < 2:
                    return ps[-1]
                a, b, ta, tb = ps[-2], ps[-1], ts[-2], ts[-1]
                f = min(t_s - tb, self.EXTRAPOLATE_S) / (tb - ta)
                return Pose2(b.x_m + f * (b.x_m - a.x_m), b.y_m + f * (b.y_m - a.y_m),
                             wrap_angle(b.phi_rad + f * wrap_angle(b.phi_rad - a.phi_rad)))
            i = bisect.bisect_right(ts, t_s) - 1  # deque supports indexing: O(n) but n small
            a, b, ta, tb = ps[i], ps[i + 1], ts[i], ts[i + 1]
            f = (t_s - ta) / (tb - ta)
            return Pose2(a.x_m + f * (b.x_m - a.x_m), a.y_m + f * (b.y_m - a.y_m),
                         _lerp_angle(a.phi_rad, b.phi_rad, f))


class _Trajectory:
    def __init__(self, spec: UnitSpec, scenario: Scenario, seed: int):
        self.spec, t = spec, spec.trajectory
        self.kind = t["kind"]
        if self.kind == "static":
            self.fixed = Pose2(*(float(v) for v in t["pose"]))
        elif self.kind == "external":
            self.external = _External(Pose2(*(float(v) for v in t["pose"])))
        elif self.kind == "zigzag":
            (x0, y0), (x1, y1), legs = t["start"], t["end"], int(t["legs"])
            # advance along the longer side of the box, swing across the shorter one
            if abs(x1 - x0) >= abs(y1 - y0):
                pts = [(x0 + (x1 - x0) * i / legs, y0 if i % 2 == 0 else y1)
                       for i in range(legs + 1)]
            else:
                pts = [(x0 if i % 2 == 0 else x1, y0 + (y1 - y0) * i / legs)
                       for i in range(legs + 1)]
            # ping-pong so the path goes on for as long as the scenario runs
            self.poly = _Polyline(pts + pts[-2::-1], t["speed_mps"], turn_rate_rad_s=0.5,
                                  pause_s=0.0)
            self.poly.extend(len(self.poly.points))
            self.period = self.poly.t_end
        elif self.kind == "waypoints":
            self.seed, self.uid = seed, spec.id
            m = float(t.get("margin_m", 0.5))
            self.box = (scenario.area_x_m[0] + m, scenario.area_x_m[1] - m,
                        scenario.area_y_m[0] + m, scenario.area_y_m[1] - m)
            if self.box[0] >= self.box[1] or self.box[2] >= self.box[3]:
                raise ConfigError(f"{scenario.path}: unit {spec.id}: margin_m leaves no area")
            start = t.get("start")
            first = (np.array(start[:2], float) if start is not None else self._waypoint(0))
            self.poly = _Polyline([first], t["speed_mps"],
                                  turn_rate_rad_s=t.get("turn_rate_rad_s", 1.0),
                                  pause_s=t.get("pause_s", 0.0),
                                  initial_phi=None if start is None else float(start[2]))
        elif self.kind == "scripted":
            k = np.asarray(t["keyframes"], dtype=float)
            self.kt, self.kxy, self.kphi = k[:, 0], k[:, 1:3], k[:, 3]
        elif self.kind == "stations":
            # placed by hand at each mark: a few mm off it (the scored truth is the mark)
            sigma = scenario.landmark.placement_sigma_m
            self.positions = []
            for i, p in enumerate(t["positions"]):
                off = np.random.default_rng([seed, spec.id, i, 0x91ACE]).standard_normal(2)
                self.positions.append((float(p[0]) + sigma * off[0], float(p[1]) + sigma * off[1],
                                       *(float(v) for v in p[2:])))
            dwells = t.get("dwells_s") or [float(t["dwell_s"])] * len(self.positions)
            self.starts = np.concatenate([[0.0], np.cumsum(np.asarray(dwells, dtype=float))])

    def _waypoint(self, index):
        rng = np.random.default_rng([self.seed, self.uid, index])
        x0, x1, y0, y1 = self.box
        return np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])

    def pose(self, t_s: float) -> Pose2:
        t_s = max(0.0, float(t_s))
        if self.kind == "static":
            return self.fixed
        if self.kind == "external":
            return self.external.pose(t_s)
        if self.kind == "zigzag":
            return self.poly.pose(math.fmod(t_s, self.period))
        if self.kind == "waypoints":
            while self.poly.t_end <= t_s:
                self.poly.points.append(self._waypoint(len(self.poly.points)))
                self.poly.extend(len(self.poly.points))
            return self.poly.pose(t_s)
        if self.kind == "scripted":
            if t_s >= self.kt[-1]:
                return Pose2(float(self.kxy[-1, 0]), float(self.kxy[-1, 1]), float(self.kphi[-1]))
            i = max(0, int(np.searchsorted(self.kt, t_s, side="right")) - 1)
            f = (t_s - self.kt[i]) / (self.kt[i + 1] - self.kt[i])
            xy = self.kxy[i] + f * (self.kxy[i + 1] - self.kxy[i])
            return Pose2(float(xy[0]), float(xy[1]), _lerp_angle(self.kphi[i], self.kphi[i + 1], f))
        i = min(int(np.searchsorted(self.starts, t_s, side="right")) - 1, len(self.positions) - 1)
        p = self.positions[i]
        return Pose2(p[0], p[1], p[2] if len(p) == 3 else 0.0)


@dataclass(frozen=True)
class BeamHit:
    unit_id: int
    surface_m: float  # along the beam axis to the landmark surface (or to its closest point)
    centre_m: float  # to the landmark axis
    lateral_m: float  # signed distance of the landmark axis from the beam axis


class World:
    """Units of a scenario with their trajectories, walls, and presence (``unit_absent`` faults).

    Parameters
    ----------
    scenario : Scenario
    seed : int
        Keys every random trajectory; the same (scenario, seed) is the same world everywhere.
    """

    def __init__(self, scenario: Scenario, seed: int = 0):
        self.scenario, self.seed = scenario, int(seed)
        self.units = {u.id: u for u in scenario.units}
        self._traj = {u.id: _Trajectory(u, scenario, self.seed) for u in scenario.units}
        self._absent = [(f.unit, f.t_s) for f in scenario.faults if f.kind == "unit_absent"]

    @property
    def unit_ids(self) -> list[int]:
        return sorted(self.units)

    def pose(self, unit_id: int, t_s: float) -> Pose2:
        """True pose of ``unit_id`` at sim time ``t_s`` (seconds)."""
        try:
            return self._traj[unit_id].pose(t_s)
        except KeyError:
            raise ConfigError(f"{self.scenario.path}: no unit {unit_id} in the world") from None

    def set_pose(self, unit_id: int, t_s: float, pose: Pose2) -> None:
        """Feed the true pose of an ``external`` unit at sim time ``t_s`` (in time order)."""
        traj = self._traj.get(unit_id)
        if traj is None or traj.kind != "external":
            raise ConfigError(f"{self.scenario.path}: unit {unit_id} has no external trajectory "
                              "(only kind = \"external\" takes poses from outside)")
        traj.external.set(t_s, pose)

    def poses(self, t_s: float) -> dict[int, Pose2]:
        return {uid: self.pose(uid, t_s) for uid in self.unit_ids}

    def twist(self, unit_id: int, t_s: float, dt_s: float = 0.01) -> tuple[float, float]:
        """True (forward speed m/s, yaw rate rad/s) at ``t_s``: what wheel odometry measures.
        Central differences of the pure pose function."""
        a = self.pose(unit_id, max(0.0, t_s - dt_s))
        b = self.pose(unit_id, t_s + dt_s)
        span = (t_s + dt_s) - max(0.0, t_s - dt_s)
        heading = self.pose(unit_id, t_s).phi_rad
        v = ((b.x_m - a.x_m) * math.cos(heading) + (b.y_m - a.y_m) * math.sin(heading)) / span
        return v, wrap_angle(b.phi_rad - a.phi_rad) / span

    def present(self, unit_id: int, t_s: float) -> bool:
        return not any(u == unit_id and a <= t_s < b for u, (a, b) in self._absent)

    def station_count(self, unit_id: int) -> int:
        traj = self._traj[unit_id]
        return len(traj.positions) if traj.kind == "stations" else 1

    def station_window(self, unit_id: int, index: int) -> tuple[float, float]:
        """[start_s, end_s) of station ``index`` of a stations trajectory."""
        traj = self._traj[unit_id]
        if traj.kind != "stations" or not 0 <= index < len(traj.positions):
            raise IndexError(f"unit {unit_id} has no station {index}")
        return float(traj.starts[index]), float(traj.starts[index + 1])

    def wall_distance(self, x_m: float, y_m: float, angle_rad: float) -> float:
        """Distance from (x, y) along ``angle_rad`` to the area's walls (inf if outside)."""
        (x0, x1), (y0, y1) = self.scenario.area_x_m, self.scenario.area_y_m
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        best = math.inf
        for lo, hi, p, d in ((x0, x1, x_m, c), (y0, y1, y_m, s)):
            if abs(d) > 1e-12:
                for wall in (lo, hi):
                    t = (wall - p) / d
                    if t > 0:
                        q = (x_m + t * c, y_m + t * s)
                        if x0 - 1e-9 <= q[0] <= x1 + 1e-9 and y0 - 1e-9 <= q[1] <= y1 + 1e-9:
                            best = min(best, t)
        return best

    def beam_hits(self, observer_id: int, angle_rad: float, t_s: float,
                  reach_m: float) -> list[BeamHit]:
        """Landmarks whose axis lies ahead of the observer within ``reach_m`` of the beam axis
        (laterally), nearest first. ``angle_rad`` is the beam's world angle."""
        me = self.pose(observer_id, t_s)
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        radius = self.scenario.landmark.radius_m
        hits = []
        for uid in self.unit_ids:
            if uid == observer_id or not self.present(uid, t_s):
                continue
            p = self.pose(uid, t_s)
            dx, dy = p.x_m - me.x_m, p.y_m - me.y_m
            along, lateral = dx * c + dy * s, -dx * s + dy * c
            if along <= radius or abs(lateral) > reach_m + radius:
                continue
            inside = radius * radius - lateral * lateral
            if inside > 0:
                surface = along - math.sqrt(inside)
            else:  # the axis misses: the closest point of the cylinder
                surface = math.hypot(along, lateral) - radius
            hits.append(BeamHit(uid, surface, math.hypot(dx, dy), lateral))
        return sorted(hits, key=lambda h: h.surface_m)

    def truth(self, observer_id: int, target_id: int, t_s: float) -> tuple[float, float]:
        """True (range_m centre to centre, bearing_rad relative to the observer's heading)."""
        a, b = self.pose(observer_id, t_s), self.pose(target_id, t_s)
        dx, dy = b.x_m - a.x_m, b.y_m - a.y_m
        return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - a.phi_rad)
