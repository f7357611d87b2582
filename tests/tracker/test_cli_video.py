"""`colloc track`: demo video generation, JSONL output, the human summary, and test videos."""

import json

import cv2
import numpy as np
import pytest

from colloc.apps import track as cli
from colloc.base.errors import CameraError, ConfigError
from colloc.bench.testvideo import TestVideo, write_avi


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.avi"
    assert cli.main(["--demo", str(path), "--frames", "90", "--seed", "3"]) == 0
    return path


def test_demo_writes_video_and_truth(demo):
    cap = cv2.VideoCapture(str(demo))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 90
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (480, 640, 3)
    lines = demo.with_suffix(".truth.csv").read_text().splitlines()
    assert lines[0].startswith("frame,u,v,visible") and len(lines) == 91


def test_jsonl_output_tracks_the_landmark(demo, capsys):
    assert cli.main([str(demo), "--pair", "green/red", "--pair", "blue/yellow", "--jsonl"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 180
    assert set(rows[0]) == {"frame", "pair", "detected", "u", "v", "spread_px", "scale_px"}
    truth = {int(r.split(",")[0]): r.split(",") for r in
             demo.with_suffix(".truth.csv").read_text().splitlines()[1:]}
    hits = [r for r in rows if r["pair"] == "green/red" and truth[r["frame"]][3] == "1"]
    errors = [np.hypot(r["u"] - float(truth[r["frame"]][1]), r["v"] - float(truth[r["frame"]][2]))
              for r in hits if r["detected"]]
    assert np.mean([r["detected"] for r in hits]) > 0.9 and np.median(errors) < 3.0
    assert not any(r["detected"] for r in rows if r["pair"] == "blue/yellow")


def test_summary_with_truth(demo, capsys):
    truth = demo.with_suffix(".truth.csv")
    assert cli.main([str(demo), "--truth", str(truth), "--max-frames", "40"]) == 0
    out = capsys.readouterr().out
    assert "40 frames" in out and "green/red: detected in" in out and "median error" in out


def test_cli_errors(tmp_path):
    with pytest.raises(CameraError):
        cli.main([str(tmp_path / "missing.avi")])
    with pytest.raises(ConfigError):
        cli.main(["x.avi", "--colour", "teal=1"])
    with pytest.raises(SystemExit):
        cli.main([])


def test_bad_truth_file_is_a_clear_error(demo, tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        cli.main([str(demo), "--truth", str(tmp_path / "missing.csv")])
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x,y\n0,1,2\n")
    with pytest.raises(ConfigError, match="not a truth CSV"):
        cli.main([str(demo), "--truth", str(bad)])
    bad.write_text("frame,u,v,visible\n0,abc,2,1\n")
    with pytest.raises(ConfigError, match="not a truth CSV"):
        cli.main([str(demo), "--truth", str(bad)])


def test_colour_override_from_cli():
    assert cli.parse_colours(["teal=85,95,80,255,60,255"]) == {"teal": (85, 95, 80, 255, 60, 255)}


def test_testvideo_is_deterministic_and_written_exactly(tmp_path):
    a, b = TestVideo(12, seed=5), TestVideo(12, seed=5)
    fa, ta = a.frame(7)
    fb, tb = b.frame(7)
    np.testing.assert_array_equal(fa, fb)
    assert ta == tb
    assert not np.array_equal(fa, TestVideo(12, seed=6).frame(7)[0])
    assert write_avi(a, tmp_path / "v.avi") == 12
    with pytest.raises(IndexError):
        a.frame(12)


def test_still_image_and_save_frame(demo, tmp_path, capsys):
    """A saved frame (for colloc colours calibrate) tracks as a static scene."""
    saved = tmp_path / "last.png"
    assert cli.main([str(demo), "--max-frames", "20", "--save-frame", str(saved)]) == 0
    capsys.readouterr()
    assert cv2.imread(str(saved)).shape == (480, 640, 3)
    assert cli.main([str(saved), "--jsonl"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == cli.STILL_FRAMES and rows[-1]["detected"]
    with pytest.raises(CameraError, match="cannot read image"):
        cli.main([str(tmp_path / "missing.png")])
