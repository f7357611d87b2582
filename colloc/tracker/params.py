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

    sigma_pos_px: float = 2.0
    sigma_pos_lost_px: float = 12.0
    sigma_vel_px: float = 1.0
    velocity_damping: float = 0.8
    sigma_scale_rel: float = 0.05
    scale_min_px: float = 3.0
    scale_max_px: float = 120.0
    reseed_fraction: float = 0.1
    spread_threshold_px: float = 8.0
    min_hit_fraction: float = 0.02
    weight_hi: int = 256
    weight_lo: int = 1

    def validate(self, particles: int) -> None:
        if not 0 < self.scale_min_px < self.scale_max_px:
            raise ValueError("need 0 < scale_min_px < scale_max_px")
        if not 0 <= self.reseed_fraction <= 1:
            raise ValueError("reseed_fraction must be in [0, 1]")
        if not 0 < self.weight_lo <= self.weight_hi:
            raise ValueError("need 0 < weight_lo <= weight_hi")
        if particles * self.weight_hi >= 2**31:
            raise ValueError(
                f"particles * weight_hi must be < 2^31 (exact integer resampling); "
                f"got {particles} * {self.weight_hi}"
            )
        for name in ("sigma_pos_px", "sigma_pos_lost_px", "sigma_vel_px", "sigma_scale_rel",
                     "spread_threshold_px"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0")
