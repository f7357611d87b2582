"""Warp backend of the colour-pair particle filter (docs/tracker-kernel.md), on "cpu" or "cuda".

One step runs each stage over all T x N particles in one launch: (classify the frame through the
LUT, CUDA only), predict + weight, an int32 prefix sum (``wp.utils.array_scan``), per-block
source bounds, resample + block partial sums of the estimate, and a per-target finalise. The
estimate uses tile reductions (one partial per block, then a tree over the partials), never
atomics on one address, so results are deterministic run to run. On CUDA the whole step, frame
upload and detection download included, is captured once into a CUDA graph; a step is then one
host copy into pinned memory, one graph launch and one synchronise. Buffers are allocated in
``__init__``/``init``, never per frame.

Float arithmetic follows the spec's operation order with FMA contraction off (module option
``fuse_fp=False``), so states match the C and NumPy backends to float rounding and random draws
match bit for bit. Warp is imported lazily: this module imports without it.
"""


import functools
import math
import types

import numpy as np

from colloc.tracker import rng
from colloc.tracker.backend import checked_step_inputs
from colloc.tracker.params import INIT_FRAME, LUT_SIZE, PATTERN, PFParams

# Resample + reduce: threads per block and outputs per thread (a block owns block*per_thread
# contiguous outputs). Warp runs CPU blocks as one thread (block_dim 1): long runs there.
# On CUDA more outputs per thread pay once N fills the GPU (H100, dev G/s at 256 threads:
# per-thread 4/8/16 gave 0.83/0.78/0.62 at N=64K, 7.38/7.67/6.46 at 1M, 10.6/11.2/11.5 at 4M).
_CUDA_THREADS = 256
_CUDA_PER_THREAD = ((1 << 17, 4), (1 << 21, 8), (1 << 62, 16))  # (N up to, outputs/thread)
_CPU_PER_THREAD = 1024
_PARTIALS = 7  # per block: sum x, sum y, sum xx, sum xy, sum yy, sum s, hits


def _cuda_per_thread(n: int) -> int:
    return next(per for limit, per in _CUDA_PER_THREAD if n <= limit)


def _import_warp():
    try:
        import warp as wp
    except ImportError as exc:  # the gpu extra is optional
        raise ImportError("the Warp backend needs warp-lang: pip install 'colloc[gpu]'") from exc
    if wp.config.log_level <= wp.LOG_INFO:  # keep stdout clean (``colloc track --jsonl``)
        wp.config.log_level = wp.LOG_WARNING
    return wp


def default_device() -> str:
    """``"cuda:0"`` when Warp sees a CUDA device, else ``"cpu"``."""
    wp = _import_warp()
    return "cuda:0" if wp.is_cuda_available() else "cpu"


def available_devices() -> list[str]:
    """Every Warp device name usable here (``"cpu"`` first)."""
    wp = _import_warp()
    return [str(d) for d in wp.get_devices()]


