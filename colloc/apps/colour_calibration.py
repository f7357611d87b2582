"""``colloc colours``: list the named colours, or measure a pair's HSV ranges from a captured frame.

``colloc colours calibrate FRAME --top-roi X,Y,W,H --bottom-roi X,Y,W,H [--names top,bottom]``
takes the pixels inside two boxes drawn around the landmark's bands, fits an OpenCV HSV range to
each (robust percentiles; hue on the circle, so red's wrap through 0 is handled), reports how
much of the rest of the frame each range would also accept (the false-match risk in this light),
and prints a TOML ``[colours]`` table to paste into unit.toml.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from colloc.base.errors import ConfigError
from colloc.tracker.colours import NAMED, HsvRange

_HUE_PERIOD = 180  # OpenCV 8-bit hue
_HUE_MARGIN = 3
_SV_MARGIN = 25
_TAIL = 2.5  # percent of pixels left out at each end (specular highlights, edge pixels)


def parse_roi(text: str) -> tuple[int, int, int, int]:
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"ROI must be X,Y,W,H in pixels, got {text!r}") from None
    if w <= 0 or h <= 0 or x < 0 or y < 0:
        raise ConfigError(f"ROI {text!r}: need x, y >= 0 and w, h > 0")
    return x, y, w, h


def _roi_pixels(hsv: np.ndarray, roi: tuple[int, int, int, int]) -> np.ndarray:
    x, y, w, h = roi
    height, width = hsv.shape[:2]
    if x + w > width or y + h > height:
        raise ConfigError(f"ROI {roi} lies outside the {width}x{height} frame")
    return hsv[y:y + h, x:x + w].reshape(-1, 3)


def fit_range(name: str, hsv_pixels: np.ndarray) -> HsvRange:
    """An HsvRange covering the central 95% of ``hsv_pixels`` (K, 3) uint8, with margins."""
    if hsv_pixels.shape[0] < 20:
        raise ConfigError(f"colour {name!r}: ROI holds too few pixels ({hsv_pixels.shape[0]})")
    hue = hsv_pixels[:, 0].astype(float)
    angle = hue * (2 * np.pi / _HUE_PERIOD)
    mean_sin, mean_cos = np.sin(angle).mean(), np.cos(angle).mean()
    # mean resultant length: near 1 for one hue, near 0 when hues scatter round the circle
    if np.hypot(mean_sin, mean_cos) < 0.5:
        raise ConfigError(f"colour {name!r}: the ROI's hues span the whole circle (not one colour)")
    centre = np.arctan2(mean_sin, mean_cos) * _HUE_PERIOD / (2 * np.pi)
    # hue deviations from the circular mean, wrapped to [-90, 90)
    dev = np.mod(hue - centre + _HUE_PERIOD / 2, _HUE_PERIOD) - _HUE_PERIOD / 2
    lo, hi = np.percentile(dev, [_TAIL, 100 - _TAIL])
    if hi - lo + 2 * _HUE_MARGIN >= _HUE_PERIOD - 1:
        raise ConfigError(f"colour {name!r}: the ROI's hues are too spread to be one colour")
    h_lo = int(np.floor(centre + lo - _HUE_MARGIN)) % _HUE_PERIOD
    h_hi = int(np.ceil(centre + hi + _HUE_MARGIN)) % _HUE_PERIOD
    s_lo = int(max(0, np.percentile(hsv_pixels[:, 1], _TAIL) - _SV_MARGIN))
    v_lo = int(max(0, np.percentile(hsv_pixels[:, 2], _TAIL) - _SV_MARGIN))
    if s_lo < 40:
        print(f"warning: colour {name!r} is weakly saturated (S from {s_lo}); expect false matches",
              file=sys.stderr)
    return HsvRange(name, h_lo, h_hi, s_lo, 255, v_lo, 255)


def calibrate(frame_bgr: np.ndarray, top_roi, bottom_roi, *, names=("top", "bottom")) -> dict:
    """Fit both bands' ranges; returns {"ranges": [top, bottom], "inside": [...], "outside": [...]}
    with the share of ROI pixels each range accepts and the share of the rest of the frame."""
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
        raise ConfigError("frame must be an HxWx3 uint8 BGR image")
    hsv = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2HSV)
    outside = np.ones(hsv.shape[:2], dtype=bool)
    for x, y, w, h in (top_roi, bottom_roi):
        outside[y:y + h, x:x + w] = False
    ranges, inside_share, outside_share = [], [], []
    for name, roi in zip(names, (top_roi, bottom_roi), strict=True):
        pixels = _roi_pixels(hsv, roi)
        r = fit_range(name, pixels)
        ranges.append(r)
        inside_share.append(float(r.contains(pixels).mean()))
        outside_share.append(float(r.contains(hsv[outside]).mean()) if outside.any() else 0.0)
    if _overlap(*ranges):
        print("warning: the two ranges overlap: the pair's transition will be hard to see",
              file=sys.stderr)
    return {"ranges": ranges, "inside": inside_share, "outside": outside_share}


def _overlap(a: HsvRange, b: HsvRange) -> bool:
    def hues(r):
        if r.h_lo <= r.h_hi:
            return set(range(r.h_lo, r.h_hi + 1))
        return set(range(r.h_lo, _HUE_PERIOD)) | set(range(0, r.h_hi + 1))

    return bool(hues(a) & hues(b)) and a.s_lo <= b.s_hi and b.s_lo <= a.s_hi


def to_toml(ranges) -> str:
    lines = ["[colours]"]
    for r in ranges:
        lines.append(f"{r.name} = {{ h_lo = {r.h_lo}, h_hi = {r.h_hi}, s_lo = {r.s_lo}, "
                     f"s_hi = {r.s_hi}, v_lo = {r.v_lo}, v_hi = {r.v_hi} }}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="colloc colours", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="action", required=True)
    sub.add_parser("list", help="print the named colours and their default HSV ranges")
    cal = sub.add_parser("calibrate", help="fit a pair's HSV ranges from a captured frame")
    cal.add_argument("frame", help="image file (png/jpg) captured by the unit's camera")
    cal.add_argument("--top-roi", required=True, type=parse_roi, help="X,Y,W,H of the top band")
    cal.add_argument("--bottom-roi", required=True, type=parse_roi,
                     help="X,Y,W,H of the bottom band")
    cal.add_argument("--names", default="top,bottom", help="colour names for the TOML table")
    args = parser.parse_args(argv)
    if args.action == "list":
        print(to_toml(NAMED.values()))
        return 0
    frame = cv2.imread(args.frame, cv2.IMREAD_COLOR)
    if frame is None:
        raise ConfigError(f"{args.frame}: not a readable image")
    names = tuple(n.strip() for n in args.names.split(","))
    if len(names) != 2 or not all(names):
        raise ConfigError("--names takes two names: TOP,BOTTOM")
    result = calibrate(frame, args.top_roi, args.bottom_roi, names=names)
    shares = zip(result["ranges"], result["inside"], result["outside"], strict=True)
    for r, inside, outside in shares:
        print(f"# {r.name}: accepts {inside:.1%} of its band, "
              f"{outside:.2%} of the rest of the frame", file=sys.stderr)
    print(to_toml(result["ranges"]))
    return 0
