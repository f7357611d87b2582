"""`colloc bench fusion` runs end to end on a tiny budget and prints both tables."""

from colloc.bench import fusion as benchtable


def test_benchtable_main_prints_tables(capfd):
    assert benchtable.main(["--trials", "2", "--frames", "1", "--reps", "1", "--sizes", "6"]) == 0
    out = capfd.readouterr().out  # the timing table comes from a child process
    for method in ("| paper |", "| joint |"):
        assert out.count(method) == 4
    assert out.count("| paper-CI |") == 1  # only the scenario with uncertain anchors
    assert "| 6 | 30 |" in out  # 6 units, all ordered pairs
    assert "nan" not in out.split("Joint solve")[1]


def test_paper_estimates_cover_every_unknown_unit():
    import numpy as np

    from colloc.base.types import Pose2, PoseEstimate
    from colloc.fusion import montecarlo as mc

    rng = np.random.default_rng(3)
    p = mc.random_poses(rng, 4, min_sep_m=1.0)
    poses = {k + 1: p[k] for k in range(4)}
    anchors = {u: PoseEstimate(u, 0, Pose2(*poses[u]), np.zeros((3, 3))) for u in (1, 2)}
    obs = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=1e-6, var_bearing_rad2=1e-8)
    est = benchtable.paper_estimates(obs, anchors, [3, 4])
    for u in (3, 4):
        xy, cov, phi = est[u]
        assert np.hypot(*(xy - poses[u][:2])) < 0.01
        assert abs(mc.pose_error([0, 0, phi], [0, 0, poses[u][2]])[2]) < 0.01