@functools.cache
def _kernels() -> types.SimpleNamespace:
    """Build the Warp functions and kernels once per process (one Warp module, one compile)."""
    wp = _import_warp()
    # Same float rounding as C's -ffp-contract=off; no gradients needed.
    wp.set_module_options({"fuse_fp": False, "enable_backward": False})

    GOLDEN = wp.constant(wp.uint32(0x9E3779B9))
    PARTICLE_MUL = wp.constant(wp.uint32(0x85EBCA6B))
    MIX_1 = wp.constant(wp.uint32(0x7FEB352D))
    MIX_2 = wp.constant(wp.uint32(0x846CA68B))
    NORMAL_SCALE = wp.constant(wp.float32(float.fromhex("0x1.bb688cp-8")))  # 1/sqrt(21845)
    UNIFORM_SCALE = wp.constant(wp.float32(2.0**-24))
    RESAMPLE_G = wp.constant(wp.uint32(0xFFFFFFFF))

    # --- the counter-based RNG (uint32 arithmetic wraps, as in C) ------------------------
    @wp.func
    def mix32(x: wp.uint32):
        x = x ^ (x >> wp.uint32(16))
        x = x * MIX_1
        x = x ^ (x >> wp.uint32(15))
        x = x * MIX_2
        x = x ^ (x >> wp.uint32(16))
        return x

    @wp.func
    def frame_key(seed: wp.uint32, frame: wp.uint32):
        return mix32(mix32(seed ^ GOLDEN) ^ frame)

    @wp.func
    def particle_key(fkey: wp.uint32, g: wp.uint32):
        return mix32(fkey ^ (g * PARTICLE_MUL))

    @wp.func
    def draw(pkey: wp.uint32, k: wp.uint32):
        return mix32(pkey + k * GOLDEN)

    @wp.func
    def uniform(h: wp.uint32):
        return wp.float32(h >> wp.uint32(8)) * UNIFORM_SCALE

    @wp.func
    def normal(h: wp.uint32):
        # Irwin-Hall over the four bytes: exact in integers.
        b = (h & wp.uint32(0xFF)) + ((h >> wp.uint32(8)) & wp.uint32(0xFF))
        b = b + ((h >> wp.uint32(16)) & wp.uint32(0xFF)) + (h >> wp.uint32(24))
        return wp.float32(wp.int32(b) - 510) * NORMAL_SCALE

    @wp.kernel
    def k_rng(seed: wp.uint32, frame: wp.uint32, g0: wp.uint32, k: wp.uint32,
              raw: wp.array(dtype=wp.uint32), uni: wp.array(dtype=wp.float32),
              nrm: wp.array(dtype=wp.float32)):
        tid = wp.tid()
        h = draw(particle_key(frame_key(seed, frame), g0 + wp.uint32(tid)), k)
        raw[tid] = h
        uni[tid] = uniform(h)
        nrm[tid] = normal(h)

    # --- init --------------------------------------------------------------------------
    @wp.kernel
    def k_init(state: wp.array3d(dtype=wp.float32), lost: wp.array(dtype=wp.uint8),
               fkey: wp.uint32, n: int, width: float, height: float,
               s_min: float, s_max: float):
        tid = wp.tid()
        t = tid // n
        i = tid - t * n
        key = particle_key(fkey, wp.uint32(tid))
        state[t, 0, i] = uniform(draw(key, wp.uint32(6))) * width
        state[t, 1, i] = uniform(draw(key, wp.uint32(7))) * height
        state[t, 2, i] = 0.0
        state[t, 3, i] = 0.0
        state[t, 4, i] = s_min + uniform(draw(key, wp.uint32(8))) * (s_max - s_min)
        if i == 0:
            lost[t] = wp.uint8(1)

    # --- weight: colour bits of one pixel -----------------------------------------------
    @wp.func
    def lut_index(frame: wp.array3d(dtype=wp.uint8), iy: int, ix: int):
        b = wp.int32(frame[iy, ix, 0])
        g = wp.int32(frame[iy, ix, 1])
        r = wp.int32(frame[iy, ix, 2])
        return ((b >> 3) << 10) | ((g >> 3) << 5) | (r >> 3)

    @wp.func
    def pixel_bits(frame: wp.array3d(dtype=wp.uint8), lut: wp.array(dtype=wp.uint16),
                   bits_img: wp.array2d(dtype=wp.uint16), use_bits_img: int,
                   ix: int, iy: int, width: int, height: int):
        # A pixel outside the image carries no colour bit.
        bits = int(0)  # noqa: UP018 (Warp: a dynamic, mutable variable)
        if ix >= 0 and ix < width and iy >= 0 and iy < height:
            if use_bits_img != 0:
                bits = wp.int32(bits_img[iy, ix])
            else:
                bits = wp.int32(lut[lut_index(frame, iy, ix)])
        return bits

    @wp.kernel
    def k_classify(frame: wp.array3d(dtype=wp.uint8), lut: wp.array(dtype=wp.uint16),
                   bits_img: wp.array2d(dtype=wp.uint16), width: int):
        # GPU path: the LUT lookup once per pixel, so each particle test is one 2-byte load.
        tid = wp.tid()
        iy = tid // width
        ix = tid - iy * width
        bits_img[iy, ix] = lut[lut_index(frame, iy, ix)]

    # --- predict + weight --------------------------------------------------------------
    @wp.kernel
    def k_predict_weight(state_in: wp.array3d(dtype=wp.float32),
                         state_out: wp.array3d(dtype=wp.float32),
                         weight: wp.array(dtype=wp.int32), hit: wp.array(dtype=wp.uint8),
                         lost: wp.array(dtype=wp.uint8), ctrl: wp.array(dtype=wp.uint32),
                         frame: wp.array3d(dtype=wp.uint8), lut: wp.array(dtype=wp.uint16),
                         bits_img: wp.array2d(dtype=wp.uint16), use_bits_img: int,
                         top_mask: wp.array(dtype=wp.uint16),
                         bottom_mask: wp.array(dtype=wp.uint16),
                         pattern: wp.array(dtype=wp.vec2), n: int, width: int, height: int,
                         sigma_pos: float, sigma_pos_lost: float, sigma_vel: float,
                         damping: float, sigma_scale: float, s_min: float, s_max: float,
                         reseed_fraction: float, w_hi: int, w_lo: int):
        tid = wp.tid()
        t = tid // n
        i = tid - t * n
        key = particle_key(ctrl[0], wp.uint32(tid))
        is_lost = lost[t] != wp.uint8(0)
        sigma = sigma_pos
        if is_lost:
            sigma = sigma_pos_lost
        x = state_in[t, 0, i]
        y = state_in[t, 1, i]
        vx = state_in[t, 2, i]
        vy = state_in[t, 3, i]
        s = state_in[t, 4, i]
        x = x + vx + sigma * normal(draw(key, wp.uint32(0)))
        y = y + vy + sigma * normal(draw(key, wp.uint32(1)))
        vx = damping * vx + sigma_vel * normal(draw(key, wp.uint32(2)))
        vy = damping * vy + sigma_vel * normal(draw(key, wp.uint32(3)))
        s = s * (1.0 + sigma_scale * normal(draw(key, wp.uint32(4))))
        s = wp.min(wp.max(s, s_min), s_max)
        fw = float(width)
        fh = float(height)
        reseed = False
        if is_lost:  # the reseed draws are needed only while the target is lost
            reseed = uniform(draw(key, wp.uint32(5))) < reseed_fraction
        if reseed:
            x = uniform(draw(key, wp.uint32(6))) * fw
            y = uniform(draw(key, wp.uint32(7))) * fh
            vx = 0.0
            vy = 0.0
            s = s_min + uniform(draw(key, wp.uint32(8))) * (s_max - s_min)
        x = wp.min(wp.max(x, 0.0), fw - 1.0)
        y = wp.min(wp.max(y, 0.0), fh - 1.0)
        state_out[t, 0, i] = x
        state_out[t, 1, i] = y
        state_out[t, 2, i] = vx
        state_out[t, 3, i] = vy
        state_out[t, 4, i] = s

        top = wp.int32(top_mask[t])
        bottom = wp.int32(bottom_mask[t])
        ok = int(1)  # noqa: UP018
        for k in range(4):
            p = pattern[k]
            ix = int(wp.floor(x + p[0] * s))
            above = pixel_bits(frame, lut, bits_img, use_bits_img, ix,
                               int(wp.floor(y - p[1] * s)), width, height)
            below = pixel_bits(frame, lut, bits_img, use_bits_img, ix,
                               int(wp.floor(y + p[1] * s)), width, height)
            if (above & top) == 0 or (below & bottom) == 0:
                ok = 0
        hit[tid] = wp.uint8(ok)
        w = w_lo
        if ok != 0:
            w = w_hi
        weight[tid] = w

    # --- systematic resampling over a global int32 prefix sum ----------------------------
    @wp.func
    def target_cum(cum: wp.array(dtype=wp.int32), base: int, j: int, offset: wp.uint32):
        # The global scan may wrap past 2^31; per-target differences are exact mod 2^32
        # because each target's total is < 2^31 (PFParams.validate).
        return wp.uint32(cum[base + j]) - offset

    @wp.func
    def target_offset(cum: wp.array(dtype=wp.int32), base: int):
        off = wp.uint32(0)
        if base > 0:
            off = wp.uint32(cum[base - 1])
        return off

    @wp.func
    def resample_r(fkey: wp.uint32, t: int, total: wp.uint32):
        h = draw(particle_key(fkey, RESAMPLE_G - wp.uint32(t)), wp.uint32(0))
        return (wp.uint64(h) * wp.uint64(total)) >> wp.uint64(32)

    @wp.func
    def div_exact(num: wp.uint64, n: int, inv_n: wp.float64):
        # floor(num / n) without a 64-bit integer division (slow on GPUs): num < 2^54 and
        # the quotient < 2^31, so the float64 estimate is off by at most one; fix it exactly.
        q = wp.int64(wp.float64(num) * inv_n)
        rem = wp.int64(num) - q * wp.int64(n)
        if rem < wp.int64(0):
            q = q - wp.int64(1)
        elif rem >= wp.int64(n):
            q = q + wp.int64(1)
        return wp.uint64(q)

    @wp.func
    def systematic_source(cum: wp.array(dtype=wp.int32), base: int, offset: wp.uint32,
                          total: wp.uint32, r: wp.uint64, i: int, n: int, inv_n: wp.float64,
                          lo: int, hi: int):
        # pos_i = (i*total + R) / N; the smallest j in [lo, hi] with cum[j] > pos_i. The caller
        # guarantees the answer lies there: [0, N-1] always does, since pos_i < total.
        pos = div_exact(wp.uint64(i) * wp.uint64(total) + r, n, inv_n)
        while lo < hi:
            mid = (lo + hi) >> 1
            if wp.uint64(target_cum(cum, base, mid, offset)) > pos:
                hi = mid
            else:
                lo = mid + 1
        return lo

    @wp.kernel
    def k_sources(cum: wp.array(dtype=wp.int32), fkey: wp.uint32, n: int,
                  src: wp.array(dtype=wp.int32)):
        tid = wp.tid()
        t = tid // n
        i = tid - t * n
        base = t * n
        off = target_offset(cum, base)
        total = target_cum(cum, base, n - 1, off)
        inv_n = wp.float64(1.0) / wp.float64(n)
        src[tid] = systematic_source(cum, base, off, total, resample_r(fkey, t, total), i, n,
                                     inv_n, 0, n - 1)

    @wp.kernel
    def k_block_bounds(cum: wp.array(dtype=wp.int32), ctrl: wp.array(dtype=wp.uint32), n: int,
                       chunk: int, bounds: wp.array2d(dtype=wp.int32)):
        # bounds[t, b] = source of block b's first output; bounds[t, nblocks] = N - 1. Sources
        # are monotone in the output index, so block b's sources lie in [bounds[b], bounds[b+1]].
        tid = wp.tid()
        nb1 = bounds.shape[1]
        t = tid // nb1
        b = tid - t * nb1
        base = t * n
        start = b * chunk
        j = n - 1
        if start < n:
            off = target_offset(cum, base)
            total = target_cum(cum, base, n - 1, off)
            inv_n = wp.float64(1.0) / wp.float64(n)
            j = systematic_source(cum, base, off, total, resample_r(ctrl[0], t, total), start,
                                  n, inv_n, 0, n - 1)
        bounds[t, b] = j

    @wp.kernel
    def k_resample_reduce(state_in: wp.array3d(dtype=wp.float32),
                          state_out: wp.array3d(dtype=wp.float32),
                          cum: wp.array(dtype=wp.int32), hit: wp.array(dtype=wp.uint8),
                          ctrl: wp.array(dtype=wp.uint32), n: int, chunk: int,
                          bounds: wp.array2d(dtype=wp.int32),
                          partials: wp.array3d(dtype=wp.float64)):
        t, b, lane = wp.tid()
        bd = wp.block_dim()
        base = t * n
        off = target_offset(cum, base)
        total = target_cum(cum, base, n - 1, off)
        r = resample_r(ctrl[0], t, total)
        sx = wp.float64(0.0)
        sy = wp.float64(0.0)
        sxx = wp.float64(0.0)
        sxy = wp.float64(0.0)
        syy = wp.float64(0.0)
        ss = wp.float64(0.0)
        hits = wp.float64(0.0)
        # Each block owns the contiguous outputs [start, end); k_block_bounds found the range of
        # their sources, so each output searches only that narrow (cache-resident) range.
        start = b * chunk
        end = wp.min(start + chunk, n)
        j_lo = bounds[t, b]
        j_hi = bounds[t, b + 1]
        inv_n = wp.float64(1.0) / wp.float64(n)
        i = start + lane
        while i < end:
            j = systematic_source(cum, base, off, total, r, i, n, inv_n, j_lo, j_hi)
            x = state_in[t, 0, j]
            y = state_in[t, 1, j]
            s = state_in[t, 4, j]
            state_out[t, 0, i] = x
            state_out[t, 1, i] = y
            state_out[t, 2, i] = state_in[t, 2, j]
            state_out[t, 3, i] = state_in[t, 3, j]
            state_out[t, 4, i] = s
            dx = wp.float64(x)
            dy = wp.float64(y)
            sx += dx
            sy += dy
            sxx += dx * dx
            sxy += dx * dy
            syy += dy * dy
            ss += wp.float64(s)
            hits += wp.float64(hit[base + i])  # hits of the weighting, before resampling
            i += bd
        # Block tree reductions (shared memory), one partial per block: no contended atomics.
        tx = wp.tile_sum(wp.tile(sx))
        ty = wp.tile_sum(wp.tile(sy))
        txx = wp.tile_sum(wp.tile(sxx))
        txy = wp.tile_sum(wp.tile(sxy))
        tyy = wp.tile_sum(wp.tile(syy))
        ts = wp.tile_sum(wp.tile(ss))
        th = wp.tile_sum(wp.tile(hits))
        if lane == 0:
            partials[t, b, 0] = tx[0]
            partials[t, b, 1] = ty[0]
            partials[t, b, 2] = txx[0]
            partials[t, b, 3] = txy[0]
            partials[t, b, 4] = tyy[0]
            partials[t, b, 5] = ts[0]
            partials[t, b, 6] = th[0]

    @wp.kernel
    def k_finalise(partials: wp.array3d(dtype=wp.float64), n: int,
                   spread_threshold: wp.float64, min_hit_fraction: wp.float64,
                   det: wp.array2d(dtype=wp.float64), lost: wp.array(dtype=wp.uint8)):
        t, lane = wp.tid()
        bd = wp.block_dim()
        sx = wp.float64(0.0)
        sy = wp.float64(0.0)
        sxx = wp.float64(0.0)
        sxy = wp.float64(0.0)
        syy = wp.float64(0.0)
        ss = wp.float64(0.0)
        hits = wp.float64(0.0)
        b = lane
        while b < partials.shape[1]:
            sx += partials[t, b, 0]
            sy += partials[t, b, 1]
            sxx += partials[t, b, 2]
            sxy += partials[t, b, 3]
            syy += partials[t, b, 4]
            ss += partials[t, b, 5]
            hits += partials[t, b, 6]
            b += bd
        tx = wp.tile_sum(wp.tile(sx))
        ty = wp.tile_sum(wp.tile(sy))
        txx = wp.tile_sum(wp.tile(sxx))
        txy = wp.tile_sum(wp.tile(sxy))
        tyy = wp.tile_sum(wp.tile(syy))
        ts = wp.tile_sum(wp.tile(ss))
        th = wp.tile_sum(wp.tile(hits))
        if lane == 0:
            zero = wp.float64(0.0)
            half = wp.float64(0.5)
            fn = wp.float64(n)
            u = tx[0] / fn
            v = ty[0] / fn
            # Population covariance; float64 sums keep E[x^2] - u^2 far above float32 rounding.
            cxx = wp.max(txx[0] / fn - u * u, zero)
            cxy = txy[0] / fn - u * v
            cyy = wp.max(tyy[0] / fn - v * v, zero)
            half_tr = half * (cxx + cyy)
            dcov = half * (cxx - cyy)
            lam = wp.max(half_tr + wp.sqrt(dcov * dcov + cxy * cxy), zero)
            spread = wp.sqrt(lam)
            hit_fraction = th[0] / fn
            detected = spread <= spread_threshold and hit_fraction >= min_hit_fraction
            det[t, 0] = u
            det[t, 1] = v
            det[t, 2] = spread
            det[t, 3] = ts[0] / fn
            det[t, 4] = hit_fraction
            det[t, 5] = wp.where(detected, wp.float64(1.0), zero)
            det[t, 6] = cxx
            det[t, 7] = cxy
            det[t, 8] = cyy
            lost[t] = wp.where(detected, wp.uint8(0), wp.uint8(1))

    return types.SimpleNamespace(
        k_rng=k_rng, k_init=k_init, k_classify=k_classify, k_predict_weight=k_predict_weight,
        k_sources=k_sources, k_block_bounds=k_block_bounds, k_resample_reduce=k_resample_reduce,
        k_finalise=k_finalise)


