"""Warp backend vs the spec's NumPy RNG, the NumPy reference and the C backend, on every device."""

import os

import numpy as np
import pytest

wp = pytest.importorskip("warp")

from colloc.tracker import rng  # noqa: E402
from colloc.tracker.params import INIT_FRAME, PFParams  # noqa: E402
from colloc.tracker.reference import NumpyBackend  # noqa: E402
from colloc.tracker.warp import (  # noqa: E402
    WarpBackend,
    available_devices,
    default_device,
    resample_sources,
    rng_fill,
)

DEVICES = available_devices()
T, N = 2, 2048
# A Warp install without its CPU compiler (a stripped GPU wheel) lists no "cpu" device.
needs_cpu = pytest.mark.skipif("cpu" not in DEVICES, reason="Warp's CPU device is absent")


def _native_backend():
    try:
        from colloc.tracker.native import NativeBackend
    except ImportError:
        return None
    return NativeBackend


@pytest.fixture(scope="module")
def scene():
    """A real photograph with a green-over-red cylinder, and a LUT with green=1, red=2.

    A bare GPU machine without OpenCV/scikit-image reads the same frame and LUT from the
    ``.npz`` named by ``$COLLOC_SCENE_NPZ`` (``bench/warp_table.py --save-scene``).
    """
    masks = np.array([1, 2], np.uint16), np.array([2, 1], np.uint16)
    path = os.environ.get("COLLOC_SCENE_NPZ")
    if path:
        z = np.load(path)
        return (z["frame"], z["lut"], *masks)
    cv2 = pytest.importorskip("cv2")
    data = pytest.importorskip("skimage.data")

    frame = cv2.resize(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR), (640, 480))
    frame[200:240, 386:414] = (40, 200, 40)
    frame[240:280, 386:414] = (40, 40, 210)
    idx = np.arange(1 << 15)
    bgr = np.stack([(idx >> 10) << 3, ((idx >> 5) & 31) << 3, (idx & 31) << 3], axis=1) + 4
    hsv = cv2.cvtColor(bgr.astype(np.uint8)[None], cv2.COLOR_BGR2HSV)[0].astype(int)
    vivid = (hsv[:, 1] >= 100) & (hsv[:, 2] >= 80)
    lut = np.zeros(1 << 15, dtype=np.uint16)
    lut[vivid & (hsv[:, 0] >= 40) & (hsv[:, 0] <= 80)] |= 1
    lut[vivid & ((hsv[:, 0] <= 10) | (hsv[:, 0] >= 170))] |= 2
    # target 0: the cylinder (green over red); target 1: red over green, absent from the image
    return (frame, lut, *masks)


def test_default_device_is_cuda_when_present():
    expected = "cuda:0" if wp.is_cuda_available() else "cpu"
    assert default_device() == expected
    assert expected in DEVICES


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed, frame, g0, k", [
    (0, 0, 0, 0), (12345, 7, 1000, 4), (0xFFFFFFFF, INIT_FRAME, 0xFFFFFF00, 8), (99, 3, 5, 5)])
def test_rng_bit_identical(device, seed, frame, g0, k):
    raw, uni, nrm = rng_fill(seed, frame, g0, count=512, k=k, device=device)
    g = (np.arange(512, dtype=np.uint64) + g0).astype(np.uint32)  # wraps like uint32 in C
    expected = rng.draw(rng.particle_key(rng.frame_key(seed, frame), g), k)
    np.testing.assert_array_equal(raw, expected)
    np.testing.assert_array_equal(uni, rng.uniform(expected))
    np.testing.assert_array_equal(nrm, rng.normal(expected))
    try:
        from colloc.tracker._colloc_pf import ffi, lib
    except ImportError:
        return
    out = np.zeros(512, dtype=np.uint32)
    assert lib.colloc_rng_fill(seed, frame, g0, 512, k, ffi.cast("uint32_t *",
                                                              ffi.from_buffer(out))) == 0
    np.testing.assert_array_equal(raw, out)


def _spec_sources(weights, fkey):
    """docs/tracker-kernel.md step 3, written out in Python integers per target."""
    out = np.empty(weights.shape, dtype=np.int64)
    n = weights.shape[1]
    for t, w in enumerate(weights):
        cum = np.cumsum(w.astype(np.int64))
        total = int(cum[-1])
        h = int(rng.draw(rng.particle_key(fkey, np.uint32(0xFFFFFFFF - t)), 0))
        r = (h * total) >> 32
        pos = (np.arange(n, dtype=np.int64) * total + r) // n
        out[t] = np.searchsorted(cum, pos, side="right")
    return out


