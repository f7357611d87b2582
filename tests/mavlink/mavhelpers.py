"""Helpers the MAVLink tests import by name (a conftest module name is not unique in a run)."""

from __future__ import annotations

import math
import socket

import numpy as np

from colloc.base.types import Pose2, PoseEstimate


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]



class StandInEngine:
    """Deterministic stand-in for FusionEngine: a target's pose is the last position implied by
    an anchor's observation of it (eq. 3), heading from the target's own last observation."""

    def __init__(self, unit_ids, anchors=None, **config):
        self.unit_ids = tuple(sorted(unit_ids))
        self.anchors = dict(anchors or {})
        self.counters = {"accepted": 0, "rejected_unknown": 0}
        self._fix: dict[int, tuple[int, float, float]] = {}

    def add_observation(self, obs) -> bool:
        if obs.observer_id not in self.unit_ids or obs.target_id not in self.unit_ids:
            self.counters["rejected_unknown"] += 1
            return False
        a = self.anchors.get(obs.observer_id)
        if a is None:
            self.counters["rejected_unknown"] += 1
            return False
        ang = obs.bearing_rad + a.pose.phi_rad
        x = a.pose.x_m + obs.range_m * math.cos(ang)
        y = a.pose.y_m + obs.range_m * math.sin(ang)
        self._fix[obs.target_id] = (obs.t_capture_us, x, y)
        self.counters["accepted"] += 1
        return True

    def estimate(self, unit_id, t_us):
        if unit_id in self.anchors:
            a = self.anchors[unit_id]
            return PoseEstimate(unit_id, t_us, a.pose, a.cov)
        fix = self._fix.get(unit_id)
        if fix is None:
            return None
        t_fix, x, y = fix
        age_s = (t_us - t_fix) * 1e-6
        var = 1e-4 + 1e-3 * abs(age_s)  # grows while coasting
        return PoseEstimate(unit_id, t_us, Pose2(x, y, 0.0), np.diag([var, var, 1e-3]),
                            valid=age_s < 2.0)

    def estimates(self, t_us):
        out = {}
        for uid in self.unit_ids:
            est = self.estimate(uid, t_us)
            if est is not None:
                out[uid] = est
        return out
