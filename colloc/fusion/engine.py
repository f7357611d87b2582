"""FusionEngine: the one stateful fusion node (hub, each unit, simulator, replay).

Observations (range/bearing between two units, stamped at capture) go in; every non-anchor
unit's pose (x, y, phi) with a 3x3 covariance, predicted to any time, comes out.

- Anchors are units of known pose: static (given at construction) or moving (``set_anchor``
  with a time history, interpolated at each observation's capture time).
- Each estimated unit has a ``track.Track`` (EKF over x, y, phi, vx, vy). An observation of
  it by a known unit updates its position (eq. 3-7 in EKF form, the observer's covariance
  folded into the measurement noise); its own observation of a known unit updates position
  and heading (the EKF form of eq. 10: the bearing it measures fixes its heading). Between two
  estimated units both sides take the measurement (plus the other side's covariance) by
  covariance intersection, since their correlation is unknown; such relayed fixes never
  confirm a (re)start on their own.
- A unit nobody observes is placed when it sees two known units within ``resect_window_s``
  (two-point resection: position and heading at once).
- A (re)started track is valid only once confirmed: position fixes by two different known
  units (or a two-point resection) agree with it, or several fixes from one over
  ``confirm_span_s`` (a camera can mis-read a barcode a few frames running); the unit's own
  sightings never confirm (its heading came from them); and while its position std is below
  ``max_pos_std_m`` and it has coasted less than ``max_coast_s``.
- Time-correlated sensor errors (``range_corr``/``bearing_corr``): successive measurements of
  one pair are de-weighted by the AR(1) factor, so a burst of near-copies is not taken as
  independent evidence (MRCLAM's camera ranges: rho ~0.93 exp(-dt / 8 s)).
- Out-of-order input: with ``reorder_lag_s`` > 0 inputs wait in a time-ordered buffer until
  they are that much older than the newest input seen; anything that still arrives older than
  a track's filter time is rejected and counted (``rejected_out_of_order``). No retrodiction.
- Bad input never reaches a filter: NaN/inf, negative range, non-positive variance, unknown or
  equal unit ids are counted rejections. Outliers are gated (``gated``).
- ``motion="odometry"``: each unit's wheel odometry (``add_odometry``) drives its prediction
  (unicycle); the default ``motion="cv"`` is a constant-velocity model with no inputs.
- Deterministic: plain float arithmetic in a fixed order; the same inputs in the same order
  give bit-identical outputs.
"""

from __future__ import annotations

import heapq
import math
from bisect import bisect_right
from collections.abc import Iterable, Mapping

import numpy as np

from colloc.base.errors import ConfigError
from colloc.base.types import Pose2, PoseEstimate
from colloc.fusion import track as tk

DEFAULTS = {
    "motion": "cv",  # "cv" | "odometry"
    "gate": tk.CHI2_2DOF_999,  # squared Mahalanobis distance, 2 dof
    # no accepted update this long -> re-initialise on the next fix (default: 10 s with the
    # cv model; with odometry the covariance decides, via reinit_pos_std_m and max_coast_s)
    "loss_s": -1.0,
    "jump_count": 4,  # consecutive agreeing gated-out fixes -> re-initialise there
    "max_coast_s": 60.0,  # an estimate this long after the last accepted update is invalid
    # ... and one whose position std (major axis) exceeds this: 4 sigma within 0.5 m, so an
    # estimate marked valid is off by more than half a metre about once in 3000
    "max_pos_std_m": 0.125,
    "reinit_pos_std_m": 1.0,  # a track this uncertain is restarted by the next direct fix
    "confirm_count": 3,  # a (re)start is valid after fixes from 2 observers, or this many
    "confirm_span_s": 2.0,  # ... from one observer spanning this long (mis-reads repeat)
    "resect_window_s": 0.25,  # an unplaced unit seeing two known units this close in time is
    # placed from those two observations alone (position and heading, 2-point resection)
    "reorder_lag_s": 0.0,  # hold inputs this long to put them in time order (0: no buffer)
    "anchor_hold_s": 1.0,  # a moving anchor's pose is used this far beyond its history
    "q_acc": 0.05,  # cv model: white acceleration density, m^2/s^3
    "q_phi": 0.3,  # cv model: heading random walk, rad^2/s (no odometry: it may turn at will)
    "init_speed_var": 0.25,  # velocity variance at (re)initialisation, m^2/s^2
    "odo_k_v": 0.1,  # odometry speed error, fraction of |v|
    "odo_v0_mps": 0.01,  # ... plus this floor
    "odo_k_w": 0.1,  # odometry yaw-rate error, fraction of |omega|
    "odo_w0_radps": 0.01,  # ... plus this floor
    "odo_hold_s": 1.0,  # an odometry sample older than this is not trusted
    "odo_tau_s": 1.0,  # correlation time of the odometry errors (variance ~ sigma^2 tau dt)
    "odo_k_sys": 0.03,  # systematic odometry error, fraction of the path coasted (std)
    # time-correlated measurement errors of one observer-target pair: rho(dt) =
    # corr * exp(-dt / corr_s) between successive fused measurements; each is de-weighted by
    # the AR(1) factor (1 + rho) / (1 - rho) so a burst counts about as one (0: white noise)
    "range_corr": 0.0,
    "range_corr_s": 1.0,
    "bearing_corr": 0.0,
    "bearing_corr_s": 1.0,
}

