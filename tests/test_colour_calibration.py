"""`colloc colours calibrate`: ranges fitted from a frame accept the bands and drive the tracker."""

import subprocess
import sys
import tomllib

import cv2
import numpy as np
import pytest

from colloc.apps.colour_calibration import calibrate, fit_range, parse_roi, to_toml
from colloc.base.errors import ConfigError
from colloc.bench.testvideo import load_photo
from colloc.tracker import Tracker


def _scene(rng):
    """A photograph with a landmark of two off-default paints (a dark teal over a wine red,
    whose hue wraps through 0), shaded across its width, with sensor noise."""
    frame = load_photo("coffee", (640, 480)).astype(np.float32)
    teal = cv2.cvtColor(np.uint8([[[92, 200, 150]]]), cv2.COLOR_HSV2BGR)[0, 0]
    wine = cv2.cvtColor(np.uint8([[[176, 210, 170]]]), cv2.COLOR_HSV2BGR)[0, 0]
    x0, x1, y_top, y_mid, y_bot = 300, 340, 180, 220, 260
    shade = 0.75 + 0.25 * np.cos(np.linspace(-1.2, 1.2, x1 - x0))[None, :, None]
    frame[y_top:y_mid, x0:x1] = teal * shade
    frame[y_mid:y_bot, x0:x1] = wine * shade
    frame += rng.normal(0, 3, frame.shape)
    return np.clip(frame, 0, 255).astype(np.uint8), (x0 + 20, y_mid)


def test_fitted_ranges_accept_their_bands_and_little_else():
    frame, _ = _scene(np.random.default_rng(1))
    result = calibrate(frame, (304, 184, 32, 32), (304, 224, 32, 32), names=("teal", "wine"))
    teal, wine = result["ranges"]
    assert wine.h_lo > wine.h_hi, "the wine red's hue range must wrap through 0"
    assert min(result["inside"]) > 0.95
    assert max(result["outside"]) < 0.02


def test_calibrated_pair_is_tracked_at_the_transition():
    frame, (u_true, v_true) = _scene(np.random.default_rng(2))
    result = calibrate(frame, (304, 184, 32, 32), (304, 224, 32, 32), names=("teal", "wine"))
    table = tomllib.loads(to_toml(result["ranges"]))["colours"]
    tracker = Tracker(pairs=[("teal", "wine")], particles=2048, backend="c", seed=3,
                      colours=table)
    for _ in range(30):
        det = tracker.step(frame)[0]
    assert det.detected
    assert abs(det.u - u_true) < 6 and abs(det.v - v_true) < 6


def test_bad_input_is_refused_clearly():
    with pytest.raises(ConfigError, match="X,Y,W,H"):
        parse_roi("10,20,30")
    with pytest.raises(ConfigError, match="w, h > 0"):
        parse_roi("10,20,0,5")
    rainbow = np.stack([np.arange(180, dtype=np.uint8).repeat(4), np.full(720, 200, np.uint8),
                        np.full(720, 200, np.uint8)], axis=1)
    with pytest.raises(ConfigError, match="whole circle"):
        fit_range("rainbow", rainbow)
    frame, _ = _scene(np.random.default_rng(3))
    with pytest.raises(ConfigError, match="outside"):
        calibrate(frame, (630, 470, 32, 32), (304, 224, 32, 32))


def test_cli_prints_a_table_that_parses(tmp_path):
    frame, _ = _scene(np.random.default_rng(4))
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), frame)
    out = subprocess.run(
        [sys.executable, "-m", "colloc.apps.cli", "colours", "calibrate", str(path),
         "--top-roi", "304,184,32,32", "--bottom-roi", "304,224,32,32", "--names", "teal,wine"],
        capture_output=True, text=True, check=True)
    table = tomllib.loads(out.stdout)["colours"]
    assert set(table) == {"teal", "wine"}
    assert "of the rest of the frame" in out.stderr
