"""``colloc characterize range|bearing``: measure a sensor's noise table (paper IV.C, Figs. 5-6).

For each known distance the landmark (bearing) or a flat panel (range) is placed — by the
operator on real hardware (prompted on stdin), by the simulator with ``--sim``, or read from a
recorded log with ``--replay LOG`` — and ``--samples`` readings are taken. The output is a
NoiseTable JSON (distance -> sigma, bias, sample count) and a PNG like Figs. 5-6.

Replay / record format: JSON lines, one reading each::

    {"distance_m": 3.0, "value": 2.9968}              # range reading in m, or bearing in rad
    {"distance_m": 3.0, "value": 0.0012, "true": 0.0}  # optional true value of the reading

``true`` defaults to ``distance_m`` for range and to 0 rad (landmark on the axis) for bearing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from colloc.base.errors import BusError, ConfigError, DeviceTimeout, MeasurementError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE, NoiseTable, table_from_samples

_SIM_BEARING_RAD = 0.05  # where the simulated landmark stands (off the axis, so bias shows)


class Progress:
    """A plain-text progress bar on a stream (stderr): no terminal control beyond '\\r'."""

    def __init__(self, label: str, total: int, stream=None, width: int = 30):
        self.label, self.total, self.width = label, max(1, total), width
        self.stream = sys.stderr if stream is None else stream
        self._shown = -1

    def update(self, done: int) -> None:
        filled = self.width * done // self.total
        if filled == self._shown and done < self.total:
            return
        self._shown = filled
        bar = "#" * filled + "." * (self.width - filled)
        end = "\n" if done >= self.total else ""
        self.stream.write(f"\r{self.label} [{bar}] {done}/{self.total}{end}")
        self.stream.flush()


def _parse_distances(text: str) -> list[float]:
    try:
        d = [float(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise ConfigError(f"--distances: not a comma-separated list of metres: {text!r}") from exc
    if not d or any(not math.isfinite(x) or x <= 0 for x in d) or any(
            b <= a for a, b in zip(d, d[1:], strict=False)):
        raise ConfigError(f"--distances must be positive and increasing, got {text!r}")
    return d


def _collect(label, n, read: Callable[[], float], *, stream) -> tuple[list[float], int]:
    """``n`` good readings from ``read`` (failed readings are counted and retried, bounded)."""
    bar, values, failures = Progress(label, n, stream), [], 0
    while len(values) < n:
        try:
            values.append(float(read()))
        except (MeasurementError, BusError, DeviceTimeout):
            failures += 1
            if failures > 10 * n + 100:
                raise MeasurementError(f"{label}: too many failed readings ({failures})") from None
        bar.update(len(values))
    return values, failures


def _sim_world(kind: str, d: float, seed: int, *, range_table, bearing_table):
    """A one-unit world: a wall (range: the flat panel) or a landmark (bearing) at ``d``."""
    from colloc.sim.oracle import OracleUnit
    from colloc.sim.rig import build_rigs
    from colloc.sim.scenario import parse
    from colloc.sim.sensors import SimClock
    from colloc.sim.world import World

    units = [{"id": 1, "top": "green", "bottom": "red",
              "trajectory": {"kind": "static", "pose": [0.0, 0.0, 0.0]}}]
    if kind == "range":
        area = {"x_m": [-1.0, d], "y_m": [-5.0, 5.0]}
    else:
        area = {"x_m": [-1.0, d + 5.0], "y_m": [-5.0 - d, 5.0 + d]}
        units.append({"id": 2, "top": "blue", "bottom": "yellow", "passive": True,
                      "trajectory": {"kind": "static", "pose": [
                          d * math.cos(_SIM_BEARING_RAD), d * math.sin(_SIM_BEARING_RAD), 0.0]}})
    sc = parse({"name": f"characterize-{kind}", "area": area, "unit": units},
               Path(f"<characterize {kind}>"))
    seed = seed * 1_000_003 + round(d * 1000)  # independent noise at every distance
    world, clock = World(sc, seed), SimClock()
    rig = build_rigs(world, clock, seed, cameras=False,
                     tables={1: (range_table, bearing_table)})[1]
    return world, clock, rig, OracleUnit(world, rig, [2] if kind == "bearing" else [], clock=clock,
                                         rng=np.random.default_rng([seed, int(d * 1000)]))


def _tracker_bearings(d, samples, *, seed, stream, particles):
    """Bearings of the rendered landmark through the unit's C tracker (encoder + pixel offset)."""
    from colloc.sim.rig import make_renderer
    from colloc.sim.sensors import SimCamera, SimMount
    from colloc.unit.loop import build_tracker

    world, clock, rig, _ = _sim_world("bearing", d, seed, range_table=PAPER_RANGE[1],
                                      bearing_table=PAPER_BEARING[1])
    k = make_renderer(world.scenario, seed).k
    cam = SimCamera(SimMount(world, 1, rig.servo, clock), make_renderer(world.scenario, seed),
                    rng=np.random.default_rng(seed))
    tracker = build_tracker([("blue", "yellow")], particles, backend="c", seed=seed)
    enc, _ = rig.servo.present_angle()
    for _ in range(30):  # let the particles find it
        tracker.step(cam.read().image_bgr)
        clock.advance(1 / 30)

    def read():
        det = tracker.step(cam.read().image_bgr)[0]
        clock.advance(1 / 30)
        if not det.detected:
            raise MeasurementError("landmark not detected")
        return enc + math.atan((k.cx_px - det.u) / k.fx_px)

    vals, misses = _collect(f"bearing {d:g} m (tracker)", samples, read, stream=stream)
    return np.array(vals), misses


