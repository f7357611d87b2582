"""MRCLAM loader and the ``colloc eval mrclam`` evaluation on the real Dataset 6."""

from __future__ import annotations

import contextlib
import dataclasses
import gzip
import io
import json
from pathlib import Path

import numpy as np
import pytest

from colloc.base.errors import ConfigError
from colloc.base.types import wrap_angle
from colloc.experiments import evaluate, mrclam

DATA = Path(__file__).resolve().parents[2] / "../shared/data/mrclam/MRCLAM_Dataset6"
if not DATA.is_dir():
    DATA = Path("/work/shared/data/mrclam/MRCLAM_Dataset6")
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="MRCLAM Dataset 6 not present")


# --- loader on a small synthetic folder --------------------------------------------------------
def _write(folder: Path, name: str, rows: list[str]) -> None:
    with gzip.open(folder / f"{name}.dat.gz", "wt") as f:
        f.write("# header line\n# another\n" + "\n".join(rows) + "\n")


def _tiny(folder: Path) -> Path:
    _write(folder, "Barcodes", ["1 5", "2 14", "6 63"])
    _write(folder, "Landmark_Groundtruth", ["6 1.0 2.0 0.001 0.001"])
    _write(folder, "Robot1_Groundtruth", [f"{100 + k / 2} {k / 2} 0.0 {k / 4}" for k in range(5)])
    _write(folder, "Robot2_Groundtruth", ["100.5 5.0 5.0 3.0", "101.5 5.0 6.0 -3.0"])
    _write(folder, "Robot1_Measurement", ["101.0 14 5.1 1.2", "100.2 63 2.2 1.1",
                                          "101.5 99 1.0 0.0"])
    _write(folder, "Robot2_Measurement", ["101.0 5 5.0 -2.0"])
    _write(folder, "Robot1_Odometry", ["100.0 0.1 0.0", "101.0 0.2 0.1"])
    return folder


def test_loader_maps_barcodes_and_times(tmp_path):
    ds = mrclam.load(_tiny(tmp_path))
    assert ds.robots == (1, 2)
    assert ds.t0_s == 100.0
    m = ds.measurements[1]
    assert m.t_us.tolist() == [200_000, 1_000_000, 1_500_000]  # sorted by time
    assert m.target.tolist() == [6, 2, -1]  # barcode 63 -> landmark 6, 14 -> robot 2, unknown
    assert ds.landmarks == {6: (1.0, 2.0)}
    assert 2 not in ds.odometry and ds.odometry[1].v_mps.tolist() == [0.1, 0.2]
    xy, phi, inside = ds.groundtruth[1].at([250_000, 1_500_000, 5_000_000])
    np.testing.assert_allclose(xy[:2], [[0.25, 0.0], [1.5, 0.0]])
    np.testing.assert_allclose(phi[:2], [0.125, 0.75])
    assert inside.tolist() == [True, True, False]  # past the end: no truth, no score
    # heading interpolated across the +-pi seam the short way; a 1 s gap is not "inside"
    _, phi2, inside2 = ds.groundtruth[2].at([1_000_000])
    assert abs(abs(phi2[0]) - np.pi) < 0.15 and not inside2[0]


def test_loader_errors(tmp_path):
    with pytest.raises(ConfigError):
        mrclam.load(tmp_path / "nope")
    with pytest.raises(ConfigError):
        mrclam.load(tmp_path)  # no robot files
    folder = _tiny(tmp_path)
    (folder / "Barcodes.dat.gz").unlink()
    with pytest.raises(ConfigError, match="Barcodes"):
        mrclam.load(folder)


# --- the real dataset ----------------------------------------------------------------------------
@needs_data
def test_real_dataset_shape():
    ds = mrclam.load(DATA)
    assert ds.robots == (1, 2, 3, 4, 5)
    assert len(ds.landmarks) == 15
    n_rr = sum(int(np.isin(ds.measurements[r].target, [1, 2, 3, 4, 5]).sum())
               for r in ds.robots)
    assert 3900 <= n_rr <= 4000  # the README's 3906 robot-to-robot measurements (+ edges)
    for r in ds.robots:
        assert np.all(np.diff(ds.groundtruth[r].t_us) > 0)
        assert len(ds.odometry[r].t_us) > 10_000


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """One run of the CLI on Dataset 6 as the README reports it (held out: characterised on
    the first half, scored on the second; 2 Hz output grid), with plots: (summary, plot dir)."""
    if not DATA.is_dir():
        pytest.skip("MRCLAM Dataset 6 not present")
    plots = tmp_path_factory.mktemp("plots")
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        rc = evaluate.main(["mrclam", str(DATA), "--json", "--grid-hz", "2",
                            "--plots", str(plots)])
    assert rc == 0
    return json.loads(out.getvalue()), plots


