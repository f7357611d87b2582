"""The observers' poses as the paper's experiments got them: from sightings of surveyed marks.

"Before each experiment, distance and angular measurements are collected against a landmark
manually placed at several known positions to estimate the respective pose of each sensor unit,
and the measurements used for the process are not reused" (paper VI). Here the target landmark
first visits the survey marks (each placement a few mm off its mark, like every placement), each
unit measures it through its own pipeline, and ``calibrate_pose`` (the Gauss-Newton fit behind
``colloc calibrate-pose``) gives each unit's pose and its 3x3 covariance. Fusion then uses that
pose, never the simulator's truth.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from colloc.base import progress
from colloc.base.errors import EstimationError
from colloc.experiments.loop import make_units, run_ticks
from colloc.fusion.calibrate import calibrate_pose
from colloc.fusion.gaussian import ObserverPose, polar_to_position
from colloc.sim.scenario import Scenario
from colloc.sim.sensors import SimClock

SIGHTINGS_PER_MARK = 3
# the operator waits at each mark until every unit has measured it
SURVEY_DWELL_S = 8.0


@dataclass(frozen=True)
class SurveyedPose:
    """A unit's pose (u_m, v_m, phi_rad) and its covariance (3, 3) from the survey."""

    unit_id: int
    pose: np.ndarray
    cov: np.ndarray
    marks: int

    def estimate(self, obs):
        """Eq. 3-7 for one observation by this unit, with the full pose covariance."""
        return polar_to_position(obs.range_m, obs.bearing_rad, var_range_m2=obs.var_range_m2,
                                 var_bearing_rad2=obs.var_bearing_rad2,
                                 observer=ObserverPose(self.pose[:2], self.pose[2],
                                                       cov_pose=self.cov))


def marks_of(sc: Scenario) -> list[tuple[float, float]]:
    """The survey marks of ``sc``'s [evaluation] (checked when the file was read)."""
    return [(float(m[0]), float(m[1])) for m in sc.evaluation.survey_marks_m]


def with_survey_first(sc: Scenario, target: int, marks,
                      survey_dwell_s: float = SURVEY_DWELL_S) -> Scenario:
    """The scenario with the target's stations preceded by the survey marks."""
    units = []
    for u in sc.units:
        if u.id == target:
            traj = dict(u.trajectory)
            grid = list(traj["positions"])
            dwells = traj.get("dwells_s") or [float(traj["dwell_s"])] * len(grid)
            traj["positions"] = [list(m) for m in marks] + grid
            traj["dwells_s"] = [survey_dwell_s] * len(marks) + list(dwells)
            u = replace(u, trajectory=traj)
        units.append(u)
    return replace(sc, units=tuple(units))


def survey(units: dict, clock, world, *, target: int, marks, fps: float,
           sightings: int = SIGHTINGS_PER_MARK) -> dict[int, SurveyedPose]:
    """Run the survey stations (the target's first ``len(marks)``) and fit every unit's pose."""
    rows = {uid: [] for uid in units}
    for k, mark in enumerate(marks):
        t0, t1 = world.station_window(target, k)
        clock.advance(max(0.0, t0 + 1e-3 - clock.now_s()))
        count = dict.fromkeys(units, 0)

        def on_obs(obs, mark=mark, count=count):
            if obs.target_id == target and count[obs.observer_id] < sightings:
                count[obs.observer_id] += 1
                rows[obs.observer_id].append((mark, obs))
            return all(c >= sightings for c in count.values())

        with progress.part(k, len(marks)):
            run_ticks(units, clock, dt_s=1.0 / fps, until_s=t1, on_obs=on_obs)
    # The marks' placement error is noise the fit must know about. The n sightings of one
    # placement share it: n rows of variance (v + n p) weigh as their mean, v / n + p.
    place_var = world.scenario.landmark.placement_sigma_m ** 2
    out = {}
    for uid, got in rows.items():
        seen = {m for m, _ in got}
        if len(seen) < 3:
            raise EstimationError(f"unit {uid} saw only {len(seen)} of {len(marks)} survey marks")
        n = np.array([sum(1 for m2, _ in got if m2 == m) for m, _ in got], dtype=float)
        xy = np.array([m for m, _ in got])
        r = np.array([o.range_m for _, o in got])
        b = np.array([o.bearing_rad for _, o in got])
        vr = np.array([o.var_range_m2 for _, o in got]) + n * place_var
        vb = np.array([o.var_bearing_rad2 for _, o in got]) + n * place_var / r**2
        pose, cov = calibrate_pose(xy, r, b, var_range_m2=vr, var_bearing_rad2=vb)
        out[uid] = SurveyedPose(uid, pose, cov, len({m for m, _ in got}))
    return out


def survey_observers(sc: Scenario, seed: int, *, target: int, mode: str = "oracle",
                     particles: int = 4096, samples: int | None = None,
                     survey_dwell_s: float = SURVEY_DWELL_S) -> dict[int, SurveyedPose]:
    """The survey on its own, before an experiment whose target moves: the same units (the
    same hardware draws: they are keyed on seed and unit id) watch the target landmark stand
    at the survey marks, then their poses are fitted."""
    from colloc.sim.world import World

    marks = marks_of(sc)
    units = []
    for u in sc.units:
        if u.id == target:
            u = replace(u, trajectory={"kind": "stations", "dwell_s": survey_dwell_s,
                                       "positions": [list(m) for m in marks]})
        units.append(u)
    survey_sc = replace(sc, units=tuple(units), faults=())
    world, clock = World(survey_sc, seed), SimClock(stepped=True)
    measurers, _ = make_units(world, clock, seed, mode=mode,
                              targets={u: [target] for u in world.unit_ids}, samples=samples,
                              particles=particles)
    return survey(measurers, clock, world, target=target, marks=marks,
                  fps=survey_sc.camera.fps)
