"""The unit loop's control parameters, written once: ``unit.toml`` ``[control]`` reads into this
dataclass (colloc.unit.config) and ``UnitController`` takes its fields as keywords, their
defaults taken from here. No heavy imports, so validating a unit.toml stays cheap."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ControlParams:
    centre_tolerance_rad: float = 0.004  # aimed when the landmark is this close to the centre
    sweep_step_rad: float = 0.5  # servo step while searching
    settle_frames: int = 6  # frames after a move before the image is trusted
    first_look_frames: int = 15  # frames to look at a fresh target before sweeping
    measurements_per_visit: int = 3
    max_attempts_per_visit: int = 30
    visit_timeout_s: float = 15.0
    retry_lost_after_s: float = 5.0
    memory_s: float = 3.0  # how long a target's last bearing is remembered
    frozen_limit: int = 5  # identical frames before the camera counts as frozen
    max_bearing_jump_rad: float = 0.3
    max_bearing_rate_rad_s: float = 0.2


DEFAULT_CONTROL = ControlParams()