@pytest.fixture(scope="module")
def in_sample():
    """The same, characterised and scored on the whole recording (optimistic): (summary,
    details)."""
    if not DATA.is_dir():
        pytest.skip("MRCLAM Dataset 6 not present")
    return evaluate.evaluate(DATA, hz=2.0, holdout=False)


KEYS = {"count", "median_m", "p95_m", "max_m", "coverage"}


def test_json_shape_and_plots(report):
    summary, plots = report
    # robot-to-robot only: the landmark modes appear with --landmarks alone
    assert set(summary) == {"individual", "collaborative", "filtered", "anchored", "setup"}
    assert summary["setup"] == {"holdout": True, "scored_from_s": pytest.approx(450, abs=5),
                                "anchors": [1, 2], "anchored_calibration": "anchors",
                                "robot_target_offset_m": {
                                    "filtered": pytest.approx(0.029, abs=0.005),
                                    "anchored": pytest.approx(0.023, abs=0.005)}}
    for name in ("individual", "collaborative", "filtered", "anchored"):
        s = summary[name]
        assert KEYS <= set(s), name
        assert s["count"] > 0 and 0.0 < s["coverage"] <= 1.0
        assert s["median_m"] <= s["p95_m"] <= s["max_m"]
    assert "heading_median_rad" in summary["anchored"]
    # per-robot figures and covariance consistency (NEES against Vicon)
    assert set(summary["filtered"]["per_robot"]) == {"1", "2", "3", "4", "5"}
    assert set(summary["anchored"]["per_robot"]) == {"3", "4", "5"}
    for mode in ("filtered", "anchored"):
        for r in summary[mode]["per_robot"].values():
            assert KEYS | {"nees_mean", "within_95"} <= set(r) and r["nees_mean"] > 0.5
    for name in ("error_vs_range.png", "trajectories_filtered.png", "trajectories_anchored.png"):
        data = (plots / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_text_report_prints_per_robot_nees(in_sample, capsys):
    evaluate.print_report(*in_sample, "title")
    out = capsys.readouterr().out
    assert "in-sample: characterised and scored on the whole recording" in out
    assert "never from their own ground truth" in out
    assert "filtered per robot: 1: median" in out and "anchored per robot: 3: median" in out
    assert out.count("NEES") >= 10


@needs_data
def test_individual_raw_ranges_match_the_published_figure():
    ds = mrclam.load(DATA)
    obs = evaluate.robot_observations(ds, evaluate.characterise_noise(ds))
    err = evaluate.individual(ds, obs)[0]
    # README: median 0.083 m, p95 0.237 m, max 7.4 m (mis-read barcodes) for eq. 3-7 alone
    assert np.median(err) == pytest.approx(0.083, abs=0.005)
    assert np.percentile(err, 95) == pytest.approx(0.237, abs=0.015)
    assert err.max() > 5.0


def test_range_calibration_from_landmarks_improves_the_fixes(report):
    ind = report[0]["individual"]
    # the camera reports depth, not range; per-observer offset/scale from the first half's
    # landmarks: the second half's fixes (0.035 / 0.101 m) are far better than raw ranges
    assert ind["median_m"] < 0.05 and ind["p95_m"] < 0.15
    assert ind["max_m"] > 5.0  # the mis-reads are still there: gating is the filter's job


@needs_data
def test_range_model_characterised_from_landmarks():
    ds = mrclam.load(DATA)
    model = evaluate.characterise_range(ds)
    assert model.depth  # a size-based camera range is the depth along the optical axis
    assert set(model.offset_m) == set(ds.robots)
    for rid in ds.robots:
        assert -0.05 < model.offset_m[rid] < 0.2 and 0.95 < model.scale[rid] < 1.1
    # the same model from the first half of the sightings alone (hold-out)
    half = evaluate.characterise_range(ds, until_us=int(ds.groundtruth[1].t_us[-1]) // 2)
    assert half.depth
    for rid in ds.robots:
        at4 = model.offset_m[rid] + 4.0 * model.scale[rid]
        assert abs(half.offset_m[rid] + 4.0 * half.scale[rid] - at4) < 0.03
    # correcting removes the bearing-dependent shortfall: landmark residual spread shrinks
    raw = evaluate.characterise_noise(ds)[0]
    cal = evaluate.characterise_noise(ds, range_model=model)[0]
    assert np.all(cal.sigma < 0.5 * raw.sigma)
    # the fleet model for robots without their own truth: one fit to robots 1-2 pooled
    fleet = evaluate.characterise_range(ds, reference=(1, 2))
    assert fleet.offset_m[1] == model.offset_m[1] and fleet.scale[2] == model.scale[2]
    assert fleet.offset_m[3] == fleet.offset_m[4] == fleet.offset_m[5]
    assert min(model.scale[1], model.scale[2]) < fleet.scale[3] < max(model.scale[1],
                                                                       model.scale[2])


@needs_data
def test_robot_targets_range_long_by_one_offset():
    """A landmark-calibrated range to a robot reads ~3 cm long (its barcode tube is not a
    landmark's): one offset, from sightings among the reference robots before the split, the
    same in the first quarter as in the first half, and removed from robot targets only."""
    ds = mrclam.load(DATA)
    half = int(ds.groundtruth[1].t_us[-1]) // 2
    offsets = [evaluate.characterise_range(ds, until_us=u).robot_target_offset_m
               for u in (half // 2, half)]
    assert 0.02 < offsets[0] < 0.04 and abs(offsets[0] - offsets[1]) < 0.005
    model = evaluate.characterise_range(ds, until_us=half)
    raw = np.array([2.0, 3.0])
    np.testing.assert_allclose(
        model.correct(1, raw, np.zeros(2), robot_target=np.array([True, False])),
        model.correct(1, raw, np.zeros(2)) - [model.robot_target_offset_m, 0.0])
    # too few sightings among the reference robots: no offset rather than a guess
    assert evaluate.characterise_range(ds, until_us=half, reference=(1,)) \
        .robot_target_offset_m == 0.0


@needs_data
def test_anchored_characterisation_never_sees_the_estimated_robots_truth():
    """Leakage test: scramble robots 3-5's Vicon tracks; the anchored mode's sensor models
    (camera range model, noise tables, correlation, odometry rates) do not change."""
    ds = mrclam.load(DATA)
    rng = np.random.default_rng(0)
    bad = {r: mrclam.Trajectory(g.t_us, g.xy_m + rng.normal(0.0, 1.0, g.xy_m.shape),
                                rng.uniform(-np.pi, np.pi, len(g.t_us)))
           for r, g in ds.groundtruth.items() if r in (3, 4, 5)}
    scrambled = dataclasses.replace(ds, groundtruth={**ds.groundtruth, **bad})
    until = int(ds.groundtruth[1].t_us[-1]) // 2
    clean = evaluate.characterise(ds, until, reference=(1, 2), odometry_scale=True)
    dirty = evaluate.characterise(scrambled, until, reference=(1, 2), odometry_scale=True)
    assert clean[1] == dirty[1] and clean[4] == dirty[4] and clean[5] == dirty[5]
    for rid in ds.robots:
        for a, b in zip(clean[3][rid], dirty[3][rid], strict=True):
            np.testing.assert_array_equal(a.sigma, b.sigma)
    # ... while the default characterisation does depend on them
    own = evaluate.characterise(scrambled, until)
    assert own[1].offset_m[3] != clean[1].offset_m[3]


def test_collaborative_beats_individual(report):
    s = report[0]
    # with calibrated ranges the typical fix is already ~3 cm; fusing two observers mainly
    # removes the tail (a residual range offset common to both does not average out)
    assert s["collaborative"]["p95_m"] < 0.85 * s["individual"]["p95_m"]
    assert s["collaborative"]["median_m"] < 1.15 * s["individual"]["median_m"]
    assert s["collaborative"]["max_m"] < 1.0


def test_filtered_gates_outliers_and_improves(report):
    f, ind = report[0]["filtered"], report[0]["individual"]
    # the filter gives an estimate most of the time (not only at a measurement), at about the
    # single fix's accuracy, and none of the barcode mis-reads gets through
    assert f["coverage"] > 3.0 * ind["coverage"]
    assert f["median_m"] < 1.5 * ind["median_m"]
    assert ind["max_m"] > 5.0 and f["max_m"] < 0.5
    # and better than the raw-range fixes' published figures (median 0.083 m, p95 0.237 m)
    assert f["median_m"] < 0.8 * 0.083 and f["p95_m"] < 0.237


def test_filtered_held_out_figures(report):
    """Targets: median <= 0.05 m, p95 <= 0.12 m, coverage >= 0.8, max <= 0.5 m. Held out,
    Dataset 6 gives median 0.031, p95 0.117, coverage 0.80, max 0.24. The tail is dead
    reckoning 3-30 s after the robot's last robot-to-robot sighting."""
    f = report[0]["filtered"]
    assert f["median_m"] <= 0.05 and f["coverage"] >= 0.8 and f["max_m"] <= 0.5
    assert f["p95_m"] <= 0.12
    assert 1.4 < f["nees_mean"] < 2.6  # 1.62: a little cautious once the range offset is out


def test_filtered_in_sample_figures(in_sample):
    # characterised on the scored span: the optimistic figures (README's former headline)
    f = in_sample[0]["filtered"]
    assert f["median_m"] <= 0.05 and f["p95_m"] <= 0.12 and f["coverage"] >= 0.8


def test_anchored_meets_target_without_its_own_vicon(report, in_sample):
    """Robots 3-5 from robots 1-2 and the observations alone, their cameras and odometry
    characterised from robots 1-2's sensors only (fleet model): target median <= 0.06 m with
    NEES <= 3. Held out: 0.043 m, NEES 2.0; in-sample about the same (their truth is used
    nowhere)."""
    for s in (report[0], in_sample[0]):
        a = s["anchored"]
        assert a["median_m"] <= 0.06 and a["nees_mean"] <= 3.0
        assert a["heading_median_rad"] < 0.1
        assert a["max_m"] < 1.0 and a["coverage"] > 0.55
    assert in_sample[0]["setup"]["anchored_calibration"] == "anchors"


@needs_data
def test_error_correlation_characterised_from_landmarks():
    corr = evaluate.characterise_correlation(mrclam.load(DATA))
    # camera range errors persist for seconds (geometry changes slowly); bearings less so
    assert 0.7 < corr["range_corr"] < 0.99 and 2.0 < corr["range_corr_s"] < 30.0
    assert 0.2 < corr["bearing_corr"] < corr["range_corr"]


@needs_data
def test_latency_from_landmarks_improves_the_fixes():
    ds = mrclam.load(DATA)
    lat = evaluate.characterise_latency(ds)
    assert -100_000 <= lat < 0  # camera stamps a little late against Vicon
    shifted = evaluate.shift_measurements(ds, lat)
    assert np.array_equal(shifted.measurements[3].t_us, ds.measurements[3].t_us + lat)
    tables = evaluate.characterise_noise(ds)
    before = evaluate.individual(ds, evaluate.robot_observations(ds, tables))[0]
    after = evaluate.individual(shifted, evaluate.robot_observations(shifted, tables))[0]
    assert np.median(after) < np.median(before)


@needs_data
def test_noise_per_observer_from_landmarks():
    ds = mrclam.load(DATA)
    model = evaluate.characterise_range(ds)
    per = evaluate.characterise_noise_per_observer(ds, range_model=model)
    assert set(per) == set(ds.robots)
    at3 = {r: float(per[r][0].sigma_at(3.0)) for r in ds.robots}
    assert all(0.005 < v < 0.1 for v in at3.values())
    assert max(at3.values()) > 1.3 * min(at3.values())  # the cameras do differ
    obs = evaluate.robot_observations(ds, per, range_model=model)
    o = next(o for o in obs if o.observer_id == 5)
    assert o.var_range_m2 == pytest.approx(float(per[5][0].sigma_at(o.range_m)) ** 2)


@needs_data
def test_odometry_lag_from_landmark_bearings():
    ds = mrclam.load(DATA)
    lag = evaluate.characterise_odometry_lag(ds)
    # the logged wheel speeds act a little later than their stamps (no ground truth used)
    assert 50_000 <= lag <= 400_000
    half = evaluate.characterise_odometry_lag(ds, until_us=int(ds.groundtruth[1].t_us[-1]) // 2)
    assert abs(half - lag) <= 100_000
    shifted = evaluate.shift_odometry(ds, lag)
    assert np.array_equal(shifted.odometry[2].t_us, ds.odometry[2].t_us + lag)


@needs_data
def test_noise_characterised_from_landmarks_grows_with_range():
    ds = mrclam.load(DATA)
    rng_t, brg_t = evaluate.characterise_noise(ds)
    assert rng_t.kind == "range" and brg_t.kind == "bearing"
    assert rng_t.sigma[-1] > 2 * rng_t.sigma[0]  # camera range error grows with distance
    assert np.all(brg_t.sigma < 0.02)  # bearings are good to about half a degree


def _drive(k_v: float, k_w: float, seconds: int = 600, seed: int = 3):
    """One robot driving arcs: Vicon truth from the true speeds, odometry off by a constant
    fraction per 1 s window (std k_v of the speed, k_w of the yaw rate)."""
    rng = np.random.default_rng(seed)
    hz = 50
    t_us = np.arange(seconds * hz + 1, dtype=np.int64) * (1_000_000 // hz)
    v = np.repeat(rng.uniform(0.1, 0.3, seconds), hz)
    w = np.repeat(rng.uniform(-0.6, 0.6, seconds), hz)
    ev, ew = (np.repeat(rng.normal(0.0, k, seconds), hz) for k in (k_v, k_w))
    phi = np.concatenate([[0.0], np.cumsum(w / hz)])
    mid = phi[:-1] + 0.5 * w / hz
    xy = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([v * np.cos(mid), v * np.sin(mid)])
                                          / hz, axis=0)])
    truth = mrclam.Trajectory(t_us, xy, wrap_angle(phi))
    odo = mrclam.Odometry(t_us[:-1], v * (1 - ev), w * (1 - ew))
    return mrclam.Dataset(Path("synthetic"), 0.0, (1,), {1: truth}, {}, {1: odo}, {})


def test_odometry_scale_recovers_systematic_factors():
    ds = _drive(0.02, 0.02)
    od = ds.odometry[1]
    # the wheels over-report: distance by 1/0.93, turns by 1/0.9 (true = k x odometry)
    biased = dataclasses.replace(ds, odometry={1: dataclasses.replace(
        od, v_mps=od.v_mps / 0.93, omega_radps=od.omega_radps / 0.9)})
    k_v, k_w = evaluate.characterise_odometry_scale(biased)[1]
    assert k_v == pytest.approx(0.93, abs=0.01) and k_w == pytest.approx(0.9, abs=0.01)
    fixed = evaluate.scale_odometry(biased, {1: (k_v, k_w)})
    np.testing.assert_allclose(fixed.odometry[1].omega_radps, od.omega_radps, rtol=0.012)
    # a robot outside the reference gets the reference robots' median, not its own fit
    assert evaluate.characterise_odometry_scale(biased, reference=()) == {1: (1.0, 1.0)}


def test_odometry_noise_recovers_the_error_rates():
    for k_v, k_w in ((0.05, 0.2), (0.15, 0.08)):
        got = evaluate.characterise_odometry_noise(_drive(k_v, k_w))
        assert got["odo_k_v"] == pytest.approx(k_v, rel=0.15)
        assert got["odo_k_w"] == pytest.approx(k_w, rel=0.15)
    exact = evaluate.characterise_odometry_noise(_drive(0.0, 0.0))
    assert exact["odo_k_v"] < 1e-3 and exact["odo_k_w"] < 1e-3
    # windows after the cut-off do not count; too few windows: the engine's defaults
    assert evaluate.characterise_odometry_noise(_drive(0.1, 0.1), until_us=50_000_000) == {}


@needs_data
def test_odometry_noise_characterised_against_vicon():
    ds = mrclam.load(DATA)
    ds = evaluate.shift_odometry(ds, evaluate.characterise_odometry_lag(ds))
    full = evaluate.characterise_odometry_noise(ds)
    # iRobot Create wheel odometry: ~10 % on distance, ~20 % on heading (no gyro)
    assert 0.05 < full["odo_k_v"] < 0.2 and 0.1 < full["odo_k_w"] < 0.35
    half = evaluate.characterise_odometry_noise(ds, until_us=int(ds.groundtruth[1].t_us[-1]) // 2)
    for key, val in full.items():
        assert half[key] == pytest.approx(val, rel=0.15)


def test_consistency_is_nees_against_vicon():
    ds = _drive(0.0, 0.0, seconds=20)
    grid = ds.groundtruth[1].t_us
    truth, _, _ = ds.groundtruth[1].at(grid)
    rng = np.random.default_rng(0)
    std = 0.05
    cov = np.tile(np.eye(2) * (std**2 - evaluate.VICON_VAR), (len(grid), 1, 1))
    for scale, lo, hi in ((1.0, 1.6, 2.4), (2.0, 6.4, 9.6)):  # honest, then 2x optimistic
        err = rng.normal(0.0, scale * std, (len(grid), 2))
        track = (grid, truth + err, np.zeros(len(grid)), np.ones(len(grid), bool), cov)
        got = evaluate.consistency(ds, {1: track})
        assert lo < got["nees_mean"] < hi
    assert got["within_95"] < 0.6
    none_valid = track[:3] + (np.zeros(len(grid), bool), cov)
    assert evaluate.consistency(ds, {1: none_valid}) == {"nees_mean": None, "within_95": None}


def test_filtered_covariance_is_about_honest_on_real_data(in_sample):
    for mode in ("filtered", "anchored"):
        c = in_sample[1]["consistency"][mode]
        # measured: mean NEES 1.4 / 2.1, 97 / 93 % inside the 95 % bound (2 and 95 % when
        # exactly honest): the filtered mode errs on the cautious side, by about as much
        # right after a sighting as 10-30 s after it (docs/lab-notebook.md)
        assert 1.2 < c["nees_mean"] < 3.0 and c["within_95"] > 0.88, mode


def test_in_sample_refuses_first_half_calibration():
    with pytest.raises(ConfigError, match="anchors"):
        evaluate.evaluate(DATA, holdout=False, anchored_calibration="first-half")


def test_landmark_sightings_place_a_robot_nobody_sees():
    """``--landmarks``' fusion (run_engine with landmark_obs): a robot that no other robot sees
    and that sees no robot is placed, within a few cm, from its own sightings of fixed landmarks
    (static anchors at their surveyed positions) alone; without them it stays unplaced."""
    rng = np.random.default_rng(7)
    pose = (1.0, 1.5, 0.3)
    lms = {6: (3.0, 1.0), 7: (2.5, 3.5), 8: (0.0, 3.0)}
    t = np.arange(0, 10_000_001, 100_000, dtype=np.int64)
    traj = mrclam.Trajectory(t, np.tile(pose[:2], (len(t), 1)), np.full(len(t), pose[2]))
    far = mrclam.Trajectory(t, np.tile([9.0, 9.0], (len(t), 1)), np.zeros(len(t)))
    none = mrclam.Measurements(*(np.zeros(0, dtype=np.int64),) * 2, np.zeros(0), np.zeros(0))
    ds = mrclam.Dataset(Path("."), 0.0, (1, 2), {1: traj, 2: far}, {1: none, 2: none}, {}, lms)
    sr, sb = 0.02, 0.01
    lm_obs = []
    for k, tk in enumerate(t[::2].tolist()):
        lid = 6 + k % 3
        dx, dy = lms[lid][0] - pose[0], lms[lid][1] - pose[1]
        lm_obs.append(evaluate.Observation(
            1, lid, tk, float(np.hypot(dx, dy) + rng.normal(0, sr)),
            float(wrap_angle(np.arctan2(dy, dx) - pose[2] + rng.normal(0, sb))), sr**2, sb**2))
    cv = evaluate.EvalOptions(motion="cv", hz=2.0)
    with_lm, _ = evaluate.run_engine(ds, [], anchors={2}, estimated=[1], o=cv,
                                     landmark_obs=lm_obs)
    grid, xy, _, valid, _ = with_lm[1]
    assert valid[grid >= 5_000_000].all()
    err = np.hypot(*(xy[valid] - pose[:2]).T)
    assert np.median(err) < 0.04 and err.max() < 0.1  # 2 cm / 10 mrad at 2-3 m, a CV filter
    without, _ = evaluate.run_engine(ds, [], anchors={2}, estimated=[1], o=cv)
    assert not without[1][3].any()


def test_reverse_dataset_plays_the_recording_backwards():
    """The smoother's backward pass: stamps t' = T - t in increasing order, the same poses, and
    each zero-order-hold odometry sample negated and held over the mirrored interval."""
    t = np.array([0, 1_000_000, 3_000_000], dtype=np.int64)
    traj = mrclam.Trajectory(t, np.array([[0.0, 0.0], [0.5, 0.0], [1.5, 0.0]]),
                             np.array([0.0, 0.1, 0.2]))
    meas = mrclam.Measurements(np.array([500_000, 2_000_000]), np.array([2, 6]),
                               np.array([1.0, 2.0]), np.array([0.1, -0.2]))
    odo = mrclam.Odometry(t, np.array([0.5, 0.5, 0.0]), np.array([0.1, 0.05, 0.0]))
    ds = mrclam.Dataset(Path("."), 0.0, (1,), {1: traj}, {1: meas}, {1: odo}, {6: (1.0, 1.0)})
    rev, t_end = evaluate.reverse_dataset(ds)
    assert t_end == 3_000_000
    g = rev.groundtruth[1]
    assert g.t_us.tolist() == [0, 2_000_000, 3_000_000]
    xy, phi, _ = g.at([2_000_000])  # original t = 1 s
    np.testing.assert_allclose(xy[0], [0.5, 0.0])
    assert phi[0] == pytest.approx(0.1)  # heading kept: the robot reverses along its path
    m = rev.measurements[1]
    assert m.t_us.tolist() == [1_000_000, 2_500_000] and m.target.tolist() == [6, 2]
    o = rev.odometry[1]  # [1 s, 3 s) at 0.5 m/s -> [0, 2 s) at -0.5 m/s, and so on
    assert o.t_us.tolist() == [0, 2_000_000]
    assert o.v_mps.tolist() == [-0.5, -0.5] and o.omega_radps.tolist() == [-0.05, -0.1]


def test_two_filter_smooth_fuses_agreeing_passes_only():
    grid = np.array([0, 100_000, 200_000], dtype=np.int64)
    eye = np.tile(np.eye(2) * 0.01, (3, 1, 1))
    fwd = {1: (grid, np.array([[0.0, 0.0], [1.0, 0.0], [np.nan, np.nan]]), np.zeros(3),
               np.array([True, True, False]), eye.copy())}
    # backward pass queried at T - grid (reversed): its entry k is forward time grid[2 - k]
    t_end = 1_000_000
    bxy = np.array([[5.0, 5.0], [3.0, 0.0], [0.1, 0.0]])  # for t = 200 ms, 100 ms, 0
    bwd = {1: (t_end - grid[::-1], bxy, np.zeros(3), np.ones(3, bool), eye.copy())}
    _, xy, _, valid, cov = evaluate.two_filter_smooth(fwd, bwd, t_end)[1]
    np.testing.assert_allclose(xy[0], [0.05, 0.0])  # equal weights: the mean
    np.testing.assert_allclose(cov[0], np.eye(2) * 0.005)
    np.testing.assert_allclose(xy[1], [1.0, 0.0])  # 2 m apart at 0.1 m sigma: forward kept
    assert valid.all() and xy[2].tolist() == [5.0, 5.0]  # only the backward pass: taken
    with pytest.raises(ValueError):
        evaluate.two_filter_smooth(fwd, {1: (grid, bxy, np.zeros(3), np.ones(3, bool), eye)},
                                   t_end)
