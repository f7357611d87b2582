"""The Warp kernels of the colour-pair particle filter (docs/tracker-kernel.md), one Warp module
(one compile); colloc/tracker/warp.py launches them. Imports warp, so warp.py loads it only
through ``kernels()``. Float arithmetic follows the spec's operation order with FMA contraction
off (this module's option ``fuse_fp=False``, which also governs the warp_rng functions the
kernels call: a ``wp.func`` is compiled into the calling kernel's module).
"""

import numpy as np

from colloc.tracker.params import PFParams
from colloc.tracker.warp import import_warp
from colloc.tracker.warp_rng import draw, frame_key, normal, particle_key, uniform

wp = import_warp()
# Same float rounding as C's -ffp-contract=off; no gradients needed.
wp.set_module_options({"fuse_fp": False, "enable_backward": False})

RESAMPLE_G = wp.constant(wp.uint32(0xFFFFFFFF))


@wp.kernel
def k_rng(seed: wp.uint32, frame: wp.uint32, g0: wp.uint32, k: wp.uint32,
          raw: wp.array(dtype=wp.uint32), uni: wp.array(dtype=wp.float32),
          nrm: wp.array(dtype=wp.float32)):
    tid = wp.tid()
    h = draw(particle_key(frame_key(seed, frame), g0 + wp.uint32(tid)), k)
    raw[tid] = h
    uni[tid] = uniform(h)
    nrm[tid] = normal(h)


# --- init ----------------------------------------------------------------------------------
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


# --- weight: colour bits of one pixel -------------------------------------------------------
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


# --- predict + weight ----------------------------------------------------------------------
@wp.struct
class FilterParams:
    """PFParams' predict and weight tunables as k_predict_weight reads them (float32, int32)."""

    sigma_pos: wp.float32
    sigma_pos_lost: wp.float32
    sigma_vel: wp.float32
    damping: wp.float32
    sigma_scale: wp.float32
    s_min: wp.float32
    s_max: wp.float32
    reseed_fraction: wp.float32
    w_hi: wp.int32
    w_lo: wp.int32


def filter_params(p: PFParams) -> FilterParams:
    """The kernel's copy of ``p``: each float rounded to float32 once, as C's params hold it."""
    f32 = np.float32
    fp = FilterParams()
    fp.sigma_pos = float(f32(p.sigma_pos_px))
    fp.sigma_pos_lost = float(f32(p.sigma_pos_lost_px))
    fp.sigma_vel = float(f32(p.sigma_vel_px))
    fp.damping = float(f32(p.velocity_damping))
    fp.sigma_scale = float(f32(p.sigma_scale_rel))
    fp.s_min = float(f32(p.scale_min_px))
    fp.s_max = float(f32(p.scale_max_px))
    fp.reseed_fraction = float(f32(p.reseed_fraction))
    fp.w_hi = int(p.weight_hi)
    fp.w_lo = int(p.weight_lo)
    return fp


@wp.kernel
def k_predict_weight(state_in: wp.array3d(dtype=wp.float32),
                     state_out: wp.array3d(dtype=wp.float32),
                     weight: wp.array(dtype=wp.int32), hit: wp.array(dtype=wp.uint8),
                     lost: wp.array(dtype=wp.uint8), ctrl: wp.array(dtype=wp.uint32),
                     frame: wp.array3d(dtype=wp.uint8), lut: wp.array(dtype=wp.uint16),
                     bits_img: wp.array2d(dtype=wp.uint16), use_bits_img: int,
                     top_mask: wp.array(dtype=wp.uint16),
                     bottom_mask: wp.array(dtype=wp.uint16),
                     pattern: wp.array(dtype=wp.vec2), prm: FilterParams,
                     seeds: wp.array3d(dtype=wp.float32),
                     seed_count: wp.array(dtype=wp.int32)):
    # size: a Warp kernel takes each array as its own argument (14 here); the tunables are one
    # FilterParams struct and N, W, H come from the arrays' shapes.
    n = state_in.shape[2]
    width = frame.shape[1]
    height = frame.shape[0]
    tid = wp.tid()
    t = tid // n
    i = tid - t * n
    key = particle_key(ctrl[0], wp.uint32(tid))
    is_lost = lost[t] != wp.uint8(0)
    sigma = prm.sigma_pos
    if is_lost:
        sigma = prm.sigma_pos_lost
    x = state_in[t, 0, i]
    y = state_in[t, 1, i]
    vx = state_in[t, 2, i]
    vy = state_in[t, 3, i]
    s = state_in[t, 4, i]
    x = x + vx + sigma * normal(draw(key, wp.uint32(0)))
    y = y + vy + sigma * normal(draw(key, wp.uint32(1)))
    vx = prm.damping * vx + prm.sigma_vel * normal(draw(key, wp.uint32(2)))
    vy = prm.damping * vy + prm.sigma_vel * normal(draw(key, wp.uint32(3)))
    s = s * (1.0 + prm.sigma_scale * normal(draw(key, wp.uint32(4))))
    s = wp.min(wp.max(s, prm.s_min), prm.s_max)
    fw = float(width)
    fh = float(height)
    reseed = False
    if is_lost:  # the reseed draws are needed only while the target is lost
        reseed = uniform(draw(key, wp.uint32(5))) < prm.reseed_fraction
    if reseed:
        x = uniform(draw(key, wp.uint32(6))) * fw
        y = uniform(draw(key, wp.uint32(7))) * fh
        vx = 0.0
        vy = 0.0
        s = prm.s_min + uniform(draw(key, wp.uint32(8))) * (prm.s_max - prm.s_min)
    x = wp.min(wp.max(x, 0.0), fw - 1.0)
    y = wp.min(wp.max(y, 0.0), fh - 1.0)
    if i < seed_count[t]:  # the search's seeds (host-drawn, spec "Search") replace predict's
        x = seeds[t, 0, i]
        y = seeds[t, 1, i]
        vx = 0.0
        vy = 0.0
        s = seeds[t, 2, i]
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
    w = prm.w_lo
    if ok != 0:
        w = prm.w_hi
    weight[tid] = w


