"""Frames to re-find a landmark that leaves the frame and comes back anywhere (aim: <= 10).

``python -m colloc.bench.refind [--unit] [--no-search]`` prints the median, p95 and max over
576 reappearances (3 colour pairs x 4 photographs x 4 radii x 2 seeds x 6 jumps).

A rendered video per (photograph, landmark radius): the two-colour cylinder of
``colloc.bench.testvideo`` over a cluttered scikit-image photograph; it sits still long enough
to be locked on, leaves the frame for a few frames, then reappears at a random position. The
count is the frames from its reappearance to the first detection within ``tol`` pixels of the
truth (0: found on the first frame back). Deterministic in the seed; not a timing measurement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from colloc.bench.testvideo import PHOTOS, load_photo, paint_bgr

# distance in the unit's terms: a 53 mm cylinder, fx 530 px -> radius 3 px at 9.4 m, 12 px at 2.3 m
RADII_PX = (3.0, 5.0, 8.0, 12.0)


@dataclass(frozen=True)
class Jump:
    photo: str
    radius_px: float
    u: int
    v: int
    frames: int  # frames from reappearing to the first close detection (``limit`` if never)


def _draw(img: np.ndarray, u: int, v: int, *, r: float, top_bgr, bottom_bgr) -> None:
    """A shaded cylinder, top colour above row ``v``, bottom colour from ``v`` (testvideo's)."""
    h, w = img.shape[:2]
    hw, band = max(1, int(round(r))), int(round(2.2 * r))
    x0, x1 = max(u - hw, 0), min(u + hw, w)
    ya, yb = max(v - band, 0), min(v + band, h)
    xs = (np.arange(x0, x1, dtype=np.float32) + 0.5 - u) / r
    shade = 0.35 + 0.65 * np.clip(np.sqrt(np.clip(1.0 - xs**2, 0.0, 1.0)) * 0.95 - 0.3 * xs,
                                  0.0, 1.0)
    shade = shade[None, :, None]
    img[ya:v, x0:x1] = shade * top_bgr
    img[v:yb, x0:x1] = shade * bottom_bgr


class JumpVideo:
    """Frames of one photograph with the landmark jumping: ``hold`` frames at a position (the
    first to lock on), ``away`` frames absent, then the next position; ``jumps`` reappearances.
    ``pair`` is the landmark's (top, bottom) colours.
    """

    def __init__(self, photo: str, radius_px: float, seed: int = 0, *, jumps: int = 6,
                 hold: int = 40, away: int = 4, size=(640, 480), pair=("green", "red")):
        self.size, self.radius_px = size, float(radius_px)
        self.hold, self.away, self.jumps = hold, away, jumps
        self.photo = photo
        self._bg = load_photo(photo, size).astype(np.float32)
        self._top, self._bottom = paint_bgr(pair[0]), paint_bgr(pair[1])
        rng = np.random.default_rng([seed, int(radius_px * 16), PHOTOS.index(photo)])
        w, h = size
        margin_x, margin_y = int(radius_px) + 2, int(2.2 * radius_px) + 2
        self.positions = [(int(rng.integers(margin_x, w - margin_x)),
                           int(rng.integers(margin_y, h - margin_y))) for _ in range(jumps + 1)]
        self._noise_seed = int(rng.integers(2**31))

    @property
    def period(self) -> int:
        return self.hold + self.away

    def __len__(self) -> int:
        return self.hold + self.jumps * self.period

    def truth(self, i: int):
        """(u, v) of the landmark on frame ``i``, or None while it is away."""
        if i < self.hold:
            return self.positions[0]
        k, r = divmod(i - self.hold, self.period)
        return None if r < self.away else self.positions[k + 1]

    def frame(self, i: int) -> np.ndarray:
        img = self._bg.copy()
        t = self.truth(i)
        if t is not None:
            _draw(img, t[0], t[1], r=self.radius_px, top_bgr=self._top, bottom_bgr=self._bottom)
        w, h = self.size
        img += np.random.default_rng((self._noise_seed, i)).integers(-3, 4, size=(h, w, 1))
        return cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (3, 3), 0.6)


