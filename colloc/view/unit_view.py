"""A unit's camera in the live view: its frames (downscaled, JPEG), the tracker's detections and
a sample of its particles, twice a second, under ``camera/<unit id>/``.

A unit sends there when ``$COLLOC_VIEW_URL`` names a Rerun server (``colloc demo --view`` sets it
for its units, with ``$COLLOC_VIEW_RECORDING`` so everything lands in one recording). The
tracker is wrapped, not changed: the unit loop calls ``step`` as before.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

URL_ENV = "COLLOC_VIEW_URL"
PERIOD_S = 0.5
PARTICLES_SHOWN = 150  # per target
SCALE = 0.5  # frames are sent at half size: the view is for eyes, not measurement
JPEG_QUALITY = 70


class TrackerView:
    """Wraps a Tracker: ``step(frame)`` is the tracker's, and now and then the frame, the
    detections and some particles go to ``rec``."""

    def __init__(self, tracker, rec, unit_id: int, clock=time.monotonic):
        import rerun as rr

        self._tracker, self._rec, self._rr = tracker, rec, rr
        self._root = f"camera/{unit_id}"
        self._clock = clock
        self._next = clock()
        self._rng = np.random.default_rng(unit_id)  # which particles are drawn: fixed per unit
        self.frames_logged = 0

    def __getattr__(self, name):  # everything else is the tracker's (lut, masks, pairs...)
        return getattr(self._tracker, name)

    def step(self, frame):
        detections = self._tracker.step(frame)
        now = self._clock()
        if now >= self._next:
            self._next = now + PERIOD_S
            try:
                self._log(frame, detections)
            except Exception as exc:  # the view must never stop a unit
                print(f"live view: camera frame not sent ({type(exc).__name__}: {exc})",
                      file=sys.stderr)
        return detections

    def _log(self, frame, detections) -> None:
        import cv2

        rr, rec = self._rr, self._rec
        rr.set_time("time", timestamp=time.time(), recording=rec)
        small = cv2.resize(frame, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
        ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if ok:
            rr.log(f"{self._root}/image", rr.EncodedImage(contents=jpeg.tobytes(),
                                                          media_type="image/jpeg"),
                   recording=rec)
        centres, radii, labels = [], [], []
        for det in detections:
            if det.detected:
                centres.append([det.u * SCALE, det.v * SCALE])
                radii.append(max(det.spread_px * SCALE, 2.0))
                labels.append(f"{det.pair[0]}/{det.pair[1]}")
        if centres:
            rr.log(f"{self._root}/detections",
                   rr.Boxes2D(centers=centres, half_sizes=[[r, r] for r in radii],
                              labels=labels, colors=[(255, 255, 0)] * len(centres)),
                   recording=rec)
        else:
            rr.log(f"{self._root}/detections", rr.Clear(recursive=False), recording=rec)
        state = self._particles()
        if state is not None:
            rr.log(f"{self._root}/particles", rr.Points2D(state * SCALE, radii=0.8,
                                                          colors=[(0, 255, 255)]),
                   recording=rec)
        self.frames_logged += 1

    def _particles(self) -> np.ndarray | None:
        backend = getattr(self._tracker, "backend", None)
        state = getattr(backend, "state", None)  # a copy, (T, 5, N): rows x, y, vx, vy, s
        if not isinstance(state, np.ndarray) or state.ndim != 3:
            return None
        n = state.shape[2]
        pick = self._rng.choice(n, size=min(PARTICLES_SHOWN, n), replace=False)
        return np.concatenate([state[t, :2, pick] for t in range(state.shape[0])])


def attach_from_env(controller, unit_id: int, out=sys.stderr) -> bool:
    """Wrap ``controller.tracker`` when ``$COLLOC_VIEW_URL`` is set; True when attached. A
    failure is said and the unit runs on without the view."""
    url = os.environ.get(URL_ENV)
    if not url:
        return False
    try:
        import rerun as rr

        from colloc.view.live import APP_ID, RECORDING_ENV

        rec = rr.RecordingStream(APP_ID, recording_id=os.environ.get(RECORDING_ENV))
        rr.set_sinks(rr.GrpcSink(url), recording=rec)
        controller.tracker = TrackerView(controller.tracker, rec, unit_id)
    except Exception as exc:
        print(f"unit {unit_id}: live view not attached ({type(exc).__name__}: {exc})", file=out)
        return False
    return True
