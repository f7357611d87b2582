"""Joint swarm solve and CRLB: exact recovery, gauge, anchors, robust loss, Monte Carlo, errors."""

import numpy as np
import pytest
from scipy.stats import chi2

from colloc.base.errors import EstimationError
from colloc.base.types import Observation, Pose2, PoseEstimate
from colloc.fusion import montecarlo as mc
from colloc.fusion.joint import UNOBSERVED_HEADING_VAR_RAD2, SolveOptions, crlb, solve_swarm

VR, VB = 0.03**2, 0.01**2


def _swarm(seed, n, side=8.0):
    rng = np.random.default_rng(seed)
    p = mc.random_poses(rng, n, side_m=side, min_sep_m=1.0)
    return rng, {k + 1: p[k] for k in range(n)}


def _exact(poses, pairs):
    # noise-free observations: a tiny variance keeps the weights meaningful
    obs = mc.observe(np.random.default_rng(0), poses, pairs, var_range_m2=1e-18,
                     var_bearing_rad2=1e-18)
    return [Observation(o.observer_id, o.target_id, 0, o.range_m, o.bearing_rad, VR, VB)
            for o in obs]


def _fixed(uid, pose):
    return PoseEstimate(uid, 0, Pose2(*map(float, pose)), np.zeros((3, 3)))


def test_noise_free_recovers_truth_without_initial_guess():
    _, poses = _swarm(1, 8)
    obs = _exact(poses, mc.all_pairs(poses))
    sol = solve_swarm(obs, {1: _fixed(1, poses[1]), 2: _fixed(2, poses[2])})
    assert sol.converged and sol.gauge_unit is None
    for u, p in poses.items():
        np.testing.assert_allclose(mc.pose_error(sol.poses[u], p), 0.0, atol=1e-7)
    np.testing.assert_allclose(sol.covs[1], 0.0)
    assert sol.cost < 1e-8


def test_sparse_observation_graph_and_resection():
    # a chain: 1 -> 2 -> 3 -> 4 plus back-bearings; unit 5 is seen by nobody but sees 3 and 4
    _, poses = _swarm(2, 5)
    pairs = [(1, 2), (2, 1), (2, 3), (3, 2), (3, 4), (4, 3), (5, 3), (5, 4)]
    sol = solve_swarm(_exact(poses, pairs), {1: _fixed(1, poses[1])})
    for u, p in poses.items():
        np.testing.assert_allclose(mc.pose_error(sol.poses[u], p), 0.0, atol=1e-6)


def test_gauge_fixes_the_lowest_id_and_keeps_relative_geometry():
    _, poses = _swarm(3, 6)
    sol = solve_swarm(_exact(poses, mc.all_pairs(poses)))
    assert sol.gauge_unit == 1
    np.testing.assert_allclose(sol.poses[1], 0.0)
    np.testing.assert_allclose(sol.covs[1], 0.0)
    # every pose relative to unit 1 matches the truth relative to unit 1
    t1 = poses[1]
    rot = np.array([[np.cos(t1[2]), np.sin(t1[2])], [-np.sin(t1[2]), np.cos(t1[2])]])
    for u, p in poses.items():
        rel = rot @ (p[:2] - t1[:2])
        np.testing.assert_allclose(sol.poses[u][:2], rel, atol=1e-6)
        assert mc.pose_error(sol.poses[u], [0, 0, p[2] - t1[2]])[2] == pytest.approx(0, abs=1e-6)


def test_unit_that_observes_nobody_has_unobserved_heading():
    _, poses = _swarm(4, 4)
    pairs = [p for p in mc.all_pairs(poses) if p[0] != 4]
    sol = solve_swarm(_exact(poses, pairs), {1: _fixed(1, poses[1])})
    assert sol.heading_observed == {1: True, 2: True, 3: True, 4: False}
    assert sol.covs[4][2, 2] == UNOBSERVED_HEADING_VAR_RAD2
    np.testing.assert_allclose(sol.poses[4][:2], poses[4][:2], atol=1e-6)
    assert np.all(np.isfinite(sol.covs[4]))


def test_dense_and_sparse_solvers_agree():
    rng, poses = _swarm(5, 12)
    obs = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=VR, var_bearing_rad2=VB)
    anchors = {1: PoseEstimate(1, 0, Pose2(*poses[1]), np.diag([1e-4, 1e-4, 1e-5]))}
    a = solve_swarm(obs, anchors, solver="dense")
    b = solve_swarm(obs, anchors, solver="sparse")
    for u in poses:
        np.testing.assert_allclose(a.poses[u], b.poses[u], atol=1e-9)
        np.testing.assert_allclose(a.covs[u], b.covs[u], rtol=1e-6, atol=1e-14)


