"""paper-stationary (Figs. 7-9): two fixed units estimate a landmark at known positions,
individually (eq. 3-7) and collaboratively (eq. 8-9), scored the paper's way.

First the units' poses come from a survey (colloc.experiments.survey: sightings of marks,
Gauss-Newton), as in the paper; then the landmark is placed by hand at each of the 90 marks (a few
mm off each), and every unit measures it ``trials`` times. The paper's figure is one estimate per
unit and position: the **single-placement** error (the first observation of each unit there) is
what ``*_single_*`` and the plots report, against the mark. Repeated observations of one placement
give the RMS over trials alongside (the expected error there: with independent errors the fused
estimate beats *both* units in about half of the single draws, although it is better in
expectation). Consistency: each estimate's NEES against the mark, with the placement error's
covariance added to the estimate's; and each observation's range/bearing NEES per degree of freedom
(bearing in the world frame, through the surveyed heading)."""

from __future__ import annotations

import math

import numpy as np

from colloc.base import progress
from colloc.base.errors import ConfigError
from colloc.base.types import wrap_angle
from colloc.experiments.loop import make_units, run_ticks
from colloc.experiments.survey import marks_of, survey, with_survey_first
from colloc.fusion.combine import information_fusion
from colloc.fusion.gaussian import ObserverPose, polar_to_position
from colloc.sim.scenario import Scenario
from colloc.sim.sensors import SimClock
from colloc.sim.world import World


def individual_estimate(world: World, obs, t_s: float):
    """Eq. 3-7 from an observer whose pose is taken from the world's truth: (xy (2,), cov)."""
    me = world.pose(obs.observer_id, t_s)
    return polar_to_position(obs.range_m, obs.bearing_rad, var_range_m2=obs.var_range_m2,
                             var_bearing_rad2=obs.var_bearing_rad2,
                             observer=ObserverPose((me.x_m, me.y_m), me.phi_rad))


def _rms(e):
    return float(np.sqrt(np.mean(np.square(e)))) if len(e) else None


def _nees(xy, cov, mark, *, place_var):
    e = np.asarray(xy) - mark
    return float(e @ np.linalg.solve(np.asarray(cov) + place_var * np.eye(2), e))


def _collect(units, clock, *, target, need, fps, deadline_s):
    got = {uid: [] for uid in units}

    def on_obs(obs):
        if obs.target_id == target and len(got[obs.observer_id]) < need:
            got[obs.observer_id].append((clock.now_s(), obs))
        return all(len(v) >= need for v in got.values())

    run_ticks(units, clock, dt_s=1.0 / fps, until_s=deadline_s, on_obs=on_obs)
    return got


def _observation_residual(world, obs, *, t_s, surveyed):
    """(range error m, world bearing error rad, unit-frame bearing error rad, variances) of one
    observation: range centre to centre; world bearing through the surveyed heading (what
    fusion uses); unit-frame bearing against the true bearing from the unit's heading (it holds
    the unit's constant offset, which the survey absorbs into the heading)."""
    rng_m, brg_unit = world.truth(obs.observer_id, obs.target_id, t_s)
    me, tg = world.pose(obs.observer_id, t_s), world.pose(obs.target_id, t_s)
    true_world = math.atan2(tg.y_m - me.y_m, tg.x_m - me.x_m)
    sp = surveyed[obs.observer_id]
    return (obs.range_m - rng_m, wrap_angle(sp.pose[2] + obs.bearing_rad - true_world),
            wrap_angle(obs.bearing_rad - brg_unit), obs.var_range_m2, obs.var_bearing_rad2)


def _observation_nees(rows, reliable_m):
    """Per degree of freedom, 1 when honest: range against truth; bearing with each unit's
    constant offset (its mean error) taken out, since that part lives in the surveyed heading
    (whose own consistency the survey's covariance states)."""
    rows = [r for r in rows if r[1] <= reliable_m]
    if not rows:
        return None, None
    nr = [e_r**2 / v_r for _, _, e_r, _, _, v_r, _ in rows]
    nb = []
    for uid in {r[0] for r in rows}:
        mine = [r for r in rows if r[0] == uid]
        offset = float(np.mean([r[4] for r in mine]))
        nb += [(r[4] - offset) ** 2 / r[6] for r in mine]
    return float(np.mean(nr)), float(np.mean(nb))


