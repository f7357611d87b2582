"""The Tracker facade: colour pairs -> LUT and masks, frame validation, backend choice."""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from colloc.base.errors import ConfigError
from colloc.tracker import colours as colours_mod
from colloc.tracker.backend import TrackerBackend
from colloc.tracker.params import DET_FIELDS, PFParams

BACKENDS = {
    "c": ("colloc.tracker.native", "NativeBackend"),
    "numpy": ("colloc.tracker.reference", "NumpyBackend"),
    "warp": ("colloc.tracker.warp", "WarpBackend"),
}


@dataclass(frozen=True)
class Detection:
    """One colour pair's estimate on one frame (pixels; u right, v down).

    ``cov`` is the (2, 2) population covariance of the particle positions (px^2).
    """

    pair: tuple[str, str]
    detected: bool
    u: float
    v: float
    spread_px: float
    scale_px: float
    hit_fraction: float
    cov: np.ndarray = field(repr=False, compare=False)

    @classmethod
    def from_row(cls, pair: tuple[str, str], row) -> Detection:
        """From one backend row: 9 floats in ``params.DET_FIELDS`` order (array or list),
        unpacked by position (a test pins that order)."""
        values = row.tolist() if isinstance(row, np.ndarray) else [float(x) for x in row]
        if len(values) != len(DET_FIELDS):
            raise ValueError(f"a detection row has {len(DET_FIELDS)} fields, got {len(values)}")
        u, v, spread_px, scale_px, hit_fraction, detected, cxx, cxy, cyy = values
        return cls(pair, detected != 0.0, u, v, spread_px, scale_px, hit_fraction,
                   np.array(((cxx, cxy), (cxy, cyy))))


def parse_pair(pair) -> tuple[str, str]:
    """("green", "red") or "green/red" -> ("green", "red")."""
    if isinstance(pair, str):
        parts = pair.split("/")
    else:
        parts = list(pair)
    if len(parts) != 2 or not all(isinstance(p, str) and p for p in parts):
        raise ConfigError(f"a pair is (top, bottom) or 'top/bottom', got {pair!r}")
    if parts[0] == parts[1]:
        raise ConfigError(f"pair {pair!r}: top and bottom colours must differ")
    return parts[0], parts[1]


def load_backend(name: str) -> type[TrackerBackend]:
    """The backend class for ``name`` ("c", "numpy" or "warp"), with a clear error if absent."""
    if name not in BACKENDS:
        raise ConfigError(f"unknown tracker backend {name!r}; choose from {sorted(BACKENDS)}")
    module_name, cls_name = BACKENDS[name]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        hint = {"warp": "install NVIDIA Warp: pip install 'colloc[gpu]' (warp-lang)",
                "c": "build the C kernel: pip install -e ."}.get(name, "")
        raise ImportError(f"tracker backend {name!r} is not available ({exc}); {hint}") from exc
    return getattr(module, cls_name)


def check_frame(frame) -> np.ndarray:
    """Validate an HxWx3 uint8 BGR frame whose pixels are contiguous within each row."""
    if not isinstance(frame, np.ndarray):
        raise TypeError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise TypeError(f"frame must be uint8 BGR, got dtype {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame must be HxWx3 (BGR), got shape {frame.shape}")
    if frame.shape[0] == 0 or frame.shape[1] == 0:
        raise ValueError(f"frame is empty: shape {frame.shape}")
    if frame.strides[2] != 1 or frame.strides[1] != 3 or frame.strides[0] < 3 * frame.shape[1]:
        raise ValueError(
            f"frame pixels must be contiguous within rows (strides (>= 3W, 3, 1)); got strides "
            f"{frame.strides}: pass np.ascontiguousarray(frame)")
    return frame


class Tracker:
    """Colour-pair particle tracker: T pairs x N particles per frame, one backend call.

    Parameters
    ----------
    pairs : sequence of (top, bottom) colour names, or "top/bottom" strings.
    particles : particles per pair.
    backend : "c" (default), "numpy" (reference) or "warp".
    device : backend device ("cpu", "cuda:0" for warp); None for the default.
    seed : RNG seed; the same seed and frames give the same detections.
    params : PFParams (``PFParams.for_particles(particles)`` if None).
    colours : overrides of the named colours, {name: HsvRange | (h_lo, h_hi, s_lo, ...)}.
    """

    def __init__(self, pairs: Sequence = (("green", "red"),), particles: int = 4096,
                 backend: str = "c", device=None, seed: int = 0,
                 params: PFParams | None = None, colours: Mapping | None = None):
        self.pairs = [parse_pair(p) for p in pairs]
        if not self.pairs:
            raise ConfigError("need at least one colour pair")
        if not isinstance(particles, (int, np.integer)) or particles < 1:
            raise ConfigError(f"particles must be a positive integer, got {particles!r}")
        self.particles = int(particles)
        self.params = params if params is not None else PFParams.for_particles(self.particles)
        try:
            self.params.validate(self.particles)
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        names = list(dict.fromkeys(c for pair in self.pairs for c in pair))
        self.colours = colours_mod.resolve(names, colours)
        self.lut = colours_mod.build_lut(self.colours)  # once per configuration
        bit = {c.name: np.uint16(1 << k) for k, c in enumerate(self.colours)}
        self.top_mask = np.array([bit[t] for t, _ in self.pairs], dtype=np.uint16)
        self.bottom_mask = np.array([bit[b] for _, b in self.pairs], dtype=np.uint16)
        for arr in (self.lut, self.top_mask, self.bottom_mask):
            arr.flags.writeable = False  # fixed per configuration; lets backends cache them
        self.backend_name = backend
        self.backend: TrackerBackend = load_backend(backend)(
            len(self.pairs), self.particles, seed=seed, params=self.params, device=device)
        self.seed = seed
        self.frame_index = 0
        self.size: tuple[int, int] | None = None  # (width, height) the filter was set up for

    def reset(self) -> None:
        """Forget the targets: the next frame re-spreads every particle."""
        self.size = None

    def step(self, frame_bgr) -> list[Detection]:
        """Track every pair on one BGR frame; one Detection per pair, in ``pairs`` order."""
        frame = check_frame(frame_bgr)
        size = (frame.shape[1], frame.shape[0])
        if size != self.size:
            self.backend.init(*size)
            self.size = size
        if self.backend_name == "warp" and not frame.flags.c_contiguous:
            frame = np.ascontiguousarray(frame)
        rows = self.backend.step(  # .tolist(): one conversion, not one per row
            frame, self.lut, top_mask=self.top_mask, bottom_mask=self.bottom_mask,
            frame_index=self.frame_index).tolist()
        self.frame_index += 1
        return [Detection.from_row(pair, row) for pair, row in zip(self.pairs, rows, strict=True)]