def test_solve_options_object_and_keyword_overrides_give_the_same_solve():
    rng, poses = _swarm(5, 6)
    obs = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=VR, var_bearing_rad2=VB)
    opts = SolveOptions(loss="huber", solver="dense", max_iterations=30)
    a = solve_swarm(obs, options=opts)
    b = solve_swarm(obs, loss="huber", solver="dense", max_iterations=30)
    c = solve_swarm(obs, options=SolveOptions(loss="huber"), solver="dense", max_iterations=30)
    for u in poses:
        np.testing.assert_array_equal(a.poses[u], b.poses[u])
        np.testing.assert_array_equal(a.poses[u], c.poses[u])
    with pytest.raises(TypeError):
        solve_swarm(obs, lost="huber")  # a misspelt option is not silently ignored
    with pytest.raises(EstimationError, match="loss_scale"):
        solve_swarm(obs, options=SolveOptions(loss_scale=0.0))


def test_covariance_equals_crlb_at_the_truth():
    _, poses = _swarm(6, 6)
    pairs = mc.all_pairs(poses)
    anchors = {1: PoseEstimate(1, 0, Pose2(*poses[1]), np.diag([4e-4, 4e-4, 1e-4]))}
    sol = solve_swarm(_exact(poses, pairs), anchors)
    bound = crlb(poses, pairs, (VR, VB), anchors=anchors)
    for u in poses:
        np.testing.assert_allclose(sol.covs[u], bound[u], rtol=1e-6, atol=1e-14)


def test_monte_carlo_nees_and_rmse_within_10pct_of_crlb():
    rng, poses = _swarm(7, 6)
    pairs = mc.all_pairs(poses)
    a_cov = np.diag([0.02**2, 0.02**2, 0.01**2])
    bound = crlb(poses, pairs, (VR, VB), anchors={1: PoseEstimate(1, 0, Pose2(0, 0, 0), a_cov),
                                                  2: PoseEstimate(2, 0, Pose2(0, 0, 0), a_cov)})
    trials = 500
    nees, sq, hsq = ({u: 0.0 for u in poses} for _ in range(3))
    for _ in range(trials):
        anchors = {u: mc.noisy_anchor(rng, u, poses[u], cov=a_cov) for u in (1, 2)}
        sol = solve_swarm(mc.observe(rng, poses, pairs, var_range_m2=VR, var_bearing_rad2=VB),
                          anchors)
        for u, p in poses.items():
            e = mc.pose_error(sol.poses[u], p)
            nees[u] += e @ np.linalg.solve(sol.covs[u], e)
            sq[u] += e[:2] @ e[:2]
            hsq[u] += e[2] ** 2
    # per unit, the NEES summed over independent trials is chi2(3 * trials); a 95% band
    # shared over the units (Bonferroni), since the units' errors within a trial correlate
    alpha = 0.05 / len(poses)
    lo, hi = chi2.ppf([alpha / 2, 1 - alpha / 2], 3 * trials)
    for u in poses:
        assert lo <= nees[u] <= hi, (u, nees[u] / trials)
        ratio = np.sqrt(sq[u] / trials) / np.sqrt(np.trace(bound[u][:2, :2]))
        assert 0.9 <= ratio <= 1.1, (u, ratio)
        h_ratio = np.sqrt(hsq[u] / trials) / np.sqrt(bound[u][2, 2])
        assert 0.9 <= h_ratio <= 1.1, (u, h_ratio)


def test_robust_loss_rejects_gross_outliers():
    rng, poses = _swarm(8, 7)
    obs = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=VR, var_bearing_rad2=VB)
    # three barcode mis-reads: the measurement is attributed to the wrong target
    for k in (3, 10, 20):
        o = obs[k]
        obs[k] = Observation(o.observer_id, o.target_id, 0, o.range_m + 2.5,
                             o.bearing_rad + 0.6, VR, VB)
    anchors = {1: _fixed(1, poses[1])}

    def worst(sol):
        return max(np.hypot(*(sol.poses[u][:2] - poses[u][:2])) for u in poses)

    l2 = solve_swarm(obs, anchors)
    for loss in ("huber", "cauchy"):
        rob = solve_swarm(obs, anchors, loss=loss)
        assert worst(rob) < 0.5 * worst(l2)
        assert worst(rob) < 0.1
        assert np.all(rob.weights[[3, 10, 20]] < 0.2)
        assert np.median(rob.weights) > 0.7  # inliers keep (nearly) full weight


def test_initial_guess_is_used_and_converges():
    rng, poses = _swarm(9, 5)
    obs = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=VR, var_bearing_rad2=VB)
    anchors = {1: _fixed(1, poses[1])}
    ref = solve_swarm(obs, anchors)
    guess = {u: Pose2(p[0] + 0.3, p[1] - 0.2, p[2] + 0.2) for u, p in poses.items() if u != 1}
    sol = solve_swarm(obs, anchors, initial=guess)
    for u in poses:
        np.testing.assert_allclose(sol.poses[u], ref.poses[u], atol=1e-6)


def _corrupt(obs, field, value):
    o = obs[0]
    object.__setattr__(o, field, value)  # bypass Observation's own checks to test ours
    return obs


@pytest.mark.parametrize(
    "field,value",
    [("range_m", np.nan), ("range_m", -1.0), ("bearing_rad", np.inf),
     ("var_range_m2", 0.0), ("var_bearing_rad2", -1.0), ("target_id", 1)],
)
def test_bad_observations_raise(field, value):
    _, poses = _swarm(10, 3)
    obs = _corrupt(_exact(poses, mc.all_pairs(poses)), field, value)
    with pytest.raises(EstimationError):
        solve_swarm(obs)


