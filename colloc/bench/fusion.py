"""``colloc bench fusion``: Monte-Carlo table of the estimators, and joint-solve timing.

Scenario: units static in a square, some of them anchors of exactly known pose (the paper's
setting: observer poses known), every ordered pair observing each other in each of T frames,
noise from the paper-shaped characterisation tables (colloc.base.noise). Per unknown unit:

- paper: eq. 6-7 from each anchor's observation, fused by eq. 8-9; heading by eq. 10 fused
  over the mutual pairs with anchors (corrected variance);
- joint: ``solve_swarm`` over every observation of the window;
- filtered: ``FusionEngine`` fed the same observations in time order, read at the last frame.

A fourth scenario has anchors known only to 2 cm / 0.01 rad: each anchor's pose error is
shared by all its observations, so eq. 8-9 (which assumes independence) is overconfident;
"paper-CI" fuses the same estimates by covariance intersection instead.

Columns: position RMSE, mean position NEES (2 dof: 2.0 is consistent), RMSE over the CRLB of
the joint problem (all observations; 1.0 is efficient, the paper method uses less data), and
heading RMSE. The timing table runs in a child process with a single-threaded BLAS
(OPENBLAS_NUM_THREADS=1 etc.): the figures are for one core, and a multi-threaded BLAS on
a busy machine spends more time waking threads than solving 150x150 systems.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

from colloc.base.noise import PAPER_BEARING, PAPER_RANGE
from colloc.base.types import Pose2, PoseEstimate, wrap_angle
from colloc.fusion import montecarlo as mc
from colloc.fusion.combine import covariance_intersection, information_fusion
from colloc.fusion.gaussian import ObserverPose, polar_to_position
from colloc.fusion.intercal import fuse_orientations, orientation_from_mutual
from colloc.fusion.joint import crlb, solve_swarm

try:  # the tracking filter lives in another area; the column is left out without it
    from colloc.fusion.engine import FusionEngine
except ImportError:  # pragma: no cover
    FusionEngine = None

FRAME_US = 100_000


def var_range(d):
    return float(PAPER_RANGE[2].sigma_at(d)) ** 2


def var_bearing(d):
    return float(PAPER_BEARING[2].sigma_at(d)) ** 2


def paper_estimates(obs, anchors: dict, unknown, *, fuse: str = "info") -> dict:
    """Eq. 6-10 per unknown unit: {id: (xy (2,), cov (2, 2), phi or None)}.

    ``fuse="info"`` combines the per-observation positions by eq. 8-9, ``"ci"`` by covariance
    intersection (consistent when they share an anchor's pose error).
    """
    into = {u: [] for u in unknown}
    back = {}
    for o in obs:
        if o.target_id in into and o.observer_id in anchors:
            into[o.target_id].append(o)
        if o.observer_id in into and o.target_id in anchors:
            back[(o.target_id, o.observer_id, o.t_capture_us)] = o
    out = {}
    for u, lst in into.items():
        if not lst:
            continue
        a = [anchors[o.observer_id] for o in lst]
        s = np.array([x.pose.as_array() for x in a])
        cs = np.array([x.cov for x in a])
        xy, cov = polar_to_position(
            np.array([o.range_m for o in lst]), np.array([o.bearing_rad for o in lst]),
            var_range_m2=np.array([o.var_range_m2 for o in lst]),
            var_bearing_rad2=np.array([o.var_bearing_rad2 for o in lst]),
            observer=ObserverPose(s[:, :2], s[:, 2], cov_pose=cs))  # full 3x3: cross terms included
        if fuse == "ci":
            mean, p = covariance_intersection(xy, cov)
        else:
            mean, p = information_fusion(xy, cov)
        phis, pvars = [], []
        for o, sk, ck in zip(lst, s, cs, strict=True):
            r = back.get((o.observer_id, u, o.t_capture_us))
            if r is not None:
                phi, var = orientation_from_mutual(sk[2], ck[2, 2], theta_ic_rad=o.bearing_rad,
                                                   var_theta_ic_rad2=o.var_bearing_rad2,
                                                   theta_ci_rad=r.bearing_rad,
                                                   var_theta_ci_rad2=r.var_bearing_rad2)
                phis.append(phi)
                pvars.append(var)
        phi = fuse_orientations(phis, pvars)[0] if phis else None
        out[u] = (mean, p, phi)
    return out


def _engine_estimates(obs, anchors, ids, *, t_end_us):
    eng = FusionEngine(ids, anchors)
    for o in sorted(obs, key=lambda o: o.t_capture_us):
        eng.add_observation(o)
    out = {}
    for u in ids:
        if u in anchors:
            continue
        e = eng.estimate(u, t_end_us)
        if e is not None:
            out[u] = (e.pose.as_array()[:2], np.asarray(e.cov)[:2, :2], e.pose.phi_rad)
    return out


def monte_carlo(n_units: int, n_anchors: int, *, frames: int, trials: int, seed: int,
                anchor_cov=None) -> list:
    """Rows (method, rmse_m, nees, crlb_ratio, heading_rmse_rad, coverage) for one scenario.

    ``anchor_cov`` (3, 3): anchors known only to that covariance (their reported pose is drawn
    around the truth each trial, and the paper method is run with eq. 8-9 and with CI);
    None: exactly known.
    """
    rng = np.random.default_rng(seed)
    side = 3.0 * np.sqrt(n_units)
    p = mc.random_poses(rng, n_units, side_m=side, min_sep_m=1.0)
    poses = {k + 1: p[k] for k in range(n_units)}
    ids = sorted(poses)
    anchor_ids, unknown = ids[:n_anchors], ids[n_anchors:]
    a_cov = np.zeros((3, 3)) if anchor_cov is None else np.asarray(anchor_cov, dtype=float)
    anchors = {u: PoseEstimate(u, 0, Pose2(*map(float, poses[u])), a_cov) for u in anchor_ids}
    pairs = mc.all_pairs(ids)
    every = [pr for _ in range(frames) for pr in pairs]
    dist = [np.hypot(*(poses[j][:2] - poses[i][:2])) for i, j in every]
    bound = crlb(poses, every, (np.array([var_range(d) for d in dist]),
                                np.array([var_bearing(d) for d in dist])), anchors=anchors)
    bound_ms = np.mean([np.trace(bound[u][:2, :2]) for u in unknown])
    methods = ["paper", "joint"] + (["filtered"] if FusionEngine is not None else [])
    if anchor_cov is not None:
        methods.insert(1, "paper-CI")
    acc = {m: {"sq": 0.0, "nees": 0.0, "n": 0, "hsq": 0.0, "hn": 0} for m in methods}
    for _ in range(trials):
        obs = [o for f in range(frames)
               for o in mc.observe(rng, poses, pairs, var_range_m2=var_range,
                                   var_bearing_rad2=var_bearing, t_capture_us=f * FRAME_US)]
        if anchor_cov is not None:
            anchors = {u: mc.noisy_anchor(rng, u, poses[u], cov=a_cov) for u in anchor_ids}
        sol = solve_swarm(obs, anchors)
        got = {
            "paper": paper_estimates(obs, anchors, unknown),
            "joint": {u: (sol.poses[u][:2], sol.covs[u][:2, :2], sol.poses[u][2])
                      for u in unknown},
        }
        if anchor_cov is not None:
            got["paper-CI"] = paper_estimates(obs, anchors, unknown, fuse="ci")
        if FusionEngine is not None:
            got["filtered"] = _engine_estimates(obs, anchors, ids,
                                                t_end_us=(frames - 1) * FRAME_US)
        for m in methods:
            for u, (xy, cov, phi) in got[m].items():
                e = xy - poses[u][:2]
                a = acc[m]
                a["sq"] += e @ e
                a["nees"] += e @ np.linalg.solve(cov, e)
                a["n"] += 1
                if phi is not None:
                    a["hsq"] += wrap_angle(phi - poses[u][2]) ** 2
                    a["hn"] += 1
    rows = []
    for m in methods:
        a = acc[m]
        n = max(a["n"], 1)
        rmse = np.sqrt(a["sq"] / n)
        hr = np.sqrt(a["hsq"] / a["hn"]) if a["hn"] else float("nan")
        rows.append((m, rmse, a["nees"] / n, rmse / np.sqrt(bound_ms), hr,
                     a["n"] / (trials * len(unknown))))
    return rows


def timing(n_units: int, reps: int, seed: int) -> tuple:
    """(n_units, n_obs, iterations, median_ms, min_ms) of an all-pairs joint solve."""
    rng = np.random.default_rng(seed)
    p = mc.random_poses(rng, n_units, side_m=3.0 * np.sqrt(n_units), min_sep_m=1.0)
    poses = {k + 1: p[k] for k in range(n_units)}
    obs = mc.observe(rng, poses, mc.all_pairs(poses), var_range_m2=var_range,
                     var_bearing_rad2=var_bearing)
    anchors = {1: PoseEstimate(1, 0, Pose2(*map(float, poses[1])), np.diag([1e-4, 1e-4, 1e-5]))}
    ts, sol = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        sol = solve_swarm(obs, anchors)
        ts.append(time.perf_counter() - t0)
    return n_units, len(obs), sol.iterations, 1e3 * np.median(ts), 1e3 * np.min(ts)


_ONE_THREAD = {k: "1" for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}


def _timing_table(sizes, reps: int, seed: int) -> None:
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    print(f"Joint solve, all-pairs, one prior anchor, no initial guess "
          f"(OPENBLAS_NUM_THREADS={threads})")
    print("| units | observations | iterations | median ms | min ms |")
    print("|---|---|---|---|---|")
    for n in sizes:
        n_rep = reps if n <= 50 else max(1, reps // 5)
        n_u, n_obs, it, med, best = timing(n, n_rep, seed)
        print(f"| {n_u} | {n_obs} | {it} | {med:.2f} | {best:.2f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="colloc bench fusion", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=200, help="Monte-Carlo trials per scenario")
    ap.add_argument("--frames", type=int, default=5, help="all-pairs frames per window")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--reps", type=int, default=20, help="timing repetitions (> 50 units: /5)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 50, 200])
    ap.add_argument("--timing-only", action="store_true", help="print only the timing table")
    ap.add_argument("--same-process", action="store_true",
                    help="time in this process, with whatever BLAS threading it has")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.frames < 1 or args.reps < 1 or min(args.sizes) < 2:
        ap.error("--trials, --frames, --reps must be >= 1 and --sizes >= 2")

    if not args.timing_only:
        print(f"Monte Carlo: {args.trials} trials, {args.frames} all-pairs frames, "
              f"seed {args.seed}, noise from PAPER_RANGE[2]/PAPER_BEARING[2], anchors exactly "
              "known unless a σ is given")
        if FusionEngine is None:
            print("(colloc.fusion.engine.FusionEngine not importable: no 'filtered' rows)")
        print("| units | anchors | method | pos RMSE m | NEES (2.0) | RMSE/CRLB |"
              " heading RMSE rad | coverage |")
        print("|---|---|---|---|---|---|---|---|")
        uncertain = np.diag([0.02**2, 0.02**2, 0.01**2])
        for n, a, a_cov in ((4, 2, None), (6, 2, None), (10, 3, None), (6, 2, uncertain)):
            label = f"{a}" if a_cov is None else f"{a} (σ 2 cm, 0.01 rad)"
            for m, rmse, nees, ratio, hr, cov in monte_carlo(
                    n, a, frames=args.frames, trials=args.trials, seed=args.seed + n,
                    anchor_cov=a_cov):
                print(f"| {n} | {label} | {m} | {rmse:.4f} | {nees:.2f} | {ratio:.3f} |"
                      f" {hr:.5f} | {cov:.2f} |", flush=True)
        print()
    single = all(os.environ.get(k) == "1" for k in _ONE_THREAD)
    if args.timing_only or args.same_process or single:
        _timing_table(args.sizes, args.reps, args.seed)
        return 0
    cmd = [sys.executable, "-m", "colloc.bench.fusion", "--timing-only",
           "--reps", str(args.reps), "--seed", str(args.seed),
           "--sizes", *map(str, args.sizes)]
    done = subprocess.run(cmd, env={**os.environ, **_ONE_THREAD}, check=False)
    return done.returncode


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
