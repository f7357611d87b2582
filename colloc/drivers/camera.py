"""Frame sources through OpenCV: a V4L2/UVC camera, a video file, a folder of images, a renderer.

Every source implements ``colloc.drivers.interfaces.FrameSource``: ``read() -> Frame`` with the
capture time on the unit's clock and a frame index whose gaps are dropped frames. A
``FrameMonitor`` counts dropped frames (index gaps, or gaps in time against the nominal period)
and frozen frames (identical consecutive content: a hung driver that repeats its last buffer).
A camera that stops delivering raises ``CameraError``; a file or folder that ends raises
``EndOfStream`` (a ``CameraError``).
"""

from __future__ import annotations

import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colloc.base.errors import CameraError
from colloc.base.types import unix_us
from colloc.drivers.interfaces import Frame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm")

# V4L2 exposure modes as OpenCV's V4L2 backend takes them in CAP_PROP_AUTO_EXPOSURE.
_V4L2_EXPOSURE_MANUAL = 1
_V4L2_EXPOSURE_AUTO = 3


class EndOfStream(CameraError):
    """A finite source (video file, image folder) has no more frames."""


def _check_image(image, where: str) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 \
            or image.dtype != np.uint8:
        got = getattr(image, "shape", type(image).__name__)
        raise CameraError(f"{where}: expected an HxWx3 uint8 BGR image, got {got}")
    return image


FROZEN_ROW_STEP = 4


class FrameMonitor:
    """Counts frames, dropped frames and frozen frames of one stream.

    Parameters
    ----------
    period_us : float, optional
        Nominal frame period; a time gap over 1.5 periods between consecutive indices counts as
        the frames that should have come in it (for cameras whose index is our own counter).
    """

    def __init__(self, period_us: float | None = None):
        self.period_us = period_us
        self.counters = {"frames": 0, "dropped": 0, "frozen": 0}
        self.frozen_run = 0  # consecutive frames identical to the one before
        self._last_index: int | None = None
        self._last_t_us: int | None = None
        self._last_digest: tuple | None = None

    def check(self, frame: Frame) -> bool:
        """Account for ``frame``; True when it repeats the previous frame's content."""
        self.counters["frames"] += 1
        if self._last_index is not None:
            by_index = max(0, frame.index - self._last_index - 1)
            by_time = 0
            if self.period_us and self._last_t_us is not None:
                gap = frame.t_capture_us - self._last_t_us
                if gap > 1.5 * self.period_us:
                    by_time = int(round(gap / self.period_us)) - 1
            self.counters["dropped"] += max(by_index, by_time)
        image = frame.image_bgr
        # a frozen camera repeats its frame exactly, a live one differs in sensor noise on every
        # row: every FROZEN_ROW_STEP-th row tells them apart at a fraction of a full-frame CRC
        sample = np.ascontiguousarray(image[::FROZEN_ROW_STEP])
        digest = (image.shape, zlib.crc32(sample.data))
        frozen = digest == self._last_digest
        if frozen:
            self.counters["frozen"] += 1
            self.frozen_run += 1
        else:
            self.frozen_run = 0
        self._last_index, self._last_t_us, self._last_digest = frame.index, frame.t_capture_us, \
            digest
        return frozen


class _Source(ABC):
    """Shared plumbing: subclasses implement ``_next() -> (image, t_capture_us, index)``."""

    name = "source"

    def __init__(self, period_us: float | None = None):
        self.monitor = FrameMonitor(period_us)
        self.closed = False

    @property
    def counters(self) -> dict[str, int]:
        return self.monitor.counters

    def read(self) -> Frame:
        if self.closed:
            raise CameraError(f"{self.name}: read after close")
        image, t_us, index = self._next()
        frame = Frame(_check_image(image, self.name), int(t_us), int(index))
        self.monitor.check(frame)
        return frame

    def close(self) -> None:
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @abstractmethod
    def _next(self) -> tuple[np.ndarray, int, int]:
        """(image, t_capture_us, index) of the next frame."""


class DeviceSource(_Source):
    """A live camera through ``cv2.VideoCapture`` (V4L2 on Linux), stamped on ``clock_us`` as
    each frame is returned. ``settings`` records what the driver accepted."""

    def __init__(self, capture, *, name: str = "camera", fps: float | None = None,
                 max_failures: int = 5, clock_us: Callable[[], int] = unix_us):
        super().__init__(1e6 / fps if fps else None)
        self.capture = capture
        self.name = name
        self.max_failures = max_failures
        self.clock_us = clock_us
        self.settings: dict[str, bool] = {}
        self._index = 0
        self._failures = 0

    def _next(self):
        while True:
            ok, image = self.capture.read()
            t_us = self.clock_us()
            self._index += 1  # a failed grab is a lost frame too
            if ok and image is not None:
                self._failures = 0
                return image, t_us, self._index
            self._failures += 1
            if self._failures >= self.max_failures or not self.capture.isOpened():
                raise CameraError(f"{self.name}: no frame after {self._failures} attempts "
                                  "(camera unplugged or driver hung?)")

    def close(self) -> None:
        self.capture.release()
        super().close()