# entry bounds (generous: the bus applies a unit's physical ones): beyond them the filter's
# arithmetic breaks (a zero range divides by zero; 1e30 overflows what is sent on)
MIN_RANGE_M = 1e-3
MAX_RANGE_M = 1e4
MAX_ABS_BEARING_RAD = 1e3
MAX_VARIANCE = 1e6

# one range/bearing measurement as it is fused (variances after the AR(1) de-weighting):
# (range_m, bearing_rad, var_range_m2, var_bearing_rad2); a plain tuple, as building a NamedTuple
# per observation costs ~2% of the fusion rate
_Sighting = tuple[float, float, float, float]


_COUNTERS = (
    "accepted", "initialised", "heading_initialised", "gated", "resets", "uninitialised",
    "rejected_nonfinite", "rejected_negative_range", "rejected_range", "rejected_variance",
    "rejected_unknown_unit", "rejected_self", "rejected_out_of_order", "rejected_anchor_pair",
    "rejected_anchor_stale", "odometry", "rejected_odometry",
)


class _AnchorHistory:
    """Time history of a known unit's pose; linear interpolation (heading on the wrapped
    difference), held ``hold_us`` beyond either end; a single sample is held forever."""

    __slots__ = ("t", "x", "y", "phi", "cov")

    def __init__(self):
        self.t: list[int] = []
        self.x: list[float] = []
        self.y: list[float] = []
        self.phi: list[float] = []
        self.cov: list[tuple] = []

    def add(self, t_us, x, y, *, phi, cov3) -> bool:
        if self.t and t_us < self.t[-1]:
            return False
        self.t.append(t_us)
        self.x.append(x)
        self.y.append(y)
        self.phi.append(phi)
        self.cov.append(cov3)
        return True

    def at(self, t_us: int, hold_us: int):
        t = self.t
        n = len(t)
        if n == 1:
            return self.x[0], self.y[0], self.phi[0], self.cov[0]
        i = bisect_right(t, t_us)
        if i == 0:
            return (self.x[0], self.y[0], self.phi[0], self.cov[0]) if t[0] - t_us <= hold_us \
                else None
        if i == n:
            j = n - 1
            return (self.x[j], self.y[j], self.phi[j], self.cov[j]) if t_us - t[j] <= hold_us \
                else None
        a, b = i - 1, i
        f = (t_us - t[a]) / (t[b] - t[a])
        phi = tk.wrap(self.phi[a] + f * tk.wrap(self.phi[b] - self.phi[a]))
        cov = self.cov[a] if f < 0.5 else self.cov[b]
        return self.x[a] + f * (self.x[b] - self.x[a]), self.y[a] + f * (self.y[b] - self.y[a]), \
            phi, cov


def _cov3(est: PoseEstimate) -> tuple:
    c = np.asarray(est.cov, dtype=float)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)) or np.any(np.diag(c) < 0.0):
        raise ConfigError(f"anchor {est.unit_id}: cov must be a finite 3x3 with diag >= 0")
    return tuple(tuple(float(v) for v in row) for row in c)


