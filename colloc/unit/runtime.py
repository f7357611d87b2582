"""``colloc-unit``: one unit on real hardware (``--config unit.toml``) or on simulated sensors
in a shared simulated world (``--sim SCENARIO --id K``), publishing signed observations (and its
robot's wheel odometry) over MAVLink; optionally fusing the swarm's observations itself and
streaming its own robot's pose (decentralised, no hub). The loop is ``colloc.unit.loop``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import Sequence

from colloc.base.errors import CollocError
from colloc.base.noise import PAPER_BEARING, PAPER_RANGE
from colloc.drivers.camera import EndOfStream
from colloc.transport.bus import UnitStatus
from colloc.unit.loop import (
    UnitCalibration,
    UnitController,
    UnitDevices,
    build_tracker,
    unit_pf_params,
)
from colloc.unit.params import UnitParams

__all__ = ["UnitController", "build_tracker", "unit_pf_params", "build_hardware_unit",
           "build_sim_unit", "build_local_fusion", "main"]


def build_hardware_unit(config, *, i2c_bus=None):
    """(UnitController, ObservationPublisher) for a ``unit.toml`` (its path, or the
    ``UnitConfig`` already loaded from it) on real devices: the camera (V4L2, or a video file /
    image folder named as ``device``), the XL430 pan servo, the LIDAR-Lite (on ``i2c_bus`` if
    given: any SMBus-like object, e.g. a FakeLidarBus). ``controller.close()`` releases them."""
    from colloc.drivers.camera import (
        CaptureSettings,
        ImageFolderSource,
        VideoFileSource,
        open_device,
    )
    from colloc.drivers.dynamixel import DynamixelPanServo
    from colloc.drivers.lidar_lite import LidarLite
    from colloc.mavlink.keys import load_key
    from colloc.transport.bus import ObservationPublisher
    from colloc.unit import config as unit_config

    cfg = config if isinstance(config, unit_config.UnitConfig) else unit_config.load(config)
    range_table, bearing_table = unit_config.noise_tables(cfg)
    cam = cfg.camera
    device = cam.device
    # a device that fails to open (or a later step that fails) closes those opened before it
    with contextlib.ExitStack() as opened:
        reopen = None  # a live camera that disappears is re-opened; files and folders are not
        if isinstance(device, str) and not device.startswith("/dev/"):
            from pathlib import Path

            p = Path(device) if Path(device).is_absolute() else cfg.path.parent / device
            camera = ImageFolderSource(p, fps=cam.fps) if p.is_dir() else VideoFileSource(p)
        else:
            def reopen():
                return open_device(device, CaptureSettings(
                    width=cam.width, height=cam.height, fps=cam.fps,
                    lock_exposure=cam.lock_exposure, exposure=cam.exposure,
                    lock_white_balance=cam.lock_white_balance,
                    white_balance_k=cam.white_balance_k))

            camera = reopen()
        opened.callback(camera.close)
        # the encoder count that looks along the unit's heading (put the 0/4095 seam behind it)
        zero_counts = round(cfg.servo.zero_offset_rad * 4096 / (2 * math.pi)) % 4096
        servo = DynamixelPanServo.open(cfg.servo.port, baud=cfg.servo.baud, servo_id=cfg.servo.id,
                                       zero_offset_counts=zero_counts)
        opened.callback(servo.close)
        if i2c_bus is None:
            lidar = LidarLite.open(cfg.lidar.i2c_bus, cfg.lidar.address,
                                   bias_every=cfg.lidar.bias_every)
        else:
            lidar = LidarLite(i2c_bus, cfg.lidar.address, bias_every=cfg.lidar.bias_every)
        opened.callback(lidar.close)
        lidar.apply_preset(cfg.lidar.preset)
        key = load_key(cfg.mavlink.key_file) if cfg.mavlink.key_file else None
        publisher = ObservationPublisher(list(cfg.mavlink.endpoints) or None, key,
                                         cfg.mavlink.system_id or cfg.unit_id)
        opened.callback(publisher.close)
        tracker = build_tracker(list(cfg.peers.values()), cfg.tracker.particles,
                                backend=cfg.tracker.backend, seed=cfg.tracker.seed,
                                colours=cfg.colours)
        params = UnitParams.of(
            landmark_radius_m=cfg.landmark_radius_m, lidar_samples=cfg.lidar.samples,
            transition_dz_m=cfg.transition_above_camera_m,
            **dataclasses.asdict(cfg.control))  # [control]: ControlParams, each to its part
        controller = UnitController(
            cfg.unit_id, tracker, UnitDevices(servo, lidar, camera, camera_factory=reopen),
            targets=cfg.peers, params=params,
            calibration=UnitCalibration(cam.intrinsics, range_table, bearing_table))
        odo = cfg.odometry
        if odo.endpoint:
            from colloc.transport.odometry_in import MavlinkWheelOdometry

            signed = odo.signed if odo.signed is not None else key is not None
            controller.odometry_in = MavlinkWheelOdometry(
                odo.endpoint, odo.system_id, component_id=odo.component_id,
                key=key if signed else None, max_age_s=odo.max_age_s, clock_us=controller.clock)
            controller.wheel_odometry = controller.odometry_in.poll
        opened.pop_all()  # built: from here controller.close() releases them
    return controller, publisher


def build_sim_unit(scenario_name: str, unit_id: int, seed: int = 0, *, clock=None,
                   particles: int = 4096, backend: str = "c", tracker=None,
                   targets: Sequence[int] | None = None):
    """A UnitController on the simulator's sensors for ``unit_id`` of a scenario.

    ``targets`` limits the peers measured (default: every other unit); ``tracker`` is a ready
    one, else one is built with ``particles`` and ``backend``. ``clock`` is the
    ``colloc.sim.sensors.SimClock`` the sensors share: ``SimClock()`` is stepped (the caller
    advances it); the default runs in real time (``colloc-unit --sim``), world time = Unix
    time since its ``epoch_us`` (default: COLLOC_SIM_EPOCH_US, else this process's start).
    Returns (controller, clock).
    """
    import numpy as np

    from colloc.base.errors import ConfigError
    from colloc.sim import scenario as scenario_mod
    from colloc.sim.render import Renderer
    from colloc.sim.sensors import SimCamera, SimClock, SimLidar, SimMount, SimServo
    from colloc.sim.world import World

    scn = scenario_mod.load(scenario_name)
    spec = scn.unit(unit_id)
    if spec.passive:
        raise ConfigError(f"{scn.path}: unit {unit_id} is passive (a landmark only)")
    world = World(scn, seed)
    clock = SimClock(stepped=False) if clock is None else clock
    faults = tuple(f for f in scn.faults if f.unit == unit_id)
    rng = np.random.default_rng([seed, unit_id])
    servo = SimServo(clock, scn.servo, faults=faults, rng=rng)
    mount = SimMount(world, unit_id, servo, clock)
    lidar = SimLidar(mount, PAPER_RANGE[spec.sensor], scn.lidar, rng=rng, faults=faults)
    colours = {u.id: (u.top, u.bottom) for u in scn.units}
    renderer = Renderer(scn.camera, scn.landmark, colours, seed=seed)
    camera = SimCamera(mount, renderer, fps=scn.camera.fps, rng=rng, faults=faults)
    lm = scn.landmark
    transition_dz = lm.base_m + lm.height_m / 2 - scn.camera.height_m
    peers = {u.id: (u.top, u.bottom) for u in scn.units
             if u.id != unit_id and (targets is None or u.id in targets)}
    if not peers:
        raise ConfigError(f"{scn.path}: unit {unit_id} has no peers to measure")
    if tracker is None:
        tracker = build_tracker(list(peers.values()), particles, backend=backend, seed=seed)
    params = UnitParams.of(landmark_radius_m=scn.landmark.radius_m,
                           lidar_samples=scn.lidar.samples, transition_dz_m=transition_dz)
    calibration = UnitCalibration(renderer.k, PAPER_RANGE[spec.sensor],
                                  PAPER_BEARING[spec.sensor])
    controller = UnitController(unit_id, tracker, UnitDevices(servo, lidar, camera, clock),
                                targets=peers, calibration=calibration, params=params)
    controller.wheel_odometry = lambda: (clock(), *world.twist(unit_id, clock.now_s()))
    return controller, clock


def _summary(controller: UnitController) -> str:
    faults = {k: v for k, v in controller.counters.items() if v}
    text = f"unit {controller.unit_id}: {faults}"
    if controller.odometry_in is not None:
        odo = {**controller.odometry_in.counters, **controller.odometry_in.link_counters}
        text += " odometry in: " + str({k: v for k, v in odo.items() if v})
    return text


def build_local_fusion(unit_id: int, pose_out: str, fusion_path, *, key: bytes | None,
                       mount_m=(0.0, 0.0, 0.0), mount_yaw_rad: float = 0.0,
                       autopilot_type: str = "generic", origin_lla=None):
    """A fusion node inside the unit (decentralised: no hub needed for this robot's pose).

    It listens to the swarm's observations (``[swarm] listen`` of ``fusion_path``, the units'
    broadcast port by default: this unit's own broadcasts arrive there too), fuses them with the
    anchors of that swarm.toml, and streams this robot's pose to ``pose_out`` (its autopilot).
    Returns a ``colloc.hub.node.Hub`` whose ``step(0.0)`` the unit's loop calls every frame.
    """
    from colloc.fusion.engine import FusionEngine
    from colloc.hub import swarm
    from colloc.hub.node import Hub

    cfg = swarm.load(fusion_path)
    unit_ids = sorted(set(cfg.unit_ids) | {unit_id})  # fuse what the peers see of each other too
    own = swarm.UnitOut(unit_id=unit_id, autopilot=pose_out, mount_offset_m=tuple(mount_m),
                        z_m=float(mount_m[2]), sign_autopilot=key is not None,
                        mount_yaw_rad=float(mount_yaw_rad), autopilot_type=autopilot_type,
                        origin_lla=origin_lla)
    cfg.units = [own]
    cfg.tlog = None
    engine = FusionEngine(unit_ids, cfg.anchors, **cfg.fusion)
    return Hub(cfg, engine=engine, key=key, out=None)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="colloc-unit", description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--config", help="unit.toml (real hardware)")
    mode.add_argument("--sim", metavar="SCENARIO", help="simulate this unit's sensors")
    parser.add_argument("--id", type=int, help="unit id in the scenario (with --sim)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epoch-us", type=int, default=None,
                        help="Unix time (us) of world time 0, shared by every unit process "
                             "(default: $COLLOC_SIM_EPOCH_US, else now)")
    parser.add_argument("--duration", type=float, default=0.0,
                        help="stop after this many seconds (0 = until interrupted)")
    parser.add_argument("--endpoint", action="append", default=[],
                        help="MAVLink endpoint for observations (with --sim; repeatable)")
    parser.add_argument("--key", help="swarm key file (with --sim; unsigned without)")
    parser.add_argument("--particles", type=int, default=4096)
    parser.add_argument("--backend", default="c", choices=("c", "numpy", "warp"))
    parser.add_argument("--status-every", type=float, default=5.0,
                        help="print counters every this many seconds")
    parser.add_argument("--pose-out", metavar="URL",
                        help="with --sim: fuse on this unit and stream its pose there")
    parser.add_argument("--fusion", metavar="SWARM.toml",
                        help="with --pose-out: anchors and fusion options")
    return parser


def _build_from_config(path):
    """(controller, publisher, fusion node or None) for ``--config unit.toml``."""
    from colloc.mavlink.keys import load_key
    from colloc.unit import config as unit_config

    cfg = unit_config.load(path)  # once: the devices and fusion both read it
    controller, publisher = build_hardware_unit(cfg)
    fusion_node = None
    if cfg.mavlink.pose_out:
        m = cfg.mount
        fusion_node = build_local_fusion(
            cfg.unit_id, cfg.mavlink.pose_out, cfg.mavlink.fusion,
            key=load_key(cfg.mavlink.key_file) if cfg.mavlink.key_file else None,
            mount_m=(m.x_m, m.y_m, m.z_m), mount_yaw_rad=m.yaw_rad,
            autopilot_type=cfg.mavlink.autopilot_type, origin_lla=cfg.mavlink.origin_lla)
    return controller, publisher, fusion_node


def _build_sim(args, parser):
    """(controller, publisher, fusion node or None) for ``--sim``, or None: a passive unit."""
    if args.id is None:
        parser.error("--sim needs --id")
    from colloc.mavlink.keys import load_key
    from colloc.sim import scenario as scenario_mod
    from colloc.sim.sensors import SimClock
    from colloc.transport.bus import ObservationPublisher

    if scenario_mod.load(args.sim).unit(args.id).passive:
        print(f"unit {args.id}: passive in {args.sim} (a landmark only), nothing to do")
        return None
    controller, _ = build_sim_unit(args.sim, args.id, args.seed,
                                   clock=SimClock(stepped=False, epoch_us=args.epoch_us),
                                   particles=args.particles, backend=args.backend)
    key = load_key(args.key) if args.key else None
    publisher = ObservationPublisher(args.endpoint or None, key, args.id)
    fusion_node = None
    if args.pose_out:
        if not args.fusion:
            parser.error("--pose-out needs --fusion SWARM.toml")
        fusion_node = build_local_fusion(args.id, args.pose_out, args.fusion, key=key)
    return controller, publisher, fusion_node


def _serve(controller: UnitController, publisher, fusion_node, *, duration_s: float,
           status_every_s: float) -> None:
    """Step the unit until ``duration_s`` (0: until interrupted or the camera's stream ends),
    publishing its observations, odometry (20 Hz) and health (1 Hz)."""
    start = time.monotonic()
    next_status = start + status_every_s
    next_health, last = start + 1.0, (start, 0, 0)
    next_odometry = start
    while not duration_s or time.monotonic() - start < duration_s:
        try:
            for obs in controller.step():
                publisher.send(obs)
        except EndOfStream:
            break
        if fusion_node is not None:
            fusion_node.step(0.0)
        if controller.wheel_odometry is not None and time.monotonic() >= next_odometry:
            next_odometry += 0.05  # 20 Hz, for fusion nodes with the odometry motion model
            sample = controller.wheel_odometry()
            if sample is not None:  # None: the robot base is quiet (counted as stale)
                publisher.send_odometry(*sample)
        now = time.monotonic()
        if now >= next_health:  # COLLOC_UNIT_STATUS at 1 Hz, with rates since the last
            health = controller.status()
            dt = max(1e-6, now - last[0])
            publisher.send_status(UnitStatus(
                frame_rate_hz=(health["frames"] - last[1]) / dt,
                obs_rate_hz=(health["observations"] - last[2]) / dt, **health))
            next_health, last = now + 1.0, (now, health["frames"], health["observations"])
        ending = duration_s and time.monotonic() - start >= duration_s
        if status_every_s and time.monotonic() >= next_status and not ending:
            next_status += status_every_s
            print(_summary(controller), flush=True)


def main(argv: list[str] | None = None) -> int:
    """``colloc-unit --config unit.toml`` or ``colloc-unit --sim SCENARIO --id K``."""
    parser = _parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        built = _build_from_config(args.config) if args.config else _build_sim(args, parser)
    except CollocError as exc:
        print(f"colloc-unit: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if built is None:
        return 0
    controller, publisher, fusion_node = built
    from colloc.view.unit_view import attach_from_env  # no rerun import unless asked for

    attach_from_env(controller, controller.unit_id)  # $COLLOC_VIEW_URL: camera in the live view
    try:
        _serve(controller, publisher, fusion_node, duration_s=args.duration,
               status_every_s=args.status_every)
    except KeyboardInterrupt:
        pass
    finally:
        publisher.close()
        try:
            controller.close()  # camera, servo (torque off), lidar, odometry input
        finally:
            if fusion_node is not None:
                fusion_node.close()
    print(_summary(controller), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