def measure(video: JumpVideo, tracker, tol_px: float | None = None) -> list[Jump]:
    """Run ``tracker`` (a fresh ``colloc.tracker.Tracker``, pair 0 the landmark) over ``video``;
    one Jump per reappearance."""
    return measure_many(video, [tracker], tol_px)[0]


def measure_many(video: JumpVideo, trackers, tol_px: float | None = None) -> list[list[Jump]]:
    """``measure`` for several trackers on the same frames (each frame rendered once)."""
    tol = max(3.0, video.radius_px) if tol_px is None else tol_px
    found: list[dict[int, int]] = [{} for _ in trackers]
    for i in range(len(video)):
        frame = video.frame(i)
        t = video.truth(i)
        for tracker, got in zip(trackers, found, strict=True):
            det = tracker.step(frame)[0]
            if i < video.hold or t is None:
                continue
            k, r = divmod(i - video.hold, video.period)
            if k not in got and det.detected and math.hypot(det.u - t[0], det.v - t[1]) <= tol:
                got[k] = r - video.away
    limit = video.hold  # never found while it stayed: counted as its whole stay (censored)
    return [[Jump(video.photo, video.radius_px, *video.positions[k + 1], got.get(k, limit))
             for k in range(video.jumps)] for got in found]


def summary(jumps: list[Jump]) -> dict:
    f = np.array([j.frames for j in jumps])
    return {"jumps": int(f.size), "median": float(np.median(f)),
            "p95": float(np.percentile(f, 95)), "max": int(f.max()),
            "within_10": float(np.mean(f <= 10))}


def run(make_tracker, *, seeds=(0,), radii=RADII_PX, photos=PHOTOS, jumps: int = 6,
        hold: int = 40, pair=("green", "red")) -> list[Jump]:
    """Every (seed, photo, radius) video through a fresh tracker from ``make_tracker()``."""
    return run_many([make_tracker], seeds=seeds, radii=radii, photos=photos, jumps=jumps,
                    hold=hold, pair=pair)[0]


def run_many(makers, *, seeds=(0,), radii=RADII_PX, photos=PHOTOS, jumps: int = 6,
             hold: int = 40, pair=("green", "red")) -> list[list[Jump]]:
    """``run`` for several tracker factories on the same videos."""
    out: list[list[Jump]] = [[] for _ in makers]
    for seed in seeds:
        for photo in photos:
            for r in radii:
                video = JumpVideo(photo, r, seed, jumps=jumps, hold=hold, pair=pair)
                for acc, got in zip(out, measure_many(video, [m() for m in makers]),
                                    strict=True):
                    acc += got
    return out


def main(argv=None) -> int:
    import argparse
    import json

    from colloc.tracker import Tracker
    from colloc.tracker.params import PFParams

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=4096)
    ap.add_argument("--backend", default="c")
    ap.add_argument("--unit", action="store_true", help="the unit's tunables (unit_pf_params)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--jumps", type=int, default=6)
    ap.add_argument("--no-search", action="store_true", help="turn the global search off")
    ap.add_argument("--pairs", default="green/red,blue/yellow,magenta/green",
                    help="the landmark's top/bottom colours, comma-separated (one run each)")
    args = ap.parse_args(argv)

    def make(pair):
        params = None
        if args.unit:
            from colloc.unit.loop import unit_pf_params
            params = unit_pf_params()
        if args.no_search:
            from dataclasses import replace

            params = replace(params or PFParams.for_particles(args.particles),
                             search_fraction=0.0)
        return Tracker([pair], particles=args.particles, backend=args.backend, seed=7,
                       params=params)

    jumps, by_pair = [], {}
    for name in args.pairs.split(","):
        pair = tuple(name.split("/"))
        got = run(lambda pair=pair: make(pair), seeds=range(args.seeds), jumps=args.jumps,
                  pair=pair)
        by_pair[name] = summary(got)
        jumps += got
    out = summary(jumps)
    out["by_pair"] = by_pair
    out["by_radius"] = {str(r): summary([j for j in jumps if j.radius_px == r]) for r in RADII_PX}
    out["by_photo"] = {p: summary([j for j in jumps if j.photo == p]) for p in PHOTOS}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
