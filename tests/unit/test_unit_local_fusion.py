"""Decentralised fusion: a robot's own colloc-unit fuses the swarm's observations and streams
its pose to its autopilot, with no hub — three colloc-unit --sim processes over signed UDP."""

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from colloc.mavlink.keys import generate_key
from colloc.sim import scenario as scenario_mod
from colloc.sim.sensors import EPOCH_ENV
from colloc.sim.world import World

SCENARIO = Path(__file__).resolve().parents[2] / "colloc" / "apps" / "demo_swarm.toml"
# Three real-time units on a 2-core machine: on a quiet one the 20 poses come within ~15 s; the
# bound only says when to give up, so it has room for a busy host
LIMIT_S = 90


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unit_streams_its_own_fused_pose_without_a_hub(tmp_path):
    scn = scenario_mod.load(SCENARIO)
    world = World(scn, 0)
    key_path = tmp_path / "swarm.key"
    key = generate_key(key_path)
    bus, autopilot = _port(), _port()
    lines = ["[swarm]", f'key_file = "{key_path}"', f'listen = "udpin:127.0.0.1:{bus}"', "",
             "[[unit]]", "id = 4", ""]
    for uid in (1, 2):
        p = world.pose(uid, 0.0)
        lines += ["[[anchor]]", f"id = {uid}", f"x_m = {p.x_m}", f"y_m = {p.y_m}",
                  f"phi_rad = {p.phi_rad}", "sigma_xy_m = 0.01", "sigma_phi_rad = 0.005", ""]
    swarm_path = tmp_path / "swarm.toml"
    swarm_path.write_text("\n".join(lines))
    ap = mavutil.mavlink_connection(f"udpin:127.0.0.1:{autopilot}", source_system=250)
    ap.setup_signing(key, sign_outgoing=False)
    epoch_us = time.time_ns() // 1000 + 1_500_000
    env = dict(os.environ, **{EPOCH_ENV: str(epoch_us)})
    procs = []
    try:
        for uid in (1, 2, 3):
            cmd = [sys.executable, "-m", "colloc.unit.runtime", "--sim", str(SCENARIO),
                   "--id", str(uid),
                   "--endpoint", f"udpout:127.0.0.1:{bus}", "--key", str(key_path),
                   "--duration", str(LIMIT_S), "--status-every", "0"]
            if uid == 3:
                cmd += ["--pose-out", f"udpout:127.0.0.1:{autopilot}", "--fusion",
                        str(swarm_path)]
            procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.PIPE))
        errors, deadline = [], time.monotonic() + LIMIT_S
        while time.monotonic() < deadline and len(errors) < 20:
            msg = ap.recv_match(type="ODOMETRY", blocking=True, timeout=1.0)
            assert all(p.poll() is None for p in procs), procs[0].stderr.read().decode()
            if msg is None or msg.quality < 0:
                continue
            assert msg.get_srcSystem() == 3
            truth = world.pose(3, (msg.time_usec - epoch_us) / 1e6)
            errors.append(math.hypot(msg.x - truth.y_m, msg.y - truth.x_m))  # NED vs ENU
        assert len(errors) >= 20, "no tracked pose of unit 3 reached its autopilot"
        assert np.median(errors) < 0.1
    finally:
        for p in procs:
            p.kill()
            p.wait()
        ap.close()
