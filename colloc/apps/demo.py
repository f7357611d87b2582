"""``colloc demo``: the main job on its embedded default — a simulated swarm over signed MAVLink.

Every unit of the demo world (colloc/apps/demo_swarm.toml: two anchors, two moving robots) runs as
its own ``colloc-unit --sim`` process: it renders its camera, tracks the others' landmarks with the
C tracker, aims its simulated servo and lidar, and publishes signed observations over loopback UDP.
A ``colloc-hub`` process fuses them and streams each robot's pose (ODOMETRY, 30 Hz, signed) to a
simulated autopilot — this process, a pymavlink endpoint that drops anything unsigned. At the end
it compares every received pose with the world's truth and prints a table (position and heading
error, output rate, latency) and writes plots to the output folder."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colloc.base.errors import CollocError
from colloc.base.types import wrap_angle
from colloc.sim.sensors import EPOCH_ENV

DEMO_SCENARIO = Path(__file__).with_name("demo_swarm.toml")
AUTOPILOT_SYSTEM_ID = 250
WARMUP_S = 8.0  # first fixes come once every unit has searched and measured its peers
# a pose whose yaw sigma is below this claims a heading (above it the heading is not yet known:
# the engine sends yaw 0 with a variance near pi^2, which an autopilot must not use)
HEADING_CLAIMED_RAD = math.radians(45.0)


# What the hub and the units import. The parent imports it once before they start: a setup with
# `pip install --no-compile` leaves bytecode to the first import, and five processes compiling
# the same modules at once on a small machine start seconds late.
WARM_IMPORTS = ("colloc.hub.node", "colloc.fusion.engine", "colloc.unit.runtime",
                "colloc.unit.loop",
                "colloc.sim.render", "colloc.sim.sensors", "colloc.sim.world",
                "colloc.tracker.facade", "colloc.tracker.native", "skimage.io")


def _warm_imports() -> None:
    for name in WARM_IMPORTS:
        importlib.import_module(name)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class PoseSample:
    t_rx_us: int
    time_usec: int
    north_m: float
    east_m: float
    yaw_rad: float
    cov_ne: np.ndarray  # 2x2 over (north, east)
    yaw_sigma_rad: float
    quality: int
    reset_counter: int


@dataclass
class SinkStats:
    poses: dict[int, list[PoseSample]] = field(default_factory=dict)
    heartbeats: dict[int, int] = field(default_factory=dict)
    unsigned_or_bad: int = 0


class AutopilotSink(threading.Thread):
    """The simulated autopilot: receives every robot's ODOMETRY, verifying MAVLink 2 signatures."""

    def __init__(self, port: int, key: bytes):
        super().__init__(daemon=True)
        from pymavlink import mavutil

        # MAVLink 2 from the start: a mavutil link that begins as MAVLink 1 builds a new parser
        # on the first v2 frame and forgets the signing key (then it accepts anything)
        os.environ["MAVLINK20"] = "1"
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common",
                                               source_system=AUTOPILOT_SYSTEM_ID)
        self.conn.setup_signing(key, sign_outgoing=False)  # unsigned input is now rejected
        self.stats = SinkStats()
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind, sysid = msg.get_type(), msg.get_srcSystem()
            if kind == "ODOMETRY":
                self.stats.poses.setdefault(sysid, []).append(_pose_sample(msg))
            elif kind == "HEARTBEAT":
                self.stats.heartbeats[sysid] = self.stats.heartbeats.get(sysid, 0) + 1
            elif kind == "BAD_DATA":  # unsigned or wrongly signed (pymavlink: Invalid signature)
                self.stats.unsigned_or_bad += 1

    def stop(self) -> SinkStats:
        self._halt.set()
        self.join(timeout=2.0)
        self.conn.close()
        return self.stats


