"""Scenario files: a small TOML description of a simulated world, its sensors and its evaluation.

``load("paper-stationary")`` reads ``colloc/sim/scenarios/paper-stationary.toml``; ``load(path)``
reads any file. Every error is a ConfigError naming the file, the line and the key
(colloc.base.config's reader). Layout::

    name = "swarm"
    duration_s = 120.0
    [area]      x_m = [xmin, xmax], y_m = [ymin, ymax]   # walls: the lidar's background
    [camera]    width_px, height_px, hfov_deg, fps, height_m, background = ["astronaut", ...]
    [landmark]  radius_m = 0.053, height_m = 0.2, base_m = 0.25
    [lidar]     divergence_rad, full_return_width_m, max_range_m, samples
    [servo]     max_speed_rad_s, counts_per_rev
    [[unit]]    id, top, bottom, sensor (1|2), anchor, passive, trajectory = {kind = ..., ...}
    [[fault]]   kind, unit, rate | t_s = [start, end]
    [evaluation] kind = "stationary" | "track" | "intercal" | "swarm", and that kind's keys
                 (EVALUATION_KEYS): target, trials, reliable_m, survey_marks_m
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

from colloc.base.config import Source, Style, Table, read_fields, read_file
from colloc.base.errors import ConfigError

SCENARIO_DIR = Path(__file__).with_name("scenarios")
TRAJECTORY_KINDS = ("static", "zigzag", "waypoints", "scripted", "stations", "external")
FAULT_KINDS = ("lidar_bus_error", "lidar_no_signal", "servo_timeout", "camera_freeze",
               "unit_absent")
EVALUATION_KINDS = ("stationary", "track", "intercal", "swarm")
# the keys each kind of [evaluation] reads besides ``kind`` (any other is refused)
EVALUATION_KEYS = {"stationary": ("target", "trials", "reliable_m", "survey_marks_m"),
                   "track": ("target", "survey_marks_m"),
                   "intercal": ("target", "trials"),
                   "swarm": ()}
# Marks in front of two units at the hall's end (x along the hall): spread in range and
# bearing (all within both cameras' view), so the survey's fit is well conditioned, and kept
# apart from the scored grid
DEFAULT_SURVEY_MARKS_M = ((2.2, 0.0), (2.5, 1.6), (3.5, 0.6), (4.5, -0.4), (5.0, 2.0),
                          (6.5, 0.6))


@dataclass(frozen=True)
class CameraSpec:
    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = 62.2
    fps: float = 30.0
    height_m: float = 0.20  # optical centre above the ground
    background: tuple[str, ...] = ("astronaut", "coffee", "chelsea", "rocket")
    noise_sigma: float = 3.0  # pixel noise, grey levels
    lighting_amplitude: float = 0.15  # relative brightness swing over lighting_period_s
    lighting_period_s: float = 40.0
    # Error budget (docs/error-budget.md). Blur: defocus and the lens' spread on a low-cost USB
    # camera, about a pixel wide (assumed; the paper's See3CAM has no published MTF).
    blur_sigma_px: float = 0.6
    # Intrinsics calibration error, drawn once per unit: what the unit believes differs from the
    # lens it has. A checkerboard calibration typically leaves ~0.5 % on the focal length and
    # 1-2 px on the principal point (assumed typical OpenCV results, not a datasheet figure).
    fx_error_rel: float = 0.005
    cx_error_px: float = 1.5


@dataclass(frozen=True)
class LandmarkSpec:
    radius_m: float = 0.053
    height_m: float = 0.20
    base_m: float = 0.25  # bottom of the lower colour above the ground
    body_radius_m: float = 0.10  # the unit's dark body below the landmark (occludes too)
    # A landmark "manually placed at known positions" (paper VI.A) sits a few mm off the mark:
    # the scored truth is the mark, the landmark is here (per axis, per placement)
    placement_sigma_m: float = 0.003


@dataclass(frozen=True)
class LidarSpec:
    divergence_rad: float = 0.008
    # Width of the cylinder (106 mm) that returns a usable echo: its grazing edges reflect away
    # from the receiver. 75 mm puts the onset of background leakage at 8.3 m (the paper's)
    # for a beam aimed within half an encoder count (0.77 mrad), 9.4 m for a perfect aim.
    full_return_width_m: float = 0.075
    max_range_m: float = 40.0
    height_m: float = 0.30  # beam height: through the landmark
    samples: int = 10  # readings averaged per observation (eq. 1-2)
    # LIDAR-Lite v3 datasheet: the distance register counts whole centimetres ("resolution
    # +/-1 cm"), and the accuracy is +/-2.5 cm beyond 1 m: each unit gets a constant bias drawn
    # uniformly in +/- bias_max_m (its characterisation measures it, as on the bench)
    resolution_m: float = 0.01
    bias_max_m: float = 0.025
    # laser axis vs camera axis: "mechanically aligned" (paper IV.A) to about half a mrad
    # (assumed: 0.1 mm over a 20 cm bracket); per unit, constant
    boresight_sigma_rad: float = 0.0005


@dataclass(frozen=True)
class ServoSpec:
    max_speed_rad_s: float = 3.0  # XL430 no-load ~ 57 rpm at 11.1 V
    counts_per_rev: int = 4096  # XL430 e-Manual: 0-4095 per revolution
    # the position loop stops within about a count of the goal (P-only default gains leave a
    # small steady-state error; assumed 0.5 count sigma); the encoder then reads it quantised
    settle_sigma_counts: float = 0.5


@dataclass(frozen=True)
class UnitSpec:
    id: int
    top: str
    bottom: str
    trajectory: dict
    sensor: int = 1  # which PAPER_RANGE / PAPER_BEARING table its sensors follow
    anchor: bool = False  # pose known to fusion
    passive: bool = False  # a landmark only (no camera, lidar or servo)


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    unit: int
    rate: float = 0.0
    t_s: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class EvaluationSpec:
    """``[evaluation]``: which runner scores the scenario, and its settings. A kind reads only
    its own keys (EVALUATION_KEYS); the others keep these defaults."""

    kind: str = "swarm"  # one of EVALUATION_KINDS
    # the unit measured (stationary, track) or whose pose is found (intercal): a [[unit]] id
    target: int = 0
    # stationary: observations per unit at each position; intercal: repetitions
    trials: int = 16
    reliable_m: float = 8.3  # stationary: the summary's "within" range (the paper's 8.3 m)
    # stationary, track: where the target stands while the observers survey their own poses
    survey_marks_m: tuple[tuple[float, float], ...] = DEFAULT_SURVEY_MARKS_M


@dataclass(frozen=True)
class Scenario:
    name: str
    path: Path
    duration_s: float
    area_x_m: tuple[float, float]
    area_y_m: tuple[float, float]
    camera: CameraSpec
    landmark: LandmarkSpec
    lidar: LidarSpec
    servo: ServoSpec
    units: tuple[UnitSpec, ...]
    faults: tuple[FaultSpec, ...] = ()
    evaluation: EvaluationSpec = field(default_factory=EvaluationSpec)
    description: str = ""

    def unit(self, unit_id: int) -> UnitSpec:
        for u in self.units:
            if u.id == unit_id:
                return u
        raise ConfigError(f"{self.path}: no [[unit]] with id = {unit_id}")


def available() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _resolve(name_or_path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    cand = SCENARIO_DIR / f"{name_or_path}.toml"
    if not cand.exists():
        raise ConfigError(
            f"unknown scenario {name_or_path!r}: not a file, and not one of {available()}")
    return cand


# scenario files name a key by its dotted path: key 'unit[0].trajectory.kind': ...
STYLE = Style(
    where=lambda t, k, m: f"key '{t + '.' if t else ''}{k}': {m}",
    unknown=lambda t, k, known: f"key '{t + '.' if t else ''}{k}': unknown key "
                                f"(allowed: {known})",
)


def _positive(v):
    return None if v > 0 else "must be > 0"


def _span(v):
    if len(v) != 2 or not all(isinstance(a, (int, float)) for a in v) or not v[0] < v[1]:
        return "must be [low, high] with low < high"
    return None


def _nonneg(v):
    return None if v >= 0 else "must be >= 0"


_MAY_BE_ZERO = {"noise_sigma", "lighting_amplitude", "base_m", "height_m", "blur_sigma_px",
                "fx_error_rel", "cx_error_px", "placement_sigma_m", "resolution_m", "bias_max_m",
                "boresight_sigma_rad", "settle_sigma_counts"}


def _spec(reader: Table, cls):
    """A sensor spec dataclass: every number > 0 (or >= 0 where zero means "none")."""
    rules = {f.name: (_nonneg if f.name in _MAY_BE_ZERO else _positive, "")
             for f in dataclasses.fields(cls) if f.type in ("int", "float")}
    return cls(**read_fields(reader, cls, rules))


def _check_trajectory(r: Table) -> dict:
    kind = r.get("kind", str, check=lambda k: None if k in TRAJECTORY_KINDS
                 else f"must be one of {TRAJECTORY_KINDS}")
    t = dict(r.data)

    def pose3(v):
        return None if len(v) == 3 else "must be [x_m, y_m, phi_rad]"

    if kind == "static":
        r.get("pose", tuple, check=pose3)
        r.only({"kind", "pose"})
    elif kind == "external":  # fed live by World.set_pose; ``pose`` until the first sample
        r.get("pose", tuple, check=pose3)
        r.only({"kind", "pose"})
    elif kind == "zigzag":
        r.get("start", tuple, check=lambda v: None if len(v) == 2 else "must be [x_m, y_m]")
        r.get("end", tuple, check=lambda v: None if len(v) == 2 else "must be [x_m, y_m]")
        r.get("legs", int, 4, _positive)
        r.get("speed_mps", float, 0.1, _positive)
        r.only({"kind", "start", "end", "legs", "speed_mps"})
    elif kind == "waypoints":
        r.get("speed_mps", float, 0.2, _positive)
        r.get("turn_rate_rad_s", float, 1.0, _positive)
        r.get("pause_s", float, 0.0)
        r.get("margin_m", float, 0.5)
        r.get("start", tuple, None, pose3)
        r.only({"kind", "speed_mps", "turn_rate_rad_s", "pause_s", "margin_m", "start"})
    elif kind == "scripted":
        keys = r.get("keyframes", tuple, check=lambda v: None if len(v) >= 1 and all(
            isinstance(k, list) and len(k) == 4 for k in v) else
            "must be a non-empty array of [t_s, x_m, y_m, phi_rad]")
        if any(b[0] <= a[0] for a, b in zip(keys, keys[1:], strict=False)):
            raise r.error("keyframes", "times must be strictly increasing")
        r.only({"kind", "keyframes"})
    elif kind == "stations":
        pts = r.get("positions", tuple, check=lambda v: None if len(v) >= 1 and all(
            isinstance(p, list) and len(p) in (2, 3) for p in v) else
            "must be a non-empty array of [x_m, y_m] or [x_m, y_m, phi_rad]")
        r.get("dwell_s", float, 2.0, _positive)
        # optional per-station dwell (e.g. longer at survey marks); default dwell_s for all
        r.get("dwells_s", tuple, None, lambda v: None if len(v) == len(pts) and all(
            isinstance(x, (int, float)) and x > 0 for x in v) else
            "must hold one positive dwell per position")
        t["positions"] = pts
        r.only({"kind", "positions", "dwell_s", "dwells_s"})
    return t


def _stations_grid(r: Table) -> dict:
    """Expand ``grid = {x_m = [lo, hi, n], y_m = [lo, hi, n]}`` into explicit positions."""
    table = dict(r.data)
    if "grid" in table:
        g = r.sub("grid")
        xs, ys = (g.get(k, tuple, check=lambda v: None if len(v) == 3 and v[2] >= 1
                        else "must be [low, high, count]") for k in ("x_m", "y_m"))
        g.only({"x_m", "y_m"})
        import numpy as np

        table["positions"] = [[float(x), float(y)] for y in np.linspace(*ys[:2], int(ys[2]))
                              for x in np.linspace(*xs[:2], int(xs[2]))]
        del table["grid"]
    return table


def _parse_unit(r: Table) -> UnitSpec:
    uid = r.get("id", int, check=lambda v: None if v >= 0 else "must be >= 0")
    top, bottom = r.get("top", str), r.get("bottom", str)
    if top == bottom:
        raise r.error("bottom", "must differ from top (the pair identifies the unit)")
    traj_r = r.sub("trajectory")
    traj_r = Table(traj_r.source, _stations_grid(traj_r), traj_r.path)
    traj = _check_trajectory(traj_r)
    r.only({"id", "top", "bottom", "trajectory", "sensor", "anchor", "passive"})
    return UnitSpec(id=uid, top=top, bottom=bottom, trajectory=traj,
                    sensor=r.get("sensor", int, 1, lambda v: None if v in (1, 2)
                                 else "must be 1 or 2 (PAPER tables)"),
                    anchor=r.get("anchor", bool, False), passive=r.get("passive", bool, False))


def _parse_fault(r: Table, unit_ids) -> FaultSpec:
    kind = r.get("kind", str, check=lambda k: None if k in FAULT_KINDS
                 else f"must be one of {FAULT_KINDS}")
    unit = r.get("unit", int, check=lambda u: None if u in unit_ids else "no such unit id")
    rate = r.get("rate", float, 0.0, lambda v: None if 0 <= v <= 1 else "must be in [0, 1]")
    t_s = r.get("t_s", tuple, (0.0, 0.0), lambda v: None if len(v) == 2 and v[0] <= v[1]
                else "must be [start_s, end_s]")
    r.only({"kind", "unit", "rate", "t_s"})
    return FaultSpec(kind=kind, unit=unit, rate=rate, t_s=(float(t_s[0]), float(t_s[1])))


def _marks(v):
    def point(m):
        return isinstance(m, (list, tuple)) and len(m) == 2 and all(
            isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a)
            for a in m)

    return None if len(v) >= 3 and all(point(m) for m in v) else "must be >= 3 [x_m, y_m] pairs"


def _parse_evaluation(r: Table, unit_ids) -> EvaluationSpec:
    """``[evaluation]``: its kind, then only that kind's keys, each checked."""
    kind = r.get("kind", str, "swarm", lambda k: None if k in EVALUATION_KINDS
                 else f"must be one of {EVALUATION_KINDS}")
    keys = EVALUATION_KEYS[kind]
    r.only({"kind", *keys})
    rules = {"trials": (_positive, ""), "reliable_m": (_positive, ""),
             "survey_marks_m": (_marks, "")}
    values = read_fields(r, EvaluationSpec, rules,
                         skip=[f.name for f in dataclasses.fields(EvaluationSpec)
                               if f.name not in keys])
    if "target" in keys and values["target"] not in unit_ids:
        raise r.error("target", f"must be a [[unit]] id (one of {sorted(unit_ids)}), got "
                                f"{values['target']!r}")
    if "survey_marks_m" in keys:
        values["survey_marks_m"] = tuple((float(m[0]), float(m[1]))
                                         for m in values["survey_marks_m"])
    return EvaluationSpec(kind=kind, **values)


