"""colloc's pose into a real autopilot: ArduPilot Rover SITL (EKF3, external navigation).

One SITL process runs the whole story once (module fixture), and each test checks one part:
boot and acceptance, the EKF origin colloc sets, TIMESYNC, following while driving, the
observations stopping for 15 s, the link dropping for 15 s. The pose is colloc's own: simulated
colloc units (two anchors and the robot's unit) measure range and bearing from the simulator's
truth (SIMSTATE) with the paper's noise tables (colloc.base.noise), a FusionEngine fuses them,
and a PoseStreamer with ``autopilot_type = "ardupilot"`` sends the engine's estimate over SITL's
SERIAL1 (TCP). Waits are on messages; bounds are generous for a loaded 2-core host. Times that
the targets are about are taken in the autopilot's own clock where they can be.

Skipped unless the SITL binary is there (COLLOC_ARDUPILOT_SITL, default
../shared/tools/ardupilot/ardurover).
"""

from __future__ import annotations

import bisect
import math
import time

import numpy as np
import pytest
import sitl as sitl_mod

from colloc.base.noise import PAPER_BEARING, PAPER_RANGE
from colloc.base.types import Observation, wrap_angle
from colloc.fusion.engine import FusionEngine
from colloc.hub.swarm import anchor_estimate
from colloc.transport.pose_out import PoseOutConfig, PoseStreamer

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    sitl_mod.binary() is None,
    reason="ArduPilot Rover SITL not found: set COLLOC_ARDUPILOT_SITL=<path to ardurover> "
           f"(default {sitl_mod.DEFAULT_BINARY})")]

ROBOT = 2
# colloc world = x east, y north (the EKF origin is the SITL home)
ANCHORS = {1: (-6.0, -4.0, math.pi / 4), 3: (6.0, -4.0, 3 * math.pi / 4),
           4: (0.0, 9.0, -math.pi / 2)}
PAIRS = [(1, ROBOT), (3, ROBOT), (4, ROBOT), (ROBOT, 1), (ROBOT, 3), (ROBOT, 4)]
EKF_POS_HORIZ_ABS = 16
EKF_POS_HORIZ_REL = 8
SITL_PARAMS = {
    "VISO_DELAY_MS": 0,  # colloc stamps at send time, already predicted forward
    "SERIAL1_BAUD": 921,  # ArduPilot backdates by the transfer time at this rate
}


def unix_us() -> int:
    return time.time_ns() // 1000