def _pose_sample(msg) -> PoseSample:
    w, x, y, z = msg.q
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    c = msg.pose_covariance  # upper triangle of the 6x6 over (x, y, z, roll, pitch, yaw)
    known = math.isfinite(c[0])
    cov = np.array([[c[0], c[1]], [c[1], c[6]]]) if known else np.full((2, 2), np.nan)
    yaw_sigma = math.sqrt(max(c[20], 0.0)) if known else math.inf
    return PoseSample(time.time_ns() // 1000, int(msg.time_usec), float(msg.x), float(msg.y),
                      yaw, cov, yaw_sigma, int(msg.quality), int(msg.reset_counter))


class Forger(threading.Thread):
    """An attacker on the loopback network: it spoofs robot 3, sending unsigned and wrongly
    signed ODOMETRY (a pose 50 m off) to the autopilot and observations to the hub. Signing must
    drop every one of them; the report counts what was sent."""

    SPOOFED_ID = 3

    def __init__(self, hub_port: int, ap_port: int, rate_hz: float = 5.0):
        super().__init__(daemon=True)
        from colloc.mavlink import dialect
        from colloc.mavlink.signing import setup_signing

        mod = dialect.load()
        self._plain = mod.MAVLink(None, srcSystem=self.SPOOFED_ID, srcComponent=191)
        self._forged = mod.MAVLink(None, srcSystem=self.SPOOFED_ID, srcComponent=191)
        setup_signing(self._forged, bytes(range(32)), link_id=1)  # not the swarm's key
        self._targets = (("127.0.0.1", hub_port), ("127.0.0.1", ap_port))
        self._period_s = 1.0 / rate_hz
        self.sent = {"hub": 0, "autopilot": 0}
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._halt = threading.Event()

    def _frames(self):
        from colloc.base.types import Observation
        from colloc.mavlink.codec import observation_message
        from colloc.transport.bus import pack

        now_us = time.time_ns() // 1000
        obs = Observation(self.SPOOFED_ID, 1, now_us, 7.5, 0.3, 1e-4, 1e-6)
        for mav in (self._plain, self._forged):
            odo = mav.odometry_encode(now_us, 1, 8, 50.0, 50.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                      0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 21, [0.0] * 21,
                                      0, 0, 100)
            yield "hub", pack(mav, observation_message(mav, obs))
            yield "autopilot", pack(mav, odo)

    def run(self) -> None:
        address = dict(zip(("hub", "autopilot"), self._targets, strict=True))
        while not self._halt.wait(self._period_s):
            for dest, frame in self._frames():
                self._sock.sendto(frame, address[dest])
                self.sent[dest] += 1

    def stop(self) -> dict[str, int]:
        """Stop (also when never started); returns the packets sent, per destination."""
        self._halt.set()
        if self.is_alive():
            self.join(timeout=2.0)
        self._sock.close()
        return dict(self.sent)


def _hub_bus_counters(hub_log: Path) -> str:
    """The hub's last 'bus:' status line (accepted / unsigned / bad_sig / replayed / malformed)."""
    lines = [ln for ln in hub_log.read_text().splitlines() if ln.startswith("bus:")]
    return lines[-1] if lines else "bus: (no status line)"


def _swarm_toml(scn, key_path: Path, *, hub_port: int, ap_port: int, tlog: Path) -> str:
    from colloc.sim.world import World

    world = World(scn, 0)
    lines = ["[swarm]", f'key_file = "{key_path}"', f'listen = "udpin:127.0.0.1:{hub_port}"',
             f'tlog = "{tlog}"', "status_period_s = 5.0", "",
             # every unit publishes its robot's wheel odometry (COLLOC_ODOMETRY, 20 Hz)
             "[fusion]", 'motion = "odometry"', ""]
    for u in scn.units:
        lines += ["[[unit]]", f"id = {u.id}", f'autopilot = "udpout:127.0.0.1:{ap_port}"',
                  "rate_hz = 30.0", 'messages = ["odometry"]', "sign_autopilot = true", ""]
    for u in scn.units:
        if u.anchor:
            p = world.pose(u.id, 0.0)
            lines += ["[[anchor]]", f"id = {u.id}", f"x_m = {p.x_m}", f"y_m = {p.y_m}",
                      f"phi_rad = {p.phi_rad}", "sigma_xy_m = 0.01", "sigma_phi_rad = 0.005", ""]
    return "\n".join(lines)


