"""``colloc eval mrclam DIR [--json] [--plots OUTDIR]``: fusion on real MRCLAM data.

Sensor model (``colloc.experiments.mrclam_sensors``): characterised the paper's way (IV.C: targets
at known positions) from the robots' own measurements of the *fixed landmarks*
(Landmark_Groundtruth.dat, observer pose from Vicon):
- range model (``characterise_range``): the camera's "range" is the depth along its optical
  axis (rho cos bearing; chosen over plain range because it explains the landmark residuals
  better), then per observer an offset and a scale, and a bearing (mounting yaw) offset. This
  is what a deployed unit does when it self-calibrates on landmarks of known position; it is
  applied to every measurement before anything else (``--raw-range``: off); a range to a robot
  also loses the robot-target offset (a robot's barcode tube is not a landmark's), from the
  first half's robot-to-robot sightings among the reference robots;
- noise per observer and range bin, robust statistics (median / MAD), after that model;
- the time correlation of the errors (rho(dt) = c exp(-dt / tau), given to the engine);
- the odometry's lag behind the camera stamps (``characterise_odometry_lag``), from landmark
  bearings and the odometry alone (no ground truth; ``--raw-odometry-time``: off);
- the odometry's error rates (``characterise_odometry_noise``: speed and yaw-rate error per
  metre driven and radian turned, against the robot's own Vicon track, as the range model is;
  ``--default-odometry-noise``: the engine's defaults instead);
- with ``--calibrate-time``, the camera's stamp latency;
- with ``--odometry-scale``, the odometry's speed and yaw-rate scale factors.
The robot-to-robot measurements that are scored (the second half's) are not used for any of
it. By default (held out) everything is characterised on the first half of the recording
only and every mode is scored on the second half only (the filters still run from the
start), so no Vicon of the scored span reaches a sensor model; ``--in-sample``
characterises and scores on the whole recording (optimistic).

Modes, each scored against Vicon ground truth of the observed robot:
- individual: each robot-to-robot measurement on its own (eq. 3-7), observer pose from truth.
- collaborative: measurements of one robot by >= 2 different robots within ``--window`` s,
  fused with eq. 8-9; scored at the cluster's mean time.
- filtered: one FusionEngine per robot with every other robot as a (moving) anchor from truth;
  it fuses the others' observations of the robot and the robot's own observations of them;
  the robot's own wheel odometry drives the prediction (``--motion``); scored on a fixed grid.
- anchored: robots 1 and 2 known (truth), all others estimated from the robot-to-robot
  observations alone (plus their own odometry with ``--motion odometry``); positions and
  headings scored on the grid. The estimated robots' sensors never see their own Vicon: by
  default (``--anchored-calibration anchors``) their cameras get the fleet model (one range
  model fitted to the anchors' landmark sightings pooled, with the fleet's residual spread on
  them as noise) and the error correlation and odometry rates are the anchors'; with
  ``first-half`` (held out only) they are characterised on their own first-half Vicon, a
  calibration session before the scored half.
Filtered and anchored print their covariance consistency (NEES against Vicon), per robot too.
With ``--landmarks`` two more modes, ``filtered_landmarks`` and ``anchored_landmarks``, are the
same filters also fusing the robots' own sightings of the 15 fixed landmarks (static anchors at
their surveyed positions, the cameras modelled as in the other modes): no longer robot-to-robot
only, so reported beside the robot-to-robot rows, never in their place. The landmarks of the
scored half are used as sightings there, as a deployed robot would; their Vicon never is.

Coverage (filtered, anchored): on a fixed output grid (``--grid-hz``, from the first to the last
ground-truth sample of each estimated robot, gaps > 0.5 s of truth excluded), the share of grid
times at which the engine gives an estimate marked valid. Errors are taken at those times only.
Individual/collaborative coverage: the share of grid times within ``--window`` s of a scored
estimate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from colloc.base import progress
from colloc.base.errors import ConfigError
from colloc.base.types import Observation, Pose2, PoseEstimate, wrap_angle
from colloc.experiments import mrclam
from colloc.experiments.mrclam_sensors import (  # noqa: F401 - the characterisation, re-exported
    RangeModel,
    characterise_correlation,
    characterise_latency,
    characterise_noise,
    characterise_noise_per_observer,
    characterise_odometry_lag,
    characterise_odometry_noise,
    characterise_odometry_scale,
    characterise_range,
    fleet_model,
    scale_odometry,
    shift_measurements,
    shift_odometry,
)
from colloc.fusion.combine import information_fusion
from colloc.fusion.engine import FusionEngine
from colloc.fusion.gaussian import ObserverPose, polar_to_position

VICON_VAR = 1e-4  # Vicon ~1 cm: variance given to ground-truth anchor poses (m^2, rad^2)


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """How ``evaluate`` characterises and scores (each field is a ``colloc eval`` flag).

    ``motion``: the tracking filters' motion model, "odometry" (the robot's wheel odometry) or
    "cv" (constant velocity). ``hz``: the output grid. ``window_s``: the collaborative window.
    ``anchors``: the robots known in the anchored mode. ``robots``: load only these.
    ``holdout`` (default): characterise everything (latency, range model, noise, correlation,
    odometry rates) from the first half of the recording only, and score every mode on the
    second half only (the filters still run from the start). False: characterise and score
    on the whole recording (in-sample, optimistic).
    ``anchored_calibration``: how the anchored mode's estimated robots (all but ``anchors``)
    are characterised, never from their own ground truth over the scored span:
    ``"first-half"`` (held out only) from their landmark sightings and Vicon in the first
    half, a calibration session before the scored half; ``"anchors"`` (the default, the only
    choice in sample) from the anchors' sensors alone, the estimated robots' cameras given the
    fleet model and the odometry rates of the anchors' Creates.
    ``landmarks``: also run the filtered and anchored modes fusing the robots' measurements of
    the fixed landmarks (static anchors) too, as the extra modes ``filtered_landmarks`` and
    ``anchored_landmarks`` (the four robot-to-robot modes never use them).
    ``correlated``: give the engine the error correlation characterised from the landmarks
    (``characterise_correlation``); False treats successive measurements as independent.
    ``calibrate_time``: correct the measurement stamps by ``characterise_latency`` first.
    ``range_calibration``: correct every range by the per-observer ``RangeModel`` calibrated
    from the landmark sightings (``characterise_range``); False uses the raw ranges.
    ``odometry_lag``: shift the odometry stamps by ``characterise_odometry_lag`` (motion
    "odometry" only; no ground truth used).
    ``odometry_noise``: give the engine the odometry error rates of
    ``characterise_odometry_noise`` (motion "odometry" only; False: the engine's defaults).
    ``odometry_scale``: correct each robot's odometry speed and yaw rate by the scale factors
    of ``characterise_odometry_scale`` (motion "odometry" only; off by default: on Dataset 6
    it lowers the yaw-rate error rate but not the held-out filtered error, see the README).
    ``smoothed``: also report ``filtered_smoothed``, the filtered mode as an offline two-filter
    smoother (``reverse_dataset``, ``two_filter_smooth``): each grid time also gets the
    measurements after it. Not causal, so never in the filtered row's place."""

    motion: str = "odometry"
    hz: float = 10.0
    window_s: float = 0.25
    anchors: tuple[int, ...] = (1, 2)
    robots: tuple[int, ...] | None = None
    holdout: bool = True
    anchored_calibration: str = "anchors"
    landmarks: bool = False
    correlated: bool = True
    calibrate_time: bool = False
    range_calibration: bool = True
    odometry_lag: bool = True
    odometry_noise: bool = True
    odometry_scale: bool = False
    smoothed: bool = False

    def __post_init__(self):
        if self.motion not in ("odometry", "cv"):
            raise ConfigError(f"motion must be 'odometry' or 'cv', got {self.motion!r}")
        if self.anchored_calibration not in ("first-half", "anchors"):
            raise ConfigError(f"anchored_calibration must be 'first-half' or 'anchors', got "
                              f"{self.anchored_calibration!r}")
        if self.anchored_calibration == "first-half" and not self.holdout:
            raise ConfigError("in-sample scoring (no hold-out) would calibrate the anchored "
                              "robots on their own scored ground truth: use 'anchors'")

    def characterisation(self) -> dict:
        """The keywords of ``characterise`` these options set."""
        return {"motion": self.motion, "range_calibration": self.range_calibration,
                "correlated": self.correlated, "odometry_noise": self.odometry_noise,
                "odometry_scale": self.odometry_scale}


def robot_observations(ds: mrclam.Dataset, tables, *, landmarks: bool = False,
                       range_model: RangeModel | None = None) -> list[Observation]:
    """Every robot-to-robot measurement (robot-to-landmark with ``landmarks``) as an
    Observation (noise from the tables; range corrected by ``range_model`` when given),
    time-sorted (stable by observer). ``tables``: one (range, bearing) pair for every
    observer, or a dict observer -> pair (``characterise_noise_per_observer``)."""
    out = []
    targets = set(ds.landmarks) if landmarks else set(ds.robots)
    for rid in ds.robots:
        rt, bt = tables[rid] if isinstance(tables, dict) else tables
        m = ds.measurements[rid]
        rng, brg = m.range_m, m.bearing_rad
        if range_model is not None:
            rng = range_model.correct(rid, m.range_m, m.bearing_rad,
                                      robot_target=np.isin(m.target, ds.robots))
            brg = range_model.correct_bearing(rid, m.bearing_rad)
        for t_us, tgt, r, b in zip(m.t_us.tolist(), m.target.tolist(), rng.tolist(),
                                   brg.tolist(), strict=True):
            if tgt in targets and tgt != rid and r >= 0.0:
                out.append(Observation(rid, tgt, int(t_us), r, b, float(rt.sigma_at(r)) ** 2,
                                       float(bt.sigma_at(r)) ** 2))
    out.sort(key=lambda o: o.t_capture_us)
    return out


def _stats(err: np.ndarray, coverage: float) -> dict:
    err = np.asarray(err, dtype=float)
    if err.size == 0:
        return {"count": 0, "median_m": None, "p95_m": None, "max_m": None,
                "coverage": round(coverage, 4)}
    return {"count": int(err.size), "median_m": round(float(np.median(err)), 4),
            "p95_m": round(float(np.percentile(err, 95)), 4),
            "max_m": round(float(err.max()), 4), "coverage": round(coverage, 4)}


def _grid(ds: mrclam.Dataset, rid: int, hz: float) -> tuple[np.ndarray, np.ndarray]:
    gt = ds.groundtruth[rid]
    step = int(round(1e6 / hz))
    t = np.arange(gt.t_us[0], gt.t_us[-1] + 1, step, dtype=np.int64)
    _, _, inside = gt.at(t)
    return t[inside], t


def individual(ds, obs: list[Observation]):
    """Eq. 3-7 per measurement. Returns (errors (N,), ranges (N,), times, target ids, xy)."""
    errs, rngs, times, tgts, xys = [], [], [], [], []
    for o in obs:
        oxy, ophi, ok_o = ds.groundtruth[o.observer_id].at([o.t_capture_us])
        txy, _, ok_t = ds.groundtruth[o.target_id].at([o.t_capture_us])
        if not (ok_o[0] and ok_t[0]):
            continue
        xy, _ = polar_to_position(o.range_m, o.bearing_rad, var_range_m2=o.var_range_m2,
                                  var_bearing_rad2=o.var_bearing_rad2,
                                  observer=ObserverPose(oxy[0], ophi[0]))
        errs.append(float(np.hypot(*(xy - txy[0]))))
        rngs.append(o.range_m)
        times.append(o.t_capture_us)
        tgts.append(o.target_id)
        xys.append(xy)
    return (np.array(errs), np.array(rngs), np.array(times, dtype=np.int64), np.array(tgts),
            np.array(xys).reshape(-1, 2))


def collaborative(ds, obs: list[Observation], window_s: float):
    """Eq. 8-9 over clusters: per target, consecutive measurements within ``window_s`` of the
    cluster's first one, kept when >= 2 different observers contribute."""
    errs, rngs, times, tgts = [], [], [], []
    win = int(window_s * 1e6)
    by_target: dict[int, list[Observation]] = {}
    for o in obs:
        by_target.setdefault(o.target_id, []).append(o)
    for tid, lst in by_target.items():
        i = 0
        while i < len(lst):
            j = i
            while j + 1 < len(lst) and lst[j + 1].t_capture_us - lst[i].t_capture_us <= win:
                j += 1
            cluster = lst[i:j + 1]
            i = j + 1
            if len({o.observer_id for o in cluster}) < 2:
                continue
            means, covs, ok = [], [], True
            for o in cluster:
                oxy, ophi, ins = ds.groundtruth[o.observer_id].at([o.t_capture_us])
                ok &= bool(ins[0])
                xy, cov = polar_to_position(o.range_m, o.bearing_rad, var_range_m2=o.var_range_m2,
                                            var_bearing_rad2=o.var_bearing_rad2,
                                            observer=ObserverPose(oxy[0], ophi[0]))
                means.append(xy)
                covs.append(cov)
            t_mean = int(np.mean([o.t_capture_us for o in cluster]))
            txy, _, ins = ds.groundtruth[tid].at([t_mean])
            if not (ok and ins[0]):
                continue
            mean, _ = information_fusion(np.array(means), np.array(covs))
            errs.append(float(np.hypot(*(mean - txy[0]))))
            rngs.append(float(np.mean([o.range_m for o in cluster])))
            times.append(t_mean)
            tgts.append(tid)
    return np.array(errs), np.array(rngs), np.array(times, dtype=np.int64), np.array(tgts)


def _point_coverage(ds, times, tgts, *, robots, hz, window_s, from_us: int = 0) -> float:
    """Share of grid times (of the given robots, from ``from_us`` on) within window_s of a
    scored estimate."""
    total = hit = 0
    for rid in robots:
        grid, _ = _grid(ds, rid, hz)
        grid = grid[grid >= from_us]
        total += len(grid)
        t = np.sort(times[tgts == rid])
        if t.size == 0:
            continue
        idx = np.clip(np.searchsorted(t, grid), 1, max(len(t) - 1, 1))
        near = np.minimum(np.abs(grid - t[idx - 1]), np.abs(grid - t[np.minimum(idx, len(t) - 1)]))
        hit += int(np.sum(near <= window_s * 1e6))
    return hit / total if total else 0.0


def _gt_pose(ds, rid: int, t_us: int) -> PoseEstimate | None:
    """A robot's true pose as a known (anchor) pose, or None where there is no truth."""
    xy, phi, inside = ds.groundtruth[rid].at([t_us])
    if not inside[0]:
        return None
    return PoseEstimate(rid, int(t_us), Pose2(float(xy[0, 0]), float(xy[0, 1]), float(phi[0])),
                        np.eye(3) * VICON_VAR)


def run_engine(ds, obs: list[Observation], *, anchors: set[int], estimated: list[int],
               o: EvalOptions, landmark_obs: list[Observation] = (),
               config: dict | None = None, grids: dict | None = None):
    """Replay observations (and odometry) through one FusionEngine in time order; query every
    estimated robot on its grid (``o.hz``; ``o.motion``: the engine's motion model).
    Anchor poses come from truth at each observation's time.
    ``landmark_obs`` (robot -> fixed landmark) are fused with the landmarks as static anchors.
    ``config``: further FusionEngine options (e.g. the characterised error correlation).
    ``grids``: {rid: increasing query times (M,)} instead of each robot's ``hz`` grid.

    Returns {rid: (grid_t (M,), est_xy (M, 2), est_phi (M,), valid (M,) bool, est_cov_xy
    (M, 2, 2))} and counters."""
    static = {}
    if landmark_obs:
        for lid, (x, y) in ds.landmarks.items():
            static[lid] = PoseEstimate(lid, 0, Pose2(x, y, 0.0), np.diag([VICON_VAR, VICON_VAR,
                                                                          0.0]))
    eng = FusionEngine(tuple(ds.robots) + tuple(static), static, motion=o.motion, **(config or {}))
    keep = [ob for ob in obs if ob.target_id in estimated or ob.observer_id in estimated]
    keep += [ob for ob in landmark_obs if ob.observer_id in estimated]
    # events: (t_us, order, kind, payload); order puts inputs before queries at equal times
    events = [(ob.t_capture_us, 0, 0, ob) for ob in keep]
    if o.motion == "odometry":
        for rid in estimated:
            od = ds.odometry.get(rid)
            if od is None:
                continue
            events += [(t, 0, 1, (rid, v, w)) for t, v, w in
                       zip(od.t_us.tolist(), od.v_mps.tolist(), od.omega_radps.tolist(),
                           strict=True)]
    grids = dict(grids or {})
    for rid in estimated:
        if rid not in grids:
            grids[rid], _ = _grid(ds, rid, o.hz)
        events += [(t, 1, 2, (rid, i)) for i, t in enumerate(grids[rid].tolist())]
    events.sort(key=lambda e: (e[0], e[1], e[2]))
    out = {rid: (grids[rid], np.full((len(grids[rid]), 2), np.nan),
                 np.full(len(grids[rid]), np.nan), np.zeros(len(grids[rid]), bool),
                 np.full((len(grids[rid]), 2, 2), np.nan))
           for rid in estimated}
    for k, (t_us, _, kind, payload) in enumerate(events):
        if k % 4096 == 0:
            progress.update(k, len(events))  # a bar only under the colloc CLI on a TTY
        if kind == 0:
            for uid in (payload.observer_id, payload.target_id):
                if uid in anchors:
                    gt = _gt_pose(ds, uid, t_us)
                    if gt is not None:  # no truth: the anchor's history goes stale
                        eng.set_anchor(gt)
            eng.add_observation(payload)
        elif kind == 1:
            eng.add_odometry(payload[0], t_us, payload[1], payload[2])
        else:
            rid, i = payload
            est = eng.estimate(rid, t_us)
            if est is not None and est.valid:
                out[rid][1][i] = (est.pose.x_m, est.pose.y_m)
                # heading scored only once observed (before that its variance says "unknown")
                out[rid][2][i] = est.pose.phi_rad if eng.heading_known(rid) else np.nan
                out[rid][3][i] = True
                out[rid][4][i] = np.asarray(est.cov)[:2, :2]
    return out, dict(eng.counters)


def reverse_dataset(ds: mrclam.Dataset) -> tuple[mrclam.Dataset, int]:
    """The recording played backwards, for the backward pass of ``smoothed``: t' = T - t with
    T the last stamp of any input. Poses keep their heading (the robot reverses along its
    path); a zero-order-hold odometry sample (v, w) held over [t_i, t_i+1) becomes (-v, -w)
    held from T - t_i+1 (the last sample, of unknown length, is dropped). Returns (ds', T)."""
    t_end = max([int(g.t_us[-1]) for g in ds.groundtruth.values()]
                + [int(m.t_us[-1]) for m in ds.measurements.values() if len(m.t_us)]
                + [int(o.t_us[-1]) for o in ds.odometry.values() if len(o.t_us)])
    gts = {r: mrclam.Trajectory(t_end - g.t_us[::-1], g.xy_m[::-1].copy(), g.phi_rad[::-1].copy())
           for r, g in ds.groundtruth.items()}
    meas = {r: mrclam.Measurements(t_end - m.t_us[::-1], m.target[::-1].copy(),
                                   m.range_m[::-1].copy(), m.bearing_rad[::-1].copy())
            for r, m in ds.measurements.items()}
    odo = {r: mrclam.Odometry(t_end - o.t_us[1:][::-1], -o.v_mps[:-1][::-1],
                              -o.omega_radps[:-1][::-1])
           for r, o in ds.odometry.items()}
    return dataclasses.replace(ds, groundtruth=gts, measurements=meas, odometry=odo), t_end


def two_filter_smooth(fwd: dict, bwd: dict, t_end: int) -> dict:
    """Combine a forward pass with a backward pass (``reverse_dataset``; its grid times are
    t_end - t) by information fusion of the positions: at grid time t the forward estimate
    holds the measurements up to t, the backward one those after t, so none counts twice.
    Valid where either pass is; where only one is, that one; where the two disagree beyond
    their covariances (a pass restarted on a mis-read), the forward one. Heading: forward's."""
    out = {}
    for rid, (grid, xy, phi, valid, cov) in fwd.items():
        bg, bxy, _, bvalid, bcov = bwd[rid]
        if not np.array_equal(t_end - bg[::-1], grid):
            raise ValueError("two_filter_smooth: the backward pass must query the forward grid")
        j = np.arange(len(grid))[::-1]  # forward index i <-> backward index len - 1 - i
        xy2, cov2, valid2 = xy.copy(), cov.copy(), valid.copy()
        for i in np.flatnonzero(bvalid[j]):
            k = j[i]
            if valid[i]:
                d = xy[i] - bxy[k]
                if d @ np.linalg.solve(cov[i] + bcov[k], d) > 13.82:
                    continue  # the passes disagree (chi2 2 dof, 99.9 %): one is wrong, keep
                    # the causal one
                pf, pb = np.linalg.inv(cov[i]), np.linalg.inv(bcov[k])
                c = np.linalg.inv(pf + pb)
                xy2[i], cov2[i] = c @ (pf @ xy[i] + pb @ bxy[k]), c
            else:
                xy2[i], cov2[i], valid2[i] = bxy[k], bcov[k], True
        out[rid] = (grid, xy2, phi, valid2, cov2)
    return out


def _from(tracks: dict, t_from: int) -> dict:
    """The tracks' grid entries at or after ``t_from`` (all when 0)."""
    if t_from <= 0:
        return tracks
    return {rid: tuple(a[track[0] >= t_from] for a in track) for rid, track in tracks.items()}


def _score_tracks(ds, tracks: dict, with_heading: bool):
    errs, herrs, valid_n, total_n = [], [], 0, 0
    for rid, (grid, xy, phi, valid, _) in tracks.items():
        total_n += len(grid)
        valid_n += int(valid.sum())
        if not valid.any():
            continue
        gxy, gphi, _ = ds.groundtruth[rid].at(grid[valid])
        errs.append(np.hypot(*(xy[valid] - gxy).T))
        known = np.isfinite(phi[valid])
        herrs.append(np.abs(wrap_angle(phi[valid][known] - gphi[known])))
    err = np.concatenate(errs) if errs else np.zeros(0)
    s = _stats(err, valid_n / total_n if total_n else 0.0)
    if with_heading:
        h = np.concatenate(herrs) if herrs else np.zeros(0)
        s["heading_median_rad"] = round(float(np.median(h)), 4) if h.size else None
    return s


def consistency(ds, tracks: dict) -> dict:
    """How honest the valid estimates' position covariances are against Vicon: NEES = e^T
    (P + Vicon) e per estimate (2 dof: mean 2, 95 % of them below 5.99 when honest).
    Returns {"nees_mean", "within_95"}."""
    nees = []
    for rid, (grid, xy, _, valid, cov) in tracks.items():
        if not valid.any():
            continue
        gxy, _, _ = ds.groundtruth[rid].at(grid[valid])
        e = xy[valid] - gxy
        p = cov[valid] + np.eye(2) * VICON_VAR
        nees.append(np.einsum("ni,ni->n", e, np.linalg.solve(p, e[:, :, None])[:, :, 0]))
    n = np.concatenate(nees) if nees else np.zeros(0)
    if n.size == 0:
        return {"nees_mean": None, "within_95": None}
    return {"nees_mean": round(float(n.mean()), 3),
            "within_95": round(float(np.mean(n <= 5.991)), 4)}

def characterise(ds: mrclam.Dataset, until_us: int | None, *, motion: str = "odometry",
                 reference: tuple[int, ...] | None = None, range_calibration: bool = True,
                 correlated: bool = True, odometry_noise: bool = True,
                 odometry_scale: bool = False):
    """The sensors' characterisation from the landmark sightings (and odometry) before
    ``until_us``, using the ground truth of the ``reference`` robots only (default: all).
    A robot outside ``reference`` gets the fleet's camera model (``characterise_range``) and,
    as its noise, the fleet model's residual spread on the reference robots' sightings; the
    error correlation and the odometry rates come from the reference robots alone; its
    odometry scale factors are the reference robots' median.

    Returns (the dataset with the odometry scale-corrected, range model or None, pooled
    (range, bearing) tables, per-observer tables, FusionEngine options, odometry scales)."""
    def ref_of(d):
        return d if reference is None else dataclasses.replace(
            d, robots=tuple(r for r in d.robots if r in reference))

    scales = {}
    if odometry_scale and motion == "odometry":
        scales = characterise_odometry_scale(ds, until_us, reference=reference)
        # each factor is kept only where it lowers the reference robots' error rate on the
        # characterisation span (as the depth-vs-range choice): on Dataset 6's first half the
        # yaw-rate factor does (0.21 -> 0.18 of the angle turned), the speed factor does not
        raw = characterise_odometry_noise(ref_of(ds), until_us=until_us)
        fit = characterise_odometry_noise(ref_of(scale_odometry(ds, scales)), until_us=until_us)
        keep = [fit.get(k, math.inf) < raw.get(k, math.inf) for k in ("odo_k_v", "odo_k_w")]
        scales = {r: (kv if keep[0] else 1.0, kw if keep[1] else 1.0)
                  for r, (kv, kw) in scales.items()}
        ds = scale_odometry(ds, scales)
    ref_ds = ref_of(ds)
    rmodel = characterise_range(ds, until_us, reference) if range_calibration else None
    tables = characterise_noise(ref_ds, until_us=until_us, range_model=rmodel)
    per_observer = tables
    if range_calibration:
        per_observer = characterise_noise_per_observer(ref_ds, until_us, rmodel)
        others = [r for r in ds.robots if r not in ref_ds.robots]
        if others:
            fleet = characterise_noise(ref_ds, until_us=until_us,
                                       range_model=fleet_model(rmodel, others[0]))
            per_observer.update(dict.fromkeys(others, fleet))
    config = characterise_correlation(ref_ds, until_us=until_us, range_model=rmodel) \
        if correlated else {}
    if odometry_noise and motion == "odometry":
        # the rates left once the scales are corrected
        config.update(characterise_odometry_noise(ref_ds, until_us=until_us))
    return ds, rmodel, tables, per_observer, config, scales


@dataclasses.dataclass
class _Characterised:
    """A dataset as characterised for one set of robots: the (corrected) data, its sensor
    models and the observations built with them."""

    ds: mrclam.Dataset
    range_model: RangeModel | None
    tables: tuple
    per_observer: dict
    config: dict
    scales: dict
    obs: list[Observation]
    landmark_obs: list[Observation]


def _characterised(ds_in, until, o: EvalOptions, *, reference=None) -> _Characterised:
    ds, rmodel, tables, per_observer, config, scales = characterise(
        ds_in, until, reference=reference, **o.characterisation())
    obs = robot_observations(ds, per_observer, range_model=rmodel)
    lm_obs = robot_observations(ds, per_observer, landmarks=True, range_model=rmodel) \
        if o.landmarks else []
    return _Characterised(ds, rmodel, tables, per_observer, config, scales, obs, lm_obs)


def _load_aligned(path, o: EvalOptions):
    """The recording with its stamps aligned (``calibrate_time``, ``odometry_lag``) and the
    hold-out split. Returns (ds, until_us or None, anchors present, latency_us, lag_us)."""
    ds = mrclam.load(path, o.robots)
    t_end = max(int(g.t_us[-1]) for g in ds.groundtruth.values())
    until = t_end // 2 if o.holdout else None
    anchor_set = {a for a in o.anchors if a in ds.robots}
    if not anchor_set:
        raise ConfigError(f"{path}: none of the anchors {tuple(o.anchors)} is in the dataset")
    # the stamp latency compares with ground truth: from the anchors' alone when the anchored
    # robots may not see theirs
    lat_ref = ds if o.anchored_calibration == "first-half" else dataclasses.replace(
        ds, robots=tuple(sorted(anchor_set)))
    latency_us = characterise_latency(lat_ref, until_us=until) if o.calibrate_time else 0
    ds = shift_measurements(ds, latency_us)
    odo_lag_us = characterise_odometry_lag(ds, until_us=until) \
        if o.odometry_lag and o.motion == "odometry" else 0
    return shift_odometry(ds, odo_lag_us), until, anchor_set, latency_us, odo_lag_us


def _point_modes(ds, obs, o: EvalOptions, *, t_from: int):
    """The individual and collaborative modes: (their details, their scored summary rows)."""
    ind = individual(ds, obs)
    col = collaborative(ds, obs, o.window_s)
    observed = sorted({ob.target_id for ob in obs})
    ind_s, col_s = (tuple(a[r[2] >= t_from] for a in r) for r in (ind, col))
    rows = {
        "individual": _stats(ind_s[0], _point_coverage(
            ds, ind_s[2], ind_s[3], robots=observed, hz=o.hz, window_s=o.window_s,
            from_us=t_from)),
        "collaborative": _stats(col_s[0], _point_coverage(
            ds, col_s[2], col_s[3], robots=observed, hz=o.hz, window_s=o.window_s,
            from_us=t_from)),
    }
    return ind, col, rows


def _add_counters(total: dict, counters: dict) -> None:
    for k, v in counters.items():
        total[k] = total.get(k, 0) + v


def _filter_each(c: _Characterised, observed, o: EvalOptions, *, landmark_obs=()):
    """The filtered mode: one engine per observed robot, every other robot an anchor."""
    tracks, counters = {}, {}
    for rid in observed:
        others = set(c.ds.robots) - {rid}
        tr, cnt = run_engine(c.ds, c.obs, anchors=others, estimated=[rid], o=o,
                             landmark_obs=landmark_obs, config=c.config)
        tracks.update(tr)
        _add_counters(counters, cnt)
    return tracks, counters


def _smooth(c: _Characterised, filtered: dict, observed, *, o: EvalOptions):
    """The filtered mode's backward pass on the reversed recording, fused with the forward."""
    ds_r, t_rev = reverse_dataset(c.ds)
    obs_r = robot_observations(ds_r, c.per_observer, range_model=c.range_model)
    bwd, counters = {}, {}
    for rid in observed:
        tr, cnt = run_engine(ds_r, obs_r, anchors=set(c.ds.robots) - {rid}, estimated=[rid],
                             o=o, config=c.config, grids={rid: t_rev - filtered[rid][0][::-1]})
        bwd.update(tr)
        _add_counters(counters, cnt)
    return two_filter_smooth(filtered, bwd, t_rev), counters


def _add_consistency(summary: dict, ds, scored: dict) -> dict:
    """NEES per mode into ``summary`` (and per robot); returns {mode: consistency}."""
    cons = {mode: consistency(ds, tracks) for mode, tracks in scored.items()}
    for mode, tracks in scored.items():
        summary[mode]["nees_mean"] = cons[mode]["nees_mean"]
        summary[mode]["per_robot"] = {
            str(rid): {**_score_tracks(ds, {rid: tr}, False), **consistency(ds, {rid: tr})}
            for rid, tr in sorted(tracks.items())}
    return cons


def evaluate(path, options: EvalOptions = EvalOptions(), **overrides):
    """All modes on one MRCLAM folder, as ``options`` say (``overrides``: some of its fields,
    e.g. ``evaluate(path, hz=2.0, holdout=False)``). Returns (summary dict, details for the
    report and plots)."""
    o = dataclasses.replace(options, **overrides) if overrides else options
    ds_in, until, anchor_set, latency_us, odo_lag_us = _load_aligned(path, o)
    main_c = _characterised(ds_in, until, o)
    ds, obs = main_c.ds, main_c.obs
    if not obs:
        raise ConfigError(f"{path}: no robot-to-robot measurements")
    t_from = 0 if until is None else until
    ind, col, summary = _point_modes(ds, obs, o, t_from=t_from)
    observed = sorted({ob.target_id for ob in obs})

    filtered, counters_f = _filter_each(main_c, observed, o)
    estimated = [r for r in ds.robots if r not in anchor_set]
    anch_c = main_c if o.anchored_calibration == "first-half" else _characterised(
        ds_in, until, o, reference=tuple(sorted(anchor_set)))
    anchored, counters_a = run_engine(anch_c.ds, anch_c.obs, anchors=anchor_set,
                                      estimated=estimated, o=o, config=anch_c.config)
    scored = {"filtered": _from(filtered, t_from), "anchored": _from(anchored, t_from)}
    counters = {"filtered": counters_f, "anchored": counters_a}
    if o.smoothed:
        smoothed, counters["filtered_backward"] = _smooth(main_c, filtered, observed, o=o)
        scored["filtered_smoothed"] = _from(smoothed, t_from)
    if o.landmarks:
        tr_fl, counters["filtered_landmarks"] = _filter_each(main_c, observed, o,
                                                             landmark_obs=main_c.landmark_obs)
        tr_al, counters["anchored_landmarks"] = run_engine(
            anch_c.ds, anch_c.obs, anchors=anchor_set, estimated=estimated, o=o,
            landmark_obs=anch_c.landmark_obs, config=anch_c.config)
        scored["filtered_landmarks"] = _from(tr_fl, t_from)
        scored["anchored_landmarks"] = _from(tr_al, t_from)
    for mode, tracks in scored.items():
        summary[mode] = _score_tracks(ds, tracks, mode.startswith("anchored"))
    cons = _add_consistency(summary, ds, scored)
    summary["setup"] = {"holdout": bool(o.holdout), "scored_from_s": round(t_from / 1e6, 1),
                        "anchors": sorted(anchor_set),
                        "anchored_calibration": o.anchored_calibration,
                        "robot_target_offset_m": {
                            mode: getattr(c.range_model, "robot_target_offset_m", None)
                            for mode, c in (("filtered", main_c), ("anchored", anch_c))}}
    details = {"ds": ds, "tables": main_c.tables, "consistency": cons,
               "config": main_c.config, "latency_us": latency_us,
               "range_model": main_c.range_model, "scored_from_us": t_from,
               "odometry_lag_us": odo_lag_us, "individual": ind, "collaborative": col,
               "filtered": filtered, "anchored": anchored,
               "anchored_calibration": o.anchored_calibration,
               "anchored_range_model": anch_c.range_model, "anchored_config": anch_c.config,
               "odometry_scales": main_c.scales, "anchored_odometry_scales": anch_c.scales,
               "counters": counters}
    return summary, details


def _plots(details, outdir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outdir.mkdir(parents=True, exist_ok=True)
    ds = details["ds"]
    written = []
    ind_e, ind_r = details["individual"][0], details["individual"][1]
    col_e, col_r = details["collaborative"][0], details["collaborative"][1]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.scatter(ind_r, ind_e, s=4, alpha=0.4, label="individual (eq. 3-7)")
    ax.scatter(col_r, col_e, s=6, alpha=0.6, color="tab:red", label="collaborative (eq. 8-9)")
    ax.set_yscale("log")
    ax.set_xlabel("range [m]")
    ax.set_ylabel("position error [m]")
    ax.set_title(f"{ds.path.name}: error vs range (cf. paper Figs. 8-9)")
    ax.legend()
    p = outdir / "error_vs_range.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    written.append(p)
    for mode in ("filtered", "anchored"):
        tracks = sorted(details[mode].items())
        # one panel per robot (all five in one axes are a tangle), a robot's colour fixed by
        # its id so it is the same in every figure
        fig, axes = plt.subplots(1, len(tracks), figsize=(3.2 * len(tracks), 3.6),
                                 sharex=True, sharey=True, squeeze=False)
        for ax, (rid, (grid, xy, _, valid, _)) in zip(axes[0], tracks, strict=True):
            gxy, _, _ = ds.groundtruth[rid].at(grid)
            colour = f"C{(rid - 1) % 10}"
            ax.plot(gxy[:, 0], gxy[:, 1], color="0.55", lw=0.5)
            ax.scatter(xy[valid, 0], xy[valid, 1], s=1.0, color=colour)
            ax.set_aspect("equal")
            ax.set_title(f"robot {rid}", color=colour)
            ax.set_xlabel("x [m]")
        axes[0][0].set_ylabel("y [m]")
        fig.suptitle(f"{ds.path.name}: {mode} estimates (dots) vs truth (grey), cf. Fig. 10")
        p = outdir / f"trajectories_{mode}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(p)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="colloc eval", description=__doc__.split("\n")[0])
    parser.add_argument("dataset", choices=["mrclam"])
    parser.add_argument("dir", type=Path)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plots", type=Path, metavar="OUTDIR", help="write PNG figures here")
    parser.add_argument("--motion", choices=["odometry", "cv"], default="odometry",
                        help="tracking motion model: the robot's wheel odometry or const. velocity")
    parser.add_argument("--grid-hz", type=float, default=10.0)
    parser.add_argument("--window", type=float, default=0.25, help="collaborative window, s")
    parser.add_argument("--anchors", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--calibrate-time", action="store_true",
                        help="shift the measurement stamps by the camera latency estimated from "
                             "the landmark measurements (Dataset 6: -40 ms)")
    parser.add_argument("--white", action="store_true",
                        help="treat successive measurements' errors as independent (do not use "
                             "the correlation characterised from the landmarks)")
    parser.add_argument("--raw-range", action="store_true",
                        help="use the ranges as reported (no per-observer range calibration "
                             "from the landmark sightings)")
    parser.add_argument("--raw-odometry-time", action="store_true",
                        help="use the odometry stamps as logged (no lag estimated from the "
                             "landmark bearings)")
    parser.add_argument("--odometry-scale", action="store_true",
                        help="correct the odometry speeds and yaw rates by scale factors "
                             "characterised against Vicon (kept where they lower the error rate)")
    parser.add_argument("--default-odometry-noise", action="store_true",
                        help="use the engine's default odometry error rates (not those "
                             "characterised against the robots' Vicon tracks)")
    parser.add_argument("--holdout", action="store_true",
                        help="(the default) characterise from the first half of the recording "
                             "only; score the second half only")
    parser.add_argument("--in-sample", action="store_true",
                        help="characterise and score on the whole recording (optimistic: the "
                             "sensors are characterised on the scored span)")
    parser.add_argument("--anchored-calibration", choices=["first-half", "anchors"],
                        help="anchored mode: characterise the estimated robots from the "
                             "anchors' sensors alone (fleet camera model; the default, and the "
                             "only choice in sample) or on their own first half (held out only)")
    parser.add_argument("--landmarks", action="store_true",
                        help="also report filtered_landmarks and anchored_landmarks: the "
                             "filters also fusing the robots' sightings of the fixed landmarks "
                             "(static anchors), beside the robot-to-robot rows")
    parser.add_argument("--smoothed", action="store_true",
                        help="also report filtered_smoothed: the filtered mode as an offline "
                             "two-filter smoother (not causal; beside the filtered row)")
    args = parser.parse_args(argv)
    if not (args.grid_hz > 0 and math.isfinite(args.grid_hz) and args.window > 0):
        raise ConfigError("--grid-hz and --window must be > 0")
    if args.holdout and args.in_sample:
        raise ConfigError("--holdout and --in-sample exclude each other")
    if args.plots is not None and args.plots.exists() and not args.plots.is_dir():
        raise ConfigError(f"--plots {args.plots}: exists and is not a folder")
    options = EvalOptions(
        motion=args.motion, hz=args.grid_hz, window_s=args.window, anchors=tuple(args.anchors),
        landmarks=args.landmarks, correlated=not args.white,
        calibrate_time=args.calibrate_time, range_calibration=not args.raw_range,
        holdout=not args.in_sample, anchored_calibration=args.anchored_calibration or "anchors",
        odometry_lag=not args.raw_odometry_time, odometry_noise=not args.default_odometry_noise,
        odometry_scale=args.odometry_scale, smoothed=args.smoothed)
    summary, details = evaluate(args.dir, options)
    if args.plots:
        for p in _plots(details, args.plots):
            print(f"wrote {p}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
        return 0
    print_report(summary, details, f"{args.dir} (motion={args.motion}, grid {args.grid_hz:g} Hz)")
    return 0


def print_report(summary: dict, details: dict, title: str) -> None:
    """The text report of ``evaluate``'s results (characterisation, table, NEES, counters)."""
    print(title)
    rt, bt = details["tables"]
    print("noise from landmarks: range sigma " + " ".join(
        f"{d:.1f}m:{s:.3f}" for d, s in zip(rt.distance_m, rt.sigma, strict=True))
        + f"; bearing sigma median {float(np.median(bt.sigma)):.4f} rad")
    rm = details["range_model"]
    if rm is not None:
        kind = "depth (range = reported / cos bearing)" if rm.depth else "range as reported"
        print(f"range model from landmarks: {kind}; per observer offset_m/scale/bearing_rad "
              + " ".join(f"{r}:{rm.offset_m[r]:+.3f}/{rm.scale[r]:.3f}/"
                         f"{rm.bearing_offset_rad[r]:+.4f}" for r in sorted(rm.offset_m)))
        rma = details["anchored_range_model"]
        print(f"robot targets range {rm.robot_target_offset_m * 100:+.1f} cm long (their barcode "
              "tubes against the landmarks', from sightings among the reference robots; "
              f"anchored, robots {summary['setup']['anchors']} only: "
              f"{rma.robot_target_offset_m * 100:+.1f} cm)")
    if details["scored_from_us"]:
        print(f"hold-out: characterised before t = {details['scored_from_us'] / 1e6:.0f} s, "
              "scored after")
    else:
        print("in-sample: characterised and scored on the whole recording (optimistic)")
    est = [r for r in details["ds"].robots if r not in summary["setup"]["anchors"]]
    if details["anchored_calibration"] == "anchors":
        rma = details["anchored_range_model"]
        fleet = "" if rma is None else (f" (fleet camera model {rma.offset_m[est[0]]:+.3f}/"
                                        f"{rma.scale[est[0]]:.3f}/"
                                        f"{rma.bearing_offset_rad[est[0]]:+.4f})")
        print(f"anchored: robots {est} characterised from the anchors' sensors alone{fleet}, "
              "never from their own ground truth")
    else:
        print(f"anchored: robots {est} characterised on the first half only (their Vicon there "
              "as a calibration session), never on the scored half")
    if details["odometry_lag_us"]:
        print(f"odometry stamps shifted by {details['odometry_lag_us'] / 1e3:+.0f} ms "
              "(its lag behind the camera, from landmark bearings and odometry alone)")
    if details["odometry_scales"]:
        print("odometry scale factors k_v/k_w (against Vicon): " + " ".join(
            f"{r}:{kv:.3f}/{kw:.3f}" for r, (kv, kw) in sorted(details["odometry_scales"].items()))
            + ("; anchored: " + " ".join(
                f"{r}:{kv:.3f}/{kw:.3f}" for r, (kv, kw) in
                sorted(details["anchored_odometry_scales"].items()))
               if details["anchored_odometry_scales"] is not details["odometry_scales"] else ""))
    if details["latency_us"]:
        print(f"measurement stamps shifted by {details['latency_us'] / 1e3:+.0f} ms "
              "(latency from the landmarks)")
    if details["config"]:
        print("engine options characterised (error correlation from landmarks, odometry "
              "error rates against Vicon): "
              + ", ".join(f"{k}={v}" for k, v in details["config"].items()))
    print(f"{'mode':<19}{'count':>7}{'median_m':>10}{'p95_m':>9}{'max_m':>9}{'coverage':>10}")
    for mode in ("individual", "collaborative", "filtered", "anchored", "filtered_smoothed",
                 "filtered_landmarks", "anchored_landmarks"):
        if mode not in summary:
            continue
        s = summary[mode]
        print(f"{mode:<19}{s['count']:>7}{_f(s['median_m']):>10}{_f(s['p95_m']):>9}"
              f"{_f(s['max_m']):>9}{_f(s['coverage']):>10}"
              + (f"   heading median {_f(s['heading_median_rad'])} rad"
                 if "heading_median_rad" in s else ""))
    for mode, c in details["consistency"].items():
        if c["nees_mean"] is not None:
            print(f"{mode} consistency vs Vicon: mean NEES {c['nees_mean']:.2f} (2 when honest), "
                  f"{100 * c['within_95']:.1f} % inside the 95 % bound")
    for mode in details["consistency"]:
        print(f"{mode} per robot: " + "; ".join(
            f"{rid}: median {_f(r['median_m'])} p95 {_f(r['p95_m'])} cov {_f(r['coverage'])} "
            f"NEES {_f(r['nees_mean'])}" for rid, r in summary[mode]["per_robot"].items()))
    for mode, cnt in details["counters"].items():
        print(f"{mode} counters: " + ", ".join(f"{k}={v}" for k, v in cnt.items() if v))


def _f(v) -> str:
    return "-" if v is None else f"{v:.3f}"


if __name__ == "__main__":
    sys.exit(main())
