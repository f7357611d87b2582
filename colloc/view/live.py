"""The live view: the swarm in the browser through Rerun (``pip install 'colloc[view]'``).

``colloc-hub --view`` serves Rerun's web viewer on a local port (the data on the next port) and
prints the URL; ``colloc demo --view`` serves it from the demo and its hub sends there, adding
the simulator's truth. ``--record FILE.rrd`` saves the same stream (``rerun FILE.rrd`` opens it).

What is drawn, on the timeline ``time`` (the hub's clock, UNIX seconds):

- ``map/world/anchors``: the anchors' landmarks (static); ``map/world`` is flipped so that y
  points up, as on the matplotlib maps;
- ``map/world/robots/<id>/fused``: each robot's fused position, heading arrow and 2-sigma
  ellipse;
- ``map/world/robots/<id>/truth`` and ``.../truth_path``: its true pose and track, and
  ``map/world/area`` the hall (simulation only);
- ``map/world/rays``: the observations of the last moment, from observer along its measured
  bearing for its measured range;
- ``error/<id>/position_m`` and ``sigma/<id>/position_m`` (and ``.../heading_deg``) over time;
- ``events``: fault counters that went up, units that stopped or came back, robots lost;
- ``camera/<id>``: each unit's frames with the tracker's detections and particles, when the units
  send them (colloc.view.unit_view; the demo's units do).
"""

from __future__ import annotations

import math
import os
import sys
import time
import uuid
from urllib.parse import quote, unquote

import numpy as np

from colloc.base.errors import ConfigError

APP_ID = "colloc"
RECORDING_ENV = "COLLOC_VIEW_RECORDING"  # one recording shared by the demo and its hub
PERIOD_S = 0.1  # 10 Hz is plenty for eyes; the hub's loop must not pay for more
RAY_KEEP_S = 0.5
ELLIPSE_POINTS = 48
# unit colours (RGB): anchors grey, robots from a fixed list so a robot keeps its colour
ANCHOR_RGB = (90, 90, 90)
ROBOT_RGB = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
             (70, 240, 240), (240, 50, 230), (210, 245, 60))


def robot_rgb(index: int) -> tuple[int, int, int]:
    return ROBOT_RGB[index % len(ROBOT_RGB)]


def import_rerun():
    try:
        import rerun
    except ImportError as exc:
        raise ConfigError(f"the live view needs rerun-sdk: pip install 'colloc[view]' -- {exc}"
                          ) from None
    return rerun


def viewer_url(web_port: int, grpc_url: str) -> str:
    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"


def served_grpc_url(viewer: str) -> str:
    """The gRPC URL a ``viewer_url`` points the web viewer at (its path is Rerun's own:
    /proxy up to 0.46, /relay since 0.47)."""
    return unquote(viewer.split("?url=", 1)[1])


def serve(web_port: int, recording_id: str, out=sys.stderr, cameras=()):
    """Rerun's gRPC server (on ``web_port + 1``) and web viewer (on ``web_port``) in this
    process. Returns (recording stream, gRPC URL other processes send to, viewer URL)."""
    rr = import_rerun()
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    try:
        # the server keeps what was logged for viewers that connect later; bounded, since a
        # hub runs for hours (oldest data dropped first)
        serve_relay = getattr(rr, "serve_relay", None) or rr.serve_grpc  # renamed in 0.47
        grpc_url = serve_relay(grpc_port=web_port + 1, recording=rec,
                               default_blueprint=blueprint(cameras),
                               server_memory_limit="256MiB")
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
    except Exception as exc:  # rerun raises plain exceptions for a port in use
        raise ConfigError(f"--view {web_port}: cannot serve the viewer there "
                          f"({type(exc).__name__}: {exc})") from None
    url = viewer_url(web_port, grpc_url)
    print(f"live view: {url}", file=out, flush=True)
    return rec, grpc_url, url


