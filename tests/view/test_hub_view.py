"""colloc-hub --view PORT --record FILE.rrd on its own (no demo, no truth): the viewer page is
served on PORT, the URL printed, and the recording holds the fused robot, its ellipse, the
rays and the sigma series. Skipped without the view extra."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("rerun", reason="view extra not installed: pip install 'colloc[view]'")

from colloc.base.types import Observation  # noqa: E402
from colloc.transport.bus import ObservationPublisher  # noqa: E402
from colloc.view import live  # noqa: E402

KEY = bytes(range(32))
CONFIG = """
[swarm]
listen = "udpin:127.0.0.1:{port}"
key_file = "swarm.key"
status_period_s = 0

[[unit]]
id = 3

[[anchor]]
id = 1
x_m = 0.0
y_m = 0.0
phi_rad = 0.0

[[anchor]]
id = 2
x_m = 4.0
y_m = 0.0
phi_rad = 1.5707963267948966
"""


def _free_port(kind=socket.SOCK_STREAM, pair=False) -> int:
    for _ in range(50):
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if not pair:
            return port
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port + 1))
            return port
        except OSError:
            continue
    raise RuntimeError("no free port")


@pytest.mark.timeout(120)
def test_hub_view_serves_and_records(tmp_path):
    port, web = _free_port(socket.SOCK_DGRAM), _free_port(pair=True)
    (tmp_path / "swarm.key").write_text(KEY.hex())
    (tmp_path / "swarm.toml").write_text(CONFIG.format(port=port))
    record = tmp_path / "hub.rrd"
    hub = subprocess.Popen([sys.executable, "-m", "colloc.apps.hub", "--config", "swarm.toml",
                            "--quiet", "--duration", "60", "--view", str(web), "--record",
                            str(record)], cwd=tmp_path, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    pubs = {u: ObservationPublisher([f"udpout:127.0.0.1:{port}"], KEY, system_id=u)
            for u in (1, 2)}
    page = None
    try:
        deadline, fed = time.monotonic() + 60, 0
        while time.monotonic() < deadline and (page is None or fed < 60):
            assert hub.poll() is None
            t_us = time.time_ns() // 1000
            # robot 3 at (2, 1.5), seen from both anchors
            pubs[1].send(Observation(1, 3, t_us, 2.5, math.atan2(1.5, 2.0), 1e-4, 1e-5))
            pubs[2].send(Observation(2, 3, t_us, 2.5, math.atan2(1.5, -2.0) - math.pi / 2,
                                     1e-4, 1e-5))
            fed += 1
            if page is None:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as r:
                        page = r.read().decode(errors="replace")
                except OSError:
                    pass
            time.sleep(0.05)
    finally:
        for p in pubs.values():
            p.close()
        hub.send_signal(signal.SIGINT)
        out, _ = hub.communicate(timeout=30)
    assert hub.returncode == 0, out[-3000:]
    assert f"live view: {live.viewer_url(web, f'rerun+http://127.0.0.1:{web + 1}/proxy')}" in out
    assert page is not None and "<html" in page.lower()
    rerun_cli = Path(sys.executable).with_name("rerun")
    if not rerun_cli.exists():
        pytest.skip("the rerun CLI of rerun-sdk is not beside this Python")
    # CI=1: the rerun CLI then keeps its usage analytics off (nothing leaves this machine)
    text = subprocess.run([str(rerun_cli), "rrd", "print", str(record)], capture_output=True,
                          text=True, timeout=60, env={**os.environ, "CI": "1"}).stdout
    for entity in ("/map/world/anchors", "/map/world/robots/3/fused",
                   "/map/world/robots/3/fused/ellipse", "/map/world/rays", "/sigma/3/position_m"):
        assert f" - {entity} - " in text, entity
    assert "/truth" not in text  # no simulation: no truth drawn
