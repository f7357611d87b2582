"""The MRCLAM robots' sensors, characterised the paper's way (IV.C: against known references)
for ``colloc eval mrclam``: each camera's range model and noise from its sightings of the fixed
landmarks (observer pose from Vicon), the error correlation in time, the camera's stamp latency,
the wheel odometry's lag (from landmark bearings and the odometry alone) and its error rates
(against the robot's own Vicon track). Nothing here sees a scored robot-to-robot measurement;
every function takes ``until_us`` so that a hold-out run characterises on the first part only.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from colloc.base.errors import ConfigError
from colloc.base.noise import NoiseTable
from colloc.base.types import wrap_angle
from colloc.experiments import mrclam


def _landmark_residual_frame(ds: mrclam.Dataset, rid: int, until_us: int | None = None, *,
                             range_model: RangeModel | None = None):
    """The robot's landmark measurements with the landmark's true position in the robot's
    frame (observer pose from truth): (range (N,), bearing (N,), local (N, 2)). Only sightings
    before ``until_us`` (all when None); ranges corrected by ``range_model`` when given."""
    m = ds.measurements[rid]
    sel = np.array([t in ds.landmarks for t in m.target.tolist()], dtype=bool)
    if until_us is not None:
        sel &= m.t_us < until_us
    oxy, ophi, inside = ds.groundtruth[rid].at(m.t_us[sel])
    lm = np.array([ds.landmarks[t] for t in m.target[sel].tolist()]).reshape(-1, 2)
    d = lm - oxy
    c, s = np.cos(ophi), np.sin(ophi)
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    r, b = m.range_m[sel][inside], m.bearing_rad[sel][inside]
    if range_model is not None:
        r = range_model.correct(rid, r, b)
        b = range_model.correct_bearing(rid, b)
    return r, b, local[inside]


@dataclasses.dataclass(frozen=True)
class RangeModel:
    """How each robot's camera range relates to the true centre-to-centre range, calibrated
    from its sightings of the fixed landmarks (known positions, observer pose from Vicon).

    A range read from the apparent size of a barcode in a pinhole image is the *depth* along
    the optical axis, ``z = rho cos(bearing)``, not the range ``rho``; ``depth`` says whether
    the landmark residuals are better explained that way (chosen, not assumed). On top, per
    observer, ``reported = offset + scale * rho`` (lens focal-length and barcode-size errors:
    a scale; the cylinder radius and detection: an offset), fitted robustly. ``correct``
    inverts it.

    A robot is a different target from a landmark: its barcode tube is not a landmark's tube
    and sits where it sits on the robot, not on the Vicon centre, so a landmark-calibrated range
    to a robot reads long by ``robot_target_offset_m`` (Dataset 6: +2.9 cm, the same for every
    target robot and flat in range). That one number is characterised from robot-to-robot
    sightings *among the reference robots* before the hold-out split (never a scored one)."""

    depth: bool
    offset_m: dict
    scale: dict
    bearing_offset_rad: dict = dataclasses.field(default_factory=dict)
    robot_target_offset_m: float = 0.0

    def correct(self, observer: int, range_m, bearing_rad, *, robot_target=False):
        """The centre-to-centre range; ``robot_target`` (bool, or one per range): the target
        is a robot, not a landmark."""
        r = np.asarray(range_m, dtype=float)
        if self.depth:
            r = r / np.maximum(np.cos(bearing_rad), 0.2)  # |bearing| < 1.37 rad always here
        r = (r - self.offset_m.get(observer, 0.0)) / self.scale.get(observer, 1.0)
        return r - np.where(robot_target, self.robot_target_offset_m, 0.0)

    def correct_bearing(self, observer: int, bearing_rad):
        """The bearing less the camera's mounting yaw offset (median landmark residual)."""
        return wrap_angle(np.asarray(bearing_rad, dtype=float)
                          - self.bearing_offset_rad.get(observer, 0.0))


