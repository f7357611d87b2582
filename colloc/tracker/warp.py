"""Warp backend of the colour-pair particle filter (docs/tracker-kernel.md), on "cpu" or "cuda".

One step runs each stage over all T x N particles in one launch: (classify the frame through the
LUT, CUDA only), predict + weight, an int32 prefix sum (``wp.utils.array_scan``), per-block
source bounds, resample + block partial sums of the estimate, and a per-target finalise. The
estimate uses tile reductions (one partial per block, then a tree over the partials), never
atomics on one address, so results are deterministic run to run. On CUDA the whole step, frame
upload and detection download included, is captured once into a CUDA graph; a step is then one
host copy into pinned memory, one graph launch and one synchronise. Buffers are allocated in
``__init__``/``init``, never per frame.

Float arithmetic follows the spec's operation order with FMA contraction off (the kernels'
module, warp_kernels.py, sets ``fuse_fp=False``), so states match the C and NumPy backends to
float rounding and random draws match bit for bit. Warp is imported lazily: this module imports
without it, and the modules that hold the Warp code (warp_kernels.py, warp_rng.py) load only
through ``kernels()``.
"""

import functools
import math
import types

import numpy as np

from colloc.tracker import rng
from colloc.tracker.backend import checked_step_inputs
from colloc.tracker.params import INIT_FRAME, LUT_SIZE, PATTERN, PFParams
from colloc.tracker.search import HostSearch

# Resample + reduce: threads per block and outputs per thread (a block owns block*per_thread
# contiguous outputs). Warp runs CPU blocks as one thread (block_dim 1): long runs there.
# On CUDA more outputs per thread pay once N fills the GPU (fewer blocks, so fewer bounds to
# search); below that, more threads keep more of it busy. The steps come from tuning runs on
# an H100 (docs/lab-notebook.md).
_CUDA_THREADS = 256
_CUDA_PER_THREAD = ((1 << 17, 4), (1 << 21, 8), (1 << 62, 16))  # (N up to, outputs/thread)
_CPU_PER_THREAD = 1024
_PARTIALS = 7  # per block: sum x, sum y, sum xx, sum xy, sum yy, sum s, hits


def import_warp():
    """The warp module, with a clear error when the gpu extra is absent."""
    try:
        import warp as wp
    except ImportError as exc:  # the gpu extra is optional
        raise ImportError("the Warp backend needs warp-lang: pip install 'colloc[gpu]'") from exc
    if wp.config.log_level <= wp.LOG_INFO:  # keep stdout clean (``colloc track --jsonl``)
        wp.config.log_level = wp.LOG_WARNING
    return wp


@functools.cache
def kernels() -> types.ModuleType:
    """The module of the Warp kernels (warp_kernels.py), imported on first use: its functions
    and kernels are defined once per process and compiled as one Warp module."""
    import_warp()  # the clear error first, before the kernel modules' own ``import warp``
    from colloc.tracker import warp_kernels
    return warp_kernels


def _cuda_per_thread(n: int) -> int:
    return next(per for limit, per in _CUDA_PER_THREAD if n <= limit)


def default_device() -> str:
    """``"cuda:0"`` when Warp sees a CUDA device, else ``"cpu"``."""
    wp = import_warp()
    return "cuda:0" if wp.is_cuda_available() else "cpu"


def available_devices() -> list[str]:
    """Every Warp device name usable here (``"cpu"`` first)."""
    wp = import_warp()
    return [str(d) for d in wp.get_devices()]


def rng_fill(seed: int, frame: int, g0: int, *, count: int, k: int, device=None):
    """Warp twin of C's ``colloc_rng_fill``: (raw uint32, uniform float32, normal float32) draws
    ``draw(particle_key(frame_key(seed, frame), g0 + i), k)`` for i in [0, count)."""
    wp = import_warp()
    kern = kernels()
    device = device or default_device()
    raw = wp.empty(count, dtype=wp.uint32, device=device)
    uni = wp.empty(count, dtype=wp.float32, device=device)
    nrm = wp.empty(count, dtype=wp.float32, device=device)
    wp.launch(kern.k_rng, dim=count, device=device,
              inputs=[seed & 0xFFFFFFFF, frame & 0xFFFFFFFF, g0 & 0xFFFFFFFF, k & 0xFFFFFFFF],
              outputs=[raw, uni, nrm])
    return raw.numpy(), uni.numpy(), nrm.numpy()


