"""pytest-benchmark of the Warp tracker step (runs on "cpu" here; on every Warp device present)."""

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("warp")
sys.path.insert(0, str(Path(__file__).resolve().parent))

from warp_table import scene  # noqa: E402

from colloc.tracker.warp import WarpBackend, available_devices  # noqa: E402


@pytest.fixture(scope="module")
def frame_lut():
    return scene()


@pytest.mark.parametrize("device", available_devices())
@pytest.mark.parametrize("particles", [4096, 65536])
def test_bench_warp_step(benchmark, frame_lut, device, particles):
    frame, lut, top, bottom = frame_lut
    backend = WarpBackend(1, particles, seed=1, device=device)
    backend.init(frame.shape[1], frame.shape[0])
    top_m, bottom_m = np.array([top], np.uint16), np.array([bottom], np.uint16)
    counter = iter(range(1 << 30))
    det = benchmark(lambda: backend.step(frame, lut, top_mask=top_m, bottom_mask=bottom_m,
                                         frame_index=next(counter)))
    benchmark.extra_info["particle_updates_per_s"] = particles / benchmark.stats.stats.median
    assert det.shape == (1, 9) and np.isfinite(det).all()