def _observation_latency_ms(tlog: Path) -> np.ndarray:
    """Capture-to-hub latency of every observation the hub received, from its tlog stamps."""
    from colloc.mavlink import codec
    from colloc.mavlink.tlog import read_tlog

    out = []
    if not tlog.exists():
        return np.array([])
    for t_us, frame in read_tlog(tlog):
        try:
            msg = codec.decode(frame)
        except CollocError:
            continue
        if msg is not None and msg.get_type() == "COLLOC_OBSERVATION":
            out.append((t_us - msg.t_capture_us) / 1000.0)
    return np.array(out)


def analyse(stats: SinkStats, scn, *, epoch_us: int, seed: int, tlog: Path) -> dict:
    """Per robot: errors of every tracked pose received against the truth at its timestamp."""
    from colloc.sim.world import World

    world = World(scn, seed)
    latency = _observation_latency_ms(tlog)
    report = {"robots": {}, "rejected_at_autopilot": stats.unsigned_or_bad,
              "observation_latency_ms": _percentiles(latency)}
    for u in scn.units:
        samples = stats.poses.get(u.id, [])
        rows = []
        for s in samples:
            t_s = (s.time_usec - epoch_us) / 1e6
            if s.quality < 0 or t_s < WARMUP_S:
                continue
            truth = world.pose(u.id, t_s)
            # NED: north = y, east = x, yaw_ned = pi/2 - phi
            err_ne = np.array([s.north_m - truth.y_m, s.east_m - truth.x_m])
            err_yaw = abs(wrap_angle(s.yaw_rad - (math.pi / 2 - truth.phi_rad)))
            rows.append((t_s, float(np.hypot(*err_ne)), err_yaw, s, err_ne))
        span_s = ((samples[-1].t_rx_us - samples[0].t_rx_us) / 1e6) if len(samples) > 1 else 0.0
        errs = np.array([r[1] for r in rows])
        claimed = [r for r in rows if r[3].yaw_sigma_rad < HEADING_CLAIMED_RAD]
        yaws = np.array([r[2] for r in claimed])
        yaw_sigmas = np.array([r[3].yaw_sigma_rad for r in claimed])
        report["robots"][u.id] = {
            "anchor": bool(u.anchor),
            "messages": len(samples),
            "tracked": len(rows),
            "tracked_share": len(rows) / max(1, sum(
                1 for s in samples if (s.time_usec - epoch_us) / 1e6 >= WARMUP_S)),
            "rate_hz": (len(samples) - 1) / span_s if span_s > 0 else 0.0,
            "heartbeats": stats.heartbeats.get(u.id, 0),
            "position_error_m": _percentiles(errs),
            "heading_error_rad": _percentiles(yaws),
            "heading_claimed_share": len(claimed) / max(1, len(rows)),
            "yaw_sigma_rad": _percentiles(yaw_sigmas),
            # consistency of the reported covariance: ~95% inside the 95% region when honest
            "yaw_in_95": float(np.mean(yaws <= 1.96 * yaw_sigmas)) if claimed else None,
            "position_in_95": float(np.mean([_in_95(r[4], r[3].cov_ne) for r in rows]))
            if rows else None,
            "resets": max((s.reset_counter for s in samples), default=0),
            "_rows": rows,
        }
    return report


def _in_95(err_ne: np.ndarray, cov_ne: np.ndarray) -> bool:
    """Inside the 95% ellipse of the reported covariance (chi-square, 2 dof: 5.991)."""
    if not np.all(np.isfinite(cov_ne)):
        return False
    try:
        return float(err_ne @ np.linalg.solve(cov_ne, err_ne)) <= 5.991
    except np.linalg.LinAlgError:
        return False


def _percentiles(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"count": 0, "median": None, "p95": None, "p99": None, "max": None}
    return {"count": int(x.size), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())}


def _fmt(value, scale=1.0, digits=3) -> str:
    return "-" if value is None else f"{value * scale:.{digits}f}"


def _share(x) -> str:
    return "-" if x is None else f"{x:.0%}"


