"""Initial poses for the joint solve, grown from the known units outward (eq. 6 and eq. 10).

A unit gets its position from any unit of known pose that observes it (eq. 6), or, when nobody
known sees it, from two known units it observes itself (their bearing difference fixes its
heading); its heading from any unit of known position it observes (bearing to it, as eq. 10
without the reverse bearing). Repeated until nothing changes.
"""

from __future__ import annotations

import numpy as np

from colloc.base.errors import EstimationError
from colloc.base.types import wrap_angle


class UnplacedUnits(EstimationError):
    """Some units cannot be placed from the known ones; ``units`` lists them."""

    def __init__(self, message: str, units: list[int]):
        super().__init__(message)
        self.units = units


def initial_poses(ids, obs_i, obs_j, range_m, bearing_rad, known, initial):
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
    n = len(ids)
    ida = np.asarray(ids)
    oi, oj = np.searchsorted(ida, obs_i), np.searchsorted(ida, obs_j)
    # one mean measurement per ordered pair keeps every round O(pairs)
    key, inv = np.unique(oi * n + oj, return_inverse=True)
    cnt = np.bincount(inv)
    pr = np.bincount(inv, weights=range_m) / cnt
    pb = np.arctan2(np.bincount(inv, weights=np.sin(bearing_rad)),
                    np.bincount(inv, weights=np.cos(bearing_rad)))
    pi, pj = np.divmod(key, n)

    pos, head = np.zeros((n, 2)), np.zeros(n)
    has_pos, has_head = np.zeros(n, bool), np.zeros(n, bool)
    where = {u: k for k, u in enumerate(ids)}
    for u, p in {**initial, **known}.items():
        k = where.get(int(u))
        if k is None:
            continue  # a guess for a unit this window does not mention
        pos[k], head[k] = np.asarray(p[:2], float), float(p[2])
        has_pos[k] = has_head[k] = True
    while True:
        progress = False
        # eq. 6 from every observer of known pose to a target of unknown position
        e = has_head[pi] & has_pos[pi] & ~has_pos[pj]
        if e.any():
            a = head[pi[e]] + pb[e]
            c = np.bincount(pj[e], minlength=n)
            sx = np.bincount(pj[e], weights=pos[pi[e], 0] + pr[e] * np.cos(a), minlength=n)
            sy = np.bincount(pj[e], weights=pos[pi[e], 1] + pr[e] * np.sin(a), minlength=n)
            new = c > 0
            pos[new] = np.column_stack([sx[new], sy[new]]) / c[new, None]
            has_pos |= new
            progress = True
        # heading of a placed unit from the bearing to any placed unit it observes (eq. 10's
        # geometry without the reverse bearing)
        e = has_pos[pi] & ~has_head[pi] & has_pos[pj]
        if e.any():
            d = pos[pj[e]] - pos[pi[e]]
            a = np.arctan2(d[:, 1], d[:, 0]) - pb[e]
            c = np.bincount(pi[e], minlength=n)
            ss = np.bincount(pi[e], weights=np.sin(a), minlength=n)
            cc = np.bincount(pi[e], weights=np.cos(a), minlength=n)
            new = c > 0
            head[new] = np.arctan2(ss[new], cc[new])
            has_head |= new
            progress = True
        if not progress:
            progress = _resect(n, pi, pj, pr, pb, pos, head, has_pos, has_head)
        if not progress:
            break
    missing = [ids[k] for k in np.flatnonzero(~has_pos)]
    if missing:
        raise UnplacedUnits(
            f"unit(s) {missing} are not connected to the anchors/gauge by enough observations"
        , missing)
    observes = np.bincount(pi, minlength=n) > 0
    known_k = {where[int(u)] for u in known if int(u) in where}
    observed = {u: bool(k in known_k or observes[k]) for k, u in enumerate(ids)}
    guesses = {u: np.array([pos[k, 0], pos[k, 1], head[k] if has_head[k] else 0.0])
               for k, u in enumerate(ids)}
    return guesses, observed


def _resect(n, pi, pj, pr, pb, pos, head, has_pos, has_head) -> bool:
    """Place one unit nobody known sees from two placed units it observes; True if it did."""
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
        head[c] = wrap_angle(phi)
        has_pos[c] = has_head[c] = True
        return True
    return False
