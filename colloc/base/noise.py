"""Sensor noise tables (paper IV.C, Figs. 5-6) and their interpolation (eq. 1-2).

A table maps a true distance to the measurement's standard deviation and bias, as produced by
``colloc characterize``. JSON form::

    {"kind": "range" | "bearing", "unit": "m" | "rad", "sensor": "...",
     "rows": [{"distance_m": 1.0, "sigma": 0.004, "bias": 0.001, "samples": 1000}, ...]}
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colloc.base.errors import ConfigError

_UNITS = {"range": "m", "bearing": "rad"}


@dataclass(frozen=True)
class NoiseTable:
    kind: str
    distance_m: np.ndarray  # (K,) strictly increasing
    sigma: np.ndarray  # (K,) > 0, in metres (range) or radians (bearing)
    bias: np.ndarray  # (K,) same unit as sigma
    samples: np.ndarray  # (K,) int
    sensor: str = ""

    def __post_init__(self):
        if self.kind not in _UNITS:
            raise ValueError(f"noise table kind must be 'range' or 'bearing', got {self.kind!r}")
        d = np.asarray(self.distance_m, dtype=float)
        arrays = [np.asarray(a, dtype=float) for a in (self.sigma, self.bias, self.samples)]
        if d.ndim != 1 or d.size < 1 or any(a.shape != d.shape for a in arrays):
            raise ValueError("noise table columns must be 1-D and of equal, non-zero length")
        if not (np.all(np.isfinite(d)) and all(np.all(np.isfinite(a)) for a in arrays)):
            raise ValueError("noise table holds a non-finite value")
        if np.any(np.diff(d) <= 0):
            raise ValueError("noise table distances must be strictly increasing")
        if np.any(arrays[0] <= 0):
            raise ValueError("noise table sigmas must be > 0")

    def sigma_at(self, distance_m):
        """Standard deviation at ``distance_m`` (scalar or array), linearly interpolated and
        held constant beyond the table's ends."""
        return np.interp(distance_m, self.distance_m, self.sigma)

    def bias_at(self, distance_m):
        return np.interp(distance_m, self.distance_m, self.bias)

    def mean_and_variance(self, samples) -> tuple[float, float]:
        """Eq. 1-2: mean of N samples and its variance sigma_m(mean)^2 / N."""
        x = np.asarray(samples, dtype=float)
        if x.ndim != 1 or x.size == 0 or not np.all(np.isfinite(x)):
            raise ValueError("samples must be a non-empty 1-D array of finite values")
        mu = float(x.mean())
        return mu, float(self.sigma_at(mu)) ** 2 / x.size

    def landmark_returns(self, readings) -> list[float]:
        """The range readings that came off the landmark, or [] when they are mostly background.

        Where the beam spills past the cylinder (off-centre, or wider than it far away) some
        readings come from the background behind: longer, and far outside the sensor's noise.
        Readings are clustered (a gap wider than 4 sigma or 3 cm starts a new cluster); the
        landmark is the nearest cluster of two or more, and it must hold at least half of the
        readings. Fewer than 3 readings are returned as they are (nothing to cluster)."""
        if len(readings) < 3:
            return list(readings)
        ordered = sorted(float(r) for r in readings)
        clusters = [[ordered[0]]]
        for x in ordered[1:]:
            if x - clusters[-1][-1] > max(4.0 * float(self.sigma_at(x)), 0.03):
                clusters.append([])
            clusters[-1].append(x)
        nearest = next((c for c in clusters if len(c) >= 2), clusters[0])
        return nearest if len(nearest) >= max(2, (len(ordered) + 1) // 2) else []

    def to_dict(self) -> dict:
        rows = [
            {"distance_m": float(d), "sigma": float(s), "bias": float(b), "samples": int(n)}
            for d, s, b, n in zip(self.distance_m, self.sigma, self.bias, self.samples,
                                  strict=True)
        ]
        return {"kind": self.kind, "unit": _UNITS[self.kind], "sensor": self.sensor, "rows": rows}

    @classmethod
    def from_dict(cls, data: dict) -> NoiseTable:
        try:
            rows = data["rows"]
            return cls(
                kind=data["kind"],
                distance_m=np.array([r["distance_m"] for r in rows], dtype=float),
                sigma=np.array([r["sigma"] for r in rows], dtype=float),
                bias=np.array([r.get("bias", 0.0) for r in rows], dtype=float),
                samples=np.array([r.get("samples", 0) for r in rows], dtype=int),
                sensor=data.get("sensor", ""),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a noise table: missing {exc}") from exc

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> NoiseTable:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read noise table: {exc}") from exc
        try:
            return cls.from_dict(data)
        except ValueError as exc:
            raise ConfigError(f"{path}: {exc}") from exc


def _table(kind, sensor, distance_m, sigma, bias=None):
    d = np.asarray(distance_m, dtype=float)
    return NoiseTable(
        kind=kind,
        distance_m=d,
        sigma=np.asarray(sigma, dtype=float),
        bias=np.zeros_like(d) if bias is None else np.asarray(bias, dtype=float),
        samples=np.full(d.shape, 1000 if kind == "range" else 200),
        sensor=sensor,
    )


# Tables shaped like the paper's Figs. 5-6 (read off the figures' trend, not digitised):
# range sigma grows with distance, sensor 2 a little better than sensor 1; bearing sigma has no
# clear trend with distance (~0.1-0.3 deg).
_D = np.arange(1.0, 11.0)
PAPER_RANGE = {
    1: _table("range", "paper-sensor-1", _D,
              [0.004, 0.006, 0.008, 0.011, 0.014, 0.017, 0.021, 0.025, 0.030, 0.035]),
    2: _table("range", "paper-sensor-2", _D,
              [0.003, 0.004, 0.005, 0.007, 0.009, 0.011, 0.013, 0.016, 0.019, 0.022]),
}
PAPER_BEARING = {
    1: _table("bearing", "paper-sensor-1", _D, np.deg2rad(
        [0.30, 0.25, 0.28, 0.22, 0.26, 0.24, 0.27, 0.23, 0.25, 0.26])),
    2: _table("bearing", "paper-sensor-2", _D, np.deg2rad(
        [0.20, 0.22, 0.18, 0.21, 0.19, 0.20, 0.22, 0.18, 0.21, 0.20])),
}


def table_from_samples(kind: str, data: dict[float, tuple[np.ndarray, float]],
                       sensor: str = "") -> NoiseTable:
    """sigma = sample standard deviation, bias = mean - true, per distance."""
    d = sorted(data)
    for x in d:
        if data[x][0].size < 2:
            raise ConfigError(f"distance {x:g} m: need at least 2 readings, got {data[x][0].size}")
    return NoiseTable(
        kind=kind, distance_m=np.array(d, dtype=float),
        sigma=np.array([max(float(np.std(data[x][0], ddof=1)), 1e-12) for x in d]),
        bias=np.array([float(np.mean(data[x][0]) - data[x][1]) for x in d]),
        samples=np.array([data[x][0].size for x in d]), sensor=sensor)