def print_table(report: dict, out=sys.stdout) -> None:
    head = (f"{'robot':>5} {'role':<7} {'poses':>6} {'tracked':>7} {'pos err med':>11} "
            f"{'p95 [m]':>7} {'in95':>5} {'yaw known':>9} {'err med':>7} {'p95':>6} "
            f"{'sig med':>7} {'in95':>5} {'rate [Hz]':>9}")
    print(head, file=out)
    print("-" * len(head), file=out)
    for uid, r in report["robots"].items():
        pe, he, hs = r["position_error_m"], r["heading_error_rad"], r["yaw_sigma_rad"]
        deg = 180 / math.pi
        print(f"{uid:>5} {'anchor' if r['anchor'] else 'robot':<7} {r['messages']:>6} "
              f"{r['tracked_share']:>7.0%} {_fmt(pe['median']):>11} {_fmt(pe['p95']):>7} "
              f"{_share(r['position_in_95']):>5} {_share(r['heading_claimed_share']):>9} "
              f"{_fmt(he['median'], deg, 1):>7} "
              f"{_fmt(he['p95'], deg, 1):>6} {_fmt(hs['median'], deg, 1):>7} "
              f"{_share(r['yaw_in_95']):>5} {r['rate_hz']:>9.1f}", file=out)
    print("tracked: share of the poses after the warm-up that the hub marked valid (quality >= 0);"
          " yaw known: share of those whose yaw sigma is under 45 deg (yaw error, in degrees, over"
          " these); sig med: the sigma they report; in95: share of errors inside the reported "
          "covariance's 95% region (about 95% when the covariance is honest)", file=out)
    lat = report["observation_latency_ms"]
    print(f"capture-to-hub latency of {lat['count']} observations: median "
          f"{_fmt(lat['median'], digits=1)} ms, p99 {_fmt(lat['p99'], digits=1)} ms", file=out)
    for uid, code in report.get("dead_units", {}).items():
        print(f"unit {uid}: DEAD (its process exited with {code}); the rows above show what "
              f"the hub made without it", file=out)
    sent = report.get("forged_sent", {})
    print(f"spoofing robot {Forger.SPOOFED_ID}: unsigned or wrongly signed packets sent to the "
          f"autopilot {sent.get('autopilot', 0)}, dropped there {report['rejected_at_autopilot']};"
          f" sent to the hub {sent.get('hub', 0)}, hub {report.get('hub_bus', '-')}", file=out)


