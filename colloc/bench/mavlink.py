"""``colloc bench mavlink``: pose output rate and jitter, hub throughput, flood resistance.

All on loopback UDP. Senders run in a child process (as a real unit would), the receiver in
this one, so the two do not share an interpreter lock.

    colloc bench mavlink                      # 60 s rate run + 5 s throughput + 3 s flood
    colloc bench mavlink --duration 10 --json
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import socket
import statistics
import time

import numpy as np

from colloc.base.types import Observation, Pose2, PoseEstimate
from colloc.transport.bus import ObservationPublisher
from colloc.transport.pose_out import PoseOutConfig, PoseStreamer

BENCH_KEY = bytes(range(32))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_rate(rate_hz: float = 30.0, duration_s: float = 60.0) -> dict:
    """PoseStreamer on its thread -> a UDP socket here; rate and jitter of what arrives."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    cov = np.eye(3) * 0.01
    s = PoseStreamer(f"udpout:127.0.0.1:{rx.getsockname()[1]}", 2,
                     PoseOutConfig(rate_hz=rate_hz), key=BENCH_KEY,
                     source=lambda t: PoseEstimate(2, t, Pose2(1, 2, 0.3), cov))
    s.keep_lateness = True
    arrivals = []
    s.start()
    end = time.monotonic() + duration_s
    try:
        while time.monotonic() < end:
            try:
                data = rx.recv(2048)
            except TimeoutError:
                continue
            if data[7:10] == (331).to_bytes(3, "little"):  # ODOMETRY only, not heartbeats
                arrivals.append(time.monotonic())
    finally:
        s.close()
        rx.close()
    n = len(arrivals)
    span = arrivals[-1] - arrivals[0] if n > 1 else float("nan")
    rate = (n - 1) / span if n > 1 else 0.0
    gaps = np.diff(arrivals) if n > 2 else np.array([math.nan])
    late = np.array(s.lateness_s) if s.lateness_s else np.array([math.nan])
    return {
        "configured_hz": rate_hz, "duration_s": duration_s, "messages": n,
        "rate_hz": rate, "rate_error_pct": 100.0 * (rate - rate_hz) / rate_hz,
        "interval_std_ms": float(np.std(gaps) * 1e3),
        "interval_max_ms": float(np.max(gaps) * 1e3),
        "lateness_p50_ms": float(np.percentile(late, 50) * 1e3),
        "lateness_p99_ms": float(np.percentile(late, 99) * 1e3),
        "missed_deadlines": s.missed_deadlines,
        "within_5pct": abs(rate - rate_hz) <= 0.05 * rate_hz,
    }


