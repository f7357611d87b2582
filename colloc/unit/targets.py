"""The unit's target scheduler: what it knows about each peer, which one to visit next, and the
bookkeeping of a visit (how long, how many measurements, how many tries, why it ended)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from colloc.unit.params import SchedulerParams


def _both_ends_unseen() -> dict[float, bool]:
    return {1.0: False, -1.0: False}


@dataclass
class TargetState:
    """What the unit knows about one peer; ``status`` marks what could not be measured."""

    target_id: int
    pair: tuple[str, str]
    status: str = "unseen"  # unseen | seen | measured | lost
    last_seen_us: int | None = None
    last_bearing_rad: float | None = None  # unit frame, where it was last seen
    last_measured_us: int | None = None
    last_range_m: float | None = None
    measured_bearing_rad: float | None = None
    observations: int = 0
    failed_visits: int = 0
    retry_after_us: int = 0
    # sweep ends reached while searching for it since it was last seen (kept across visits,
    # so a search interrupted to measure another target resumes instead of starting over)
    swept_ends: dict = field(default_factory=_both_ends_unseen)

    def forget_sweep(self) -> None:
        self.swept_ends = _both_ends_unseen()


@dataclass
class Visit:
    """One visit of the current target."""

    start_us: int = 0
    measured: int = 0
    attempts: int = 0  # centred frames spent trying to measure


class TargetScheduler:
    """Chooses the target to visit (the stalest, sooner when its fused estimate is uncertain,
    never the same twice in a row when others wait) and keeps the visit's count."""

    def __init__(self, targets: Mapping[int, tuple[str, str]], params: SchedulerParams,
                 uncertainty: Callable[[int], float | None] | None = None):
        self.params = params
        self.order = list(targets)
        self.targets = {tid: TargetState(tid, tuple(pair)) for tid, pair in targets.items()}
        # uncertainty(target_id) -> how uncertain the fused estimate of it is (e.g. m^2), or None
        self.uncertainty = uncertainty
        self.visit_timeout_us = int(params.visit_timeout_s * 1e6)
        self.retry_lost_us = int(params.retry_lost_after_s * 1e6)
        self.memory_us = int(params.memory_s * 1e6)
        self.opportunity_us = int(params.opportunity_s * 1e6)
        self.current: int | None = None
        self.last_visited: int | None = None
        self.visit = Visit()

    def score(self, state: TargetState, now_us: int) -> float:
        if state.last_measured_us is None:
            staleness = 1e9  # never measured: first
        else:
            staleness = (now_us - state.last_measured_us) / 1e6
        if self.uncertainty is not None:
            u = self.uncertainty(state.target_id)
            if u is not None and math.isfinite(u):
                staleness *= 1.0 + self.params.uncertainty_weight * max(0.0, u)
        if state.last_seen_us is not None and now_us - state.last_seen_us < self.memory_us:
            staleness *= 2.0  # in view or nearly: cheap to measure
        return staleness

    def choose(self, now_us: int) -> int:
        ready = [s for s in self.targets.values() if s.retry_after_us <= now_us]
        if not ready:
            return min(self.targets.values(), key=lambda s: s.retry_after_us).target_id
        if len(ready) > 1:  # cycle: never the same target twice in a row when others wait
            ready = [s for s in ready if s.target_id != self.last_visited] or ready
        best = max(ready, key=lambda s: (self.score(s, now_us), -self.order.index(s.target_id)))
        return best.target_id

    def opportunity(self, in_view, ambiguous: set, *, fresh: bool, t_us: int) -> int | None:
        """While the current target is searched for, a target in view that has not been
        measured for ``opportunity_s`` (or never) is worth measuring first: the sweep then
        pays for itself. The target searched for stays due."""
        if not fresh or self.opportunity_us <= 0:
            return None
        due = [t for t in in_view if t != self.current and t not in ambiguous
               and self.targets[t].retry_after_us <= t_us
               and (self.targets[t].last_measured_us is None
                    or t_us - self.targets[t].last_measured_us > self.opportunity_us)]
        if not due:
            return None
        return max(due, key=lambda t: self.score(self.targets[t], t_us))

    def timed_out(self, t_us: int) -> bool:
        return t_us - self.visit.start_us > self.visit_timeout_us

    def measured_once(self) -> bool:
        """Count a measurement of this visit; True when the visit has all it came for."""
        self.visit.measured += 1
        return self.visit.measured >= self.params.measurements_per_visit

    def attempted(self) -> bool:
        """Count a try at measuring; True when the visit has tried often enough to give up."""
        self.visit.attempts += 1
        return self.visit.attempts >= self.params.max_attempts_per_visit

    def end_visit(self, now_us: int, success: bool, why: str, *, counters: dict,
                  events) -> None:
        """Close the current visit; a failed one delays the target's next visit."""
        state = self.targets[self.current]
        counters["visits"] += 1
        if not success:
            counters["visits_failed"] += 1
            state.failed_visits += 1
            state.retry_after_us = now_us + self.retry_lost_us
            if why == "not found":
                counters["targets_lost"] += 1
                state.status = "lost"
                state.forget_sweep()
            events.append((now_us, state.target_id, why))
        self.last_visited = self.current
        self.current = None

    def tracked(self, now_us: int) -> int:
        """Targets measured recently (COLLOC_UNIT_STATUS.targets_tracked)."""
        return sum(1 for s in self.targets.values() if s.last_measured_us is not None
                   and now_us - s.last_measured_us < 3 * self.memory_us)
