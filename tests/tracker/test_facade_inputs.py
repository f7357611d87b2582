"""The Tracker facade: bad input is refused before C, strided rows are fine, sizes re-init."""

import builtins

import numpy as np
import pytest
from _scenes import block_scene

from colloc.base.errors import ConfigError
from colloc.tracker import Detection, Tracker
from colloc.tracker.native import NativeBackend, NativeError, lib
from colloc.tracker.params import PFParams


@pytest.fixture(scope="module")
def scene():
    return block_scene()


@pytest.mark.parametrize("frame,exc", [
    ([[0, 0, 0]], TypeError),                                   # not an array
    (np.zeros((24, 32, 3), np.float32), TypeError),             # wrong dtype
    (np.zeros((24, 32), np.uint8), ValueError),                 # grey
    (np.zeros((24, 32, 4), np.uint8), ValueError),              # BGRA
    (np.zeros((0, 32, 3), np.uint8), ValueError),               # empty
    (np.zeros((24, 64, 3), np.uint8)[:, ::2], ValueError),      # pixel-strided view
    (np.zeros((24, 32, 3), np.uint8)[::-1], ValueError),        # negative row stride
    (np.zeros((3, 24, 32), np.uint8).transpose(1, 2, 0), ValueError),  # planar
])
def test_bad_frames_raise_before_c(frame, exc):
    tracker = Tracker(particles=64)
    with pytest.raises(exc):
        tracker.step(frame)
    assert tracker.frame_index == 0


def test_row_strided_view_equals_contiguous_copy(scene):
    frame, _ = scene
    wide = np.zeros((frame.shape[0], frame.shape[1] + 40, 3), np.uint8)
    wide[:, 20:20 + frame.shape[1]] = frame
    view = wide[:, 20:20 + frame.shape[1]]
    assert not view.flags.c_contiguous
    a, b = Tracker(particles=1000, seed=4), Tracker(particles=1000, seed=4)
    for _ in range(5):
        da, db = a.step(view), b.step(frame.copy())
    assert da[0] == db[0] and da[0].detected
    np.testing.assert_array_equal(a.backend.state, b.backend.state)


def test_detection_fields_and_reinit_on_new_size(scene):
    frame, _ = scene
    tracker = Tracker([("green", "red"), "red/green"], particles=2000, seed=1)
    for _ in range(15):
        dets = tracker.step(frame)
    d = dets[0]
    assert isinstance(d, Detection) and d.pair == ("green", "red") and d.detected
    assert abs(d.u - 160) < 3 and abs(d.v - 120) < 3
    assert d.cov.shape == (2, 2) and d.spread_px**2 == pytest.approx(
        np.linalg.eigvalsh(d.cov).max(), rel=1e-6, abs=1e-9)
    assert 0 < d.hit_fraction <= 1 and d.scale_px >= 3
    assert not dets[1].detected
    small = np.ascontiguousarray(frame[:100, :150])
    tracker.step(small)
    state = tracker.backend.state
    assert tracker.size == (150, 100)
    assert state[:, 0].max() <= 149 and state[:, 1].max() <= 99


def test_configuration_errors():
    with pytest.raises(ConfigError):
        Tracker([("green", "green")])
    with pytest.raises(ConfigError):
        Tracker(["green-red"])
    with pytest.raises(ConfigError):
        Tracker([])
    with pytest.raises(ConfigError):
        Tracker(particles=0)
    with pytest.raises(ConfigError, match="unknown colour"):
        Tracker([("green", "mauve")])
    with pytest.raises(ConfigError, match="backend"):
        Tracker(backend="opencl")
    with pytest.raises(ConfigError, match="2\\^31"):
        Tracker(particles=1 << 20, params=PFParams(weight_hi=4096))


def test_for_particles_keeps_large_counts_valid():
    assert PFParams.for_particles(4096).weight_hi == 4096
    p = PFParams.for_particles(8_000_000)
    p.validate(8_000_000)
    assert p.weight_hi < 4096


def test_warp_missing_gives_clear_error(monkeypatch):
    real_import = builtins.__import__

    def no_warp(name, *args, **kwargs):
        if name == "warp" or name.startswith("warp."):
            raise ImportError("No module named 'warp'")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(__import__("sys").modules, "colloc.tracker.warp", raising=False)
    monkeypatch.setattr(builtins, "__import__", no_warp)
    with pytest.raises(ImportError, match="warp-lang"):
        Tracker(backend="warp")


def test_native_backend_checks_and_status(scene):
    frame, lut = scene
    b = NativeBackend(1, 256)
    with pytest.raises(RuntimeError, match="init"):
        b.step(frame, lut, top_mask=[1], bottom_mask=[2], frame_index=0)
    b.init(frame.shape[1], frame.shape[0])
    with pytest.raises(ValueError):
        b.step(frame[:10], lut, top_mask=[1], bottom_mask=[2], frame_index=0)
    with pytest.raises(ValueError):
        b.step(frame, lut[:100], top_mask=[1], bottom_mask=[2], frame_index=0)
    with pytest.raises(ValueError):
        b.set_state(np.zeros((1, 5, 3), np.float32))
    with pytest.raises(ValueError):
        NativeBackend(1, 64, device="cuda")
    # a status from C surfaces as an exception, never as a silent result
    b._cp.weight_lo = 0
    with pytest.raises(NativeError, match="status 3"):
        b.step(frame, lut, top_mask=[1], bottom_mask=[2], frame_index=0)


