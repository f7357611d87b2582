"""``colloc track``: track colour-pair landmarks in a video file or camera, or make a demo video.

    colloc track --demo demo.avi                 # render a test video (+ demo.truth.csv)
    colloc track demo.avi --pair green/red --truth demo.truth.csv
    colloc track 0 --pair green/red --jsonl      # camera 0, one JSON object per frame and pair
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from colloc.base.errors import CameraError, ConfigError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="colloc track", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[1:]))
    p.add_argument("source", nargs="?",
                   help="video file, image file, or a camera index (0, 1, ...)")
    p.add_argument("--pair", action="append", metavar="TOP/BOTTOM",
                   help="colour pair, top over bottom (repeat for several; default green/red)")
    p.add_argument("--particles", type=int, default=4096, help="particles per pair")
    p.add_argument("--backend", choices=("c", "numpy", "warp"), default="c")
    p.add_argument("--device", default=None, help="backend device (warp: cpu, cuda:0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--colour", action="append", default=[], metavar="NAME=H1,H2[,S1,S2,V1,V2]",
                   help="define or override a colour as an OpenCV HSV range (H 0-179)")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--jsonl", action="store_true", help="one JSON object per frame and pair")
    p.add_argument("--truth", metavar="CSV",
                   help="ground truth of the first pair (from --demo): score the run")
    p.add_argument("--demo", metavar="OUT.avi", help="render a test video and its truth CSV")
    p.add_argument("--frames", type=int, default=300, help="--demo: number of frames")
    p.add_argument("--save-frame", metavar="PNG",
                   help="write the last frame read to this image (for colloc colours calibrate)")
    return p


def parse_colours(specs: list[str]) -> dict:
    out = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        try:
            bounds = tuple(int(v) for v in values.split(","))
        except ValueError:
            bounds = ()
        if not sep or not name or len(bounds) not in (2, 4, 6):
            raise ConfigError(f"--colour {spec!r}: expected NAME=H1,H2[,S1,S2[,V1,V2]]")
        out[name] = bounds
    return out


def make_demo(path: str, frames: int, *, seed: int, pair: tuple[str, str], colours) -> int:
    from colloc.bench.testvideo import TestVideo, write_avi, write_truth

    video = TestVideo(frames, top=pair[0], bottom=pair[1], seed=seed, colours=colours)
    count = write_avi(video, path)
    truth = Path(path).with_suffix(".truth.csv")
    write_truth(video, truth)
    print(f"wrote {path} ({count} frames, 640x480 MJPG) and {truth}")
    print(f"track it: colloc track {path} --pair {pair[0]}/{pair[1]} --truth {truth}")
    return 0


STILL_FRAMES = 30  # a still image is tracked as a static scene this many frames long
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class _Still:
    """A still image as a capture that yields it STILL_FRAMES times (the filter needs frames)."""

    def __init__(self, image):
        self.image, self.left = image, STILL_FRAMES

    def read(self):
        if self.left <= 0:
            return False, None
        self.left -= 1
        return True, self.image

    def release(self) -> None:
        self.left = 0


def open_source(source: str):
    if source.lower().endswith(_IMAGE_SUFFIXES):
        image = cv2.imread(source, cv2.IMREAD_COLOR)
        if image is None:
            raise CameraError(f"cannot read image {source!r}")
        return _Still(image)
    cap = cv2.VideoCapture(int(source)) if source.isdigit() else cv2.VideoCapture(source)
    if not cap.isOpened():
        kind = "camera" if source.isdigit() else "video file"
        raise CameraError(f"cannot open {kind} {source!r}")
    return cap


def load_truth(path: str) -> dict[int, tuple[float, float, bool]]:
    """--demo's truth CSV: {frame: (u, v, visible)}; a clear ConfigError when it is not one."""
    try:
        with open(path, newline="") as fh:
            return {int(r["frame"]): (float(r["u"]), float(r["v"]), r["visible"] == "1")
                    for r in csv.DictReader(fh)}
    except OSError as exc:
        raise ConfigError(f"--truth {path!r}: cannot read it ({exc.strerror})") from exc
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"--truth {path!r}: not a truth CSV from --demo (columns frame, u, v, "
                          f"visible, ...): {type(exc).__name__} {exc}") from exc


