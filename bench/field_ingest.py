"""3D LiDAR ingest: packets decoded per second and points per second onto the bus, for the VLP-16 and the OS-1-128
captures of ``f_3d_lidar_recordings``, against the sensors' real rates (measured from the captures' own
timestamps) and against the named peers on the same packets: velodyne-decoder 3.1.0 and ouster-sdk 1.0.1 (its
packets → LidarScan batching and XYZLut), both in the oracle venv the tests build (``.venv-oracle/``).

* decode: our decoder over the looped capture in batches of 32 packets (what ``import pcap`` and the live node
  run), timed alone;
* onto the bus: the live node's path in this process — ``PacketStream`` (decode, one sweep per rotation),
  deskew, ``Scan`` encode, ``put`` (congestion control Block) — to a zenoh router in its own process and a
  subscriber in a third that counts the points it received; points/s is until the subscriber has them all.

The captures are looped (their timestamps shifted by a loop's duration each time) to a measurable length.

    nice -n 10 .venv/bin/python bench/field_ingest.py [--seconds 20]     # of sensor time per capture
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

DATA = Path(os.environ.get("AEROTWIN_DATA", REPO.parent / "shared" / "data")) / "f_3d_lidar_recordings"
ORACLE = Path(os.environ.get("AEROTWIN_ORACLE_VENV", REPO / ".venv-oracle")) / "bin" / "python"
CASES = {
    "vlp16": dict(pcap="vlp16_gps_almeria.pcap", meta=None, port=2368, nominal_points_per_s=300_000),
    "os1_128": dict(pcap="OS-1-128_v2.3.0_1024x10_lb_n3.pcap", meta="OS-1-128_v2.3.0_1024x10.json", port=7502,
                    nominal_points_per_s=128 * 1024 * 10),
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def looped(case: dict, seconds: float):
    """The capture's lidar packets repeated to ``seconds`` of sensor time, each loop's timestamps (packet stamps
    or column timestamps, and the capture times) shifted by the loop's duration: (host times, payloads)."""
    from aerotwin.field.pcap import read_datagrams

    grams = [g for g in read_datagrams(DATA / case["pcap"]) if g.dport == case["port"]]
    t = np.asarray([g.t for g in grams])
    span = (t[-1] - t[0]) * len(t) / (len(t) - 1)
    raw = np.frombuffer(b"".join(g.payload for g in grams), np.uint8).reshape(len(grams), -1)
    loops = max(1, int(np.ceil(seconds / span)))
    out_t, out_p = [], []
    for k in range(loops):
        r = raw.copy()
        if case["meta"] is None:  # Velodyne: u32 µs past the hour at byte 1200
            st = r[:, 1200:1204].copy().view("<u4")[:, 0].astype(np.int64) + int(round(k * span * 1e6))
            r[:, 1200:1204] = (st % 3_600_000_000).astype("<u4").view(np.uint8).reshape(-1, 4)
        else:  # Ouster: u64 ns at each column header (profile packets: 32-byte header, 12 + 128·4-byte columns)
            from aerotwin.field.ouster import COLUMN_HEADER, PACKET_HEADER, PROFILES, OusterDecoder

            info = OusterDecoder(DATA / case["meta"]).info
            cb = COLUMN_HEADER + info.pixels_per_column * PROFILES[info.profile][0]
            for c in range(info.columns_per_packet):
                o = PACKET_HEADER + c * cb
                ts = r[:, o:o + 8].copy().view("<u8")[:, 0] + np.uint64(int(round(k * span * 1e9)))
                r[:, o:o + 8] = ts.view(np.uint8).reshape(-1, 8)
        out_t.append(t + k * span)
        out_p += [bytes(x) for x in r]
    return np.concatenate(out_t), out_p, len(grams) / span, span


def returns_per_s(case: dict) -> float:
    from aerotwin.field.pcap_import import read_pcap

    s = read_pcap(DATA / case["pcap"], DATA / case["meta"] if case["meta"] else None)
    pts = sum(len(w.t) for w in s.sweeps)
    t = np.concatenate([w.t for w in s.sweeps])
    return pts / (t.max() - t.min())


