"""Screening and acquisition: which detections are believed (plausible where the target was
moments ago, alone in their image column, a silhouette that makes one cylinder, not a bearing
already proved false), and the search sweep for a target not in view."""

from __future__ import annotations

import math

import numpy as np

from colloc.base.types import wrap_angle
from colloc.unit.aim import ServoPort
from colloc.unit.encoder import Encoder
from colloc.unit.params import ScreenParams, SearchParams
from colloc.unit.targets import TargetState

SWEEP_LIMIT_RAD = math.pi - 0.01  # sweep ends, inside the servo's limit (-pi wraps to +pi)


def colour_run(on: np.ndarray, c: int) -> tuple[int, int]:
    """[start, stop) of the run of True around index ``c`` of ``on`` (pixel i spans
    [i, i+1), so the run's centre is (start + stop) / 2 and its width stop - start)."""
    back, ahead = on[c::-1], on[c:]
    n_left = int(np.argmin(back)) if not back.all() else back.size  # run length leftwards
    n_right = int(np.argmin(ahead)) if not ahead.all() else ahead.size
    return c - n_left + 1, c + n_right


class Screen:
    """Screens one frame's detections and remembers where each believed target was seen."""

    def __init__(self, params: ScreenParams, targets: dict[int, TargetState], order: list[int],
                 *, encoder: Encoder, counters: dict):
        self.params = params
        self.targets, self.order = targets, order
        self.encoder = encoder
        self.counters = counters
        self.reacquire_us = int(params.reacquire_after_s * 1e6)
        self.rejected_rad: list[float] = []  # bearings where this visit's target proved false
        self.widths: dict[int, float | None] = {}  # silhouette widths of this frame

    def implausible(self, tid: int, bearing_rad: float | None, now_us: int) -> bool:
        """A detection farther from where that target was seen (or measured) moments ago than it
        can have moved is a false one (a background stripe above another landmark). The bound
        grows with the time since: targets move and this unit's robot turns
        (``max_bearing_rate``). A target out of sight for ``reacquire_after_s`` may have been
        carried anywhere (a landmark placed by hand, a robot that drove off): no bound then; the
        range, size and row checks at measuring still apply."""
        state = self.targets[tid]
        if bearing_rad is None or state.last_seen_us is None \
                or now_us - state.last_seen_us > self.reacquire_us:
            return False
        ref_us, ref_rad = state.last_seen_us, state.last_bearing_rad
        if state.last_measured_us is not None and state.last_measured_us >= ref_us:
            ref_us, ref_rad = state.last_measured_us, state.measured_bearing_rad
        if ref_rad is None:
            return False
        dt_s = max(0.0, (now_us - ref_us) / 1e6)
        bound = self.params.max_bearing_jump_rad + self.params.max_bearing_rate_rad_s * dt_s
        return abs(wrap_angle(bearing_rad - ref_rad)) > bound

    def screen(self, detected: dict, angle: float | None, now_us: int) -> tuple[set, set]:
        """(false, ambiguous) target ids. False: implausible given a recent measurement.
        Ambiguous: detected in the same image column as another plausible detection; the beam
        would hit whichever is nearer, so neither can be measured."""
        false = set()
        for tid, det in detected.items():
            bearing = None if angle is None else angle + self.encoder.offset_rad(float(det.u))
            if self.implausible(tid, bearing, now_us):
                false.add(tid)
        ambiguous = set()
        items = [(t, d) for t, d in detected.items() if t not in false]
        for i, (ta, a) in enumerate(items):
            for tb, b in items[i + 1:]:
                width_px = max(float(getattr(a, "scale_px", 0.0)),
                               float(getattr(b, "scale_px", 0.0)), 4.0)
                if abs(float(a.u) - float(b.u)) < width_px:
                    ambiguous.update((ta, tb))
        return false, ambiguous

    def silhouette(self, tracker, image, tid: int, *, det) -> tuple[float, float | None]:
        """(column of the landmark's axis, silhouette width in px or None). The particles
        settle anywhere along the colour transition of a near landmark (a flat ridge of the
        likelihood), so their mean can sit off the axis by up to half the landmark's width;
        the silhouette is symmetric about the axis whatever the shading, so the middle of the
        colour runs just above and below the transition row is taken instead, when the tracker
        exposes its colour table. Its width tells the range (RangeValidator.consistency).
        Width None: no colour table to look with; NaN: the two runs do not make one cylinder
        (one missing, or of different widths: a false pair on a background of one of the
        colours, or a landmark partly hidden)."""
        u = float(det.u)
        lut = getattr(tracker, "lut", None)
        if image is None or lut is None:
            return u, None
        k = self.order.index(tid)
        h, w = image.shape[:2]
        half = max(2, int(round(0.5 * float(getattr(det, "scale_px", 4.0)))))
        runs = []
        for dv, mask in ((-half, tracker.top_mask[k]), (half, tracker.bottom_mask[k])):
            row = int(float(det.v) + dv)
            if not 0 <= row < h:
                continue
            px = image[row].astype(np.uint32)
            bits = lut[((px[:, 0] >> 3) << 10) | ((px[:, 1] >> 3) << 5) | (px[:, 2] >> 3)]
            on = (bits & mask) != 0
            c = min(w - 1, max(0, int(u)))
            if on[c]:
                runs.append(colour_run(on, c))
        if not runs:
            return u, math.nan
        axis = float(np.mean([(a + b) / 2.0 for a, b in runs]))
        if abs(axis - u) > 4 * half:
            return u, math.nan
        widths = [b - a for a, b in runs]
        agree = len(widths) == 2 and abs(widths[0] - widths[1]) <= max(2, 0.3 * max(widths))
        return axis, float(np.mean(widths)) if agree else math.nan

    def locate(self, tracker, detections, angle, *, fresh: bool, t_us: int, image=None):
        """(plausible detections, ambiguous ids, pixel offset angles) of this frame; remembers
        where each unambiguous target was seen."""
        detected = {tid: det for tid, det in zip(self.order, detections, strict=True)
                    if det.detected}
        false, ambiguous = self.screen(detected, angle, t_us)
        if false:
            self.counters["false_detections"] += len(false)
            detected = {t: d for t, d in detected.items() if t not in false}
        offsets = {}
        self.widths = {}
        for tid, det in detected.items():
            axis_u, self.widths[tid] = self.silhouette(tracker, image, tid, det=det)
            offsets[tid] = self.encoder.offset_rad(axis_u)
        for tid in offsets:
            if fresh and tid not in ambiguous:
                state = self.targets[tid]
                state.last_seen_us = t_us
                state.last_bearing_rad = wrap_angle(angle + offsets[tid])
                state.forget_sweep()
                if state.status in ("unseen", "lost"):
                    state.status = "seen"
        return detected, ambiguous, offsets

    def reject(self, bearing_rad: float) -> None:
        """The range measured at this bearing did not belong to the target."""
        self.rejected_rad.append(wrap_angle(bearing_rad))

    def proved_false(self, bearing_rad: float) -> bool:
        """This visit's ranges at about this bearing failed often enough to give it up."""
        near = self.params.max_bearing_jump_rad / 4
        return sum(abs(wrap_angle(bearing_rad - r)) < near
                   for r in self.rejected_rad) >= self.params.rejections_to_ignore


