"""Signed observations over real loopback UDP: what is accepted, what is dropped and counted."""

from __future__ import annotations

import struct
import time

import pytest

from colloc.base.errors import ConfigError, PacketError
from colloc.base.types import Observation, TrackState
from colloc.mavlink import codec
from colloc.mavlink.signing import SignatureVerifier, Verdict, signing_timestamp
from colloc.transport.bus import (
    ListenerConfig,
    ObservationListener,
    ObservationPublisher,
    UnitStatus,
    parse_endpoint,
)


def obs(i: int = 0, observer: int = 3, target: int = 4) -> Observation:
    return Observation(observer, target, 1_000_000 + i, 5.5 + 0.01 * (i % 1000), 0.25, 4e-4, 1e-5)


@pytest.fixture
def listener(key):
    lst = ObservationListener("udpin:127.0.0.1:0", key)
    yield lst
    lst.close()


def publisher(listener, key, system_id=3, **kw):
    return ObservationPublisher([f"udpout:127.0.0.1:{listener.port}"], key, system_id, **kw)


def drain(listener, want: int, timeout_s: float = 2.0) -> list[Observation]:
    got, end = [], time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < end:
        got += listener.poll(0.05)
    return got


def test_signed_observations_arrive_intact(listener, key):
    with publisher(listener, key) as pub:
        sent = [obs(i) for i in range(20)]
        for o in sent:
            pub.send(o)
        got = drain(listener, 20)
    assert [g.t_capture_us for g in got] == [o.t_capture_us for o in sent]
    for g, o in zip(got, sent, strict=True):
        assert (g.observer_id, g.target_id) == (3, 4)
        # float32 on the wire
        assert g.range_m == struct.unpack("<f", struct.pack("<f", o.range_m))[0]
        assert g.var_bearing_rad2 == pytest.approx(o.var_bearing_rad2, rel=1e-7)
    assert listener.counters["accepted"] == 20
    assert sum(listener.counters.values()) == 20


def test_unsigned_and_wrong_key_are_dropped_and_counted(listener, key, other_key):
    with publisher(listener, None) as unsigned, publisher(listener, other_key) as forged:
        for i in range(5):
            unsigned.send(obs(i))
            forged.send(obs(i))
        time.sleep(0.05)
        assert drain(listener, 1, timeout_s=0.3) == []
    assert listener.counters["unsigned"] == 5
    assert listener.counters["bad_signature"] == 5
    assert listener.counters["accepted"] == 0


def test_replayed_frame_is_dropped(listener, key):
    with publisher(listener, key) as pub:
        frame = pub.encode(obs())
        pub._send_frame(frame)
        pub._send_frame(frame)
        got = drain(listener, 2, timeout_s=0.3)
    assert len(got) == 1
    assert listener.counters["replayed"] == 1


def test_forged_future_timestamp_does_not_poison_the_stream(key, other_key):
    """pymavlink's check_signature stores the timestamp before the HMAC check; we must not."""
    genuine = ObservationPublisher(["udpout:127.0.0.1:9"], key, 3)
    forger = ObservationPublisher(["udpout:127.0.0.1:9"], other_key, 3)
    forger.mav.signing.timestamp = signing_timestamp() + 10**12  # far future, same stream
    verifier = SignatureVerifier(key)
    assert verifier.check(forger.encode(obs(0))) is Verdict.FUTURE_TIMESTAMP  # before any HMAC
    forger.mav.signing.timestamp = signing_timestamp() + 3 * 100_000  # within the tolerance
    assert verifier.check(forger.encode(obs(1))) is Verdict.BAD_SIGNATURE
    assert verifier.check(genuine.encode(obs(2))) is Verdict.ACCEPT


def test_stale_new_stream_is_rejected(key):
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], key, 3)
    pub.mav.signing.timestamp = signing_timestamp() - 120 * 100_000  # two minutes old
    pub.mav.signing.sign_outgoing = True
    frame = codec.observation_message(pub.mav, obs())
    raw = bytes(frame.pack(pub.mav))  # bypass the wall-clock bump
    assert SignatureVerifier(key).check(raw) is Verdict.REPLAYED


