"""``colloc bench tracker``: the tracker's ratio table, every row measured in this one run.

Rows: C vs the NumPy reference at N = 4096, ns per particle per frame at N = 65536 (landmark
present and absent), one pair at N = 4096 vs OpenCV's full-frame detector (cvtColor + two
inRange + a transition search) on 640x480, and cost vs frame size; a Warp-cpu column when
colloc.tracker.warp imports. Per-frame wall times, one thread: the best of five medians (for
N = 65536 also one after each section of the run: a shared host's slow phases last seconds).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import replace

import cv2
import numpy as np

from colloc.bench.testvideo import TestVideo
from colloc.tracker.colours import NAMED, build_lut
from colloc.tracker.params import PFParams

SIZES = ((320, 240), (640, 480), (1280, 960), (1920, 1080))


def scene(size=(640, 480), present: bool = True, frame_index: int = 40):
    """A rendered test frame (green-over-red cylinder on a photograph) and its LUT."""
    video = TestVideo(120, seed=0)
    i = frame_index
    while video.truth(i).visible != present:
        i += 1
    frame, _ = video.frame(i)
    if tuple(size) != video.size:
        frame = cv2.resize(frame, tuple(size), interpolation=cv2.INTER_LINEAR)
    return frame, build_lut([NAMED["green"], NAMED["red"]])


class OpenCvDetector:
    """Full-frame baseline: HSV conversion, two inRange masks, transition search.

    The transition search keeps pixels whose pixel ``gap`` rows above is top-coloured and
    ``gap`` rows below is bottom-coloured, and returns their centroid (or None).
    """

    def __init__(self, top=NAMED["green"], bottom=NAMED["red"], gap: int = 4):
        self.gap = gap
        self.top = self._bounds(top)
        self.bottom = self._bounds(bottom)

    @staticmethod
    def _bounds(r):
        if r.h_lo <= r.h_hi:
            return [(np.array([r.h_lo, r.s_lo, r.v_lo], np.uint8),
                     np.array([r.h_hi, r.s_hi, r.v_hi], np.uint8))]
        return [(np.array([r.h_lo, r.s_lo, r.v_lo], np.uint8),
                 np.array([179, r.s_hi, r.v_hi], np.uint8)),
                (np.array([0, r.s_lo, r.v_lo], np.uint8),
                 np.array([r.h_hi, r.s_hi, r.v_hi], np.uint8))]

    @staticmethod
    def _mask(hsv, bounds):
        m = cv2.inRange(hsv, *bounds[0])
        for lo, hi in bounds[1:]:
            m = cv2.bitwise_or(m, cv2.inRange(hsv, lo, hi))
        return m

    def __call__(self, frame):
        hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
        top, bottom = self._mask(hsv, self.top), self._mask(hsv, self.bottom)
        g = self.gap
        both = cv2.bitwise_and(top[:-2 * g], bottom[2 * g:])
        m = cv2.moments(both, binaryImage=True)
        if m["m00"] == 0:
            return None
        return m["m10"] / m["m00"], m["m01"] / m["m00"] + g


def median_step_s(step, min_time_s: float, *, min_reps: int = 5, max_reps: int = 2000,
                  rounds: int = 5) -> float:
    """Wall time of ``step()``: the lowest of ``rounds`` medians (after 3 warm-up calls).

    The best of several medians keeps a burst of load from other processes on a shared
    machine out of the figure, while each median still ignores single outliers.
    """
    for _ in range(3):
        step()
    best = float("inf")
    for _ in range(rounds):
        times = []
        t_end = time.perf_counter() + min_time_s / rounds
        while len(times) < min_reps or (time.perf_counter() < t_end and len(times) < max_reps):
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
        best = min(best, statistics.median(times))
    return best


def interleaved_ratio(step_num, step_den, min_time_s: float, *, round_s: float = 0.04) -> float:
    """time(step_num) / time(step_den), measured in short alternating rounds (a median of each
    per round, after warm-up calls) and the median of the per-round ratios taken: a slow phase
    of a shared machine (they last seconds) then slows both sides of a ratio alike."""
    ratios = []
    for _ in range(max(7, round(min_time_s / round_s))):
        num = median_step_s(step_num, round_s / 2, min_reps=3, rounds=1)
        den = median_step_s(step_den, round_s / 2, min_reps=3, rounds=1)
        ratios.append(num / den)
    return statistics.median(ratios)


def backend_stepper(kind: str, particles: int, frame, lut, *, targets: int = 1, warm: int = 20,
                    device=None, params: PFParams | None = None):
    """A zero-argument step() on a backend locked onto ``frame`` by ``warm`` frames."""
    params = PFParams.for_particles(particles) if params is None else params
    if kind == "c":
        from colloc.tracker.native import NativeBackend as cls
    elif kind == "numpy":
        from colloc.tracker.reference import NumpyBackend as cls
    else:
        from colloc.tracker.warp import WarpBackend as cls
    backend = cls(targets, particles, seed=1, params=params, device=device)
    backend.init(frame.shape[1], frame.shape[0])
    top = np.ones(targets, np.uint16)
    bottom = np.full(targets, 2, np.uint16)
    for arr in (lut, top, bottom):
        arr.flags.writeable = False  # as the Tracker does: fixed per configuration
    counter = [0]

    def step():
        backend.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=counter[0])
        counter[0] += 1

    for _ in range(warm):
        step()
    return step


def _simd(enable: int) -> int:
    from colloc.tracker._colloc_pf import lib

    return lib.colloc_pf_simd(enable)


def _classmap(enable: int) -> int:
    from colloc.tracker._colloc_pf import lib

    return lib.colloc_pf_classmap(enable)


def measure(min_time_s: float = 0.6, warp: bool = True) -> dict:
    """Every figure of the table, in one run (seconds per frame unless named otherwise)."""
    frame, lut = scene()
    absent, _ = scene(present=False)
    r: dict = {"simd": _simd(-1)}
    # The N = 65536 target row also takes a median at each section of the run: the shared
    # host's slow phases last seconds, longer than one figure's rounds, and only ever slow it.
    c65536 = backend_stepper("c", 65536, frame, lut)
    spread: list[float] = []

    def sample_65536():
        spread.append(median_step_s(c65536, min_time_s / 5, rounds=1))

    for n in (1024, 4096, 16384, 65536):
        r[f"c_{n}"] = median_step_s(backend_stepper("c", n, frame, lut), min_time_s)
    sample_65536()
    r["c_65536_absent"] = median_step_s(backend_stepper("c", 65536, absent, lut), min_time_s)
    # the global search of a lost target: the same lost step with it off, in alternating rounds
    no_search = replace(PFParams.for_particles(4096), search_fraction=0.0)
    r["c_4096_absent"] = median_step_s(backend_stepper("c", 4096, absent, lut), min_time_s)
    r["search_per_no_search_4096"] = interleaved_ratio(
        backend_stepper("c", 4096, absent, lut),
        backend_stepper("c", 4096, absent, lut, params=no_search), 2 * min_time_s)
    had = _simd(-1)
    _simd(0)
    try:
        r["c_portable_65536"] = median_step_s(backend_stepper("c", 65536, frame, lut),
                                              min_time_s)
        r["c_portable_4096"] = median_step_s(backend_stepper("c", 4096, frame, lut), min_time_s)
    finally:
        _simd(had)
    sample_65536()
    had_map = _classmap(-1)
    _classmap(0)
    try:
        r["c_direct_65536"] = median_step_s(backend_stepper("c", 65536, frame, lut), min_time_s)
        r["c_direct_4096"] = median_step_s(backend_stepper("c", 4096, frame, lut), min_time_s)
    finally:
        _classmap(had_map)
    sample_65536()
    r["c_4096_T4"] = median_step_s(backend_stepper("c", 4096, frame, lut, targets=4),
                                   min_time_s)
    r["numpy_4096"] = median_step_s(backend_stepper("numpy", 4096, frame, lut, warm=5),
                                    min_time_s, max_reps=60)
    det = OpenCvDetector()
    c4096 = backend_stepper("c", 4096, frame, lut)
    r["numpy_per_c_4096"] = interleaved_ratio(
        backend_stepper("numpy", 4096, frame, lut, warm=5), c4096, 2 * min_time_s)
    r["c_per_opencv_4096"] = interleaved_ratio(c4096, lambda: det(frame), 2 * min_time_s)
    sample_65536()
    for w, h in SIZES:
        f, _ = scene((w, h))
        r[f"opencv_{w}x{h}"] = median_step_s(lambda f=f: det(f), min_time_s)
        r[f"c4096_{w}x{h}"] = median_step_s(backend_stepper("c", 4096, f, lut), min_time_s)
    sample_65536()
    r["c_65536_spread"] = min(spread)
    r["c_65536"] = min(r["c_65536"], r["c_65536_spread"])
    r["warp_cpu"] = {}
    if warp:
        try:
            for n in (4096, 65536):
                r["warp_cpu"][n] = median_step_s(
                    backend_stepper("warp", n, frame, lut, device="cpu"), min_time_s)
        except Exception as exc:  # warp absent or without a CPU device: the column says so
            r["warp_cpu_error"] = f"{type(exc).__name__}: {exc}"
    return r


def format_table(r: dict) -> str:
    ns = {n: r[f"c_{n}"] / n * 1e9 for n in (1024, 4096, 16384, 65536)}
    lines = [f"colloc tracker benchmark (one thread, best of 5 medians; CPU {_cpu_name()}; "
             f"C pixel tests {('portable', 'AVX2', 'AVX-512F')[r['simd']]})", ""]
    wc = r.get("warp_cpu", {})

    def warp_col(n):
        return f"{wc[n] * 1e3:10.3f}" if n in wc else f"{'-':>10}"

    lines.append(f"{'N (T=1, 640x480, present)':<30}{'C ms':>10}{'ns/part':>10}"
                 f"{'Mpart/s':>10}{'Warp-cpu ms':>12}")
    for n in (1024, 4096, 16384, 65536):
        lines.append(f"{n:<30}{r[f'c_{n}'] * 1e3:10.3f}{ns[n]:10.2f}"
                     f"{n / r[f'c_{n}'] / 1e6:10.1f}  {warp_col(n)}")
    if "warp_cpu_error" in r:
        lines.append(f"  (Warp-cpu column empty: {r['warp_cpu_error']})")
    lines.append("")
    ratio = r["numpy_per_c_4096"]
    cv = r["opencv_640x480"]
    rows = [
        ("C vs NumPy throughput, N=4096 (*)", f"{ratio:.1f}x", ">= 60x", ratio >= 60),
        ("C ns/particle/frame, N=65536 (+)", f"{ns[65536]:.2f}", "<= 12", ns[65536] <= 12),
        ("  same, landmark absent (lost)", f"{r['c_65536_absent'] / 65536 * 1e9:.2f}", "", None),
        ("C lost ns/particle, N=4096", f"{r['c_4096_absent'] / 4096 * 1e9:.2f}", "", None),
        ("  search on / off, lost, N=4096 (*)", f"{r['search_per_no_search_4096']:.2f}", "", None),
        ("  same, portable C (no SIMD)", f"{r['c_portable_65536'] / 65536 * 1e9:.2f}", "", None),
        ("  same, class map off (direct tests)", f"{r['c_direct_65536'] / 65536 * 1e9:.2f}", "",
         None),
        ("C vs NumPy, N=4096, class map off", f"{r['numpy_4096'] / r['c_direct_4096']:.1f}x", "",
         None),
        ("C N=4096 / OpenCV full frame 640x480 (*)", f"{r['c_per_opencv_4096']:.3f}", "<= 0.1",
         r["c_per_opencv_4096"] <= 0.1),
        ("  portable C N=4096 / OpenCV", f"{r['c_portable_4096'] / cv:.3f}", "", None),
        ("C T=4 pairs x 4096 / T=1", f"{r['c_4096_T4'] / r['c_4096']:.2f}", "~4", None),
        ("NumPy ms/frame, N=4096", f"{r['numpy_4096'] * 1e3:.2f}", "", None),
        ("OpenCV detector ms/frame, 640x480", f"{cv * 1e3:.3f}", "", None),
    ]
    lines.append(f"{'ratio':<40}{'measured':>10}{'target':>10}{'':>6}")
    for name, value, target, ok in rows:
        flag = "" if ok is None else ("ok" if ok else "MISS")
        lines.append(f"{name:<40}{value:>10}{target:>10}{flag:>6}")
    lines.append("(*) and the C/OpenCV target row: both sides timed in alternating rounds, the "
                 "median of the per-round ratios")
    lines.append("(+) and the table's N=65536 row: the best of its medians, one more taken after "
                 "each section of the run (a shared host's slow phases last seconds)")
    lines.append("")
    lines.append(f"{'frame size':<14}{'C N=4096 ms':>12}{'OpenCV ms':>11}{'C/OpenCV':>10}")
    base = r["c4096_640x480"]
    for w, h in SIZES:
        c, o = r[f"c4096_{w}x{h}"], r[f"opencv_{w}x{h}"]
        lines.append(f"{f'{w}x{h}':<14}{c * 1e3:12.3f}{o * 1e3:11.3f}{c / o:10.3f}"
                     f"   (C vs 640x480: {c / base:.2f}x)")
    return "\n".join(lines)


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return os.uname().machine


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="colloc bench tracker", description=__doc__.splitlines()[0])
    p.add_argument("--min-time", type=float, default=0.6, help="seconds timed per figure")
    p.add_argument("--no-warp", action="store_true", help="leave out the Warp-cpu column")
    p.add_argument("--save-scene", metavar="FILE",
                   help="write the 640x480 scene frame and its LUT, raw, for the C A/B harness "
                        "(make -C native ab SCENE=FILE), and exit")
    args = p.parse_args(argv)
    if args.save_scene:
        frame, lut = scene()
        with open(args.save_scene, "wb") as fh:
            fh.write(np.ascontiguousarray(frame).tobytes() + lut.astype("=u2").tobytes())
        return 0
    cv2.setNumThreads(1)  # one thread, like the C kernel
    print(format_table(measure(args.min_time, warp=not args.no_warp)))
    return 0
