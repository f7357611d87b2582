"""Systematic resampling (exact in integers) and C vs NumPy state parity, frame by frame."""

import numpy as np
import pytest
from _scenes import block_scene, pair_masks
from colloc.tracker._colloc_pf import lib

from colloc.tracker import rng
from colloc.tracker.native import NativeBackend
from colloc.tracker.params import PFParams
from colloc.tracker.reference import NumpyBackend


def python_resample(weights, total_key_h):
    """The spec's step 3 in Python integers, one target."""
    w = [int(x) for x in weights]
    n = len(w)
    cum, acc = [], 0
    for x in w:
        acc += x
        cum.append(acc)
    total = cum[-1]
    r = (total_key_h * total) >> 32
    out, j = [], 0
    for i in range(n):
        pos = (i * total + r) // n
        while cum[j] <= pos:
            j += 1
        out.append(j)
    return np.array(out)


def resample_numpy(weights, seed=5, frame=3):
    # weight_hi only bounds N here: the weights are given directly
    b = NumpyBackend(len(weights), weights.shape[1], seed=seed, params=PFParams(weight_hi=1))
    return b._resample(weights, rng.frame_key(seed, frame))


def test_identity_on_equal_weights():
    w = np.full((3, 1000), 7, dtype=np.uint32)
    np.testing.assert_array_equal(resample_numpy(w), np.tile(np.arange(1000), (3, 1)))


def test_proportions_within_one_copy():
    g = np.random.default_rng(1)
    n = 2000
    w = np.where(g.random((2, n)) < 0.3, 256, 1).astype(np.uint32)
    src = resample_numpy(w)
    for t in range(2):
        copies = np.bincount(src[t], minlength=n)
        expect = n * w[t] / w[t].sum()
        assert np.all(np.abs(copies - expect) < 1.0)
        assert np.all(np.diff(src[t]) >= 0)  # systematic resampling keeps order


@pytest.mark.parametrize("n,whi", [(1000, 256), (1 << 19, 4095)])
def test_exact_against_python_integers(n, whi):
    # the second case takes the cumulative total close to 2^31
    g = np.random.default_rng(n)
    w = np.where(g.random((1, n)) < 0.9, whi, 1).astype(np.uint32)
    seed, frame = 5, 3
    h = int(rng.draw(rng.particle_key(rng.frame_key(seed, frame), np.uint32(0xFFFFFFFF)), 0))
    expect = python_resample(w[0], h)
    np.testing.assert_array_equal(resample_numpy(w, seed, frame)[0], expect)


def run_both(frames, targets, n, params=None, simd=2, seed=3, n_frames=6):
    nb, cb = (NumpyBackend(targets, n, seed, params=params),
              NativeBackend(targets, n, seed, params=params))
    top, bottom = pair_masks(targets)
    had = lib.colloc_pf_simd(-1)
    lib.colloc_pf_simd(simd)
    try:
        for b in (nb, cb):
            b.init(frames[0][0].shape[1], frames[0][0].shape[0])
        for f in range(n_frames):
            frame, lut = frames[f % len(frames)]
            dn = nb.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
            dc = cb.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
            np.testing.assert_array_equal(cb.state, nb.state, err_msg=f"frame {f}")
            np.testing.assert_array_equal(cb.lost, nb.lost)
            np.testing.assert_allclose(dc, dn, rtol=1e-9, atol=1e-6)
    finally:
        lib.colloc_pf_simd(had)
    return dc


@pytest.mark.parametrize("simd", [0, 1, 2], ids=["portable", "avx2", "avx512"])
def test_c_matches_numpy_bit_for_bit(simd):
    if lib.colloc_pf_simd(-1) < simd and simd > 0:
        pytest.skip("this CPU lacks that instruction set")
    frames = [block_scene(seed=k, centre=(150 + 4 * k, 120 + 2 * k)) for k in range(3)]
    det = run_both(frames, targets=2, n=3001, simd=simd)  # not a multiple of the SIMD width
    assert det[0, 5] == 1.0 and det[1, 5] == 0.0  # green/red found, red/green absent


