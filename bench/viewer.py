"""Viewer benchmark: how fast new points reach a browser, and what the viewer holds with 5 M points.

1. scan → browser, the path users run: a real `aerotwin sim` (free-running at the VLP-16's 10 Hz, vlp16 preset,
   8 m altitude, 0.5 m per step = 5 m/s, flying a square the bench commands over the default city), the real
   `aerotwin processor` (C_range 40 m and a map store, as `aerotwin up` maps the twin), the viewer (a subprocess)
   and Debian's chromium (Playwright). A hook in the page stamps every batch of decoded messages as it reaches the
   page's main thread (viser decodes in a Web Worker) and counts the points of the viewer's fresh nodes (re-sends
   into tiles are not counted). A scan's latency is from its arrival at the bench (a subscriber beside the
   processor's, ≈ its publication) until every point the processor accepted from it (and from every scan
   before it) is in the page; ``page_points_scan_path`` against ``accepted_points`` says whether the page
   counted them all (a point that reached the page only inside a later tile chunk would make every later
   scan look late).
2. map points → browser: the map-points messages of run 1, re-published at their recorded times to a fresh
   viewer; the latency from each publication.
   Peer, same browser, same messages at the same times: a bare viser server in this process adding each
   message's points as one node (no bus, no tiles) — viser's own floor.
3. Memory: 5 M points published as map points; the viewer's RSS (psutil) once it holds them all, against a
   peer that keeps them in one viser point cloud (what a naive viewer does).

    .venv/bin/python bench/viewer.py [--seconds 20] [--points 5000000]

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
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from aerotwin.bus_schema import Health, MapPoints, Scan, keys  # noqa: E402
from aerotwin.common.bus import zenoh_config  # noqa: E402

GEO = (35.0456, -85.3097, 210.0)
VLP16_HZ = 10.0

PAGE_HOOK = """
window.__frames = [];
window.__count = null;  // a RegExp on node names: only those nodes' points are counted (null: every node)
(() => {
  // viser's client runs its WebSocket in a Web Worker that posts each decoded batch of messages to the page;
  // stamp every batch as it reaches the page and count the points in its point-cloud messages.
  const Orig = window.Worker;
  function Hooked(...args) {
    const w = new Orig(...args);
    w.addEventListener('message', (ev) => {
      const d = ev.data;
      if (!d || d.type !== 'message_batch') return;
      let n = 0;
      for (const m of d.messages) {
        const p = m && m.props && m.props.points;
        if (window.__count && !(m.name && window.__count.test(m.name))) continue;
        if (p && p.length !== undefined) n += p.length / 3;
      }
      if (n > 0) window.__frames.push([Date.now(), n]);  // the wall clock Python's time.time() reads
    });
    return w;
  }
  Hooked.prototype = Orig.prototype;
  window.Worker = Hooked;
})();
"""


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def latencies(sent: list[tuple[float, int]], frames: list[tuple[float, int]]) -> list[float]:
    """ms from each publication until the page holds every point published up to and including it: with the
    publications' cumulative point counts C_k (in publication order) and the page's cumulative count F(t) (fresh
    points only, each counted once), publication k's latency is min{t : F(t) ≥ C_k} − its publication time.
    Publications with no points are left out. Order-preserving, so a late batch is never credited to an earlier
    publication (matching batch by batch did that, and one missed batch then made every later one look late)."""
    frames = sorted(frames)
    times = np.array([f[0] for f in frames], float)
    have = np.cumsum([f[1] for f in frames]) if frames else np.zeros(0)
    out, total = [], 0
    for t_pub, n in sent:
        total += n
        if n <= 0:
            continue
        k = int(np.searchsorted(have, total - 0.5))
        if k >= len(have):
            break  # never all arrived (the drain timed out): this one and the later ones are not counted
        out.append(max(0.0, times[k] - t_pub * 1000))
    return out


class Browser:
    def __init__(self):
        from playwright.sync_api import sync_playwright

        from viewer_page import CHROMIUM, CHROMIUM_ARGS

        self.pw = sync_playwright().start()
        self.browser = self.pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)

    def open(self, url: str, count: str | None = None):
        page = self.browser.new_page(viewport={"width": 1000, "height": 700})
        page.add_init_script(PAGE_HOOK)
        page.goto(url)
        page.wait_for_selector("canvas", timeout=60000)
        time.sleep(2.0)
        if count:
            page.evaluate(f"window.__count = new RegExp({json.dumps(count)})")
        page.evaluate("window.__frames.splice(0)")
        return page

    def close(self):
        self.browser.close()
        self.pw.stop()


def start_viewer(endpoint: str, fleet: str, port: int, budget: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "aerotwin.viewer", "--mode", "client", "--connect", endpoint,
                             "--no-multicast-scouting", "--fleet", fleet, "--port", str(port), "--host", "127.0.0.1",
                             "--instance", "bench", "--point-budget", str(budget), "--log-level", "WARNING",
                             "--no-query-cloud"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_heartbeat(session, service: str, instance: str, pred, timeout: float):
    box: list[Health] = []
    sub = session.declare_subscriber(keys.health(service, instance),
                                     lambda s: box.append(Health.decode(s.payload.to_bytes())))
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            if box and pred(box[-1]):
                return box[-1]
            time.sleep(0.1)
        return box[-1] if box else None
    finally:
        sub.undeclare()


def drain(page, quiet_s: float = 3.0, max_s: float = 40.0) -> list:
    """Every stamped batch, once the page has had no new points for ``quiet_s`` (a backlog drains first, so
    the slowest scans count too)."""
    frames: list = []
    last, end = time.monotonic(), time.monotonic() + max_s
    while time.monotonic() < end and time.monotonic() - last < quiet_s:
        new = page.evaluate("window.__frames.splice(0)")
        if new:
            frames += new
            last = time.monotonic()
        time.sleep(0.25)
    return frames


FRESH_NODES = "/t_inbox/"  # the viewer's nodes of new points (tiles get the same points again later)


def run(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", *argv], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def bench_scan_path(session, endpoint: str, browser: Browser, seconds: float, store: str) -> dict:
    """Run 1: the real sim → the real processor → the viewer → the page. Returns the latencies and the
    map-points messages (with their arrival times) for run 2."""
    import zenoh

    from aerotwin.bus_schema import Cmd

    fleet = "benchlat"
    bus = ["--mode", "client", "--connect", endpoint, "--no-multicast-scouting", "--log-level", "WARNING"]
    port = free_port()
    viewer = start_viewer(endpoint, fleet, port, 5_000_000)
    proc = run(["aerotwin.processor", *bus, "--fleet", fleet, "--store", store, "--c-range", "40",
                "--instance", "bench"])
    sim = None
    try:
        assert wait_heartbeat(session, "viewer", "bench", lambda h: "bus_ok" in h.values, 60), "viewer did not start"
        assert wait_heartbeat(session, "processor", "bench", lambda h: True, 60), "processor did not start"
        page = browser.open(f"http://127.0.0.1:{port}/", count=FRESH_NODES)
        scans: dict[float, float] = {}  # scan t -> wall time it arrived here
        points: list[tuple[float, float, int, bytes]] = []  # (arrival, scan t, accepted points, payload)

        turn = [0]  # the leg of the square; a collision turns to the next one (the drone flies on, as a pilot would)

        def on_scan(smp):
            m = Scan.decode(smp.payload.to_bytes())
            scans.setdefault(m.t, time.time())
            if m.collision:
                turn[0] += 1

        def on_points(smp):
            b = smp.payload.to_bytes()
            m = MapPoints.decode(b)
            points.append((time.time(), m.t, len(m.points), b))

        subs = [session.declare_subscriber(keys.scan(fleet, "d0"), on_scan),
                session.declare_subscriber(keys.map_points(fleet), on_points)]
        probe = session.declare_publisher(keys.map_points(fleet))
        wait_matched(probe)  # the viewer's (and our) subscription to map points is routed
        probe.undeclare()
        sim = run(["aerotwin.sim", *bus, "--fleet", fleet, "--drone", "d0", "--instance", "bench", "--run", "free",
                   "--rate", str(VLP16_HZ), "--lidar", "vlp16", "--c-step", "0.5", "--altitude-lock",
                   "--start-altitude", "8,8", "--seed", "3"])
        cmd = session.declare_publisher(keys.cmd(fleet, "d0"))
        t_end, k = time.monotonic() + 60.0, 0  # the sim's start (pybullet, the city) within 60 s, then the flight
        while time.monotonic() < t_end:
            if scans and t_end - time.monotonic() > seconds + 1.0:
                t_end = time.monotonic() + seconds
            leg = (int(time.monotonic() / 4.0) + turn[0]) % 4  # a square: 4 s (20 m) east, north, west, south
            cmd.put(Cmd(t=time.time(), seq=k, action=(0, 2, 1, 3)[leg]).encode())
            k += 1
            time.sleep(0.05)
        sim.terminate()
        sim.wait(15)
        frames = drain(page)
        page.close()
        for sub in subs:
            sub.undeclare()
        accepted: dict[float, int] = {}
        for _, t, n, _ in points:
            accepted[t] = accepted.get(t, 0) + n
        sent = [(t_arr, accepted.get(t, 0)) for t, t_arr in sorted(scans.items(), key=lambda kv: kv[1])]
        return {"latency_ms": latencies(sent, frames), "scans": len(scans), "points": points,
                "accepted_points": sum(accepted.values()), "page_points": int(sum(n for _, n in frames))}
    finally:
        for p in (sim, proc, viewer):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(15)


def wait_matched(pub, timeout: float = 10.0) -> None:
    """Until the router routes ``pub`` to a subscriber (a viewer's heartbeat can come before its subscription
    reached the router; a first message lost there would shift every later one in the cumulative match)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and not pub.matching_status.matching:
        time.sleep(0.05)


