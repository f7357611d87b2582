"""Issue 15, load and resources: kernel drops reported, oversize fake-signed datagrams cost
bounded work before any HMAC, the rate windows stay bounded with --quiet."""

from __future__ import annotations

import os
import socket
import time

import pytest
from mavhelpers import free_udp_port
from test_hostile import raw_observation_frame, signed_mav

from colloc.base.types import Observation
from colloc.hub.node import _Rate
from colloc.mavlink import codec
from colloc.mavlink.signing import signing_timestamp
from colloc.transport.bus import ListenerConfig, ObservationListener, ObservationPublisher


def now_us() -> int:
    return time.time_ns() // 1000


@pytest.mark.skipif(not os.path.exists("/proc/net/udp"), reason="kernel drop count needs Linux")
def test_kernel_drops_are_reported(key):
    """Past the receive buffer the kernel drops datagrams; the listener says how many."""
    lst = ObservationListener("udpin:127.0.0.1:0", key, ListenerConfig(rcvbuf_bytes=4096))
    pub = ObservationPublisher([f"udpout:127.0.0.1:{lst.port}"], key, system_id=1)
    try:
        assert lst.kernel_drops() == 0
        sent = 500
        for i in range(sent):  # nobody reads meanwhile: a 4 kB buffer holds a few dozen
            pub.send(Observation(1, 2, now_us() + i, 5.0, 0.1, 1e-4, 1e-5))
        got = 0
        while True:
            n = len(lst.poll(0.05))
            if n == 0:
                break
            got += n
        drops = lst.kernel_drops()
    finally:
        pub.close()
        lst.close()
    assert 0 < got < sent and drops == sent - got


def _fake_signed_datagram(size: int = 65000) -> bytes:
    """Frames signed with a wrong key, plausible timestamps, one new stream each (component
    ids): each would cost an HMAC; packed to fill one datagram."""
    mav = signed_mav(bytes(32))
    out = bytearray()
    comp = 0
    while len(out) < size - 80:
        comp = (comp + 1) % 256
        mav.srcComponent = comp
        out += raw_observation_frame(mav, now_us(), 5.0, 0.1, 1e-4, 1e-5)
    return bytes(out)


def test_oversize_fake_signed_datagrams_cost_bounded_work(key):
    lst = ObservationListener("udpin:127.0.0.1:0", key)
    good = ObservationPublisher([f"udpout:127.0.0.1:{lst.port}"], key, system_id=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blob = _fake_signed_datagram()
    frames_in_blob = len(codec.split_frames(blob, 10**6)[0])
    try:
        for _ in range(20):
            sock.sendto(blob, ("127.0.0.1", lst.port))
        good.send(Observation(1, 2, now_us(), 5.0, 0.1, 1e-4, 1e-5))
        got = []
        for _ in range(50):
            got += lst.poll(0.05)
            if got:
                break
    finally:
        sock.close()
        good.close()
        lst.close()
    c = lst.counters
    assert len(got) == 1 and c["oversize"] == 20
    # at most 64 HMACs per datagram, not the ~1000 frames each carries
    assert c["bad_signature"] == 20 * 64 < 20 * frames_in_blob


def test_far_future_fake_signed_frames_cost_no_hmac(key, monkeypatch):
    import colloc.mavlink.signing as signing

    calls = []
    real = signing.hashlib.sha256
    monkeypatch.setattr(signing.hashlib, "sha256", lambda b: calls.append(1) or real(b))
    mav = signed_mav(bytes(32))
    mav.signing.timestamp = signing_timestamp() + 10**10
    lst = ObservationListener("udpin:127.0.0.1:0", key,
                              ListenerConfig(future_tolerance_s=5.0))  # as the hub
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(50):
            msg = mav.colloc_observation_encode(now_us(), 5.0, 0.1, 1e-4, 1e-5, 1, 2, 3)
            sock.sendto(bytes(msg.pack(mav)), ("127.0.0.1", lst.port))
        for _ in range(20):
            lst.poll(0.05)
            if lst.counters["future_timestamp"] == 50:
                break
    finally:
        sock.close()
        lst.close()
    assert lst.counters["future_timestamp"] == 50 and calls == []


def test_rate_window_stays_bounded_without_status_lines():
    """--quiet leaked ~32 bytes per observation: windows were trimmed only when printed."""
    rate = _Rate(window_s=5.0)
    t = 0.0
    for _ in range(100_000):  # 1000 s at 100 per second, simulated time
        t += 0.01
        rate.add(t)
    assert len(rate._t) <= 2 * 5.0 * 100 + 1
    assert rate.rate(t) == pytest.approx(100.0, rel=0.01)


def test_receive_buffer_is_sized_and_reported():
    lst = ObservationListener(f"udpin:127.0.0.1:{free_udp_port()}", None,
                              ListenerConfig(rcvbuf_bytes=1 << 20))
    try:
        assert lst.rcvbuf_bytes >= 200_000  # granted (Linux reports twice what it keeps)
    finally:
        lst.close()
