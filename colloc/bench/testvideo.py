"""Rendered test videos: a shaded two-colour cylinder moving over real photographs.

The landmark is a vertical cylinder whose upper half is the ``top`` colour and lower half the
``bottom`` colour, Lambert-shaded across its width. Over the video it moves on a smooth path,
grows and shrinks (scale change), is partly hidden by a grey bar (partial occlusion), sees the
whole frame darken and brighten (brightness change) and is absent for some intervals. The
ground truth per frame is the colour-transition centre (u, v) in pixel coordinates (pixel i
covers [i, i + 1)) and a ``visible`` flag. Everything is a deterministic function of the seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colloc.tracker import colours as colours_mod

PHOTOS = ("astronaut", "coffee", "chelsea", "rocket")


def load_photo(name: str, size: tuple[int, int]) -> np.ndarray:
    """A scikit-image sample photograph as BGR uint8, resized to ``size`` = (width, height)."""
    from skimage import data

    img = getattr(data, name)()
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    bgr = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2BGR)
    return cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)


def paint_bgr(name: str, colours=None) -> np.ndarray:
    """A saturated BGR paint colour in the middle of the named colour's HSV range."""
    r = colours_mod.resolve([name], colours)[0]
    if r.h_lo <= r.h_hi:
        h = (r.h_lo + r.h_hi) // 2
    else:  # wrapped hue: the middle of the arc through 0
        h = ((r.h_lo + r.h_hi + 180) // 2) % 180
    s = min(r.s_hi, max(r.s_lo, 220))
    v = min(r.v_hi, max(r.v_lo, 235))
    hsv = np.array([[[h, s, v]]], dtype=np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)


@dataclass(frozen=True)
class Truth:
    """Ground truth of one frame."""

    u: float
    v: float
    visible: bool
    radius_px: float
    occluded: bool
    brightness: float


class TestVideo:
    """A deterministic rendered video; ``frame(i)`` -> (BGR uint8 frame, Truth).

    Parameters
    ----------
    n_frames : length of the video.
    size : (width, height) in pixels.
    top, bottom : colour names of the cylinder's halves.
    seed : changes the path phases and the background order.
    """

    __test__ = False  # not a pytest class

    def __init__(self, n_frames: int = 300, size: tuple[int, int] = (640, 480),
                 top: str = "green", bottom: str = "red", seed: int = 0, colours=None,
                 photos: tuple[str, ...] = PHOTOS):
        if n_frames < 1:
            raise ValueError("n_frames must be >= 1")
        self.n_frames = int(n_frames)
        self.size = (int(size[0]), int(size[1]))
        self.top, self.bottom = top, bottom
        self._top_bgr = paint_bgr(top, colours)
        self._bottom_bgr = paint_bgr(bottom, colours)
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(photos))
        self._photos = [load_photo(photos[k], self.size) for k in order]
        self._phase = rng.uniform(0, 2 * math.pi, size=3)
        self._noise_seed = int(rng.integers(2**31))
        n = self.n_frames
        # events as fractions of the video, so any length keeps every condition
        self.absent = [(int(0.30 * n), int(0.37 * n)), (int(0.67 * n), int(0.72 * n)),
                       (int(0.87 * n), int(0.90 * n))]
        self.occluded = [(int(0.13 * n), int(0.23 * n))]
        self.brightness = [(int(0.47 * n), int(0.60 * n), 0.65), (int(0.77 * n), int(0.83 * n),
                                                                   1.25)]

    def __len__(self) -> int:
        return self.n_frames

    @staticmethod
    def _within(i: int, spans) -> bool:
        return any(a <= i < b for a, b, *_ in spans)

    def truth(self, i: int) -> Truth:
        w, h = self.size
        t = float(i)
        u = w * (0.5 + 0.3 * math.sin(2 * math.pi * t / 170.0 + self._phase[0]))
        v = h * (0.5 + 0.22 * math.sin(2 * math.pi * t / 113.0 + self._phase[1]))
        radius = 14.0 + 7.0 * math.sin(2 * math.pi * t / 230.0 + self._phase[2])
        gain = 1.0
        for a, b, g in self.brightness:
            if a <= i < b:
                gain = g
        return Truth(round(u), round(v), not self._within(i, self.absent), radius,
                     self._within(i, self.occluded), gain)

    def frame(self, i: int) -> tuple[np.ndarray, Truth]:
        if not 0 <= i < self.n_frames:
            raise IndexError(i)
        w, h = self.size
        truth = self.truth(i)
        seg = min(len(self._photos) - 1, i * len(self._photos) // self.n_frames)
        img = self._photos[seg].astype(np.float32)
        if truth.visible:
            self._draw_cylinder(img, truth)
        if truth.occluded and truth.visible:
            # a grey bar over the left third of the cylinder, taller than it
            r, band = truth.radius_px, 2.2 * truth.radius_px
            x0, x1 = int(truth.u - r) - 4, int(truth.u - r / 3)
            y0, y1 = int(truth.v - band) - 6, int(truth.v + band) + 6
            img[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = (128.0, 128.0, 128.0)
        img *= truth.brightness
        noise = np.random.default_rng((self._noise_seed, i)).integers(-3, 4, size=(h, w, 1))
        img += noise
        out = np.clip(img, 0, 255).astype(np.uint8)
        return cv2.GaussianBlur(out, (3, 3), 0.6), truth

    def _draw_cylinder(self, img: np.ndarray, truth: Truth) -> None:
        h, w = img.shape[:2]
        # integer half sizes about the integer centre: the transition is exactly at (u, v)
        r = truth.radius_px
        hw, band = int(round(r)), int(round(2.2 * r))
        u, yc = int(truth.u), int(truth.v)
        x0, x1 = max(u - hw, 0), min(u + hw, w)
        ya, yb = max(yc - band, 0), min(yc + band, h)
        if x1 <= x0 or yb <= ya:
            return
        xs = (np.arange(x0, x1, dtype=np.float32) + 0.5 - truth.u) / r
        # Lambert shading across the curved face, light a little from the left
        shade = 0.35 + 0.65 * np.clip(np.sqrt(np.clip(1.0 - xs**2, 0.0, 1.0)) * 0.95
                                      - 0.3 * xs, 0.0, 1.0)
        shade = shade[None, :, None]
        if yc > ya:
            img[ya:min(yc, yb), x0:x1] = shade * self._top_bgr
        if yb > yc:
            img[max(yc, ya):yb, x0:x1] = shade * self._bottom_bgr

    def __iter__(self):
        for i in range(self.n_frames):
            yield self.frame(i)


@dataclass(frozen=True)
class Score:
    """Tracking quality of one pair on a rendered video."""

    median_error_px: float
    detected_visible: float    # fraction of visible frames with a detection
    rejected_absent: float     # fraction of absent frames without a detection
    worst_recovery_frames: int  # most frames from reappearing to the first detection
    frames: int

    def passes(self) -> bool:
        """Good enough for the unit: <= 3 px, >= 95 %, >= 99 %, recovery within 10 frames."""
        return (self.median_error_px <= 3.0 and self.detected_visible >= 0.95
                and self.rejected_absent >= 0.99 and self.worst_recovery_frames <= 10)


def score(detections, video: TestVideo) -> Score:
    """Score a per-frame list of Detection (one pair) against the video's ground truth."""
    errors, hit_vis, n_vis, rej_abs, n_abs = [], 0, 0, 0, 0
    worst, since = 0, None
    for i, det in enumerate(detections):
        t = video.truth(i)
        if t.visible:
            n_vis += 1
            if since is None and i > 0 and not video.truth(i - 1).visible:
                since = i
            if det.detected:
                hit_vis += 1
                errors.append(math.hypot(det.u - t.u, det.v - t.v))
                if since is not None:
                    worst = max(worst, i - since)
                    since = None
        else:
            n_abs += 1
            rej_abs += not det.detected
            since = None
    if since is not None:  # never recovered before the end
        worst = max(worst, len(detections) - since)
    return Score(float(np.median(errors)) if errors else math.inf,
                 hit_vis / n_vis if n_vis else 1.0, rej_abs / n_abs if n_abs else 1.0,
                 worst, len(detections))


def write_avi(video: TestVideo, path: str | Path, fps: float = 30.0) -> int:
    """Write the video as MJPG .avi; returns the frame count read back (checked)."""
    path = Path(path)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, video.size)
    if not writer.isOpened():
        raise OSError(f"cv2.VideoWriter could not open {path} for MJPG")
    try:
        for frame, _ in video:
            writer.write(frame)
    finally:
        writer.release()
    cap = cv2.VideoCapture(str(path))
    count = 0
    while cap.grab():
        count += 1
    cap.release()
    if count != len(video):
        raise OSError(f"{path}: wrote {len(video)} frames but {count} read back")
    return count


def write_truth(video: TestVideo, path: str | Path) -> None:
    """Ground truth as CSV: frame,u,v,visible,radius_px,occluded,brightness."""
    lines = ["frame,u,v,visible,radius_px,occluded,brightness"]
    for i in range(len(video)):
        t = video.truth(i)
        lines.append(f"{i},{t.u:.1f},{t.v:.1f},{int(t.visible)},{t.radius_px:.2f},"
                     f"{int(t.occluded)},{t.brightness:.2f}")
    Path(path).write_text("\n".join(lines) + "\n")
