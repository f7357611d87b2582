"""Runners in stepped sim time with the FusionEngine: paper-zigzag (Fig. 10) and the swarm.

Every tick (one camera frame period) each unit steps once; its observations go to one
FusionEngine (the decentralised units would each run one fed by the same stream). At
``eval_hz`` the engine's estimates are compared with the world's truth.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from colloc.base.errors import ConfigError
from colloc.base.types import Pose2, PoseEstimate, wrap_angle
from colloc.experiments.loop import make_units, run_ticks
from colloc.experiments.survey import survey_observers
from colloc.fusion.combine import information_fusion
from colloc.fusion.engine import FusionEngine
from colloc.sim.scenario import Scenario
from colloc.sim.sensors import SimClock
from colloc.sim.world import World

ANCHOR_COV = np.diag([1e-6, 1e-6, 1e-6])  # surveyed anchors: 1 mm, 1 mrad


def select_units(sc: Scenario, n: int | None) -> Scenario:
    """The scenario with its first ``n`` units (file order) and their faults only."""
    if n is None:
        return sc
    if not 2 <= n <= len(sc.units):
        raise ConfigError(f"{sc.path}: --units must be in 2..{len(sc.units)}, got {n}")
    units = sc.units[:n]
    ids = {u.id for u in units}
    return dataclasses.replace(sc, units=units,
                               faults=tuple(f for f in sc.faults if f.unit in ids))


def _rmse(values):
    return float(math.sqrt(np.mean(np.square(values)))) if len(values) else None


def _static(u) -> bool:
    return u.trajectory["kind"] == "static"


def _engine(world: World, sc: Scenario, motion: str = "cv", surveyed=None) -> FusionEngine:
    """The engine with the static anchors: from the survey where given, else from truth."""
    anchors = {}
    for u in sc.units:
        if u.anchor and _static(u):
            if surveyed is not None and u.id in surveyed:
                s = surveyed[u.id]
                anchors[u.id] = PoseEstimate(u.id, 0, Pose2(*(float(v) for v in s.pose)), s.cov)
            else:
                anchors[u.id] = PoseEstimate(u.id, 0, world.pose(u.id, 0.0), ANCHOR_COV)
    return FusionEngine(world.unit_ids, anchors, motion=motion)


class Odometry:
    """Wheel odometry of the world's robots: true (v, omega) with a scale error per robot and
    white noise (``k`` of the value plus a floor), seeded."""

    def __init__(self, world: World, seed: int, k: float = 0.03, v0_mps: float = 0.005,
                 w0_radps: float = 0.005):
        self.world, self.k, self.v0, self.w0 = world, k, v0_mps, w0_radps
        self.rng = np.random.default_rng([seed, 0x0D0])
        self.scale = {u: 1.0 + k * self.rng.standard_normal() for u in world.unit_ids}

    def read(self, unit_id: int, t_s: float) -> tuple[float, float]:
        v, w = self.world.twist(unit_id, t_s)
        s = self.scale[unit_id]
        return (s * v + (self.k * abs(v) + self.v0) * self.rng.standard_normal(),
                s * w + (self.k * abs(w) + self.w0) * self.rng.standard_normal())


@dataclass(frozen=True)
class SwarmOptions:
    """How ``run_swarm`` runs a swarm scenario.

    seed : the world's, the units' and the wheel odometry's
    units_n : only the scenario's first ``units_n`` units (``select_units``); None: all
    duration_s : simulated seconds; None: the scenario's ``duration_s``
    mode : "oracle" or "unit" (colloc.experiments.loop.make_units)
    eval_hz : how often the estimates are scored against truth
    particles : tracker particles per target (mode "unit")
    odometry : the robots' wheel odometry drives the engine's prediction (motion "odometry");
        off: constant velocity ("cv")
    """

    seed: int = 0
    units_n: int | None = None
    duration_s: float | None = None
    mode: str = "oracle"
    eval_hz: float = 1.0
    particles: int = 1024
    odometry: bool = True

    def __post_init__(self):
        if not self.eval_hz > 0:
            raise ConfigError(f"eval_hz must be > 0, got {self.eval_hz}")


# the counters of a unit and its rig that are faults (the summary's "faults")
_FAULT_KEYS = ("lidar_errors", "servo_timeouts", "unmeasured", "lidar_bus_errors",
               "camera_frozen", "absent", "camera_errors", "measure_failures", "frozen_frames")


class _SwarmScore:
    """What the swarm run counts: observations made, accepted and received per unit, and the
    estimated units' position and heading errors against truth at each evaluation."""

    def __init__(self, world: World, engine: FusionEngine, *, estimated: list[int],
                 eval_hz: float):
        self.world, self.engine, self.estimated = world, engine, estimated
        self.period_s = 1.0 / eval_hz
        self.next_eval_s = self.period_s
        self.made = dict.fromkeys(world.unit_ids, 0)
        self.of = dict.fromkeys(world.unit_ids, 0)
        self.accepted = dict.fromkeys(world.unit_ids, 0)
        self.pos_err: dict[int, list] = {u: [] for u in estimated}
        self.head_err: dict[int, list] = {u: [] for u in estimated}
        self.evaluations = 0

    def observation(self, obs) -> None:
        """Count ``obs`` and give it to the engine."""
        self.made[obs.observer_id] += 1
        self.of[obs.target_id] += 1
        if self.engine.add_observation(obs):
            self.accepted[obs.observer_id] += 1

    def evaluate_if_due(self, t_s: float, t_us: int) -> None:
        """At every ``1 / eval_hz``: each valid estimate's error against the world's truth
        (the heading only once the engine knows it)."""
        if t_s + 1e-9 < self.next_eval_s:
            return
        self.next_eval_s += self.period_s
        self.evaluations += 1
        ests = self.engine.estimates(t_us)
        for uid in self.estimated:
            est = ests.get(uid)
            if est is None or not est.valid:
                continue
            truth = self.world.pose(uid, t_s)
            self.pos_err[uid].append(math.hypot(est.pose.x_m - truth.x_m,
                                                est.pose.y_m - truth.y_m))
            if self.engine.heading_known(uid):
                self.head_err[uid].append(wrap_angle(est.pose.phi_rad - truth.phi_rad))

    def per_unit(self, units, rigs) -> dict[str, dict]:
        """One row per unit: its counts, its errors (estimated units) and its fault counters
        (units that measure)."""
        out = {}
        for uid in self.world.unit_ids:
            row = {"anchor": self.world.units[uid].anchor,
                   "observations_made": self.made[uid],
                   "observations_accepted": self.accepted[uid],
                   "observed_by_others": self.of[uid]}
            if uid in self.pos_err:
                row.update(position_rmse_m=_rmse(self.pos_err[uid]),
                           heading_rmse_rad=_rmse(self.head_err[uid]),
                           valid_share=len(self.pos_err[uid]) / max(1, self.evaluations))
            if uid in units:
                faults = dict(units[uid].counters)
                faults.update(rigs[uid].counters)
                row["counters"] = faults
            out[str(uid)] = row
        return out

    def summary(self, per_unit: dict[str, dict], units) -> dict:
        """The swarm's figures: RMSE over every estimated unit, counts and faults."""
        all_pos = [e for u in self.estimated for e in self.pos_err[u]]
        all_head = [e for u in self.estimated for e in self.head_err[u]]
        faults = sum(v for uid in units for k, v in per_unit[str(uid)]["counters"].items()
                     if k in _FAULT_KEYS)
        return {"position_rmse_m": _rmse(all_pos), "heading_rmse_rad": _rmse(all_head),
                "observations": sum(self.made.values()),
                "observations_accepted": sum(self.accepted.values()),
                "faults": faults, "evaluations": self.evaluations}