class Story:
    """Drives SITL + colloc and keeps what the tests look at."""

    def __init__(self, s: sitl_mod.Sitl, **config_options):
        self.s = s
        self.rng = np.random.default_rng(14)
        anchors = {uid: anchor_estimate(uid, x, y, phi_rad=phi, sigma_xy_m=0.01,
                                        sigma_phi_rad=0.005)
                   for uid, (x, y, phi) in ANCHORS.items()}
        self.engine = FusionEngine([ROBOT, *ANCHORS], anchors)
        self.link = GateLink(f"tcp:127.0.0.1:{s.companion_port}")
        config = PoseOutConfig(autopilot_type="ardupilot", origin_lla=sitl_mod.HOME_LLA,
                               **config_options)
        self.streamer = PoseStreamer(
            "", ROBOT, config, source=lambda t_us: self.engine.estimate(ROBOT, t_us),
            link=self.link)
        self.observe = True
        self.rc = None
        self.k = 0
        self.truth: list[tuple[float, float, float, float]] = []  # (t_local_s, n, e, yaw)
        self.ekf: list[tuple[float, float, float]] = []  # (t_local_s, n, e)
        self.att: list[tuple[float, float]] = []  # (t_local_s, yaw)
        self.flags: list[tuple[float, int]] = []
        self.innovation: list[tuple[float, float]] = []  # EKF_STATUS_REPORT pos_horiz_variance
        self.first_pose_s: float | None = None
        self.ap_ms = None  # the autopilot's clock: the newest time_boot_ms seen
        self.first_pose_ap_ms = self.extnav_ap_ms = None
        self.first_origin_heard_s: float | None = None
        self.qualities: list[tuple[float, int]] = []
        self.resets: list[tuple[float, int]] = []
        self.link.on_odometry = self._sent

    def _sent(self, m) -> None:
        now = time.monotonic()
        self.qualities.append((now, m.quality))
        self.resets.append((now, m.reset_counter))

    # -- measurement: colloc units seeing the simulated rover ---------------------------------
    def _measure(self, t_us: int, n: float, e: float, yaw: float) -> None:
        robot = (e, n, wrap_angle(math.pi / 2 - yaw))
        o, t = PAIRS[self.k % len(PAIRS)]
        self.k += 1
        obs_pose = robot if o == ROBOT else ANCHORS[o]
        tgt_pose = robot if t == ROBOT else ANCHORS[t]
        dx, dy = tgt_pose[0] - obs_pose[0], tgt_pose[1] - obs_pose[1]
        dist = math.hypot(dx, dy)
        sensor = 1 if o in (1, 4) else 2
        sr = float(PAPER_RANGE[sensor].sigma_at(dist))
        sb = float(PAPER_BEARING[sensor].sigma_at(dist))
        brg = wrap_angle(math.atan2(dy, dx) - obs_pose[2] + sb * self.rng.standard_normal())
        rng_m = dist + sr * self.rng.standard_normal()
        self.engine.add_observation(Observation(o, t, t_us, rng_m, brg, sr**2, sb**2))

    def run(self, seconds: float, until=None) -> None:
        """Pump SITL, measure and stream for ``seconds`` (or until ``until()`` is true)."""
        s = self.s
        end = time.monotonic() + seconds
        next_rc = 0.0
        while time.monotonic() < end:
            m = s.pump(0.005)
            now = time.monotonic()
            if m is not None:
                kind = m.get_type()
                if kind == "SIMSTATE":
                    tr = s.truth_ned()
                    self.truth.append((now, *tr))
                    if self.observe:
                        self._measure(unix_us(), *tr)
                elif kind == "LOCAL_POSITION_NED":
                    self.ekf.append((now, m.x, m.y))
                elif kind == "ATTITUDE":
                    self.att.append((now, m.yaw))
                elif kind == "STATUSTEXT" and "using external nav" in m.text \
                        and self.extnav_ap_ms is None:
                    self.extnav_ap_ms = self.ap_ms
                if hasattr(m, "time_boot_ms"):
                    self.ap_ms = m.time_boot_ms
                    if self.first_pose_s is not None and self.first_pose_ap_ms is None:
                        # the first pose went out before any timed message: back-date by the
                        # wall time since (short, so the clocks' rates hardly matter)
                        self.first_pose_ap_ms = m.time_boot_ms - 1000 * (now - self.first_pose_s)
                elif kind == "EKF_STATUS_REPORT":
                    self.flags.append((now, m.flags))
                    self.innovation.append((now, m.pos_horiz_variance))
                elif kind == "GPS_GLOBAL_ORIGIN" and self.first_origin_heard_s is None:
                    self.first_origin_heard_s = now
            if self.rc is not None and now >= next_rc:
                s.rc_override(*self.rc)
                next_rc = now + 0.1
            if self.streamer.run_pending() and self.first_pose_s is None:
                self.first_pose_s = time.monotonic()
                self.first_pose_ap_ms = self.ap_ms
            if until is not None and until():
                return

    # -- analysis ------------------------------------------------------------------------------
    def truth_at(self, t: float):
        ts = [r[0] for r in self.truth]
        i = bisect.bisect_left(ts, t)
        if i == 0 or i >= len(ts):
            return None
        (t0, n0, e0, y0), (t1, n1, e1, y1) = self.truth[i - 1], self.truth[i]
        u = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        return n0 + u * (n1 - n0), e0 + u * (e1 - e0), y0 + u * wrap_angle(y1 - y0)

    def errors(self, t_from: float, t_to: float) -> np.ndarray:
        out = []
        for t, n, e in self.ekf:
            if t_from <= t <= t_to and (tr := self.truth_at(t)) is not None:
                out.append(math.hypot(n - tr[0], e - tr[1]))
        return np.array(out)

    def yaw_errors(self, t_from: float, t_to: float) -> np.ndarray:
        out = []
        for t, yaw in self.att:
            if t_from <= t <= t_to and (tr := self.truth_at(t)) is not None:
                out.append(abs(wrap_angle(yaw - tr[2])))
        return np.array(out)

    def flags_between(self, t_from: float, t_to: float) -> list[int]:
        return [f for t, f in self.flags if t_from <= t <= t_to]