def _finite(*vals) -> bool:
    return all(math.isfinite(v) for v in vals)


class FusionEngine:
    """Fuses range/bearing observations of units into tracked pose estimates.

    Parameters
    ----------
    unit_ids : iterable of int
        Every unit that may appear in an observation (anchors included).
    anchors : mapping unit id -> PoseEstimate
        Units of known, fixed pose. Moving anchors: ``set_anchor`` over time.
    **config
        Overrides of ``DEFAULTS`` (unknown keys raise ConfigError).
    """

    def __init__(self, unit_ids: Iterable[int], anchors: Mapping[int, PoseEstimate] = {},
                 **config):
        unknown = set(config) - set(DEFAULTS)
        if unknown:
            raise ConfigError(f"FusionEngine: unknown option(s) {sorted(unknown)}")
        cfg = {**DEFAULTS, **config}
        if cfg["motion"] not in ("cv", "odometry"):
            raise ConfigError(f"FusionEngine: motion must be 'cv' or 'odometry', "
                              f"got {cfg['motion']!r}")
        if cfg["loss_s"] < 0:
            cfg["loss_s"] = 10.0 if cfg["motion"] == "cv" else cfg["max_coast_s"]
        for key, val in cfg.items():
            if key != "motion" and not (isinstance(val, int | float) and not isinstance(val, bool)
                                        and math.isfinite(val) and val >= 0):
                raise ConfigError(f"FusionEngine: {key} must be a finite number >= 0, "
                                  f"got {val!r}")
        for key in ("jump_count", "confirm_count"):  # counts: 0 would index an empty history
            if cfg[key] < 1 or cfg[key] != int(cfg[key]):
                raise ConfigError(f"FusionEngine: {key} must be an integer >= 1, "
                                  f"got {cfg[key]!r}")
        self.config = cfg
        self.unit_ids = tuple(sorted(int(u) for u in unit_ids))
        self._units = frozenset(self.unit_ids)
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._gate = float(cfg["gate"])
        self._max_coast_us = int(cfg["max_coast_s"] * 1e6)
        self._max_var = float(cfg["max_pos_std_m"]) ** 2
        self._reinit_var = float(cfg["reinit_pos_std_m"]) ** 2
        self._confirm = int(cfg["confirm_count"])
        self._confirm_us = int(cfg["confirm_span_s"] * 1e6)
        self._lag_us = int(cfg["reorder_lag_s"] * 1e6)
        self._hold_us = int(cfg["anchor_hold_s"] * 1e6)
        self._anchors: dict[int, _AnchorHistory] = {}
        for uid, est in anchors.items():
            self.set_anchor(est if est.unit_id == uid else _relabel(est, uid))
        self._odo: dict[int, tk.OdometryLog] = {}
        self._tracks: dict[int, tk.Track] = {}
        for uid in self.unit_ids:
            odo = None
            if cfg["motion"] == "odometry":
                odo = tk.OdometryLog(k_v=cfg["odo_k_v"], v0_mps=cfg["odo_v0_mps"],
                                     k_w=cfg["odo_k_w"], w0_radps=cfg["odo_w0_radps"],
                                     tau_s=cfg["odo_tau_s"],
                                     hold_s=cfg["odo_hold_s"], k_sys=cfg["odo_k_sys"])
                self._odo[uid] = odo
            self._tracks[uid] = tk.Track(q_acc=cfg["q_acc"], q_phi=cfg["q_phi"], gate=self._gate,
                                         loss_s=cfg["loss_s"], jump_count=int(cfg["jump_count"]),
                                         init_speed_var=cfg["init_speed_var"], odometry=odo)
        self._corr = (float(cfg["range_corr"]), max(float(cfg["range_corr_s"]), 1e-9) * 1e6,
                      float(cfg["bearing_corr"]), max(float(cfg["bearing_corr_s"]), 1e-9) * 1e6)
        if not (self._corr[0] < 1.0 and self._corr[2] < 1.0):
            raise ConfigError("FusionEngine: range_corr and bearing_corr must be < 1")
        self._last_pair: dict[tuple[int, int], int] = {}
        self._resect_us = int(cfg["resect_window_s"] * 1e6)
        self._pending: dict[int, list] = {}  # unplaced unit -> its recent sightings of anchors
        self._heap: list = []
        self._seq = 0
        self._newest_us: int | None = None

    # --- inputs -------------------------------------------------------------------------------
    def set_anchor(self, est: PoseEstimate) -> bool:
        """Add a known pose of a unit at ``est.t_us`` (its history is interpolated). Returns
        False (counted) for a sample older than the last one of that anchor."""
        uid = int(est.unit_id)
        if uid not in self._units:
            raise ConfigError(f"anchor {uid} is not one of the engine's units {self.unit_ids}")
        p = est.pose
        if not _finite(p.x_m, p.y_m, p.phi_rad):
            raise ConfigError(f"anchor {uid}: non-finite pose")
        hist = self._anchors.setdefault(uid, _AnchorHistory())
        if not hist.add(int(est.t_us), float(p.x_m), float(p.y_m), phi=tk.wrap(float(p.phi_rad)),
                        cov3=_cov3(est)):
            self.counters["rejected_out_of_order"] += 1
            return False
        return True

    def add_observation(self, obs) -> bool:
        """Fuse (or buffer) one Observation. False = rejected; the reason is counted.

        With a reorder buffer, True means "valid and buffered"; its fate is counted later."""
        c = self.counters
        try:
            o, t = int(obs.observer_id), int(obs.target_id)
            t_us = int(obs.t_capture_us)
            rng, brg = float(obs.range_m), float(obs.bearing_rad)
            vr, vb = float(obs.var_range_m2), float(obs.var_bearing_rad2)
        except (AttributeError, TypeError, ValueError, OverflowError):
            c["rejected_nonfinite"] += 1
            return False
        isf = math.isfinite
        if not (isf(rng) and isf(brg) and isf(vr) and isf(vb)):
            c["rejected_nonfinite"] += 1
            return False
        if rng < 0.0:
            c["rejected_negative_range"] += 1
            return False
        if not MIN_RANGE_M <= rng <= MAX_RANGE_M or abs(brg) > MAX_ABS_BEARING_RAD:
            # 0 (a lidar glitch) divides by zero in the Jacobian; 1e30 overflows downstream
            c["rejected_range"] += 1
            return False
        if not (0.0 < vr <= MAX_VARIANCE and 0.0 < vb <= MAX_VARIANCE):
            c["rejected_variance"] += 1
            return False
        if o not in self._units or t not in self._units:
            c["rejected_unknown_unit"] += 1
            return False
        if o == t:
            c["rejected_self"] += 1
            return False
        item = (o, t, rng, brg, vr, vb)
        if self._lag_us == 0:
            return self._fuse(t_us, item)
        self._push(t_us, 1, item)
        return True

    def add_odometry(self, unit_id: int, t_us: int, v_mps: float, omega_radps: float) -> bool:
        """Wheel odometry of an estimated unit (motion="odometry" only): forward speed and yaw
        rate, held until the next sample. False (counted) if unusable."""
        uid, t_us = int(unit_id), int(t_us)
        v, w = float(v_mps), float(omega_radps)
        if uid not in self._odo or not _finite(v, w):
            self.counters["rejected_odometry"] += 1
            return False
        if self._lag_us == 0:
            return self._odometry(t_us, (uid, v, w))
        self._push(t_us, 0, (uid, v, w))
        return True

    def flush(self) -> None:
        """Process every buffered input now (end of a log, or a shutdown)."""
        while self._heap:
            self._dispatch(heapq.heappop(self._heap))

    def _push(self, t_us: int, kind: int, item) -> None:
        # equal times: odometry (kind 0) before observations (kind 1), then arrival order
        heapq.heappush(self._heap, (t_us, kind, self._seq, item))
        self._seq += 1
        if self._newest_us is None or t_us > self._newest_us:
            self._newest_us = t_us
        horizon = self._newest_us - self._lag_us
        while self._heap and self._heap[0][0] <= horizon:
            self._dispatch(heapq.heappop(self._heap))

    def _dispatch(self, entry) -> None:
        t_us, kind, _, item = entry
        if kind == 1:
            self._fuse(t_us, item)
        else:
            self._odometry(t_us, item)

    def _odometry(self, t_us: int, item) -> bool:
        uid, v, w = item
        log = self._odo[uid]
        t_trk = self._tracks[uid].t_us
        if (log.t and t_us < log.t[-1]) or (t_trk is not None and t_trk > t_us):
            self.counters["rejected_out_of_order"] += 1
            return False
        log.append(t_us, v, w)
        self.counters["odometry"] += 1
        # keep the filter near the odometry's time so a prediction integrates only a short tail
        # (inputs are in time order here: the reorder buffer, if any, has sorted them)
        if t_trk is not None and t_us - t_trk > 50_000:
            self._tracks[uid].advance(t_us)
        return True

    # --- fusion -------------------------------------------------------------------------------
    def _anchor_at(self, uid: int, t_us: int):
        return self._anchors[uid].at(t_us, self._hold_us)

    def _fuse(self, t_us: int, item) -> bool:
        o, t, rng, brg, vr, vb = item
        pair = (o, t)
        last = self._last_pair.get(pair)
        if last is not None and t_us >= last and (self._corr[0] > 0.0 or self._corr[2] > 0.0):
            cr, tr, cb, tb = self._corr
            dt = t_us - last
            rho = cr * math.exp(-dt / tr)
            vr *= (1.0 + rho) / (1.0 - rho)
            rho = cb * math.exp(-dt / tb)
            vb *= (1.0 + rho) / (1.0 - rho)
        ok = self._fuse_one(t_us, o, t, (rng, brg, vr, vb))
        if ok:
            self._last_pair[pair] = t_us
        return ok

    def _fuse_one(self, t_us, o, t, meas: _Sighting) -> bool:
        c = self.counters
        o_known, t_known = o in self._anchors, t in self._anchors
        if o_known and t_known:
            c["rejected_anchor_pair"] += 1
            return False
        if o_known:
            a = self._anchor_at(o, t_us)
            if a is None:
                c["rejected_anchor_stale"] += 1
                return False
            return self._target_update(self._tracks[t], t_us, a, meas, ci=False, obs_id=o)
        if t_known:
            a = self._anchor_at(t, t_us)
            if a is None:
                c["rejected_anchor_stale"] += 1
                return False
            return self._observer_update(self._tracks[o], t_us, a, meas, ci=False, tgt_id=t,
                                         obs_id=o)
        return self._mutual_update(t_us, o, t, meas)

    def _resets(self, trk: tk.Track, before: int) -> None:
        self.counters["resets"] += trk.reset_counter - before

    def _target_update(self, trk: tk.Track, t_us, obs_pose, meas: _Sighting, *, ci: bool,
                       obs_id: int | None = None) -> bool:
        """The observer's pose (x, y, phi, cov3) is given; update the target's track."""
        c = self.counters
        rng, brg, vr, vb = meas
        if trk.t_us is not None and t_us < trk.t_us:
            c["rejected_out_of_order"] += 1
            return False
        ox, oy, ophi, oc = obs_pose
        # eq. 3: the fix this observation implies, and eq. 5-7's first-order covariance
        ang = ophi + brg
        ca, sa = math.cos(ang), math.sin(ang)
        fx, fy = ox + rng * ca, oy + rng * sa
        cxx, cxy, cyy = _fix_cov(ca, sa, rng, vr, vb, oc)
        before = trk.reset_counter
        if trk.t_us is not None and not trk.lost(t_us):
            trk.advance(t_us)  # the restart test below is on the covariance at t_us
        if trk.t_us is None or trk.lost(t_us) or _major_var(trk.P) > self._reinit_var:
            trk.initialise(t_us, fx, fy, cov_xy=((cxx, cxy), (cxy, cyy)), source=obs_id)
            self._resets(trk, before)
            c["initialised"] += 1
            return True
        trk.advance(t_us)
        s = trk.s
        r, direction, h_obs, h_tgt = tk.rb_jacobian(ox, oy, s[0], s[1])
        if r < 1e-6:
            c["gated"] += 1
            return False
        # measurement noise: the sensor's plus the observer's pose uncertainty mapped through h
        r_cov = _fold3(h_obs, oc, vr, vb)
        h = ((h_tgt[0][0], h_tgt[0][1], 0.0), (h_tgt[1][0], h_tgt[1][1], 0.0))
        nu1 = tk.wrap(brg - (direction - ophi))
        fix = (fx, fy, cxx + cyy)
        # a fix relayed by an estimated unit neither confirms a start nor signals a jump
        ok = trk.fuse(t_us, (rng - r, nu1), h, r_cov, fix=None if ci else fix,
                      source=None if ci else obs_id, ci=ci)
        self._resets(trk, before)
        if ok:
            c["accepted"] += 1
        else:
            c["gated"] += 1
        return ok

    def _observer_update(self, trk: tk.Track, t_us, tgt_pose, meas: _Sighting, *, ci: bool,
                         tgt_id: int | None = None, obs_id: int | None = None) -> bool:
        """The target's position is given (x, y, _, cov3); update the observer's track,
        position and heading (the unit's own bearing to a known unit fixes its heading)."""
        c = self.counters
        rng, brg, vr, vb = meas
        running = trk.t_us is not None and not trk.lost(t_us)
        if running:
            if t_us < trk.t_us:
                c["rejected_out_of_order"] += 1
                return False
            trk.advance(t_us)
        if not running or _major_var(trk.P) > self._reinit_var:
            # unplaced, lost, or too uncertain to linearise about: place it afresh if it has
            # now seen two known units; one range/bearing alone only says "on this circle"
            if obs_id is not None and self._resect(trk, obs_id, t_us, tgt_id=tgt_id,
                                                   tgt_pose=tgt_pose, meas=meas):
                return True
            if not running:
                c["uninitialised"] += 1
                return False
        tx, ty, _, tc = tgt_pose
        s, P = trk.s, trk.P
        r, direction, h_obs, h_tgt = tk.rb_jacobian(s[0], s[1], tx, ty)
        if r < 1e-6:
            c["gated"] += 1
            return False
        if not trk.heading_known:
            # eq. 10 in position form: heading = direction to the known unit - measured bearing;
            # first order in the unit's position (correlated with it: grad) and the known unit's
            gx, gy = (ty - s[1]) / (r * r), -(tx - s[0]) / (r * r)
            var_phi = vb + (gx * gx * (P[0][0] + tc[0][0]) + gy * gy * (P[1][1] + tc[1][1])
                            + 2.0 * gx * gy * (P[0][1] + tc[0][1]))
            trk.set_heading(direction - brg, var_phi, (gx, gy))
            c["heading_initialised"] += 1
            return True
        r_cov = _fold2(h_tgt, tc, vr, vb)
        before = trk.reset_counter
        # the unit's own sighting never confirms a (re)start: its heading was derived from its
        # own sightings about the (possibly mis-read) start position, so a bearing agrees by
        # construction and only the range is tested (a mis-read "confirmed" itself that way)
        ok = trk.fuse(t_us, (rng - r, tk.wrap(brg - (direction - s[2]))), h_obs, r_cov,
                      source=None, ci=ci)
        self._resets(trk, before)
        if ok:
            c["accepted"] += 1
        else:
            c["gated"] += 1
        return ok

    def _resect(self, trk: tk.Track, uid: int, t_us, *, tgt_id, tgt_pose,
                meas: _Sighting) -> bool:
        """Place an unplaced unit from its sightings of two different known units within
        ``resect_window_s``: the rigid motion taking the two points as seen in the unit's frame
        onto their known positions gives (x, y, phi). False (sighting kept) if no pair yet."""
        tx, ty, _, tc = tgt_pose
        rng, brg, vr, vb = meas
        mine = (t_us, tgt_id, tx, ty, tc[0][0] + tc[1][1], rng, brg, vr, vb)
        pend = [e for e in self._pending.get(uid, ()) if t_us - e[0] <= self._resect_us]
        other = next((e for e in reversed(pend) if e[1] != tgt_id), None)
        pend.append(mine)
        self._pending[uid] = pend[-8:]
        if other is None:
            return False
        (_, ida, ax, ay, va, ra, ba, vra, vba), (_, idb, bx, by, vb_, rb, bb, vrb, vbb) = \
            other, mine
        lax, lay = ra * math.cos(ba), ra * math.sin(ba)  # the two known units, unit frame
        lbx, lby = rb * math.cos(bb), rb * math.sin(bb)
        d_loc = math.hypot(lbx - lax, lby - lay)
        d_world = math.hypot(bx - ax, by - ay)
        # each sighting's position error (range along, bearing across) plus the anchor's own
        e2a = vra + ra * ra * vba + va
        e2b = vrb + rb * rb * vbb + vb_
        if d_loc < 0.5 or abs(d_loc - d_world) > 3.0 * math.sqrt(e2a + e2b) + 0.05:
            return False  # too close to tell the heading, or the two sightings disagree
        phi = tk.wrap(math.atan2(by - ay, bx - ax) - math.atan2(lby - lay, lbx - lax))
        c, s = math.cos(phi), math.sin(phi)
        px = 0.5 * ((ax - (c * lax - s * lay)) + (bx - (c * lbx - s * lby)))
        py = 0.5 * ((ay - (s * lax + c * lay)) + (by - (s * lbx + c * lby)))
        var_phi = (e2a + e2b) / (d_world * d_world)
        dt_s = (mine[0] - other[0]) * 1e-6
        var_p = max(e2a + ra * ra * var_phi, e2b + rb * rb * var_phi) \
            + self.config["init_speed_var"] * dt_s * dt_s  # it may have moved in between
        before = trk.reset_counter
        # the position follows the heading (p = a - R(phi) l_a, averaged over both): its
        # error along -0.5 dR/dphi (l_a + l_b) is correlated with the heading's
        mx, my = 0.5 * (lax + lbx), 0.5 * (lay + lby)
        cross = ((s * mx + c * my) * var_phi, (s * my - c * mx) * var_phi)
        trk.initialise(t_us, px, py, cov_xy=((var_p, 0.0), (0.0, var_p)), phi=phi,
                       var_phi=var_phi, source=(ida, idb), cov_xy_phi=cross)
        self._resets(trk, before)
        self._pending.pop(uid, None)
        self.counters["initialised"] += 1
        return True

    def _mutual_update(self, t_us, o_id: int, t_id: int, meas: _Sighting) -> bool:
        c = self.counters
        to, tt = self._tracks[o_id], self._tracks[t_id]
        o_ok = to.t_us is not None and not to.lost(t_us)
        t_ok = tt.t_us is not None and not tt.lost(t_us)
        if not o_ok or not to.heading_known:
            c["uninitialised"] += 1
            return False
        if (t_ok and t_us < tt.t_us) or t_us < to.t_us:
            c["rejected_out_of_order"] += 1
            return False
        so, po = to.predicted(t_us)
        obs_pose = (so[0], so[1], so[2], tuple(tuple(po[i][:3]) for i in range(3)))
        if not t_ok:
            return self._target_update(tt, t_us, obs_pose, meas, ci=True, obs_id=o_id)
        st, pt = tt.predicted(t_us)
        tgt_pose = (st[0], st[1], st[2], tuple(tuple(pt[i][:3]) for i in range(3)))
        # both tracks take the measurement by covariance intersection: their correlation
        # (they may have been placed by the same anchors) is unknown
        n_acc = c["accepted"]
        if not self._target_update(tt, t_us, obs_pose, meas, ci=True, obs_id=o_id):
            return False
        c["accepted"] = n_acc  # count the pair once
        return self._observer_update(to, t_us, tgt_pose, meas, ci=True)

    # --- outputs ------------------------------------------------------------------------------
    def estimate(self, unit_id: int, t_us: int) -> PoseEstimate | None:
        """The unit's pose predicted to ``t_us`` (anchors: their known pose), or None before
        its first fix. ``valid`` is False once the estimate has coasted more than
        ``max_coast_s`` or its position std exceeds ``max_pos_std_m``. A time before the
        filter's own time returns the filter's state, stamped with that time (no smoothing)."""
        uid, t_us = int(unit_id), int(t_us)
        if uid not in self._units:
            raise ConfigError(f"unknown unit {uid}")
        if uid in self._anchors:
            a = self._anchor_at(uid, t_us)
            if a is None:
                hist = self._anchors[uid]
                a, valid = hist.at(hist.t[-1], 0), False
            else:
                valid = True
            x, y, phi, cov = a
            return PoseEstimate(uid, t_us, Pose2(x, y, phi), np.array(cov), (0.0, 0.0), 0, valid)
        trk = self._tracks[uid]
        if trk.t_us is None:
            return None
        t_out = max(t_us, trk.t_us)
        s, P = trk.predicted(t_out)
        valid = (t_out - trk.t_update_us <= self._max_coast_us and _major_var(P) <= self._max_var
                 and trk.is_confirmed(self._confirm, self._confirm_us))
        if not _finite(*s):
            valid = False  # never happens with finite inputs; kept so a NaN can never pass
        cov = np.array([P[0][:3], P[1][:3], P[2][:3]])
        return PoseEstimate(uid, t_out, Pose2(s[0], s[1], s[2]), cov, (s[3], s[4]),
                            trk.reset_counter, bool(valid))

    def estimates(self, t_us: int) -> dict[int, PoseEstimate]:
        """Every unit's estimate at ``t_us`` (units without a fix yet are left out)."""
        out = {}
        for uid in self.unit_ids:
            est = self.estimate(uid, t_us)
            if est is not None:
                out[uid] = est
        return out

    def heading_known(self, unit_id: int) -> bool:
        """Whether an estimated unit's heading has been observed (anchors: True)."""
        uid = int(unit_id)
        return uid in self._anchors or self._tracks[uid].heading_known


