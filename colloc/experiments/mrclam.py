"""Loader for a UTIAS MRCLAM dataset folder (Leung et al., 2011).

A folder holds gzip-compressed (or plain) text files::

    Barcodes.dat             subject #, barcode #      (subjects 1-5 robots, 6-20 landmarks)
    Landmark_Groundtruth.dat subject #, x_m, y_m, x sd, y sd
    RobotN_Groundtruth.dat   t_s, x_m, y_m, phi_rad    (Vicon, ~100 Hz)
    RobotN_Measurement.dat   t_s, barcode #, range_m, bearing_rad   (robot N observing)
    RobotN_Odometry.dat      t_s, v_mps, omega_radps

Measurements name the barcode, not the subject: they are mapped through Barcodes.dat here.
Times are converted to integer microseconds relative to the earliest ground-truth sample so that
they fit the ``t_capture_us`` convention without float rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colloc.base.errors import ConfigError
from colloc.base.types import wrap_angle


@dataclass(frozen=True)
class Trajectory:
    """Ground truth of one robot: ``t_us`` (N,) int64 increasing, ``xy_m`` (N, 2), ``phi_rad``
    (N,)."""

    t_us: np.ndarray
    xy_m: np.ndarray
    phi_rad: np.ndarray
    phi_unwrapped: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "phi_unwrapped", np.unwrap(self.phi_rad))

    def at(self, t_us) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolate at ``t_us`` (M,): returns (xy (M, 2), phi (M,), inside (M,) bool).

        Heading is interpolated on the unwrapped angle; ``inside`` is False outside the recorded
        span or across a gap longer than 0.5 s (no ground truth there, so no score either)."""
        t = np.atleast_1d(np.asarray(t_us, dtype=np.int64))
        x = np.interp(t, self.t_us, self.xy_m[:, 0])
        y = np.interp(t, self.t_us, self.xy_m[:, 1])
        phi = wrap_angle(np.interp(t, self.t_us, self.phi_unwrapped))
        idx = np.clip(np.searchsorted(self.t_us, t), 1, len(self.t_us) - 1)
        gap = self.t_us[idx] - self.t_us[idx - 1]
        inside = (t >= self.t_us[0]) & (t <= self.t_us[-1]) & (gap <= 500_000)
        return np.column_stack([x, y]), np.atleast_1d(phi), inside


@dataclass(frozen=True)
class Measurements:
    """Range/bearing measurements of one observer, time-sorted. ``target`` holds subject ids
    (robots 1-5, landmarks 6+; -1 for a barcode not in Barcodes.dat)."""

    t_us: np.ndarray
    target: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray


@dataclass(frozen=True)
class Odometry:
    """Wheel odometry of one robot: ``t_us`` (N,), ``v_mps`` (N,), ``omega_radps`` (N,)."""

    t_us: np.ndarray
    v_mps: np.ndarray
    omega_radps: np.ndarray


@dataclass(frozen=True)
class Dataset:
    path: Path
    t0_s: float  # absolute time of t_us == 0
    robots: tuple[int, ...]
    groundtruth: dict[int, Trajectory]
    measurements: dict[int, Measurements]
    odometry: dict[int, Odometry]
    landmarks: dict[int, tuple[float, float]]


def _read(folder: Path, stem: str) -> np.ndarray:
    for name in (stem + ".dat.gz", stem + ".dat"):
        p = folder / name
        if p.exists():
            arr = np.loadtxt(p, comments="#", ndmin=2)
            if arr.size and not np.all(np.isfinite(arr)):
                raise ConfigError(f"{p}: holds a non-finite value")
            return arr
    raise ConfigError(f"{folder}: missing {stem}.dat(.gz)")


def _to_us(t_s: np.ndarray, t0_s: float) -> np.ndarray:
    return np.round((t_s - t0_s) * 1e6).astype(np.int64)


def load(path: str | Path, robots: tuple[int, ...] | None = None) -> Dataset:
    """Load an MRCLAM folder. ``robots`` defaults to every RobotN_Groundtruth file present.

    Raises ConfigError for a missing folder or file, or a malformed table."""
    folder = Path(path)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: not a directory")
    if robots is None:
        found = sorted(
            int(p.name[5:].split("_", 1)[0])
            for p in folder.glob("Robot*_Groundtruth.dat*")
            if p.name[5:].split("_", 1)[0].isdigit()
        )
        robots = tuple(found)
    if not robots:
        raise ConfigError(f"{folder}: no RobotN_Groundtruth.dat files")

    codes = _read(folder, "Barcodes")
    barcode_to_subject = {int(b): int(s) for s, b in codes[:, :2]}
    gts = {r: _read(folder, f"Robot{r}_Groundtruth") for r in robots}
    if any(g.shape[1] < 4 or len(g) < 2 for g in gts.values()):
        raise ConfigError(f"{folder}: a ground-truth file needs >= 2 rows of 4 columns")
    t0_s = min(float(g[0, 0]) for g in gts.values())

    groundtruth = {}
    for r, g in gts.items():
        g = g[np.argsort(g[:, 0], kind="stable")]
        t = _to_us(g[:, 0], t0_s)
        keep = np.concatenate([[True], np.diff(t) > 0])  # duplicate stamps break interpolation
        groundtruth[r] = Trajectory(t[keep], g[keep, 1:3].copy(), g[keep, 3].copy())

    measurements = {}
    for r in robots:
        m = _read(folder, f"Robot{r}_Measurement")
        if m.size == 0:
            m = np.zeros((0, 4))
        m = m[np.argsort(m[:, 0], kind="stable")]
        target = np.array([barcode_to_subject.get(int(b), -1) for b in m[:, 1]], dtype=np.int64)
        measurements[r] = Measurements(_to_us(m[:, 0], t0_s), target, m[:, 2].copy(),
                                       wrap_angle(m[:, 3]) if len(m) else m[:, 3].copy())

    odometry = {}
    for r in robots:
        try:
            o = _read(folder, f"Robot{r}_Odometry")
        except ConfigError:
            continue  # odometry is optional: only the tracking filter's motion input uses it
        o = o[np.argsort(o[:, 0], kind="stable")]
        odometry[r] = Odometry(_to_us(o[:, 0], t0_s), o[:, 1].copy(), o[:, 2].copy())

    landmarks = {}
    try:
        lm = _read(folder, "Landmark_Groundtruth")
        landmarks = {int(row[0]): (float(row[1]), float(row[2])) for row in lm}
    except ConfigError:
        pass
    if not math.isfinite(t0_s):
        raise ConfigError(f"{folder}: bad time stamps")
    return Dataset(folder, t0_s, tuple(robots), groundtruth, measurements, odometry, landmarks)
