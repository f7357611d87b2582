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
from dataclasses import dataclass

import numpy as np

from colloc.base.errors import ConfigError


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
        raise ConfigError(f"targets must be 1..{len(_PAIRS)}")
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


@dataclass(frozen=True)
class UnitBenchOptions:
    """What ``run`` measures and for how long.

    frames : timed frames, after ``warmup`` untimed ones
    targets : peers the unit measures (the first ``targets`` of the scenario's other units)
    particles, backend, seed : the tracker's (one batched tracker for every target)
    scenario : a scenario name or file; None: a ring of ``targets`` peers around unit 1
        (``ring_scenario``)
    unit_id : the unit that runs the loop
    lidar_acquisition_ms : > 0: measure through the LidarLite driver on the fake bus with this
        acquisition time (0: the simulated lidar, instant)
    """

    frames: int = 900
    targets: int = 8
    particles: int = 4096
    backend: str = "c"
    scenario: str | None = None
    unit_id: int = 1
    seed: int = 0
    warmup: int = 10
    lidar_acquisition_ms: float = 0.0

    def __post_init__(self):
        if self.frames < 1 or self.warmup < 0:
            raise ConfigError(f"frames must be >= 1 and warmup >= 0, got {self.frames} and "
                             f"{self.warmup}")


def _unit_under_test(opts: UnitBenchOptions):
    """(controller with a timed camera, its stepped clock, the scenario) for ``opts``."""
    import tempfile

    from colloc.sim import scenario as scenario_mod
    from colloc.sim.sensors import SimClock
    from colloc.unit.runtime import build_sim_unit, build_tracker

    scenario = opts.scenario
    if scenario is None:
        tmp = tempfile.mkdtemp(prefix="colloc-unitbench-")
        scenario = ring_scenario(f"{tmp}/ring.toml", opts.targets)
    scn = scenario_mod.load(scenario)
    peer_ids = [u.id for u in scn.units if u.id != opts.unit_id][:opts.targets]
    if len(peer_ids) < opts.targets:
        raise ConfigError(f"scenario {scenario!r} has only {len(peer_ids)} peers for unit "
                         f"{opts.unit_id}")
    pairs = [(scn.unit(i).top, scn.unit(i).bottom) for i in peer_ids]
    tracker = build_tracker(pairs, opts.particles, backend=opts.backend, seed=opts.seed)
    controller, clock = build_sim_unit(scenario, opts.unit_id, opts.seed, clock=SimClock(),
                                       tracker=tracker, targets=peer_ids)
    if opts.lidar_acquisition_ms > 0:
        controller.lidar = lidar_over_fake_bus(controller.lidar,
                                               opts.lidar_acquisition_ms / 1e3)
    controller.camera = _TimedCamera(controller.camera)
    return controller, clock, scn


def run(options: UnitBenchOptions | None = None) -> dict:
    """Run the loop for ``options.frames`` frames and return the figures (see module
    docstring)."""
    opts = UnitBenchOptions() if options is None else options
    controller, clock, scn = _unit_under_test(opts)
    camera = controller.camera
    dt_s = 1.0 / scn.camera.fps
    for _ in range(opts.warmup):
        controller.step()
        clock.advance(dt_s)
    camera.read_s = 0.0
    latencies_ms = []
    t_start = time.perf_counter()
    for _ in range(opts.frames):
        for obs in controller.step():
            done = time.perf_counter()
            latencies_ms.append((done - camera.delivered[obs.t_capture_us]) * 1e3)
        camera.delivered.clear()
        clock.advance(dt_s)
    wall_s = time.perf_counter() - t_start
    unit_s = wall_s - camera.read_s
    lat = np.array(latencies_ms) if latencies_ms else np.array([np.nan])
    frames = opts.frames
    return {
        "frames": frames, "targets": opts.targets, "particles": opts.particles,
        "backend": opts.backend, "lidar_acquisition_ms": opts.lidar_acquisition_ms,
        "image": f"{scn.camera.width_px}x{scn.camera.height_px}",
        "loop_fps": frames / wall_s, "unit_fps": frames / unit_s,
        "render_ms_per_frame": camera.read_s / frames * 1e3,
        "unit_ms_per_frame": unit_s / frames * 1e3,
        "observations": len(latencies_ms),
        "latency_median_ms": float(np.median(lat)), "latency_p99_ms": float(np.percentile(lat, 99)),
        "counters": {k: v for k, v in controller.counters.items() if v},
    }


def parse(argv: list[str] | None = None) -> tuple[UnitBenchOptions, argparse.Namespace]:
    """The options of ``colloc bench unit``, checked (ConfigError) before anything runs."""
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
    return UnitBenchOptions(frames=args.frames, targets=args.targets, particles=args.particles,
                            backend=args.backend, scenario=args.scenario,
                            lidar_acquisition_ms=args.lidar_acquisition_ms), args


def main(argv: list[str] | None = None) -> int:
    return report(*parse(argv))


def report(opts: UnitBenchOptions, args: argparse.Namespace) -> int:
    """Run the unit loop and print its table (or, with --json, one JSON object)."""
    result = run(opts)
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