def run_stationary(sc: Scenario, *, seed: int = 0, trials: int | None = None,
                   samples: int | None = None, mode: str = "oracle", tables=None,
                   particles: int = 4096) -> dict:
    ev = sc.evaluation
    if ev.kind != "stationary":
        raise ConfigError(f"{sc.path}: evaluation.kind must be 'stationary' for this runner")
    target = int(ev.target)
    reliable_m = float(ev.reliable_m)
    trials = int(ev.trials if trials is None else trials)
    spec = sc.unit(target)
    if spec.trajectory["kind"] != "stations":
        raise ConfigError(f"{sc.path}: unit {target} needs trajectory.kind = 'stations'")
    marks = [tuple(float(v) for v in p[:2]) for p in spec.trajectory["positions"]]
    survey_marks = marks_of(sc)
    sc = with_survey_first(sc, target, survey_marks)
    world = World(sc, seed)
    clock = SimClock(stepped=True)
    units, rigs = make_units(world, clock, seed, mode=mode,
                             targets={u: [target] for u in world.unit_ids}, samples=samples,
                             particles=particles, tables=tables)
    observers = sorted(units)
    fps = sc.camera.fps
    steps = 1 + len(marks)  # the survey, then each station: one progress bar over all
    with progress.part(0, steps):
        surveyed = survey(units, clock, world, target=target, marks=survey_marks, fps=fps)
    place_var = sc.landmark.placement_sigma_m ** 2
    positions, obs_nees = [], []
    k0 = len(survey_marks)
    for k, mark_xy in enumerate(marks):
        t0, t1 = world.station_window(target, k0 + k)
        clock.advance(max(0.0, t0 + 1e-3 - clock.now_s()))
        with progress.part(1 + k, steps):
            got = _collect(units, clock, target=target, need=trials, fps=fps, deadline_s=t1)
        mark = np.array(mark_xy)
        me = [world.pose(u, t0) for u in observers]
        dist = [math.hypot(mark[0] - p.x_m, mark[1] - p.y_m) for p in me]
        for uid in observers:
            obs_nees += [(uid, max(dist)) + _observation_residual(world, o, t_s=t,
                                                                  surveyed=surveyed)
                         for t, o in got[uid]]
        n = min(len(v) for v in got.values())
        ind = {uid: [surveyed[uid].estimate(o) for _, o in got[uid][:n]] for uid in observers}
        e_ind = {uid: [float(np.linalg.norm(x - mark)) for x, _ in ind[uid]] for uid in observers}
        col = [information_fusion(np.array([ind[u][i][0] for u in observers]),
                                  np.array([ind[u][i][1] for u in observers]))
               for i in range(n)]
        e_col = [float(np.linalg.norm(x - mark)) for x, _ in col]
        positions.append({
            "index": k, "true_xy_m": list(mark_xy),
            "distance_m": [round(d, 4) for d in dist], "placements": n,
            "observations": [len(got[u]) for u in observers],
            "individual_single_error_m": [e_ind[u][0] if n else None for u in observers],
            "collaborative_single_error_m": e_col[0] if n else None,
            "individual_error_m": [_rms(e_ind[u]) for u in observers],
            "collaborative_error_m": _rms(e_col),
            "individual_xy_m": [ind[u][0][0].tolist() if n else None for u in observers],
            "collaborative_xy_m": col[0][0].tolist() if n else None,
            "individual_nees": [[_nees(x, c, mark, place_var=place_var) for x, c in ind[u]]
                                for u in observers],
            "collaborative_nees": [_nees(x, c, mark, place_var=place_var) for x, c in col],
        })
    return {"scenario": sc.name, "seed": seed, "mode": mode, "observers": observers,
            "trials": trials, "positions": positions,
            "survey": {str(u): {"pose": s.pose.tolist(), "cov": s.cov.tolist(), "marks": s.marks,
                                "error": _survey_error(world, u, s)}
                       for u, s in surveyed.items()},
            "summary": summarise(positions, observers, reliable_m=reliable_m, obs_nees=obs_nees),
            # per observation: observer, distance of the farther unit, range and bearing error
            "residuals": [[u, round(d, 4), e_r, e_b] for u, d, e_r, e_b, *_ in obs_nees],
            "counters": {str(u): dict(units[u].counters) for u in observers}}