class GateLink:
    """The real TCP link to SITL, with a switch that drops everything (the link 'fails')."""

    def __init__(self, url: str):
        from colloc.mavlink import codec
        from colloc.transport.pose_out import _Link

        self._link = _Link(url)
        self._codec = codec
        self.up = True
        self.on_odometry = None

    def write(self, frame: bytes) -> bool:
        if not self.up:
            return False
        if self.on_odometry is not None and len(frame) > 100:
            m = self._codec.decode(frame)
            if m is not None and m.get_type() == "ODOMETRY":
                self.on_odometry(m)
        return self._link.write(frame)

    def read(self) -> bytes:
        data = self._link.read()
        return data if self.up else b""

    def fileno(self):
        return self._link.fileno()

    def close(self) -> None:
        self._link.close()


def _pos_ok(flags: int) -> bool:
    return bool(flags & EKF_POS_HORIZ_ABS) and bool(flags & EKF_POS_HORIZ_REL)


@pytest.fixture(scope="module")
def story(tmp_path_factory):
    with sitl_mod.Sitl(tmp_path_factory.mktemp("sitl"), params=SITL_PARAMS) as s:
        st = Story(s)
        try:
            r = st.results = {}
            # 1. boot: stream from the start; EKF3 takes the pose once it has initialised
            st.run(40.0, until=lambda: any("using external nav" in t for _, t in s.statustext))
            t_ext = next((t for t, x in s.statustext if "using external nav" in x), None)
            r["first_pose_s"], r["extnav_s"] = st.first_pose_s, t_ext
            r["ap_ms"] = (st.first_pose_ap_ms, st.extnav_ap_ms)
            st.run(3.0)
            r["flags_after_acceptance"] = st.flags_between(time.monotonic() - 1.5, 1e18)
            r["origin"] = st.streamer.autopilot_origin
            r["origin_sent"] = st.streamer.sent["set_gps_global_origin"]
            r["system_time"] = (s.last.get("SYSTEM_TIME"), s.arrival_unix_us.get("SYSTEM_TIME"))
            r["timesync_offset_us"] = st.streamer.timesync.offset_us
            r["timesync_rtt_ns"] = st.streamer.timesync.rtt_ns
            # 2. following: drive a wide curve at ~0.5 m/s (RC override, MANUAL)
            s.arm()
            st.rc = (1540, 1550)
            t_drive = time.monotonic()
            st.run(18.0)
            r["follow_window"] = (t_drive + 4.0, time.monotonic())
            st.rc = (1500, 1500)
            st.run(3.0)
            # 3. observations stop for 15 s (the engine coasts, then withdraws the pose)
            t_loss = time.monotonic()
            st.observe = False
            st.run(15.0)
            t_back = time.monotonic()
            st.observe = True
            st.run(10.0)
            r["loss"] = (t_loss, t_back, time.monotonic())
            # 4. the link drops for 15 s while the rover drives
            st.rc = (1500, 1550)
            t_drop = time.monotonic()
            st.link.up = False
            st.run(15.0)
            st.link.up = True
            t_up = time.monotonic()
            st.rc = (1500, 1500)
            st.run(8.0)
            r["drop"] = (t_drop, t_up, time.monotonic())
            r["statustext"] = list(s.statustext)
        finally:
            st.streamer.close()
        yield st


def test_acceptance_ekf3_uses_colloc_within_5_s_of_the_first_pose(story):
    r = story.results
    assert r["extnav_s"] is not None, "EKF3 never reported using external nav data"
    # in the autopilot's own (simulated) time, so a slow host does not stretch it; the EKF's
    # start-up (IMU calibration, tilt alignment) is inside the bound
    first_ms, ext_ms = r["ap_ms"]
    print(f"EKF3 using external nav {(ext_ms - first_ms) / 1000:.2f} s (autopilot time) "
          f"after the first pose")
    assert (ext_ms - first_ms) / 1000.0 <= 5.0 + 0.2  # + the 10 Hz time stamps' granularity
    flags = r["flags_after_acceptance"]
    assert flags and all(_pos_ok(f) for f in flags), [hex(f) for f in flags]


def test_colloc_sets_the_ekf_origin_the_autopilot_lacked(story):
    r = story.results
    assert r["origin_sent"] >= 1
    assert r["origin"] is not None, "the autopilot never reported GPS_GLOBAL_ORIGIN"
    lat, lon, alt = r["origin"]
    assert lat == pytest.approx(sitl_mod.HOME_LLA[0], abs=1e-6)
    assert lon == pytest.approx(sitl_mod.HOME_LLA[1], abs=1e-6)
    assert alt == pytest.approx(sitl_mod.HOME_LLA[2], abs=0.01)
    texts = [t for _, t in r["statustext"]]
    assert any("origin set" in t for t in texts)