def collect_sim(kind, distances, samples, *, seed=0, table: NoiseTable | None = None,
                stream=None, pipeline: str = "oracle",
                particles: int = 4096) -> dict[float, tuple[np.ndarray, float]]:
    """{distance: (readings, true value)} from the simulator following ``table``; for bearing
    with ``pipeline="tracker"``, the rendered frames through the real tracker instead (what the
    simulated unit actually achieves, to characterise the simulator itself)."""
    rt = table if (table is not None and kind == "range") else PAPER_RANGE[1]
    bt = table if (table is not None and kind == "bearing") else PAPER_BEARING[1]
    out = {}
    for d in distances:
        world, clock, rig, unit = _sim_world(kind, d, seed, range_table=rt, bearing_table=bt)
        if kind == "range":
            vals, _ = _collect(f"range {d:g} m", samples,
                               lambda lidar=rig.lidar: lidar.read().range_m, stream=stream)
            out[d] = (np.array(vals), d)
        elif pipeline == "tracker":
            vals, _ = _tracker_bearings(d, samples, seed=seed, stream=stream,
                                        particles=particles)
            out[d] = (vals, _SIM_BEARING_RAD)
        else:
            it = iter(unit.bearing_samples(2, samples))
            vals, _ = _collect(f"bearing {d:g} m", samples, lambda it=it: next(it),
                               stream=stream)
            out[d] = (np.array(vals), _SIM_BEARING_RAD)
    return out


def collect_replay(path, kind) -> dict[float, tuple[np.ndarray, float]]:
    """Group a JSON-lines log of {distance_m, value[, true]} by distance."""
    groups: dict[float, list[float]] = {}
    truth: dict[float, float] = {}
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read replay log: {exc}") from exc
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            d, v = float(rec["distance_m"]), float(rec["value"])
            t = float(rec.get("true", d if kind == "range" else 0.0))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{path}:{n}: not a {{distance_m, value}} record: {exc}") from exc
        if not (math.isfinite(d) and math.isfinite(v) and math.isfinite(t)) or d <= 0:
            raise ConfigError(f"{path}:{n}: non-finite or non-positive value in {line!r}")
        groups.setdefault(d, []).append(v)
        truth[d] = t
    if not groups:
        raise ConfigError(f"{path}: no readings")
    return {d: (np.array(groups[d]), truth[d]) for d in sorted(groups)}


def collect_hardware(kind, distances, samples, *, args, input_fn=input,
                     stream=None) -> dict[float, tuple[np.ndarray, float]]:
    """Prompt the operator for each distance and read the real sensor."""
    if kind == "range":
        from colloc.drivers.lidar_lite import LidarLite

        sensor = LidarLite.open(args.i2c_bus)

        def read():
            return sensor.read().range_m

        what = "a flat panel square to the beam"
    else:
        from colloc.drivers.camera import open_device
        from colloc.tracker import Tracker

        cam = open_device(args.camera)
        tracker = Tracker(pairs=[parse_pair_option(args.pair)], particles=args.particles,
                          backend="c")

        def read():
            det = tracker.step(cam.read().image_bgr)[0]
            if not det.detected:
                raise MeasurementError("landmark not detected")
            return math.atan((args.cx - det.u) / args.fx)

        what = "the landmark on the camera's axis"
    out = {}
    try:
        for d in distances:
            input_fn(f"place {what} at {d:g} m and press Enter ")
            vals, _ = _collect(f"{kind} {d:g} m", samples, read, stream=stream)
            out[d] = (np.array(vals), d if kind == "range" else 0.0)
    finally:
        (sensor if kind == "range" else cam).close()
    return out


def parse_pair_option(text: str) -> tuple[str, str]:
    """``--pair TOP/BOTTOM`` as every other command takes it (``TOP,BOTTOM`` still accepted)."""
    parts = text.replace(",", "/").split("/")
    if len(parts) != 2 or not all(p.strip() for p in parts):
        raise ConfigError(f"--pair {text!r}: expected TOP/BOTTOM, e.g. green/red")
    return parts[0].strip(), parts[1].strip()


