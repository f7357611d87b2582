"""Build each active unit's simulated hardware (servo, lidar, camera) for one scenario."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colloc.fusion.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable
from colloc.sim.scenario import Scenario
from colloc.sim.sensors import SimCamera, SimClock, SimLidar, SimServo
from colloc.sim.world import World


@dataclass
class SimRig:
    unit_id: int
    servo: SimServo
    lidar: SimLidar
    camera: SimCamera | None
    range_table: NoiseTable
    bearing_table: NoiseTable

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
    return Renderer(scenario.camera, scenario.landmark, colours, seed)


def build_rigs(world: World, clock: SimClock, seed: int, cameras: bool = True,
               tables: dict[int, tuple[NoiseTable, NoiseTable]] | None = None,
               renderer=None) -> dict[int, SimRig]:
    """One SimRig per non-passive unit. ``tables`` overrides {unit_id: (range, bearing)};
    otherwise each unit follows PAPER_RANGE/PAPER_BEARING[its ``sensor``]."""
    sc = world.scenario
    rigs = {}
    if cameras and renderer is None:
        renderer = make_renderer(sc, seed)
    for u in sc.units:
        if u.passive:
            continue
        faults = tuple(f for f in sc.faults if f.unit == u.id)
        rng = np.random.default_rng([seed, u.id, 0xC0110C])
        servo = SimServo(clock, sc.servo, 0.0, faults, np.random.default_rng(rng.integers(2**63)))
        rt, bt = (tables or {}).get(u.id, (PAPER_RANGE[u.sensor], PAPER_BEARING[u.sensor]))
        lidar = SimLidar(world, u.id, servo, clock, rt, sc.lidar,
                         np.random.default_rng(rng.integers(2**63)), faults)
        camera = None
        if cameras:
            camera = SimCamera(world, u.id, servo, clock, renderer, sc.camera.fps,
                               np.random.default_rng(rng.integers(2**63)), faults)
        rigs[u.id] = SimRig(u.id, servo, lidar, camera, rt, bt)
    return rigs
