"""The Warp functions and kernels of the colour-pair particle filter (docs/tracker-kernel.md),
built once per process; colloc/tracker/warp.py launches them. Float arithmetic follows the
spec's operation order with FMA contraction off (this module's option ``fuse_fp=False``).
"""

import functools
import types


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
def kernels() -> types.SimpleNamespace:
    """Build the Warp functions and kernels once per process (one Warp module, one compile)."""
    wp = import_warp()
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
                         reseed_fraction: float, w_hi: int, w_lo: int,
                         seeds: wp.array3d(dtype=wp.float32),
                         seed_count: wp.array(dtype=wp.int32)):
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
