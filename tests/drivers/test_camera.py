"""Frame sources on real OpenCV I/O: an MJPG file, an image folder, a renderer."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from colloc.base.errors import CameraError
from colloc.drivers.camera import (
    CaptureSettings,
    DeviceSource,
    EndOfStream,
    FrameMonitor,
    ImageFolderSource,
    SimulatedSource,
    VideoFileSource,
    open_device,
)
from colloc.drivers.interfaces import Frame, FrameSource

W, H = 160, 120


def _scene(k: int) -> np.ndarray:
    """A frame with a square whose position encodes k (so frames differ)."""
    image = np.full((H, W, 3), 40, np.uint8)
    x = 10 + 5 * k
    cv2.rectangle(image, (x, 40), (x + 20, 80), (0, 200, 0), -1)
    return image


@pytest.fixture
def mjpg_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H))
    assert writer.isOpened()
    for k in range(20):
        writer.write(_scene(k))
    writer.release()
    return path


def test_mjpg_file_frame_count_and_timestamps(mjpg_file):
    source = VideoFileSource(mjpg_file, t0_us=1_000_000)
    assert isinstance(source, FrameSource)
    assert source.frame_count == 20
    frames = []
    with pytest.raises(EndOfStream, match="20 frames"):
        while True:
            frames.append(source.read())
    assert len(frames) == 20
    assert [f.index for f in frames] == list(range(20))
    assert frames[1].t_capture_us - frames[0].t_capture_us == 40_000  # 25 fps
    assert frames[0].t_capture_us == 1_000_000
    assert frames[0].image_bgr.shape == (H, W, 3)
    # MJPG is lossy, but the green square is where it was drawn
    assert frames[3].image_bgr[60, 35, 1] > 150
    assert source.counters == {"frames": 20, "dropped": 0, "frozen": 0}
    source.close()
    with pytest.raises(CameraError):
        source.read()


def test_video_file_loops_when_asked(mjpg_file):
    source = VideoFileSource(mjpg_file, loop=True)
    frames = [source.read() for _ in range(45)]
    assert frames[-1].index == 44
    assert np.array_equal(frames[20].image_bgr, frames[0].image_bgr)


def test_missing_video_is_a_camera_error(tmp_path):
    with pytest.raises(CameraError, match="no such"):
        VideoFileSource(tmp_path / "none.avi")
    bogus = tmp_path / "bogus.avi"
    bogus.write_bytes(b"not a video at all")
    with pytest.raises(CameraError):
        VideoFileSource(bogus)


def test_image_folder_order_frozen_and_unreadable(tmp_path):
    cv2.imwrite(str(tmp_path / "000.png"), _scene(0))
    cv2.imwrite(str(tmp_path / "001.png"), _scene(1))
    cv2.imwrite(str(tmp_path / "002.png"), _scene(1))  # identical content: frozen
    (tmp_path / "003.png").write_bytes(b"broken")  # unreadable: dropped
    cv2.imwrite(str(tmp_path / "004.png"), _scene(2))
    (tmp_path / "notes.txt").write_text("ignored")
    source = ImageFolderSource(tmp_path, fps=10.0)
    frames = [source.read() for _ in range(4)]
    with pytest.raises(EndOfStream):
        source.read()
    assert [f.index for f in frames] == [0, 1, 2, 4]
    assert [f.t_capture_us for f in frames] == [0, 100_000, 200_000, 400_000]
    assert source.counters == {"frames": 4, "dropped": 1, "frozen": 1}
    assert [p.name for p in source.unreadable] == ["003.png"]


def test_empty_folder_is_a_camera_error(tmp_path):
    with pytest.raises(CameraError, match="no images"):
        ImageFolderSource(tmp_path)


def test_simulated_source_renders_at_clock_time_and_counts_drops_and_freezes():
    now = [0]
    seen = []

    def render(t_us):
        seen.append(t_us)
        k = len(seen)
        if k in (3, 4):
            return None  # renderer missed two frames
        return _scene(0 if k in (6, 7, 8) else k)  # frames 6..8 frozen

    source = SimulatedSource(render, fps=50.0, clock_us=lambda: now[0])
    frames = []
    for _ in range(8):
        now[0] += 20_000
        frames.append(source.read())
    assert frames[0].t_capture_us == 20_000
    assert [f.index for f in frames[:3]] == [0, 1, 4]
    assert source.counters["dropped"] == 2
    assert source.counters["frozen"] == 2
    assert source.monitor.frozen_run == 0  # frame 9 differs again


def test_simulated_source_own_time_and_bad_images():
    source = SimulatedSource(lambda t: _scene(t // 100_000), fps=10.0, t0_us=5)
    assert [source.read().t_capture_us for _ in range(3)] == [5, 100_005, 200_005]
    gray = SimulatedSource(lambda t: np.zeros((4, 4), np.uint8))
    with pytest.raises(CameraError, match="HxWx3"):
        gray.read()
    dead = SimulatedSource(lambda t: None, max_dropped_run=5)
    with pytest.raises(CameraError, match="not rendered"):
        dead.read()


def test_monitor_counts_time_gaps_against_the_nominal_period():
    monitor = FrameMonitor(period_us=33_333)
    image = _scene(0)
    for index, t_us in enumerate([0, 33_333, 66_667, 166_667]):
        monitor.check(Frame(_scene(index), t_us, index))
    assert monitor.counters["dropped"] == 2  # 100 ms gap = two missing frames
    assert not monitor.check(Frame(image, 200_000, 4))
    assert monitor.check(Frame(image.copy(), 233_333, 5))
    assert monitor.frozen_run == 1


class _UnpluggedCapture:
    """A VideoCapture whose device went away after two frames."""

    def __init__(self):
        self.frames = 0
        self.released = False

    def read(self):
        self.frames += 1
        return (True, _scene(self.frames)) if self.frames <= 2 else (False, None)

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return True

    def release(self):
        self.released = True


def test_device_that_disappears_raises_camera_error():
    clock = iter(range(0, 10**9, 1000))
    source = DeviceSource(_UnpluggedCapture(), name="cam0", max_failures=3,
                          clock_us=lambda: next(clock))
    assert source.read().index == 1
    assert source.read().t_capture_us == 1000
    with pytest.raises(CameraError, match="cam0: no frame after 3"):
        source.read()
    source.close()
    assert source.capture.released


def test_opening_a_missing_device_is_a_camera_error(tmp_path):
    with pytest.raises(CameraError, match="cannot open"):
        open_device(str(tmp_path / "video99"))


@pytest.mark.hardware
def test_real_camera():
    device = os.environ.get("COLLOC_CAMERA", "0")
    source = open_device(int(device) if device.isdigit() else device,
                         CaptureSettings(width=640, height=480, fps=30))
    try:
        frames = [source.read() for _ in range(30)]
    finally:
        source.close()
    assert frames[0].image_bgr.ndim == 3
    assert all(b.t_capture_us > a.t_capture_us for a, b in zip(frames, frames[1:], strict=False))
    assert source.counters["frozen"] < 5


class _V4L2Capture:
    """Stands in for cv2.VideoCapture on a V4L2 camera that refuses manual white balance."""

    refused = {cv2.CAP_PROP_AUTO_WB, cv2.CAP_PROP_WB_TEMPERATURE}

    def __init__(self, device, backend):
        self.device, self.backend = device, backend
        self.props = {}

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return True

    def set(self, prop, value):
        if prop in self.refused:
            return False
        self.props[prop] = value
        return True

    def read(self):
        return True, _scene(len(self.props))

    def release(self):
        pass


def test_open_device_locks_what_the_camera_allows(monkeypatch):
    monkeypatch.setattr("colloc.drivers.camera.cv2.VideoCapture", _V4L2Capture)
    source = open_device("/dev/video7", CaptureSettings(width=640, height=480, fps=30,
                                                        exposure=120, white_balance_k=4600))
    cap = source.capture
    assert (cap.device, cap.backend) == ("/dev/video7", cv2.CAP_V4L2)
    assert cap.props[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")
    assert cap.props[cv2.CAP_PROP_FRAME_WIDTH] == 640
    assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1  # V4L2 manual exposure
    assert cap.props[cv2.CAP_PROP_EXPOSURE] == 120
    assert source.settings == {"fourcc": True, "width": True, "height": True, "fps": True,
                               "auto_exposure": True, "exposure": True, "auto_wb": False,
                               "wb_temperature": False}
    assert source.read().image_bgr.shape == (H, W, 3)
