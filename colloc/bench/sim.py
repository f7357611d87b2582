"""``colloc bench unit``: the simulator's own costs, then the unit loop's table (colloc.bench.unit).

Rows: rendering a 640x480 frame with 8 landmarks in view (the unit loop renders one per frame:
>= 100 frames/s leaves room for the 30 fps loop), a world pose query, and the oracle swarm
(8 units, FusionEngine) in sim seconds per wall second.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from colloc.sim.scenario import parse


def _ring(n: int = 8, radius_m: float = 3.0):
    units = [{"id": 1, "top": "green", "bottom": "red",
              "trajectory": {"kind": "static", "pose": [0.0, 0.0, 0.0]}}]
    names = ["red", "orange", "yellow", "green", "cyan", "blue", "purple", "magenta"]
    for k in range(n):
        a = -0.45 + 0.9 * k / max(1, n - 1)  # spread over the field of view
        units.append({"id": k + 2, "top": names[k % 8], "bottom": names[(k + 3) % 8],
                      "trajectory": {"kind": "waypoints", "speed_mps": 0.2,
                                     "start": [radius_m * math.cos(a), radius_m * math.sin(a),
                                               0.0]}})
    return parse({"name": "bench-ring", "area": {"x_m": [-6.0, 6.0], "y_m": [-6.0, 6.0]},
                  "unit": units}, Path("<bench ring>"))


def _rate(fn, seconds: float) -> tuple[float, int]:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn(n)
        n += 1
    return n / (time.perf_counter() - t0), n


def sim_rows(seconds: float = 2.0, seed: int = 0) -> list[tuple[str, float, str]]:
    from colloc.experiments.dynamic import SwarmOptions, run_swarm
    from colloc.sim.render import Renderer
    from colloc.sim.scenario import load
    from colloc.sim.world import World

    sc = _ring()
    world = World(sc, seed)
    r = Renderer(sc.camera, sc.landmark, {u.id: (u.top, u.bottom) for u in sc.units}, seed=seed)
    rng = np.random.default_rng(seed)
    fps, _ = _rate(lambda i: r.render(world, 1, 0.0, t_s=i / 30.0, rng=rng), seconds)
    poses, _ = _rate(lambda i: world.pose(2 + i % 8, i * 0.01), seconds / 2)
    t0 = time.perf_counter()
    res = run_swarm(load("swarm"), SwarmOptions(seed=seed, units_n=8, duration_s=30.0))
    wall = time.perf_counter() - t0
    return [("render 640x480, 8 landmarks", fps, "frames/s"),
            ("world pose query (waypoints)", poses, "poses/s"),
            ("oracle swarm, 8 units + FusionEngine", res["duration_s"] / wall,
             "sim s / wall s")]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="colloc bench unit", description=__doc__)
    p.add_argument("--seconds", type=float, default=2.0, help="per timed row")
    p.add_argument("--sim-only", action="store_true", help="skip the unit-loop table")
    args, rest = p.parse_known_args(argv or [])
    from colloc.bench import unit as unitbench

    unit_args = None if args.sim_only else unitbench.parse(rest)  # a bad flag fails at once
    print(f"{'simulator':<40} {'rate':>12}  unit")
    for name, value, unit in sim_rows(args.seconds):
        print(f"{name:<40} {value:>12.1f}  {unit}")
    if args.sim_only:
        return 0
    print()
    return unitbench.report(*unit_args)