def test_garbage_truncated_and_bad_crc_are_malformed(listener, key):
    import socket

    with publisher(listener, key) as pub:
        good = pub.encode(obs(0))
        bad_crc = bytearray(pub.encode(obs(1)))
        bad_crc[12] ^= 0xFF  # payload changed: signature fails before the CRC is looked at
        truncated = pub.encode(obs(2))[:20]
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        target = ("127.0.0.1", listener.port)
        s.sendto(b"\x00\x11\x22 not mavlink at all", target)
        s.sendto(bytes(bad_crc), target)
        s.sendto(truncated, target)
        s.sendto(b"junk" + good, target)  # leading junk, then a good frame
        s.close()
        got = drain(listener, 1)
        time.sleep(0.05)
        got += listener.poll()
    assert [g.t_capture_us for g in got] == [obs(0).t_capture_us]
    c = listener.counters
    assert c["bad_signature"] == 1
    assert c["malformed"] >= 3
    assert c["accepted"] == 1


def test_observer_must_match_system_id(listener, key):
    with publisher(listener, key, system_id=3) as pub:
        with pytest.raises(ConfigError):
            pub.send(obs(observer=5, target=4))
        # forge the mismatch below the publisher's check: a key holder lying about observer
        msg = codec.observation_message(pub.mav, obs(observer=5, target=4))
        from colloc.transport.bus import pack

        pub._send_frame(pack(pub.mav, msg))
        assert drain(listener, 1, timeout_s=0.3) == []
    assert listener.counters["malformed"] == 1


def test_flood_of_forgeries_does_not_block_later_valid_frames(key, other_key):
    lst = ObservationListener("udpin:127.0.0.1:0", key, ListenerConfig(max_datagrams=256))
    try:
        forged = ObservationPublisher([f"udpout:127.0.0.1:{lst.port}"], other_key, 3)
        good = ObservationPublisher([f"udpout:127.0.0.1:{lst.port}"], key, 3)
        for i in range(2000):
            forged.send(obs(i))
        good.send(obs(9999))
        polls, got = 0, []
        while not got and polls < 50:
            got = lst.poll(0.05)
            polls += 1
        assert [g.t_capture_us for g in got] == [obs(9999).t_capture_us]
        assert lst.counters["bad_signature"] + lst.counters["unsigned"] >= 1000
        assert polls >= 2000 // 256  # bounded work per poll: the flood took several polls
    finally:
        lst.close()


def test_status_messages_are_collected_not_returned(listener, key):
    with publisher(listener, key) as pub:
        pub.send_status(UnitStatus(frames=10, observations=4, lidar_faults=2,
                                   state=TrackState.TRACK, targets_tracked=1, frame_rate_hz=29.5))
        end = time.monotonic() + 2
        while not listener.messages and time.monotonic() < end:
            assert listener.poll(0.05) == []
    (msg,) = listener.messages
    assert (msg.unit_id, msg.frames, msg.lidar_faults, msg.state) == (3, 10, 2, 2)
    assert msg.frame_rate_hz == pytest.approx(29.5)
    status = UnitStatus.from_message(msg)
    assert status.state is TrackState.TRACK and status.unit_id == 3 and status.frames == 10


def test_a_unit_status_with_an_unknown_state_is_a_counted_drop(listener, key):
    with publisher(listener, key) as pub:
        mav = pub.mav
        bad = mav.colloc_unit_status_encode(1, 0, 0, 0, 0, 0, 0, 0.0, 0.0, 3, 7, 0)
        pub.send_message(bad)  # state 7: no COLLOC_TRACK_STATE
        pub.send_status(UnitStatus(state=TrackState.FAULT))
        end = time.monotonic() + 2
        while not listener.messages and time.monotonic() < end:
            listener.poll(0.05)
    assert [m.state for m in listener.messages] == [int(TrackState.FAULT)]
    assert listener.counters["bad_state"] == 1 and listener.counters["other"] == 1


