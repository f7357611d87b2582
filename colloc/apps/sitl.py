"""ArduPilot Rover SITL for the autopilot tests and ``colloc demo --autopilot ardupilot``: the
process, its ground-station link, and the simulator's truth (SIMSTATE) in local NED.

SITL's serial ports are TCP servers: SERIAL0 (base + 0) is the ground-station link this helper
holds; SERIAL1 (base + 2) is the companion port colloc's PoseStreamer connects to. The process
runs in its own folder (eeprom.bin, logs) and is killed, with its process group, on close.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

from colloc.base.errors import ConfigError, DeviceTimeout

ROOT = Path(__file__).resolve().parents[2]  # the checkout
DEFAULT_BINARY = ROOT.parent / "shared" / "tools" / "ardupilot" / "ardurover"
# SITL's default home (Canberra, CMAC): the EKF origin colloc sends
HOME_LLA = (-35.363262, 149.165237, 584.0)
EARTH_RADIUS_M = 6378137.0


def binary() -> Path | None:
    path = Path(os.environ.get("COLLOC_ARDUPILOT_SITL", str(DEFAULT_BINARY)))
    return path if path.is_file() and os.access(path, os.X_OK) else None


def _free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _instance() -> int:
    # a different instance per process keeps parallel runs apart (ports base + 10 * I)
    start = 10 + os.getpid() % 40
    for k in range(40):
        inst = 10 + (start + k) % 40
        if all(_free(5760 + 10 * inst + d) for d in (0, 1, 2, 3)) and _free(5501 + 10 * inst):
            return inst
    raise DeviceTimeout("no free SITL instance ports (5760 + 10 * I for I in 10..49)")


def ned_from_lla(lat_deg: float, lon_deg: float, origin=HOME_LLA) -> tuple[float, float]:
    """Flat-earth north/east (m) of a point from the origin (fine over a few hundred metres)."""
    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])
    dn = (math.radians(lat_deg) - lat0) * EARTH_RADIUS_M
    de = (math.radians(lon_deg) - lon0) * EARTH_RADIUS_M * math.cos(lat0)
    return dn, de


class Sitl:
    """One ardurover process and a pymavlink ground-station connection to it."""

    def __init__(self, workdir: Path, params: dict[str, float] | None = None,
                 extra_defaults: list[str] | None = None, model: str = "rover"):
        from pymavlink import mavutil

        exe = binary()
        if exe is None:
            raise ConfigError("ArduPilot SITL binary not found: set COLLOC_ARDUPILOT_SITL "
                              f"(default {DEFAULT_BINARY})")
        tools = exe.parent
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.instance = _instance()
        self.gcs_port = 5760 + 10 * self.instance
        self.companion_port = self.gcs_port + 2
        defaults = [str(tools / "rover.parm"), str(tools / "extnav.parm")]
        if params:
            extra = self.workdir / "test.parm"
            extra.write_text("".join(f"{k} {v}\n" for k, v in params.items()))
            defaults.append(str(extra))
        defaults += extra_defaults or []
        cmd = [str(exe), "--model", model, "--speedup", "1", "-I", str(self.instance),
               "--defaults", ",".join(defaults)]
        self._log = open(self.workdir / "sitl.log", "wb")
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self.statustext: list[tuple[float, str]] = []
        self.last: dict[str, object] = {}
        self.arrival_unix_us: dict[str, int] = {}
        self.gcs = None
        try:
            deadline = time.monotonic() + 30.0
            while True:
                if self.proc.poll() is not None:
                    raise DeviceTimeout(f"SITL exited: {self.log_tail()}")
                try:
                    with socket.create_connection(("127.0.0.1", self.gcs_port), timeout=0.5):
                        break
                except OSError:
                    if time.monotonic() > deadline:
                        raise DeviceTimeout(f"SITL port {self.gcs_port} never opened") from None
                    time.sleep(0.2)
            os.environ.setdefault("MAVLINK20", "1")
            self.gcs = mavutil.mavlink_connection(
                f"tcp:127.0.0.1:{self.gcs_port}", source_system=255, dialect="ardupilotmega",
                autoreconnect=False)
            self.gcs.wait_heartbeat(timeout=30)
            # what the tests read: truth, the EKF's estimate and flags, at 10-20 Hz
            for msg_id, hz in ((164, 20), (32, 20), (193, 10), (30, 10), (33, 5), (49, 1)):
                self.gcs.mav.command_long_send(1, 1, 511, 0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)
        except BaseException:
            self.close()
            raise

    def log_tail(self, n: int = 2000) -> str:
        try:
            return (self.workdir / "sitl.log").read_bytes()[-n:].decode(errors="replace")
        except OSError:
            return ""

    # -- reading ----------------------------------------------------------------------------
    def pump(self, timeout_s: float = 0.05):
        """Read one message (or None), keeping the latest of each kind and STATUSTEXT."""
        m = self.gcs.recv_match(blocking=True, timeout=timeout_s)
        if m is None:
            return None
        kind = m.get_type()
        self.last[kind] = m
        self.arrival_unix_us[kind] = time.time_ns() // 1000
        if kind == "STATUSTEXT":
            self.statustext.append((time.monotonic(), m.text))
        return m

    def wait(self, predicate, timeout_s: float, what: str):
        """Pump until predicate(msg) is true for a message; returns it (or fails)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.pump(0.1)
            if m is not None and predicate(m):
                return m
            if self.proc.poll() is not None:
                raise DeviceTimeout(f"SITL exited waiting for {what}: {self.log_tail()}")
        raise DeviceTimeout(f"timed out after {timeout_s} s waiting for {what}; "
                             f"statustext: {[t for _, t in self.statustext][-10:]}")

    def truth_ned(self):
        """(north_m, east_m, yaw_rad) of the simulated vehicle, from the last SIMSTATE."""
        s = self.last.get("SIMSTATE")
        if s is None:
            return None
        n, e = ned_from_lla(s.lat * 1e-7, s.lng * 1e-7)
        return n, e, s.yaw

    def ekf_ned(self):
        lp = self.last.get("LOCAL_POSITION_NED")
        return None if lp is None else (lp.x, lp.y)

    # -- commands ---------------------------------------------------------------------------
    def set_param(self, name: str, value: float) -> None:
        self.gcs.mav.param_set_send(1, 1, name.encode(), float(value), 9)

    def set_mode(self, mode: str) -> None:
        self.gcs.set_mode(mode)

    def arm(self, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.gcs.mav.command_long_send(1, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0)  # force
            try:
                self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                          and m.base_mode & 128, 2.0, "armed")
                return
            except DeviceTimeout:
                continue
        raise DeviceTimeout(f"could not arm: {[t for _, t in self.statustext][-10:]}")

    def rc_override(self, steer_pwm: int, throttle_pwm: int) -> None:
        ch = [65535] * 8
        ch[0], ch[2] = steer_pwm, throttle_pwm
        self.gcs.mav.rc_channels_override_send(1, 1, *ch)

    def close(self) -> None:
        if self.gcs is not None:
            try:
                self.gcs.close()
            except OSError:
                pass
            self.gcs = None
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout=5)
        self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