def _robust_affine(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """y ~ a + b x by least squares with iterated 4-MAD outlier rejection (mis-read barcodes);
    returns (a, b, robust sigma of the residuals)."""
    keep = np.ones(len(x), dtype=bool)
    a, b = float(np.median(y - x)), 1.0
    for _ in range(5):
        res = y - (a + b * x)
        keep = np.abs(res - np.median(res[keep])) <= 4.0 * _mad(res[keep])
        if keep.sum() < 10:
            break
        b, a = np.polyfit(x[keep], y[keep], 1)
        a, b = float(a), float(b)
    return a, b, _mad((y - (a + b * x))[keep])


def characterise_range(ds: mrclam.Dataset, until_us: int | None = None,
                       reference: tuple[int, ...] | None = None) -> RangeModel:
    """Per-observer range calibration (``RangeModel``) from the landmark sightings before
    ``until_us``: the depth-vs-range choice by the smaller pooled robust spread of the affine
    fit residuals, then each observer's offset and scale under that choice.

    ``reference``: the only robots whose ground truth may be used (default: all). Every other
    robot of ``ds.robots`` gets the *fleet* model, one fit to the reference robots' sightings
    pooled: its own camera is never compared with its own Vicon track."""
    ref = tuple(ds.robots) if reference is None else tuple(r for r in reference
                                                            if r in ds.robots)
    rows, boff = {}, {}
    for rid in ref:
        r, b, local = _landmark_residual_frame(ds, rid, until_us)
        if len(r) >= 30:
            rows[rid] = (r, b, np.hypot(local[:, 0], local[:, 1]))
            boff[rid] = round(float(np.median(wrap_angle(b - np.arctan2(local[:, 1],
                                                                         local[:, 0])))), 5)
    if not rows:
        return RangeModel(False, {}, {})
    fits = {}
    for depth in (False, True):
        fit, spread = {}, []
        for rid, (r, b, true_r) in rows.items():
            y = r / np.cos(b) if depth else r
            a, k, sig = _robust_affine(true_r, y)
            fit[rid] = (a, k)
            spread.append(sig)
        fits[depth] = (float(np.median(spread)), fit)
    depth = fits[True][0] < fits[False][0]
    fit = fits[depth][1]
    others = [r for r in ds.robots if r not in ref]
    if others:
        r, b, true_r = (np.concatenate(c) for c in zip(*rows.values(), strict=True))
        a, k, _ = _robust_affine(true_r, r / np.cos(b) if depth else r)
        pooled_b = round(float(np.median([boff[rid] for rid in rows])), 5)
        for rid in others:
            fit[rid] = (a, k)
            boff[rid] = pooled_b
    model = RangeModel(bool(depth), {r: round(a, 4) for r, (a, _) in fit.items()},
                       {r: round(k, 4) for r, (_, k) in fit.items()}, boff)
    return dataclasses.replace(model, robot_target_offset_m=_robot_target_offset(
        ds, model, ref, until_us))


def _robot_target_offset(ds: mrclam.Dataset, model: RangeModel, ref: tuple[int, ...],
                         until_us: int | None, min_sightings: int = 30) -> float:
    """Median of (landmark-corrected range - Vicon centre-to-centre range) over the sightings
    of one reference robot by another before ``until_us``; 0 with fewer than
    ``min_sightings``."""
    res = []
    for rid in ref:
        m = ds.measurements[rid]
        sel = np.isin(m.target, [r for r in ref if r != rid])
        if until_us is not None:
            sel &= m.t_us < until_us
        t, tgt = m.t_us[sel], m.target[sel]
        oxy, _, inside = ds.groundtruth[rid].at(t)
        for target in np.unique(tgt).tolist():
            s = tgt == target
            txy, _, t_inside = ds.groundtruth[target].at(t[s])
            ok = inside[s] & t_inside
            r = model.correct(rid, m.range_m[sel][s], m.bearing_rad[sel][s])
            res.append((r - np.hypot(*(txy - oxy[s]).T))[ok])
    res = np.concatenate(res) if res else np.zeros(0)
    return round(float(np.median(res)), 4) if len(res) >= min_sightings else 0.0


def fleet_model(model: RangeModel, robot: int) -> RangeModel:
    """The model with every robot given ``robot``'s entry (the fleet fit, for a robot that
    has none of its own): its residual spread on the reference robots is the fleet's spread."""
    ids = set(model.offset_m) | set(model.scale) | set(model.bearing_offset_rad)
    return RangeModel(model.depth, dict.fromkeys(ids, model.offset_m.get(robot, 0.0)),
                      dict.fromkeys(ids, model.scale.get(robot, 1.0)),
                      dict.fromkeys(ids, model.bearing_offset_rad.get(robot, 0.0)),
                      model.robot_target_offset_m)


def characterise_latency(ds: mrclam.Dataset, *, span_s: float = 0.3, step_s: float = 0.01,
                         until_us: int | None = None) -> int:
    """The measurements' time-stamp offset (us), from the landmark measurements (before
    ``until_us``): the shift of their stamps that minimises the robust spread (MAD) of the
    bearing residuals, which a stamp error inflates whenever the observer turns. Add it to the
    measurement stamps."""
    rows = []
    for rid in ds.robots:
        m = ds.measurements[rid]
        sel = np.array([t in ds.landmarks for t in m.target.tolist()], dtype=bool)
        if until_us is not None:
            sel &= m.t_us < until_us
        if sel.any():
            lm = np.array([ds.landmarks[t] for t in m.target[sel].tolist()])
            rows.append((rid, m.t_us[sel], lm, m.bearing_rad[sel]))
    if not rows:
        return 0
    best = (math.inf, 0)
    for shift_us in np.round(np.arange(-span_s, span_s + 1e-9, step_s) * 1e6).astype(np.int64):
        res = []
        for rid, t, lm, b in rows:
            oxy, ophi, inside = ds.groundtruth[rid].at(t + shift_us)
            d = lm - oxy
            res.append(wrap_angle(b - (np.arctan2(d[:, 1], d[:, 0]) - ophi))[inside])
        spread = _mad(np.concatenate(res))
        if spread < best[0]:
            best = (spread, int(shift_us))
    return best[1]


def characterise_odometry_lag(ds: mrclam.Dataset, *, span_s: float = 0.5, step_s: float = 0.01,
                              until_us: int | None = None) -> int:
    """How late the wheel odometry acts against the camera's stamps (us), from the robots' own
    sensors alone: between two sightings of one fixed landmark less than 0.5 s apart, the
    bearing changes by -(yaw turned) + (distance driven) sin(bearing) / range, both integrated
    from the odometry. The shift of the odometry stamps that best predicts those bearing
    changes (smallest robust spread, MAD, of the misfit: mis-reads do not count) is the lag;
    add it to the odometry stamps. No ground truth is used: a deployed unit can do the same."""
    rows = []
    for rid in ds.robots:
        od = ds.odometry.get(rid)
        m = ds.measurements[rid]
        if od is None or len(od.t_us) < 2:
            continue
        dt = np.diff(od.t_us) * 1e-6
        c_yaw = np.concatenate([[0.0], np.cumsum(od.omega_radps[:-1] * dt)])
        c_path = np.concatenate([[0.0], np.cumsum(od.v_mps[:-1] * dt)])
        for lid in ds.landmarks:
            idx = np.flatnonzero(m.target == lid)
            if until_us is not None:
                idx = idx[m.t_us[idx] < until_us]
            if len(idx) < 2:
                continue
            t, b, r = m.t_us[idx], m.bearing_rad[idx], m.range_m[idx]
            ok = (np.diff(t) > 0) & (np.diff(t) <= 500_000)
            if ok.any():
                rows.append((od.t_us, c_yaw, c_path, t[:-1][ok], t[1:][ok],
                             wrap_angle(b[1:][ok] - b[:-1][ok]),
                             0.5 * (b[1:][ok] + b[:-1][ok]), 0.5 * (r[1:][ok] + r[:-1][ok])))
    if not rows:
        return 0

    def residuals(shift_us):
        out = []
        for ot, cy, cp, t1, t2, db, bm, rm in rows:
            yaw = np.interp(t2 - shift_us, ot, cy) - np.interp(t1 - shift_us, ot, cy)
            path = np.interp(t2 - shift_us, ot, cp) - np.interp(t1 - shift_us, ot, cp)
            out.append(db - (-yaw + path * np.sin(bm) / np.maximum(rm, 0.1)))
        return np.concatenate(out)

    best = (math.inf, 0)
    for shift_us in np.round(np.arange(-span_s, span_s + 1e-9, step_s) * 1e6).astype(np.int64):
        cost = _mad(residuals(int(shift_us)))
        if cost < best[0]:
            best = (cost, int(shift_us))
    return best[1]


def characterise_odometry_noise(ds: mrclam.Dataset, until_us: int | None = None, *,
                                window_s: float = 1.0, substeps: int = 40) -> dict[str, float]:
    """The wheel odometry's error rates, the paper's way (IV.C: the sensor against a known
    reference): over windows of ``window_s`` (the engine's odometry correlation time, so the
    engine's model says "std = k x the amount moved in the window"), the odometry integrated
    from the Vicon pose at the window's start is compared with the Vicon pose at its end.
    k_v = RMS-robust (median of squares / 0.455, the chi-square(1) median) of the along-track
    error per metre driven; k_w likewise of the heading error per radian turned. Windows that
    barely move (< 5 cm, < 0.1 rad) do not count; systematic (scale) errors are included.
    Only windows ending before ``until_us``. Returns FusionEngine options {odo_k_v, odo_k_w};
    the engine's defaults where too few windows qualify."""
    step_us = int(round(window_s * 1e6))
    along, turn_err = [], []
    for rid in ds.robots:
        od, gt = ds.odometry.get(rid), ds.groundtruth[rid]
        if od is None or len(od.t_us) < 2:
            continue
        end = od.t_us[-1] if until_us is None else min(int(od.t_us[-1]), until_us)
        t0 = np.arange(od.t_us[0], end - step_us, step_us, dtype=np.int64)
        if t0.size == 0:
            continue
        ts = t0[:, None] + np.round(np.linspace(0, step_us, substeps + 1)).astype(np.int64)
        xy, phi, inside = gt.at(ts.ravel())
        xy, phi = xy.reshape(*ts.shape, 2), phi.reshape(ts.shape)
        ok = inside.reshape(ts.shape).all(axis=1)
        i = np.clip(np.searchsorted(od.t_us, ts[:, :-1], "right") - 1, 0, None)
        v, w, dt = od.v_mps[i], od.omega_radps[i], np.diff(ts, axis=1) * 1e-6
        yaw = np.cumsum(w * dt, axis=1)
        mid = phi[:, :1] + yaw - 0.5 * w * dt
        odo_xy = np.stack([np.sum(v * dt * np.cos(mid), axis=1),
                           np.sum(v * dt * np.sin(mid), axis=1)], axis=1)
        heading0 = np.stack([np.cos(phi[:, 0]), np.sin(phi[:, 0])], axis=1)
        e_along = np.sum((xy[:, -1] - xy[:, 0] - odo_xy) * heading0, axis=1)
        e_yaw = wrap_angle(phi[:, -1] - phi[:, 0] - yaw[:, -1])
        path, turned = np.sum(np.abs(v) * dt, axis=1), np.sum(np.abs(w) * dt, axis=1)
        sel = ok & (path > 0.05)
        along.append(e_along[sel] / path[sel])
        sel = ok & (turned > 0.1)
        turn_err.append(e_yaw[sel] / turned[sel])
    out = {}
    for key, parts in (("odo_k_v", along), ("odo_k_w", turn_err)):
        r = np.concatenate(parts) if parts else np.zeros(0)
        if r.size >= 100:
            out[key] = round(float(np.sqrt(np.median(r * r) / 0.455)), 4)
    return out


def characterise_odometry_scale(ds: mrclam.Dataset, until_us: int | None = None, *,
                                window_s: float = 1.0,
                                reference: tuple[int, ...] | None = None) -> dict:
    """Each robot's wheel-odometry scale factors against its Vicon track, the way the camera
    gets an offset and scale (a known reference, before ``until_us``): over ``window_s``
    windows, true distance = k_v x odometry distance and true turn = k_w x odometry turn, by
    least squares through the origin with iterated 4-MAD rejection (a wheel slipping or the
    robot pushed is no scale error; windows moving < 5 cm or turning < 0.1 rad do not count;
    wheel radius and track width errors are such scales). Robots outside ``reference`` (default
    all) get the median of the reference robots' factors: their own truth is never used.
    Returns {robot: (k_v, k_w)}; (1, 1) where too few windows qualify."""
    ref = tuple(ds.robots) if reference is None else tuple(reference)
    step_us = int(round(window_s * 1e6))
    out = {}
    for rid in ds.robots:
        od, gt = ds.odometry.get(rid), ds.groundtruth[rid]
        if rid not in ref or od is None or len(od.t_us) < 2:
            continue
        end = od.t_us[-1] if until_us is None else min(int(od.t_us[-1]), until_us)
        t0 = np.arange(od.t_us[0], end - step_us, step_us, dtype=np.int64)
        if t0.size < 100:
            continue
        t1 = t0 + step_us
        xy0, p0, in0 = gt.at(t0)
        xy1, p1, in1 = gt.at(t1)
        dt = np.diff(od.t_us) * 1e-6
        c_yaw = np.concatenate([[0.0], np.cumsum(od.omega_radps[:-1] * dt)])
        c_path = np.concatenate([[0.0], np.cumsum(od.v_mps[:-1] * dt)])
        yaw = np.interp(t1, od.t_us, c_yaw) - np.interp(t0, od.t_us, c_yaw)
        path = np.interp(t1, od.t_us, c_path) - np.interp(t0, od.t_us, c_path)
        # a 1 s chord is the arc to < 0.4 % at the turn rates kept for the speed fit
        true_path = np.hypot(*(xy1 - xy0).T) * np.sign(path)
        true_yaw = wrap_angle(p1 - p0)
        ok_v = in0 & in1 & (np.abs(path) > 0.05) & (np.abs(yaw) < 0.3)
        ok_w = in0 & in1 & (np.abs(yaw) > 0.1)
        if ok_v.sum() < 50 or ok_w.sum() < 50:
            continue
        out[rid] = (round(_robust_ratio(path[ok_v], true_path[ok_v]), 4),
                    round(_robust_ratio(yaw[ok_w], true_yaw[ok_w]), 4))
    fleet = (tuple(round(float(np.median([v[i] for v in out.values()])), 4) for i in (0, 1))
             if out else (1.0, 1.0))
    fleet = tuple(fleet)
    return {rid: out.get(rid, fleet if rid not in ref else (1.0, 1.0)) for rid in ds.robots}


def _robust_ratio(x: np.ndarray, y: np.ndarray) -> float:
    """k in y ~ k x by least squares through the origin, outliers (> 4 MAD) rejected."""
    k = float(np.median(y / x))
    for _ in range(5):
        res = y - k * x
        keep = np.abs(res - np.median(res)) <= 4.0 * _mad(res)
        if keep.sum() < 10:
            break
        k = float(np.sum(x[keep] * y[keep]) / np.sum(x[keep] ** 2))
    return k


def scale_odometry(ds: mrclam.Dataset, scales: dict) -> mrclam.Dataset:
    """A copy of the dataset with each robot's odometry speed and yaw rate multiplied by its
    (k_v, k_w) of ``characterise_odometry_scale``."""
    odo = {r: dataclasses.replace(o, v_mps=o.v_mps * scales.get(r, (1.0, 1.0))[0],
                                  omega_radps=o.omega_radps * scales.get(r, (1.0, 1.0))[1])
           for r, o in ds.odometry.items()}
    return dataclasses.replace(ds, odometry=odo)


def shift_odometry(ds: mrclam.Dataset, shift_us: int) -> mrclam.Dataset:
    """A copy of the dataset with every odometry stamp moved by ``shift_us``."""
    odo = {r: dataclasses.replace(o, t_us=o.t_us + shift_us) for r, o in ds.odometry.items()}
    return dataclasses.replace(ds, odometry=odo)


def shift_measurements(ds: mrclam.Dataset, shift_us: int) -> mrclam.Dataset:
    """A copy of the dataset with every measurement stamp moved by ``shift_us``."""
    meas = {r: dataclasses.replace(m, t_us=m.t_us + shift_us) for r, m in ds.measurements.items()}
    return dataclasses.replace(ds, measurements=meas)


def characterise_noise(ds: mrclam.Dataset, *, bins: int = 6, until_us: int | None = None,
                       range_model: RangeModel | None = None) -> tuple[NoiseTable, NoiseTable]:
    """Range and bearing noise tables from the measurements of the fixed landmarks (before
    ``until_us``; ranges corrected by ``range_model`` when given).

    Residual = measured - true (observer pose from
    truth), binned by true range at equal-count quantiles; sigma = 1.4826 MAD (robust to
    mis-read barcodes), bias = median."""
    rng_true, res_r, res_b = [], [], []
    for rid in ds.robots:
        r, b, local = _landmark_residual_frame(ds, rid, until_us, range_model=range_model)
        true_r = np.hypot(local[:, 0], local[:, 1])
        rng_true.append(true_r)
        res_r.append(r - true_r)
        res_b.append(wrap_angle(b - np.arctan2(local[:, 1], local[:, 0])))
    if sum(len(a) for a in rng_true) < 10 * bins:
        raise ConfigError(f"{ds.path}: too few landmark measurements to characterise the noise")
    r, er, eb = (np.concatenate(a) for a in (rng_true, res_r, res_b))
    edges = np.quantile(r, np.linspace(0.0, 1.0, bins + 1))
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        s = (r >= lo) & (r <= hi)
        rows.append((float(np.median(r[s])), _mad(er[s]), float(np.median(er[s])),
                     _mad(eb[s]), float(np.median(eb[s])), int(s.sum())))
    d, sr, br, sb, bb, n = (np.array(c) for c in zip(*rows, strict=True))
    keep = np.concatenate([[True], np.diff(d) > 0])
    return (NoiseTable("range", d[keep], sr[keep], br[keep], n[keep], "mrclam-landmarks"),
            NoiseTable("bearing", d[keep], sb[keep], bb[keep], n[keep], "mrclam-landmarks"))


def characterise_noise_per_observer(ds: mrclam.Dataset, until_us: int | None = None,
                                    range_model: RangeModel | None = None) -> dict:
    """``characterise_noise`` for each observer on its own (cameras differ: after the range
    model one robot's residual spread is twice another's); an observer with too few landmark
    sightings gets the pooled tables. Returns {robot: (range table, bearing table)}."""
    pooled = characterise_noise(ds, until_us=until_us, range_model=range_model)
    out = {}
    for rid in ds.robots:
        try:
            out[rid] = characterise_noise(dataclasses.replace(ds, robots=(rid,)),
                                          until_us=until_us, range_model=range_model)
        except ConfigError:
            out[rid] = pooled
    return out


def characterise_correlation(ds: mrclam.Dataset, *, max_lag: int = 8, until_us: int | None = None,
                             range_model: RangeModel | None = None) -> dict[str, float]:
    """Time correlation of the range and bearing errors, from the landmark measurements.

    Successive measurements of one landmark by one robot (up to ``max_lag`` apart) give
    residual pairs; their correlation, binned by the time between them, is fitted by
    rho(dt) = c exp(-dt / tau) (log-linear least squares over the bins). Returns FusionEngine
    options {range_corr, range_corr_s, bearing_corr, bearing_corr_s}."""
    edges = np.array([0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0])
    dts, res = [], {"range": [], "bearing": []}
    for rid in ds.robots:
        m = ds.measurements[rid]
        oxy, ophi, inside = ds.groundtruth[rid].at(m.t_us)
        if until_us is not None:
            inside = inside & (m.t_us < until_us)
        rng = m.range_m if range_model is None else range_model.correct(rid, m.range_m,
                                                                        m.bearing_rad)
        brg = m.bearing_rad if range_model is None else range_model.correct_bearing(
            rid, m.bearing_rad)
        for lid, lxy in ds.landmarks.items():
            idx = np.flatnonzero((m.target == lid) & inside)
            if len(idx) < 3:
                continue
            d = np.asarray(lxy) - oxy[idx]
            er = rng[idx] - np.hypot(d[:, 0], d[:, 1])
            eb = wrap_angle(brg[idx] - (np.arctan2(d[:, 1], d[:, 0]) - ophi[idx]))
            t = m.t_us[idx] * 1e-6
            for lag in range(1, min(max_lag, len(idx) - 1) + 1):
                dts.append(t[lag:] - t[:-lag])
                res["range"].append(np.column_stack([er[:-lag], er[lag:]]))
                res["bearing"].append(np.column_stack([eb[:-lag], eb[lag:]]))
    out = {}
    if not dts:
        return {"range_corr": 0.0, "range_corr_s": 1.0, "bearing_corr": 0.0,
                "bearing_corr_s": 1.0}
    dt = np.concatenate(dts)
    for name in ("range", "bearing"):
        z = np.concatenate(res[name])
        med = np.median(z)
        ok = np.all(np.abs(z - med) <= 3.0 * _mad(z[:, 0]), axis=1)  # drop mis-reads
        xs, ys = [], []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            sel = ok & (dt > lo) & (dt <= hi)
            if sel.sum() < 50:
                continue
            rho = np.corrcoef(z[sel, 0], z[sel, 1])[0, 1]
            if rho > 0.05:
                xs.append(float(np.median(dt[sel])))
                ys.append(math.log(rho))
        if len(xs) >= 2:
            slope, icpt = np.polyfit(xs, ys, 1)
            c = float(min(math.exp(icpt), 0.99))
            tau = float(-1.0 / slope) if slope < 0 else 1e3
        else:
            c, tau = 0.0, 1.0
        out[f"{name}_corr"], out[f"{name}_corr_s"] = round(c, 4), round(min(tau, 1e3), 3)
    return out


def _mad(x: np.ndarray) -> float:
    return max(1.4826 * float(np.median(np.abs(x - np.median(x)))), 1e-6)