@dataclass(frozen=True)
class CaptureSettings:
    """What ``open_device`` asks of a V4L2 camera; None leaves the driver's own value.

    Auto exposure and auto white balance drift the colours the tracker thresholds, so both are
    locked by default; ``exposure`` (driver units) and ``white_balance_k`` apply only when
    locked."""

    width: int | None = None
    height: int | None = None
    fps: float | None = None
    lock_exposure: bool = True
    exposure: float | None = None
    lock_white_balance: bool = True
    white_balance_k: float | None = None
    fourcc: str | None = "MJPG"

    def requests(self) -> list[tuple[str, int, float]]:
        """(name in ``DeviceSource.settings``, OpenCV property, value), in the order set."""
        wanted: list[tuple[str, int, float]] = []
        if self.fourcc:
            wanted.append(("fourcc", cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc)))
        if self.width:
            wanted.append(("width", cv2.CAP_PROP_FRAME_WIDTH, self.width))
        if self.height:
            wanted.append(("height", cv2.CAP_PROP_FRAME_HEIGHT, self.height))
        if self.fps:
            wanted.append(("fps", cv2.CAP_PROP_FPS, self.fps))
        wanted.append(("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE,
                       _V4L2_EXPOSURE_MANUAL if self.lock_exposure else _V4L2_EXPOSURE_AUTO))
        if self.lock_exposure and self.exposure is not None:
            wanted.append(("exposure", cv2.CAP_PROP_EXPOSURE, self.exposure))
        wanted.append(("auto_wb", cv2.CAP_PROP_AUTO_WB, 0 if self.lock_white_balance else 1))
        if self.lock_white_balance and self.white_balance_k is not None:
            wanted.append(("wb_temperature", cv2.CAP_PROP_WB_TEMPERATURE, self.white_balance_k))
        return wanted


DEFAULT_CAPTURE = CaptureSettings()


def open_device(device: int | str, settings: CaptureSettings = DEFAULT_CAPTURE, *,
                clock_us: Callable[[], int] = unix_us, max_failures: int = 5) -> DeviceSource:
    """Open a V4L2 camera by index or path and ask it for ``settings``: locked exposure and
    white balance where the driver allows (``settings`` of the source says which requests it
    accepted)."""
    capture = cv2.VideoCapture(device, cv2.CAP_V4L2)
    if not capture.isOpened():
        capture.release()
        raise CameraError(f"cannot open camera {device!r}")
    source = DeviceSource(capture, name=f"camera {device!r}", fps=settings.fps,
                          max_failures=max_failures, clock_us=clock_us)
    for key, prop, value in settings.requests():
        source.settings[key] = bool(capture.set(prop, value))
    return source


class VideoFileSource(_Source):
    """Frames of a video file, stamped at ``t0_us + index / fps`` (the file's own timing)."""

    def __init__(self, path: str | Path, *, t0_us: int = 0, loop: bool = False,
                 fps: float | None = None):
        self.path = Path(path)
        self.name = f"video {self.path}"
        if not self.path.is_file():
            raise CameraError(f"{self.path}: no such video file")
        self.capture = cv2.VideoCapture(str(self.path))
        if not self.capture.isOpened():
            raise CameraError(f"{self.path}: OpenCV cannot open this video")
        file_fps = self.capture.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps or (file_fps if file_fps and file_fps > 0 else 30.0))
        super().__init__(1e6 / self.fps)
        self.frame_count = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT))
        self.t0_us = t0_us
        self.loop = loop
        self._index = -1

    def _next(self):
        ok, image = self.capture.read()
        if not ok and self.loop and self._index >= 0:
            self.capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self.capture.read()
        if not ok:
            raise EndOfStream(f"{self.path}: end of video after {self._index + 1} frames")
        self._index += 1
        return image, self.t0_us + round(self._index * 1e6 / self.fps), self._index

    def close(self) -> None:
        self.capture.release()
        super().close()


class ImageFolderSource(_Source):
    """Images of a folder in name order, stamped at ``t0_us + index / fps``. An unreadable file
    is skipped and counted as a dropped frame (its index is left out)."""

    def __init__(self, folder: str | Path, *, fps: float = 30.0, t0_us: int = 0,
                 loop: bool = False):
        super().__init__(1e6 / fps)
        self.folder = Path(folder)
        self.name = f"images {self.folder}"
        if not self.folder.is_dir():
            raise CameraError(f"{self.folder}: not a folder")
        self.files = sorted(p for p in self.folder.iterdir()
                            if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise CameraError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self.fps = fps
        self.t0_us = t0_us
        self.loop = loop
        self.unreadable: list[Path] = []
        self._next_index = 0

    def _next(self):
        while True:
            index = self._next_index
            position = index % len(self.files) if self.loop else index
            if position >= len(self.files):
                raise EndOfStream(f"{self.folder}: end of images after {index} frames")
            self._next_index += 1
            image = cv2.imread(str(self.files[position]), cv2.IMREAD_COLOR)
            if image is None:
                self.unreadable.append(self.files[position])
                continue
            return image, self.t0_us + round(index * 1e6 / self.fps), index


class SimulatedSource(_Source):
    """Frames from a renderer ``render(t_us) -> HxWx3 uint8 | None`` at the clock's time.

    ``None`` from the renderer is a dropped frame (the index still advances). With no clock the
    source keeps its own time, advancing one period per frame from ``t0_us``.
    """

    def __init__(self, render: Callable[[int], np.ndarray | None], *, fps: float = 30.0,
                 clock_us: Callable[[], int] | None = None, t0_us: int = 0,
                 max_dropped_run: int = 100):
        super().__init__(1e6 / fps)
        self.name = "simulated camera"
        self.render = render
        self.fps = fps
        self.clock_us = clock_us
        self.t0_us = t0_us
        self.max_dropped_run = max_dropped_run
        self._index = -1

    def _next(self):
        for _ in range(self.max_dropped_run + 1):
            self._index += 1
            if self.clock_us is not None:
                t_us = int(self.clock_us())
            else:
                t_us = self.t0_us + round(self._index * 1e6 / self.fps)
            image = self.render(t_us)
            if image is not None:
                return image, t_us, self._index
        raise CameraError(f"{self.name}: {self.max_dropped_run + 1} frames in a row not rendered")