@pytest.mark.parametrize("device", DEVICES)
def test_resampling_indices_identical(device):
    gen = np.random.default_rng(4)
    fkey = int(rng.frame_key(9, 3))
    w = np.where(gen.random((3, 1000)) < 0.1, 256, 1).astype(np.int32)
    src = resample_sources(w, fkey, device=device)
    np.testing.assert_array_equal(src, _spec_sources(w, fkey))
    assert (np.diff(src, axis=1) >= 0).all()  # systematic resampling is monotone
    # all-equal weights give the identity
    same = np.full((2, 777), 5, dtype=np.int32)
    np.testing.assert_array_equal(resample_sources(same, fkey, device=device),
                                  np.tile(np.arange(777), (2, 1)))


@pytest.mark.parametrize("device", DEVICES)
def test_resampling_exact_when_global_scan_wraps(device):
    # Each target's total < 2^31, but the running sum over all targets passes 2^32.
    gen = np.random.default_rng(5)
    w = gen.integers(2**23, 2**24 - 2**21, size=(5, 128), dtype=np.int32)
    assert w.astype(np.int64).sum() > 2**32 and (w.astype(np.int64).sum(axis=1) < 2**31).all()
    fkey = int(rng.frame_key(1, 2))
    np.testing.assert_array_equal(resample_sources(w, fkey, device=device),
                                  _spec_sources(w, fkey))


def _assert_same(warp_b, other, det_w=None, det_o=None):
    np.testing.assert_allclose(warp_b.state, other.state, rtol=1e-6, atol=1e-3)
    np.testing.assert_array_equal(warp_b.lost, other.lost)
    if det_w is not None:
        np.testing.assert_array_equal(det_w[:, 5], det_o[:, 5])  # detected flags
        np.testing.assert_allclose(det_w, det_o, rtol=1e-7, atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("classify", [False, True])
def test_steps_match_reference(device, classify, scene):
    frame, lut, top, bottom = scene
    ref = NumpyBackend(T, N, seed=11)
    wb = WarpBackend(T, N, seed=11, device=device, classify_frame=classify)
    for b in (ref, wb):
        b.init(640, 480)
    np.testing.assert_array_equal(wb.state, ref.state)
    detected = []
    for f in range(12):
        d_ref = ref.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
        d_w = wb.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
        _assert_same(wb, ref, d_w, d_ref)
        detected.append(d_w[:, 5].copy())
    detected = np.array(detected)
    # the cylinder is found within the 12 frames, at its transition; the absent pair never is
    assert detected[-1, 0] == 1 and not detected[:, 1].any()
    assert abs(d_w[0, 0] - 400) < 3 and abs(d_w[0, 1] - 240) < 3


@pytest.mark.parametrize("device", DEVICES)
def test_steps_match_c_backend(device, scene):
    native = _native_backend()
    if native is None:
        pytest.skip("C backend not built")
    frame, lut, top, bottom = scene
    cb = native(T, 1024, seed=21)
    wb = WarpBackend(T, 1024, seed=21, device=device)
    for b in (cb, wb):
        b.init(640, 480)
    np.testing.assert_array_equal(wb.state, cb.state)
    for f in range(6):
        _assert_same(wb, cb, wb.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f),
                     cb.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f))


@needs_cpu
def test_graph_replay_equals_eager_launches(scene):
    # Warp records CPU graphs too: the captured step must equal stage-by-stage launches.
    frame, lut, top, bottom = scene
    eager = WarpBackend(T, 512, seed=2, device="cpu", graph=False)
    graph = WarpBackend(T, 512, seed=2, device="cpu", graph=True)
    for b in (eager, graph):
        b.init(640, 480)
    assert graph._graph is not None and eager._graph is None
    for f in range(5):
        np.testing.assert_array_equal(graph.step(frame, lut, top_mask=top, bottom_mask=bottom,
                                                 frame_index=f),
                                      eager.step(frame, lut, top_mask=top, bottom_mask=bottom,
                                                 frame_index=f))
        np.testing.assert_array_equal(graph.state, eager.state)


@pytest.mark.parametrize("device", DEVICES)
def test_set_state_and_lost_round_trip(device, scene):
    frame, lut, top, bottom = scene
    ref = NumpyBackend(T, 256, seed=3)
    wb = WarpBackend(T, 256, seed=3, device=device)
    for b in (ref, wb):
        b.init(640, 480)
    gen = np.random.default_rng(0)
    st = ref.state
    st[:, 0] = gen.uniform(380, 420, size=(T, 256))
    st[:, 1] = gen.uniform(220, 260, size=(T, 256))
    for b in (ref, wb):
        b.set_state(st)
        b.set_lost(np.array([0, 1]))
    np.testing.assert_array_equal(wb.state, st)
    np.testing.assert_array_equal(wb.lost, [0, 1])
    _assert_same(wb, ref, wb.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=40),
                 ref.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=40))


