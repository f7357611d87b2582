"""MAVProxy (its own venv; COLLOC_MAVPROXY=<path to mavproxy.py>) routes our signed traffic
unchanged, and its tlog reads back with pymavlink."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from colloc.base.types import Observation, Pose2, PoseEstimate
from colloc.mavlink import dialect
from colloc.transport.bus import ObservationListener, ObservationPublisher
from colloc.transport.pose_out import PoseOutConfig, PoseStreamer

MAVPROXY = os.environ.get("COLLOC_MAVPROXY")
pytestmark = pytest.mark.skipif(not MAVPROXY, reason="set COLLOC_MAVPROXY=<path to mavproxy.py>")


def _python_of(script: str) -> str:
    # mavproxy.py's shebang names its venv's python; call that python explicitly
    first = Path(script).read_text().splitlines()[0]
    return first[2:].strip() if first.startswith("#!") else sys.executable


def test_mavproxy_routes_signed_observations_and_writes_a_readable_tlog(tmp_path, key):
    from mavhelpers import free_udp_port

    p_in, p_out = free_udp_port(), free_udp_port()
    tlog = tmp_path / "route.tlog"
    proc = subprocess.Popen(
        [_python_of(MAVPROXY), MAVPROXY, f"--master=udpin:127.0.0.1:{p_in}",
         f"--out=udpout:127.0.0.1:{p_out}", f"--logfile={tlog}", "--daemon",
         "--non-interactive", "--default-modules="],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    listener = ObservationListener(f"udpin:127.0.0.1:{p_out}", key)
    pub = ObservationPublisher([f"udpout:127.0.0.1:{p_in}"], key, system_id=3)
    pose = PoseStreamer(f"udpout:127.0.0.1:{p_in}", 3, PoseOutConfig(rate_hz=30.0), key=key,
                        source=lambda t: PoseEstimate(3, t, Pose2(1.0, 2.0, 0.3),
                                                      np.eye(3) * 0.01))
    sent, got = [], []
    try:
        pose.start()
        end = time.monotonic() + 20.0
        # MAVProxy needs a moment to start; keep sending until it forwards, then 100 more
        first_forwarded = None
        while time.monotonic() < end:
            o = Observation(3, 4, 5_000_000 + len(sent), 5.0 + 0.001 * len(sent), 0.1, 1e-3,
                            1e-4)
            pub.send(o)
            sent.append(o)
            got += listener.poll(0.01)
            if got and first_forwarded is None:
                first_forwarded = len(sent)
            if first_forwarded is not None and len(sent) >= first_forwarded + 100:
                break
        time.sleep(0.3)
        got += listener.poll(0.1)
    finally:
        pose.close()
        pub.close()
        listener.close()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert len(got) >= 100, proc.stdout.read() if proc.stdout else ""
    by_t = {o.t_capture_us: o for o in sent}
    for g in got:  # routed frames still carry valid signatures and unchanged payloads
        assert g.range_m == pytest.approx(by_t[g.t_capture_us].range_m, rel=1e-6)
    assert listener.counters["bad_signature"] == 0 and listener.counters["unsigned"] == 0
    # the last 100 sent after forwarding began all arrived
    assert {o.t_capture_us for o in sent[-100:]} <= {g.t_capture_us for g in got}

    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog), dialect="common")
    seen = Counter()
    while (m := conn.recv_match()) is not None:
        seen[m.get_type()] += 1
    assert seen["ODOMETRY"] > 0 and seen["HEARTBEAT"] > 0
    assert seen["UNKNOWN_42740"] >= 100  # common.xml does not know our message...
    # ...our dialect does: the same log through pymavlink with the colloc dialect
    conn = mavutil.mavlink_connection(str(tlog), dialect="common")
    conn.mav = dialect.load().MAVLink(conn)
    ours = [m for m in iter(conn.recv_match, None) if m.get_type() == "COLLOC_OBSERVATION"]
    assert len(ours) >= 100
    assert {m.t_capture_us for m in ours} >= {o.t_capture_us for o in sent[-100:]}
