"""A small stand-in for colloc.tracker.Tracker in the unit tests: finds each colour pair's
transition (top colour just above bottom colour) with OpenCV HSV thresholds.

Same output fields and pixel convention as docs/tracker-kernel.md (pixel i spans [i, i+1)).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from colloc.sim.render import COLOUR_HSV


@dataclass(frozen=True)
class Detection:
    detected: bool
    u: float
    v: float
    spread_px: float
    scale_px: float
    hit_fraction: float


def _mask(hsv: np.ndarray, name: str) -> np.ndarray:
    h, _, _ = COLOUR_HSV[name]
    lo, hi = (h - 7) % 180, (h + 7) % 180
    sat_val = (hsv[..., 1] > 110) & (hsv[..., 2] > 70)
    hue = hsv[..., 0]
    in_hue = (hue >= lo) & (hue <= hi) if lo <= hi else (hue >= lo) | (hue <= hi)
    return in_hue & sat_val


class StandinTracker:
    def __init__(self, pairs, gap_px: int = 3, min_pixels: int = 4):
        self.pairs = [tuple(p) for p in pairs]
        self.gap_px, self.min_pixels = gap_px, min_pixels
        self.steps = 0

    def step(self, image_bgr: np.ndarray) -> list[Detection]:
        self.steps += 1
        hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
        d = self.gap_px
        out = []
        for top, bottom in self.pairs:
            edge = np.zeros(hsv.shape[:2], bool)
            edge[d:-d] = _mask(hsv, top)[:-2 * d] & _mask(hsv, bottom)[2 * d:]
            n, labels, stats, centroids = cv2.connectedComponentsWithStats(
                edge.astype(np.uint8), connectivity=8)
            if n <= 1 or stats[1:, cv2.CC_STAT_AREA].max() < self.min_pixels:
                out.append(Detection(False, 0.0, 0.0, 1e9, 0.0, 0.0))
                continue
            best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            # the tracker's convention: pixel i spans [i, i+1), so its centre is i + 0.5
            u, v = centroids[best] + 0.5
            width = float(stats[best, cv2.CC_STAT_WIDTH])
            out.append(Detection(True, float(u), float(v), width / 4, width,
                                 float(stats[best, cv2.CC_STAT_AREA]) / edge.size))
        return out