def _relabel(est: PoseEstimate, uid: int) -> PoseEstimate:
    return PoseEstimate(uid, est.t_us, est.pose, est.cov, est.vel_mps, est.reset_counter,
                        est.valid)


def _major_var(P) -> float:
    """Largest eigenvalue of the position block of P (m^2)."""
    a, b, d = P[0][0], P[0][1], P[1][1]
    return 0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b)


def _fix_cov(ca, sa, rng, vr, vb, oc):
    """Eq. 7 with the observer's full pose covariance oc (3x3 over x, y, phi): the fix's
    (cxx, cxy, cyy) = J_r diag(vr, vb) J_r^T + J_s oc J_s^T, with J_s = [I | rng (-sa, ca)]
    (a calibrated observer's position-heading cross terms matter ahead of and behind it)."""
    jx, jy = -rng * sa, rng * ca  # d fix / d phi
    (o00, o01, o02), (_, o11, o12), (_, _, o22) = oc
    # J_s oc J_s^T, written out
    sxx = o00 + 2.0 * jx * o02 + jx * jx * o22
    syy = o11 + 2.0 * jy * o12 + jy * jy * o22
    sxy = o01 + jx * o12 + jy * o02 + jx * jy * o22
    vperp = rng * rng * vb
    return (vr * ca * ca + vperp * sa * sa + sxx, (vr - vperp) * ca * sa + sxy,
            vr * sa * sa + vperp * ca * ca + syy)


