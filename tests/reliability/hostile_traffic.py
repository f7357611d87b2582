"""The hostile traffic mix of tests/reliability, as its own process (it must not share the hub's
interpreter: that would measure the GIL, not the hub).

``python hostile_traffic.py PORT KEY_HEX CAPTURED_FILE DURATION_S OUT_JSON [SCALE]`` sends, for
DURATION_S, each kind of bad datagram at its own rate to 127.0.0.1:PORT, then writes how many of
each it sent (and the listener counter each must land in, and how many counts one datagram
makes) to OUT_JSON. CAPTURED_FILE holds genuine frames (length-prefixed) to replay.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import sys
import time

from colloc.mavlink import codec, dialect
from colloc.mavlink.signing import setup_signing, signing_timestamp
from colloc.transport.bus import pack

# kind -> (datagrams per second, listener counter, counts per datagram)
MIX = {
    "garbage": (2000, "malformed", 1),  # random-looking bytes without a magic byte
    "truncated": (100, "malformed", 1),  # the first 20 bytes of a signed frame
    "unsigned": (300, "unsigned", 1),  # a spoofed unit without the key
    "wrong_key": (300, "bad_signature", 1),
    "replayed": (100, "replayed", 1),  # genuine frames captured earlier
    "mavlink1": (100, "ignored_type", 1),  # MAVLink 1 HEARTBEAT
    "other_type": (100, "ignored_type", 1),  # signed FUSED_POSE claiming another robot's pose
    "range_zero": (20, "bad_range", 1),  # a key holder's lidar glitch
    "range_huge": (20, "bad_range", 1),
    "nan": (20, "nonfinite", 1),
    "neg_variance": (20, "bad_variance", 1),
    "future_signing": (20, "future_timestamp", 1),  # a signing timestamp a year ahead
    "capture_future": (20, "capture_future", 1),  # a capture time an hour ahead
    "capture_stale": (20, "capture_stale", 1),
    # 65 kB of fake-signed frames, each a new stream: 64 HMACs (cap) then counted oversize
    "oversize": (50, "bad_signature+oversize", 65),
}


def _now_us() -> int:
    return time.time_ns() // 1000


def _mav(system_id: int, component: int, key: bytes | None, link_id: int = 7):
    mav = dialect.load().MAVLink(None, srcSystem=system_id, srcComponent=component)
    if key is not None:
        setup_signing(mav, key, link_id)
    return mav


def _observation(mav, t_us, rng=5.0, brg=0.3, vr=1e-4, vb=1e-5, observer=1, target=2):
    return pack(mav, mav.colloc_observation_encode(t_us, rng, brg, vr, vb, observer, target,
                                                   codec.FLAGS_MEASURED))


class Mix:
    def __init__(self, key: bytes, captured: list[bytes]):
        wrong = bytes(range(100, 132))
        self.plain = _mav(1, 191, None)
        self.forged = _mav(1, 191, wrong)
        self.holder = _mav(1, 200, key)  # a key holder (faulty unit) on its own stream
        self.future = _mav(1, 201, key)
        self.other = _mav(2, 191, key, link_id=8)
        self.v1 = dialect.load().MAVLink(None, srcSystem=3, srcComponent=1)
        self.captured = captured
        self._i = 0
        self._oversize_mav = _mav(1, 0, wrong, link_id=9)
        self._oversize: bytes | None = None
        self._n = 0

    def frame(self, kind: str) -> bytes:
        self._n += 1
        t = _now_us()
        if kind == "garbage":
            return bytes(((self._n * 37 + i * 11) % 200) + 1 for i in range(60))  # no 0xFD/0xFE
        if kind == "truncated":
            return _observation(self.holder, t)[:20]
        if kind == "unsigned":
            return _observation(self.plain, t)
        if kind == "wrong_key":
            return _observation(self.forged, t)
        if kind == "replayed":
            self._i = (self._i + 1) % len(self.captured)
            return self.captured[self._i]
        if kind == "mavlink1":
            hb = self.v1.heartbeat_encode(6, 8, 0, 0, 4)
            return bytes(hb.pack(self.v1, force_mavlink1=True))
        if kind == "other_type":
            return pack(self.other, self.other.colloc_fused_pose_encode(
                t, t, 50.0, 50.0, 0.0, [1e-4] * 6, 0.0, 0.0, 2, 0, 1))
        if kind == "range_zero":
            return _observation(self.holder, t, rng=0.0)
        if kind == "range_huge":
            return _observation(self.holder, t, rng=1e30)
        if kind == "nan":
            return _observation(self.holder, t, rng=math.nan)
        if kind == "neg_variance":
            return _observation(self.holder, t, vr=-1.0)
        if kind == "future_signing":
            self.future.signing.timestamp = signing_timestamp() + 365 * 86400 * 100_000
            msg = self.future.colloc_observation_encode(t, 5.0, 0.3, 1e-4, 1e-5, 1, 2,
                                                        codec.FLAGS_MEASURED)
            return bytes(msg.pack(self.future))  # packed without the wall-clock bump
        if kind == "capture_future":
            return _observation(self.holder, t + 3600 * 10**6)
        if kind == "capture_stale":
            return _observation(self.holder, t - 3600 * 10**6)
        if kind == "oversize":
            # built once: its signing timestamps stay plausible (a new stream may lag a
            # minute) and building ~1000 frames each time would make this process the load
            if self._oversize is None:
                out = bytearray()
                mav = self._oversize_mav
                while len(out) < 65000:
                    mav.srcComponent = (mav.srcComponent + 1) % 256
                    out += _observation(mav, t)
                self._oversize = bytes(out)
            return self._oversize
        raise ValueError(kind)


def main(argv: list[str]) -> int:
    port, key_hex, captured_path, duration_s, out_path = argv[:5]
    scale = float(argv[5]) if len(argv) > 5 else 1.0
    data = open(captured_path, "rb").read()  # noqa: SIM115
    captured, i = [], 0
    while i < len(data):
        (n,) = struct.unpack_from(">H", data, i)
        captured.append(data[i + 2 : i + 2 + n])
        i += 2 + n
    mix = Mix(bytes.fromhex(key_hex), captured)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    target = ("127.0.0.1", int(port))
    sent = dict.fromkeys(MIX, 0)
    sent_bytes = 0
    start = time.monotonic()
    end = start + float(duration_s)
    step_s = 0.01
    while (now := time.monotonic()) < end:
        elapsed = now - start
        for kind, (rate, _counter, _per) in MIX.items():
            due = int(elapsed * rate * scale) + 1
            while sent[kind] < due:
                datagram = mix.frame(kind)
                try:
                    sock.sendto(datagram, target)
                except OSError:
                    break  # our own buffer full: not sent, not counted
                sent[kind] += 1
                sent_bytes += len(datagram)
        time.sleep(max(0.0, step_s - (time.monotonic() - now)))
    sock.close()
    with open(out_path, "w") as f:
        json.dump({"sent": sent, "bytes": sent_bytes, "duration_s": time.monotonic() - start,
                   "mix": {k: list(v) for k, v in MIX.items()}}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