def bench_decode(case, times, payloads, batch=32) -> dict:
    from aerotwin.field.ouster import OusterDecoder
    from aerotwin.field.velodyne import VelodyneDecoder

    best = None
    for _ in range(2):
        if case["meta"] is None:
            dec = VelodyneDecoder()
            fn = dec.decode_batch
        else:
            dec = OusterDecoder(DATA / case["meta"])
            fn = dec.decode_lidar_batch
        n_pts = 0
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(0, len(payloads), batch):
            n_pts += len(fn(payloads[i:i + batch], times[i:i + batch]))
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        if best is None or dt < best[0]:
            best = (dt, cpu)
    dt, cpu = best
    return dict(packets=len(payloads), seconds=round(dt, 3), cpu_seconds=round(cpu, 3),
                packets_per_s=round(len(payloads) / dt), points_per_s=round(n_pts / dt),
                packets_per_cpu_s=round(len(payloads) / cpu))


COUNTER = """
    import sys, time, zenoh
    sys.path.insert(0, sys.argv[4])
    from aerotwin.bus_schema import Scan
    from aerotwin.common.bus import zenoh_config
    endpoint, key, want = sys.argv[1], sys.argv[2], int(sys.argv[3])
    got = {"points": 0, "scans": 0, "last": 0.0}
    def on(sample):
        got["points"] += len(Scan.decode(sample.payload.to_bytes()).points)
        got["scans"] += 1
        got["last"] = time.time()
    with zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True)) as s:
        sub = s.declare_subscriber(key, on)
        print("ready", flush=True)
        end = time.time() + 600
        while got["points"] < want and time.time() < end:
            time.sleep(0.01)
        print(got["points"], got["scans"], repr(got["last"]), flush=True)
"""


def bench_bus(case, times, payloads, endpoint, tmp: Path) -> dict:
    """The live node's path, through a router to a subscriber in another process."""
    import zenoh

    from aerotwin.bus_schema import keys
    from aerotwin.common.bus import zenoh_config
    from aerotwin.field.packets import PacketStream
    from aerotwin.field.sweeps import deskew_samples, sweep_scan

    # the points the subscriber must see: one pass of the same path without the bus (counted, not timed)
    kind = "velodyne" if case["meta"] is None else "ouster"
    meta = DATA / case["meta"] if case["meta"] else None
    dport = case["port"]
    s0 = PacketStream(kind, meta)
    sweeps = [w for t, p in zip(times, payloads) for w in s0.add(t, dport, p)] + s0.flush()
    want = sum(len(w.t) for w in sweeps)
    key = keys.scan("bench", kind)
    script = tmp / "counter.py"
    script.write_text(textwrap.dedent(COUNTER))
    child = subprocess.Popen([sys.executable, str(script), endpoint, key, str(want), str(REPO)],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    with zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True)) as s:
        pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)  # the subscription reaches the router
        stream = PacketStream(kind, meta)
        seq = 0
        t0, c0 = time.time(), time.process_time()
        for t, p in zip(times, payloads):
            for w in stream.add(t, dport, p):
                pub.put(sweep_scan(w, seq, deskew_samples(w, [])).encode())
                seq += 1
        for w in stream.flush():
            pub.put(sweep_scan(w, seq, deskew_samples(w, [])).encode())
            seq += 1
        t_sent, cpu = time.time(), time.process_time() - c0
        out = child.communicate(timeout=600)[0].split()
    got, scans, last = int(out[0]), int(out[1]), float(out[2])
    dt = max(last, t_sent) - t0
    return dict(scans=scans, points=got, points_expected=want, seconds=round(dt, 3),
                packets_per_s=round(len(payloads) / dt), points_per_s=round(got / dt),
                field_cpu_seconds=round(cpu, 3), points_per_field_cpu_s=round(got / cpu))