def _summary(pairs, per_pair, *, elapsed_s: float, frames: int, truth) -> str:
    lines = [f"{frames} frames in {elapsed_s:.2f} s ({frames / max(elapsed_s, 1e-9):.1f} fps)"]
    for pair, rows in zip(pairs, per_pair, strict=True):
        det = [r for r in rows if r["detected"]]
        spread = np.median([r["spread_px"] for r in det]) if det else math.nan
        line = (f"  {pair[0]}/{pair[1]}: detected in {len(det)}/{len(rows)} frames, "
                f"median spread {spread:.1f} px")
        if truth and pair == pairs[0]:  # the truth file describes the first pair's landmark
            vis = [r for r in rows if truth.get(r["frame"], (0, 0, False))[2]]
            absent = [r for r in rows if r["frame"] in truth and not truth[r["frame"]][2]]
            err = [math.hypot(r["u"] - truth[r["frame"]][0], r["v"] - truth[r["frame"]][1])
                   for r in vis if r["detected"]]
            line += (f"; vs truth: median error {np.median(err) if err else math.nan:.2f} px, "
                     f"detected {sum(r['detected'] for r in vis)}/{len(vis)} visible, "
                     f"false {sum(r['detected'] for r in absent)}/{len(absent)} absent")
        lines.append(line)
    return "\n".join(lines)


def _check_folder(path: str, option: str) -> None:
    """An output file's folder must exist (found now, not after the work is done)."""
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        raise ConfigError(f"{option} {path}: folder {folder} does not exist")


def _tracker(factory, pairs, args, *, colours):
    """The Tracker, with a wrong backend/device pairing reported as a ConfigError."""
    if args.backend == "warp" and args.device is not None:
        from colloc.tracker.warp import available_devices

        devices = available_devices()
        if args.device not in devices:
            raise ConfigError(f"--device {args.device}: not available here (Warp sees: "
                              f"{', '.join(devices)})")
    try:
        return factory(pairs, particles=args.particles, backend=args.backend,
                       device=args.device, seed=args.seed, colours=colours)
    except ValueError as exc:
        raise ConfigError(f"--backend {args.backend} --device {args.device}: {exc}") from exc


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from colloc.tracker.facade import Tracker, parse_pair

    pairs = [parse_pair(p) for p in (args.pair or ["green/red"])]
    colours = parse_colours(args.colour)
    for name in ("frames", "particles", "max_frames"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.demo:
        _check_folder(args.demo, "--demo")
        return make_demo(args.demo, args.frames, seed=args.seed, pair=pairs[0], colours=colours)
    if args.source is None:
        _parser().error("give a SOURCE (video file or camera index) or --demo OUT.avi")
    if args.save_frame:
        _check_folder(args.save_frame, "--save-frame")
    tracker = _tracker(Tracker, pairs, args, colours=colours)
    truth = load_truth(args.truth) if args.truth else None
    cap = open_source(args.source)
    per_pair: list[list[dict]] = [[] for _ in pairs]
    frames, t0, last = 0, time.perf_counter(), None
    stopped = False
    try:
        while args.max_frames is None or frames < args.max_frames:
            ok, frame = cap.read()
            if not ok:
                break
            last = frame
            for k, det in enumerate(tracker.step(frame)):
                row = {"frame": frames, "pair": f"{det.pair[0]}/{det.pair[1]}",
                       "detected": det.detected, "u": round(det.u, 2), "v": round(det.v, 2),
                       "spread_px": round(det.spread_px, 2), "scale_px": round(det.scale_px, 2)}
                per_pair[k].append(row)
                if args.jsonl:
                    sys.stdout.write(json.dumps(row) + "\n")
            frames += 1
    except KeyboardInterrupt:  # a camera never ends: Ctrl-C stops it, the summary still prints
        stopped = True
    finally:
        cap.release()
    if frames == 0:
        raise CameraError(f"no frames could be read from {args.source!r}")
    if args.save_frame and not cv2.imwrite(args.save_frame, last):
        raise CameraError(f"cannot write {args.save_frame!r}")
    if not args.jsonl:
        print(_summary(pairs, per_pair, elapsed_s=time.perf_counter() - t0, frames=frames,
                       truth=truth))
    return 130 if stopped else 0


if __name__ == "__main__":
    sys.exit(main())