def plot_table(table: NoiseTable, path, reference: NoiseTable | None = None) -> None:
    """Sigma against distance, as in Figs. 5 (range, mm) and 6 (bearing, degrees)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scale, unit = (1000.0, "mm") if table.kind == "range" else (180.0 / math.pi, "deg")
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(table.distance_m, table.sigma * scale, "o-", label=table.sensor or "measured")
    if reference is not None:
        ax.plot(reference.distance_m, reference.sigma * scale, "x--", label="reference table")
    ax.set_xlabel("distance (m)")
    ax.set_ylabel(f"standard deviation ({unit})")
    ax.set_title(f"{table.kind} measurements")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _record(path, kind, data) -> None:
    with open(path, "w") as f:
        for d, (vals, true) in data.items():
            for v in vals:
                f.write(json.dumps({"distance_m": d, "value": float(v), "true": true}) + "\n")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="colloc characterize", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=("range", "bearing"))
    p.add_argument("--distances", default="1,2,3,4,5,6,7,8,9,10", help="metres, comma-separated")
    p.add_argument("--samples", type=int, default=None,
                   help="readings per distance (default 1000 range, 200 bearing: the paper's)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="use the simulator")
    src.add_argument("--replay", metavar="LOG", help="JSON lines of {distance_m, value}")
    p.add_argument("--sim-table", metavar="JSON",
                   help="noise table the simulator follows (default: paper sensor 1)")
    p.add_argument("--pipeline", choices=("oracle", "tracker", "unit"), default="oracle",
                   help="--sim bearing: table noise (oracle), rendered frames + C tracker, or "
                   "the whole simulated unit re-placing the landmark "
                   "(colloc/experiments/unit_tables.py)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="noise table JSON to write")
    p.add_argument("--plot", help="PNG to write (default: OUT with .png)")
    p.add_argument("--record", metavar="LOG", help="also write every reading as JSON lines")
    p.add_argument("--sensor", default="", help="name stored in the table")
    p.add_argument("--i2c-bus", type=int, default=1, help="hardware range: I2C bus number")
    p.add_argument("--camera", default="0", help="hardware bearing: camera index or path")
    p.add_argument("--pair", default="green/red", help="hardware bearing: TOP/BOTTOM colours")
    p.add_argument("--fx", type=float, default=530.0, help="hardware bearing: focal length, px")
    p.add_argument("--cx", type=float, default=320.0, help="hardware bearing: principal x, px")
    p.add_argument("--particles", type=int, default=4096)
    args = p.parse_args(argv)
    samples = args.samples or (1000 if args.kind == "range" else 200)
    if samples < 2:
        raise ConfigError("--samples must be >= 2")
    distances = _parse_distances(args.distances)
    # checked before any measuring: on hardware the user has placed the landmark ten times
    for option, path in (("--out", args.out), ("--plot", args.plot), ("--record", args.record)):
        if path and not Path(path).resolve().parent.is_dir():
            raise ConfigError(f"{option} {path}: folder {Path(path).resolve().parent} "
                              "does not exist")
    if args.kind == "bearing" and not (args.sim or args.replay):
        parse_pair_option(args.pair)
    reference = None
    if args.replay:
        data = collect_replay(args.replay, args.kind)
        sensor = args.sensor or f"replay:{Path(args.replay).name}"
    elif args.sim:
        if args.sim_table:
            try:
                reference = NoiseTable.load(args.sim_table)
            except ValueError as exc:
                raise ConfigError(f"--sim-table: {exc}") from exc
            if reference.kind != args.kind:
                raise ConfigError(f"--sim-table {args.sim_table}: a {reference.kind} table, "
                                  f"not {args.kind}")
        else:
            reference = (PAPER_RANGE if args.kind == "range" else PAPER_BEARING)[1]
        if args.kind == "bearing" and args.pipeline == "unit":
            from colloc.experiments.unit_tables import collect_unit_bearings

            data = collect_unit_bearings(distances, samples, seed=args.seed,
                                         particles=args.particles)
        else:
            data = collect_sim(args.kind, distances, samples, seed=args.seed, table=reference,
                               pipeline=args.pipeline, particles=args.particles)
        sensor = args.sensor or {"oracle": f"sim:{reference.sensor}",
                                 "tracker": "sim:rendered+tracker",
                                 "unit": "sim:unit-pipeline"}[args.pipeline]
    else:
        if args.camera.isdigit():
            args.camera = int(args.camera)
        data = collect_hardware(args.kind, distances, samples, args=args)
        sensor = args.sensor or args.kind
    table = table_from_samples(args.kind, data, sensor)
    table.save(args.out)
    plot = args.plot or str(Path(args.out).with_suffix(".png"))
    plot_table(table, plot, reference)
    if args.record:
        _record(args.record, args.kind, data)
    print(json.dumps({"out": args.out, "plot": plot, "rows": table.to_dict()["rows"]}))
    return 0
