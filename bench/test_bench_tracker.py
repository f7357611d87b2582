"""pytest-benchmark of the tracker: C and NumPy steps at several N, and OpenCV's full-frame
detector on the same 640x480 frame. `colloc bench tracker` prints the ratio table."""

import cv2
import pytest

from colloc.bench.tracker import OpenCvDetector, backend_stepper, scene


@pytest.fixture(scope="module")
def frame_lut():
    cv2.setNumThreads(1)
    return scene()


@pytest.mark.parametrize("particles", [1024, 4096, 16384, 65536])
def test_bench_c_step(benchmark, frame_lut, particles):
    step = backend_stepper("c", particles, *frame_lut)
    benchmark(step)
    benchmark.extra_info["ns_per_particle"] = benchmark.stats.stats.median / particles * 1e9


@pytest.mark.parametrize("particles", [1024, 4096])
def test_bench_numpy_step(benchmark, frame_lut, particles):
    step = backend_stepper("numpy", particles, *frame_lut, warm=5)
    benchmark.pedantic(step, rounds=30, iterations=1, warmup_rounds=2)
    benchmark.extra_info["ns_per_particle"] = benchmark.stats.stats.median / particles * 1e9


def test_bench_c_four_pairs(benchmark, frame_lut):
    benchmark(backend_stepper("c", 4096, *frame_lut, targets=4))


@pytest.mark.parametrize("size", [(640, 480), (1920, 1080)])
def test_bench_opencv_full_frame(benchmark, size):
    frame, _ = scene(size)
    detector = OpenCvDetector()
    assert detector(frame) is not None  # the baseline does find the landmark
    benchmark(detector, frame)


@pytest.mark.parametrize("size", [(320, 240), (1920, 1080)])
def test_bench_c_frame_size(benchmark, size):
    frame, lut = scene(size)
    benchmark(backend_stepper("c", 4096, frame, lut))
