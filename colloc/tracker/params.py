"""Particle-filter parameters and the constants every backend shares (docs/tracker-kernel.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Test-pixel pattern, in units of the scale s: above at (x + px*s, y - py*s), below at +py*s.
PATTERN = np.array([(0.0, 0.25), (0.0, 0.75), (-0.25, 0.5), (0.25, 0.5)], dtype=np.float32)
LUT_SIZE = 1 << 15  # 5 bits per channel, index (b>>3)<<10 | (g>>3)<<5 | (r>>3)
N_DRAWS = 9  # per particle per frame: n_x n_y n_vx n_vy n_s u_reseed u_x u_y u_s
INIT_FRAME = 0xFFFFFFFF
DET_FIELDS = ("u", "v", "spread_px", "scale_px", "hit_fraction", "detected", "cxx", "cxy", "cyy")
STATE_ROWS = ("x", "y", "vx", "vy", "s")


@dataclass(frozen=True)
class PFParams:
    """Tunables of the filter; pixels and frames are the units."""

    # Tuned on colloc.bench.testvideo (10 seeds, N = 4096, weight_hi = 4096): median error
    # 1.1-1.9 px, >= 96 % of visible frames detected, no false detection, recovery <= 2 frames.
    sigma_pos_px: float = 4.0  # fills the landmark's valid region, so the mean is its centre
    sigma_pos_lost_px: float = 8.0
    sigma_vel_px: float = 1.0
    velocity_damping: float = 0.95  # near-constant velocity: no lag behind a moving landmark
    sigma_scale_rel: float = 0.05
    scale_min_px: float = 3.0
    # any s that fits inside the landmark tests it, so a big landmark needs no big s; a smaller
    # range makes more of the uniform (re)seeds fit a small, far landmark (faster acquisition)
    scale_max_px: float = 60.0
    reseed_fraction: float = 0.05
    # the spread of a locked cloud is about (landmark half-width) / sqrt(3); a lost one ~185 px
    spread_threshold_px: float = 25.0
    min_hit_fraction: float = 0.01
    # N * weight_hi < 2^31 bounds the particle count; 256 allows 8 M particles. A larger hit/miss
    # ratio keeps misses from inflating the spread while locking on: for_particles() (what the
    # Tracker uses) takes the largest of up to 4096 that N allows.
    weight_hi: int = 256
    weight_lo: int = 1
    # global search while lost (colloc.tracker.search): this fraction of a lost target's
    # particles is re-drawn each frame around the colour transitions a grid of this step finds
    # over the whole frame, so a landmark reappearing anywhere is tested on the frame it comes
    # back. A 4 px grid still samples a far unit's landmark (about 6 px wide, 5 px per band at
    # 9 m); 0 turns the search off.
    search_fraction: float = 0.25
    search_step_px: int = 4

    @classmethod
    def for_particles(cls, particles: int, **overrides) -> PFParams:
        """Defaults with the largest weight_hi <= 4096 that ``particles`` allows."""
        overrides.setdefault("weight_hi", int(max(1, min(4096, (2**31 - 1) // max(particles, 1)))))
        return cls(**overrides)

    def validate(self, particles: int) -> None:
        if not 0 < self.scale_min_px < self.scale_max_px:
            raise ValueError("need 0 < scale_min_px < scale_max_px")
        if not self.scale_max_px <= 65536:
            raise ValueError("scale_max_px must be <= 65536")
        if not -1 <= self.velocity_damping <= 1:
            raise ValueError("velocity_damping must be in [-1, 1]")
        if not 0 <= self.min_hit_fraction <= 1:
            raise ValueError("min_hit_fraction must be in [0, 1]")
        if not 0 <= self.reseed_fraction <= 1:
            raise ValueError("reseed_fraction must be in [0, 1]")
        if not all(isinstance(w, (int, np.integer)) for w in (self.weight_hi, self.weight_lo)):
            raise ValueError("weight_hi and weight_lo must be integers (exact resampling)")
        if not 0 < self.weight_lo <= self.weight_hi:
            raise ValueError("need 0 < weight_lo <= weight_hi")
        if particles * self.weight_hi >= 2**31:
            raise ValueError(
                f"particles * weight_hi must be < 2^31 (exact integer resampling); "
                f"got {particles} * {self.weight_hi}: lower weight_hi (e.g. "
                f"PFParams(weight_hi={max(1, (2**31 - 1) // particles)}))"
            )
        if not 0 <= self.search_fraction <= 1:
            raise ValueError("search_fraction must be in [0, 1]")
        if not (isinstance(self.search_step_px, (int, np.integer))
                and 1 <= self.search_step_px <= 4096):
            raise ValueError("search_step_px must be an integer in [1, 4096]")
        for name in ("sigma_pos_px", "sigma_pos_lost_px", "sigma_vel_px", "sigma_scale_rel",
                     "spread_threshold_px"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0")