def _survey_error(world, uid, s):
    truth = world.pose(uid, 0.0)
    return {"position_m": float(math.hypot(s.pose[0] - truth.x_m, s.pose[1] - truth.y_m)),
            "heading_rad": float(wrap_angle(s.pose[2] - truth.phi_rad))}


def _stats(values):
    v = [x for x in values if x is not None]
    return (max(v) if v else None), (float(np.mean(v)) if v else None)


def summarise(positions, observers, *, reliable_m, obs_nees=()) -> dict:
    measured = [p for p in positions if p["placements"]]
    inside = [p for p in measured if max(p["distance_m"]) <= reliable_m]
    beyond = [p for p in measured if max(p["distance_m"]) > reliable_m]
    if not inside:
        raise ConfigError(f"no measured position lies within reliable_m = {reliable_m} m")
    js = range(len(observers))

    def per_sensor(rows, key):
        return [_stats([p[key][j] for p in rows]) for j in js]

    single_in, single_out = per_sensor(inside, "individual_single_error_m"), \
        per_sensor(beyond, "individual_single_error_m")
    col_in = _stats([p["collaborative_single_error_m"] for p in inside])
    rms_in = per_sensor(inside, "individual_error_m")
    better_rms = [p["collaborative_error_m"] < min(p["individual_error_m"]) for p in inside]
    better_single = [p["collaborative_single_error_m"] < min(p["individual_single_error_m"])
                     for p in inside]
    nees_ind = [x for p in inside for j in js for x in p["individual_nees"][j]]
    nees_col = [x for p in inside for x in p["collaborative_nees"]]
    obs_nees_range, obs_nees_bearing = _observation_nees(obs_nees, reliable_m)
    return {
        "positions_total": len(positions),
        "positions_measured": len(measured),
        "positions": len(inside),
        "reliable_m": reliable_m,
        # the paper's figure: one placement, one estimate per unit (Figs. 8-9)
        "individual_single_max_m": [s[0] for s in single_in],
        "individual_single_mean_m": [s[1] for s in single_in],
        "collaborative_single_max_m": col_in[0],
        "collaborative_single_mean_m": col_in[1],
        "beyond_individual_single_mean_m": [s[1] for s in single_out],
        "collaborative_better_share_single": sum(better_single) / len(better_single),
        # RMS over the repeated observations of each placement
        "individual_max_m": [s[0] for s in rms_in],
        "individual_mean_m": [s[1] for s in rms_in],
        "collaborative_max_m": max(p["collaborative_error_m"] for p in inside),
        "collaborative_mean_m": float(np.mean([p["collaborative_error_m"] for p in inside])),
        "collaborative_better_share": sum(better_rms) / len(better_rms),
        "beyond_positions": len(beyond),
        "beyond_individual_mean_m": [s[1] for s in per_sensor(beyond, "individual_error_m")],
        # consistency: 2 for a 2-D estimate whose covariance is honest
        "individual_nees_mean": float(np.mean(nees_ind)) if nees_ind else None,
        "collaborative_nees_mean": float(np.mean(nees_col)) if nees_col else None,
        # per degree of freedom, 1 when honest (every observation within reliable_m)
        "observation_nees_range": obs_nees_range,
        "observation_nees_bearing": obs_nees_bearing,
    }