def _fold3(h, cov3, vr, vb):
    """R = diag(vr, vb) + h cov3 h^T for h 2x3 (observer pose uncertainty)."""
    (h00, h01, h02), (h10, h11, h12) = h
    c0, c1, c2 = cov3
    a0 = c0[0] * h00 + c0[1] * h01 + c0[2] * h02
    a1 = c1[0] * h00 + c1[1] * h01 + c1[2] * h02
    a2 = c2[0] * h00 + c2[1] * h01 + c2[2] * h02
    b0 = c0[0] * h10 + c0[1] * h11 + c0[2] * h12
    b1 = c1[0] * h10 + c1[1] * h11 + c1[2] * h12
    b2 = c2[0] * h10 + c2[1] * h11 + c2[2] * h12
    return (vr + h00 * a0 + h01 * a1 + h02 * a2, h10 * a0 + h11 * a1 + h12 * a2,
            vb + h10 * b0 + h11 * b1 + h12 * b2)


def _fold2(h, cov3, vr, vb):
    """R = diag(vr, vb) + h cov_xy h^T for h 2x2 (target position uncertainty)."""
    (h00, h01), (h10, h11) = h
    c00, c01, c11 = cov3[0][0], cov3[0][1], cov3[1][1]
    r00 = vr + h00 * (c00 * h00 + c01 * h01) + h01 * (c01 * h00 + c11 * h01)
    r01 = h10 * (c00 * h00 + c01 * h01) + h11 * (c01 * h00 + c11 * h01)
    r11 = vb + h10 * (c00 * h10 + c01 * h11) + h11 * (c01 * h10 + c11 * h11)
    return r00, r01, r11
