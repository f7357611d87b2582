"""colloc demo --view: the served Rerun viewer, opened in headless Chromium, draws the map (the
robots' tracks and poses in their colours, not a blank canvas); --record writes the recording;
--json still prints exactly one JSON document on stdout; with the ROS 2 extra also --ros2: a
plain rclpy node here hears every unit's diagnostics and landmarks from the demo's hub. Skipped
without the view extra or Chromium."""

from __future__ import annotations

import json
import os
import signal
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


def _run_over(err_lines: list[str]) -> bool:
    """The demo printed its report and keeps only the view up (--keep-view)."""
    return any(ln.startswith("live view still at ") for ln in list(err_lines))


@pytest.mark.timeout(300)
def test_demo_view_shows_the_map_in_a_browser(tmp_path):
    web, _ = _free_tcp_ports()
    debug_port = _free_tcp_ports()[0]
    record = tmp_path / "demo.rrd"
    ros = _RosListener() if _have_rclpy() else None
    demo = subprocess.Popen([sys.executable, "-m", "colloc", "demo", "--duration", "12",
                             "--particles", "256", "--out", str(tmp_path / "demo"), "--json",
                             "--view", str(web), "--keep-view", "--record", str(record),
                             *(["--ros2"] if ros else [])],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ros.env if ros else None)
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
    assert url is not None and url.startswith(f"http://127.0.0.1:{web}/?url="), err_lines
    assert live.served_grpc_url(url).startswith(f"rerun+http://127.0.0.1:{web + 1}/"), url
    browser = Browser(url, debug_port, str(tmp_path / "chromium-profile"))
    robots = [live.robot_rgb(0), live.robot_rgb(1)]  # the demo's robots 3 and 4
    counts = [0, 0]
    try:
        # real time: the viewer's WebAssembly starts in seconds on a quiet machine, more on a
        # loaded one; the demo keeps its data server up after the run (--keep-view) and the
        # server keeps everything logged, so a late look still sees the map
        end = time.monotonic() + 150
        while time.monotonic() < end:
            if ros:
                ros.spin(2.0)
            else:
                time.sleep(2.0)
            png = browser.screenshot()
            image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            counts = [_pixels_near(image, rgb) for rgb in robots]
            if min(counts) >= 15:
                break
        (tmp_path / "view.png").write_bytes(png)
        # until the run is over (SIGINT before would abort it) and ROS 2 has heard every unit
        end = time.monotonic() + 120
        while demo.poll() is None and time.monotonic() < end:
            if ros and not ros.complete():
                ros.spin(1.0)
            elif _run_over(err_lines):
                break
            else:
                time.sleep(0.5)
    finally:
        browser.close()
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)  # what a person does to close the view
        out, _ = demo.communicate(timeout=120)
        reader.join(timeout=5)
        if ros:
            ros.close()
    assert min(counts) >= 15, (counts, tmp_path / "view.png")
    assert image.std() > 10  # not a blank canvas
    assert demo.returncode == 0, "".join(err_lines)[-3000:]
    report = json.loads(out)  # exactly one JSON document on stdout, the rest on stderr
    assert set(report["robots"]) == {"1", "2", "3", "4"}
    assert record.stat().st_size > 1000
    if ros:  # every unit of the demo, in RViz-compatible messages
        assert ros.complete(), (ros.units, ros.landmarks)


def _have_rclpy() -> bool:
    try:
        import rclpy  # noqa: F401
    except ImportError:
        return False
    return True


class _RosListener:
    """A plain rclpy node on a DDS domain of its own: the demo hub's diagnostics and markers."""

    UNITS = {1, 2, 3, 4}

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from visualization_msgs.msg import MarkerArray

        domain = str(1 + (os.getpid() + 50) % 100)
        self.env = dict(os.environ, ROS_DOMAIN_ID=domain,
                        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        self._saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID",
                                                      "ROS_AUTOMATIC_DISCOVERY_RANGE")}
        os.environ.update({k: self.env[k] for k in self._saved})
        self.units: set[int] = set()
        self.landmarks: set[int] = set()
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("colloc_view_test", context=self.context)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._diag, 10)
        self.node.create_subscription(MarkerArray, "/colloc/markers", self._markers, 10)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _diag(self, msg) -> None:
        self.units |= {int(s.name.rsplit(" ", 1)[1]) for s in msg.status
                       if s.name.startswith("colloc: unit ")}

    def _markers(self, msg) -> None:
        self.landmarks |= {m.id for m in msg.markers if m.ns == "colloc_landmarks"}

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)

    def complete(self) -> bool:
        # anchors always carry a landmark; the robots' appear once they have a fix
        return self.units == self.UNITS and {1, 2} <= self.landmarks

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
