"""``colloc-unit --config`` wiring on stand-ins for absent hardware: the XL430 emulator on a pty,
the register-level fake I2C bus, and a video file (MJPG) as the camera; observations go out
signed over real UDP."""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest

from colloc.drivers.camera import EndOfStream
from colloc.drivers.emulate import XL430Emulator
from colloc.drivers.fake_bus import BusFaults, FakeLidarBus
from colloc.drivers.lidar_lite import Status
from colloc.mavlink.keys import generate_key
from colloc.sim import scenario as scenario_mod
from colloc.sim.render import Renderer
from colloc.sim.world import World
from colloc.transport.bus import ObservationListener
from colloc.unit.runtime import build_hardware_unit

SURFACE_M = 3.0
RADIUS_M = 0.053

WORLD = f'''
name = "video"
duration_s = 10.0
[area]
x_m = [-2.0, 12.0]
y_m = [-6.0, 6.0]
[[unit]]
id = 1
top = "green"
bottom = "red"
trajectory = {{ kind = "static", pose = [0.0, 0.0, 0.0] }}
[[unit]]
id = 2
top = "blue"
bottom = "yellow"
trajectory = {{ kind = "static", pose = [{SURFACE_M + RADIUS_M}, 0.0, 0.0] }}
'''


@pytest.fixture
def video(tmp_path):
    """60 frames of unit 2's landmark straight ahead, as unit 1's camera sees it."""
    path = tmp_path / "world.toml"
    path.write_text(WORLD)
    scn = scenario_mod.load(path)
    world = World(scn, 0)
    renderer = Renderer(scn.camera, scn.landmark, {1: ("green", "red"), 2: ("blue", "yellow")})
    out = tmp_path / "ahead.avi"
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"MJPG"), 30.0,
                             (scn.camera.width_px, scn.camera.height_px))
    rng = np.random.default_rng(0)
    for k in range(60):
        writer.write(renderer.render(world, 1, 0.0, t_s=k / 30, rng=rng))
    writer.release()
    assert cv2.VideoCapture(str(out)).get(cv2.CAP_PROP_FRAME_COUNT) == 60
    return out, renderer.k


def _unit_toml(path, clip, k, servo_port: str, extra: str, unit_extra: str = "") -> str:
    """unit.toml for unit 1 (peer 2 ahead) on the video and the emulated servo; ``extra`` goes
    on after [servo] port, ``unit_extra`` into [unit]."""
    path.write_text(f'''
[unit]
id = 1
top = "green"
bottom = "red"
{unit_extra}
[peers]
2 = {{ top = "blue", bottom = "yellow" }}
[camera]
device = "{clip.name}"
[camera.intrinsics]
fx = {k.fx_px}
fy = {k.fy_px}
[servo]
port = "{servo_port}"
{extra}''')
    return str(path)


def test_config_path_measures_with_emulated_servo_fake_lidar_and_video(tmp_path, video):
    clip, k = video
    key = generate_key(tmp_path / "swarm.key")
    listener = ObservationListener("udpin:127.0.0.1:0", key)
    with XL430Emulator(ids=(1,)) as emulator:
        config = _unit_toml(tmp_path / "unit.toml", clip, k, emulator.port_path, f'''
zero_offset_rad = 3.141592653589793  # the emulator starts at 2048 counts: looking ahead
[mavlink]
endpoints = ["udpout:127.0.0.1:{listener.port}"]
key_file = "swarm.key"
''', unit_extra="transition_above_camera_m = 0.15")
        # an I2C storm (every 10th transaction fails) and one reading without a valid signal
        bus = FakeLidarBus(lambda t_s: SURFACE_M, faults=BusFaults(
            fail_every=10, status_faults={2: int(Status.HEALTH | Status.INVALID_SIGNAL)}))
        controller, publisher = build_hardware_unit(config, i2c_bus=bus)
        sent = []
        with pytest.raises(EndOfStream):
            for _ in range(100):
                for obs in controller.step():
                    publisher.send(obs)
                    sent.append(obs)
        publisher.close()
        assert emulator.counters["rx_packets"] > 50  # the servo was really driven
    got = listener.poll(timeout_s=0.5)
    listener.close()
    assert sent, f"nothing measured: {controller.counters}"
    assert len(got) == len(sent)
    for obs in got:
        assert (obs.observer_id, obs.target_id) == (1, 2)
        assert obs.range_m == pytest.approx(SURFACE_M + RADIUS_M, abs=0.006)
        assert obs.bearing_rad == pytest.approx(0.0, abs=0.01)
    assert bus.triggers[0] == 0x04  # first reading bias-corrected
    assert controller.counters["lidar_no_signal"] == 1  # the status fault, counted
    assert controller.lidar.counters["bus_errors"] > 0  # the storm, absorbed by retries
    assert controller.counters["lidar_bus_errors"] == 0


