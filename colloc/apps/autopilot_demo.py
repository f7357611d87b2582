"""``colloc demo --autopilot ardupilot``: a robot driven by a real autopilot on colloc's pose.

One robot is an ArduPilot Rover SITL vehicle (skid-steer) with no GPS and no compass: its EKF3
takes position and heading only from colloc (``autopilot_type = "ardupilot"``, SERIAL1 over TCP).

colloc's side, by default, is the real unit pipeline in real time: three anchor units and the
robot's own unit are ``UnitController``s on the simulator's hardware (colloc.sim.rig: rendered
camera -> C particle-filter tracker -> servo -> lidar, each unit's noise tables its own
characterisation), one thread each, observing a simulated World whose robot is an
``external`` trajectory fed live from SITL's truth (SIMSTATE), so rendering, beam hits and truth
all see the SITL rover. The anchors measure the robot (its position), the robot's unit measures
the anchors (its heading). ``--fast-model`` swaps the units for ``TruthUnits``: range and bearing
drawn from SIMSTATE with the paper's noise tables, round-robin at the SIMSTATE rate (a fast
model, not a headline figure). ``--odometry`` adds the robot's simulated wheel odometry to the
engine (without it the heading lags each pivot: docs/autopilot.md). Either way a FusionEngine
fuses the observations and the PoseStreamer sends the engine's estimate. The robot is put in
GUIDED and sent the corners of a square one after another (SET_POSITION_TARGET_LOCAL_NED); a
corner counts as reached when the *autopilot's* estimate is within ``reach_m`` of it.

The table: which measurement model ran (and the frame rate each unit kept), colloc's estimate
vs truth (position, and heading with the sigma it was sent with), the autopilot's estimate vs
truth, the cross-track error of the true path from each
side of the square (all of it, and away from the corners, where a turn necessarily leaves the
line), and the laps.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colloc.base.errors import CollocError, ConfigError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE
from colloc.base.types import Observation, Pose2, wrap_angle
from colloc.fusion.engine import FusionEngine

ROBOT = 2
# colloc world: x east, y north; origin = the EKF origin (SITL's home)
# Within ~9 m of every point of the default 5 m square: at 12.7 m (the corners' distance with
# the anchors 4 m further out) the unit pipeline's lidar could not confirm the robot's landmark
# and one anchor never measured (the fast model does not know such limits).
ANCHORS = {1: (-1.5, -1.5, math.pi / 4), 3: (6.5, -1.5, 3 * math.pi / 4),
           4: (2.5, 7.0, -math.pi / 2)}
SITL_PARAMS = {
    "VISO_DELAY_MS": 0,  # colloc stamps at send time, already predicted forward
    "SERIAL1_BAUD": 921,
    "SERVO1_FUNCTION": 73,  # skid steering (throttle left / right): pivots at the corners
    "SERVO3_FUNCTION": 74,
    "WP_SPEED": 0.8,
    "WP_RADIUS": 0.3,
    # the path controller's position gain: at the default 0.2 the rover ran 0.3 m beside each
    # leg after a pivot (p95 0.27-0.30 m); 1.2 gave p95 0.18 m (docs/autopilot.md)
    "PSC_POS_P": 1.2,
}
GUIDED = 15  # Rover custom mode
POSITION_ONLY = 0b110111111000  # SET_POSITION_TARGET type_mask: use x, y, z
MODELS = ("unit", "fast")
# the landmark colours of colloc/sim/scenarios/swarm.toml's first four units
COLOURS = {1: ("green", "red", 1), 2: ("blue", "yellow", 2), 3: ("magenta", "green", 1),
           4: ("red", "blue", 2)}
# the unit pipeline's rate: the scenarios' 30 fps (docs/autopilot.md: what this machine keeps)
UNIT_FPS = 30.0
UNIT_PARTICLES = 1024
# inputs from four unit threads arrive a few ms out of capture order: the engine's reorder
# buffer sorts them (the hub holds 0.2 s; the pose is predicted forward to the send time anyway)
REORDER_LAG_S = 0.1
HEADING_KNOWN_VAR = 0.5**2  # rad^2: a heading this certain is a measured one, not a placeholder


class TruthUnits:
    """colloc units measuring the simulated vehicle: one pair per call, round-robin over
    anchor -> robot (position) and robot -> anchor (the robot's heading)."""

    def __init__(self, anchors=ANCHORS, robot_id: int = ROBOT, seed: int = 14):
        self.anchors, self.robot_id = dict(anchors), robot_id
        self.pairs = [(a, robot_id) for a in anchors] + [(robot_id, a) for a in anchors]
        self.rng = np.random.default_rng(seed)
        self._k = 0

    def measure(self, t_us: int, *, north_m: float, east_m: float, yaw_rad: float) -> Observation:
        robot = (east_m, north_m, wrap_angle(math.pi / 2 - yaw_rad))
        o, t = self.pairs[self._k % len(self.pairs)]
        self._k += 1
        op = robot if o == self.robot_id else self.anchors[o]
        tp = robot if t == self.robot_id else self.anchors[t]
        dx, dy = tp[0] - op[0], tp[1] - op[1]
        dist = math.hypot(dx, dy)
        sensor = 1 + (o % 2)  # both of the paper's sensors in the swarm
        sr = float(PAPER_RANGE[sensor].sigma_at(dist))
        sb = float(PAPER_BEARING[sensor].sigma_at(dist))
        brg = wrap_angle(math.atan2(dy, dx) - op[2] + sb * self.rng.standard_normal())
        return Observation(o, t, t_us, dist + sr * self.rng.standard_normal(), brg, sr**2, sb**2)


def demo_scenario(anchors=ANCHORS, robot_id: int = ROBOT, fps: float = UNIT_FPS):
    """The simulated world of the closed loop: the anchors static where the engine knows them,
    the robot an ``external`` trajectory (fed from SIMSTATE), walls 1 m beyond the anchors."""
    from colloc.sim.scenario import parse

    units = []
    for uid in sorted([*anchors, robot_id]):
        top, bottom, sensor = COLOURS[uid]
        traj = ({"kind": "external", "pose": [0.0, 0.0, math.pi / 2]} if uid == robot_id
                else {"kind": "static", "pose": list(anchors[uid])})
        units.append({"id": uid, "top": top, "bottom": bottom, "sensor": sensor,
                      "anchor": uid != robot_id, "trajectory": traj})
    xs = [p[0] for p in anchors.values()]
    ys = [p[1] for p in anchors.values()]
    data = {"name": "autopilot-closed-loop", "duration_s": 3600.0,
            "area": {"x_m": [min(xs) - 1.0, max(xs) + 1.0], "y_m": [min(ys) - 1.0, max(ys) + 1.0]},
            "camera": {"fps": float(fps)}, "unit": units, "evaluation": {"kind": "swarm"}}
    return parse(data, Path("<colloc demo --autopilot>"))


class PipelineUnits:
    """The real unit pipeline in real time: one UnitController per unit (the simulator's
    rendered camera, the C tracker, servo and lidar; colloc.experiments.loop.make_units, mode
    "unit") on a SimClock that runs on Unix time, each stepping in its own thread as a unit's own
    process would. ``feed`` puts SITL's truth into the World; ``drain`` hands over what the
    units measured since the last call, in capture order."""

    def __init__(self, anchors=ANCHORS, robot_id: int = ROBOT, seed: int = 14,
                 fps: float = UNIT_FPS, particles: int = UNIT_PARTICLES,
                 robot_targets=None):
        from colloc.experiments.loop import make_units
        from colloc.sim.sensors import SimClock
        from colloc.sim.world import World

        self.robot_id, self.fps_nominal, self.particles = robot_id, fps, particles
        self.scenario = demo_scenario(anchors, robot_id, fps)
        self.world = World(self.scenario, seed)
        # not stepped: real time, stamps in Unix microseconds like the hardware's
        self.clock = SimClock(stepped=False, epoch_us=time.time_ns() // 1000)
        targets = {a: [robot_id] for a in anchors}
        targets[robot_id] = sorted(anchors) if robot_targets is None else list(robot_targets)
        self.units, self.rigs = make_units(self.world, self.clock, seed, mode="unit",
                                           targets=targets, particles=particles)
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.errors: list[str] = []
        self._t0 = self._t1 = None

    def feed(self, north_m: float, east_m: float, yaw_rad: float) -> None:
        """The robot's true pose now (NED, yaw from north) into the World (x east, y north)."""
        self.world.set_pose(self.robot_id, self.clock.now_s(),
                            Pose2(east_m, north_m, wrap_angle(math.pi / 2 - yaw_rad)))

    def start(self) -> None:
        self._t0 = time.monotonic()
        for uid in sorted(self.units):
            th = threading.Thread(target=self._loop, args=(uid,), name=f"unit{uid}", daemon=True)
            th.start()
            self._threads.append(th)

    def _loop(self, uid: int) -> None:
        unit = self.units[uid]
        try:
            while not self._stop.is_set():
                for obs in unit.step():
                    self._out.put(obs)
        except Exception as exc:  # a dead unit is reported, the loop goes on without it
            self.errors.append(f"unit {uid}: {type(exc).__name__}: {exc}")

    def drain(self) -> list[Observation]:
        out = []
        while True:
            try:
                out.append(self._out.get_nowait())
            except queue.Empty:
                return sorted(out, key=lambda o: o.t_capture_us)

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
        if self._t1 is None and self._t0 is not None:
            self._t1 = time.monotonic()

    def report(self) -> dict:
        """Frames per second each unit kept and its observations per second, over the run."""
        span = max(1e-9, (self._t1 or time.monotonic()) - (self._t0 or time.monotonic()))
        per = {uid: {"fps": u.counters["frames"] / span,
                     "obs_per_s": u.counters["observations"] / span,
                     "visits_failed": u.counters["visits_failed"]}
               for uid, u in sorted(self.units.items())}
        return {"model": "unit", "fps_nominal": self.fps_nominal, "particles": self.particles,
                "span_s": span, "units": per, "errors": list(self.errors)}


def cross_track(p, a, b) -> float:
    """Distance of point p from the segment a-b (all (north, east))."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    L2 = dx * dx + dy * dy
    u = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - ax - u * dx, p[1] - ay - u * dy)


@dataclass(frozen=True)
class ClosedLoopOptions:
    """One closed loop's settings (``run``; ``colloc demo --autopilot`` builds them from its
    flags).

    side_m : side of the square the robot drives, m (from home, north then east)
    laps : times round the square
    timeout_s : one deadline for the whole drive (every corner of every lap), from arming
    reach_m : a corner counts as reached when the *autopilot's* estimate is this close to it
    seed : the measurements' (and the unit pipeline's World and trackers')
    model : SITL's vehicle model
    measure : "unit" (the real unit pipeline, PipelineUnits) or "fast" (TruthUnits, the
        measurement model)
    fps, particles : the unit pipeline's camera rate and tracker particles per target
    odometry : the robot's wheel odometry (the World's true twist with
        colloc.experiments.dynamic's error model) drives the engine's prediction (motion
        "odometry"), as in ``colloc sim swarm``; unit pipeline only
    """

    side_m: float = 5.0
    laps: int = 1
    timeout_s: float = 150.0
    reach_m: float = 0.4
    seed: int = 14
    model: str = "rover-skid"
    measure: str = "unit"
    fps: float = UNIT_FPS
    particles: int = UNIT_PARTICLES
    odometry: bool = False

    def __post_init__(self):
        if self.measure not in MODELS:
            raise ConfigError(f"measure must be one of {MODELS}, got {self.measure!r}")
        if self.odometry and self.measure == "fast":
            raise ConfigError("--odometry needs the unit pipeline's World (not --fast-model)")

    @property
    def corners(self) -> list[tuple[float, float]]:
        """The square's corners (north, east), in driving order from home."""
        side = self.side_m
        return [(0.0, 0.0), (side, 0.0), (side, side), (0.0, side)]


def _engine(opts: ClosedLoopOptions) -> FusionEngine:
    """The engine that estimates the robot: the anchors known (1 cm, 5 mrad); the fast model's
    observations come in capture order, the unit threads' need the reorder buffer."""
    from colloc.hub.swarm import anchor_estimate

    return FusionEngine([ROBOT, *ANCHORS],
                        {uid: anchor_estimate(uid, x, y, phi_rad=phi, sigma_xy_m=0.01,
                                              sigma_phi_rad=0.005)
                                            for uid, (x, y, phi) in ANCHORS.items()},
                        reorder_lag_s=0.0 if opts.measure == "fast" else REORDER_LAG_S,
                        motion="odometry" if opts.odometry else "cv")


class _ClosedLoop:
    """The loop while it runs on a started SITL: its messages in (truth, the autopilot's
    estimate), colloc's measurements into the engine, the engine's pose out to the autopilot,
    and the record the table is scored from."""

    def __init__(self, sitl, engine: FusionEngine, opts: ClosedLoopOptions):
        from colloc.apps.sitl import HOME_LLA
        from colloc.transport.pose_out import PoseOutConfig, PoseStreamer

        self.s, self.engine = sitl, engine
        self.fast = TruthUnits(seed=opts.seed) if opts.measure == "fast" else None
        self.units = (PipelineUnits(seed=opts.seed, fps=opts.fps, particles=opts.particles)
                      if self.fast is None else None)
        self.odo = None
        if opts.odometry:
            from colloc.experiments.dynamic import Odometry

            self.odo = Odometry(self.units.world, opts.seed)
        self.streamer = PoseStreamer(
            f"tcp:127.0.0.1:{sitl.companion_port}", ROBOT,
            PoseOutConfig(autopilot_type="ardupilot", origin_lla=HOME_LLA),
            source=lambda t_us: engine.estimate(ROBOT, t_us))
        self.rec = {"truth": [], "ekf": [], "colloc": [], "leg": []}
        self.events: dict[str, float] = {}  # monotonic time of the run's milestones
        self.leg: int | None = None  # the leg being driven, recorded with the truth

    def pump(self, seconds: float, until=None) -> bool:
        """SITL's messages, the units' observations and the pose stream for ``seconds``;
        True as soon as ``until()`` is."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.s.pump(0.005)
            now = time.monotonic()
            if m is not None:
                kind = m.get_type()
                if kind == "SIMSTATE":
                    self._on_truth(now)
                elif kind == "LOCAL_POSITION_NED" and (tr := self.s.truth_ned()) is not None:
                    self.rec["ekf"].append((now, m.x, m.y, tr[0], tr[1]))
            if self.units is not None:
                for obs in self.units.drain():
                    self.engine.add_observation(obs)
                if self.units.errors:
                    raise CollocError(f"the unit pipeline failed: {self.units.errors}")
            self.streamer.run_pending()
            if until is not None and until():
                return True
        return False

    def _on_truth(self, now: float) -> None:
        """SITL's truth (SIMSTATE): measured by the fast model or fed to the units' World (with
        the wheel odometry), recorded, and colloc's estimate scored against it."""
        n, e, yaw = self.s.truth_ned()
        t_us = time.time_ns() // 1000
        if self.fast is not None:
            self.engine.add_observation(self.fast.measure(t_us, north_m=n, east_m=e, yaw_rad=yaw))
        else:
            self.units.feed(n, e, yaw)
            if self.odo is not None:
                t_s = self.units.clock.now_s()
                self.engine.add_odometry(ROBOT, self.units.clock.now_us(),
                                         *self.odo.read(ROBOT, t_s))
        self.rec["truth"].append((now, n, e))
        est = self.engine.estimate(ROBOT, t_us)
        if est is not None and est.valid:
            self._record_estimate(now, est, n=n, e=e, yaw=yaw)
        if self.leg is not None:
            self.rec["leg"].append((self.leg, n, e))

    def _record_estimate(self, now: float, est, *, n: float, e: float, yaw: float) -> None:
        self.rec["colloc"].append((now, est.pose.y_m, est.pose.x_m, n, e))
        self.events.setdefault("first_valid_pose", now)
        if est.cov[2, 2] < HEADING_KNOWN_VAR:
            self.events.setdefault("heading_known", now)
        # until the robot's unit has measured an anchor the heading is a placeholder
        # (sigma ~ pi): scored from then on, with its sigma
        if "heading_known" in self.events:
            self.rec.setdefault("colloc_yaw", []).append((abs(wrap_angle(
                est.pose.phi_rad - (math.pi / 2 - yaw))), math.sqrt(est.cov[2, 2])))

    def start(self, workdir: Path, log) -> None:
        """The units started; returns once EKF3 uses colloc's pose and the rover is in
        GUIDED."""
        s = self.s
        self.events["start"] = time.monotonic()
        if self.units is not None:
            self.units.start()
        if not self.pump(60.0, lambda: any("using external nav" in t for _, t in s.statustext)):
            raise ConfigError("EKF3 never used colloc's pose (see sitl.log in "
                              f"{workdir})")
        self.events["external_nav"] = time.monotonic()
        log("EKF3 is using colloc's pose (external nav); GUIDED, arming")
        self.pump(2.0)
        # one run in ~10 stayed put after arming: make sure GUIDED took before driving
        for _ in range(10):
            s.gcs.mav.set_mode_send(1, 1, GUIDED)
            if self.pump(1.0, lambda: (hb := s.last.get("HEARTBEAT")) is not None
                         and hb.get_srcComponent() == 1 and hb.custom_mode == GUIDED):
                return
        raise ConfigError(f"Rover never entered GUIDED; statustext: "
                          f"{[t for _, t in s.statustext][-10:]}")

    def drive(self, opts: ClosedLoopOptions, log) -> list[float]:
        """Arm and drive the square: seconds from arming at each corner reached (a lap stops
        at its first corner missed by the deadline)."""
        self.s.arm()
        t_start = self.events["armed"] = time.monotonic()
        deadline = t_start + opts.timeout_s
        corners = opts.corners
        reached = []
        for lap in range(opts.laps):
            for k in range(1, len(corners) + 1):
                target = corners[k % len(corners)]
                self.leg = (lap * len(corners)) + k - 1
                if not self._reach(target, deadline, opts.reach_m):
                    break
                reached.append(time.monotonic() - t_start)
                log(f"corner {target} reached at {reached[-1]:.1f} s (autopilot's estimate)")
        self.leg = None
        self.pump(2.0)
        return reached

    def _reach(self, target, deadline: float, reach_m: float) -> bool:
        """Send ``target`` (north, east) once a second until the autopilot's estimate is
        within ``reach_m`` of it (True) or the deadline passes (False)."""
        s = self.s
        ok = False
        while time.monotonic() < deadline and not ok:
            s.gcs.mav.set_position_target_local_ned_send(
                0, 1, 1, 1, POSITION_ONLY, target[0], target[1], 0.0, 0, 0, 0, 0, 0, 0, 0, 0)
            ok = self.pump(1.0, lambda: (p := s.ekf_ned()) is not None and
                           math.hypot(p[0] - target[0], p[1] - target[1]) < reach_m)
        return ok

    def close(self) -> None:
        if self.units is not None:
            self.units.stop()
        self.streamer.close()

    def report(self, opts: ClosedLoopOptions, reached: list[float], log_tail: str) -> dict:
        """``summarise``'s table plus the measurement model, the engine's counters and the
        timeline."""
        corners = opts.corners
        r = summarise(self.rec, corners, reached, n_legs=opts.laps * len(corners),
                      log_tail=log_tail)
        r["measurement"] = (self.units.report() if self.units is not None else
                            {"model": "fast", "obs_per_s": "one per SIMSTATE (20 Hz)"})
        r["measurement"]["odometry"] = bool(opts.odometry)
        r["engine_counters"] = {k: v for k, v in self.engine.counters.items() if v}
        # seconds from the units' start: when the pose, its heading, EKF3's use of it, arming
        # came
        r["timeline_s"] = {k: round(v - self.events["start"], 2)
                           for k, v in self.events.items()
                           if k != "start" and "start" in self.events}
        return r


def run(workdir: Path, options: ClosedLoopOptions | None = None, *, log=print) -> dict:
    """One closed loop on ArduPilot Rover SITL (files in ``workdir``), with ``options`` (the
    defaults when None); ``log`` gets the progress lines. Returns the report ``table`` prints.
    """
    from colloc.apps.sitl import Sitl

    opts = ClosedLoopOptions() if options is None else options
    engine = _engine(opts)
    with Sitl(workdir, params=SITL_PARAMS, model=opts.model) as s:
        loop = _ClosedLoop(s, engine, opts)
        try:
            loop.start(workdir, log)
            reached = loop.drive(opts, log)
        finally:
            loop.close()
        log_tail = s.log_tail(400) + "\nstatustext: " + repr(
            [t for _, t in s.statustext][-15:])
    return loop.report(opts, reached, log_tail)


def summarise(rec, corners, reached, *, n_legs, log_tail="") -> dict:
    def stats(v):
        v = np.asarray(v, float)
        return ({"median_m": float(np.median(v)), "p95_m": float(np.percentile(v, 95)),
                 "max_m": float(np.max(v)), "n": int(v.size)} if v.size else {"n": 0})

    ekf = [math.hypot(a - c, b - d) for _, a, b, c, d in rec["ekf"]]
    col = [math.hypot(a - c, b - d) for _, a, b, c, d in rec["colloc"]]
    xt_all, xt_mid = [], []
    for k, n, e in rec["leg"]:
        a, b = corners[k % len(corners)], corners[(k + 1) % len(corners)]
        d = cross_track((n, e), a, b)
        xt_all.append(d)
        # a turn at a corner leaves the line by construction: "away" = 1 m from both ends
        if min(math.hypot(n - a[0], e - a[1]), math.hypot(n - b[0], e - b[1])) > 1.0:
            xt_mid.append(d)
    yaw = np.degrees(np.asarray(rec.get("colloc_yaw", []), float).reshape(-1, 2))
    heading = {"n": int(len(yaw))}
    if len(yaw):
        err, sig = yaw[:, 0], yaw[:, 1]
        heading.update(median_deg=float(np.median(err)), p95_deg=float(np.percentile(err, 95)),
                       max_deg=float(np.max(err)), sigma_median_deg=float(np.median(sig)),
                       sigma_p95_deg=float(np.percentile(sig, 95)),
                       # the share sent with a sigma above 0.5 rad: EKF3 leans on its gyro then
                       uncertain_fraction=float(np.mean(sig > math.degrees(
                           math.sqrt(HEADING_KNOWN_VAR)))))
    return {"corners_reached": len(reached), "corners": n_legs,
            "colloc_heading_vs_truth": heading,
            "lap_s": reached[-1] if len(reached) == n_legs else None,
            "colloc_vs_truth": stats(col), "autopilot_vs_truth": stats(ekf),
            "cross_track_all": stats(xt_all), "cross_track_away_from_corners": stats(xt_mid),
            "sitl_log_tail": log_tail if len(reached) < n_legs else ""}


def describe_measurement(m: dict | None) -> str:
    """One line: which measurement model the figures come from."""
    if not m or m.get("model") == "fast":
        return ("measurement: FAST MODEL (--fast-model): range/bearing from SITL truth + the "
                "paper's noise tables, not the unit pipeline")
    fps = ", ".join(f"{uid}: {u['fps']:.1f}" for uid, u in m["units"].items())
    obs = sum(u["obs_per_s"] for u in m["units"].values())
    return (f"measurement: unit pipeline (rendered camera -> C tracker, {m['particles']} "
            f"particles -> servo -> lidar), {m['fps_nominal']:.0f} fps nominal; fps kept "
            f"per unit {fps}; {obs:.1f} observations/s"
            + ("; + wheel odometry (20 Hz)" if m.get("odometry") else ""))


def table(r: dict) -> str:
    lines = [describe_measurement(r.get("measurement")),
             f"{'':32s} {'median':>8s} {'p95':>8s} {'max':>8s}"]
    for key, name in (("colloc_vs_truth", "colloc estimate vs truth"),
                      ("autopilot_vs_truth", "autopilot (EKF3) vs truth"),
                      ("cross_track_all", "cross-track, whole square"),
                      ("cross_track_away_from_corners", "cross-track, >1 m from corners")):
        v = r[key]
        if v.get("n"):
            lines.append(f"{name:32s} {v['median_m']:8.3f} {v['p95_m']:8.3f} {v['max_m']:8.3f}")
    h = r.get("colloc_heading_vs_truth", {})
    if h.get("n"):
        lines.append(f"{'colloc heading vs truth, deg':32s} {h['median_deg']:8.2f} "
                     f"{h['p95_deg']:8.2f} {h['max_deg']:8.2f}")
        lines.append(f"{'colloc heading sigma, deg':32s} {h['sigma_median_deg']:8.2f} "
                     f"{h['sigma_p95_deg']:8.2f}  ({100 * h['uncertain_fraction']:.0f} % of "
                     "the time above 0.5 rad)")
    lap = "not closed" if r["lap_s"] is None else f"closed in {r['lap_s']:.1f} s"
    lines.append(f"corners reached {r['corners_reached']}/{r['corners']}: square {lap}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="colloc demo --autopilot ardupilot", description=__doc__
                                .splitlines()[0])
    p.add_argument("--autopilot", choices=["ardupilot"], required=True)
    p.add_argument("--out", default="colloc-demo-autopilot", help="folder for SITL's files")
    p.add_argument("--side", type=float, default=5.0, help="side of the square, m")
    p.add_argument("--laps", type=int, default=1)
    p.add_argument("--seed", type=int, default=14)
    p.add_argument("--fast-model", action="store_true",
                   help="measure with TruthUnits (SITL truth + the paper's noise tables) instead "
                   "of the real unit pipeline: fast, not a headline figure")
    p.add_argument("--odometry", action="store_true",
                   help="the robot's simulated wheel odometry drives the engine's prediction")
    p.add_argument("--fps", type=float, default=UNIT_FPS, help="the units' camera rate")
    p.add_argument("--particles", type=int, default=UNIT_PARTICLES,
                   help="tracker particles per target, per unit")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if not 1.0 <= args.side <= 20.0 or args.laps < 1:
        raise ConfigError("--side must be 1..20 m and --laps >= 1")
    if not 1.0 <= args.fps <= 60.0 or args.particles < 16:
        raise ConfigError("--fps must be 1..60 and --particles >= 16")
    from colloc.apps.sitl import binary

    if binary() is None:
        print("colloc demo --autopilot: no ArduPilot SITL binary (set COLLOC_ARDUPILOT_SITL)",
              file=sys.stderr)
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        options = ClosedLoopOptions(side_m=args.side, laps=args.laps, seed=args.seed,
                                    measure="fast" if args.fast_model else "unit",
                                    fps=args.fps, particles=args.particles,
                                    odometry=args.odometry)
        r = run(out, options, log=(lambda *_: None) if args.json else print)
    except CollocError as exc:
        print(f"colloc demo: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    (out / "report.json").write_text(json.dumps(r, indent=1))
    if args.json:
        json.dump(r, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(table(r))
    return 0 if r["lap_s"] is not None else 2
