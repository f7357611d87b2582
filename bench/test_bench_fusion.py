"""pytest-benchmark of the joint swarm solve, all-pairs observations, at 10, 50 and 200 units.

The figures are for one core, as on a unit's computer that also runs the tracker: run with
OPENBLAS_NUM_THREADS=1 (a multi-threaded BLAS on a busy machine spends more time waking threads
than solving).
"""

import numpy as np
import pytest

from colloc.base.types import Pose2, PoseEstimate
from colloc.bench.fusion import var_bearing, var_range
from colloc.fusion import montecarlo as mc
from colloc.fusion.joint import solve_swarm


def _problem(n, seed=7):
    rng = np.random.default_rng(seed)
    p = mc.random_poses(rng, n, side_m=3.0 * np.sqrt(n), min_sep_m=1.0)
    poses = {k + 1: p[k] for k in range(n)}
    obs = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=var_range,
                     var_bearing_rad2=var_bearing)
    anchors = {1: PoseEstimate(1, 0, Pose2(*map(float, poses[1])), np.diag([1e-4, 1e-4, 1e-5]))}
    return poses, obs, anchors


@pytest.mark.parametrize("n_units", [10, 50, 200])
def test_bench_joint_solve(benchmark, n_units):
    poses, obs, anchors = _problem(n_units)
    rounds = 3 if n_units >= 200 else 20
    sol = benchmark.pedantic(solve_swarm, args=(obs, anchors), rounds=rounds, iterations=1)
    benchmark.extra_info["observations"] = len(obs)
    benchmark.extra_info["iterations"] = sol.iterations
    assert sol.converged
    worst = max(np.hypot(*(sol.poses[u][:2] - p[:2])) for u, p in poses.items())
    assert worst < 0.1
