"""What each term of the simulated hardware's error budget contributes (docs/error-budget.md).

paper-stationary through the oracle (the unit's fast model) with every term on, then with one
term off at a time, over several seeds; and the unit pipeline's bearing noise at 3 m and 7 m with
its own terms off one at a time. Prints markdown tables.

    .venv/bin/python bench/error_budget.py [--seeds 4] [--bearing-samples 60]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from colloc.experiments import unit_tables
from colloc.experiments.stationary import run_stationary
from colloc.sim.scenario import load

OFF = {
    "none (all terms on)": {},
    "lidar 1 cm steps": {"lidar": {"resolution_m": 0.0}},
    "lidar per-unit bias": {"lidar": {"bias_max_m": 0.0}},
    "lidar boresight": {"lidar": {"boresight_sigma_rad": 0.0}},
    "camera intrinsics error": {"camera": {"fx_error_rel": 0.0, "cx_error_px": 0.0}},
    "landmark placement": {"landmark": {"placement_sigma_m": 0.0}},
}
BEARING_OFF = {
    "none (all terms on)": {},
    "servo settling": {"servo": {"settle_sigma_counts": 0.0}},
    "camera blur": {"camera": {"blur_sigma_px": 0.0}},
    "camera pixel noise": {"camera": {"noise_sigma": 0.0}},
}


def _with(sc, off: dict):
    changes = {sec: replace(getattr(sc, sec), **vals) for sec, vals in off.items()}
    return replace(sc, **changes)


def stationary_rows(seeds: int, trials: int) -> list[str]:
    base = load("paper-stationary")
    out = ["| term off | single max (1 / 2) | single mean (1 / 2) | RMS mean (1 / 2) | "
           "collab. better (RMS) | position NEES |", "| --- | --- | --- | --- | --- | --- |"]
    for name, off in OFF.items():
        sums = []
        for seed in range(seeds):
            s = run_stationary(_with(base, off), seed=seed, trials=trials)["summary"]
            sums.append([*s["individual_single_max_m"], *s["individual_single_mean_m"],
                         *s["individual_mean_m"], s["collaborative_better_share"],
                         s["individual_nees_mean"]])
        m = np.mean(sums, axis=0)
        out.append(f"| {name} | {m[0]*1e3:.1f} / {m[1]*1e3:.1f} mm | {m[2]*1e3:.1f} / "
                   f"{m[3]*1e3:.1f} mm | {m[4]*1e3:.1f} / {m[5]*1e3:.1f} mm | {m[6]:.2f} | "
                   f"{m[7]:.2f} |")
    return out


def bearing_rows(samples: int) -> list[str]:
    out = ["| term off | sigma at 3 m | sigma at 7 m |", "| --- | --- | --- |"]
    original = unit_tables._scenario
    for name, off in BEARING_OFF.items():
        unit_tables._scenario = lambda d, n, seed, off=off: _with(original(d, n, seed), off)
        try:
            sig = [np.std(unit_tables.bearing_errors(d, samples, seed=7), ddof=1) for d in (3, 7)]
        finally:
            unit_tables._scenario = original
        out.append(f"| {name} | {sig[0]*1e3:.2f} mrad | {sig[1]*1e3:.2f} mrad |")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--trials", type=int, default=24)
    p.add_argument("--bearing-samples", type=int, default=60)
    args = p.parse_args()
    print("paper-stationary, oracle mode, mean over seeds 0.."
          f"{args.seeds - 1} (within 8.3 m; sensor 1 / sensor 2):\n")
    print("\n".join(stationary_rows(args.seeds, args.trials)))
    print(f"\nunit pipeline bearing noise ({args.bearing_samples} placements per distance):\n")
    print("\n".join(bearing_rows(args.bearing_samples)))


if __name__ == "__main__":
    main()
