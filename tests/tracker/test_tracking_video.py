"""Tracking accuracy on rendered videos (shaded cylinder over real photographs)."""

import numpy as np
import pytest

from colloc.bench.testvideo import TestVideo, score
from colloc.tracker import Tracker


@pytest.fixture(scope="module", params=[0, 1])
def rendered(request):
    video = TestVideo(300, seed=request.param)
    return video, [frame for frame, _ in video]


def test_accuracy_targets_on_rendered_video(rendered):
    video, frames = rendered
    tracker = Tracker([("green", "red"), ("blue", "yellow")], particles=4096, seed=2)
    dets = [tracker.step(f) for f in frames]
    s = score([d[0] for d in dets], video)
    # what the unit needs: the landmark's centre within 3 px (median), >= 95 % detected when
    # visible, >= 99 % not detected when absent, recovery within 10 frames of reappearing
    assert s.median_error_px <= 3.0, s
    assert s.detected_visible >= 0.95, s
    assert s.rejected_absent >= 0.99, s
    assert s.worst_recovery_frames <= 10, s
    assert s.passes()
    # the other pair is not in the video at all
    assert sum(d[1].detected for d in dets) <= 0.01 * len(dets)


def test_video_covers_every_condition(rendered):
    video, _ = rendered
    truths = [video.truth(i) for i in range(len(video))]
    assert any(t.occluded for t in truths) and any(not t.visible for t in truths)
    assert {t.brightness for t in truths} >= {0.65, 1.0, 1.25}
    radii = [t.radius_px for t in truths]
    assert max(radii) / min(radii) > 2.0  # a real scale change


def test_numpy_backend_tracks_too(rendered):
    video, frames = rendered
    tracker = Tracker(particles=2048, backend="numpy", seed=2)
    dets = [tracker.step(f)[0] for f in frames[:60]]
    visible = [d for d, i in zip(dets, range(60), strict=True) if video.truth(i).visible]
    errors = [np.hypot(d.u - video.truth(i).u, d.v - video.truth(i).v)
              for i, d in enumerate(dets) if d.detected]
    assert np.mean([d.detected for d in visible]) > 0.9
    assert np.median(errors) <= 3.0
