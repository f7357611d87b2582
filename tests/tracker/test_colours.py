"""Named HSV colours and the BGR LUT, against exact per-pixel cv2.cvtColor classification."""

import cv2
import numpy as np
import pytest

from colloc.base.errors import ConfigError
from colloc.tracker import colours as C


def test_lut_exact_at_cell_centres():
    chosen = [C.NAMED[n] for n in ("red", "green", "blue", "yellow", "orange", "magenta", "cyan")]
    lut = C.build_lut(chosen)
    centres = C.cell_centres_bgr()
    assert lut.shape == (32768,) and lut.dtype == np.uint16
    for bit, colour in enumerate(chosen):
        exact = C.classify_exact(centres, colour)
        np.testing.assert_array_equal((lut & (1 << bit)) != 0, exact)
        assert exact.sum() > 100  # every named colour owns a real volume of colour space


def test_lut_agrees_with_exact_on_random_colours():
    chosen = [C.NAMED[n] for n in ("red", "green", "blue", "yellow")]
    lut = C.build_lut(chosen)
    bgr = np.random.default_rng(0).integers(0, 256, size=(200_000, 3), dtype=np.uint8)
    got = lut[C.lut_index(bgr)]
    for bit, colour in enumerate(chosen):
        exact = C.classify_exact(bgr, colour)
        agree = np.mean(((got & (1 << bit)) != 0) == exact)
        assert agree > 0.97, (colour.name, agree)


def test_red_wraps_through_zero():
    red = C.NAMED["red"]
    hsv = np.array([[175, 200, 200], [3, 200, 200], [90, 200, 200]], dtype=np.uint8)
    assert red.contains(hsv).tolist() == [True, True, False]
    pure = cv2.cvtColor(np.array([[[0, 0, 255]]], np.uint8), cv2.COLOR_BGR2HSV)[0]
    assert red.contains(pure)[0]


def test_named_hues_do_not_overlap():
    names = ["red", "orange", "yellow", "green", "cyan", "blue", "purple", "magenta"]
    lut = C.build_lut([C.NAMED[n] for n in names])
    bits = np.unpackbits(lut.view(np.uint8)).reshape(-1, 16).sum(axis=1)
    assert bits.max() == 1


def test_overrides_and_errors():
    (r,) = C.resolve(["green"], {"green": (50, 70)})
    assert (r.h_lo, r.h_hi, r.s_lo) == (50, 70, 100)
    (t,) = C.resolve(["teal"], {"teal": {"h_lo": 85, "h_hi": 95, "s_lo": 80}})
    assert t.name == "teal" and t.s_lo == 80
    with pytest.raises(ConfigError, match="unknown colour"):
        C.resolve(["chartreuse"])
    with pytest.raises(ConfigError):
        C.HsvRange("bad", 0, 200)
    with pytest.raises(ConfigError):
        C.as_range("bad", (1, 2, 3))
    with pytest.raises(ConfigError):
        C.build_lut([])
