"""C vs Warp-cpu vs Warp-cuda tracker throughput: one table, naming the card.

    python3 bench/warp_table.py [--device cuda:0] [--particles 4096 65536 4194304] [--targets 1]

Every backend runs the same filter (docs/tracker-kernel.md) on the same 640x480 frame: a real
photograph (skimage astronaut) with a green-over-red cylinder drawn on it. Columns:
- ``step ms``: median wall time of ``backend.step(frame, ...)`` (host copy of the frame, upload,
  all stages, detections back to NumPy); ``G/s`` = T*N / step time (particle-updates per second).
- ``dev ms`` (CUDA): median per step of a batch of back-to-back replays of the captured graph
  (frame upload included), timed with CUDA events: the device's own throughput.
- ``graph`` says whether the step ran as one CUDA graph launch.
"""

import argparse
import os
import statistics
import sys
import time

import numpy as np

DEFAULT_PARTICLES = (1024, 4096, 65536, 1048576, 4194304, 8000000)


def scene(width: int = 640, height: int = 480):
    """(frame_bgr, lut, top_mask, bottom_mask): photograph + cylinder, and a green/red LUT.

    On a machine without OpenCV/scikit-image (a bare GPU box) the same arrays are read from the
    ``.npz`` named by ``$COLLOC_SCENE_NPZ`` (written here with ``--save-scene``).
    """
    path = os.environ.get("COLLOC_SCENE_NPZ")
    if path:
        z = np.load(path)
        return z["frame"], z["lut"], int(z["top"]), int(z["bottom"])
    import cv2
    from skimage import data

    frame = cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR), (width, height))
    cx, cy, half_w, half_h = width * 5 // 8, height // 2, 14, 40
    frame[cy - half_h:cy, cx - half_w:cx + half_w] = (40, 200, 40)  # green top
    frame[cy:cy + half_h, cx - half_w:cx + half_w] = (40, 40, 210)  # red bottom
    # LUT over 5-bit cell centres, classified in OpenCV HSV (H 0-179, red wraps around 0).
    idx = np.arange(1 << 15)
    bgr = np.stack([(idx >> 10) << 3, ((idx >> 5) & 31) << 3, (idx & 31) << 3], axis=1) + 4
    hsv = cv2.cvtColor(bgr.astype(np.uint8)[None], cv2.COLOR_BGR2HSV)[0].astype(int)
    h, s, v = hsv[:, 0], hsv[:, 1], hsv[:, 2]
    vivid = (s >= 100) & (v >= 80)
    lut = np.zeros(1 << 15, dtype=np.uint16)
    lut[vivid & (h >= 40) & (h <= 80)] |= 1  # green
    lut[vivid & ((h <= 10) | (h >= 170))] |= 2  # red
    return frame, lut, 1, 2


def _backend(kind: str, targets: int, particles: int, device: str | None, graph: bool | None,
             blocking=None, classify=None):
    if kind == "c":
        from colloc.tracker.native import NativeBackend

        return NativeBackend(targets, particles, seed=1)
    from colloc.tracker.warp import WarpBackend

    return WarpBackend(targets, particles, seed=1, device=device, graph=graph,
                       blocking=blocking, classify_frame=classify)


def _median_step(backend, frame, lut, top, bottom, min_time_s: float, max_reps: int):
    times, f = [], 0
    for _ in range(3):  # warm-up: module load, first-touch, caches
        backend.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
        f += 1
    start = time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < min_time_s and len(times) < max_reps):
        t0 = time.perf_counter()
        backend.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
        times.append(time.perf_counter() - t0)
        f += 1
    return statistics.median(times)


def _median_device(backend, batch: int = 20, batches: int = 7) -> float:
    """Median seconds per step of back-to-back graph replays, timed with CUDA events."""
    import warp as wp

    d = backend.device
    start, end = wp.Event(d, enable_timing=True), wp.Event(d, enable_timing=True)
    per_step = []
    for _ in range(batches):
        wp.record_event(start)
        for _ in range(batch):
            backend.launch()
        wp.record_event(end)
        wp.synchronize_event(end)
        per_step.append(wp.get_event_elapsed_time(start, end) / 1e3 / batch)
    return statistics.median(per_step)


def stage_profile(backend, reps: int = 20) -> dict[str, float]:
    """Median device milliseconds of each stage of eager (uncaptured) steps, from CUDA events."""
    import warp as wp

    per_stage: dict[str, list[float]] = {}
    for _ in range(reps):
        marks: list = []
        backend._stages(marks)
        wp.synchronize_event(marks[-1][1])
        for (_, e0), (name, e1) in zip(marks, marks[1:], strict=False):
            per_stage.setdefault(name, []).append(wp.get_event_elapsed_time(e0, e1))
    return {name: statistics.median(v) for name, v in per_stage.items()}


