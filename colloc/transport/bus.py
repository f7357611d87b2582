"""The observation bus: units publish signed COLLOC_OBSERVATION frames over UDP; every fusion
node listens.

Endpoints: ``udpbcast:ADDR:PORT`` (default: broadcast on :data:`DEFAULT_PORT`),
``mcast:GROUP:PORT``, ``udpout:HOST:PORT``; listeners bind ``udpin:HOST:PORT`` or
``mcast:GROUP:PORT``.

The listener's socket is non-blocking and each poll reads at most ``max_datagrams`` datagrams
(and for at most ``budget_s``), at most ``max_frames_per_datagram`` frames of each, so a flood
costs bounded time per poll. Cheap checks (message type, length, signing timestamp) come before
each frame's HMAC, which is checked statelessly
(:class:`~colloc.mavlink.signing.SignatureVerifier`) before any state changes; a forged frame
is counted and forgotten, never returned and never able to poison replay state. Every drop is
counted by reason in ``counters`` (see :data:`COUNTER_NAMES`); the kernel's own drops (a full
receive buffer) are read by :meth:`ObservationListener.kernel_drops`.
"""

from __future__ import annotations

import math
import operator
import os
import select
import socket
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from colloc.base.config import Endpoint
from colloc.base.config import parse_endpoint as _parse_endpoint
from colloc.base.errors import ConfigError, PacketError
from colloc.base.types import Observation, TrackState
from colloc.mavlink import codec, dialect
from colloc.mavlink.signing import SignatureVerifier, Verdict, bump_timestamp, setup_signing

DEFAULT_PORT = 14660
DEFAULT_ENDPOINT = f"udpbcast:255.255.255.255:{DEFAULT_PORT}"
DEFAULT_BIND = f"udpin:0.0.0.0:{DEFAULT_PORT}"
COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
DEFAULT_LINK_ID = 1
# accepted: observations returned; other: genuine messages of another accepted type; the rest
# are drops by reason (signing; framing; values no unit can measure; a unit status whose state
# is no COLLOC_TRACK_STATE; capture time outside the window around receive time; a type this
# listener does not take; frames beyond the per-datagram cap, counted once per datagram)
COUNTER_NAMES = ("accepted", "other", "unsigned", "bad_signature", "replayed",
                 "future_timestamp", "malformed", "nonfinite", "bad_range", "bad_bearing",
                 "bad_variance", "bad_unit_id", "bad_state", "capture_future", "capture_stale",
                 "ignored_type", "oversize")
DROP_NAMES = COUNTER_NAMES[2:]
_TRACK_STATES = frozenset(int(s) for s in TrackState)
_COUNTER_CAP = 2**32 - 1  # COLLOC_UNIT_STATUS counters are uint32


def track_state(value) -> TrackState:
    """A COLLOC_UNIT_STATUS ``state`` as the TrackState it names; PacketError for a value the
    dialect's COLLOC_TRACK_STATE does not have."""
    try:
        v = operator.index(value)  # an int, IntEnum or numpy integer; not a float
    except TypeError:
        v = None
    if v in _TRACK_STATES:
        return TrackState(v)
    names = ", ".join(f"{s.value} {s.name}" for s in TrackState)
    raise PacketError(f"unit status state must be a COLLOC_TRACK_STATE ({names}), got {value!r}")


