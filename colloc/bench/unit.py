"""``colloc bench unit``: the unit loop's frame rate and capture-to-observation latency.

One unit at the centre of a ring of 8 peers (2.5-4 m away) measures them with one batched
tracker (8 targets x 4096 particles, C backend) on the simulator's camera, lidar and servo, in
stepped simulated time.
Reported, in wall time on this machine:

- loop fps: frames per second of the whole loop, the simulator's rendering included;
- unit fps: the same without the time spent rendering (on hardware the camera delivers frames);
- latency: from the frame's delivery by the camera to the observation leaving ``step()``
  (median and p99 over every observation).

The simulated lidar answers at once; ``--lidar-acquisition-ms`` puts the real LidarLite driver
on the register-level fake bus in between (transactions, busy polling, acquisition time), as a
real LIDAR-Lite adds its acquisition time to the latency of each measured frame.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


class _TimedCamera:
    """Wraps a FrameSource: wall time spent reading and the moment each frame was delivered."""

    def __init__(self, camera):
        self.camera = camera
        self.read_s = 0.0
        self.delivered = {}  # t_capture_us -> perf_counter at delivery

    def read(self):
        t0 = time.perf_counter()
        frame = self.camera.read()
        t1 = time.perf_counter()
        self.read_s += t1 - t0
        self.delivered[frame.t_capture_us] = t1
        return frame

    def close(self):
        self.camera.close()


_PAIRS = [("blue", "yellow"), ("magenta", "green"), ("red", "blue"), ("yellow", "magenta"),
          ("green", "blue"), ("red", "yellow"), ("blue", "red"), ("yellow", "green"),
          ("magenta", "blue"), ("cyan", "red"), ("orange", "blue"), ("cyan", "magenta")]


def ring_scenario(path, targets: int = 8, radius_m: float = 2.5, moving: bool = True) -> str:
    """Write a bench scenario: unit 1 at the centre, ``targets`` peers around it 2.5-4 m away
    (static, or on random waypoints), and return its path."""
    if not 1 <= targets <= len(_PAIRS):
        raise ValueError(f"targets must be 1..{len(_PAIRS)}")
    lines = ['name = "unit-bench"', "duration_s = 600.0", "[area]", "x_m = [-6.0, 6.0]",
             "y_m = [-6.0, 6.0]", "[lidar]", "samples = 1",
             '[[unit]]', "id = 1", 'top = "green"', 'bottom = "red"',
             'trajectory = { kind = "static", pose = [0.0, 0.0, 0.0] }']
    for k in range(targets):
        a = 2 * 3.141592653589793 * k / targets
        r = radius_m + 1.5 * k / max(1, targets - 1)
        x, y = r * np.cos(a), r * np.sin(a)
        top, bottom = _PAIRS[k]
        lines += ["[[unit]]", f"id = {k + 2}", f'top = "{top}"', f'bottom = "{bottom}"',
                  f'trajectory = {{ kind = "static", pose = [{x:.3f}, {y:.3f}, 0.0] }}']
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return str(path)


def lidar_over_fake_bus(sim_lidar, acquisition_s: float):
    """The real LidarLite driver on the register-level fake bus, fed by the simulated lidar:
    I2C transactions, busy polling and the acquisition time as on hardware."""
    from colloc.base.errors import MeasurementError
    from colloc.drivers.fake_bus import FakeLidarBus
    from colloc.drivers.lidar_lite import LidarLite

    def range_fn(t_s):
        try:
            return sim_lidar.read().range_m
        except MeasurementError:
            return None  # no return: the fake sets INVALID_SIGNAL

    return LidarLite(FakeLidarBus(range_fn, acquisition_s=acquisition_s), bias_every=100)


def run(frames: int = 900, targets: int = 8, particles: int = 4096, backend: str = "c",
        scenario: str | None = None, unit_id: int = 1, seed: int = 0, warmup: int = 10,
        lidar_acquisition_ms: float = 0.0) -> dict:
    """Run the loop for ``frames`` frames and return the figures (see module docstring).
    ``scenario`` None: a ring of ``targets`` peers around unit 1 (``ring_scenario``).
    ``lidar_acquisition_ms`` > 0: measure through the LidarLite driver on the fake bus."""
    import tempfile

    from colloc.sim import scenario as scenario_mod
    from colloc.unit.runtime import build_sim_unit, build_tracker

    if scenario is None:
        tmp = tempfile.mkdtemp(prefix="colloc-unitbench-")
        scenario = ring_scenario(f"{tmp}/ring.toml", targets)
    scn = scenario_mod.load(scenario)
    peer_ids = [u.id for u in scn.units if u.id != unit_id][:targets]
    if len(peer_ids) < targets:
        raise ValueError(f"scenario {scenario!r} has only {len(peer_ids)} peers for unit "
                         f"{unit_id}")
    pairs = [(scn.unit(i).top, scn.unit(i).bottom) for i in peer_ids]
    tracker = build_tracker(pairs, particles, backend, seed)
    controller, clock = build_sim_unit(scenario, unit_id, seed, stepped=True, tracker=tracker,
                                       targets=peer_ids)
    if lidar_acquisition_ms > 0:
        controller.lidar = lidar_over_fake_bus(controller.lidar, lidar_acquisition_ms / 1e3)
    camera = _TimedCamera(controller.camera)
    controller.camera = camera
    dt_s = 1.0 / scn.camera.fps
    for _ in range(warmup):
        controller.step()
        clock.advance(dt_s)
    camera.read_s = 0.0
    latencies_ms = []
    t_start = time.perf_counter()
    for _ in range(frames):
        for obs in controller.step():
            done = time.perf_counter()
            latencies_ms.append((done - camera.delivered[obs.t_capture_us]) * 1e3)
        camera.delivered.clear()
        clock.advance(dt_s)
    wall_s = time.perf_counter() - t_start
    unit_s = wall_s - camera.read_s
    lat = np.array(latencies_ms) if latencies_ms else np.array([np.nan])
    return {
        "frames": frames, "targets": targets, "particles": particles, "backend": backend,
        "lidar_acquisition_ms": lidar_acquisition_ms,
        "image": f"{scn.camera.width_px}x{scn.camera.height_px}",
        "loop_fps": frames / wall_s, "unit_fps": frames / unit_s,
        "render_ms_per_frame": camera.read_s / frames * 1e3,
        "unit_ms_per_frame": unit_s / frames * 1e3,
        "observations": len(latencies_ms),
        "latency_median_ms": float(np.median(lat)), "latency_p99_ms": float(np.percentile(lat, 99)),
        "counters": {k: v for k, v in controller.counters.items() if v},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="colloc bench unit", description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=900)
    parser.add_argument("--targets", type=int, default=8)
    parser.add_argument("--particles", type=int, default=4096)
    parser.add_argument("--backend", default="c", choices=("c", "numpy"))
    parser.add_argument("--scenario", default=None,
                        help="scenario name or file (default: a ring of peers around unit 1)")
    parser.add_argument("--lidar-acquisition-ms", type=float, default=0.0,
                        help="measure through the LidarLite driver on the fake I2C bus with "
                             "this acquisition time (0 = the simulated lidar, instant)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    result = run(args.frames, args.targets, args.particles, args.backend, args.scenario,
                 lidar_acquisition_ms=args.lidar_acquisition_ms)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"unit loop, {result['targets']} targets x {result['particles']} particles, "
          f"{result['backend']} backend, {result['image']} frames, {result['frames']} frames, "
          + (f"LidarLite on the fake bus ({args.lidar_acquisition_ms:g} ms acquisition)"
             if args.lidar_acquisition_ms > 0 else "simulated lidar"))
    rows = [("loop fps (with rendering)", f"{result['loop_fps']:.1f}"),
            ("unit fps (without rendering)", f"{result['unit_fps']:.1f}"),
            ("render ms/frame", f"{result['render_ms_per_frame']:.2f}"),
            ("unit ms/frame", f"{result['unit_ms_per_frame']:.2f}"),
            ("observations", str(result["observations"])),
            ("capture->observation median ms", f"{result['latency_median_ms']:.2f}"),
            ("capture->observation p99 ms", f"{result['latency_p99_ms']:.2f}")]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {v:>10}")
    print(f"  counters: {result['counters']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