def copy_bandwidth_gbs(device: str, nbytes: int = 1 << 30) -> float:
    """Device-to-device copy rate (bytes read + written) of a large array: the memory ceiling."""
    import warp as wp

    a = wp.zeros(nbytes // 4, dtype=wp.float32, device=device)
    b = wp.zeros_like(a)
    wp.copy(b, a)
    start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
    times = []
    for _ in range(10):
        wp.record_event(start)
        wp.copy(b, a)
        wp.record_event(end)
        wp.synchronize_event(end)
        times.append(wp.get_event_elapsed_time(start, end) / 1e3)
    return 2 * nbytes / statistics.median(times) / 1e9


def run(configs, particles, targets: int, min_time_s: float, cpu_max: int,
        profile: bool = False):
    frame, lut, top_bit, bottom_bit = scene()
    top = np.full(targets, top_bit, np.uint16)
    bottom = np.full(targets, bottom_bit, np.uint16)
    rows = []
    for label, kind, device, graph, *blocking in configs:
        for n in particles:
            if (kind == "c" or device == "cpu") and n * targets > cpu_max:
                continue
            try:
                backend = _backend(kind, targets, n, device, graph, *blocking)
                backend.init(frame.shape[1], frame.shape[0])
            except Exception as exc:  # an absent backend or device leaves its rows out
                print(f"skip {label} N={n}: {type(exc).__name__}: {exc}", file=sys.stderr)
                continue
            max_reps = 200 if n * targets <= 1 << 20 else 30
            step_s = _median_step(backend, frame, lut, top, bottom, min_time_s, max_reps)
            dev_s = None
            if getattr(backend, "graph_enabled", False) and backend.device.is_cuda:
                dev_s = _median_device(backend)
                if profile:
                    stages = stage_profile(backend)
                    print(f"stages {label} T={targets} N={n} (eager, ms): " + ", ".join(
                        f"{k} {v:.4f}" for k, v in stages.items()), file=sys.stderr)
            rows.append((label, n, targets, step_s, dev_s,
                         bool(getattr(backend, "graph_enabled", False))))
            print(format_table(rows[-1:], "").splitlines()[-1], file=sys.stderr, flush=True)
            del backend
    return rows


def format_table(rows, title: str) -> str:
    head = (f"{'backend':<14}{'T':>3}{'N':>10}{'step ms':>11}{'G/s':>8}"
            f"{'dev ms':>10}{'dev G/s':>9}{'graph':>7}")
    lines = [title, head, "-" * len(head)]
    for label, n, t, step_s, dev_s, graph in rows:
        dev = f"{dev_s * 1e3:>10.4f}{t * n / dev_s / 1e9:>9.2f}" if dev_s else f"{'-':>10}{'-':>9}"
        lines.append(f"{label:<14}{t:>3}{n:>10}{step_s * 1e3:>11.4f}"
                     f"{t * n / step_s / 1e9:>8.3f}{dev}{'yes' if graph else 'no':>7}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None,
                        help="Warp GPU device (default cuda:0 when present; 'none' for CPU only)")
    parser.add_argument("--particles", type=int, nargs="+", default=list(DEFAULT_PARTICLES))
    parser.add_argument("--targets", type=int, default=1)
    parser.add_argument("--cpu-max", type=int, default=1 << 20,
                        help="largest T*N run on the CPU backends (C, Warp cpu)")
    parser.add_argument("--min-time", type=float, default=0.5, help="seconds timed per row")
    parser.add_argument("--no-c", action="store_true", help="leave out the C backend")
    parser.add_argument("--save-scene", metavar="NPZ", help="write the scene arrays and exit")
    parser.add_argument("--profile", action="store_true",
                        help="also print a per-stage device profile of each CUDA row")
    parser.add_argument("--blocking", nargs="*", default=[], metavar="THREADSxPER",
                        help="extra CUDA rows with these resampling blockings, e.g. 128x16")
    parser.add_argument("--gpu-only", action="store_true", help="leave out the CPU rows")
    parser.add_argument("--classify-rows", action="store_true",
                        help="extra CUDA rows with the frame classification forced on and off")
    args = parser.parse_args(argv)
    if args.save_scene:
        frame, lut, top, bottom = scene()
        np.savez_compressed(args.save_scene, frame=frame, lut=lut, top=top, bottom=bottom)
        return 0

    import warp as wp

    from colloc.tracker.warp import default_device

    gpu = default_device() if args.device is None else args.device
    gpu = None if gpu in ("none", "cpu") else gpu
    configs = []
    title = "colloc tracker throughput, 640x480 frame"
    if gpu is not None:
        configs += [(f"warp-{gpu}", "warp", gpu, True), (f"{gpu} nograph", "warp", gpu, False)]
        for spec in args.blocking:
            threads, per = (int(v) for v in spec.lower().split("x"))
            configs.append((f"{gpu} {spec}", "warp", gpu, True, (threads, per)))
        if args.classify_rows:
            configs += [(f"{gpu} cls", "warp", gpu, True, None, True),
                        (f"{gpu} nocls", "warp", gpu, True, None, False)]
        name = wp.get_device(gpu).name
        title += f"; GPU {name}, D2D copy {copy_bandwidth_gbs(gpu):.0f} GB/s (read+write)"
    if not args.gpu_only:
        if not args.no_c:
            configs.append(("c", "c", None, None))
        configs.append(("warp-cpu", "warp", "cpu", False))
    rows = run(configs, args.particles, args.targets, args.min_time, args.cpu_max,
               args.profile)
    print(format_table(rows, title))
    return 0


if __name__ == "__main__":
    sys.exit(main())
