"""pytest-benchmark of the tracking filter: the cost of fusing one observation.

What a fusion node pays for each observation it receives, through the Python API
(``FusionEngine.add_observation``: validation, anchor lookup, prediction to the capture time,
range/bearing EKF update, gating). Each round fuses a fresh, in-order stream of observations of a
unit moving in front of three static anchors; the reported time is per observation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from colloc.base.types import Observation, Pose2, PoseEstimate, wrap_angle
from colloc.fusion.engine import FusionEngine

ANCHORS = {1: (-3.0, -3.0, 0.3), 2: (9.0, -3.0, 2.0), 3: (3.0, 8.0, -1.5)}
N_OBS = 2000


def _stream(n=N_OBS, seed=3):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = k * 0.05
        x, y, phi = 3.0 + math.cos(0.1 * t), 2.0 + math.sin(0.1 * t), 0.1 * t + math.pi / 2
        a = 1 + k % 3
        ax, ay, aphi = ANCHORS[a]
        if k % 2:  # the unit observes an anchor (position + heading update)
            dx, dy, ref, o, tg = ax - x, ay - y, phi, 4, a
        else:  # an anchor observes the unit
            dx, dy, ref, o, tg = x - ax, y - ay, aphi, a, 4
        r = math.hypot(dx, dy) + 0.03 * rng.normal()
        b = wrap_angle(math.atan2(dy, dx) - ref + 0.005 * rng.normal())
        out.append(Observation(o, tg, int(t * 1e6), r, b, 0.03**2, 0.005**2))
    return out


def _engine(motion="cv"):
    anchors = {u: PoseEstimate(u, 0, Pose2(*p), np.eye(3) * 1e-6) for u, p in ANCHORS.items()}
    eng = FusionEngine([1, 2, 3, 4], anchors, motion=motion)
    return eng


@pytest.mark.parametrize("motion", ["cv", "odometry"])
def test_bench_fuse_one_observation(benchmark, motion):
    obs = _stream()

    def setup():
        eng = _engine(motion)
        eng.add_observation(obs[0])  # initialised: the rest are EKF updates
        return (eng,), {}

    def fuse_all(eng):
        add = eng.add_observation
        for o in obs[1:]:
            add(o)
        return eng

    def fuse_all_with_odometry(eng):
        # one odometry sample per observation, as a robot at ~20 Hz would log it
        add, odo = eng.add_observation, eng.add_odometry
        for o in obs[1:]:
            odo(4, o.t_capture_us, 0.1, 0.1)
            add(o)
        return eng

    run = fuse_all if motion == "cv" else fuse_all_with_odometry
    eng = benchmark.pedantic(run, setup=setup, rounds=15, iterations=1)
    per_obs_us = benchmark.stats.stats.median / (N_OBS - 1) * 1e6
    benchmark.extra_info["per_observation_us"] = round(per_obs_us, 2)
    assert eng.counters["accepted"] >= 0.95 * (N_OBS - 1)  # it really fused them
    assert eng.estimate(4, N_OBS * 50_000).valid


def test_bench_estimate(benchmark):
    """Predicting one unit's pose to an output time (what a 30-50 Hz pose stream calls)."""
    eng = _engine()
    for o in _stream(200):
        eng.add_observation(o)
    t_out = 200 * 50_000 + 20_000
    est = benchmark(eng.estimate, 4, t_out)
    assert est.valid and est.t_us == t_out