PEERS = """
    import sys, time, json, numpy as np
    out = {}
    kind, path, meta, loops = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    if kind == "vlp16":
        import velodyne_decoder as vd
        import dpkt
        cfg = vd.Config(model=vd.Model.VLP16)
        grams = []
        with open(path, "rb") as f:
            for ts, buf in dpkt.pcap.Reader(f):
                ip = dpkt.ethernet.Ethernet(buf).data
                if isinstance(ip.data, dpkt.udp.UDP) and ip.data.dport == 2368:
                    grams.append((ts, bytes(ip.data.data)))
        best = None
        for _ in range(2):
            dec = vd.StreamDecoder(cfg)
            n = 0
            t0 = time.perf_counter()
            for _ in range(loops):
                for ts, p in grams:
                    r = dec.decode(ts, p)
                    if r is not None:
                        n += len(r[1])
            dt = time.perf_counter() - t0
            best = dt if best is None else min(best, dt)
        out = dict(peer="velodyne-decoder 3.1.0 (StreamDecoder)", packets_per_s=round(loops * len(grams) / best),
                   points_per_s=round(n / best))
    else:
        from ouster.sdk import core, pcap
        src = pcap.PcapPacketSource(path, meta=[meta])
        info = src.sensor_info[0]
        pk = [p for _, p in src if isinstance(p, core.LidarPacket)]
        lut = core.XYZLut(info)
        best = None
        for _ in range(2):
            n = 0
            t0 = time.perf_counter()
            for _ in range(loops):
                batch = core.ScanBatcher(info)
                ls = core.LidarScan(info)
                for p in pk:
                    if batch(p, ls):
                        xyz = lut(ls)
                        n += int((ls.field("RANGE") > 0).sum())
                        ls = core.LidarScan(info)
            dt = time.perf_counter() - t0
            best = dt if best is None else min(best, dt)
        out = dict(peer="ouster-sdk 1.0.1 (ScanBatcher + XYZLut)", packets_per_s=round(loops * len(pk) / best),
                   points_per_s=round(n / best))
    print(json.dumps(out))
"""


def bench_peer(name: str, case: dict, loops: int, tmp: Path) -> dict:
    if not ORACLE.exists():
        return dict(peer="unavailable", reason=f"{ORACLE} not built (run tests/test_field_pcap.py once)")
    script = tmp / "peers.py"
    script.write_text(textwrap.dedent(PEERS))
    r = subprocess.run([str(ORACLE), str(script), name, str(DATA / case["pcap"]),
                        str(DATA / case["meta"]) if case["meta"] else "-", str(loops)],
                       capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        return dict(peer="failed", reason=r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "?")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    import tempfile

    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0, help="sensor time per capture (the captures looped)")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "aerotwin.cli", "router", "--listen", endpoint,
                               "--no-multicast-scouting", "--log-level", "WARNING"], cwd=REPO,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
    time.sleep(2.0)
    results = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for name, case in CASES.items():
                times, payloads, real_pps, span = looped(case, args.seconds)
                real_pts = returns_per_s(case)
                dec = bench_decode(case, times, payloads)
                bus = bench_bus(case, times, payloads, endpoint, Path(tmp))
                peer = bench_peer(name, case, max(1, int(round(args.seconds / span))), Path(tmp))
                results[name] = dict(
                    sensor_seconds=round(len(payloads) / real_pps, 1), real_packets_per_s=round(real_pps),
                    real_returns_per_s=round(real_pts), nominal_points_per_s=case["nominal_points_per_s"],
                    decode=dec, decode_x_real_time=round(dec["packets_per_s"] / real_pps, 1),
                    decode_x_real_time_cpu=round(dec["packets_per_cpu_s"] / real_pps, 1),
                    bus=bus, bus_x_real_time=round(bus["points_per_s"] / real_pts, 1),
                    bus_x_real_time_field_cpu=round(bus["points_per_field_cpu_s"] / real_pts, 1), peer=peer,
                    decode_vs_peer=(round(dec["packets_per_s"] / peer["packets_per_s"], 2)
                                    if "packets_per_s" in peer else None))
                print(f"{name}: decode {dec['packets_per_s']:,} packets/s = {results[name]['decode_x_real_time']}x "
                      f"real time ({real_pps:.0f}/s; per CPU-second {results[name]['decode_x_real_time_cpu']}x); "
                      f"onto the bus {bus['points_per_s']:,} points/s = "
                      f"{results[name]['bus_x_real_time']}x the capture's {real_pts:,.0f} returns/s; peer "
                      f"{peer.get('peer')}: {peer.get('packets_per_s', '-')} packets/s", flush=True)
    finally:
        router.terminate()
        router.wait(timeout=10)
    results["machine"] = (f"{os.cpu_count()} cores, load average {load0:.1f} at the start, "
                          f"{os.getloadavg()[0]:.1f} at the end (wall-clock rates fall with the load; *_cpu: per "
                          f"CPU-second of the field path)")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
