"""colloc demo --view: the served Rerun viewer, opened in headless Chromium, draws the map (the
robots' tracks and poses in their colours, not a blank canvas); --record writes the recording;
--json still prints exactly one JSON document on stdout. Skipped without the view extra or
Chromium."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rerun", reason="view extra not installed: pip install 'colloc[view]'")
cv2 = pytest.importorskip("cv2")

from cdp import Browser, chromium_path  # noqa: E402

from colloc.view import live  # noqa: E402

if chromium_path() is None:
    pytest.skip("chromium not installed (Debian: apt-get install chromium)",
                allow_module_level=True)


def _free_tcp_ports() -> tuple[int, int]:
    """A port P with P+1 free too (the viewer on P, its data on P+1)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port >= 65534:
            continue
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", port + 1))
            return port, port + 1
        except OSError:
            continue
    raise RuntimeError("no free port pair")


def _pixels_near(image_bgr: np.ndarray, rgb, tol: int = 40) -> int:
    bgr = np.array(rgb[::-1], dtype=int)
    return int(np.sum(np.all(np.abs(image_bgr.astype(int) - bgr) <= tol, axis=2)))


@pytest.mark.timeout(180)
def test_demo_view_shows_the_map_in_a_browser(tmp_path):
    web, _ = _free_tcp_ports()
    debug_port = _free_tcp_ports()[0]
    record = tmp_path / "demo.rrd"
    demo = subprocess.Popen([sys.executable, "-m", "colloc", "demo", "--duration", "12",
                             "--particles", "256", "--out", str(tmp_path / "demo"), "--json",
                             "--view", str(web), "--record", str(record)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    reader = threading.Thread(target=lambda: err_lines.extend(iter(demo.stderr.readline, "")),
                              daemon=True)
    reader.start()
    url = None
    deadline = time.monotonic() + 60
    while url is None and time.monotonic() < deadline and demo.poll() is None:
        url = next((ln.split("live view: ", 1)[1].strip() for ln in list(err_lines)
                    if ln.startswith("live view: ")), None)
        time.sleep(0.2)
    assert url == live.viewer_url(web, f"rerun+http://127.0.0.1:{web + 1}/proxy"), err_lines
    browser = Browser(url, debug_port, str(tmp_path / "chromium-profile"))
    robots = [live.robot_rgb(0), live.robot_rgb(1)]  # the demo's robots 3 and 4
    counts = [0, 0]
    try:
        # real time: the viewer's WebAssembly starts in seconds on a quiet machine, more on a
        # loaded one; its data server keeps everything logged, so a late look sees the map
        end = time.monotonic() + 90
        while time.monotonic() < end:
            time.sleep(2.0)
            png = browser.screenshot()
            image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            counts = [_pixels_near(image, rgb) for rgb in robots]
            if min(counts) >= 15:
                break
        (tmp_path / "view.png").write_bytes(png)
    finally:
        browser.close()
        out, _ = demo.communicate(timeout=120)
        reader.join(timeout=5)
    assert min(counts) >= 15, (counts, tmp_path / "view.png")
    assert image.std() > 10  # not a blank canvas
    assert demo.returncode == 0, "".join(err_lines)[-3000:]
    report = json.loads(out)  # exactly one JSON document on stdout, the rest on stderr
    assert set(report["robots"]) == {"1", "2", "3", "4"}
    assert record.stat().st_size > 1000
