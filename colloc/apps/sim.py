"""``colloc sim SCENARIO``: run a whole scenario in-process in stepped sim time.

Units measure (``--measure oracle``: the aim-and-measure cycle with detection from truth, fast;
``--measure unit``: colloc.unit.runtime.UnitController with the tracker on rendered frames), fusion
estimates (eq. 3-9, eq. 10-12, FusionEngine), and the estimates are compared with the world's
truth. ``--json`` prints one JSON object; ``--plots DIR`` writes PNGs after Figs. 7-10.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from colloc.base.errors import ConfigError
from colloc.experiments.loop import MEASURE_MODES
from colloc.sim import scenario as scenario_mod


def _parser():
    p = argparse.ArgumentParser(prog="colloc sim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", help=f"a name ({', '.join(scenario_mod.available())}) or a path")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures there")
    p.add_argument("--units", type=int, help="swarm: keep the first N units")
    p.add_argument("--duration", type=float, help="sim seconds (track, swarm)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--measure", choices=MEASURE_MODES, default="oracle")
    p.add_argument("--trials", type=int, help="placements per position (stationary, intercal)")
    p.add_argument("--samples", type=int, help="lidar/bearing readings per observation")
    p.add_argument("--particles", type=int, default=4096, help="--measure unit: per target")
    p.add_argument("--mavlink-out", metavar="URL",
                   help="stream the estimates as MAVLink (udpout:HOST:PORT, tcp:HOST:PORT), "
                        "paced on the wall clock (an autopilot runs in real time)")
    p.add_argument("--fast", action="store_true",
                   help="--mavlink-out: as fast as the simulation runs (sim time, not paced)")
    p.add_argument("--autopilot-type", choices=("generic", "ardupilot", "px4"),
                   default="generic", help="--mavlink-out: the pose profile (docs/autopilot.md)")
    return p


PLOTTED = ("stationary", "track", "swarm")  # the kinds colloc.experiments.plots draws


def _positive(name, value):
    if value is not None and value <= 0:
        raise ConfigError(f"--{name} must be > 0, got {value}")


def run(args) -> dict:
    sc = scenario_mod.load(args.scenario)
    kind = sc.evaluation.kind
    for name in ("units", "duration", "trials", "samples", "particles"):
        _positive(name, getattr(args, name))
    if args.units is not None and kind != "swarm":
        raise ConfigError(f"--units applies to swarm scenarios, not {kind!r}")
    if args.mavlink_out and kind not in ("swarm", "track"):
        raise ConfigError(f"--mavlink-out streams moving units' poses (track, swarm), not {kind!r}")
    if args.plots and Path(args.plots).exists() and not Path(args.plots).is_dir():
        raise ConfigError(f"--plots {args.plots}: exists and is not a folder")
    if args.plots and kind not in PLOTTED:  # said before the run, not silently after it
        raise ConfigError(f"--plots: {kind!r} scenarios have no figures (plotted: "
                          f"{', '.join(PLOTTED)}); its numbers are in the output")
    common = {"seed": args.seed, "mode": args.measure, "particles": args.particles}
    out = None
    try:
        if kind == "stationary":
            from colloc.experiments.stationary import run_stationary

            result = run_stationary(sc, trials=args.trials, samples=args.samples, **common)
        elif kind == "intercal":
            from colloc.experiments.intercal import run_intercal

            result = run_intercal(sc, trials=args.trials, samples=args.samples, **common)
        else:
            from colloc.experiments import dynamic

            if args.mavlink_out:
                from colloc.transport.pose_out import PoseOutConfig
                from colloc.transport.sim_out import open_sim_out

                ids = [u.id for u in dynamic.select_units(sc, args.units).units if not u.anchor]
                out = open_sim_out(args.mavlink_out, ids,
                                   PoseOutConfig(autopilot_type=args.autopilot_type),
                                   realtime=not args.fast)
            if kind == "track":
                result = dynamic.run_track(sc, duration_s=args.duration, pose_out=out, **common)
            else:
                options = dynamic.SwarmOptions(units_n=args.units, duration_s=args.duration,
                                               **common)
                result = dynamic.run_swarm(sc, options, pose_out=out)
    finally:
        if out is not None:
            out.close()
    if args.plots:
        from colloc.experiments import plots

        draw = {"stationary": plots.stationary, "track": plots.track,
                "swarm": plots.swarm}.get(kind)
        result["plots"] = draw(result, args.plots) if draw else []
    return result


def _text(result: dict) -> str:
    lines = [f"scenario {result['scenario']} (seed {result['seed']}, measure {result['mode']})"]
    for key, value in result["summary"].items():
        lines.append(f"  {key}: {json.dumps(value)}")
    for path in result.get("plots", []):
        lines.append(f"  plot: {path}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    result = run(args)
    if args.json:
        result.pop("track", None)  # thousands of points: the plots show them
        json.dump(result, sys.stdout, default=str)
        sys.stdout.write("\n")
    else:
        print(_text(result))
    return 0
