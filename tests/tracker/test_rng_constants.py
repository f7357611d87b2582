"""The counter-based RNG and the shared constants: C and NumPy agree draw for draw."""

import numpy as np
import pytest
from colloc.tracker._colloc_pf import ffi, lib

from colloc.tracker import params, rng


def c_fill(seed, frame, g0, count, k):
    out = np.empty(count, dtype=np.uint32)
    assert lib.colloc_rng_fill(seed, frame, g0, count, k, ffi.from_buffer("uint32_t[]", out)) == 0
    return out


@pytest.mark.parametrize("seed,frame,g0,k", [(0, 0, 0, 0), (1, 7, 4096, 3),
                                             (0xFFFFFFFF, 0xFFFFFFFF, 2**32 - 600, 8)])
def test_c_draws_equal_numpy(seed, frame, g0, k):
    n = 500
    g = (np.arange(n, dtype=np.uint64) + g0) & 0xFFFFFFFF
    expect = rng.draw(rng.particle_key(rng.frame_key(seed, frame), g.astype(np.uint32)), k)
    np.testing.assert_array_equal(c_fill(seed, frame, g0 & 0xFFFFFFFF, n, k), expect)


def test_mix32_known_value():
    # mix32 by hand in Python ints, as a check independent of NumPy's uint32 wrapping
    def mix(x):
        x ^= x >> 16
        x = (x * 0x7FEB352D) & 0xFFFFFFFF
        x ^= x >> 15
        x = (x * 0x846CA68B) & 0xFFFFFFFF
        return x ^ (x >> 16)

    for x in (0, 1, 0x9E3779B9, 0xFFFFFFFF, 123456789):
        assert int(rng.mix32(x)) == mix(x)


def test_normal_and_uniform_moments():
    h = c_fill(3, 1, 0, 200_000, 0)
    z = rng.normal(h)
    u = rng.uniform(h)
    assert z.dtype == np.float32 and u.dtype == np.float32
    assert abs(float(z.mean())) < 0.01 and abs(float(z.var()) - 1.0) < 0.01
    assert float(np.abs(z).max()) <= 3.46
    assert 0.0 <= float(u.min()) and float(u.max()) < 1.0 and abs(float(u.mean()) - 0.5) < 0.005


def test_draws_depend_on_every_key():
    base = c_fill(1, 2, 0, 64, 0)
    for other in (c_fill(2, 2, 0, 64, 0), c_fill(1, 3, 0, 64, 0), c_fill(1, 2, 64, 64, 0),
                  c_fill(1, 2, 0, 64, 1)):
        assert np.mean(base == other) < 0.05


def test_header_constants_match_params():
    assert lib.COLLOC_LUT_SIZE == params.LUT_SIZE
    assert lib.COLLOC_N_DRAWS == params.N_DRAWS
    assert lib.COLLOC_DET_FIELDS == len(params.DET_FIELDS)
    assert lib.COLLOC_STATE_ROWS == len(params.STATE_ROWS)
    assert lib.COLLOC_PATTERN_POINTS == len(params.PATTERN)
    pattern = np.array(ffi.unpack(lib.colloc_pf_pattern, 8), dtype=np.float32).reshape(4, 2)
    np.testing.assert_array_equal(pattern, params.PATTERN)
