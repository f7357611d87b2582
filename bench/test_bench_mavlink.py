"""MAVLink benchmarks (loopback). ``make bench`` runs them; the table: ``colloc bench mavlink``.

COLLOC_BENCH_MAVLINK_DURATION sets the rate run's length (default 60 s: long enough for a
rate error of 0.1 % to show as missed or extra messages).
"""

from __future__ import annotations

import os

import pytest

from colloc.base.types import Observation
from colloc.bench.mavlink import BENCH_KEY, bench_flood, bench_rate, bench_throughput
from colloc.mavlink import codec
from colloc.mavlink.signing import SignatureVerifier
from colloc.transport.bus import ObservationPublisher

DURATION_S = float(os.environ.get("COLLOC_BENCH_MAVLINK_DURATION", "60"))


def _once(benchmark, fn, **kw):
    return benchmark.pedantic(fn, kwargs=kw, rounds=1, iterations=1)


@pytest.mark.timeout(DURATION_S + 120)
def test_pose_output_rate_within_5_percent(benchmark):
    r = _once(benchmark, bench_rate, rate_hz=30.0, duration_s=DURATION_S)
    benchmark.extra_info.update(r)
    assert r["within_5pct"], r


def test_hub_keeps_up_with_5000_signed_obs_per_s(benchmark):
    r = _once(benchmark, bench_throughput, rate=5000.0, duration_s=5.0)
    benchmark.extra_info.update({k: v for k, v in r.items() if k != "counters"})
    assert r["no_loss"], r
    assert r["rate_received"] >= 4750.0, r  # 5 % slack for the sender's pacing


def test_flood_of_50000_garbage_packets_per_s_does_not_stop_valid_traffic(benchmark):
    r = _once(benchmark, bench_flood, flood_pps=50000.0, valid_pps=200.0, duration_s=3.0)
    benchmark.extra_info.update({k: v for k, v in r.items() if k != "counters"})
    assert r["valid_fraction"] >= 0.99, r
    assert r["counters"]["accepted"] == r["valid_received"]
    assert r["flood_dropped_counted"] >= 0.9 * r["flood_sent"], r


@pytest.fixture(scope="module")
def frame():
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], BENCH_KEY, system_id=3)
    return pub.encode(Observation(3, 4, 123, 5.0, 0.1, 1e-4, 1e-5))


def test_verify_signature(benchmark, frame):
    # a fresh verifier each round: the same frame twice is a replay
    benchmark(lambda: SignatureVerifier(BENCH_KEY).check(frame))


def test_decode_observation(benchmark, frame):
    benchmark(lambda: codec.observation_from_message(codec.decode(frame), 3))


def test_encode_signed_observation(benchmark):
    pub = ObservationPublisher(["udpout:127.0.0.1:9"], BENCH_KEY, system_id=3)
    obs = Observation(3, 4, 123, 5.0, 0.1, 1e-4, 1e-5)
    benchmark(pub.encode, obs)
