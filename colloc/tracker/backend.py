"""What every tracker backend (NumPy, C, Warp) shares: the interface the facade calls
(``TrackerBackend``), state access and the step's input checks.

A backend keeps its particles in ``self._state`` (T, 5, N) float32 and its per-target lost flags
in ``self._lost`` (T,) uint8 — host arrays for NumPy and C, host mirrors for Warp.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from colloc.tracker.params import LUT_SIZE, PFParams


@runtime_checkable
class TrackerBackend(Protocol):
    """A tracker backend as ``Tracker`` uses it: ``native.NativeBackend`` ("c"),
    ``reference.NumpyBackend`` ("numpy"), ``warp.WarpBackend`` ("warp").

    Built as ``cls(targets, particles, seed=0, *, params=None, device=None)``; ``init`` sizes it
    for a frame, ``step`` runs one frame for every target and returns a (T, 9) float64 array
    of detections in ``params.DET_FIELDS`` order. Every backend draws the same random numbers
    (``rng``), so their outputs can be compared draw for draw.
    """

    name: str  # the key in facade.BACKENDS
    targets: int
    particles: int
    params: PFParams
    width: int  # 0 until init()
    height: int

    def init(self, width: int, height: int) -> None: ...

    def step(self, frame_bgr, lut, *, top_mask, bottom_mask, frame_index: int) -> np.ndarray: ...

    @property
    def state(self) -> np.ndarray:
        """(T, 5, N) float32 copy; rows x, y, vx, vy, s."""

    def set_state(self, arr) -> None: ...

    @property
    def lost(self) -> np.ndarray:
        """(T,) uint8 copy: 1 where the target was not detected on the last frame."""

    def set_lost(self, arr) -> None: ...


class StateAccess:
    """Copies out and checked writes in of the particle state and the lost flags (tests,
    hand-over between backends)."""

    _state: np.ndarray
    _lost: np.ndarray

    @property
    def state(self) -> np.ndarray:
        """(T, 5, N) float32 copy; rows x, y, vx, vy, s."""
        return self._state.copy()

    def set_state(self, arr) -> None:
        arr = np.asarray(arr)
        if arr.shape != self._state.shape:
            raise ValueError(f"state must have shape {self._state.shape}, got {arr.shape}")
        self._state[...] = arr.astype(np.float32, copy=False)
        self._state_written()

    @property
    def lost(self) -> np.ndarray:
        """(T,) uint8 copy: 1 where the target was not detected on the last frame."""
        return self._lost.copy()

    def set_lost(self, arr) -> None:
        arr = np.asarray(arr)
        if arr.shape != self._lost.shape:
            raise ValueError(f"lost must have shape {self._lost.shape}, got {arr.shape}")
        self._lost[...] = (arr != 0)
        self._state_written()

    def _state_written(self) -> None:
        """Hook for backends whose working copy lives elsewhere (a device)."""


def checked_step_inputs(backend, frame_bgr, lut, *, top_mask, bottom_mask):
    """(frame, lut, top_mask, bottom_mask) as the kernels want them, or ValueError/RuntimeError."""
    if backend.width == 0:
        raise RuntimeError("call init(width, height) before step()")
    frame = np.asarray(frame_bgr)
    if frame.shape != (backend.height, backend.width, 3) or frame.dtype != np.uint8:
        raise ValueError(f"frame must be ({backend.height}, {backend.width}, 3) uint8, "
                         f"got {frame.shape} {frame.dtype}")
    lut = np.asarray(lut)
    if lut.shape != (LUT_SIZE,) or lut.dtype != np.uint16:
        raise ValueError(f"lut must be ({LUT_SIZE},) uint16")
    top_mask = np.asarray(top_mask, dtype=np.uint16).reshape(backend.targets)
    bottom_mask = np.asarray(bottom_mask, dtype=np.uint16).reshape(backend.targets)
    return frame, lut, top_mask, bottom_mask