def replay(points: list, put, paced: bool = True) -> list[tuple[float, int]]:
    """Publish the recorded map-points messages at their recorded relative times (``paced``) or back to back (a
    burst); (publication, points)."""
    sent = []
    t0, w0 = points[0][0], time.monotonic()
    for t_arr, _, n, payload in points:
        if paced:
            time.sleep(max(0.0, w0 + (t_arr - t0) - time.monotonic()))
        sent.append((time.time(), n))
        put(payload)
    return sent


def bench_points_path(session, endpoint: str, browser: Browser, points: list) -> list[float]:
    """Run 2: run 1's map points straight to a fresh viewer."""
    import zenoh

    fleet = "benchpts"
    port = free_port()
    viewer = start_viewer(endpoint, fleet, port, 5_000_000)
    try:
        assert wait_heartbeat(session, "viewer", "bench", lambda h: "bus_ok" in h.values, 60), "viewer did not start"
        time.sleep(0.5)
        page = browser.open(f"http://127.0.0.1:{port}/", count=FRESH_NODES)
        pub = session.declare_publisher(keys.map_points(fleet), congestion_control=zenoh.CongestionControl.BLOCK)
        wait_matched(pub)
        sent = replay(points, pub.put)
        frames = drain(page)
        page.close()
        print(f"viewer: {sum(n for _, n in sent):,} points published, {sum(n for _, n in frames):,} counted in the page "
              f"({len(sent)} messages, {len(frames)} page batches)")
        return latencies(sent, frames)
    finally:
        viewer.terminate()
        viewer.wait(15)


