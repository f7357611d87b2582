"""Build each active unit's simulated hardware (servo, lidar, camera) for one scenario.

Each unit's hardware gets its own draw of the error budget's constant terms (docs/error-budget.md):
lidar bias and boresight, the intrinsics the unit believes. Its noise tables are then what a
characterisation of that hardware gives, as on the bench: the range table from a flat panel at
1-10 m (1000 readings each, paper IV.C), the bearing table from the unit pipeline's own
characterisation (``colloc/sim/tables/``, made by ``colloc characterize bearing --sim
--pipeline unit``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from colloc.base.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable
from colloc.sim.scenario import Scenario
from colloc.sim.sensors import SimCamera, SimClock, SimLidar, SimMount, SimServo
from colloc.sim.world import World

TABLE_DIR = Path(__file__).with_name("tables")
UNIT_BEARING_TABLE = TABLE_DIR / "unit-bearing.json"
PANEL_DISTANCES_M = tuple(float(d) for d in range(1, 11))
PANEL_SAMPLES = 1000


@dataclass
class SimRig:
    unit_id: int
    servo: SimServo
    lidar: SimLidar
    camera: SimCamera | None
    range_table: NoiseTable  # what the unit believes (characterised), not what the lidar does
    bearing_table: NoiseTable
    intrinsics: tuple[float, float, float, float] | None = None  # believed (fx, fy, cx, cy)
    bearing_offset_rad: float = 0.0  # constant bearing error from the believed principal point

    @property
    def counters(self) -> dict[str, int]:
        out = {f"servo_{k}": v for k, v in self.servo.counters.items()}
        out.update({f"lidar_{k}": v for k, v in self.lidar.counters.items()})
        if self.camera is not None:
            out.update({f"camera_{k}": v for k, v in self.camera.counters.items()})
        return out


def make_renderer(scenario: Scenario, seed: int):
    from colloc.sim.render import Renderer

    colours = {u.id: (u.top, u.bottom) for u in scenario.units}
    return Renderer(scenario.camera, scenario.landmark, colours, seed=seed)


@lru_cache(maxsize=1)
def unit_bearing_table() -> NoiseTable:
    """The simulated unit's bearing table as its own pipeline characterised it (falls back to
    the paper's Fig. 6 shape for sensor 1 where the file is missing)."""
    if UNIT_BEARING_TABLE.exists():
        return NoiseTable.load(UNIT_BEARING_TABLE)
    return PAPER_BEARING[1]


def characterise_range(lidar: SimLidar, seed: int,
                       distances_m=PANEL_DISTANCES_M, samples: int = PANEL_SAMPLES) -> NoiseTable:
    """Paper IV.C on a bench copy of ``lidar`` (same bias, own noise stream): ``samples``
    readings of a flat panel at each distance; sigma and bias per distance."""
    from colloc.base.noise import table_from_samples

    bench = SimLidar(lidar.mount, lidar.table, lidar.spec,
                     rng=np.random.default_rng([seed, lidar.unit_id, 0xBE7C4]), bias_m=lidar.bias_m)
    data = {d: (np.array([bench.noisy(d) for _ in range(samples)]), d) for d in distances_m}
    return table_from_samples("range", data, sensor=f"sim-unit-{lidar.unit_id}")


def _budget_draws(sc: Scenario, seed: int, uid: int) -> dict:
    """This unit's constant error terms (its own stream: the other draws stay as they were)."""
    rng = np.random.default_rng([seed, uid, 0xB0D6E7])
    return {"bias_m": float(rng.uniform(-1.0, 1.0)) * sc.lidar.bias_max_m,
            "boresight_rad": float(rng.standard_normal()) * sc.lidar.boresight_sigma_rad,
            "fx_scale": 1.0 + float(rng.standard_normal()) * sc.camera.fx_error_rel,
            "cx_error_px": float(rng.standard_normal()) * sc.camera.cx_error_px}


def build_rigs(world: World, clock: SimClock, seed: int, cameras: bool = True,
               tables: dict[int, tuple[NoiseTable, NoiseTable]] | None = None,
               renderer=None) -> dict[int, SimRig]:
    """One SimRig per non-passive unit. The lidar follows PAPER_RANGE[its ``sensor``] (Fig. 5)
    plus its own bias and the register's steps; the unit's tables are its characterisation.
    ``tables`` overrides {unit_id: (range, bearing)}: the lidar then follows that range table
    exactly (no bias, no steps) and the unit believes both tables."""
    sc = world.scenario
    rigs = {}
    if cameras and renderer is None:
        renderer = make_renderer(sc, seed)
    for u in sc.units:
        if u.passive:
            continue
        faults = tuple(f for f in sc.faults if f.unit == u.id)
        rng = np.random.default_rng([seed, u.id, 0xC0110C])
        servo = SimServo(clock, sc.servo, initial_rad=0.0, faults=faults,
                         rng=np.random.default_rng(rng.integers(2**63)))
        lidar_rng = np.random.default_rng(rng.integers(2**63))
        mount = SimMount(world, u.id, servo, clock)
        override = (tables or {}).get(u.id)
        k = renderer.k if renderer is not None else None
        if override is not None:
            rt, bt = override
            # a lidar that follows the given table: no register steps either
            lidar = SimLidar(mount, rt, replace(sc.lidar, resolution_m=0.0), rng=lidar_rng,
                             faults=faults)
            believed, offset = (None if k is None else (k.fx_px, k.fy_px, k.cx_px, k.cy_px)), 0.0
        else:
            draw = _budget_draws(sc, seed, u.id)
            focal = k.fx_px if k is not None else (
                sc.camera.width_px / 2 / math.tan(math.radians(sc.camera.hfov_deg) / 2))
            # A target centred on the believed principal point lies cx_error px off the true
            # one: the unit's bearings carry that constant (its pose calibration absorbs it).
            # The laser was aligned on what the image centre shows (paper IV.A), so it points
            # along that column, give or take the boresight residual.
            offset = math.atan2(draw["cx_error_px"], focal)
            lidar = SimLidar(mount, PAPER_RANGE[u.sensor], sc.lidar, rng=lidar_rng, faults=faults,
                             bias_m=draw["bias_m"], boresight_rad=draw["boresight_rad"] - offset)
            rt, bt = characterise_range(lidar, seed), unit_bearing_table()
            believed = None if k is None else (
                k.fx_px * draw["fx_scale"], k.fy_px * draw["fx_scale"],
                k.cx_px + draw["cx_error_px"], k.cy_px)
        camera = None
        if cameras:
            camera = SimCamera(mount, renderer, fps=sc.camera.fps,
                               rng=np.random.default_rng(rng.integers(2**63)), faults=faults)
        rigs[u.id] = SimRig(u.id, servo, lidar, camera, rt, bt, believed, offset)
    return rigs

