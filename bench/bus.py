"""Round-trip latency and throughput of a 30,000-point scan through bus_schema's codec, against raw
bytes of the same size on the same router and sessions, measured in one run.

Peer: the same zenoh sessions carrying raw bytes (no encoding, no validation). A second process
echoes every ping: decode + validate + re-encode for the codec path, a plain copy for the raw path.
Last line: one JSON object with rtt_p50_ms, rtt_p99_ms, raw_rtt_p50_ms, codec_overhead, ...
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aerotwin.bus_schema import Scan  # noqa: E402
from aerotwin.common.bus import zenoh_config  # noqa: E402

N_POINTS = 30_000
ROUNDS = 300
BURST = 500
PING, PONG = "aerotwin/bench/drone/d0/scan", "aerotwin/bench/drone/d0/step"
RAW_PING, RAW_PONG = "aerotwin/bench/raw/ping", "aerotwin/bench/raw/pong"


def echo(endpoint: str) -> None:
    import zenoh

    s = zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))
    pong = s.declare_publisher(PONG, congestion_control=zenoh.CongestionControl.BLOCK)
    raw_pong = s.declare_publisher(RAW_PONG, congestion_control=zenoh.CongestionControl.BLOCK)
    s.declare_subscriber(PING, lambda smp: pong.put(Scan.decode(smp.payload.to_bytes()).encode()))
    s.declare_subscriber(RAW_PING, lambda smp: raw_pong.put(bytes(smp.payload.to_bytes())))
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes stdin


def main() -> None:
    import zenoh

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sk.getsockname()[1]}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint], no_multicast_scouting=True))
    child = subprocess.Popen([sys.executable, __file__, "--echo", endpoint], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    s = zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))
    ping = s.declare_publisher(PING, congestion_control=zenoh.CongestionControl.BLOCK)
    raw_ping = s.declare_publisher(RAW_PING, congestion_control=zenoh.CongestionControl.BLOCK)
    got, got_raw = threading.Event(), threading.Event()
    box: dict = {}

    def on_pong(smp):
        box["msg"] = Scan.decode(smp.payload.to_bytes())
        got.set()

    def on_raw(smp):
        box["raw"] = smp.payload.to_bytes()
        got_raw.set()

    s.declare_subscriber(PONG, on_pong)
    s.declare_subscriber(RAW_PONG, on_raw)
    time.sleep(1.0)

    rng = np.random.default_rng(0)
    pts = rng.uniform(-60, 60, (N_POINTS, 3)).astype(np.float32)
    scan = Scan(t=0.0, seq=0, points=pts, intensity=rng.uniform(0, 1, N_POINTS).astype(np.float32))
    raw = bytes(rng.integers(0, 256, len(scan.encode()), dtype=np.uint8))

    def rtt_codec() -> float:
        got.clear()
        t0 = time.perf_counter()
        ping.put(scan.encode())
        if not got.wait(5):
            raise RuntimeError("codec pong lost")
        _ = box["msg"].points
        return time.perf_counter() - t0

    def rtt_raw() -> float:
        got_raw.clear()
        t0 = time.perf_counter()
        raw_ping.put(raw)
        if not got_raw.wait(5):
            raise RuntimeError("raw pong lost")
        return time.perf_counter() - t0

    for _ in range(20):  # warm up both paths
        rtt_codec(), rtt_raw()
    codec_rtts, raw_rtts = [], []
    for _ in range(ROUNDS):  # interleaved, so both see the same machine load
        codec_rtts.append(rtt_codec())
        raw_rtts.append(rtt_raw())
    c, r = np.array(codec_rtts) * 1e3, np.array(raw_rtts) * 1e3

    # Throughput: a burst of pings, one-way, until the last echo returns.
    def burst(fn_put, ev, count_key) -> float:
        done = threading.Event()
        n = {"k": 0}

        def count(_smp):
            n["k"] += 1
            if n["k"] == BURST:
                done.set()

        sub = s.declare_subscriber(count_key, count)
        time.sleep(0.3)
        t0 = time.perf_counter()
        for _ in range(BURST):
            fn_put()
        if not done.wait(60):
            raise RuntimeError(f"burst lost messages: {n['k']}/{BURST}")
        dt = time.perf_counter() - t0
        sub.undeclare()
        return BURST / dt

    codec_rate = burst(lambda: ping.put(scan.encode()), got, PONG)
    raw_rate = burst(lambda: raw_ping.put(raw), got_raw, RAW_PONG)
    child.stdin.close()
    child.wait(10)
    s.close()
    router.close()

    size_mb = len(raw) / 1e6
    figures = {
        "points": N_POINTS, "payload_bytes": len(raw), "rounds": ROUNDS,
        "rtt_p50_ms": round(float(np.percentile(c, 50)), 3), "rtt_p99_ms": round(float(np.percentile(c, 99)), 3),
        "raw_rtt_p50_ms": round(float(np.percentile(r, 50)), 3), "raw_rtt_p99_ms": round(float(np.percentile(r, 99)), 3),
        "codec_overhead": round(float(np.percentile(c, 50) / np.percentile(r, 50)), 3),
        "codec_scans_per_s": round(codec_rate, 1), "raw_msgs_per_s": round(raw_rate, 1),
        "codec_mb_per_s": round(codec_rate * size_mb, 1), "raw_mb_per_s": round(raw_rate * size_mb, 1),
    }
    print(f"30k-point scan ({len(raw)} B): codec RTT p50 {figures['rtt_p50_ms']} ms p99 {figures['rtt_p99_ms']} ms; "
          f"raw p50 {figures['raw_rtt_p50_ms']} ms; overhead x{figures['codec_overhead']}; "
          f"throughput {figures['codec_scans_per_s']} vs {figures['raw_msgs_per_s']} msg/s (echoed round trips)")
    print(json.dumps(figures))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--echo":
        echo(sys.argv[2])
    else:
        main()