@dataclass(frozen=True)
class UnitStatus:
    """A unit's health as COLLOC_UNIT_STATUS carries it (sent at 1 Hz; the hub keeps the latest
    per unit). ``state`` is a TrackState (an int naming one is converted; any other value is a
    PacketError). ``time_us`` None: stamped when sent. ``unit_id`` is the sender's: None on the
    sending side, where the publisher's system id goes out."""

    state: TrackState = TrackState.IDLE
    frames: int = 0
    observations: int = 0
    lidar_faults: int = 0
    servo_faults: int = 0
    camera_faults: int = 0
    rejected: int = 0
    frame_rate_hz: float = 0.0
    obs_rate_hz: float = 0.0
    targets_tracked: int = 0
    time_us: int | None = None
    unit_id: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "state", track_state(self.state))

    @classmethod
    def from_message(cls, msg) -> UnitStatus:
        """A received COLLOC_UNIT_STATUS; PacketError when its state is unknown."""
        return cls(state=msg.state, frames=msg.frames,
                   observations=msg.observations, lidar_faults=msg.lidar_faults,
                   servo_faults=msg.servo_faults, camera_faults=msg.camera_faults,
                   rejected=msg.rejected, frame_rate_hz=msg.frame_rate_hz,
                   obs_rate_hz=msg.obs_rate_hz, targets_tracked=msg.targets_tracked,
                   time_us=msg.time_us, unit_id=msg.unit_id)

    def counters(self) -> tuple[int, ...]:
        """The six uint32 counters in wire order, saturated at 2**32 - 1."""
        return tuple(min(int(v), _COUNTER_CAP) for v in (
            self.frames, self.observations, self.lidar_faults, self.servo_faults,
            self.camera_faults, self.rejected))


BUS_KINDS = ("udpout", "udpbcast", "mcast", "udpin")


def parse_endpoint(url: str, *, udp_means: str | None = "udpin") -> Endpoint:
    """Parse a bus endpoint (colloc.base.config's grammar, the UDP kinds); raises ConfigError.
    The old ``udp:`` meant a listener here: accepted as ``udpin:`` with a FutureWarning."""
    return _parse_endpoint(url, BUS_KINDS, udp_means=udp_means)


def pack(mav, msg) -> bytes:
    """Encode ``msg`` with ``mav``'s sequence and signing state, as MAVLink.send does."""
    bump_timestamp(mav)
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    return bytes(buf)