def write_plots(report: dict, scn, *, seed: int, epoch_us: int, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    from colloc.sim.world import World

    world = World(scn, seed)
    fig, ax = plt.subplots(figsize=(8, 6.5))
    fig2, (ax_e, ax_y) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    unknown_drawn = False
    for k, (uid, r) in enumerate(report["robots"].items()):
        colour = colours[k % len(colours)]
        rows = r["_rows"]
        ts = np.linspace(0.0, max([row[0] for row in rows], default=1.0), 400)
        truth = np.array([[world.pose(uid, t).x_m, world.pose(uid, t).y_m] for t in ts])
        label = f"unit {uid}" + (" (anchor)" if r["anchor"] else "")
        ax.plot(truth[:, 0], truth[:, 1], "-", color=colour, lw=1, alpha=0.6,
                label=f"{label} truth")
        if not rows:
            continue
        est = np.array([[row[3].east_m, row[3].north_m] for row in rows])
        ax.plot(est[:, 0], est[:, 1], ".", color=colour, ms=2, label=f"{label} estimate")
        for row in rows[:: max(1, len(rows) // 12)]:
            s = row[3]
            cov_en = s.cov_ne[::-1, ::-1]  # (north, east) -> (east, north)
            if not np.all(np.isfinite(cov_en)):
                continue
            vals, vecs = np.linalg.eigh(cov_en)
            angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
            w, h = 2 * 2.0 * np.sqrt(np.maximum(vals[::-1], 0))  # 2-sigma ellipse
            ax.add_patch(Ellipse((s.east_m, s.north_m), w, h, angle=angle, fill=False,
                                 color=colour, lw=0.8))
        t = np.array([row[0] for row in rows])
        ax_e.plot(t, [row[1] for row in rows], ".", ms=2, color=colour, label=label)
        # a pose whose yaw sigma says "unknown" has a meaningless yaw error: drawn apart, not as
        # a heading error (the table counts only the claimed ones)
        known = np.array([row[3].yaw_sigma_rad < HEADING_CLAIMED_RAD for row in rows])
        yaw_deg = np.degrees([row[2] for row in rows])
        ax_y.plot(t[known], yaw_deg[known], ".", ms=2, color=colour)
        if (~known).any():
            ax_y.plot(t[~known], yaw_deg[~known], "x", ms=3, color="0.6",
                      label="yaw unknown (sigma > 45 deg)" if not unknown_drawn else None)
            unknown_drawn = True
    ax.set(xlabel="x (east) [m]", ylabel="y (north) [m]", aspect="equal",
           title="colloc demo: truth, fused poses and 2-sigma covariance ellipses")
    ax.legend(fontsize=7, loc="best")
    ax_e.set(ylabel="position error [m]", title="error of the poses received by the autopilot")
    ax_y.set(xlabel="world time [s]", ylabel="heading error [deg]")
    ax_e.legend(fontsize=7)
    if unknown_drawn:
        ax_y.legend(fontsize=7)
    paths = [out_dir / "map.png", out_dir / "error_over_time.png"]
    fig.savefig(paths[0], dpi=110, bbox_inches="tight")
    fig2.savefig(paths[1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    plt.close(fig2)
    return paths


def _stop(proc: subprocess.Popen, wait_s: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _mark_dead(scn, unit_procs, *, dead_units: dict, out_dir: Path, log) -> None:
    """The hub goes on without a unit, and so does the report (the unit marked dead)."""
    for u, p in zip(scn.units, unit_procs, strict=True):
        if p.poll() not in (None, 0) and u.id not in dead_units:
            dead_units[u.id] = p.returncode
            print(f"  unit {u.id} exited with {p.returncode}: marked dead (see "
                  f"{out_dir / f'unit{u.id}.log'})", file=log, flush=True)


def run(duration_s: float, out_dir: Path, *, seed: int, particles: int, scenario_path: Path,
        log=sys.stdout, hub_args: tuple[str, ...] = (), extra_env: dict | None = None) -> dict:
    from colloc.mavlink.keys import generate_key
    from colloc.sim import scenario as scenario_mod

    scn = scenario_mod.load(scenario_path)
    _warm_imports()
    out_dir.mkdir(parents=True, exist_ok=True)
    key_path = out_dir / "swarm.key"
    key = generate_key(key_path, overwrite=True)
    hub_port, ap_port = _free_udp_port(), _free_udp_port()
    tlog = out_dir / "hub.tlog"
    for old in out_dir.glob("hub*.tlog*"):  # a fresh demo: the hub would start hub-1.tlog
        old.unlink()
    swarm_path = out_dir / "swarm.toml"
    swarm_path.write_text(_swarm_toml(scn, key_path, hub_port=hub_port, ap_port=ap_port,
                                      tlog=tlog))
    sink = AutopilotSink(ap_port, key)
    sink.start()
    forger = Forger(hub_port, ap_port)
    epoch_us = time.time_ns() // 1000 + 2_000_000  # world time 0, once every process is up
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{EPOCH_ENV: str(epoch_us)},
               **(extra_env or {}))
    procs = []
    dead_units: dict[int, int] = {}
    with open(out_dir / "hub.log", "w") as hub_log:
        hub = subprocess.Popen([sys.executable, "-m", "colloc.apps.hub",
                                "--config", str(swarm_path),
                                "--duration", str(duration_s + 6.0), *hub_args],
                               stdout=hub_log, stderr=subprocess.STDOUT, env=env)
        procs.append(hub)
        for u in scn.units:
            unit_log = open(out_dir / f"unit{u.id}.log", "w")  # noqa: SIM115 - closed below
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "colloc.unit.runtime", "--sim", str(scenario_path), "--id",
                 str(u.id), "--seed", str(seed), "--endpoint", f"udpout:127.0.0.1:{hub_port}",
                 "--key", str(key_path), "--duration",
                 str(duration_s + 2.0), "--particles", str(particles), "--status-every", "10"],
                stdout=unit_log, stderr=subprocess.STDOUT, env=env))
            unit_log.close()
        try:
            end = time.monotonic() + duration_s + 2.0
            # the attack starts once the hub streams poses (so it listens): every packet counts
            while not sink.stats.poses and time.monotonic() < end:
                time.sleep(0.05)
            forger.start()
            while time.monotonic() < end:
                time.sleep(min(10.0, max(0.0, end - time.monotonic())))
                counts = {uid: len(v) for uid, v in sorted(sink.stats.poses.items())}
                print(f"  t={(time.time_ns() // 1000 - epoch_us) / 1e6:5.1f} s  poses received "
                      f"per robot: {counts}", file=log, flush=True)
                if hub.poll() not in (None, 0):
                    raise CollocError(f"the hub exited with {hub.returncode}: see "
                                      f"{out_dir / 'hub.log'}")
                _mark_dead(scn, procs[1:], dead_units=dead_units, out_dir=out_dir, log=log)
            # also one that died last
            _mark_dead(scn, procs[1:], dead_units=dead_units, out_dir=out_dir, log=log)
        finally:
            forged_sent = forger.stop()
            for p in procs[1:]:
                _stop(p)
            time.sleep(1.0)  # the hub drains what is in flight
            _stop(hub)
    stats = sink.stop()
    report = analyse(stats, scn, epoch_us=epoch_us, seed=seed, tlog=tlog)
    report["forged_sent"] = forged_sent
    report["dead_units"] = {str(uid): code for uid, code in dead_units.items()}
    report["hub_bus"] = _hub_bus_counters(out_dir / "hub.log")
    report["plots"] = [str(p) for p in write_plots(report, scn, seed=seed, epoch_us=epoch_us,
                                                   out_dir=out_dir)]
    return report


def validate(args) -> Path:
    """Every argument checked before the first process starts; returns the output folder."""
    from colloc.base.errors import ConfigError
    from colloc.sim import scenario as scenario_mod

    if not (math.isfinite(args.duration) and args.duration > WARMUP_S):
        raise ConfigError(f"--duration must exceed the {WARMUP_S:.0f} s warm-up, "
                          f"got {args.duration}")
    if args.particles < 1:
        raise ConfigError(f"--particles must be >= 1, got {args.particles}")
    scn = scenario_mod.load(args.scenario)
    kind = scn.evaluation.kind
    if kind != "swarm":
        raise ConfigError(f"--scenario {args.scenario}: the demo runs swarm scenarios, not "
                          f"{kind!r}")
    if getattr(args, "ros2", False):
        from colloc.ros2.node import import_rclpy

        import_rclpy()  # the extra is there, or a ConfigError that says how to get it
    if getattr(args, "keep_view", False) and getattr(args, "view", None) is None:
        raise ConfigError("--keep-view keeps the live view up: it needs --view")
    if getattr(args, "view", None) is not None or getattr(args, "record", None):
        from colloc.view.live import import_rerun

        import_rerun()  # the extra is there, or a ConfigError that says how to get it
        if args.view is not None and not 1024 <= args.view < 65535:
            raise ConfigError(f"--view {args.view}: a port from 1024 to 65534 (data on PORT+1)")
        if args.record and not Path(args.record).resolve().parent.is_dir():
            raise ConfigError(f"--record {args.record}: folder "
                              f"{Path(args.record).resolve().parent} does not exist")
    out_dir = Path(args.out).resolve()
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {args.out}: exists and is not a folder")
    blocker = next((p for p in out_dir.parents if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        raise ConfigError(f"--out {args.out}: {blocker} is a file, not a folder")
    return out_dir


def _view_setup(args, log):
    """--view: this process serves the viewer and the hub sends to it (with the world's truth);
    --record: the hub saves the recording. Returns (hub arguments, environment, server)."""
    if args.view is None and not args.record:
        return (), None, None
    import uuid

    from colloc.sim import scenario as scenario_mod
    from colloc.view import live
    from colloc.view.unit_view import URL_ENV

    recording_id = str(uuid.uuid4())
    hub_args = ["--sim-truth", str(args.scenario), "--sim-seed", str(args.seed)]
    env = {live.RECORDING_ENV: recording_id}
    server = None
    if args.view is not None:
        cameras = [u.id for u in scenario_mod.load(args.scenario).units]
        server = live.serve(args.view, recording_id, out=log, cameras=cameras)
        hub_args += ["--view", server[1]]
        env[URL_ENV] = server[1]  # the units send their camera frames there
    if args.record:
        hub_args += ["--record", str(Path(args.record).resolve())]
    return tuple(hub_args), env, server


def main(argv: list[str]) -> int:
    if any(a == "--autopilot" or a.startswith("--autopilot=") for a in argv):
        from colloc.apps import autopilot_demo  # a robot as an ArduPilot SITL vehicle

        return autopilot_demo.main(argv)
    parser = argparse.ArgumentParser(prog="colloc demo", description=__doc__.splitlines()[0])
    parser.add_argument("--autopilot", choices=["ardupilot"],
                        help="instead: one robot as an ArduPilot Rover SITL vehicle driving a "
                             "square in GUIDED on colloc's pose (colloc.apps.autopilot_demo)")
    parser.add_argument("--duration", type=float, default=50.0, help="seconds of world time")
    parser.add_argument("--out", default="colloc-demo", help="folder for logs, tlog and plots")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--particles", type=int, default=2048, help="per target, per unit")
    parser.add_argument("--scenario", default=str(DEMO_SCENARIO), help="a swarm scenario file")
    parser.add_argument("--json", action="store_true",
                        help="print the report as one JSON document (all else on stderr)")
    parser.add_argument("--view", nargs="?", const=9090, type=int, metavar="PORT",
                        help="live view in the browser (pip install 'colloc[view]'): served on "
                             "PORT (default 9090; data on PORT+1), the URL printed")
    parser.add_argument("--record", metavar="FILE.rrd",
                        help="save the live view as a Rerun recording (`rerun FILE.rrd`)")
    parser.add_argument("--keep-view", action="store_true",
                        help="with --view: keep serving the map after the run until Ctrl-C or "
                             "SIGTERM (the default from a terminal; this also without one)")
    parser.add_argument("--ros2", action="store_true",
                        help="the hub also publishes to ROS 2 (pip install 'colloc[ros2]'; "
                             "docs/ros2.md): every robot's Odometry, markers, diagnostics")
    args = parser.parse_args(argv)
    out_dir = validate(args)
    # with --json stdout carries the JSON document only
    log = sys.stderr if args.json else sys.stdout
    hub_args, extra_env, server = _view_setup(args, log)
    if args.ros2:
        hub_args = (*hub_args, "--ros2")
    print(f"colloc demo: {Path(args.scenario).name}, each unit a colloc-unit --sim process, "
          f"signed MAVLink on loopback, {args.duration:.0f} s; output in {out_dir}", file=log,
          flush=True)
    report = run(args.duration, out_dir, seed=args.seed, particles=args.particles,
                 scenario_path=Path(args.scenario), log=log, hub_args=hub_args,
                 extra_env=extra_env)
    robots = {uid: {k: v for k, v in r.items() if not k.startswith("_")}
              for uid, r in report["robots"].items()}
    (out_dir / "report.json").write_text(json.dumps({**report, "robots": robots}, indent=1))
    if args.json:
        print(json.dumps({**report, "robots": robots}))
    else:
        print_table(report)
        print(f"plots: {', '.join(report['plots'])}; report: {out_dir / 'report.json'}")
    if server is not None and (args.keep_view or sys.stdin.isatty()):  # someone is watching
        _keep_serving(server[2], log)
    return 0


def _interrupt(_signum, _frame):
    raise KeyboardInterrupt


def _keep_serving(url: str, log) -> None:
    """Keep the live view's servers up (the data logged stays for late viewers) until Ctrl-C or
    SIGTERM."""
    print(f"live view still at {url} -- Ctrl-C to quit", file=log, flush=True)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