def parse(data: dict, path: Path, text: str | None = None) -> Scenario:
    """Build a Scenario from a parsed TOML dict (``path`` names it in errors, ``text``, the
    file's text, lets them name the line)."""
    r = Table(Source(Path(path), text, STYLE), data)
    r.only({"name", "description", "duration_s", "area", "camera", "landmark", "lidar",
            "servo", "unit", "fault", "evaluation"})
    area = r.sub("area")
    area.only({"x_m", "y_m"})
    ax, ay = area.get("x_m", tuple, check=_span), area.get("y_m", tuple, check=_span)
    camera = _spec(r.sub("camera"), CameraSpec)
    landmark = _spec(r.sub("landmark"), LandmarkSpec)
    lidar = _spec(r.sub("lidar"), LidarSpec)
    servo = _spec(r.sub("servo"), ServoSpec)
    r.get("unit", list, check=lambda v: None if v else "need at least one [[unit]]")
    units = tuple(_parse_unit(u) for u in r.array("unit"))
    ids = [u.id for u in units]
    if len(set(ids)) != len(ids):
        raise r.error("unit", f"unit ids must be unique, got {ids}")
    pairs = [(u.top, u.bottom) for u in units]
    if len(set(pairs)) != len(pairs):
        raise r.error("unit", "colour pairs (top, bottom) must be unique")
    faults = tuple(_parse_fault(f, set(ids)) for f in r.array("fault"))
    evaluation = _parse_evaluation(r.sub("evaluation"), set(ids))
    return Scenario(
        name=r.get("name", str, Path(path).stem), path=Path(path),
        duration_s=r.get("duration_s", float, 60.0, _positive),
        area_x_m=(float(ax[0]), float(ax[1])), area_y_m=(float(ay[0]), float(ay[1])),
        camera=camera, landmark=landmark, lidar=lidar, servo=servo, units=units,
        faults=faults, evaluation=evaluation, description=r.get("description", str, ""))


def load(name_or_path) -> Scenario:
    """Load a scenario by name (``colloc/sim/scenarios/NAME.toml``) or path."""
    path = _resolve(name_or_path)
    data, text = read_file(path, "scenario")
    return parse(data, path, text)
