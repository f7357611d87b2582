"""The global search of a lost target (docs/tracker-kernel.md, "Search"): C = NumPy bit for bit,
what it finds, and frames to re-find a landmark that reappears anywhere on a cluttered
photograph (issue 13, item 4: within 10 frames)."""

from dataclasses import replace

import numpy as np
import pytest
from _scenes import block_scene
from colloc.tracker._colloc_pf import ffi, lib

from colloc.bench import refind
from colloc.tracker import Tracker, native, rng, search
from colloc.tracker.colours import NAMED, build_lut
from colloc.tracker.params import PFParams
from colloc.unit.loop import unit_pf_params


def c_search(frame, table, params, seed, frame_index, t, n):
    """colloc_pf_search on one target: (x, y, s) of the K seeds, or None."""
    cp = native.c_params(params)
    tables = np.zeros(lib.COLLOC_CLASS_BYTES, dtype=np.uint8)
    tables[:table.size] = table
    work = np.zeros(2 * n + 1, dtype=np.uint32)
    st = np.full((5, n), -7.0, dtype=np.float32)
    img = ffi.new("colloc_image *")
    img.pixels = ffi.from_buffer("const uint8_t[]", frame)
    img.width, img.height, img.row_stride = frame.shape[1], frame.shape[0], frame.strides[0]
    seeded = ffi.new("uint32_t *")
    native.check("colloc_pf_search", lib.colloc_pf_search(
        cp, seed, frame_index, t, n, img, native._ptr("const uint8_t *", tables),
        native._ptr("uint32_t *", work), native._ptr("float *", st), seeded))
    k = int(seeded[0])
    assert np.all(st[:, k:] == -7.0)  # only columns [0, K) are written
    if k == 0:
        return None
    assert np.all(st[2:4, :k] == 0.0)
    return st[0, :k], st[1, :k], st[4, :k]