def blueprint(cameras=()):
    """The layout: the map beside error, sigma and events; below, one view per unit camera
    (``cameras``: unit ids whose frames come, see colloc.view.unit_view)."""
    import rerun.blueprint as rrb

    top = rrb.Horizontal(
        rrb.Spatial2DView(origin="/map", name="map"),
        rrb.Vertical(rrb.TimeSeriesView(origin="/error", name="error"),
                     rrb.TimeSeriesView(origin="/sigma", name="reported sigma"),
                     rrb.TextLogView(origin="/events", name="events")),
        column_shares=[3, 2])
    if not cameras:
        return rrb.Blueprint(top, collapse_panels=True)
    row = rrb.Horizontal(*[rrb.Spatial2DView(origin=f"/camera/{uid}", name=f"unit {uid} camera")
                           for uid in cameras])
    return rrb.Blueprint(rrb.Vertical(top, row, row_shares=[3, 1]), collapse_panels=True)


def ellipse_points(x: float, y: float, cov_xy, k_sigma: float = 2.0) -> np.ndarray:
    """The k-sigma ellipse of a 2x2 covariance around (x, y), as a closed polyline."""
    vals, vecs = np.linalg.eigh(np.asarray(cov_xy, dtype=float))
    radii = k_sigma * np.sqrt(np.maximum(vals, 0.0))
    a = np.linspace(0.0, 2 * math.pi, ELLIPSE_POINTS)
    circle = np.stack([np.cos(a) * radii[0], np.sin(a) * radii[1]])
    return (vecs @ circle).T + [x, y]


class SimTruth:
    """True poses from a scenario, on the simulator's clock (the demo's epoch)."""

    def __init__(self, scenario: str, seed: int, epoch_us: int):
        from colloc.sim import scenario as scenario_mod
        from colloc.sim.world import World

        self.scenario = scenario_mod.load(scenario)
        self.world = World(self.scenario, seed)
        self.epoch_us = epoch_us

    def path(self, uid: int, points: int = 400) -> np.ndarray:
        """The unit's true track over the scenario's duration."""
        ts = np.linspace(0.0, self.scenario.duration_s, points)
        return np.array([[p.x_m, p.y_m] for p in (self.world.pose(uid, t) for t in ts)])

    def pose(self, uid: int, t_us: int):
        t_s = (t_us - self.epoch_us) / 1e6
        if t_s < 0:
            return None
        return self.world.pose(uid, t_s)


