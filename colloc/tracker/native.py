"""The C backend: native/colloc_pf.c through CFFI, on NumPy buffers owned here."""

from __future__ import annotations

import numpy as np

from colloc.tracker.backend import StateAccess
from colloc.tracker.params import LUT_SIZE, PFParams

try:
    from colloc.tracker._colloc_pf import ffi, lib
except ImportError as exc:  # pragma: no cover - only without a build
    raise ImportError(
        "the C tracker kernel is not built; run `pip install -e .` (needs a C compiler and cffi)"
    ) from exc

_STATUS = {0: "OK", 1: "a required pointer is NULL", 2: "a count or image dimension is zero or "
           "too large", 3: "a parameter is out of range"}


class NativeError(RuntimeError):
    """The C kernel returned a non-OK status (a bug above it: inputs are checked before)."""

    def __init__(self, func: str, status: int):
        super().__init__(f"{func}: status {status} ({_STATUS.get(status, 'unknown')})")
        self.status = status


def check(func: str, status: int) -> None:
    if status != lib.COLLOC_OK:
        raise NativeError(func, int(status))


def c_params(params: PFParams):
    """PFParams -> a colloc_pf_params struct (float fields rounded to float32, as in C)."""
    cp = ffi.new("colloc_pf_params *")
    for name in ("sigma_pos_px", "sigma_pos_lost_px", "sigma_vel_px", "velocity_damping",
                 "sigma_scale_rel", "spread_threshold_px", "min_hit_fraction",
                 "reseed_fraction", "search_fraction"):
        setattr(cp, name, float(getattr(params, name)))
    cp.search_step_px = int(params.search_step_px)
    cp.scale_min_px = float(params.scale_min_px)
    cp.scale_max_px = float(params.scale_max_px)
    cp.weight_hi = int(params.weight_hi)
    cp.weight_lo = int(params.weight_lo)
    return cp


_UINT8 = np.dtype(np.uint8)  # the fast path's dtype check is by identity (else the full check)
_c_step = lib.colloc_pf_step  # the per-frame call, without the module attribute lookup

PAGE_BYTES = 4096
# page offsets of state, scratch and work (colloc_pf.h: loads from one buffer must not share a
# page offset with stores to another at nearly the same index)
PAGE_OFFSETS = {"state": 0, "scratch": 2048, "work": 1024}