def striped(width, height, period, seed=0):
    """Noise with green-over-red horizontal stripes: transitions almost everywhere."""
    g = np.random.default_rng(seed)
    frame = g.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    rows = (np.arange(height) // period) % 2 == 0
    frame[rows] = (40, 200, 40)
    frame[~rows] = (30, 30, 210)
    frame[:, g.random(width) < 0.3] = 0  # columns without any colour
    return frame


LUT = build_lut([NAMED["green"], NAMED["red"]])
TABLE = search.class_table(LUT, 1, 2)


@pytest.mark.parametrize("n,frac,step", [(256, 0.25, 4), (1000, 0.1, 3), (64, 1.0, 1),
                                         (4096, 0.25, 5), (300, 0.5, 2)])
@pytest.mark.parametrize("scene", ["block", "stripes", "stripes_fine"])
@pytest.mark.parametrize("simd", [0, 2])  # the portable scan and the best the CPU has
def test_c_search_equals_numpy(n, frac, step, scene, simd):
    had = lib.colloc_pf_simd(-1)
    lib.colloc_pf_simd(simd)
    try:
        check_c_search_equals_numpy(n, frac, step, scene)
    finally:
        lib.colloc_pf_simd(had)


def check_c_search_equals_numpy(n, frac, step, scene):
    if scene == "block":
        frame, _ = block_scene(width=203, height=117, centre=(200, 60), half_width=6, band=9)
    else:  # many candidates: more than the K seeds, and past the 2 N cap for small N
        frame = striped(203, 117, 3 if scene == "stripes_fine" else 7)
    params = replace(PFParams.for_particles(n), search_fraction=frac, search_step_px=step)
    found = 0
    for t, frame_index in ((0, 0), (3, 17), (1, 5), (2, 8)):  # both row parities
        got_c = c_search(frame, TABLE, params, 11, frame_index, t, n)
        got_np = search.search(frame, TABLE, params, fkey=rng.frame_key(11, frame_index), t=t,
                               particles=n, frame_index=frame_index)
        assert (got_c is None) == (got_np is None)
        if got_np is None:
            continue
        found += 1
        for a, b in zip(got_c, got_np, strict=True):
            assert a.dtype == b.dtype == np.float32
            np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
        x, y, s = got_np
        assert x.size == search.seed_count(frac, n)
        assert x.min() >= 0 and x.max() <= frame.shape[1] - 1 and y.max() <= frame.shape[0] - 1
        assert s.min() >= params.scale_min_px and s.max() <= params.scale_max_px
    assert found >= 2


def test_search_finds_the_landmark_and_nothing_without_one():
    frame = np.full((240, 320, 3), 128, dtype=np.uint8)  # grey: no colour but the block's
    frame[64:70, 246:254] = (40, 200, 40)  # green over red, transition at row 70
    frame[70:76, 246:254] = (30, 30, 210)
    params = PFParams.for_particles(1024)
    x, y, s = search.search(frame, TABLE, params, fkey=rng.frame_key(1, 2), t=0, particles=1024,
                            frame_index=2)
    # grid columns 246 and 250 see it, row 66 green over row 70 red: seeds in those cells
    assert np.all((x >= 244) & (x < 252)) and np.all((y >= 66) & (y < 70))
    assert s.max() <= 2 * 4 / 0.75 + 1e-4  # bands one grid row tall: s bounded by the band
    assert search.search(frame, search.class_table(LUT, 2, 1), params, fkey=0, t=0, particles=1024,
                         frame_index=2) is None
    # grid row 66 is even: on odd frames the other rows are scanned
    assert search.search(frame, TABLE, params, fkey=0, t=0, particles=1024, frame_index=3) is None
    off = replace(params, search_fraction=0.0)
    assert search.search(frame, TABLE, off, fkey=0, t=0, particles=1024, frame_index=2) is None
    assert c_search(frame, TABLE, off, 0, 0, 0, 1024) is None
    flat = np.zeros((1, 320, 3), dtype=np.uint8)  # under two grid rows: no search
    assert c_search(flat, TABLE, params, 0, 0, 0, 1024) is None


def test_search_is_refused_on_bad_params():
    frame, _ = block_scene()
    cp = native.c_params(PFParams.for_particles(64))
    cp.search_step_px = 0
    assert lib.colloc_pf_check_params(cp, 64) == lib.COLLOC_ERR_PARAM
    cp.search_fraction = 0.0  # off: the step is not looked at
    assert lib.colloc_pf_check_params(cp, 64) == lib.COLLOC_OK


def test_facade_c_equals_numpy_with_the_search():
    video = refind.JumpVideo("coffee", 3.0, 2, jumps=2, hold=6)
    pairs = [("green", "red"), ("blue", "yellow")]  # the second never in view: always lost
    trackers = [Tracker(pairs, particles=512, backend=b, seed=4) for b in ("c", "numpy")]
    found = 0
    for i in range(len(video)):
        frame = video.frame(i)
        dets = [tr.step(frame) for tr in trackers]
        a, b = (tr.backend.state for tr in trackers)
        np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
        assert [d.detected for d in dets[0]] == [d.detected for d in dets[1]]
        found += dets[0][0].detected
    assert found > len(video) // 2


def test_refind_within_10_frames_on_cluttered_photographs():
    """The landmark jumps to random places on each of the four photographs, at radii 3-12 px
    (a unit's landmark from about 9 m to 2 m), with the default and the unit's tunables; the
    same videos without the search for comparison."""
    configs = {"default": PFParams.for_particles(2048), "unit": unit_pf_params(),
               "default, no search": replace(PFParams.for_particles(2048), search_fraction=0.0)}
    makers = [lambda p=p: Tracker(particles=2048, seed=7, params=p) for p in configs.values()]
    runs = dict(zip(configs, refind.run_many(makers, seeds=[3], jumps=2, hold=12),
                    strict=True))
    for name in ("default", "unit"):
        got = runs[name]
        assert len(got) == 4 * 4 * 2
        worst = max(got, key=lambda j: j.frames)
        assert worst.frames <= 10, (name, worst)
        assert refind.summary(got)["median"] <= 2, (name, refind.summary(got))
    # without it, the far landmark is often not found within its whole stay
    assert max(j.frames for j in runs["default, no search"] if j.radius_px == 3.0) > 10
