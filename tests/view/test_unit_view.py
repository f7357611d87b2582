"""A unit's camera in the live view: the wrapped tracker gives the same detections as the bare
one and sends frames, detections and particles at its own pace. Skipped without rerun-sdk."""

from __future__ import annotations

import pytest

rr = pytest.importorskip("rerun", reason="view extra not installed: pip install 'colloc[view]'")

from colloc.bench.testvideo import TestVideo  # noqa: E402
from colloc.tracker import Tracker  # noqa: E402
from colloc.view import unit_view  # noqa: E402


def test_tracker_view_is_transparent_and_logs_at_its_pace(tmp_path):
    video = TestVideo(6, top="green", bottom="red", seed=1)
    bare = Tracker([("green", "red")], particles=256, seed=3)
    wrapped_inner = Tracker([("green", "red")], particles=256, seed=3)
    rec = rr.RecordingStream("colloc-test")
    rec.save(str(tmp_path / "unit.rrd"))
    now = [0.0]
    view = unit_view.TrackerView(wrapped_inner, rec, 7, clock=lambda: now[0])
    for k in range(6):
        frame, _ = video.frame(k)
        assert view.step(frame) == bare.step(frame)  # the unit loop sees no difference
        now[0] += 0.2  # simulated time 0.0 .. 1.0 s: due at 0.0 and 0.6 (every 0.5 s)
    assert view.frames_logged == 2
    assert view.pairs == wrapped_inner.pairs  # everything else is the tracker's
    rec.flush()
    assert (tmp_path / "unit.rrd").stat().st_size > 5000  # two JPEG frames went out


def test_no_view_url_no_wrapping(monkeypatch):
    monkeypatch.delenv(unit_view.URL_ENV, raising=False)

    class Controller:
        tracker = object()

    c = Controller()
    inner = c.tracker
    assert unit_view.attach_from_env(c, 1) is False and c.tracker is inner
