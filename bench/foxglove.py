"""Foxglove bridge benchmark: how fast map points reach a Foxglove client, against the viewer's browser page.

1. The messages: a real `aerotwin sim` (free-running at the VLP-16's 10 Hz, vlp16 preset, 8 m altitude, 5 m/s,
   flying a square over the default city) into the real `aerotwin processor` (C_range 40 m, as `aerotwin up`
   maps the twin); every map-points message it publishes is kept with its arrival time (bench/viewer.py's run 1,
   without a page).
2. Latency, the same messages at their recorded times, each path in turn:
   - bus → `aerotwin foxglove` (a subprocess) → Foxglove's own client library (@foxglove/ws-protocol under node,
     tests/js/foxglove_client.mjs) decoding each map tile's foxglove.PointCloud with the advertised schema;
   - bus → `aerotwin viewer` → Debian's chromium (bench/viewer.py's run 2: a hook in the page counts fresh points);
   - bus → `aerotwin foxglove --ros2 --no-websocket` → a zenoh session subscribed to `/{fleet}/map/points`' rmw_zenoh
     data key as an rmw_zenoh subscription is, each PointCloud2 decoded with rosbags' CDR deserializer.
   A publication's latency is from its put until the client holds every point published up to and including it
   (bench/viewer.py's ``latencies``: cumulative counts, order-preserving). A tile's message is all of its points,
   so the client's count is the sum over tiles of each tile's newest message.
3. Throughput: run 1's messages again, as copies shifted 300 m east each until they hold ``--burst-points``
   (new ground: new tiles, as a growing map makes them), published back to back (congestion control Block) to a
   fresh bridge and a fresh viewer; points/s = points / (the client holding all of them − the first put).

    nice -n 10 .venv/bin/python bench/foxglove.py [--seconds 20] [--burst-points 300000]

Last line of stdout: one JSON object of figures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO / "tests"))

from viewer import (FRESH_NODES, VLP16_HZ, Browser, bench_points_path, drain, free_port, latencies,  # noqa: E402
                    replay, run, start_viewer, wait_heartbeat, wait_matched)

from aerotwin.bus_schema import Cmd, MapPoints, Scan, keys  # noqa: E402
from aerotwin.common.bus import zenoh_config  # noqa: E402

JS = REPO / "tests" / "js" / "foxglove_client.mjs"


def record_points(session, endpoint: str, seconds: float, store: str) -> list[tuple[float, float, int, bytes]]:
    """Run 1: sim → processor; the map-points messages as (arrival, scan t, points, payload)."""
    fleet = "benchfxsrc"
    bus = ["--mode", "client", "--connect", endpoint, "--no-multicast-scouting", "--log-level", "WARNING"]
    proc = run(["aerotwin.processor", *bus, "--fleet", fleet, "--store", store, "--c-range", "40",
                "--instance", "bench"])
    sim = None
    points: list[tuple[float, float, int, bytes]] = []
    try:
        assert wait_heartbeat(session, "processor", "bench", lambda h: True, 60), "processor did not start"
        scans: list[float] = []
        turn = [0]

        def on_scan(smp):
            m = Scan.decode(smp.payload.to_bytes())
            scans.append(m.t)
            turn[0] += int(m.collision)

        def on_points(smp):
            b = smp.payload.to_bytes()
            m = MapPoints.decode(b)
            points.append((time.time(), m.t, len(m.points), b))

        subs = [session.declare_subscriber(keys.scan(fleet, "d0"), on_scan),
                session.declare_subscriber(keys.map_points(fleet), on_points)]
        sim = run(["aerotwin.sim", *bus, "--fleet", fleet, "--drone", "d0", "--instance", "bench", "--run", "free",
                   "--rate", str(VLP16_HZ), "--lidar", "vlp16", "--c-step", "0.5", "--altitude-lock",
                   "--start-altitude", "8,8", "--seed", "3"])
        cmd = session.declare_publisher(keys.cmd(fleet, "d0"))
        t_end, k = time.monotonic() + 60.0, 0
        while time.monotonic() < t_end:
            if scans and t_end - time.monotonic() > seconds + 1.0:
                t_end = time.monotonic() + seconds
            leg = (int(time.monotonic() / 4.0) + turn[0]) % 4
            cmd.put(Cmd(t=time.time(), seq=k, action=(0, 2, 1, 3)[leg]).encode())
            k += 1
            time.sleep(0.05)
        sim.terminate()
        sim.wait(15)
        time.sleep(2.0)  # the processor's last scans
        for sub in subs:
            sub.undeclare()
        return points
    finally:
        for p in (sim, proc):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(15)


class Client:
    """tests/js/foxglove_client.mjs against a bridge; its tile stamps as (receive ms, fresh points) frames."""

    def __init__(self, port: int, total: int, timeout_s: float):
        self.proc = subprocess.Popen(["node", str(JS), f"ws://127.0.0.1:{port}", "--timeout-s", str(timeout_s),
                                      "--min-points", str(total), "--min-triangles", "0", "--stamps"],
                                     cwd=JS.parent, stdout=subprocess.PIPE, text=True)
        self.frames: list[tuple[float, int]] = []
        self.summary: dict = {}
        self.advertised = threading.Event()
        self._held: dict[str, int] = {}
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if not line.startswith("{"):
                continue
            m = json.loads(line)
            if "stamp" in m:
                new = m["points"] - self._held.get(m["topic"], 0)
                self._held[m["topic"]] = m["points"]
                if new > 0:
                    self.frames.append((m["recv"] * 1000.0, new))
            elif "channels" in m:
                self.advertised.set()
            else:
                self.summary = m

    def wait(self, timeout: float) -> dict:
        self.proc.wait(timeout)
        self._t.join(5.0)
        return self.summary


def start_bridge(endpoint: str, fleet: str, port: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "aerotwin.viewer.foxglove", "--mode", "client", "--connect",
                             endpoint, "--no-multicast-scouting", "--fleet", fleet, "--port", str(port), "--host",
                             "127.0.0.1", "--instance", "bench", "--log-level", "WARNING", "--no-query-cloud",
                             "--no-scans"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def foxglove_arm(session, endpoint: str, points: list, fleet: str, burst: bool) -> tuple[list[float], float, dict]:
    """The bridge and the node client on ``fleet``: (latencies ms, seconds until the client held everything, the
    client's summary). ``burst``: every message at once instead of at its recorded time."""
    import zenoh

    port = free_port()
    bridge = start_bridge(endpoint, fleet, port)
    total = sum(n for _, _, n, _ in points)
    try:
        assert wait_heartbeat(session, "foxglove", "bench", lambda h: True, 60), "the bridge did not start"
        client = Client(port, total, timeout_s=120)
        pub = session.declare_publisher(keys.map_points(fleet), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_matched(pub)
        time.sleep(1.0)  # the client connected (its first advertisement comes with the first tile)
        t0 = time.time()
        sent = replay(points, pub.put, paced=not burst)
        summary = client.wait(180)
        pub.undeclare()
        done = max((t for t, _ in client.frames), default=t0 * 1000) / 1000.0 - t0
        print(f"foxglove{' burst' if burst else ''}: {total:,} points published, {summary.get('points', 0):,} held by "
              f"the client ({len(sent)} messages, {len(client.frames)} tile messages with new points, "
              f"{summary.get('why')})")
        return latencies(sent, client.frames), done, summary
    finally:
        bridge.terminate()
        bridge.wait(15)


def ros2_arm(session, endpoint: str, points: list, fleet: str, burst: bool) -> tuple[list[float], float, int]:
    """The bridge with --ros2 only and a ROS-side subscriber of /{fleet}/map/points: (latencies ms, seconds until it
    held everything, points it decoded)."""
    import zenoh

    from aerotwin.formats import rmw_zenoh as rz
    from aerotwin.formats.rosbag2 import RosMessages

    msgs = RosMessages()
    pc2 = RosMessages.POINT_CLOUD2
    bridge = subprocess.Popen([sys.executable, "-m", "aerotwin.viewer.foxglove", "--mode", "client", "--connect",
                               endpoint, "--no-multicast-scouting", "--fleet", fleet, "--ros2", "--no-websocket",
                               "--instance", "benchros", "--log-level", "WARNING", "--no-query-cloud", "--no-scans"],
                              cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    total = sum(n for _, _, n, _ in points)
    frames: list[tuple[float, int]] = []

    def on_cloud(smp):
        m = msgs.ts.deserialize_cdr(smp.payload.to_bytes(), pc2)
        frames.append((time.time() * 1000.0, int(m.width) * int(m.height)))

    try:
        assert wait_heartbeat(session, "foxglove", "benchros", lambda h: True, 60), "the bridge did not start"
        sub = session.declare_subscriber(rz.data_key(0, f"/{rz.ros_name(fleet)}/map/points", pc2,
                                                     msgs.type_hash(pc2)), on_cloud)
        pub = session.declare_publisher(keys.map_points(fleet), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_matched(pub)
        time.sleep(1.0)
        t0 = time.time()
        sent = replay(points, pub.put, paced=not burst)
        end = time.monotonic() + 120.0
        while sum(n for _, n in frames) < total and time.monotonic() < end:
            time.sleep(0.05)
        sub.undeclare()
        pub.undeclare()
        held = sum(n for _, n in frames)
        done = max((t for t, _ in frames), default=t0 * 1000) / 1000.0 - t0
        print(f"ros2{' burst' if burst else ''}: {total:,} points published, {held:,} decoded by the ROS side "
              f"({len(sent)} messages, {len(frames)} PointCloud2)")
        return latencies(sent, frames), done, held
    finally:
        bridge.terminate()
        bridge.wait(15)


def viewer_burst(session, endpoint: str, browser: Browser, points: list) -> tuple[float, int]:
    """Every message at once to a fresh viewer and its page: (seconds until the page counted all, points counted)."""
    import zenoh

    fleet = "benchfxvb"
    port = free_port()
    viewer = start_viewer(endpoint, fleet, port, 5_000_000)
    try:
        assert wait_heartbeat(session, "viewer", "bench", lambda h: "bus_ok" in h.values, 60), "viewer did not start"
        time.sleep(0.5)
        page = browser.open(f"http://127.0.0.1:{port}/", count=FRESH_NODES)
        pub = session.declare_publisher(keys.map_points(fleet), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_matched(pub)
        t0 = time.time()
        for _, _, _, payload in points:
            pub.put(payload)
        frames = drain(page)
        page.close()
        return (max(t for t, _ in frames) / 1000.0 - t0 if frames else float("nan")), int(sum(n for _, n in frames))
    finally:
        viewer.terminate()
        viewer.wait(15)


def shifted_copies(points: list, at_least: int, step_m: float = 300.0) -> list:
    """``points`` again and again, each copy moved ``step_m`` further east, until ``at_least`` points."""
    out, k = [], 0
    while sum(n for _, _, n, _ in out) < at_least:
        for t_arr, t, n, payload in points:
            m = MapPoints.decode(payload)
            off = np.array([k * step_m, 0.0, 0.0], np.float32)
            out.append((t_arr, t, n, MapPoints(t=m.t, seq=len(out), drone=m.drone, points=m.points + off,
                                               sensor_origins=m.sensor_origins + off, geo_zero=m.geo_zero,
                                               episode=m.episode).encode()))
        k += 1
    return out


def main(argv: list[str] | None = None) -> int:
    import tempfile

    import zenoh

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of flight whose map points are replayed")
    ap.add_argument("--burst-points", type=int, default=300_000, help="points of the throughput burst")
    a = ap.parse_args(argv)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint], no_multicast_scouting=True))
    session = zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))
    try:
        with tempfile.TemporaryDirectory() as store:
            points = record_points(session, endpoint, a.seconds, store)
        assert points, "the processor published no map points"
        total = sum(n for _, _, n, _ in points)
        burst = shifted_copies(points, a.burst_points)
        fox_lat, _, fox_summary = foxglove_arm(session, endpoint, points, "benchfxlat", burst=False)
        _, fox_burst_s, fox_burst = foxglove_arm(session, endpoint, burst, "benchfxburst", burst=True)
        ros_lat, _, ros_held = ros2_arm(session, endpoint, points, "benchroslat", burst=False)
        _, ros_burst_s, ros_burst_held = ros2_arm(session, endpoint, burst, "benchrosburst", burst=True)
        browser = Browser()
        try:
            view_lat = bench_points_path(session, endpoint, browser, points)
            view_burst_s, view_burst_points = viewer_burst(session, endpoint, browser, burst)
        finally:
            browser.close()
    finally:
        session.close()
        router.close()

    def pct(v, q):
        return round(float(np.percentile(v, q)), 1) if len(v) else None

    figures = {
        "map_points_messages": len(points), "points": total,
        "foxglove_p50_ms": pct(fox_lat, 50), "foxglove_p95_ms": pct(fox_lat, 95), "foxglove_samples": len(fox_lat),
        "foxglove_client_points": fox_summary.get("points", 0),
        "viewer_p50_ms": pct(view_lat, 50), "viewer_p95_ms": pct(view_lat, 95), "viewer_samples": len(view_lat),
        "ros2_p50_ms": pct(ros_lat, 50), "ros2_p95_ms": pct(ros_lat, 95), "ros2_samples": len(ros_lat),
        "ros2_points": ros_held,
        "ros2_burst_points_per_s": round(ros_burst_held / ros_burst_s) if ros_burst_s > 0 else None,
        "ros2_burst_points": ros_burst_held,
        "foxglove_burst_points_per_s": round(fox_burst.get("points", 0) / fox_burst_s) if fox_burst_s > 0 else None,
        "foxglove_burst_client_points": fox_burst.get("points", 0),
        # the page's hook counts the viewer's fresh nodes only: a burst the viewer files straight into its tiles
        # reaches the page in tile chunks it does not count, and then there is no honest rate to give
        "viewer_burst_points_per_s": (round(view_burst_points / view_burst_s) if view_burst_s > 0
                                      and view_burst_points >= sum(n for _, _, n, _ in burst) else None),
        "viewer_burst_page_points": view_burst_points, "burst_points": sum(n for _, _, n, _ in burst),
        "vlp16_hz": VLP16_HZ,
    }
    print(f"map points → bridge → Foxglove client: p50 {figures['foxglove_p50_ms']} ms, p95 "
          f"{figures['foxglove_p95_ms']} ms; → viewer → browser: p50 {figures['viewer_p50_ms']} ms, p95 "
          f"{figures['viewer_p95_ms']} ms; → bridge --ros2 → ROS side: p50 {figures['ros2_p50_ms']} ms, p95 "
          f"{figures['ros2_p95_ms']} ms ({len(points)} messages, {total:,} points)")
    print(f"burst: Foxglove client {figures['foxglove_burst_points_per_s']} points/s, ROS side "
          f"{figures['ros2_burst_points_per_s']} points/s, viewer page {figures['viewer_burst_points_per_s']} points/s")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