def _paced_sender(port: int, rate: float, count: int, kind: str, seed: int, prepared,
                  go) -> None:
    """Child process: prepare, say so, wait for go, then send ``count`` datagrams at ``rate``/s."""
    rng = np.random.default_rng(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    target = ("127.0.0.1", port)
    if kind == "valid":
        pub = ObservationPublisher([f"udpout:127.0.0.1:{port}"], BENCH_KEY, system_id=1)
        make = lambda i: pub.encode(Observation(  # noqa: E731
            1, 2, 1_000_000 + i * 200, 5.0 + 0.01 * rng.standard_normal(),
            0.5 + 0.002 * rng.standard_normal(), 1e-4, 4e-6))
    else:  # half random garbage, half well-formed but unsigned observations
        pub = ObservationPublisher([f"udpout:127.0.0.1:{port}"], None, system_id=1)
        unsigned = pub.encode(Observation(1, 2, 5, 5.0, 0.5, 1e-4, 4e-6))
        junk = [bytes(rng.integers(0, 256, 40, dtype=np.uint8)) for _ in range(64)]
        make = lambda i: unsigned if i % 2 else junk[i % 64]  # noqa: E731
    frames = [make(i) for i in range(count)] if kind == "valid" else None
    prepared.set()
    go.wait()
    t0 = time.monotonic()
    sent = 0
    while sent < count:
        due = min(count, int((time.monotonic() - t0) * rate) + 1)
        while sent < due:
            try:
                sock.sendto(frames[sent] if frames is not None else make(sent), target)
            except BlockingIOError:
                break
            sent += 1
        time.sleep(0.0005)
    sock.close()


def _start(ctx, jobs: list[tuple]) -> tuple[list, object]:
    go = ctx.Event()
    procs, flags = [], []
    for args in jobs:
        prepared = ctx.Event()
        procs.append(ctx.Process(target=_paced_sender, args=(*args, prepared, go)))
        flags.append(prepared)
        procs[-1].start()
    for f in flags:
        f.wait(60)
    go.set()
    return procs, go


def _bench_hub(port: int):
    """A Hub listening on ``port``, fusing units 1 (anchor) and 2, streaming 2 at 30 Hz to a
    socket nobody reads (the autopilot)."""
    from colloc.hub import swarm
    from colloc.hub.node import Hub

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    cfg = swarm.SwarmConfig(
        units=[swarm.UnitOut(2, autopilot=f"udpout:127.0.0.1:{sink.getsockname()[1]}")],
        anchors={1: swarm.anchor_estimate(1, 0, 0, phi_rad=0, sigma_xy_m=0.01,
                                          sigma_phi_rad=0.005)},
        listen=f"udpin:127.0.0.1:{port}", status_period_s=0.0)
    hub = Hub(cfg, key=BENCH_KEY, out=None)
    hub.streamers[2].keep_lateness = True
    return hub, sink


def _pose_stats(streamer) -> dict:
    late = np.array(streamer.lateness_s[1:] or [math.nan])
    return {"pose_sends": streamer.sent["odometry"],
            "pose_lateness_p99_ms": float(np.percentile(late, 99) * 1e3),
            "pose_missed_deadlines": streamer.missed_deadlines}


def bench_throughput(rate: float = 5000.0, duration_s: float = 5.0) -> dict:
    """Signed observations at ``rate``/s into a Hub (listener, FusionEngine, pose out)."""
    count = int(rate * duration_s)
    port = _free_port()
    hub, sink = _bench_hub(port)
    procs, _ = _start(mp.get_context("fork"), [(port, rate, count, "valid", 0)])
    first = last = None
    cpu0 = time.process_time()
    deadline = time.monotonic() + duration_s + 10.0
    try:
        while hub.observations < count and time.monotonic() < deadline:
            if hub.step(max_wait_s=0.01) and first is None:
                first = time.monotonic()
            if hub.observations:
                last = time.monotonic()
            if not procs[0].is_alive() and hub.step(max_wait_s=0.2) == 0:
                break
    finally:
        procs[0].join(10)
        hub.close()
        sink.close()
    got = hub.observations
    span = (last - first) if first is not None and last > first else math.nan
    return {
        "rate_offered": rate, "sent": count, "received": got, "lost": count - got,
        "fused": hub.engine.counters.get("accepted", 0), "rate_received": (got - 1) / span,
        "hub_cpu_us_per_obs": 1e6 * (time.process_time() - cpu0) / max(got, 1),
        "counters": dict(hub.listener.counters), "no_loss": got == count,
        **_pose_stats(hub.streamers[2]),
    }


def bench_flood(flood_pps: float = 50000.0, valid_pps: float = 200.0,
                duration_s: float = 3.0) -> dict:
    """Garbage + unsigned flood alongside a trickle of signed observations, into a Hub."""
    port = _free_port()
    hub, sink = _bench_hub(port)
    n_flood, n_valid = int(flood_pps * duration_s), int(valid_pps * duration_s)
    procs, _ = _start(mp.get_context("fork"), [(port, flood_pps, n_flood, "flood", 1),
                                                (port, valid_pps, n_valid, "valid", 2)])
    steps = []
    end = time.monotonic() + duration_s + 5.0
    try:
        while time.monotonic() < end:
            p0 = time.perf_counter()
            hub.step(max_wait_s=0.005)
            steps.append(time.perf_counter() - p0)
            if not any(p.is_alive() for p in procs):
                hub.step(max_wait_s=0.2)
                break
    finally:
        for p in procs:
            p.join(10)
        hub.close()
        sink.close()
    c = dict(hub.listener.counters)
    dropped = c["unsigned"] + c["malformed"] + c["bad_signature"]
    got = hub.observations
    return {
        "flood_offered_pps": flood_pps, "flood_sent": n_flood, "flood_dropped_counted": dropped,
        "valid_sent": n_valid, "valid_received": got,
        "valid_fraction": got / max(n_valid, 1), "step_max_ms": max(steps) * 1e3,
        "step_median_ms": statistics.median(steps) * 1e3, "counters": c,
        **_pose_stats(hub.streamers[2]),
    }


def _pose_row(r: dict) -> tuple[str, str]:
    return ("30 Hz pose out meanwhile", f"{r['pose_sends']} sent, lateness p99 "
            f"{r['pose_lateness_p99_ms']:.2f} ms, {r['pose_missed_deadlines']} missed")


def _table(rows: list[tuple[str, str]]) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="colloc bench mavlink", description=__doc__)
    parser.add_argument("--duration", type=float, default=60.0, help="rate run length [s]")
    parser.add_argument("--rate-hz", type=float, default=30.0)
    parser.add_argument("--obs-rate", type=float, default=5000.0, help="signed obs/s offered")
    parser.add_argument("--obs-duration", type=float, default=5.0)
    parser.add_argument("--flood-pps", type=float, default=50000.0)
    parser.add_argument("--flood-duration", type=float, default=3.0)
    parser.add_argument("--only", choices=("rate", "throughput", "flood"))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    results = {}
    if args.only in (None, "rate"):
        results["rate"] = bench_rate(args.rate_hz, args.duration)
    if args.only in (None, "throughput"):
        results["throughput"] = bench_throughput(args.obs_rate, args.obs_duration)
    if args.only in (None, "flood"):
        results["flood"] = bench_flood(args.flood_pps, duration_s=args.flood_duration)
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    print(f"colloc bench mavlink (loopback, {os.cpu_count()} cores)")
    if "rate" in results:
        r = results["rate"]
        print(f"\npose output, {r['configured_hz']:.0f} Hz for {r['duration_s']:.0f} s")
        print(_table([
            ("measured rate", f"{r['rate_hz']:.3f} Hz ({r['rate_error_pct']:+.3f} %)"),
            ("within +-5 %", str(r["within_5pct"])),
            ("interval std / max", f"{r['interval_std_ms']:.3f} / {r['interval_max_ms']:.3f} ms"),
            ("send lateness p50 / p99",
             f"{r['lateness_p50_ms']:.3f} / {r['lateness_p99_ms']:.3f} ms"),
            ("missed deadlines", str(r["missed_deadlines"])),
        ]))
    if "throughput" in results:
        r = results["throughput"]
        print(f"\nhub, {r['rate_offered']:.0f} signed obs/s offered")
        print(_table([
            ("sent / received / lost", f"{r['sent']} / {r['received']} / {r['lost']}"),
            ("fused", str(r["fused"])),
            ("received rate", f"{r['rate_received']:.0f} obs/s"),
            ("hub cpu (incl. polling)", f"{r['hub_cpu_us_per_obs']:.1f} us/obs"),
            _pose_row(r),
        ]))
    if "flood" in results:
        r = results["flood"]
        print(f"\nhub under a flood of {r['flood_offered_pps']:.0f} garbage+unsigned packets/s")
        print(_table([
            ("flood sent / dropped+counted", f"{r['flood_sent']} / {r['flood_dropped_counted']}"),
            ("valid sent / received", f"{r['valid_sent']} / {r['valid_received']}"),
            ("hub step median / max",
             f"{r['step_median_ms']:.2f} / {r['step_max_ms']:.2f} ms"),
            _pose_row(r),
        ]))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
