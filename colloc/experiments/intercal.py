"""The ``intercal`` scenario (paper V.B, validated there only in simulation): a unit of unknown
pose found from mutual observations with units of known pose.

Per trial every unit measures every other once (``samples`` readings each, eq. 1-2); then
  - position only, eq. 3-9 from the known units' observations of C;
  - eq. 10-12 (``intercalibrate(refine=False)``): heading from the mutual bearings, ranges fused;
  - the same with the joint least-squares refinement (``refine=True``).
Errors are against the world's truth; RMS over trials, with the estimators' own predicted
standard deviations alongside (a consistent estimator's ratio is near 1).
"""

from __future__ import annotations

import math

import numpy as np

from colloc.base import progress
from colloc.base.errors import ConfigError, EstimationError
from colloc.base.types import PoseEstimate, wrap_angle
from colloc.experiments.dynamic import ANCHOR_COV
from colloc.experiments.loop import make_units, run_ticks
from colloc.experiments.stationary import individual_estimate
from colloc.fusion.combine import information_fusion
from colloc.fusion.intercal import intercalibrate
from colloc.sim.scenario import Scenario
from colloc.sim.sensors import SimClock
from colloc.sim.world import World


def _rms(v):
    return float(math.sqrt(np.mean(np.square(v)))) if len(v) else None


def run_intercal(sc: Scenario, *, seed: int = 0, trials: int | None = None,
                 samples: int | None = None, mode: str = "oracle", particles: int = 1024) -> dict:
    ev = sc.evaluation
    target = int(ev.target)
    trials = int(ev.trials if trials is None else trials)
    known_ids = [u.id for u in sc.units if u.anchor]
    if target in known_ids or not known_ids:
        raise ConfigError(f"{sc.path}: evaluation.target must be a non-anchor unit, with anchors")
    world, clock = World(sc, seed), SimClock(stepped=True)
    units, _ = make_units(world, clock, seed, mode=mode, samples=samples, particles=particles)
    truth = world.pose(target, 0.0)
    known = {i: PoseEstimate(i, 0, world.pose(i, 0.0), ANCHOR_COV) for i in known_ids}
    pairs = {(i, target) for i in known_ids} | {(target, i) for i in known_ids}
    res = {k: {"pos": [], "head": [], "pos_sd": [], "head_sd": []}
           for k in ("position_only", "eq10_12", "refined")}
    incomplete = 0
    for k in range(trials):
        got: dict[tuple[int, int], object] = {}

        def on_obs(obs, got=got):
            key = (obs.observer_id, obs.target_id)
            if key in pairs and key not in got:
                got[key] = obs
            return len(got) == len(pairs)

        with progress.part(k, trials):
            run_ticks(units, clock, dt_s=1.0 / sc.camera.fps, until_s=clock.now_s() + 60.0,
                      on_obs=on_obs)
        obs = list(got.values())
        if len(got) < len(pairs):
            incomplete += 1  # some unit did not measure some peer within a minute
            continue
        seen_by = [o for o in obs if o.target_id == target]
        if seen_by:
            ests = [individual_estimate(world, o, clock.now_s()) for o in seen_by]
            xy, cov = information_fusion(np.array([e[0] for e in ests]),
                                         np.array([e[1] for e in ests]))
            r = res["position_only"]
            r["pos"].append(math.hypot(xy[0] - truth.x_m, xy[1] - truth.y_m))
            r["pos_sd"].append(math.sqrt(np.trace(cov)))
        for key, refine in (("eq10_12", False), ("refined", True)):
            est = intercalibrate(target, obs, known, refine=refine)
            r = res[key]
            r["pos"].append(math.hypot(est.pose.x_m - truth.x_m, est.pose.y_m - truth.y_m))
            r["head"].append(wrap_angle(est.pose.phi_rad - truth.phi_rad))
            r["pos_sd"].append(math.sqrt(np.trace(est.cov[:2, :2])))
            r["head_sd"].append(math.sqrt(est.cov[2, 2]))
    if incomplete == trials:
        raise EstimationError(f"{sc.path}: no trial got every mutual observation in 60 s")
    summary = {"incomplete_trials": incomplete}
    for key, r in res.items():
        summary[key] = {"position_rmse_m": _rms(r["pos"]),
                        "predicted_position_sd_m": _rms(r["pos_sd"]),
                        "heading_rmse_rad": _rms(r["head"]),
                        "predicted_heading_sd_rad": _rms(r["head_sd"]), "trials": len(r["pos"])}
    return {"scenario": sc.name, "seed": seed, "mode": mode, "target": target,
            "true_pose": [truth.x_m, truth.y_m, truth.phi_rad], "summary": summary,
            "counters": {str(u): dict(units[u].counters) for u in sorted(units)}}
