"""pytest-benchmark of the simulator's per-frame costs: rendering and world queries.

The unit loop renders one 640x480 frame per step; >= 100 frames/s leaves room for the 30 fps
loop (tracker and controller included). The table is ``colloc bench unit``.
"""

from __future__ import annotations

import numpy as np
import pytest

from colloc.bench.sim import _ring
from colloc.sim.render import Renderer
from colloc.sim.world import World


@pytest.fixture(scope="module")
def scene():
    sc = _ring(8)
    world = World(sc, 0)
    r = Renderer(sc.camera, sc.landmark, {u.id: (u.top, u.bottom) for u in sc.units}, seed=0)
    return world, r


def test_bench_render_640x480_8_landmarks(benchmark, scene):
    world, r = scene
    rng = np.random.default_rng(0)
    t = iter(np.arange(0, 1e6, 1 / 30))
    img = benchmark(lambda: r.render(world, 1, 0.0, t_s=next(t), rng=rng))
    assert img.shape == (480, 640, 3)
    assert benchmark.stats.stats.median < 0.010, "rendering below 100 frames/s"


def test_bench_world_pose(benchmark, scene):
    world, _ = scene
    t = iter(np.arange(0, 1e6, 0.01))
    pose = benchmark(lambda: world.pose(5, next(t)))
    assert np.isfinite(pose.x_m)