def rng_fill(seed: int, frame: int, g0: int, count: int, k: int, device=None):
    """Warp twin of C's ``colloc_rng_fill``: (raw uint32, uniform float32, normal float32) draws
    ``draw(particle_key(frame_key(seed, frame), g0 + i), k)`` for i in [0, count)."""
    wp = _import_warp()
    kern = _kernels()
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
    wp = _import_warp()
    kern = _kernels()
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

    def __init__(self, targets: int, particles: int, seed: int = 0,
                 params: PFParams | None = None, device=None, *, graph: bool | None = None,
                 classify_frame: bool | None = None, blocking: tuple[int, int] | None = None):
        if int(targets) < 1 or int(particles) < 1:
            raise ValueError("need targets >= 1 and particles >= 1")
        if int(targets) * int(particles) >= 2**31:
            raise ValueError("targets * particles must be < 2^31")
        wp = _import_warp()
        self._wp = wp
        self._k = _kernels()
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
            mark("upload")
        if self.classify_frame:
            wp.launch(k.k_classify, dim=self.width * self.height, device=d,
                      inputs=[self._frame, self._lut, self._bits_img, self.width])
            mark("classify")
        f32 = np.float32
        wp.launch(k.k_predict_weight, dim=t * n, device=d, inputs=[
            self._state_b, self._state_a, self._weight, self._hit, self._lost, self._ctrl,
            self._frame, self._lut, self._bits_img, int(self.classify_frame),
            self._top, self._bottom, self._pattern, n, self.width, self.height,
            float(f32(p.sigma_pos_px)), float(f32(p.sigma_pos_lost_px)),
            float(f32(p.sigma_vel_px)), float(f32(p.velocity_damping)),
            float(f32(p.sigma_scale_rel)), float(f32(p.scale_min_px)),
            float(f32(p.scale_max_px)), float(f32(p.reseed_fraction)),
            int(p.weight_hi), int(p.weight_lo)])
        mark("predict_weight")
        wp.utils.array_scan(self._weight, self._cum, inclusive=True)
        mark("scan")
        bd = self._block
        wp.launch(k.k_block_bounds, dim=t * (self._nblocks + 1), device=d,
                  inputs=[self._cum, self._ctrl, n, self._chunk, self._bounds])
        mark("block_bounds")
        wp.launch(k.k_resample_reduce, dim=(t, self._nblocks, bd), block_dim=bd, device=d,
                  inputs=[self._state_a, self._state_b, self._cum, self._hit, self._ctrl, n,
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

    def step(self, frame_bgr, lut, top_mask, bottom_mask, frame_index: int) -> np.ndarray:
        """Predict, weight, resample and estimate every target on one frame.

        Returns
        -------
        (T, 9) float64, columns ``params.DET_FIELDS``.
        """
        frame, lut, top_mask, bottom_mask = checked_step_inputs(
            self, frame_bgr, lut, top_mask, bottom_mask)
        self._upload_config(lut, top_mask, bottom_mask)
        # The one per-frame host copy: into pinned memory (CUDA) or the device array (CPU).
        np.copyto(self._frame_np, frame)
        self._ctrl_np[0] = rng.frame_key(self.seed, int(frame_index))
        self.launch()
        self._wp.synchronize_device(self.device)
        return self._det_np.copy()