def resample_sources(weights, fkey: int, device=None) -> np.ndarray:
    """Systematic-resampling source indices (T, N) int32 for int weights (T, N), computed with
    the backend's own scan and search (the same ``wp.func`` the step kernel calls)."""
    wp = import_warp()
    kern = kernels()
    device = device or default_device()
    w = np.ascontiguousarray(weights, dtype=np.int32)
    if w.ndim != 2 or w.size == 0 or (w <= 0).any():
        raise ValueError("weights must be a non-empty (T, N) array of positive integers")
    if (w.astype(np.int64).sum(axis=1) >= 2**31).any():
        raise ValueError("each target's weight total must be < 2^31")
    t_count, n = w.shape
    w_dev = wp.array(w.reshape(-1), dtype=wp.int32, device=device)
    cum = wp.empty(w.size, dtype=wp.int32, device=device)
    src = wp.empty(w.size, dtype=wp.int32, device=device)
    wp.utils.array_scan(w_dev, cum, inclusive=True)
    wp.launch(kern.k_sources, dim=w.size, inputs=[cum, fkey & 0xFFFFFFFF, n], outputs=[src],
              device=device)
    return src.numpy().reshape(t_count, n)


class WarpBackend:
    """The particle filter on a Warp device; same interface as the C and NumPy backends.

    Parameters
    ----------
    targets : int
        Number of colour pairs T tracked on each frame.
    particles : int
        Particles per target N.
    seed : int
        RNG seed (uint32).
    params : PFParams or None
        Filter tunables (defaults if None).
    device : str or None
        Warp device ("cpu", "cuda:0", ...); None picks "cuda:0" if available, else "cpu".
    graph : bool or None
        Capture the whole step into a CUDA graph (default: on for CUDA devices).
    classify_frame : bool or None
        Classify every pixel through the LUT once per frame before the particle tests, turning
        three byte loads and a LUT load per test into one 2-byte load. Default: on CUDA when the
        particles outnumber the pixels (T * N >= width * height; measured crossover on an H100
        between 64 K and 1 M particles at 640x480), never on the CPU.
    blocking : (int, int) or None
        Resampling blocks: (threads per block, outputs per thread); a tuning knob for benchmarks.
    """

    name = "warp"

    def __init__(self, targets: int, particles: int, seed: int = 0, *,
                 params: PFParams | None = None, device=None, graph: bool | None = None,
                 classify_frame: bool | None = None, blocking: tuple[int, int] | None = None):
        if int(targets) < 1 or int(particles) < 1:
            raise ValueError("need targets >= 1 and particles >= 1")
        if int(targets) * int(particles) >= 2**31:
            raise ValueError("targets * particles must be < 2^31")
        wp = import_warp()
        self._wp = wp
        self._k = kernels()
        self.targets = int(targets)
        self.particles = int(particles)
        self.seed = int(seed) & 0xFFFFFFFF
        self.params = params if params is not None else PFParams()
        self.params.validate(self.particles)
        self.device = wp.get_device(device or default_device())
        cuda = self.device.is_cuda
        self.graph_enabled = cuda if graph is None else bool(graph)
        self._classify_option = classify_frame
        self.classify_frame = bool(classify_frame)  # settled in init(), once the size is known
        self.width = 0
        self.height = 0
        self._graph = None

        t, n, d = self.targets, self.particles, self.device
        total = t * n
        self._state_b = wp.zeros((t, 5, n), dtype=wp.float32, device=d)  # state between steps
        self._state_a = wp.zeros((t, 5, n), dtype=wp.float32, device=d)  # predicted, pre-resample
        self._weight = wp.zeros(total, dtype=wp.int32, device=d)
        self._cum = wp.zeros(total, dtype=wp.int32, device=d)
        self._hit = wp.zeros(total, dtype=wp.uint8, device=d)
        self._lost = wp.ones(t, dtype=wp.uint8, device=d)
        self._lut = wp.zeros(LUT_SIZE, dtype=wp.uint16, device=d)
        self._top = wp.zeros(t, dtype=wp.uint16, device=d)
        self._bottom = wp.zeros(t, dtype=wp.uint16, device=d)
        self._pattern = wp.array(PATTERN, dtype=wp.vec2, device=d)
        if blocking is None:
            blocking = (_CUDA_THREADS, _cuda_per_thread(n)) if cuda else (1, _CPU_PER_THREAD)
        self._block, per_thread = blocking
        if not cuda:
            self._block = 1  # Warp's CPU blocks are one thread
        if self._block < 1 or per_thread < 1:
            raise ValueError(f"blocking must be positive, got {blocking}")
        self._chunk = self._block * per_thread
        self._nblocks = math.ceil(n / self._chunk)
        self._partials = wp.zeros((t, self._nblocks, _PARTIALS), dtype=wp.float64, device=d)
        self._bounds = wp.zeros((t, self._nblocks + 1), dtype=wp.int32, device=d)
        self._det = wp.zeros((t, 9), dtype=wp.float64, device=d)
        self._ctrl = wp.zeros(1, dtype=wp.uint32, device=d)  # [frame key] read by the kernels
        # Host side of the transfers: pinned memory on CUDA (graph-capturable async copies),
        # the device arrays themselves on the CPU.
        self._ctrl_host = self._host_twin(self._ctrl)
        self._det_host = self._host_twin(self._det)
        self._ctrl_np = self._ctrl_host.numpy()
        self._det_np = self._det_host.numpy()
        self._lut_cache = None
        self._mask_cache = None
        # the global search of lost targets runs on the host (the frame is there first); its
        # seeds go up with the frame and the predict kernel puts them in place
        self._search = HostSearch(t, n, self.params)
        self._seeds = wp.zeros(self._search.seeds.shape, dtype=wp.float32, device=d)
        self._seed_count = wp.zeros(t, dtype=wp.int32, device=d)
        self._seeds_host = self._host_twin(self._seeds)
        self._seed_count_host = self._host_twin(self._seed_count)
        self._seeds_np = self._seeds_host.numpy()
        self._seed_count_np = self._seed_count_host.numpy()
        self._lost_np = np.ones(t, dtype=np.uint8)  # host copy of the lost flags
        self._frame = self._frame_host = self._frame_np = self._bits_img = None

    # --- buffers --------------------------------------------------------------------------
    def _host_twin(self, arr):
        if not self.device.is_cuda:
            return arr
        return self._wp.empty(arr.shape, dtype=arr.dtype, device="cpu", pinned=True)

    # --- state access ---------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        """(T, 5, N) float32 copy; rows x, y, vx, vy, s."""
        return self._state_b.numpy().copy()

    def set_state(self, arr) -> None:
        arr = np.asarray(arr)
        shape = (self.targets, 5, self.particles)
        if arr.shape != shape:
            raise ValueError(f"state must have shape {shape}, got {arr.shape}")
        src = np.ascontiguousarray(arr, dtype=np.float32)
        if not np.isfinite(src).all():
            raise ValueError("state must be finite")
        self._state_b.assign(src)

    @property
    def lost(self) -> np.ndarray:
        """(T,) uint8 copy: 1 where the target was not detected on the last frame."""
        return self._lost.numpy().copy()

    def set_lost(self, arr) -> None:
        arr = np.asarray(arr)
        if arr.shape != (self.targets,):
            raise ValueError(f"lost must have shape ({self.targets},), got {arr.shape}")
        self._lost.assign((arr != 0).astype(np.uint8))
        self._lost_np[:] = arr != 0

    # --- kernel -----------------------------------------------------------------------------
    def init(self, width: int, height: int) -> None:
        """Spread every target's particles uniformly over a ``width`` x ``height`` image."""
        wp = self._wp
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        width, height = int(width), int(height)
        classify = self._classify_option
        if classify is None:
            classify = self.device.is_cuda and self.targets * self.particles >= width * height
        if (width, height) != (self.width, self.height) or bool(classify) != self.classify_frame:
            self.classify_frame = bool(classify)
            d = self.device
            self._frame = wp.zeros((height, width, 3), dtype=wp.uint8, device=d)
            self._frame_host = self._host_twin(self._frame)
            self._frame_np = self._frame_host.numpy()
            self._bits_img = wp.zeros((height, width) if self.classify_frame else (1, 1),
                                      dtype=wp.uint16, device=d)
            self._graph = None
        self.width, self.height = width, height
        p = self.params
        wp.launch(self._k.k_init, dim=self.targets * self.particles, device=self.device,
                  inputs=[self._state_b, self._lost, int(rng.frame_key(self.seed, INIT_FRAME)),
                          self.particles, float(width), float(height),
                          float(np.float32(p.scale_min_px)), float(np.float32(p.scale_max_px))])
        self._lost_np[:] = 1
        if self.graph_enabled and self._graph is None:
            with wp.ScopedCapture(device=self.device) as capture:
                self._stages()
            self._graph = capture.graph

    def _stages(self, marks: list | None = None) -> None:
        """Everything one step runs on the device, in stream order (captured on CUDA).

        With ``marks`` (a list), a timing event is recorded after each stage (CUDA only):
        ``(stage_name, wp.Event)`` pairs for a per-stage profile.
        """
        wp, k, d, p = self._wp, self._k, self.device, self.params
        t, n = self.targets, self.particles

        def mark(name):
            if marks is not None:
                marks.append((name, wp.record_event(wp.Event(d, enable_timing=True))))

        mark("start")
        if d.is_cuda:
            wp.copy(self._frame, self._frame_host)
            wp.copy(self._ctrl, self._ctrl_host)
            wp.copy(self._seed_count, self._seed_count_host)
            wp.copy(self._seeds, self._seeds_host)
            mark("upload")
        if self.classify_frame:
            wp.launch(k.k_classify, dim=self.width * self.height, device=d,
                      inputs=[self._frame, self._lut, self._bits_img, self.width])
            mark("classify")
        wp.launch(k.k_predict_weight, dim=t * n, device=d, inputs=[
            self._state_b, self._state_a, self._weight, self._hit, self._lost, self._ctrl,
            self._frame, self._lut, self._bits_img, int(self.classify_frame),
            self._top, self._bottom, self._pattern, k.filter_params(p), self._seeds,
            self._seed_count])
        mark("predict_weight")
        wp.utils.array_scan(self._weight, self._cum, inclusive=True)
        mark("scan")
        bd = self._block
        wp.launch(k.k_block_bounds, dim=t * (self._nblocks + 1), device=d,
                  inputs=[self._cum, self._ctrl, n, self._chunk, self._bounds])
        mark("block_bounds")
        wp.launch(k.k_resample_reduce, dim=(t, self._nblocks, bd), block_dim=bd, device=d,
                  inputs=[self._state_a, self._state_b, self._cum, self._hit, self._ctrl,
                          self._chunk, self._bounds, self._partials])
        mark("resample_reduce")
        wp.launch(k.k_finalise, dim=(t, bd), block_dim=bd, device=d,
                  inputs=[self._partials, n, float(p.spread_threshold_px),
                          float(p.min_hit_fraction), self._det, self._lost])
        mark("finalise")
        if d.is_cuda:
            wp.copy(self._det_host, self._det)
            mark("download")

    def _upload_config(self, lut, top_mask, bottom_mask) -> None:
        """Copy the LUT and masks to the device only when they change (once per configuration)."""
        if self._lut_cache is None or not np.array_equal(self._lut_cache, lut):
            self._lut_cache = lut.copy()
            self._lut.assign(self._lut_cache)
        masks = np.stack([top_mask, bottom_mask])
        if self._mask_cache is None or not np.array_equal(self._mask_cache, masks):
            self._mask_cache = masks
            self._top.assign(masks[0])
            self._bottom.assign(masks[1])

    def launch(self) -> None:
        """Enqueue one step on the frame and key already in the host buffers (no sync)."""
        if self._graph is not None:
            self._wp.capture_launch(self._graph)
        else:
            self._stages()

    def step(self, frame_bgr, lut, *, top_mask, bottom_mask, frame_index: int) -> np.ndarray:
        """Predict, weight, resample and estimate every target on one frame.

        Returns
        -------
        (T, 9) float64, columns ``params.DET_FIELDS``.
        """
        frame, lut, top_mask, bottom_mask = checked_step_inputs(
            self, frame_bgr, lut, top_mask=top_mask, bottom_mask=bottom_mask)
        self._upload_config(lut, top_mask, bottom_mask)
        # The one per-frame host copy: into pinned memory (CUDA) or the device array (CPU).
        np.copyto(self._frame_np, frame)
        self._ctrl_np[0] = rng.frame_key(self.seed, int(frame_index))
        srch = self._search
        srch.run(frame, lut, top_mask=top_mask, bottom_mask=bottom_mask, seed=self.seed,
                 frame_index=int(frame_index), lost=self._lost_np)
        np.copyto(self._seed_count_np, srch.counts)
        for t in np.flatnonzero(srch.counts):
            self._seeds_np[t] = srch.seeds[t]
        self.launch()
        self._wp.synchronize_device(self.device)
        self._lost_np[:] = self._det_np[:, 5] == 0.0
        return self._det_np.copy()
