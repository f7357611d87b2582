"""End to end: a simulated world's units publish signed observations over UDP, the hub fuses
them with the real FusionEngine, and the ODOMETRY a pymavlink autopilot-side receiver gets
matches the simulator's truth converted to NED."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from mavhelpers import free_udp_port

from colloc.base.types import Observation
from colloc.hub import swarm
from colloc.hub.node import Hub
from colloc.transport.bus import ObservationPublisher
from colloc.transport.pose_out import enu_to_ned

sim_world = pytest.importorskip("colloc.sim.world")
sim_scenario = pytest.importorskip("colloc.sim.scenario")

ANCHORS, ROBOT = (1, 2, 3), 4
SIGMA_R, SIGMA_B = 0.01, 0.002


def test_ned_positions_match_simulated_truth(key):
    from pymavlink import mavutil

    world = sim_world.World(sim_scenario.load("swarm"), seed=3)
    listen, ap_port = free_udp_port(), free_udp_port()
    anchors = {}
    for uid in ANCHORS:
        p = world.pose(uid, 0.0)
        anchors[uid] = swarm.anchor_estimate(uid, p.x_m, p.y_m, phi_rad=p.phi_rad, sigma_xy_m=0.005,
                                             sigma_phi_rad=0.002)
    cfg = swarm.SwarmConfig(
        units=[swarm.UnitOut(ROBOT, autopilot=f"udpout:127.0.0.1:{ap_port}", rate_hz=30.0,
                            sign_autopilot=True)],
        anchors=anchors, listen=f"udpin:127.0.0.1:{listen}", status_period_s=0.0,
    )
    hub = Hub(cfg, key=key, out=None)
    ap = mavutil.mavlink_connection(f"udpin:127.0.0.1:{ap_port}", dialect="common")
    ap.setup_signing(key, sign_outgoing=False)  # the autopilot holds the swarm key
    pubs = {u: ObservationPublisher([f"udpout:127.0.0.1:{listen}"], key, u)
            for u in (*ANCHORS, ROBOT)}
    rng = np.random.default_rng(7)
    t0_us = time.time_ns() // 1000
    odo = []
    try:
        next_obs, end = 0.0, time.monotonic() + 3.0
        while time.monotonic() < end:
            if time.monotonic() >= next_obs:
                next_obs = time.monotonic() + 0.05
                t_us = time.time_ns() // 1000
                t_s = (t_us - t0_us) * 1e-6
                pairs = [(a, ROBOT) for a in ANCHORS] + [(ROBOT, ANCHORS[0])]
                for obs_id, tgt in pairs:
                    r, b = world.truth(obs_id, tgt, t_s)
                    pubs[obs_id].send(Observation(
                        obs_id, tgt, t_us, r + SIGMA_R * rng.standard_normal(),
                        b + SIGMA_B * rng.standard_normal(), SIGMA_R**2, SIGMA_B**2))
            hub.step(max_wait_s=0.005)
            while (m := ap.recv_match(type="ODOMETRY", blocking=False)) is not None:
                odo.append(m)
    finally:
        hub.close()
        for p in pubs.values():
            p.close()
    good = [m for m in odo if m.quality > 0 and (m.time_usec - t0_us) > 1.0e6]
    assert len(good) >= 30, f"{len(odo)} odometry, engine counters {hub.engine.counters}"
    errs = []
    for m in good:
        truth = world.pose(ROBOT, (m.time_usec - t0_us) * 1e-6)
        n, e, d, yaw = enu_to_ned(truth.x_m, truth.y_m, 0.0, phi_rad=truth.phi_rad)
        errs.append(math.hypot(m.x - n, m.y - e))
        assert m.z == pytest.approx(d)
        assert m.get_signed()
    assert float(np.median(errs)) < 0.05
    assert max(errs) < 0.15
