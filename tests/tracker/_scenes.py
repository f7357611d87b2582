"""Small shared scenes for the tracker tests (not collected: no test_ prefix)."""

import numpy as np

from colloc.tracker.colours import NAMED, build_lut


def block_scene(width=320, height=240, seed=0, centre=(160, 120), half_width=12, band=30):
    """Noise background with a green-over-red block; transition centre at ``centre``."""
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    u, v = centre
    x0, y0 = max(u - half_width, 0), max(v - band, 0)
    frame[y0:v, x0:u + half_width] = (40, 200, 40)  # green (BGR)
    frame[v:v + band, x0:u + half_width] = (30, 30, 210)  # red
    lut = build_lut([NAMED["green"], NAMED["red"]])
    return frame, lut


def pair_masks(targets):
    """(top, bottom) uint16 masks: target 0 green/red (present), others red/green (absent)."""
    top = np.array([1] + [2] * (targets - 1), dtype=np.uint16)
    bottom = np.array([2] + [1] * (targets - 1), dtype=np.uint16)
    return top, bottom