@pytest.mark.parametrize("bad", [dict(weight_hi=2.5), dict(velocity_damping=float("nan")),
                                 dict(scale_max_px=float("nan")), dict(sigma_pos_px=-1.0),
                                 dict(scale_min_px=0.0), dict(reseed_fraction=1.5),
                                 dict(scale_max_px=1e6), dict(weight_lo=0),
                                 dict(search_fraction=-0.1), dict(search_fraction=1.5),
                                 dict(search_step_px=0), dict(search_step_px=2.0)])
def test_bad_params_are_refused(bad):
    with pytest.raises(ConfigError):
        Tracker(particles=100, params=PFParams(**bad))


def test_native_buffers_sit_at_their_page_offsets():
    # colloc_pf.h: state, scratch and work at distinct offsets within a 4 KiB page (speed only)
    from colloc.tracker.native import PAGE_BYTES, PAGE_OFFSETS, page_placed_zeros

    for offset in (0, 16, 1024, 2048, 4095):
        arr = page_placed_zeros((3, 5, 7), np.float32, offset)
        assert arr.ctypes.data % PAGE_BYTES == offset
        assert arr.shape == (3, 5, 7) and arr.dtype == np.float32 and arr.flags.c_contiguous
        assert arr.flags.writeable and not arr.any()
    b = NativeBackend(2, 4096)
    for name in ("state", "scratch", "work"):
        assert getattr(b, "_" + name).ctypes.data % PAGE_BYTES == PAGE_OFFSETS[name]
    assert len(set(PAGE_OFFSETS.values())) == 3


def test_native_class_tables_follow_the_configuration(scene):
    # colloc_pf_classes turns the LUT and masks into per-target tables once per configuration:
    # read-only arrays are recognised by identity, arrays that can change in place are not
    frame, lut = scene
    edited, fresh, kept = (NativeBackend(1, 512, seed=3) for _ in range(3))
    for b in (edited, fresh, kept):
        b.init(frame.shape[1], frame.shape[0])
    top, bottom = np.array([1], np.uint16), np.array([2], np.uint16)
    for f in range(12):
        if f == 6:
            top[0], bottom[0] = 2, 1  # in place: the pair turned upside down
        want = [1], [2]
        if f >= 6:
            want = [2], [1]
        det = edited.step(frame, lut, top_mask=top, bottom_mask=bottom, frame_index=f)
        np.testing.assert_array_equal(det, fresh.step(frame, lut, top_mask=want[0],
                                                      bottom_mask=want[1], frame_index=f))
        upright = kept.step(frame, lut, top_mask=[1], bottom_mask=[2], frame_index=f)
    np.testing.assert_array_equal(edited.state, fresh.state)
    assert upright[0, 5] == 1.0 and det[0, 5] == 0.0  # the swap took effect
    fixed = [a.copy() for a in (lut, top, bottom)]
    for a in fixed:
        a.flags.writeable = False
    tables = edited._classes(*fixed)[3]
    assert edited._classes(*fixed)[3] is tables
    assert tables.shape == (lib.COLLOC_CLASS_BYTES,)
    assert not tables[32768:].any()
    np.testing.assert_array_equal(tables[:32768], ((lut & 2) != 0) | ((lut & 1) != 0) << 1)


def test_detection_from_row_maps_every_field():
    from colloc.tracker.params import DET_FIELDS

    # from_row unpacks by position: this is the order it assumes
    assert DET_FIELDS == ("u", "v", "spread_px", "scale_px", "hit_fraction", "detected", "cxx",
                          "cxy", "cyy")
    values = [10.0, 20.0, 3.0, 4.0, 0.5, 1.0, 7.0, 8.0, 9.0]
    for row in (np.array(values), values):
        d = Detection.from_row(("green", "red"), row)
        assert (d.u, d.v, d.spread_px, d.scale_px, d.hit_fraction) == (10.0, 20.0, 3.0, 4.0, 0.5)
        assert d.detected is True and d.pair == ("green", "red")
        np.testing.assert_array_equal(d.cov, [[7.0, 8.0], [8.0, 9.0]])
    assert Detection.from_row(("g", "r"), [0.0] * 9).detected is False
    with pytest.raises(ValueError, match="9 fields"):
        Detection.from_row(("g", "r"), values[:8])


@pytest.mark.parametrize("name", ["c", "numpy", "warp"])
def test_every_backend_implements_the_backend_protocol(name):
    from colloc.tracker.backend import TrackerBackend
    from colloc.tracker.facade import load_backend

    try:
        cls = load_backend(name)
    except ImportError as exc:
        pytest.skip(str(exc))
    backend = cls(2, 64, seed=1, device=None)
    assert isinstance(backend, TrackerBackend)
    assert backend.name == name and (backend.targets, backend.particles) == (2, 64)

