"""Simulated swarm geometry and noisy mutual observations, for Monte-Carlo validation."""

from __future__ import annotations

import numpy as np

from colloc.base.types import Observation, Pose2, PoseEstimate, wrap_angle


def random_poses(rng: np.random.Generator, n: int, side_m: float = 10.0,
                 min_sep_m: float = 0.5) -> np.ndarray:
    """(n, 3) poses uniform in a side_m square, headings uniform, at least min_sep_m apart."""
    out = []
    while len(out) < n:
        p = np.array([*rng.uniform(0.0, side_m, 2), rng.uniform(-np.pi, np.pi)])
        if all(np.hypot(*(p[:2] - q[:2])) >= min_sep_m for q in out):
            out.append(p)
    return np.array(out)


def all_pairs(ids) -> list[tuple[int, int]]:
    """Every ordered pair (observer, target) of distinct ids."""
    return [(i, j) for i in ids for j in ids if i != j]


def observe(rng: np.random.Generator, poses: dict, pairs, *, var_range_m2,
            var_bearing_rad2, t_capture_us: int = 0) -> list[Observation]:
    """Noisy range/bearing Observations for ``pairs`` between true ``poses`` {id: (3,)}.

    Each variance is a float or a function of the true range (m) -> variance, e.g.
    ``lambda d: NoiseTable.sigma_at(d) ** 2``; the variance is reported with the observation.
    """
    obs = []
    for i, j in pairs:
        d = poses[j][:2] - poses[i][:2]
        true_r = float(np.hypot(*d))
        vr = float(var_range_m2(true_r) if callable(var_range_m2) else var_range_m2)
        vb = float(var_bearing_rad2(true_r) if callable(var_bearing_rad2) else var_bearing_rad2)
        r = max(true_r + rng.normal(0.0, np.sqrt(vr)), 0.0)
        b = wrap_angle(np.arctan2(d[1], d[0]) - poses[i][2] + rng.normal(0.0, np.sqrt(vb)))
        obs.append(Observation(i, j, t_capture_us, r, b, vr, vb))
    return obs


def noisy_anchor(rng: np.random.Generator, uid: int, pose: np.ndarray, *,
                 cov: np.ndarray) -> PoseEstimate:
    """A PoseEstimate whose mean is the true pose plus a draw from ``cov`` (3x3)."""
    m = pose + rng.multivariate_normal(np.zeros(3), cov)
    return PoseEstimate(uid, 0, Pose2(float(m[0]), float(m[1]), float(wrap_angle(m[2]))), cov)


def pose_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(3,) error with the heading difference wrapped."""
    e = np.asarray(est, float) - np.asarray(truth, float)
    e[2] = wrap_angle(e[2])
    return e