def test_timesync_offset_matches_the_autopilot_clock(story):
    r = story.results
    st, unix_then = r["system_time"]
    assert r["timesync_offset_us"] is not None, "no TIMESYNC answers from ArduPilot"
    # SYSTEM_TIME's time_boot_ms, read against our clock on arrival (a few ms of transport)
    expected_us = st.time_boot_ms * 1000 - unix_then
    assert abs(r["timesync_offset_us"] - expected_us) < 100_000
    assert r["timesync_rtt_ns"] < 100_000_000


def test_following_ekf_position_and_yaw_follow_the_simulator_truth(story):
    t0, t1 = story.results["follow_window"]
    err = story.errors(t0, t1)
    assert len(err) > 100
    moved = [r for r in story.truth if t0 <= r[0] <= t1]
    steps = zip(moved[:-1], moved[1:], strict=True)
    dist = sum(math.hypot(b[1] - a[1], b[2] - a[2]) for a, b in steps)
    assert dist / (t1 - t0) > 0.3, "the rover did not drive"
    median, p95 = float(np.median(err)), float(np.percentile(err, 95))
    print(f"EKF vs truth while driving: median {median:.3f} m, p95 {p95:.3f} m, n={len(err)}")
    assert median <= 0.05 and p95 <= 0.15
    yaw = story.yaw_errors(t0, t1)
    print(f"EKF yaw vs truth: median {math.degrees(np.median(yaw)):.2f} deg, "
          f"p95 {math.degrees(np.percentile(yaw, 95)):.2f} deg")
    assert math.degrees(np.median(yaw)) <= 3.0


def test_observations_stop_15_s_then_the_ekf_recovers(story):
    t_loss, t_back, t_end = story.results["loss"]
    q = [(t, v) for t, v in story.qualities if t_loss <= t <= t_back]
    # the engine coasts: first a valid pose, then the coasted one (quality 1), then none (-1)
    kinds = [2 if v >= 2 else v for _, v in q]
    assert kinds[0] == 2 and kinds[-1] == -1 and 1 in kinds
    first_minus = next(t for t, v in q if v == -1)
    during = story.errors(t_loss, t_back)
    print(f"EKF vs truth during the loss: max {np.max(during):.2f} m; flags "
          f"{sorted({hex(f) for f in story.flags_between(t_loss, t_back)})}")
    print(f"coasting quality 1 for {first_minus - next(t for t, v in q if v == 1):.1f} s, "
          f"then -1 for {t_back - first_minus:.1f} s")
    # what docs/autopilot.md says: the EKF dead-reckons and gives up horizontal position
    assert any(not _pos_ok(f) for f in story.flags_between(first_minus, t_back))
    texts = [x for t, x in story.results["statustext"] if t_loss <= t <= t_end]
    print(f"STATUSTEXT during loss and recovery: {texts}")
    # back: the engine re-initialised the track, so the sent reset_counter went up
    r_before = [r for t, r in story.resets if t < t_back][-1]
    r_after = [r for t, r in story.resets if t > t_back + 5.0][0]
    assert r_after > r_before
    back = [t for t, n, e in story.ekf if t > t_back and (tr := story.truth_at(t)) is not None
            and math.hypot(n - tr[0], e - tr[1]) < 0.15]
    print(f"EKF within 0.15 m {back[0] - t_back:.2f} s after observations resumed "
          f"(reset_counter {r_before} -> {r_after})")
    err = story.errors(t_back + 5.0, t_end)
    assert len(err) > 20 and float(np.percentile(err, 95)) <= 0.15
    assert all(_pos_ok(f) for f in story.flags_between(t_back + 5.0, t_end))


def test_link_drops_15_s_while_driving_then_the_ekf_reacquires(story):
    t_drop, t_up, t_end = story.results["drop"]
    during = story.errors(t_up - 1.0, t_up)
    after = story.errors(t_up + 3.0, t_end)
    back = [t for t, n, e in story.ekf if t > t_up and (tr := story.truth_at(t)) is not None
            and math.hypot(n - tr[0], e - tr[1]) < 0.15]
    print(f"at the end of the drop the EKF was {np.max(during):.2f} m off, within 0.15 m "
          f"{back[0] - t_up:.2f} s after the link returned; 3 s after, p95 "
          f"{np.percentile(after, 95):.3f} m")
    assert len(after) > 20 and float(np.percentile(after, 95)) <= 0.15
    assert all(_pos_ok(f) for f in story.flags_between(t_up + 3.0, t_end))
