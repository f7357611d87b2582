"""The unit loop's parameters, each default written once, as a dataclass field.

One small parameter object per part of the loop (``colloc.unit.loop``): the target scheduler
(``SchedulerParams``), screening and the search sweep (``ScreenParams``, ``SearchParams``), aim
(``AimParams``), range validation (``RangeParams``), the encoder/bearing model
(``EncoderParams``) and the camera watch (``CameraParams``); ``UnitParams`` bundles one of each
and is what ``UnitController`` takes. ``ControlParams`` is the subset that ``unit.toml``
``[control]`` sets (colloc.unit.config reads it); its defaults are the parts' defaults, and
``UnitParams.of(**fields)`` sends each of its fields to the part it belongs to. No heavy
imports, so validating a unit.toml stays cheap."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace


@dataclass(frozen=True)
class SchedulerParams:
    """Which target to visit, and for how long (colloc.unit.targets)."""

    measurements_per_visit: int = 3
    max_attempts_per_visit: int = 30
    visit_timeout_s: float = 15.0
    retry_lost_after_s: float = 5.0  # a target given up on waits this long
    memory_s: float = 3.0  # how long a target's last bearing is remembered
    uncertainty_weight: float = 10.0  # how much the fused uncertainty hastens a visit
    opportunity_s: float = 2.0  # a target in view unmeasured this long is measured first


@dataclass(frozen=True)
class ScreenParams:
    """Which detections are believed (colloc.unit.acquire)."""

    max_bearing_jump_rad: float = 0.3
    max_bearing_rate_rad_s: float = 0.2
    reacquire_after_s: float = 0.5  # out of sight this long: no bound on where it reappears
    # A bearing is given up on for the rest of a visit once its ranges failed the size/row
    # checks this often: one failure is also what the true landmark gives now and then far away
    # (its transition row is a few pixels there, the tolerance 3 px), and ignoring it sent the
    # unit sweeping for seconds with the landmark in the middle of its view.
    rejections_to_ignore: int = 3


@dataclass(frozen=True)
class SearchParams:
    """How the servo looks for a target not in view (colloc.unit.acquire)."""

    sweep_step_rad: float = 0.5  # servo step while searching
    settle_frames: int = 6  # frames after a move before the image is trusted
    first_look_frames: int = 15  # frames to look at a fresh target before sweeping


@dataclass(frozen=True)
class AimParams:
    """When the target counts as centred (colloc.unit.aim)."""

    centre_tolerance_rad: float = 0.004  # aimed when the landmark is this close to the centre


@dataclass(frozen=True)
class RangeParams:
    """How a lidar reading becomes a range, and when it is refused (colloc.unit.ranging)."""

    landmark_radius_m: float = 0.053
    lidar_samples: int = 1  # readings averaged per measurement
    # height of the landmarks' colour transition above the camera's optical centre (m): with it
    # a range is kept only if the detection lies on the row a landmark at that range would
    transition_dz_m: float | None = None


@dataclass(frozen=True)
class EncoderParams:
    """The servo encoder as a bearing source (colloc.unit.encoder)."""

    dither_rad: float = 2 * math.pi / 4096  # about one encoder count; 0 turns dithering off
    history: int = 16  # encoder readings kept for interpolating to a frame's capture time


@dataclass(frozen=True)
class CameraParams:
    """Camera faults (colloc.unit.loop)."""

    frozen_limit: int = 5  # identical frames before the camera counts as frozen
    reopen_interval_s: float = 1.0  # at most one reopen of a failed camera this often


_SCH, _SCR, _SEA, _AIM, _CAM = (SchedulerParams, ScreenParams, SearchParams, AimParams,
                                CameraParams)


@dataclass(frozen=True)
class ControlParams:
    """``unit.toml`` ``[control]``: the parts' tunables a deployment sets (defaults theirs)."""

    centre_tolerance_rad: float = _AIM.centre_tolerance_rad
    sweep_step_rad: float = _SEA.sweep_step_rad
    settle_frames: int = _SEA.settle_frames
    first_look_frames: int = _SEA.first_look_frames
    measurements_per_visit: int = _SCH.measurements_per_visit
    max_attempts_per_visit: int = _SCH.max_attempts_per_visit
    visit_timeout_s: float = _SCH.visit_timeout_s
    retry_lost_after_s: float = _SCH.retry_lost_after_s
    memory_s: float = _SCH.memory_s
    frozen_limit: int = _CAM.frozen_limit
    max_bearing_jump_rad: float = _SCR.max_bearing_jump_rad
    max_bearing_rate_rad_s: float = _SCR.max_bearing_rate_rad_s


DEFAULT_CONTROL = ControlParams()


@dataclass(frozen=True)
class UnitParams:
    """Every part's parameters, one object each: what ``UnitController`` takes."""

    scheduler: SchedulerParams = SchedulerParams()
    screen: ScreenParams = ScreenParams()
    search: SearchParams = SearchParams()
    aim: AimParams = AimParams()
    ranging: RangeParams = RangeParams()
    encoder: EncoderParams = EncoderParams()
    camera: CameraParams = CameraParams()

    def __post_init__(self):
        r = self.ranging
        if r.landmark_radius_m < 0 or self.aim.centre_tolerance_rad <= 0 or r.lidar_samples < 1:
            raise ValueError("landmark_radius_m >= 0, centre_tolerance_rad > 0, "
                             "lidar_samples >= 1 required")

    @classmethod
    def of(cls, **settings) -> UnitParams:
        """The defaults with each keyword (a field of one part: ``lidar_samples=3``,
        ``**dataclasses.asdict(control)``) set in the part it belongs to; every field name is
        unique across the parts."""
        parts = {f.name: f.default for f in fields(cls)}
        changes: dict[str, dict] = {}
        for name, value in settings.items():
            owner = next((part for part, p in parts.items()
                          if name in {f.name for f in fields(p)}), None)
            if owner is None:
                raise TypeError(f"UnitParams.of() got an unexpected keyword {name!r}")
            changes.setdefault(owner, {})[name] = value
        return cls(**{part: replace(parts[part], **kw) for part, kw in changes.items()})


DEFAULT_UNIT = UnitParams()