# --- systematic resampling over a global int32 prefix sum ------------------------------------
@wp.struct
class TargetDraw:
    """One target's systematic draw over the global scan: what every output's search needs."""

    base: int  # global index of the target's first particle (t * N)
    offset: wp.uint32  # the scan just before the target (0 for the first)
    total: wp.uint32  # the target's weight total
    r: wp.uint64  # the draw's offset R in [0, total)
    n: int  # particles per target N
    inv_n: wp.float64  # 1 / N, for div_exact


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
def target_draw(cum: wp.array(dtype=wp.int32), fkey: wp.uint32, t: int, n: int):
    d = TargetDraw()
    d.base = t * n
    d.offset = target_offset(cum, d.base)
    d.total = target_cum(cum, d.base, n - 1, d.offset)
    d.r = resample_r(fkey, t, d.total)
    d.n = n
    d.inv_n = wp.float64(1.0) / wp.float64(n)
    return d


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
def systematic_source(cum: wp.array(dtype=wp.int32), d: TargetDraw, i: int, lo: int, hi: int):
    # pos_i = (i*total + R) / N; the smallest j in [lo, hi] with cum[j] > pos_i. The caller
    # guarantees the answer lies there: [0, N-1] always does, since pos_i < total.
    pos = div_exact(wp.uint64(i) * wp.uint64(d.total) + d.r, d.n, d.inv_n)
    while lo < hi:
        mid = (lo + hi) >> 1
        if wp.uint64(target_cum(cum, d.base, mid, d.offset)) > pos:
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
    src[tid] = systematic_source(cum, target_draw(cum, fkey, t, n), i, 0, n - 1)


@wp.kernel
def k_block_bounds(cum: wp.array(dtype=wp.int32), ctrl: wp.array(dtype=wp.uint32), n: int,
                   chunk: int, bounds: wp.array2d(dtype=wp.int32)):
    # bounds[t, b] = source of block b's first output; bounds[t, nblocks] = N - 1. Sources
    # are monotone in the output index, so block b's sources lie in [bounds[b], bounds[b+1]].
    tid = wp.tid()
    nb1 = bounds.shape[1]
    t = tid // nb1
    b = tid - t * nb1
    start = b * chunk
    j = n - 1
    if start < n:
        j = systematic_source(cum, target_draw(cum, ctrl[0], t, n), start, 0, n - 1)
    bounds[t, b] = j


@wp.kernel
def k_resample_reduce(state_in: wp.array3d(dtype=wp.float32),
                      state_out: wp.array3d(dtype=wp.float32),
                      cum: wp.array(dtype=wp.int32), hit: wp.array(dtype=wp.uint8),
                      ctrl: wp.array(dtype=wp.uint32), chunk: int,
                      bounds: wp.array2d(dtype=wp.int32),
                      partials: wp.array3d(dtype=wp.float64)):
    t, b, lane = wp.tid()
    bd = wp.block_dim()
    n = state_in.shape[2]
    d = target_draw(cum, ctrl[0], t, n)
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
    i = start + lane
    while i < end:
        j = systematic_source(cum, d, i, j_lo, j_hi)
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
        hits += wp.float64(hit[d.base + i])  # hits of the weighting, before resampling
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
