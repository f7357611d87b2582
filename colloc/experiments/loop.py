"""The stepped-time loop shared by every scenario runner, and the choice of measurement step.

A *measurer* is anything with ``step() -> list[Observation]`` and ``counters``: an OracleUnit
(detection from truth, fast) or a colloc.unit.runtime.UnitController (camera + tracker + servo +
lidar on the simulated sensors). ``make_units`` builds one per active unit.
"""

from __future__ import annotations

import numpy as np

from colloc.base import progress
from colloc.base.errors import ConfigError
from colloc.sim.oracle import OracleUnit
from colloc.sim.rig import build_rigs
from colloc.sim.sensors import SimClock
from colloc.sim.world import World

MEASURE_MODES = ("oracle", "unit")


def make_units(world: World, clock: SimClock, seed: int, *, mode: str = "oracle",
               targets: dict[int, list[int]] | None = None, samples: int | None = None,
               particles: int = 1024, tables=None):
    """{unit_id: measurer} for every non-passive unit; ``targets`` limits who measures whom."""
    if mode not in MEASURE_MODES:
        raise ConfigError(f"--measure must be one of {MEASURE_MODES}, got {mode!r}")
    sc = world.scenario
    samples = sc.lidar.samples if samples is None else samples
    rigs = build_rigs(world, clock, seed, cameras=(mode == "unit"), tables=tables)
    everyone = world.unit_ids
    units = {}
    for uid, rig in rigs.items():
        tg = [t for t in (targets or {}).get(uid, everyone) if t != uid]
        if mode == "oracle":
            units[uid] = OracleUnit(world, rig, tg, clock=clock, samples=samples,
                                    rng=np.random.default_rng([seed, uid, 0x0AC1E]))
        else:
            units[uid] = _controller(world, rig, targets=tg, clock=clock, seed=seed,
                                     particles=particles, samples=samples)
    return units, rigs


def _controller(world, rig, *, targets, clock, seed, particles, samples):
    """colloc.unit.runtime.UnitController on this rig: the C tracker over the rendered frames."""
    from colloc.unit.loop import UnitCalibration, UnitController, UnitDevices, build_tracker
    from colloc.unit.params import UnitParams

    sc = world.scenario
    peers = {t: (world.units[t].top, world.units[t].bottom) for t in targets}
    tracker = build_tracker(list(peers.values()), particles, backend="c",
                            seed=seed * 1000 + rig.unit_id)
    # height of the landmarks' colour transition above this camera: lets the unit check that a
    # detection sits on the image row a landmark at the measured range would
    transition_dz_m = sc.landmark.base_m + sc.landmark.height_m / 2 - sc.camera.height_m
    intrinsics = rig.intrinsics if rig.intrinsics is not None else rig.camera.intrinsics
    return UnitController(
        rig.unit_id, tracker, UnitDevices(rig.servo, rig.lidar, rig.camera, clock),
        targets=peers,
        calibration=UnitCalibration(intrinsics, rig.range_table, rig.bearing_table),
        params=UnitParams.of(landmark_radius_m=sc.landmark.radius_m, lidar_samples=samples,
                             transition_dz_m=transition_dz_m))


def run_ticks(units: dict, clock: SimClock, *, dt_s: float, until_s: float, on_obs=None,
              on_tick=None) -> int:
    """Step every unit once per tick of ``dt_s`` until the clock reaches ``until_s``.
    Calls ``on_obs(obs)`` for each observation and ``on_tick(t_s)`` after each tick; either
    may return True to stop early. Returns the number of ticks."""
    ticks = 0
    start_s = clock.now_s()
    while clock.now_s() < until_s - 1e-9:
        stop = False
        for uid in sorted(units):
            for obs in units[uid].step():
                if on_obs is not None and on_obs(obs):
                    stop = True
        clock.advance(dt_s)
        ticks += 1
        # a bar only under the colloc CLI on a TTY; a caller's progress.part maps it
        progress.update(clock.now_s() - start_s, until_s - start_s)
        if on_tick is not None and on_tick(clock.now_s()):
            stop = True
        if stop:
            break
    return ticks
