"""`colloc calibrate-pose`: recovers a unit's pose from a surveyed landmark, refuses bad files."""

import subprocess
import sys
import tomllib

import numpy as np
import pytest

from colloc.apps.pose_calibration import read_points, solve
from colloc.base.errors import ConfigError, EstimationError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE

TRUE_POSE = np.array([0.4, -0.3, 0.35])
RADIUS_M = 0.053


def _write_points(path, landmark_xy, rng):
    d = landmark_xy - TRUE_POSE[:2]
    centre_range = np.hypot(d[:, 0], d[:, 1])
    bearing = np.arctan2(d[:, 1], d[:, 0]) - TRUE_POSE[2]
    surface = centre_range - RADIUS_M + rng.normal(0, PAPER_RANGE[1].sigma_at(centre_range))
    bearing = bearing + rng.normal(0, PAPER_BEARING[1].sigma_at(centre_range))
    lines = ["x_m,y_m,range_m,bearing_rad"] + [
        f"{x},{y},{r},{b}" for (x, y), r, b in zip(landmark_xy, surface, bearing, strict=True)]
    path.write_text("\n".join(lines) + "\n")


def test_recovers_the_pose_within_its_covariance(tmp_path):
    rng = np.random.default_rng(0)
    grid = np.array([(x, y) for x in (2.0, 4.0, 6.0) for y in (-1.0, 0.5, 2.0)])
    path = tmp_path / "points.csv"
    _write_points(path, grid, rng)
    pose, cov = solve(read_points(str(path)), PAPER_RANGE[1], PAPER_BEARING[1],
                      landmark_radius_m=RADIUS_M)
    err = pose - TRUE_POSE
    nees = float(err @ np.linalg.solve(cov, err))
    assert nees < 16.3  # chi-square(3) at 99.9%
    assert np.hypot(*err[:2]) < 0.03


def test_cli_prints_an_anchor_block(tmp_path):
    grid = np.array([(3.0, -1.0), (3.0, 1.0), (6.0, 0.0), (8.0, 2.0)])
    path = tmp_path / "points.csv"
    _write_points(path, grid, np.random.default_rng(1))
    out = subprocess.run([sys.executable, "-m", "colloc.apps.cli", "calibrate-pose", str(path),
                          "--unit-id", "2"], capture_output=True, text=True, check=True)
    anchor = tomllib.loads(out.stdout)["anchor"][0]
    assert anchor["id"] == 2
    assert abs(anchor["x_m"] - TRUE_POSE[0]) < 0.05 and abs(anchor["phi_rad"] - TRUE_POSE[2]) < 0.02


def test_bad_files_and_geometry(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x_m,y_m,range_m\n1,2,3\n")
    with pytest.raises(ConfigError, match="bearing_rad"):
        read_points(str(bad))
    bad.write_text("x_m,y_m,range_m,bearing_rad\n1,2,oops,0\n")
    with pytest.raises(ConfigError, match=":2: not a number"):
        read_points(str(bad))
    bad.write_text("x_m,y_m,range_m,bearing_rad\n1,2,-3,0\n")
    with pytest.raises(ConfigError, match="negative range"):
        read_points(str(bad))
    one_spot = tmp_path / "one.csv"
    _write_points(one_spot, np.array([(3.0, 0.0)]), np.random.default_rng(2))
    with pytest.raises(EstimationError):
        solve(read_points(str(one_spot)), PAPER_RANGE[1], PAPER_BEARING[1],
              landmark_radius_m=RADIUS_M)


def test_anchor_block_carries_the_full_covariance_into_the_swarm_config(tmp_path):
    """The printed [[anchor]] holds the 3x3 pose covariance, cross terms included, and
    swarm.toml hands it to the fusion as it is (eq. 7 with J_s P_s J_s^T)."""
    from colloc.apps.pose_calibration import anchor_toml
    from colloc.hub.swarm import from_dict

    grid = np.array([(3.0, -1.0), (3.0, 1.0), (6.0, 0.0), (8.0, 2.0)])
    path = tmp_path / "points.csv"
    _write_points(path, grid, np.random.default_rng(1))
    pose, cov = solve(read_points(str(path)), PAPER_RANGE[1], PAPER_BEARING[1],
                      landmark_radius_m=RADIUS_M)
    anchor = tomllib.loads(anchor_toml(3, pose, cov))["anchor"][0]
    np.testing.assert_allclose(anchor["cov"], cov, rtol=1e-6)
    assert abs(cov[1, 2]) / np.sqrt(cov[1, 1] * cov[2, 2]) > 0.3  # correlated: worth keeping
    est = from_dict({"anchor": [anchor]}).anchors[3]
    np.testing.assert_allclose(est.cov, cov, rtol=1e-6)
    for bad in ([[1.0, 0.0], [0.0, 1.0]], [[1, 2, 0], [2, 1, 0], [0, 0, 1]], "x"):
        with pytest.raises(ConfigError, match="cov must be"):
            from_dict({"anchor": [{**anchor, "cov": bad}]})
