"""Initial poses for the joint solve, grown from the known units outward (eq. 6 and eq. 10).

A unit gets its position from any unit of known pose that observes it (eq. 6), or, when nobody
known sees it, from two known units it observes itself (their bearing difference fixes its
heading); its heading from any unit of known position it observes (bearing to it, as eq. 10
without the reverse bearing). Repeated until nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colloc.base.errors import EstimationError
from colloc.base.types import wrap_angle


class UnplacedUnits(EstimationError):
    """Some units cannot be placed from the known ones; ``units`` lists them."""

    def __init__(self, message: str, units: list[int]):
        super().__init__(message)
        self.units = units


def initial_poses(ids, obs_i, obs_j, *, range_m, bearing_rad, known, initial):
    """Starting poses for every unit in ``ids``.

    Parameters
    ----------
    ids : list of int
    obs_i, obs_j : ndarray, shape (M,)
        Observer and target ids.
    range_m, bearing_rad : ndarray, shape (M,)
    known : dict id -> (3,) array
        Units of known pose (anchors, gauge).
    initial : dict id -> (3,) array
        Caller's guesses, used as they are.

    Returns
    -------
    guesses : dict id -> (3,) array
    observed : dict id -> bool
        Whether the unit's heading is constrained (known, or it observes someone).

    Raises
    ------
    UnplacedUnits
        A unit that no chain of observations connects to the known units.
    """
    ids = [int(u) for u in ids]
    where = {u: k for k, u in enumerate(ids)}
    pairs = _mean_pairs(ids, obs_i, obs_j, range_m=range_m, bearing_rad=bearing_rad)
    placed = _seeded(where, known, initial)
    while True:
        # both rules run every round; resection only once neither places anything
        by_observers = _positions_from_observers(pairs, placed)
        by_targets = _headings_from_targets(pairs, placed)
        if not (by_observers or by_targets or _resect(pairs, placed)):
            break
    missing = [ids[k] for k in np.flatnonzero(~placed.has_pos)]
    if missing:
        raise UnplacedUnits(
            f"unit(s) {missing} are not connected to the anchors/gauge by enough observations",
            missing)
    observes = np.bincount(pairs.observer, minlength=pairs.n) > 0
    known_k = {where[int(u)] for u in known if int(u) in where}
    observed = {u: bool(k in known_k or observes[k]) for k, u in enumerate(ids)}
    pos, head = placed.pos, placed.head
    guesses = {u: np.array([pos[k, 0], pos[k, 1], head[k] if placed.has_head[k] else 0.0])
               for k, u in enumerate(ids)}
    return guesses, observed


@dataclass(frozen=True)
class _Pairs:
    """One mean measurement per ordered (observer, target) pair, units by index into ids."""

    n: int  # number of units
    observer: np.ndarray  # (P,) unit index
    target: np.ndarray  # (P,) unit index
    range_m: np.ndarray  # (P,) mean range
    bearing_rad: np.ndarray  # (P,) circular mean bearing


@dataclass
class _Placement:
    """The poses placed so far; the rules below fill it in place."""

    pos: np.ndarray  # (N, 2) position, valid where has_pos
    head: np.ndarray  # (N,) heading, valid where has_head
    has_pos: np.ndarray  # (N,) bool
    has_head: np.ndarray  # (N,) bool


def _mean_pairs(ids, obs_i, obs_j, *, range_m, bearing_rad) -> _Pairs:
    # one mean measurement per ordered pair keeps every round O(pairs)
    n = len(ids)
    ida = np.asarray(ids)
    oi, oj = np.searchsorted(ida, obs_i), np.searchsorted(ida, obs_j)
    key, inv = np.unique(oi * n + oj, return_inverse=True)
    cnt = np.bincount(inv)
    pr = np.bincount(inv, weights=range_m) / cnt
    pb = np.arctan2(np.bincount(inv, weights=np.sin(bearing_rad)),
                    np.bincount(inv, weights=np.cos(bearing_rad)))
    pi, pj = np.divmod(key, n)
    return _Pairs(n, pi, pj, pr, pb)


def _seeded(where: dict[int, int], known, initial) -> _Placement:
    """The caller's guesses and the known poses (these win), as a placement to grow."""
    n = len(where)
    placed = _Placement(np.zeros((n, 2)), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool))
    for u, p in {**initial, **known}.items():
        k = where.get(int(u))
        if k is None:
            continue  # a guess for a unit this window does not mention
        placed.pos[k], placed.head[k] = np.asarray(p[:2], float), float(p[2])
        placed.has_pos[k] = placed.has_head[k] = True
    return placed


def _positions_from_observers(pairs: _Pairs, placed: _Placement) -> bool:
    """Eq. 6 from every observer of known pose to a target of unknown position."""
    pi, pj, n, pos = pairs.observer, pairs.target, pairs.n, placed.pos
    e = placed.has_head[pi] & placed.has_pos[pi] & ~placed.has_pos[pj]
    if not e.any():
        return False
    a = placed.head[pi[e]] + pairs.bearing_rad[e]
    pr = pairs.range_m[e]
    c = np.bincount(pj[e], minlength=n)
    sx = np.bincount(pj[e], weights=pos[pi[e], 0] + pr * np.cos(a), minlength=n)
    sy = np.bincount(pj[e], weights=pos[pi[e], 1] + pr * np.sin(a), minlength=n)
    new = c > 0
    pos[new] = np.column_stack([sx[new], sy[new]]) / c[new, None]
    placed.has_pos |= new
    return True


def _headings_from_targets(pairs: _Pairs, placed: _Placement) -> bool:
    """Heading of a placed unit from the bearing to any placed unit it observes (eq. 10's
    geometry without the reverse bearing)."""
    pi, pj, n, pos = pairs.observer, pairs.target, pairs.n, placed.pos
    e = placed.has_pos[pi] & ~placed.has_head[pi] & placed.has_pos[pj]
    if not e.any():
        return False
    d = pos[pj[e]] - pos[pi[e]]
    a = np.arctan2(d[:, 1], d[:, 0]) - pairs.bearing_rad[e]
    c = np.bincount(pi[e], minlength=n)
    ss = np.bincount(pi[e], weights=np.sin(a), minlength=n)
    cc = np.bincount(pi[e], weights=np.cos(a), minlength=n)
    new = c > 0
    placed.head[new] = np.arctan2(ss[new], cc[new])
    placed.has_head |= new
    return True


def _resect(pairs: _Pairs, placed: _Placement) -> bool:
    """Place one unit nobody known sees from two placed units it observes; True if it did."""
    pi, pj, pr, pb = pairs.observer, pairs.target, pairs.range_m, pairs.bearing_rad
    pos, has_pos = placed.pos, placed.has_pos
    for c in np.flatnonzero(~has_pos):
        e = np.flatnonzero((pi == c) & has_pos[pj])
        if e.size < 2:
            continue
        loc = pr[e, None] * np.column_stack([np.cos(pb[e]), np.sin(pb[e])])
        # the pair with the longest baseline fixes the heading best
        a, b = 0, int(np.argmax(np.linalg.norm(loc - loc[0], axis=1)))
        local, world = loc[a] - loc[b], pos[pj[e[a]]] - pos[pj[e[b]]]
        if np.linalg.norm(local) < 1e-9:
            continue
        # rotation taking the local baseline onto the world baseline
        phi = np.arctan2(world[1], world[0]) - np.arctan2(local[1], local[0])
        rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        pos[c] = np.mean(pos[pj[e]] - loc @ rot.T, axis=0)
        placed.head[c] = wrap_angle(phi)
        has_pos[c] = placed.has_head[c] = True
        return True
    return False
