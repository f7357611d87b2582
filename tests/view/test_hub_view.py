"""colloc-hub --view PORT --record FILE.rrd on its own (no demo, no truth): the viewer page is
served on PORT, the URL printed, and the recording holds the fused robot, its ellipse, the
rays and the sigma series. Skipped without the view extra."""

from __future__ import annotations

import math
import os
import re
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
status_period_s = 0.2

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


def _robot_fused(status: str, uid: int) -> bool:
    """A hub status line gives robot ``uid`` a sigma in metres, not marked LOST."""
    return any(re.match(rf"unit +{uid} .* sigma +[0-9.]+m", ln) and "LOST" not in ln
               for ln in status.splitlines())


@pytest.mark.timeout(150)
def test_hub_view_serves_and_records(tmp_path):
    port, web = _free_port(socket.SOCK_DGRAM), _free_port(pair=True)
    (tmp_path / "swarm.key").write_text(KEY.hex())
    (tmp_path / "swarm.toml").write_text(CONFIG.format(port=port))
    record = tmp_path / "hub.rrd"
    log = tmp_path / "hub.out"
    with log.open("w") as sink:  # a file, not a pipe: read while it runs, never fills up
        hub = subprocess.Popen([sys.executable, "-m", "colloc.apps.hub", "--config", "swarm.toml",
                                "--duration", "90", "--view", str(web), "--record", str(record)],
                               cwd=tmp_path, stdout=sink, stderr=subprocess.STDOUT, text=True,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    pubs = {u: ObservationPublisher([f"udpout:127.0.0.1:{port}"], KEY, system_id=u)
            for u in (1, 2)}
    page, fixed_at = None, None
    try:
        # no fixed count: feed until the page is up and the hub reports robot 3 fused, then
        # 20 more turns so the view (10 Hz) has logged that fix; a loaded machine only waits
        deadline, fed = time.monotonic() + 80, 0
        while time.monotonic() < deadline and (fixed_at is None or fed < fixed_at + 20):
            assert hub.poll() is None, log.read_text()[-3000:]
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
            elif fixed_at is None and _robot_fused(log.read_text(), 3):
                fixed_at = fed
            time.sleep(0.05)
    finally:
        for p in pubs.values():
            p.close()
        hub.send_signal(signal.SIGINT)
        hub.wait(timeout=30)
    out = log.read_text()
    assert fixed_at is not None, out[-3000:]
    assert hub.returncode == 0, out[-3000:]
    url = next(ln.split("live view: ", 1)[1] for ln in out.splitlines()
               if ln.startswith("live view: "))
    assert url.startswith(f"http://127.0.0.1:{web}/?url=")
    assert live.served_grpc_url(url).startswith(f"rerun+http://127.0.0.1:{web + 1}/")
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