class ObservationPublisher:
    """Sends this unit's observations (and status) to every endpoint, signed when ``key`` is set.

    Parameters
    ----------
    endpoints : list of str, optional
        Default ``[DEFAULT_ENDPOINT]`` (broadcast on the fixed port).
    key : bytes or None
        32-byte swarm key; None sends unsigned (only for a closed bench).
    system_id : int
        This unit's id (1..255); receivers require it to equal the observation's observer.
    """

    def __init__(
        self,
        endpoints: list[str] | None = None,
        key: bytes | None = None,
        system_id: int = 1,
        component_id: int = COMPONENT_ID,
        link_id: int = DEFAULT_LINK_ID,
        tlog=None,
    ):
        if not 0 < system_id < 256:
            raise ConfigError(f"system_id must be 1..255, got {system_id}")
        mod = dialect.load()
        self.system_id = system_id
        self._mav = mod.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if key is not None:
            setup_signing(self._mav, key, link_id)
        self._targets = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for url in endpoints or [DEFAULT_ENDPOINT]:
            ep = parse_endpoint(url, udp_means=None)  # the old udp: meant listen: not here
            if ep.kind == "udpin":
                raise ConfigError(f"{url!r} is a listening endpoint; publishers send")
            if ep.kind == "udpbcast":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            if ep.kind == "mcast":
                self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
                self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            self._targets.append((ep.host, ep.port))
        self._tlog = tlog
        self.sent = 0
        self.send_errors = 0
        self.refused: Counter = Counter()  # observations not sent, by reason

    def _send_frame(self, frame: bytes) -> None:
        for target in self._targets:
            try:
                self._sock.sendto(frame, target)
            except OSError:
                # a full buffer or an unreachable peer must not stop the unit; counted
                self.send_errors += 1
        if self._tlog is not None:
            self._tlog.write(frame)
        self.sent += 1

    def encode(self, obs: Observation, flags: int = codec.FLAGS_MEASURED) -> bytes:
        """The signed frame for ``obs`` (advances the sequence and signing timestamp)."""
        if obs.observer_id != self.system_id:
            raise ConfigError(
                f"publisher of unit {self.system_id} cannot send unit {obs.observer_id}'s data"
            )
        return pack(self._mav, codec.observation_message(self._mav, obs, flags))

    def send(self, obs: Observation, flags: int = codec.FLAGS_MEASURED) -> bool:
        """Send one observation; False when refused (values no unit can measure, e.g. range 0
        from a lidar glitch): counted in ``refused`` by reason and told once per reason on
        stderr, so a glitch never stops the unit. ``encode`` raises instead."""
        try:
            frame = self.encode(obs, flags)
        except codec.ImplausibleObservation as exc:
            if not self.refused[exc.reason]:
                print(f"colloc: unit {self.system_id}: observation not sent: {exc} "
                      f"(counted as refused[{exc.reason!r}])", file=sys.stderr)
            self.refused[exc.reason] += 1
            return False
        self._send_frame(frame)
        return True

    def send_odometry(self, t_us: int, v_mps: float, omega_radps: float) -> None:
        """Send COLLOC_ODOMETRY: this robot's wheel odometry (forward speed, yaw rate)."""
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            raise PacketError(f"odometry must be finite, got {v_mps}, {omega_radps}")
        msg = self._mav.colloc_odometry_encode(int(t_us), float(v_mps), float(omega_radps),
                                               self._mav.srcSystem)
        self._send_frame(pack(self._mav, msg))

    def send_status(self, status: UnitStatus) -> None:
        """Send COLLOC_UNIT_STATUS from this unit (counters saturate at 2**32 - 1)."""
        t = time.time_ns() // 1000 if status.time_us is None else status.time_us
        msg = self._mav.colloc_unit_status_encode(
            t,
            *status.counters(),
            float(status.frame_rate_hz),
            float(status.obs_rate_hz),
            self.system_id,
            int(status.state),
            int(status.targets_tracked),
        )
        self._send_frame(pack(self._mav, msg))

    def send_message(self, msg) -> None:
        """Send any message of the dialect (e.g. COLLOC_FUSED_POSE for monitors)."""
        self._send_frame(pack(self._mav, msg))

    @property
    def mav(self):
        return self._mav

    def close(self) -> None:
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _proc_udp_drops(inode: int) -> int | None:
    """The kernel's drop count for the UDP socket with this inode (Linux /proc), or None."""
    try:
        with open("/proc/net/udp") as f:
            lines = f.readlines()[1:]
    except OSError:
        return None
    for line in lines:
        cols = line.split()
        if len(cols) >= 13 and cols[9] == str(inode):
            return int(cols[12])
    return None


