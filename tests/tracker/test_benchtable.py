"""`colloc bench tracker` runs end to end (tiny timing budget; no timed assertions here)."""

from colloc.bench import tracker as benchtable


def test_bench_table_runs_and_has_every_row(capsys):
    r = benchtable.measure(min_time_s=0.001, warp=False)
    assert all(r[k] > 0 for k in ("c_4096", "c_65536", "numpy_4096", "opencv_640x480"))
    text = benchtable.format_table(r)
    for row in ("C vs NumPy throughput, N=4096", "C ns/particle/frame, N=65536",
                "C N=4096 / OpenCV full frame 640x480", "1920x1080",
                "search on / off, lost, N=4096"):
        assert row in text


def test_opencv_detector_finds_the_landmark():
    frame, _ = benchtable.scene()
    centre = benchtable.OpenCvDetector()(frame)
    assert centre is not None
    absent, _ = benchtable.scene(present=False)
    assert benchtable.OpenCvDetector()(absent) is None


def test_save_scene_writes_the_frame_then_the_lut(tmp_path):
    # the raw file `make -C native ab SCENE=` reads: 640x480 BGR bytes, then 32768 uint16
    import numpy as np

    path = tmp_path / "scene.raw"
    assert benchtable.main(["--save-scene", str(path)]) == 0
    raw = path.read_bytes()
    frame, lut = benchtable.scene()
    assert len(raw) == frame.size + 2 * lut.size == 640 * 480 * 3 + 65536
    assert raw[:frame.size] == frame.tobytes()
    np.testing.assert_array_equal(np.frombuffer(raw[frame.size:], dtype="=u2"), lut)
