"""pytest-benchmark of the unit loop: 8 targets x 4096 particles, C backend, simulated sensors.

A unit must keep up with its camera (30 frames/s), so a step must fit in a frame period; the
assertions check that on this machine. The benchmark times one
``UnitController.step()`` (frame read included: the simulator renders it); the table with the
capture-to-observation latency (median, p99) is ``colloc bench unit`` (colloc/bench/unit.py).
"""

from __future__ import annotations

import tempfile

import pytest

from colloc.bench.unit import _PAIRS, UnitBenchOptions, ring_scenario, run
from colloc.sim.sensors import SimClock
from colloc.unit.runtime import build_sim_unit, build_tracker

FRAME_S = 1 / 30


@pytest.fixture(scope="module")
def unit():
    path = ring_scenario(f"{tempfile.mkdtemp(prefix='colloc-bench-unit-')}/ring.toml", 8)
    tracker = build_tracker(_PAIRS[:8], 4096, backend="c", seed=0)
    controller, clock = build_sim_unit(path, 1, clock=SimClock(), tracker=tracker)
    return controller, clock


def test_bench_unit_step_8x4096(benchmark, unit):
    controller, clock = unit
    produced = []

    def one_frame():
        produced.extend(controller.step())
        clock.advance(FRAME_S)

    benchmark.pedantic(one_frame, rounds=600, iterations=1, warmup_rounds=10)
    benchmark.extra_info["observations"] = len(produced)
    benchmark.extra_info["counters"] = {k: v for k, v in controller.counters.items() if v}
    assert benchmark.stats.stats.median < FRAME_S, "the unit loop cannot keep up with 30 fps"
    assert produced, "the unit measured nothing in 20 s of simulated time"


@pytest.mark.parametrize("lidar_acquisition_ms", [0.0, 4.0])
def test_bench_unit_latency(benchmark, lidar_acquisition_ms):
    """0: the simulated lidar (instant); 4: the LidarLite driver on the fake I2C bus."""
    options = UnitBenchOptions(frames=900, lidar_acquisition_ms=lidar_acquisition_ms)
    result = benchmark.pedantic(run, args=(options,), rounds=1, iterations=1)
    benchmark.extra_info.update({k: v for k, v in result.items() if k != "counters"})
    assert result["loop_fps"] >= 30.0
    assert result["observations"] > 0
    assert result["latency_p99_ms"] < 1000 * FRAME_S
