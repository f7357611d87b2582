"""SwarmWindow: sliding-window joint solves with counted rejections."""

import numpy as np
import pytest

from colloc.base.errors import ConfigError
from colloc.base.types import Observation, Pose2, PoseEstimate
from colloc.fusion import montecarlo as mc
from colloc.fusion.joint_window import SwarmWindow

VR, VB = 0.02**2, 0.005**2


def _setup(seed=1, n=5):
    rng = np.random.default_rng(seed)
    p = mc.random_poses(rng, n, side_m=8.0, min_sep_m=1.0)
    poses = {k + 1: p[k] for k in range(n)}
    anchors = {1: PoseEstimate(1, 0, Pose2(*map(float, poses[1])), np.zeros((3, 3)))}
    return rng, poses, anchors


def test_stream_solves_and_warm_starts():
    rng, poses, anchors = _setup()
    win = SwarmWindow(1.0, anchors, unit_ids=poses, loss="huber")
    assert win.solve() is None
    iters = []
    for f in range(4):
        for o in mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=VR, var_bearing_rad2=VB,
                            t_capture_us=f * 400_000):
            assert win.add(o)
        sol = win.solve()
        iters.append(sol.iterations)
        for u, p in poses.items():
            assert np.hypot(*(sol.poses[u][:2] - p[:2])) < 0.05
    assert iters[-1] <= iters[0]  # the previous solution is a better start than eq. 6
    assert win.counters["solves"] == 4 and win.counters["accepted"] == 4 * 20


def test_window_drops_old_observations():
    rng, poses, anchors = _setup(2)
    win = SwarmWindow(0.5, anchors)
    early = mc.observe(rng, poses, [(1, 2), (2, 1)], var_range_m2=VR, var_bearing_rad2=VB,
                       t_capture_us=0)
    late = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=VR, var_bearing_rad2=VB,
                      t_capture_us=2_000_000)
    for o in early + late:
        win.add(o)
    assert not win.add(early[0])  # now older than the window
    assert win.counters["rejected_too_old"] == 1
    sol = win.solve()
    assert np.count_nonzero(sol.weights) == len(late)


def test_bad_input_is_counted_not_raised():
    _, poses, anchors = _setup(3)
    win = SwarmWindow(1.0, anchors, unit_ids=[1, 2, 3, 4, 5])
    good = Observation(1, 2, 0, 3.0, 0.1, VR, VB)
    bad = Observation(1, 2, 0, 3.0, 0.1, VR, VB)
    object.__setattr__(bad, "range_m", float("nan"))
    assert not win.add(bad)
    assert not win.add(object())
    assert not win.add(Observation(1, 9, 0, 3.0, 0.1, VR, VB))
    assert win.add(good)
    assert win.counters["rejected_invalid"] == 2
    assert win.counters["rejected_unknown_unit"] == 1
    # a lone observation of unit 2 by the anchor places it (heading unobserved)
    sol = win.solve()
    assert sol is not None and sol.heading_observed[2] is False
    # nothing can be placed from a lone observation by an unknown unit
    win2 = SwarmWindow(1.0, anchors)
    win2.add(Observation(3, 4, 0, 3.0, 0.1, VR, VB))
    assert win2.solve() is None and win2.counters["failed_solves"] == 1


@pytest.mark.parametrize("w", [0.0, -1.0, float("inf"), "1"])
def test_bad_window(w):
    with pytest.raises(ConfigError):
        SwarmWindow(w)