class Search:
    """Finds a target not in view: first where it was last seen, then a sweep end to end
    (resuming an interrupted one) until both ends have been seen."""

    def __init__(self, params: SearchParams, port: ServoPort):
        self.params = params
        self.port = port
        self.reset()

    def reset(self) -> None:
        """A new visit: look where the target was first, sweep from its start."""
        self.used_memory = False
        self.direction = 1.0
        self.settled = 0  # still frames since the last move
        self.swept = False  # the sweep has left the visit's first view

    def step(self, state: TargetState, angle: float | None, forming: bool = False) -> None:
        """One frame of search. ``forming``: the tracker has hits on the target but no lock
        yet, so wait longer."""
        if angle is None:
            return
        if not self.used_memory and state.last_bearing_rad is not None:
            self.used_memory = True
            self.port.set_goal(state.last_bearing_rad)
            self.settled = 0
            return
        ok, moving = self.port.call("is_moving")
        if not ok or moving:
            return
        self.settled += 1
        # a few still frames for the tracker to lock on; longer at the visit's first view
        # (where the target was: it may have moved only a little) and while hits are forming
        wait = self.params.first_look_frames if not self.swept else self.params.settle_frames
        if self.settled <= wait * (4 if forming else 1):
            return
        self.swept = True
        ends = state.swept_ends
        if ends[self.direction] and not ends[-self.direction]:
            self.direction = -self.direction  # resume an interrupted search: the other end
        if abs(angle - self.direction * SWEEP_LIMIT_RAD) < 0.01:
            ends[self.direction] = True
            if all(ends.values()):
                return  # both ends seen: the visit ends
            self.direction = -self.direction
        goal = angle + self.direction * self.params.sweep_step_rad
        self.port.set_goal(max(-SWEEP_LIMIT_RAD, min(SWEEP_LIMIT_RAD, goal)))
        self.settled = 0