def bench_peer_latency(browser: Browser, points: list) -> list[float]:
    """The peer: a bare viser server adding each recorded message's points as one node, from this process."""
    import viser

    port = free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    page = browser.open(f"http://127.0.0.1:{port}/")
    k = [0]

    def put(payload: bytes) -> None:
        pts = MapPoints.decode(payload).points
        server.scene.add_point_cloud(f"/m{k[0]}", pts, np.full((len(pts), 3), 128, np.uint8), point_size=0.25,
                                     precision="float32", point_shape="square", point_shading="flat")
        k[0] += 1

    sent = replay(points, put)
    frames = drain(page)
    page.close()
    server.stop()
    return latencies(sent, frames)


def bench_memory(session, endpoint: str, n_points: int) -> dict:
    import psutil
    import zenoh

    fleet = "benchmem"
    port = free_port()
    viewer = start_viewer(endpoint, fleet, port, 2_000_000)
    try:
        assert wait_heartbeat(session, "viewer", "bench", lambda h: "bus_ok" in h.values, 60), "viewer did not start"
        time.sleep(0.5)
        rss0 = psutil.Process(viewer.pid).memory_info().rss
        pub = session.declare_publisher(keys.map_points(fleet), congestion_control=zenoh.CongestionControl.BLOCK)
        rng = np.random.default_rng(1)
        chunk = 100_000
        t0 = time.perf_counter()
        for k in range(0, n_points, chunk):
            n = min(chunk, n_points - k)
            # a 500 m × 500 m city, 0–40 m high: 625 tiles of 20 m
            p = np.c_[rng.uniform(-250, 250, (n, 2)), rng.uniform(0, 40, n)].astype(np.float32)
            pub.put(MapPoints(t=time.time(), seq=k // chunk, drone=f"d{k % 3}", points=p, sensor_origins=p,
                              geo_zero=GEO).encode())
        h = wait_heartbeat(session, "viewer", "bench", lambda h: h.values.get("points_received", 0) >= n_points, 180)
        ingest_s = time.perf_counter() - t0
        time.sleep(1.5)
        rss = psutil.Process(viewer.pid).memory_info().rss
        return {"viewer_rss_mb": rss / 2**20, "viewer_rss_idle_mb": rss0 / 2**20, "ingest_s": ingest_s,
                "points_received": h.values.get("points_received") if h else None,
                "points_shown": h.values.get("points_shown") if h else None,
                "tiles": h.values.get("tiles") if h else None}
    finally:
        viewer.terminate()
        viewer.wait(15)