def test_unit_status_takes_only_track_states_and_saturates_its_counters():
    assert UnitStatus(state=2).state is TrackState.TRACK
    with pytest.raises(PacketError, match="COLLOC_TRACK_STATE"):
        UnitStatus(state=5)
    with pytest.raises(PacketError, match="COLLOC_TRACK_STATE"):
        UnitStatus(state=1.0)
    assert UnitStatus(frames=2**40).counters()[0] == 2**32 - 1


def test_listener_config_refuses_nonsense():
    with pytest.raises(ConfigError, match="max_datagrams"):
        ListenerConfig(max_datagrams=0)
    with pytest.raises(ConfigError, match="capture_window_s"):
        ListenerConfig(capture_window_s=(10.0,))
    assert ListenerConfig(accept_types={1, 2}).accept_types == frozenset({1, 2})


def test_unsigned_mode_accepts_unsigned_frames():
    lst = ObservationListener("udpin:127.0.0.1:0", None)
    try:
        with ObservationPublisher([f"udpout:127.0.0.1:{lst.port}"], None, 3) as pub:
            pub.send(obs())
            assert len(drain(lst, 1)) == 1
    finally:
        lst.close()


def test_broadcast_default_endpoint_reaches_a_listener(key):
    from colloc.transport.bus import DEFAULT_ENDPOINT

    lst = ObservationListener("udpin:0.0.0.0:0", key)
    try:
        host = parse_endpoint(DEFAULT_ENDPOINT).host
        with ObservationPublisher([f"udpbcast:{host}:{lst.port}"], key, 3) as pub:
            pub.send(obs())
            assert len(drain(lst, 1)) == 1
    finally:
        lst.close()


@pytest.mark.parametrize("url", ["tcp:1.2.3.4:5", "udpout:host", "udpout:h:port", "udpout:h:70000"])
def test_bad_endpoints_raise(url):
    with pytest.raises(ConfigError):
        parse_endpoint(url)


def test_split_frames_handles_junk_between_frames(key):
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], key, 3)
    a, b = pub.encode(obs(0)), pub.encode(obs(1))
    frames, junk = codec.split_frames(b"xx" + a + b"yyy" + b + a[:10])
    assert frames == [a, b]
    assert junk == 3


def test_multicast_endpoint_round_trip(key):
    from mavhelpers import free_udp_port

    url = f"mcast:239.255.76.67:{free_udp_port()}"
    try:
        lst = ObservationListener(url, key)
    except OSError as exc:  # no multicast-capable interface in this sandbox
        pytest.skip(f"multicast unavailable: {exc}")
    try:
        with ObservationPublisher([url], key, 3) as pub:
            pub.send(obs())
            got = drain(lst, 1)
            if pub.send_errors:
                pytest.skip("multicast send not routable here")
        assert [g.t_capture_us for g in got] == [obs().t_capture_us]
    finally:
        lst.close()


def test_odometry_arrives_signed_and_in_arrival_order_with_observations(listener, key):
    with publisher(listener, key) as pub, publisher(listener, bytes(32), system_id=4) as forger:
        pub.send(obs(0))
        pub.send_odometry(1_000_500, 0.2, -0.05)
        forger.send_odometry(1_000_600, 9.0, 9.0)  # wrong key: dropped
        pub.send(obs(1))
        with pytest.raises(PacketError):
            pub.send_odometry(1_000_700, float("nan"), 0.0)
        arrivals, end = [], time.monotonic() + 2
        while len(arrivals) < 3 and time.monotonic() < end:
            listener.poll(0.05)
            arrivals += listener.arrivals
    kinds = [type(a).__name__ if isinstance(a, Observation) else a.get_type() for a in arrivals]
    assert kinds == ["Observation", "COLLOC_ODOMETRY", "Observation"]
    odo = arrivals[1]
    assert (odo.unit_id, odo.get_srcSystem(), odo.t_us) == (3, 3, 1_000_500)
    assert odo.v_mps == pytest.approx(0.2) and odo.omega_radps == pytest.approx(-0.05)
    assert listener.counters["bad_signature"] == 1