def test_c_matches_numpy_with_large_total():
    frames = [block_scene(seed=1)]
    run_both(frames, targets=1, n=1 << 19, params=PFParams(weight_hi=4095), n_frames=2)


def test_c_matches_numpy_at_image_borders():
    # a landmark cut by the top-left corner: pattern pixels fall outside the image
    frame, lut = block_scene(width=64, height=48, centre=(6, 4), half_width=8, band=10)
    run_both([(frame, lut)], targets=1, n=2048, params=PFParams(scale_max_px=60.0))


def c_resample(weights, seed, frame, t):
    from colloc.tracker._colloc_pf import ffi

    w = np.ascontiguousarray(weights, dtype=np.uint32)
    n = len(w)
    work = np.empty(2 * n + 1, np.uint32)
    src = np.empty(n, np.uint32)
    status = lib.colloc_pf_resample_indices(seed, frame, t, n, ffi.from_buffer("uint32_t[]", w),
                                            ffi.from_buffer("uint32_t[]", work),
                                            ffi.from_buffer("uint32_t[]", src))
    assert status == 0
    return src


@pytest.mark.parametrize("case", range(40))
def test_c_search_free_resampling_is_exact(case):
    # the C kernel finds src without a search (ceiling quotients estimated in double, then
    # corrected in integers); compare with the spec's walk in Python integers on many shapes
    g = np.random.default_rng(case)
    n = int(g.choice([1, 2, 3, 7, 64, 1000, 4096, 70001]))
    kind = case % 5
    if kind == 0:
        w = np.where(g.random(n) < g.random(), 4096, 1)
    elif kind == 1:
        w = g.integers(1, 300, n)
    elif kind == 2:
        w = np.full(n, int(g.integers(1, 1000)))
    elif kind == 3:
        w = np.ones(n, dtype=np.int64)
        w[g.integers(n)] = (2**31 - 1) - n  # one heavy particle, total at the limit
    else:
        w = g.integers(1, max(2, (2**31 - 1) // n), n)  # totals near 2^31
    seed, frame, t = int(g.integers(2**32)), int(g.integers(2**32)), int(g.integers(4))
    h = int(rng.draw(rng.particle_key(rng.frame_key(seed, frame),
                                      np.uint32(0xFFFFFFFF - t)), 0))
    np.testing.assert_array_equal(c_resample(w, seed, frame, t), python_resample(w, h))


def test_c_resampling_exact_at_half_and_whole_quotients():
    # equal weights c on n particles: the quotients (cum n - r) / total are (j + 1) - r / (n c),
    # whole numbers at r = 0 and half-integers at r = n c / 2, the cases where the C kernel's
    # rounded double estimate needs its correction step
    halves = 0
    for seed in range(300):
        n, c = (2, 1) if seed % 3 == 0 else (4, 1) if seed % 3 == 1 else (6, 3)
        w = np.full(n, c)
        h = int(rng.draw(rng.particle_key(rng.frame_key(seed, 0), np.uint32(0xFFFFFFFF)), 0))
        halves += 2 * ((h * n * c) >> 32) == n * c
        np.testing.assert_array_equal(c_resample(w, seed, 0, 0), python_resample(w, h))
    assert halves > 20  # the half-integer case did occur


def test_c_resampling_refuses_bad_weights():
    from colloc.tracker._colloc_pf import ffi

    w = np.array([1, 0, 2], np.uint32)
    work, src = np.empty(7, np.uint32), np.empty(3, np.uint32)
    args = [ffi.from_buffer("uint32_t[]", a) for a in (w, work, src)]
    assert lib.colloc_pf_resample_indices(0, 0, 0, 3, *args) == lib.COLLOC_ERR_PARAM
    w[:] = 2**30
    assert lib.colloc_pf_resample_indices(0, 0, 0, 3, *args) == lib.COLLOC_ERR_PARAM


def test_c_resampling_exact_beyond_double_precision():
    # n * total >= 2^53 takes the C kernel's 64-bit integer path instead of the double one
    n = 1 << 23
    w = np.random.default_rng(9).integers(128, 192, n).astype(np.uint32)
    assert n * int(w.sum(dtype=np.uint64)) >= 2**53
    seed, frame = 3, 5
    expect = resample_numpy(w[None, :], seed, frame)[0]
    np.testing.assert_array_equal(c_resample(w, seed, frame, 0), expect)


@pytest.mark.parametrize("simd", [0, 1, 2], ids=["portable", "avx2", "avx512"])
def test_pixel_zero_is_tested_like_any_other(simd):
    # the SIMD paths cannot read pixel (0, 0) with their 4-byte read; they take it from a
    # per-frame copy. A particle whose above pixels are all (0, 0) must still hit.
    if lib.colloc_pf_simd(-1) < simd and simd > 0:
        pytest.skip("this CPU lacks that instruction set")
    frame, lut = block_scene(width=40, height=30, seed=2, centre=(20, 15))
    frame[0, 0] = (40, 200, 40)  # green above ...
    frame[1, 0] = (30, 30, 210)  # ... red below
    params = PFParams(sigma_pos_px=0.0, sigma_vel_px=0.0, sigma_scale_rel=0.0,
                      reseed_fraction=0.0, scale_min_px=0.5)
    n = 37  # SIMD blocks plus a scalar tail
    state = np.zeros((1, 5, n), np.float32)
    state[0, 0], state[0, 1], state[0, 4] = 0.5, 1.0, 1.0
    dets = []
    had = lib.colloc_pf_simd(-1)
    try:
        lib.colloc_pf_simd(simd)
        for cls in (NativeBackend, NumpyBackend):
            b = cls(1, n, seed=1, params=params)
            b.init(40, 30)
            b.set_state(state)
            b.set_lost([0])
            dets.append(b.step(frame, lut, top_mask=[1], bottom_mask=[2], frame_index=0))
    finally:
        lib.colloc_pf_simd(had)
    assert dets[0][0, 4] == 1.0 and dets[1][0, 4] == 1.0  # every particle hit
    frame[0, 0] = (0, 0, 0)
    b = NativeBackend(1, n, seed=1, params=params)
    b.init(40, 30)
    b.set_state(state)
    b.set_lost([0])
    assert b.step(frame, lut, top_mask=[1], bottom_mask=[2], frame_index=0)[0, 4] == 0.0


@pytest.mark.parametrize("simd", [0, 1, 2], ids=["portable", "avx2", "avx512"])
def test_last_lut_entry_is_read_like_any_other(simd):
    # white (255, 255, 255) is LUT entry 32767, whose 4-byte SIMD read would pass the table's
    # end; the SIMD paths take it from a per-frame copy
    if lib.colloc_pf_simd(-1) < simd and simd > 0:
        pytest.skip("this CPU lacks that instruction set")
    from colloc.tracker.colours import NAMED, build_lut, lut_index

    lut = build_lut([NAMED["white"], NAMED["red"]])
    assert lut[lut_index(np.array([255, 255, 255]))] == 1
    frame = np.zeros((60, 80, 3), np.uint8)
    frame[10:30, 30:50] = 255
    frame[30:50, 30:50] = (30, 30, 210)
    had = lib.colloc_pf_simd(-1)
    try:
        lib.colloc_pf_simd(simd)
        backends = [NativeBackend(1, 3001, seed=4), NumpyBackend(1, 3001, seed=4)]
        for b in backends:
            b.init(80, 60)
        for f in range(8):
            dets = [b.step(frame, lut, top_mask=[1], bottom_mask=[2], frame_index=f)
                    for b in backends]
            np.testing.assert_array_equal(backends[0].state, backends[1].state)
    finally:
        lib.colloc_pf_simd(had)
    assert dets[0][0, 5] == 1.0 and abs(dets[0][0, 0] - 40) < 3 and abs(dets[0][0, 1] - 30) < 3