def test_bad_calls_raise():
    _, poses = _swarm(11, 4)
    obs = _exact(poses, mc.all_pairs(poses))
    with pytest.raises(EstimationError, match="unknown unit"):
        solve_swarm(obs, unit_ids=[1, 2, 3])
    with pytest.raises(EstimationError):
        solve_swarm([])
    with pytest.raises(EstimationError):
        solve_swarm(obs, {1: PoseEstimate(1, 0, Pose2(0, 0, 0), np.eye(2))})
    with pytest.raises(EstimationError):
        solve_swarm(obs, {1: PoseEstimate(1, 0, Pose2(np.nan, 0, 0), np.eye(3))})
    with pytest.raises(EstimationError):
        solve_swarm(obs, loss="tukey")
    with pytest.raises(EstimationError):
        solve_swarm(obs, anchor_mode="soft")
    # two disconnected pairs: the second cannot be placed
    far = _exact({1: poses[1], 2: poses[2], 3: poses[3], 4: poses[4]},
                 [(1, 2), (2, 1), (3, 4), (4, 3)])
    with pytest.raises(EstimationError, match="not connected"):
        solve_swarm(far)
    with pytest.raises(EstimationError, match="unknown unit"):
        crlb({1: poses[1]}, [(1, 2)], (VR, VB))
    with pytest.raises(EstimationError):
        crlb(poses, [], (VR, VB))


def test_partial_leaves_out_unconnected_units():
    _, poses = _swarm(12, 5)
    pairs = [(1, 2), (2, 1), (1, 3), (3, 1), (2, 3), (4, 5), (5, 4)]
    obs = _exact(poses, pairs)
    with pytest.raises(EstimationError, match="not connected"):
        solve_swarm(obs, {1: _fixed(1, poses[1])})
    sol = solve_swarm(obs, {1: _fixed(1, poses[1])}, partial=True)
    assert sol.undetermined == [4, 5]
    assert set(sol.poses) == {1, 2, 3}
    np.testing.assert_allclose(sol.weights[-2:], 0.0)
    assert np.all(sol.weights[:-2] == 1.0)
    for u in (2, 3):
        np.testing.assert_allclose(mc.pose_error(sol.poses[u], poses[u]), 0.0, atol=1e-6)


def test_moving_anchors_through_anchor_at():
    _, poses = _swarm(13, 4)
    vel = {1: np.array([1.0, -0.8, 0.2]), 2: np.array([-0.6, 0.9, -0.15])}

    def at(uid, t_us):
        return poses[uid] + np.outer(np.asarray(t_us) * 1e-6, vel[uid])

    obs = []
    for t_us in (0, 500_000, 1_000_000):
        now = {u: (at(u, [t_us])[0] if u in vel else p) for u, p in poses.items()}
        obs += [Observation(o.observer_id, o.target_id, t_us, o.range_m, o.bearing_rad, VR, VB)
                for o in mc.observe(np.random.default_rng(0), now, mc.all_pairs(poses),
                                    var_range_m2=1e-18, var_bearing_rad2=1e-18)]
    anchors = {u: _fixed(u, at(u, [500_000])[0]) for u in vel}
    sol = solve_swarm(obs, anchors, anchor_mode="fixed", anchor_at=at)
    for u in (3, 4):
        np.testing.assert_allclose(mc.pose_error(sol.poses[u], poses[u]), 0.0, atol=1e-7)
    static = solve_swarm(obs, anchors, anchor_mode="fixed")
    assert max(np.hypot(*(static.poses[u][:2] - poses[u][:2])) for u in (3, 4)) > 1e-3
    with pytest.raises(EstimationError):
        solve_swarm(obs, anchors, anchor_at=at)  # needs anchor_mode="fixed"
    with pytest.raises(EstimationError):
        solve_swarm(obs, anchors, anchor_mode="fixed", anchor_at=lambda u, t: np.zeros((1, 3)))


def test_crlb_single_observation_equals_eq7():
    from colloc.fusion.gaussian import ObserverPose, polar_to_position

    poses = {1: np.array([1.0, 2.0, 0.4]), 2: np.array([4.0, 6.0, -1.0])}
    bound = crlb(poses, [(1, 2)], (VR, VB), anchors={1: _fixed(1, poses[1])})
    d = poses[2][:2] - poses[1][:2]
    _, cov = polar_to_position(np.hypot(*d), np.arctan2(d[1], d[0]) - 0.4, var_range_m2=VR,
                               var_bearing_rad2=VB,
                               observer=ObserverPose(poses[1][:2], 0.4))
    np.testing.assert_allclose(bound[2][:2, :2], cov, rtol=1e-9)
    assert bound[2][2, 2] == UNOBSERVED_HEADING_VAR_RAD2
    np.testing.assert_allclose(bound[1], 0.0)
    # without anchors the lowest id is the gauge: same answer
    np.testing.assert_allclose(crlb(poses, [(1, 2)], (VR, VB))[2][:2, :2], cov, rtol=1e-9)
