"""A thin stateful layer over ``solve_swarm``: a sliding time window of observations.

Each ``solve`` uses the observations of the last ``window_s`` seconds and starts from the
previous solution, so a slowly moving swarm converges in a couple of iterations. Bad input is a
counted rejection, never an exception from ``add``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping

from colloc.base.errors import ConfigError, EstimationError
from colloc.base.types import Observation, Pose2, PoseEstimate
from colloc.fusion.joint import JointSolution, solve_swarm

_COUNTERS = ("accepted", "rejected_invalid", "rejected_unknown_unit", "rejected_too_old",
             "solves", "failed_solves")


class SwarmWindow:
    """Joint swarm solves over a sliding window.

    Parameters
    ----------
    window_s : float
        Observations older than this (relative to the solve time) are dropped.
    anchors : mapping unit id -> PoseEstimate, optional
        As in ``solve_swarm``; replace with ``set_anchors``.
    unit_ids : iterable of int, optional
        Allowed ids; others are counted as ``rejected_unknown_unit``.
    **solve_kw
        Passed to ``solve_swarm`` (loss, anchor_mode, ...); ``partial`` defaults to True.
    """

    def __init__(self, window_s: float, anchors: Mapping[int, PoseEstimate] | None = None,
                 unit_ids: Iterable[int] | None = None, **solve_kw):
        if not (isinstance(window_s, int | float) and math.isfinite(window_s) and window_s > 0):
            raise ConfigError(f"SwarmWindow: window_s must be a finite number > 0, got {window_s}")
        self.window_us = int(window_s * 1e6)
        self.anchors = dict(anchors or {})
        self.unit_ids = None if unit_ids is None else frozenset(int(u) for u in unit_ids)
        self.solve_kw = {"partial": True, **solve_kw}
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self.last: JointSolution | None = None
        self._obs: deque[Observation] = deque()
        self._newest_us: int | None = None

    def set_anchors(self, anchors: Mapping[int, PoseEstimate]) -> None:
        self.anchors = dict(anchors)

    def add(self, obs: Observation) -> bool:
        """Queue one observation; False (counted) if it is unusable or already too old."""
        try:
            vals = (float(obs.range_m), float(obs.bearing_rad), float(obs.var_range_m2),
                    float(obs.var_bearing_rad2))
            o, t, t_us = int(obs.observer_id), int(obs.target_id), int(obs.t_capture_us)
        except (AttributeError, TypeError, ValueError, OverflowError):
            self.counters["rejected_invalid"] += 1
            return False
        if (not all(math.isfinite(v) for v in vals) or vals[0] < 0.0 or vals[2] <= 0.0
                or vals[3] <= 0.0 or o == t):
            self.counters["rejected_invalid"] += 1
            return False
        if self.unit_ids is not None and (o not in self.unit_ids or t not in self.unit_ids):
            self.counters["rejected_unknown_unit"] += 1
            return False
        if self._newest_us is not None and t_us < self._newest_us - self.window_us:
            self.counters["rejected_too_old"] += 1
            return False
        self._newest_us = t_us if self._newest_us is None else max(self._newest_us, t_us)
        self._obs.append(obs)
        self.counters["accepted"] += 1
        return True

    def solve(self, t_us: int | None = None) -> JointSolution | None:
        """Solve over (t_us - window, t_us] (default: up to the newest observation).

        Returns None (counted in ``failed_solves``) when the window holds nothing solvable.
        """
        if t_us is None:
            if self._newest_us is None:
                return None
            t_us = self._newest_us
        lo = int(t_us) - self.window_us
        while self._obs and self._obs[0].t_capture_us <= lo:
            self._obs.popleft()
        sel = [o for o in self._obs if lo < o.t_capture_us <= t_us]
        if not sel:
            self.counters["failed_solves"] += 1
            return None
        initial = None
        if self.last is not None:
            initial = {u: Pose2(*map(float, p)) for u, p in self.last.poses.items()
                       if u not in self.anchors and self.last.heading_observed.get(u, False)}
        try:
            sol = solve_swarm(sel, self.anchors, initial, unit_ids=self.unit_ids,
                              **self.solve_kw)
        except EstimationError:
            self.counters["failed_solves"] += 1
            return None
        self.counters["solves"] += 1
        self.last = sol
        return sol