class LiveView:
    """Streams what ``hub`` fuses to a Rerun recording; call :meth:`poll` after each step."""

    def __init__(self, hub, rec, truth: SimTruth | None = None, out=sys.stderr,
                 clock=time.monotonic):
        self.rr = import_rerun()
        self.hub, self.rec, self.truth, self._out = hub, rec, truth, out
        self._clock = clock
        self._next = clock()
        self._rays: list[tuple[int, object]] = []
        anchors = hub.cfg.anchors
        self.robots = [uid for uid in hub.cfg.unit_ids if uid not in anchors]
        self._colour = {uid: robot_rgb(k) for k, uid in enumerate(self.robots)}
        self._status_seen: dict[int, tuple] = {}
        self._valid: dict[int, bool] = {}
        self.frames = 0
        rr = self.rr
        # a scale, not a matrix: the 2D view drops a mat3x3 of negative determinant
        rr.log("map/world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True, recording=rec)
        if anchors:
            xy = [[a.pose.x_m, a.pose.y_m] for a in anchors.values()]
            rr.log("map/world/anchors", rr.Points2D(xy, radii=0.1, colors=[ANCHOR_RGB] * len(xy),
                                                    labels=[f"anchor {u}" for u in anchors]),
                   static=True, recording=rec)
        if truth is not None:
            (x0, x1), (y0, y1) = truth.scenario.area_x_m, truth.scenario.area_y_m
            rr.log("map/world/area", rr.LineStrips2D([[[x0, y0], [x1, y0], [x1, y1], [x0, y1],
                                                        [x0, y0]]], colors=[ANCHOR_RGB],
                                                      radii=0.02), static=True, recording=rec)
            for uid in self.robots:
                rr.log(f"map/world/robots/{uid}/truth_path",
                       rr.LineStrips2D([truth.path(uid)], colors=[self._colour[uid]],
                                       radii=0.006), static=True, recording=rec)
        for uid in self.robots:
            for tree in ("error", "sigma"):
                rr.log(f"{tree}/{uid}", rr.SeriesLines(colors=[self._colour[uid]],
                                                       names=[f"robot {uid}"]),
                       static=True, recording=rec)

    @classmethod
    def from_args(cls, hub, args, out=sys.stderr) -> LiveView:
        """``--view PORT|URL``, ``--record FILE.rrd``, ``--sim-truth SCENARIO``."""
        rr = import_rerun()
        recording_id = os.environ.get(RECORDING_ENV) or str(uuid.uuid4())
        sinks = []
        target = args.view
        if target and target.isdigit():
            rec, grpc_url, _ = serve(int(target), recording_id, out)
        else:
            rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
            if target:
                if not target.startswith(("rerun+http://", "rerun://", "rerun+https://")):
                    raise ConfigError(f"--view {target!r}: a port number or a Rerun URL "
                                      "(as a Rerun server prints it: rerun+http://HOST:PORT/...)")
                sinks.append(rr.GrpcSink(target))
        if args.record:
            from pathlib import Path

            folder = Path(args.record).resolve().parent
            if not folder.is_dir():
                raise ConfigError(f"--record {args.record}: folder {folder} does not exist")
            sinks.append(rr.FileSink(args.record))
        if target and target.isdigit() and sinks:
            sinks.insert(0, rr.GrpcSink(grpc_url))  # serving and recording: both get it all
        if sinks:
            # sending to another's server (the demo's): its layout stands, ours would replace it
            layout = None if target and not target.isdigit() else blueprint()
            rr.set_sinks(*sinks, default_blueprint=layout, recording=rec)
        truth = None
        if getattr(args, "sim_truth", None):
            from colloc.sim.sensors import EPOCH_ENV

            epoch = os.environ.get(EPOCH_ENV)
            if not epoch:
                raise ConfigError(f"--sim-truth needs the simulation's epoch in ${EPOCH_ENV} "
                                  "(the demo sets it)")
            truth = SimTruth(args.sim_truth, args.sim_seed, int(epoch))
        return cls(hub, rec, truth, out=out)

    # ----------------------------------------------------------------------------------------
    def poll(self) -> None:
        for item in getattr(self.hub.listener, "arrivals", []):
            if hasattr(item, "range_m"):
                self._rays.append((item.t_capture_us, item))
        now = self._clock()
        if now < self._next:
            return
        self._next = max(self._next + PERIOD_S, now)
        self.log_frame(self.hub.clock_us())

    def _estimate(self, uid: int, t_us: int):
        if uid in self.hub.streamers:  # streamed robots: what the autopilot was last sent
            return self.hub.last_est.get(uid)
        return self.hub.estimate(uid, t_us)  # recorded in the tlog: replay makes it too

    def log_frame(self, t_us: int) -> None:
        rr, rec = self.rr, self.rec
        rr.set_time("time", timestamp=t_us / 1e6, recording=rec)
        poses = {uid: a.pose for uid, a in self.hub.cfg.anchors.items()}
        for uid in self.robots:
            colour = self._colour[uid]
            est = self._estimate(uid, t_us)
            truth = self.truth.pose(uid, t_us) if self.truth is not None else None
            if truth is not None:
                rr.log(f"map/world/robots/{uid}/truth",
                       rr.Points2D([[truth.x_m, truth.y_m]], radii=0.04, colors=[colour],
                                   labels=[f"truth {uid}"]), recording=rec)
            valid = est is not None and est.valid
            before = self._valid.get(uid)
            if valid != bool(before) and (before is not None or valid):
                self._event(f"robot {uid}: {'fix' if valid else 'lost'}",
                            "INFO" if valid else "WARN")
            self._valid[uid] = valid
            if not valid:
                rr.log(f"map/world/robots/{uid}/fused", rr.Clear(recursive=True),
                       recording=rec)
                continue
            poses[uid] = est.pose
            x, y, phi = float(est.pose.x_m), float(est.pose.y_m), float(est.pose.phi_rad)
            cov = np.asarray(est.cov, dtype=float)
            rr.log(f"map/world/robots/{uid}/fused",
                   rr.Points2D([[x, y]], radii=0.08, colors=[colour], labels=[f"robot {uid}"]),
                   recording=rec)
            rr.log(f"map/world/robots/{uid}/fused/ellipse",
                   rr.LineStrips2D([ellipse_points(x, y, cov[:2, :2])], colors=[colour],
                                   radii=0.01), recording=rec)
            rr.log(f"map/world/robots/{uid}/fused/heading",
                   rr.Arrows2D(origins=[[x, y]], vectors=[[0.3 * math.cos(phi),
                                                           0.3 * math.sin(phi)]],
                               colors=[colour]), recording=rec)
            sigma_m = math.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]), 0.0))
            yaw_sigma_deg = math.degrees(math.sqrt(max(cov[2, 2], 0.0)))
            rr.log(f"sigma/{uid}/position_m", rr.Scalars(sigma_m), recording=rec)
            rr.log(f"sigma/{uid}/heading_deg", rr.Scalars(min(yaw_sigma_deg, 180.0)),
                   recording=rec)
            if truth is not None:
                rr.log(f"error/{uid}/position_m",
                       rr.Scalars(math.hypot(x - truth.x_m, y - truth.y_m)), recording=rec)
                err = math.degrees(abs(math.remainder(phi - truth.phi_rad, 2 * math.pi)))
                rr.log(f"error/{uid}/heading_deg", rr.Scalars(err), recording=rec)
        self._log_rays(t_us, poses)
        self._log_status()
        self.frames += 1

    def _log_rays(self, t_us: int, poses: dict) -> None:
        rr = self.rr
        self._rays = [(t, o) for t, o in self._rays if t_us - t <= RAY_KEEP_S * 1e6]
        strips, colours = [], []
        for _, o in self._rays:
            p = poses.get(o.observer_id)
            if p is None:
                continue
            a = p.phi_rad + o.bearing_rad
            strips.append([[p.x_m, p.y_m], [p.x_m + o.range_m * math.cos(a),
                                            p.y_m + o.range_m * math.sin(a)]])
            colours.append(self._colour.get(o.observer_id, ANCHOR_RGB))
        if strips:
            rr.log("map/world/rays", rr.LineStrips2D(strips, colors=colours, radii=0.004),
                   recording=self.rec)
        else:
            rr.log("map/world/rays", rr.Clear(recursive=False), recording=self.rec)

    def _log_status(self) -> None:
        from colloc.base.types import TrackState
        from colloc.hub.node import state_name

        for uid, st in self.hub.unit_status.items():
            faults = (st.lidar_faults, st.servo_faults, st.camera_faults)
            state = st.state
            seen = self._status_seen.get(uid)
            if seen is not None:
                names = ("lidar", "servo", "camera")
                for name, before, after in zip(names, seen[0], faults, strict=True):
                    if after > before:
                        self._event(f"unit {uid}: {after - before} {name} fault(s) "
                                    f"(total {after})", "WARN")
                if state is not seen[1] and TrackState.FAULT in (state, seen[1]):
                    self._event(f"unit {uid}: {state_name(seen[1])} -> {state_name(state)}",
                                "ERROR" if state is TrackState.FAULT else "INFO")
            self._status_seen[uid] = (faults, state)

    def _event(self, text: str, level: str) -> None:
        self.rr.log("events", self.rr.TextLog(text, level=level), recording=self.rec)

    def close(self) -> None:
        self.rec.flush()
        self.rr.disconnect(recording=self.rec)