PEER_MEMORY = """
import sys, time, numpy as np, psutil, viser
n = int(sys.argv[1])
s = viser.ViserServer(host="127.0.0.1", port=int(sys.argv[2]), verbose=False)
rng = np.random.default_rng(1)
p = np.c_[rng.uniform(-250, 250, (n, 2)), rng.uniform(0, 40, n)].astype(np.float32)
s.scene.add_point_cloud("/all", p, np.full((n, 3), 128, np.uint8), point_size=0.25, precision="float32")
del p
time.sleep(1.5)
print("RSS_MB", psutil.Process().memory_info().rss / 2**20, flush=True)
s.stop()
"""


def bench_peer_memory(n_points: int) -> float:
    out = subprocess.run([sys.executable, "-c", PEER_MEMORY, str(n_points), str(free_port())], capture_output=True,
                         text=True, timeout=180, cwd=REPO)
    return float(next(ln.split()[1] for ln in out.stdout.splitlines() if ln.startswith("RSS_MB")))


def main(argv: list[str] | None = None) -> int:
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of flight in the latency runs (10 Hz scans)")
    ap.add_argument("--points", type=int, default=5_000_000, help="points for the memory figure")
    a = ap.parse_args(argv)

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint], no_multicast_scouting=True))
    session = zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))
    browser = Browser()
    try:
        with tempfile.TemporaryDirectory() as store:
            scan = bench_scan_path(session, endpoint, browser, a.seconds, store)
        assert scan["points"], "the processor published no map points"
        direct = bench_points_path(session, endpoint, browser, scan["points"])
        peer = bench_peer_latency(browser, scan["points"])
    finally:
        browser.close()
    try:
        mem = bench_memory(session, endpoint, a.points)
    finally:
        session.close()
        router.close()
    peer_mem = bench_peer_memory(a.points)

    def pct(v, q):
        return round(float(np.percentile(v, q)), 1) if len(v) else None

    figures = {
        "scan_to_browser_p50_ms": pct(scan["latency_ms"], 50), "scan_to_browser_p95_ms": pct(scan["latency_ms"], 95),
        "scan_samples": len(scan["latency_ms"]), "scans": scan["scans"],
        "map_points_messages": len(scan["points"]), "accepted_points": scan["accepted_points"],
        "page_points_scan_path": scan["page_points"],
        "points_to_browser_p50_ms": pct(direct, 50), "points_to_browser_p95_ms": pct(direct, 95),
        "points_samples": len(direct),
        "bare_viser_p50_ms": pct(peer, 50), "bare_viser_p95_ms": pct(peer, 95), "bare_viser_samples": len(peer),
        "viewer_rss_mb_5m": round(mem["viewer_rss_mb"], 1), "viewer_rss_idle_mb": round(mem["viewer_rss_idle_mb"], 1),
        "peer_naive_viser_rss_mb_5m": round(peer_mem, 1),
        "rss_ratio_vs_naive_viser": round(mem["viewer_rss_mb"] / peer_mem, 3),
        "points_received_5m": mem["points_received"], "points_shown_5m": mem["points_shown"],
        "tiles_5m": mem["tiles"], "ingest_5m_s": round(mem["ingest_s"], 2), "vlp16_hz": VLP16_HZ,
    }
    print(f"scan → sim/processor/viewer → browser ({figures['scan_samples']} of {figures['scans']} vlp16 scans at "
          f"{VLP16_HZ:.0f} Hz, {figures['accepted_points']:,} points accepted): p50 "
          f"{figures['scan_to_browser_p50_ms']} ms, p95 {figures['scan_to_browser_p95_ms']} ms")
    print(f"map points → viewer → browser: p50 {figures['points_to_browser_p50_ms']} ms, p95 "
          f"{figures['points_to_browser_p95_ms']} ms; peer bare viser, same messages: p50 "
          f"{figures['bare_viser_p50_ms']} ms, p95 {figures['bare_viser_p95_ms']} ms")
    print(f"memory with {a.points:,} points: viewer {figures['viewer_rss_mb_5m']} MB "
          f"({figures['points_shown_5m']:,} shown in {figures['tiles_5m']} tiles, ingested in "
          f"{figures['ingest_5m_s']} s) vs naive viser {figures['peer_naive_viser_rss_mb_5m']} MB")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
