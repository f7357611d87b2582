"""MAVSDK's C++ core (the mavsdk 4.x wheel) discovers our stream and reads our ODOMETRY."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from colloc.base.types import Pose2, PoseEstimate
from colloc.transport.pose_out import PoseOutConfig, PoseStreamer

mavsdk = pytest.importorskip("mavsdk")


def _wait(pred, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_mavsdk_reads_odometry_position_quaternion_and_covariance(udp_port):
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry import Odometry, Telemetry

    cov = np.array([[0.010, 0.002, 0.001], [0.002, 0.040, -0.003], [0.001, -0.003, 0.0025]])
    truth = {7: Pose2(1.5, -2.25, 0.3), 8: Pose2(-4.0, 3.0, 2.5)}
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    streamers = []
    try:
        m.add_any_connection(f"udpin://0.0.0.0:{udp_port}")
        # unit 7 in the default LOCAL_NED frame, unit 8 in VISION_NED
        for uid, frame in ((7, "local_ned"), (8, "vision_ned")):
            s = PoseStreamer(f"udpout:127.0.0.1:{udp_port}", uid,
                             PoseOutConfig(rate_hz=30.0, frame=frame, z_m=0.4),
                             source=lambda t, u=uid: PoseEstimate(u, t, truth[u], cov))
            s.start()
            streamers.append(s)
        assert _wait(lambda: len(m.get_systems()) == 2, 5.0), "MAVSDK discovered no stream"
        got: dict[int, list] = {7: [], 8: []}

        def subscribe():
            for system in m.get_systems():
                sid = system.get_system_id()
                assert 191 in system.component_ids()
                Telemetry(system).subscribe_odometry(lambda o, *_, s=sid: got[s].append(o))

        def enough():
            return len(got[7]) >= 3 and len(got[8]) >= 3

        subscribe()
        # once in a full CI run MAVSDK saw both systems but delivered no ODOMETRY within 5 s
        # (the stream was running): subscribe again before calling it a failure
        if not _wait(enough, 5.0):
            subscribe()
        assert _wait(enough, 10.0), {k: len(v) for k, v in got.items()}
    finally:
        for s in streamers:
            s.close()
        m.destroy()
    for uid in (7, 8):
        o = got[uid][-1]
        p = truth[uid]
        assert o.position_body.x_m == pytest.approx(p.y_m, abs=1e-6)  # north
        assert o.position_body.y_m == pytest.approx(p.x_m, abs=1e-6)  # east
        assert o.position_body.z_m == pytest.approx(-0.4, abs=1e-6)  # down
        yaw = 2.0 * math.atan2(o.q.z, o.q.w)
        assert math.remainder(yaw - (math.pi / 2 - p.phi_rad), 2 * math.pi) == pytest.approx(
            0.0, abs=1e-6)
        c = o.pose_covariance.covariance_matrix
        assert len(c) == 21
        assert c[0] == pytest.approx(0.040) and c[6] == pytest.approx(0.010)
        assert c[1] == pytest.approx(0.002) and c[20] == pytest.approx(0.0025)
        assert c[5] == pytest.approx(0.003)  # cov(north, yaw) = -cov(y, phi)
    # MAVSDK names only BODY_NED / VISION_NED / ESTIM_NED; LOCAL_NED comes back as UNDEF
    assert got[8][-1].frame_id == Odometry.MavFrame.VISION_NED
    assert got[7][-1].frame_id == Odometry.MavFrame.UNDEF