@needs_cpu
def test_bad_input_is_rejected(scene):
    frame, lut, top, bottom = scene
    wb = WarpBackend(1, 64, device="cpu")
    with pytest.raises(RuntimeError, match="init"):
        wb.step(frame, lut, top_mask=top[:1], bottom_mask=bottom[:1], frame_index=0)
    with pytest.raises(ValueError):
        wb.init(0, 480)
    wb.init(640, 480)
    with pytest.raises(ValueError, match="frame"):
        wb.step(frame[:100], lut, top_mask=top[:1], bottom_mask=bottom[:1], frame_index=0)
    with pytest.raises(ValueError, match="frame"):
        wb.step(frame.astype(np.float32), lut, top_mask=top[:1], bottom_mask=bottom[:1],
                frame_index=0)
    with pytest.raises(ValueError, match="lut"):
        wb.step(frame, lut[:100], top_mask=top[:1], bottom_mask=bottom[:1], frame_index=0)
    with pytest.raises(ValueError, match="shape"):
        wb.set_state(np.zeros((1, 5, 63), np.float32))
    bad = wb.state
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        wb.set_state(bad)
    with pytest.raises(ValueError):
        WarpBackend(1, 2**23 + 1, params=PFParams(weight_hi=256), device="cpu")
    with pytest.raises(ValueError):
        WarpBackend(0, 64, device="cpu")
    with pytest.raises(ValueError):
        resample_sources(np.zeros((1, 4), np.int32), 0, device="cpu")


@needs_cpu
def test_facade_warp_equals_c_on_rendered_video():
    # Through the public Tracker on the project's rendered test video (occlusion, absence,
    # brightness changes): Warp-cpu and C give the same detections frame by frame.
    pytest.importorskip("skimage")
    from colloc.bench.testvideo import TestVideo
    from colloc.tracker import Tracker

    if _native_backend() is None:
        pytest.skip("C backend not built")
    video = TestVideo(n_frames=40, seed=3)
    warp_t = Tracker(pairs=[("green", "red")], particles=1024, backend="warp", device="cpu")
    c_t = Tracker(pairs=[("green", "red")], particles=1024, backend="c")
    found = 0
    for i in range(len(video)):
        frame, _ = video.frame(i)
        (dw,), (dc,) = warp_t.step(frame), c_t.step(frame)
        assert dw.detected == dc.detected
        np.testing.assert_allclose([dw.u, dw.v, dw.spread_px, dw.scale_px],
                                   [dc.u, dc.v, dc.spread_px, dc.scale_px], rtol=1e-6, atol=1e-5)
        found += dw.detected
    assert found > 10  # the landmark is tracked through most of the clip


@needs_cpu
@pytest.mark.parametrize("use_c", [True, False])  # the host search by C and by NumPy
def test_warp_search_states_equal_numpy_when_the_landmark_jumps(use_c):
    # The global search of lost targets (host-side for Warp, seeds placed by the predict
    # kernel): states equal to the NumPy reference, bit for bit, while a landmark jumps across a
    # cluttered photograph and a second pair is never in view.
    pytest.importorskip("skimage")
    from colloc.bench.refind import JumpVideo
    from colloc.tracker import Tracker, search

    if use_c and _native_backend() is None:
        pytest.skip("C backend not built")
    video = JumpVideo("chelsea", 4.0, 5, jumps=2, hold=6)
    pairs = [("green", "red"), ("blue", "yellow")]
    warp_t = Tracker(pairs, particles=512, backend="warp", device="cpu", seed=6)
    warp_t.backend._search = search.HostSearch(2, 512, warp_t.params, use_c=use_c)
    ref_t = Tracker(pairs, particles=512, backend="numpy", seed=6)
    seeded = found = 0
    for i in range(len(video)):
        frame = video.frame(i)
        dw, dr = warp_t.step(frame), ref_t.step(frame)
        seeded += int(warp_t.backend._search.counts.sum() > 0)
        a, b = warp_t.backend.state, ref_t.backend.state
        np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
        assert [d.detected for d in dw] == [d.detected for d in dr]
        found += dw[0].detected
    assert seeded > 0 and found > len(video) // 2
