"""The simulated unit's bearing table, characterised through its own pipeline (paper IV.C, Fig. 6).

On the bench a landmark stands at known distances and the unit's bearings to it are collected;
here the whole simulated unit does it: rendered camera (blur, pixel noise, the believed
intrinsics), C tracker, servo (settling error, encoder steps), the unit's silhouette centring.
At each distance the landmark is re-placed at ``samples`` random bearings (so the servo moves
and the landmark's sub-pixel position changes between samples, as re-placing it by hand does),
and the first observation of each placement is compared with the true bearing. sigma is the
standard deviation of the errors, bias their mean (the unit's constant offset: on hardware it
is unknown and the pose calibration absorbs it; the unit does not subtract it).

``colloc characterize bearing --sim --pipeline unit --out colloc/sim/tables/unit-bearing.json``
writes the table ``colloc.sim.rig`` gives every simulated unit.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from colloc.base import progress
from colloc.base.types import wrap_angle
from colloc.experiments.loop import make_units, run_ticks
from colloc.sim.scenario import parse
from colloc.sim.sensors import SimClock
from colloc.sim.world import World

# placements within +-0.12 rad of the axis: in view, and each jump (<= 0.24 rad) inside the
# unit's plausibility bound for a target it measured moments ago
SPREAD_RAD = 0.12
DWELL_S = 1.5


def _scenario(distance_m: float, samples: int, seed: int):
    rng = np.random.default_rng([seed, round(distance_m * 1000), 0xBEA7])
    bearings = rng.uniform(-SPREAD_RAD, SPREAD_RAD, samples)
    positions = [[distance_m * math.cos(b), distance_m * math.sin(b)] for b in bearings]
    reach = distance_m + 4.0
    return parse({
        "name": f"unit-bearing-{distance_m:g}m",
        "area": {"x_m": [-2.0, reach], "y_m": [-reach, reach]},
        "unit": [
            {"id": 1, "top": "green", "bottom": "red",
             "trajectory": {"kind": "static", "pose": [0.0, 0.0, 0.0]}},
            {"id": 2, "top": "blue", "bottom": "yellow", "passive": True,
             "trajectory": {"kind": "stations", "dwell_s": DWELL_S, "positions": positions}},
        ],
    }, Path(f"<unit bearing {distance_m:g} m>"))


def bearing_errors(distance_m: float, samples: int, *, seed: int = 0, particles: int = 4096,
                   rigs_out: dict | None = None) -> np.ndarray:
    """Bearing errors (rad, measured - true) of the first observation at each of ``samples``
    placements at ``distance_m``; placements the unit did not measure within the dwell are
    left out (so the result may be shorter)."""
    sc = _scenario(distance_m, samples, seed)
    world, clock = World(sc, seed), SimClock(stepped=True)
    units, rigs = make_units(world, clock, seed, mode="unit", targets={1: [2]},
                             particles=particles)
    if rigs_out is not None:
        rigs_out.update(rigs)
    errors = []
    for k in range(samples):
        t0 = k * DWELL_S
        clock.advance(max(0.0, t0 + 1e-3 - clock.now_s()))
        got = []

        def on_obs(obs, got=got):
            if not got:
                _, truth = world.truth(1, 2, obs.t_capture_us / 1e6)
                got.append(wrap_angle(obs.bearing_rad - truth))
            return True

        with progress.part(k, samples):
            run_ticks(units, clock, dt_s=1.0 / sc.camera.fps, until_s=t0 + DWELL_S,
                      on_obs=on_obs)
        errors.extend(got)
    return np.array(errors)


def collect_unit_bearings(distances_m, samples: int, *, seed: int = 0,
                          particles: int = 4096) -> dict[float, tuple[np.ndarray, float]]:
    """{distance: (bearing errors, 0.0)}, the form ``table_from_samples`` reads: sigma is the
    errors' spread, bias their mean."""
    rows = {}
    for d in distances_m:
        e = bearing_errors(float(d), samples, seed=seed, particles=particles)
        if e.size < 2:
            raise RuntimeError(f"the simulated unit measured fewer than 2 placements at {d:g} m")
        rows[float(d)] = (e, 0.0)
    return rows