def test_config_path_reads_the_robot_bases_wheel_odometry(tmp_path, video, monkeypatch):
    monkeypatch.setenv("MAVLINK20", "1")
    from pymavlink import mavutil

    clip, k = video
    key = generate_key(tmp_path / "swarm.key")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with XL430Emulator(ids=(1,)) as emulator:
        config = _unit_toml(tmp_path / "unit.toml", clip, k, emulator.port_path, f"""
[mavlink]
endpoints = ["udpout:127.0.0.1:9"]
key_file = "swarm.key"
[odometry]
endpoint = "udpin:127.0.0.1:{port}"
system_id = 7
""")
        controller, publisher = build_hardware_unit(config, i2c_bus=FakeLidarBus(
            lambda t_s: SURFACE_M))
        base = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", dialect="common",
                                          source_system=7, source_component=191)
        try:
            assert controller.wheel_odometry() is None  # nothing heard yet
            nan21 = [float("nan")] + [0.0] * 20
            for signed in (False, True):  # signed by default: the unit has a key
                if signed:
                    base.setup_signing(key, sign_outgoing=True)
                base.mav.odometry_send(0, 1, 12, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.35, 0.0,
                                       0.0, 0.0, 0.0, -0.2, nan21, nan21, 0, 0, 0)
            sample = None
            for _ in range(200):
                sample = controller.wheel_odometry()
                if sample is not None:
                    break
                time.sleep(0.01)
            assert sample is not None
            assert sample[1:] == (pytest.approx(0.35), pytest.approx(0.2))
            assert controller.odometry_in.link_counters["unsigned"] == 1
        finally:
            base.close()
            controller.odometry_in.close()
            publisher.close()


def test_unit_main_loads_its_config_once_and_closes_every_device(tmp_path, video, monkeypatch,
                                                                 capsys):
    from colloc.drivers.lidar_lite import LidarLite
    from colloc.unit import config as unit_config
    from colloc.unit import runtime

    clip, k = video
    buses, loads = [], []
    real_load = unit_config.load

    def fake_lidar_open(bus_number, address, **kw):  # the fake I2C bus instead of /dev/i2c-N
        buses.append(FakeLidarBus(lambda t_s: SURFACE_M))
        return LidarLite(buses[-1], address, **kw)

    def counting_load(path):
        loads.append(path)
        return real_load(path)

    monkeypatch.setattr(LidarLite, "open", staticmethod(fake_lidar_open))
    monkeypatch.setattr(unit_config, "load", counting_load)
    with XL430Emulator(ids=(1,)) as emulator:
        config = _unit_toml(tmp_path / "unit.toml", clip, k, emulator.port_path,
                            'zero_offset_rad = 3.141592653589793\n'
                            '[mavlink]\nendpoints = ["udpout:127.0.0.1:9"]\n')
        assert runtime.main(["--config", config, "--duration", "60", "--status-every", "0"]) == 0
        servo = emulator.servo(1)
        assert emulator.counters["rx_packets"] > 10  # driven, then
        assert servo.table[64] == 0  # torque off by controller.close()
    assert loads == [config]  # one read of unit.toml for devices and fusion both
    assert len(buses) == 1 and buses[0].closed  # the lidar's bus released
    assert "unit 1:" in capsys.readouterr().out


@pytest.mark.hardware
def test_real_unit_from_config():
    """COLLOC_UNIT_CONFIG=unit.toml: camera, XL430 and LIDAR-Lite attached, a peer in view."""
    import os

    path = os.environ.get("COLLOC_UNIT_CONFIG")
    if not path:
        pytest.skip("set COLLOC_UNIT_CONFIG to the unit.toml of the attached unit")
    controller, publisher = build_hardware_unit(path)
    try:
        obs = [o for _ in range(300) for o in controller.step()]
    finally:
        publisher.close()
        controller.close()
    assert controller.counters["frames"] == 300
    assert obs, f"no peer measured in 300 frames: {controller.counters}"
