"""The observation bus: units publish signed COLLOC_OBSERVATION frames over UDP; every fusion
node listens.

Endpoints: ``udpbcast:ADDR:PORT`` (default: broadcast on :data:`DEFAULT_PORT`),
``mcast:GROUP:PORT``, ``udpout:HOST:PORT``; listeners bind ``udpin:HOST:PORT`` or
``mcast:GROUP:PORT``.

The listener's socket is non-blocking and each poll reads at most ``max_datagrams`` datagrams,
so a flood costs bounded time per poll. Each frame's HMAC is checked statelessly
(:class:`~colloc.mavlink.signing.SignatureVerifier`) before any state changes; a forged frame
is counted and forgotten, never returned and never able to poison replay state.
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections import Counter
from dataclasses import dataclass

from colloc.errors import ConfigError, PacketError
from colloc.mavlink import codec, dialect
from colloc.mavlink.signing import SignatureVerifier, Verdict, bump_timestamp, setup_signing
from colloc.types import Observation

DEFAULT_PORT = 14660
DEFAULT_ENDPOINT = f"udpbcast:255.255.255.255:{DEFAULT_PORT}"
DEFAULT_BIND = f"udpin:0.0.0.0:{DEFAULT_PORT}"
COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
DEFAULT_LINK_ID = 1
COUNTER_NAMES = ("accepted", "unsigned", "bad_signature", "replayed", "malformed", "other")


@dataclass(frozen=True)
class Endpoint:
    kind: str  # "udpout" | "udpbcast" | "mcast" | "udpin"
    host: str
    port: int


def parse_endpoint(url: str) -> Endpoint:
    """Parse ``kind:HOST:PORT``; raises ConfigError."""
    parts = url.split(":")
    if len(parts) != 3 or parts[0] not in ("udpout", "udpbcast", "mcast", "udpin", "udp"):
        raise ConfigError(f"endpoint {url!r}: expected udpout|udpbcast|mcast|udpin:HOST:PORT")
    kind = "udpin" if parts[0] == "udp" else parts[0]
    try:
        port = int(parts[2])
    except ValueError:
        raise ConfigError(f"endpoint {url!r}: port is not a number") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"endpoint {url!r}: port out of range")
    return Endpoint(kind, parts[1] or "0.0.0.0", port)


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
            ep = parse_endpoint(url)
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

    def send(self, obs: Observation, flags: int = codec.FLAGS_MEASURED) -> None:
        self._send_frame(self.encode(obs, flags))

    def send_odometry(self, t_us: int, v_mps: float, omega_radps: float) -> None:
        """Send COLLOC_ODOMETRY: this robot's wheel odometry (forward speed, yaw rate)."""
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            raise PacketError(f"odometry must be finite, got {v_mps}, {omega_radps}")
        msg = self._mav.colloc_odometry_encode(int(t_us), float(v_mps), float(omega_radps),
                                               self._mav.srcSystem)
        self._send_frame(pack(self._mav, msg))

    def send_status(
        self,
        *,
        time_us: int | None = None,
        frames: int = 0,
        observations: int = 0,
        lidar_faults: int = 0,
        servo_faults: int = 0,
        camera_faults: int = 0,
        rejected: int = 0,
        frame_rate_hz: float = 0.0,
        obs_rate_hz: float = 0.0,
        state: int = 0,
        targets_tracked: int = 0,
    ) -> None:
        """Send COLLOC_UNIT_STATUS (counters saturate at 2**32 - 1)."""
        cap = 2**32 - 1
        t = time.time_ns() // 1000 if time_us is None else time_us
        msg = self._mav.colloc_unit_status_encode(
            t,
            *(min(int(v), cap) for v in (frames, observations, lidar_faults, servo_faults,
                                         camera_faults, rejected)),
            float(frame_rate_hz),
            float(obs_rate_hz),
            self.system_id,
            int(state),
            int(targets_tracked),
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


class ObservationListener:
    """Receives observations from every unit; drops and counts anything not genuine.

    ``poll`` returns only observations whose frame was signed with ``key`` (any frame with a
    valid CRC when ``key`` is None), not replayed, well formed, and whose observer equals the
    frame's system id. Genuine non-observation messages (unit status...) go to ``messages``.
    """

    def __init__(
        self,
        bind: str = DEFAULT_BIND,
        key: bytes | None = None,
        *,
        max_datagrams: int = 4096,
        rcvbuf_bytes: int = 4 << 20,
        tlog=None,
        clock=time.time,
    ):
        ep = parse_endpoint(bind)
        if ep.kind not in ("udpin", "mcast"):
            raise ConfigError(f"listener endpoint {bind!r}: use udpin:HOST:PORT or mcast:G:PORT")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # several fusion nodes on one host share the broadcast port
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        if ep.kind == "mcast":
            self._sock.bind(("", ep.port))
            group = socket.inet_aton(ep.host) + socket.inet_aton("0.0.0.0")
            self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group)
        else:
            self._sock.bind((ep.host, ep.port))
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self._verifier = SignatureVerifier(key, clock) if key is not None else None
        self._max = max_datagrams
        self._tlog = tlog
        self.counters: Counter = Counter({name: 0 for name in COUNTER_NAMES})
        self.messages: list = []  # genuine non-observation messages since the last poll
        self.arrivals: list = []  # observations and those messages, in arrival (= tlog) order
        self.last_rx: dict[int, float] = {}  # system id -> monotonic time of last genuine frame

    def _handle(self, frame: bytes, out: list[Observation]) -> None:
        if self._verifier is not None:
            verdict = self._verifier.check(frame)
            if verdict is not Verdict.ACCEPT:
                self.counters[verdict.name.lower()] += 1
                return
        try:
            msg = codec.decode(frame)
            sysid = frame[5] if frame[0] == codec.MAGIC_V2 else frame[3]
            if msg.get_msgId() == dialect.load().MAVLINK_MSG_ID_COLLOC_OBSERVATION:
                obs = codec.observation_from_message(msg, sysid)
            else:
                obs = None
        except PacketError:
            self.counters["malformed"] += 1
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

    def poll(self, timeout_s: float = 0.0) -> list[Observation]:
        """Read what has arrived (waiting up to ``timeout_s`` for the first datagram)."""
        out: list[Observation] = []
        self.messages = []
        self.arrivals = []
        if timeout_s > 0.0:
            select.select([self._sock], [], [], timeout_s)
        recv = self._sock.recv
        for _ in range(self._max):
            try:
                datagram = recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            frames, garbage = codec.split_frames(datagram)
            self.counters["malformed"] += garbage
            for frame in frames:
                self._handle(frame, out)
        return out

    def close(self) -> None:
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
