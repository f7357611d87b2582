"""Named landmark colours as OpenCV HSV ranges, and the BGR lookup table built from them.

OpenCV's 8-bit convention: H in 0-179 (degrees / 2), S and V in 0-255, bounds inclusive (as
``cv2.inRange``). A hue range with ``h_lo > h_hi`` wraps through 0 (red). The LUT has one uint16
mask per 5-bit-per-channel BGR cell (index ``(b >> 3) << 10 | (g >> 3) << 5 | (r >> 3)``); bit k
is set when the cell's centre colour lies in colour k's range. Build it once per configuration.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from colloc.base.errors import ConfigError
from colloc.tracker.params import LUT_SIZE

MAX_COLOURS = 16  # bits of a uint16 mask


@dataclass(frozen=True)
class HsvRange:
    """An inclusive OpenCV HSV box; hue wraps through 0 when ``h_lo > h_hi``."""

    name: str
    h_lo: int
    h_hi: int
    s_lo: int = 100
    s_hi: int = 255
    v_lo: int = 60
    v_hi: int = 255

    def __post_init__(self):
        for field, hi in (("h_lo", 179), ("h_hi", 179), ("s_lo", 255), ("s_hi", 255),
                          ("v_lo", 255), ("v_hi", 255)):
            value = getattr(self, field)
            if not isinstance(value, (int, np.integer)) or not 0 <= value <= hi:
                raise ConfigError(f"colour {self.name!r}: {field}={value!r} not in 0..{hi}")
        if self.s_lo > self.s_hi or self.v_lo > self.v_hi:
            raise ConfigError(f"colour {self.name!r}: empty S or V range")

    def contains(self, hsv: np.ndarray) -> np.ndarray:
        """Boolean mask of HSV pixels (..., 3) uint8 inside this range."""
        h, s, v = (hsv[..., k].astype(np.int32) for k in range(3))
        if self.h_lo <= self.h_hi:
            in_h = (h >= self.h_lo) & (h <= self.h_hi)
        else:
            in_h = (h >= self.h_lo) | (h <= self.h_hi)
        return (in_h & (s >= self.s_lo) & (s <= self.s_hi)
                & (v >= self.v_lo) & (v <= self.v_hi))


# Saturated, reasonably bright paint colours; hue boundaries split the circle without overlap.
NAMED: dict[str, HsvRange] = {
    c.name: c for c in (
        HsvRange("red", 170, 8),
        HsvRange("orange", 9, 20),
        HsvRange("yellow", 21, 34),
        HsvRange("green", 40, 85),
        HsvRange("cyan", 86, 99),
        HsvRange("blue", 100, 128),
        HsvRange("purple", 129, 145),
        HsvRange("magenta", 146, 169),
        HsvRange("white", 0, 179, 0, 40, 200, 255),
        HsvRange("black", 0, 179, 0, 255, 0, 40),
    )
}


def as_range(name: str, spec) -> HsvRange:
    """An HsvRange from an HsvRange, a mapping of its fields, or a 2/4/6-tuple of bounds."""
    if isinstance(spec, HsvRange):
        return spec if spec.name == name else HsvRange(name, *_fields(spec))
    if isinstance(spec, Mapping):
        return HsvRange(name=name, **{k: int(v) for k, v in spec.items() if k != "name"})
    values = tuple(int(v) for v in spec)
    if len(values) not in (2, 4, 6):
        raise ConfigError(f"colour {name!r}: give (h_lo, h_hi[, s_lo, s_hi[, v_lo, v_hi]])")
    return HsvRange(name, *values)


def _fields(r: HsvRange) -> tuple[int, ...]:
    return (r.h_lo, r.h_hi, r.s_lo, r.s_hi, r.v_lo, r.v_hi)


def resolve(names: Iterable[str], overrides: Mapping | None = None) -> list[HsvRange]:
    """The HsvRange of each name: ``overrides`` first, then the named defaults."""
    overrides = dict(overrides or {})
    out = []
    for name in names:
        if name in overrides:
            out.append(as_range(name, overrides[name]))
        elif name in NAMED:
            out.append(NAMED[name])
        else:
            known = ", ".join(sorted(set(NAMED) | set(overrides)))
            raise ConfigError(f"unknown colour {name!r}; known: {known}")
    return out


def cell_centres_bgr() -> np.ndarray:
    """(32768, 3) uint8: the BGR centre of every LUT cell, in LUT index order."""
    idx = np.arange(LUT_SIZE, dtype=np.uint32)
    cells = np.stack([(idx >> 10) & 31, (idx >> 5) & 31, idx & 31], axis=1)
    return (cells * 8 + 4).astype(np.uint8)


def lut_index(bgr: np.ndarray) -> np.ndarray:
    """LUT index of BGR pixels (..., 3) uint8."""
    bgr = np.asarray(bgr).astype(np.uint32)
    return ((bgr[..., 0] >> 3) << 10) | ((bgr[..., 1] >> 3) << 5) | (bgr[..., 2] >> 3)


def build_lut(colours: list[HsvRange]) -> np.ndarray:
    """(32768,) uint16 masks: bit k set where the cell centre is in ``colours[k]``."""
    colours = list(colours)
    if not 1 <= len(colours) <= MAX_COLOURS:
        raise ConfigError(f"need 1..{MAX_COLOURS} colours, got {len(colours)}")
    import cv2  # here, not at the top: reading a unit.toml's colours needs no OpenCV

    hsv = cv2.cvtColor(cell_centres_bgr().reshape(1, LUT_SIZE, 3), cv2.COLOR_BGR2HSV)[0]
    lut = np.zeros(LUT_SIZE, dtype=np.uint16)
    for bit, colour in enumerate(colours):
        lut[colour.contains(hsv)] |= np.uint16(1 << bit)
    return lut


def classify_exact(bgr: np.ndarray, colour: HsvRange) -> np.ndarray:
    """Per-pixel classification through cv2.cvtColor, the LUT's ground truth (for tests)."""
    import cv2

    bgr = np.ascontiguousarray(bgr, dtype=np.uint8).reshape(1, -1, 3)
    return colour.contains(cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)[0])