def page_placed_zeros(shape, dtype, offset: int) -> np.ndarray:
    """Zeros of ``shape`` whose first byte lies ``offset`` bytes into a 4 KiB page."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.zeros(nbytes + PAGE_BYTES, dtype=np.uint8)
    start = (offset - raw.ctypes.data) % PAGE_BYTES
    return raw[start:start + nbytes].view(dtype).reshape(shape)


def _ptr(ctype: str, arr: np.ndarray):
    return ffi.cast(ctype, ffi.from_buffer(arr))


def _pixels(frame: np.ndarray):
    """The frame's first byte for C. A contiguous frame goes through the buffer protocol (a few
    times cheaper per frame than __array_interface__); a row-strided view by its address."""
    if frame.flags.c_contiguous:
        return ffi.from_buffer("const uint8_t[]", frame)
    return ffi.cast("const uint8_t *", frame.__array_interface__["data"][0])


class NativeBackend(StateAccess):
    """T targets x N particles in C, one thread; the interface of the NumPy reference."""

    name = "c"

    def __init__(self, targets: int, particles: int, seed: int = 0, *,
                 params: PFParams | None = None, device=None):
        if device not in (None, "cpu"):
            raise ValueError(f"the C backend runs on the CPU only, not device={device!r}")
        if int(targets) < 1 or int(particles) < 1:
            raise ValueError("need targets >= 1 and particles >= 1")
        self.targets, self.particles = int(targets), int(particles)
        self.seed = int(seed) & 0xFFFFFFFF
        self.params = params if params is not None else PFParams()
        self.params.validate(self.particles)
        self._cp = c_params(self.params)
        check("colloc_pf_check_params", lib.colloc_pf_check_params(self._cp, self.particles))
        t, n = self.targets, self.particles
        # every per-frame buffer is allocated once, here
        self._state = page_placed_zeros((t, 5, n), np.float32, PAGE_OFFSETS["state"])
        self._scratch = page_placed_zeros((5, n), np.float32, PAGE_OFFSETS["scratch"])
        # cumulative weights, then indices
        self._work = page_placed_zeros(2 * n + 1, np.uint32, PAGE_OFFSETS["work"])
        self._lost = np.ones(t, dtype=np.uint8)
        self._det = np.zeros((t, 9), dtype=np.float64)
        self._image = ffi.new("colloc_image *")
        self._p_state = _ptr("float *", self._state)
        self._p_scratch = _ptr("float *", self._scratch)
        self._p_work = _ptr("uint32_t *", self._work)
        self._p_lost = _ptr("uint8_t *", self._lost)
        self._p_det = _ptr("double *", self._det)
        self._config = None  # (lut, top, bottom, class tables, their pointer) while fixed
        self.width = 0
        self.height = 0
        self._frame_shape = None  # (H, W, 3) once init() has run
        self._stride = -1  # the row_stride last given to C

    def _classes(self, lut, top_mask, bottom_mask):
        """(lut, top, bottom, the T class tables, their C pointer): the tables built by
        colloc_pf_classes, and kept while the caller passes the same three read-only arrays
        (the Tracker does, every frame), so a frame costs three identity checks. Arrays that
        could change in place are turned into tables on every call."""
        c = self._config
        if c is not None and c[0] is lut and c[1] is top_mask and c[2] is bottom_mask:
            return c
        if not (isinstance(lut, np.ndarray) and lut.shape == (LUT_SIZE,)
                and lut.dtype == np.uint16 and lut.flags.c_contiguous):
            raise ValueError(f"lut must be a contiguous ({LUT_SIZE},) uint16 array")
        masks = [np.ascontiguousarray(m, dtype=np.uint16).reshape(self.targets)
                 for m in (top_mask, bottom_mask)]
        tables = np.empty(self.targets * lib.COLLOC_CLASS_BYTES, dtype=np.uint8)
        check("colloc_pf_classes", lib.colloc_pf_classes(
            _ptr("const uint16_t *", lut), self.targets, _ptr("const uint16_t *", masks[0]),
            _ptr("const uint16_t *", masks[1]), _ptr("uint8_t *", tables)))
        c = (lut, top_mask, bottom_mask, tables, _ptr("const uint8_t *", tables))
        # only read-only arrays are safe to recognise by identity (they cannot change in place)
        if all(isinstance(a, np.ndarray) and not a.flags.writeable
               for a in (lut, top_mask, bottom_mask)):
            self._config = c
        return c

    def init(self, width: int, height: int) -> None:
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        check("colloc_pf_init", lib.colloc_pf_init(
            self._cp, self.seed, self.targets, self.particles, int(width), int(height),
            self._p_state, self._p_lost))
        self.width, self.height = int(width), int(height)
        self._image.width, self._image.height = self.width, self.height
        self._frame_shape = (self.height, self.width, 3)
        self._row_bytes = 3 * self.width

    def _check_frame(self, frame) -> None:
        if self.width == 0:
            raise RuntimeError("call init(width, height) before step()")
        if (not isinstance(frame, np.ndarray) or frame.dtype != np.uint8
                or frame.shape != (self.height, self.width, 3)):
            raise ValueError(f"frame must be a ({self.height}, {self.width}, 3) uint8 array")
        if frame.strides[1:] != (3, 1) or frame.strides[0] < 3 * self.width:
            raise ValueError("frame pixels must be contiguous within a row (strides (*, 3, 1))")

    def step(self, frame_bgr, lut, *, top_mask, bottom_mask, frame_index: int) -> np.ndarray:
        """One frame for every target; returns a (T, 9) float64 copy (params.DET_FIELDS)."""
        frame = frame_bgr
        # the common case, a contiguous frame of the set size, in a few attribute reads
        if (type(frame) is np.ndarray and frame.shape == self._frame_shape
                and frame.dtype is _UINT8 and frame.flags.c_contiguous):
            pixels, stride = ffi.from_buffer(frame), self._row_bytes
        else:
            self._check_frame(frame)
            pixels, stride = _pixels(frame), frame.strides[0]
        c = self._config
        if c is None or c[0] is not lut or c[1] is not top_mask or c[2] is not bottom_mask:
            c = self._classes(lut, top_mask, bottom_mask)  # c holds the tables for the call
        img = self._image
        img.pixels = pixels  # `pixels` (and `frame`) stay referenced for the call
        if stride != self._stride:
            img.row_stride = self._stride = stride
        status = _c_step(
            self._cp, self.seed, int(frame_index) & 0xFFFFFFFF, self.targets, self.particles,
            img, c[4], self._p_state, self._p_scratch, self._p_work, self._p_lost, self._p_det)
        if status:
            raise NativeError("colloc_pf_step", int(status))
        return self._det.copy()
