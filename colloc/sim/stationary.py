"""paper-stationary (Figs. 7-9): two fixed units estimate a landmark at known positions,
individually (eq. 3-7) and collaboratively (eq. 8-9).

At each position the landmark is placed ``trials`` times; every placement gives one
observation per unit (``samples`` lidar and bearing readings, eq. 1-2). A single placement's
error is one random draw: with independent errors the fused estimate beats *both* individual
ones in only about half the draws, although it is better in expectation. So the error reported
per position is the RMS over the placements (the expected error there); the share over single
placements is reported alongside (``collaborative_better_share_single``).
"""

from __future__ import annotations

import math

import numpy as np

from colloc.errors import ConfigError
from colloc.fusion.combine import information_fusion
from colloc.fusion.gaussian import polar_to_position
from colloc.sim.loop import make_units, run_ticks
from colloc.sim.scenario import Scenario
from colloc.sim.sensors import SimClock
from colloc.sim.world import World


def individual_estimate(world: World, obs, t_s: float):
    """Eq. 3-7 from an observer of known pose: (xy (2,), cov (2, 2))."""
    me = world.pose(obs.observer_id, t_s)
    return polar_to_position(obs.range_m, obs.bearing_rad, obs.var_range_m2,
                             obs.var_bearing_rad2, (me.x_m, me.y_m), me.phi_rad)


def _rms(e):
    return float(np.sqrt(np.mean(np.square(e)))) if len(e) else None


def _collect(units, clock, target, need, fps, deadline_s):
    got = {uid: [] for uid in units}

    def on_obs(obs):
        if obs.target_id == target and len(got[obs.observer_id]) < need:
            got[obs.observer_id].append((clock.now_s(), obs))
        return all(len(v) >= need for v in got.values())

    run_ticks(units, clock, 1.0 / fps, deadline_s, on_obs=on_obs)
    return got


def run_stationary(sc: Scenario, seed: int = 0, trials: int | None = None,
                   samples: int | None = None, mode: str = "oracle", tables=None,
                   particles: int = 1024) -> dict:
    ev = sc.evaluation
    if ev.get("kind") != "stationary":
        raise ConfigError(f"{sc.path}: evaluation.kind must be 'stationary' for this runner")
    target = int(ev.get("target", 0))
    reliable_m = float(ev.get("reliable_m", 8.3))
    trials = int(ev.get("trials", 16) if trials is None else trials)
    world = World(sc, seed)
    spec = sc.unit(target)
    if spec.trajectory["kind"] != "stations":
        raise ConfigError(f"{sc.path}: unit {target} needs trajectory.kind = 'stations'")
    dwell = float(spec.trajectory["dwell_s"])
    clock = SimClock(stepped=True)
    units, _ = make_units(world, clock, seed, mode, {u: [target] for u in world.unit_ids},
                          samples, particles, tables)
    observers = sorted(units)
    positions, errs_single = [], []
    for k in range(world.station_count(target)):
        t0 = k * dwell
        clock.advance(max(0.0, t0 + 1e-3 - clock.now_s()))
        got = _collect(units, clock, target, trials, sc.camera.fps, t0 + dwell)
        truth = world.pose(target, t0)
        txy = np.array([truth.x_m, truth.y_m])
        n = min(len(v) for v in got.values())
        ind = {uid: [individual_estimate(world, o, t) for t, o in got[uid][:n]]
               for uid in observers}
        e_ind = {uid: [float(np.linalg.norm(x - txy)) for x, _ in ind[uid]] for uid in observers}
        e_col, col_xy = [], []
        for i in range(n):
            x, _ = information_fusion(np.array([ind[u][i][0] for u in observers]),
                                      np.array([ind[u][i][1] for u in observers]))
            col_xy.append(x)
            e_col.append(float(np.linalg.norm(x - txy)))
        dist = [math.hypot(truth.x_m - world.pose(u, t0).x_m, truth.y_m - world.pose(u, t0).y_m)
                for u in observers]
        row = {
            "index": k, "true_xy_m": [truth.x_m, truth.y_m],
            "distance_m": [round(d, 4) for d in dist], "placements": n,
            "individual_error_m": [_rms(e_ind[u]) for u in observers],
            "collaborative_error_m": _rms(e_col),
            "individual_xy_m": [np.mean([x for x, _ in ind[u]], axis=0).tolist() if n else None
                                for u in observers],
            "collaborative_xy_m": np.mean(col_xy, axis=0).tolist() if n else None,
        }
        positions.append(row)
        errs_single.append((max(dist), e_ind, e_col))
    return {"scenario": sc.name, "seed": seed, "mode": mode, "observers": observers,
            "trials": trials, "positions": positions,
            "summary": summarise(positions, errs_single, observers, reliable_m),
            "counters": {str(u): dict(units[u].counters) for u in observers}}


def summarise(positions, errs_single, observers, reliable_m) -> dict:
    inside = [p for p in positions if p["placements"] and max(p["distance_m"]) <= reliable_m]
    if not inside:
        raise ConfigError(f"no measured position lies within reliable_m = {reliable_m} m")
    better = [p["collaborative_error_m"] < min(p["individual_error_m"]) for p in inside]
    single = [c < min(e[u][i] for u in observers)
              for d, e, col in errs_single if d <= reliable_m for i, c in enumerate(col)]
    beyond = [p for p in positions if p["placements"] and max(p["distance_m"]) > reliable_m]
    return {
        "positions": len(inside),
        "reliable_m": reliable_m,
        "individual_max_m": [max(p["individual_error_m"][j] for p in inside)
                             for j in range(len(observers))],
        "collaborative_max_m": max(p["collaborative_error_m"] for p in inside),
        "collaborative_better_share": sum(better) / len(better),
        "collaborative_better_share_single": (sum(single) / len(single)) if single else None,
        "individual_mean_m": [float(np.mean([p["individual_error_m"][j] for p in inside]))
                              for j in range(len(observers))],
        "collaborative_mean_m": float(np.mean([p["collaborative_error_m"] for p in inside])),
        "beyond_positions": len(beyond),
        "beyond_individual_mean_m": [float(np.mean([p["individual_error_m"][j] for p in beyond]))
                                     for j in range(len(observers))] if beyond else [],
    }