def run_swarm(sc: Scenario, options: SwarmOptions | None = None, pose_out=None) -> dict:
    """The swarm: every unit measures every other; the FusionEngine (with the robots' wheel
    odometry when ``options.odometry``) estimates the non-anchors; RMSE against truth at
    ``options.eval_hz``. ``pose_out`` (``step(t_us, estimates)``), when given, gets the
    estimated units' poses every tick."""
    opts = SwarmOptions() if options is None else options
    sc = select_units(sc, opts.units_n)
    duration_s = sc.duration_s if opts.duration_s is None else opts.duration_s
    world, clock = World(sc, opts.seed), SimClock(stepped=True)
    units, rigs = make_units(world, clock, opts.seed, mode=opts.mode, particles=opts.particles)
    engine = _engine(world, sc, "odometry" if opts.odometry else "cv")
    odo = Odometry(world, opts.seed) if opts.odometry else None
    moving_anchors = [u.id for u in sc.units if u.anchor and not _static(u)]
    estimated = [u.id for u in sc.units if not u.anchor]
    score = _SwarmScore(world, engine, estimated=estimated, eval_hz=opts.eval_hz)

    def on_tick(t_s):
        t_us = clock.now_us()
        for uid in moving_anchors:
            engine.set_anchor(PoseEstimate(uid, t_us, world.pose(uid, t_s), ANCHOR_COV))
        if odo is not None:
            for uid in estimated:
                engine.add_odometry(uid, t_us, *odo.read(uid, t_s))
        if pose_out is not None:  # every tick: the streams are paced on sim time
            ests = engine.estimates(t_us)
            pose_out.step(t_us, {u: e for u, e in ests.items() if u in estimated})
        score.evaluate_if_due(t_s, t_us)
        return False

    wall0 = time.perf_counter()
    ticks = run_ticks(units, clock, dt_s=1.0 / sc.camera.fps, until_s=duration_s,
                      on_obs=score.observation, on_tick=on_tick)
    wall = time.perf_counter() - wall0
    per_unit = score.per_unit(units, rigs)
    return {
        "scenario": sc.name, "seed": opts.seed, "mode": opts.mode, "units": len(sc.units),
        "duration_s": duration_s, "ticks": ticks, "wall_s": round(wall, 3),
        "per_unit": per_unit, "summary": score.summary(per_unit, units),
        "engine_counters": dict(engine.counters),
    }