def _bound_socket(bind: str) -> socket.socket:
    """A UDP socket bound to a listener endpoint (``udpin:HOST:PORT``, or ``mcast:G:PORT``
    joined); ConfigError when the endpoint is not one or cannot be bound."""
    ep = parse_endpoint(bind)
    if ep.kind not in ("udpin", "mcast"):
        raise ConfigError(f"listener endpoint {bind!r}: use udpin:HOST:PORT or mcast:G:PORT")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # several fusion nodes on one host share the broadcast port
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        if ep.kind == "mcast":
            sock.bind(("", ep.port))
            group = socket.inet_aton(ep.host) + socket.inet_aton("0.0.0.0")
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group)
        else:
            sock.bind((ep.host, ep.port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"cannot listen on {bind!r}: {exc.strerror or exc} (is the "
                          f"address one of this host's, and the port free?)") from None
    return sock


@dataclass(frozen=True)
class ListenerConfig:
    """What an :class:`ObservationListener` takes and how much work one poll may do.

    Parameters
    ----------
    max_datagrams : int
        Datagrams read per poll at most (a flood costs bounded time per poll).
    max_frames_per_datagram : int
        Frames parsed per datagram at most (a unit sends one); beyond, counted ``oversize``.
    rcvbuf_bytes : int
        The socket's receive buffer asked for (beyond net.core.rmem_max if privileged).
    accept_types : frozenset of message ids, optional
        Other types are dropped and counted (``ignored_type``) before any HMAC; None takes all.
    capture_window_s : (past_s, future_s), optional
        Observations (and COLLOC_ODOMETRY) captured outside this window around ``clock_us()``
        are dropped (``capture_stale``, ``capture_future``); None: no window.
    future_tolerance_s : float, optional
        A signing timestamp further ahead of the clock is refused (``future_timestamp``); the
        peers' clocks must be synchronised: the hub's units are; an autopilot's may not be, so
        the default is no bound.
    """

    max_datagrams: int = 4096
    max_frames_per_datagram: int = 64
    rcvbuf_bytes: int = 4 << 20
    accept_types: frozenset[int] | None = None
    capture_window_s: tuple[float, float] | None = None
    future_tolerance_s: float | None = None

    def __post_init__(self):
        for name in ("max_datagrams", "max_frames_per_datagram", "rcvbuf_bytes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        if self.accept_types is not None:
            object.__setattr__(self, "accept_types", frozenset(self.accept_types))
        if self.capture_window_s is not None:
            window = tuple(float(v) for v in self.capture_window_s)
            if len(window) != 2 or not all(math.isfinite(v) and v >= 0.0 for v in window):
                raise ConfigError(f"capture_window_s is (past_s, future_s), two finite numbers "
                                  f">= 0, got {self.capture_window_s!r}")
            object.__setattr__(self, "capture_window_s", window)


class ObservationListener:
    """Receives observations from every unit; drops and counts anything not genuine.

    ``poll`` returns only observations whose frame was signed with ``key`` (any frame with a
    valid CRC when ``key`` is None), not replayed, well formed, with values a unit can measure
    (:func:`colloc.mavlink.codec.observation_problem`), whose observer equals the frame's system
    id and, with ``config.capture_window_s``, whose capture time is within that window around
    ``clock_us()``. Genuine non-observation messages (unit status...) go to ``messages``; a
    COLLOC_UNIT_STATUS whose state is no COLLOC_TRACK_STATE is dropped (``bad_state``). What
    else is taken, and how much one poll reads: ``config`` (:class:`ListenerConfig`). ``clock``
    (Unix seconds) checks signing timestamps; ``signing_state`` is the file the replay state is
    kept in across restarts. Only what passes every check is written to ``tlog``.
    """

    def __init__(
        self,
        bind: str = DEFAULT_BIND,
        key: bytes | None = None,
        config: ListenerConfig | None = None,
        *,
        tlog=None,
        clock=time.time,
        clock_us: Callable[[], int] | None = None,
        signing_state: str | None = None,
    ):
        config = ListenerConfig() if config is None else config
        self.config = config
        self._sock = _bound_socket(bind)
        self.rcvbuf_requested = config.rcvbuf_bytes
        self.rcvbuf_bytes = self._size_rcvbuf(config.rcvbuf_bytes)
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self._inode = os.fstat(self._sock.fileno()).st_ino
        self._verifier = SignatureVerifier(key, clock, state_path=signing_state,
                                           future_tolerance_s=config.future_tolerance_s) \
            if key is not None else None
        self._max = config.max_datagrams
        self._max_frames = config.max_frames_per_datagram
        self._tlog = tlog
        self._accept = config.accept_types
        window = config.capture_window_s
        self._window_us = None if window is None else (int(window[0] * 1e6),
                                                       int(window[1] * 1e6))
        self._clock_us = clock_us or (lambda: time.time_ns() // 1000)
        mod = dialect.load()
        self._obs_id = mod.MAVLINK_MSG_ID_COLLOC_OBSERVATION
        self._odo_id = mod.MAVLINK_MSG_ID_COLLOC_ODOMETRY
        self._status_id = mod.MAVLINK_MSG_ID_COLLOC_UNIT_STATUS
        self.counters: Counter = Counter({name: 0 for name in COUNTER_NAMES})
        self.messages: list = []  # genuine non-observation messages since the last poll
        self.arrivals: list = []  # observations and those messages, in arrival (= tlog) order
        self.last_rx: dict[int, float] = {}  # system id -> monotonic time of last genuine frame

    def _size_rcvbuf(self, want: int) -> int:
        """Ask for ``want`` bytes (beyond net.core.rmem_max if privileged); return what the
        kernel gave (Linux reports twice the usable size)."""
        force = getattr(socket, "SO_RCVBUFFORCE", None)
        try:
            if force is None:
                raise PermissionError
            self._sock.setsockopt(socket.SOL_SOCKET, force, want)
        except PermissionError:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
        return self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped on this socket (receive buffer full), or None where
        the system does not tell (not Linux)."""
        return _proc_udp_drops(self._inode)

    def _window_drop(self, t_us: int) -> str | None:
        if self._window_us is None:
            return None
        now = self._clock_us()
        if t_us > now + self._window_us[1]:
            return "capture_future"
        if t_us < now - self._window_us[0]:
            return "capture_stale"
        return None

    def _message_drop(self, mid: int, msg) -> str | None:
        """Why a genuine message other than an observation is dropped, or None."""
        if mid == self._odo_id:
            return self._window_drop(msg.t_us)
        if mid == self._status_id and msg.state not in _TRACK_STATES:
            return "bad_state"  # no consumer could name it: counted, never passed on
        return None

    def _handle(self, frame: bytes, out: list[Observation]) -> None:
        v2 = frame[0] == codec.MAGIC_V2
        if self._accept is not None:
            # the message id is in the clear: drop unwanted types before the HMAC
            mid = (frame[7] | frame[8] << 8 | frame[9] << 16) if v2 and len(frame) >= 10 \
                else (frame[5] if len(frame) >= 6 else -1)
            if mid not in self._accept:
                self.counters["ignored_type"] += 1
                return
        if self._verifier is not None:
            verdict = self._verifier.check(frame)
            if verdict is not Verdict.ACCEPT:
                self.counters[verdict.name.lower()] += 1
                return
        try:
            msg = codec.decode(frame)
            sysid = frame[5] if v2 else frame[3]
            mid = msg.get_msgId()
            if mid == self._obs_id:
                obs = codec.observation_from_message(msg, sysid)
                drop = self._window_drop(obs.t_capture_us)
            else:
                obs = None
                drop = self._message_drop(mid, msg)
        except codec.ImplausibleObservation as exc:
            self.counters[exc.reason] += 1
            return
        except PacketError:
            self.counters["malformed"] += 1
            return
        if drop is not None:
            self.counters[drop] += 1
            return
        if self._tlog is not None:
            self._tlog.write(frame)
        self.last_rx[sysid] = time.monotonic()
        if obs is None:
            self.counters["other"] += 1
            self.messages.append(msg)
            self.arrivals.append(msg)
        else:
            self.counters["accepted"] += 1
            out.append(obs)
            self.arrivals.append(obs)

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a datagram; True if one is there (nothing is read)."""
        if timeout_s <= 0.0:
            return False
        return bool(select.select([self._sock], [], [], timeout_s)[0])

    def poll(self, timeout_s: float = 0.0, budget_s: float | None = None) -> list[Observation]:
        """Read what has arrived (waiting up to ``timeout_s`` for the first datagram), for at
        most ``budget_s`` of work once reading (what is left stays queued for the next poll)."""
        out: list[Observation] = []
        self.messages = []
        self.arrivals = []
        if timeout_s > 0.0:
            select.select([self._sock], [], [], timeout_s)
        end = None if budget_s is None else time.monotonic() + budget_s
        recv = self._sock.recv
        for i in range(self._max):
            try:
                datagram = recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            frames, garbage = codec.split_frames(datagram, self._max_frames)
            self.counters["malformed"] += garbage
            if len(frames) == self._max_frames and sum(map(len, frames)) < len(datagram):
                self.counters["oversize"] += 1  # a unit sends one frame a datagram
            for frame in frames:
                self._handle(frame, out)
            if end is not None and i % 4 == 3 and time.monotonic() > end:
                break
        if self._verifier is not None:
            self._verifier.maybe_save()
        return out

    def save_signing_state(self) -> None:
        if self._verifier is not None:
            self._verifier.save()

    def close(self) -> None:
        self.save_signing_state()
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
