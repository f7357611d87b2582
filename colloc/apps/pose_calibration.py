"""``colloc calibrate-pose``: a unit's pose from a landmark placed at known positions.

The paper fixes each unit's pose before an experiment with "Taylor-series estimation" (Foy 1976):
place a landmark at several surveyed positions, let the unit measure range and bearing to each,
and solve for (x, y, phi) by Gauss-Newton (``colloc.fusion.calibrate.calibrate_pose``). This is
how the anchors of a swarm (the units of known pose) get their poses.

POINTS is a CSV file with a header naming at least ``x_m, y_m, range_m, bearing_rad``: the
landmark's surveyed position and the unit's measurement (range on the landmark's surface, as the
lidar reads it; bearing counter-clockwise from the unit's heading). Several rows per position
are fine. Noise comes from the unit's characterisation tables (``--range-table``,
``--bearing-table``) or the paper-like defaults.
"""

from __future__ import annotations

import argparse
import csv
import math

import numpy as np

from colloc.base.errors import ConfigError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable
from colloc.fusion.calibrate import CalibrationOptions, calibrate_pose

_COLUMNS = ("x_m", "y_m", "range_m", "bearing_rad")


def read_points(path: str) -> np.ndarray:
    """Rows (K, 4) of x_m, y_m, range_m, bearing_rad from a CSV file with a header."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in _COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise ConfigError(f"{path}: missing column(s) {', '.join(missing)}")
            rows = []
            for line_no, row in enumerate(reader, start=2):
                try:
                    values = [float(row[c]) for c in _COLUMNS]
                except (TypeError, ValueError):
                    raise ConfigError(f"{path}:{line_no}: not a number in {row}") from None
                if not all(math.isfinite(v) for v in values) or values[2] < 0:
                    raise ConfigError(f"{path}:{line_no}: non-finite value or negative range")
                rows.append(values)
    except OSError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    if not rows:
        raise ConfigError(f"{path}: no measurements")
    return np.array(rows)


def solve(points: np.ndarray, range_table: NoiseTable, bearing_table: NoiseTable, *,
          landmark_radius_m: float):
    """(pose (3,), cov (3, 3)) from rows of x_m, y_m, range_m, bearing_rad."""
    range_m = points[:, 2]
    var_range = range_table.sigma_at(range_m) ** 2
    var_bearing = bearing_table.sigma_at(range_m) ** 2
    return calibrate_pose(points[:, :2], range_m, points[:, 3], var_range_m2=var_range,
                          var_bearing_rad2=var_bearing,
                          options=CalibrationOptions(landmark_radius_m=landmark_radius_m))


def anchor_toml(unit_id: int, pose, cov) -> str:
    """The swarm.toml ``[[anchor]]`` block: the pose, the summary sigmas and the full 3x3
    ``cov`` (the fusion uses it: a pose calibrated on landmarks has position and heading
    strongly correlated, which changes the cross-range spread of its fixes, eq. 7)."""
    sigma_xy = math.sqrt(max(cov[0, 0], cov[1, 1]))
    rows = ", ".join("[" + ", ".join(f"{v:.6e}" for v in row) + "]" for row in cov)
    return (f"[[anchor]]\nid = {unit_id}\nx_m = {pose[0]:.4f}\ny_m = {pose[1]:.4f}\n"
            f"phi_rad = {pose[2]:.5f}\nsigma_xy_m = {sigma_xy:.4f}\n"
            f"sigma_phi_rad = {math.sqrt(cov[2, 2]):.5f}\n"
            f"cov = [{rows}]  # x_m, y_m, phi_rad (m^2, m rad, rad^2)")


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="colloc calibrate-pose",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("points", help="CSV with x_m, y_m, range_m, bearing_rad columns")
    parser.add_argument("--unit-id", type=int, default=1, help="id for the printed [[anchor]]")
    parser.add_argument("--range-table", help="range noise table JSON (colloc characterize)")
    parser.add_argument("--bearing-table", help="bearing noise table JSON")
    parser.add_argument("--landmark-radius-m", type=float, default=0.053,
                        help="added to the surface ranges (0 if ranges are centre to centre)")
    args = parser.parse_args(argv)
    range_table = NoiseTable.load(args.range_table) if args.range_table else PAPER_RANGE[1]
    bearing_table = (NoiseTable.load(args.bearing_table) if args.bearing_table
                     else PAPER_BEARING[1])
    pose, cov = solve(read_points(args.points), range_table, bearing_table,
                      landmark_radius_m=args.landmark_radius_m)
    sig = np.sqrt(np.diag(cov))
    print(f"# pose x={pose[0]:.4f} m y={pose[1]:.4f} m phi={pose[2]:.5f} rad "
          f"(1-sigma {sig[0]:.4f} m, {sig[1]:.4f} m, {sig[2]:.5f} rad)")
    print(anchor_toml(args.unit_id, pose, cov))
    return 0