def run_track(sc: Scenario, *, seed: int = 0, duration_s: float | None = None,
              mode: str = "oracle", window_s: float | None = None, particles: int = 1024,
              pose_out=None) -> dict:
    """paper-zigzag: fixed units track a moving landmark; individual (eq. 3-7), collaborative
    (eq. 8-9 on each unit's latest observation within ``window_s``, default half a frame: the
    same frame's; at 0.1 m/s the target moves 3 mm a frame, as much as the errors) and
    FusionEngine tracks.
    The units' poses come from a survey first (colloc.experiments.survey), as in the paper."""
    target = sc.evaluation.target
    duration_s = sc.duration_s if duration_s is None else duration_s
    window_s = 0.5 / sc.camera.fps if window_s is None else window_s
    surveyed = survey_observers(sc, seed, target=target, mode=mode, particles=particles)
    world, clock = World(sc, seed), SimClock(stepped=True)
    units, _ = make_units(world, clock, seed, mode=mode,
                          targets={u: [target] for u in world.unit_ids}, particles=particles)
    engine = _engine(world, sc, surveyed=surveyed)
    observers = sorted(units)
    latest: dict[int, tuple] = {}
    points = {"truth": [], "individual": {u: [] for u in observers}, "collaborative": [],
              "engine": []}
    errs = {"individual": {u: [] for u in observers}, "collaborative": [], "engine": []}

    def on_obs(obs):
        t_s = obs.t_capture_us / 1e6
        engine.add_observation(obs)
        truth = world.pose(target, t_s)
        txy = np.array([truth.x_m, truth.y_m])
        xy, cov = surveyed[obs.observer_id].estimate(obs)
        latest[obs.observer_id] = (t_s, xy, cov)
        points["individual"][obs.observer_id].append([t_s, *xy.tolist()])
        errs["individual"][obs.observer_id].append(float(np.linalg.norm(xy - txy)))
        fresh = [v for v in latest.values() if t_s - v[0] <= window_s]
        if len(fresh) == len(observers):
            x, _ = information_fusion(np.array([v[1] for v in fresh]),
                                      np.array([v[2] for v in fresh]))
            points["collaborative"].append([t_s, *x.tolist()])
            errs["collaborative"].append(float(np.linalg.norm(x - txy)))
        est = engine.estimate(target, obs.t_capture_us)
        if est is not None and est.valid:
            points["engine"].append([t_s, est.pose.x_m, est.pose.y_m])
            errs["engine"].append(math.hypot(est.pose.x_m - truth.x_m, est.pose.y_m - truth.y_m))

    def on_tick(t_s):
        if pose_out is not None:
            est = engine.estimate(target, clock.now_us())
            pose_out.step(clock.now_us(), {} if est is None else {target: est})
        if not points["truth"] or t_s - points["truth"][-1][0] >= 1.0:
            p = world.pose(target, t_s)
            points["truth"].append([t_s, p.x_m, p.y_m])

    run_ticks(units, clock, dt_s=1.0 / sc.camera.fps, until_s=duration_s, on_obs=on_obs,
              on_tick=on_tick)
    return {
        "scenario": sc.name, "seed": seed, "mode": mode, "observers": observers,
        "summary": {
            "individual_rmse_m": [_rmse(errs["individual"][u]) for u in observers],
            "individual_median_m": [float(np.median(errs["individual"][u]))
                                    if errs["individual"][u] else None for u in observers],
            "collaborative_rmse_m": _rmse(errs["collaborative"]),
            "engine_rmse_m": _rmse(errs["engine"]),
            "observations": [len(errs["individual"][u]) for u in observers],
        },
        "track": points,
        "survey": {str(u): {"pose": v.pose.tolist(), "cov": v.cov.tolist(), "marks": v.marks}
                   for u, v in surveyed.items()},
        "counters": {str(u): dict(units[u].counters) for u in observers},
        "engine_counters": dict(engine.counters),
    }
