"""Viewer benchmark: how fast new points reach a browser, and what the viewer holds with 5 M points.

1. Latency at the vlp16 rate (10 scans/s, 16 channels × 1800 azimuths = 28,800 returns): the bench publishes
   telemetry (200 Hz) and scans on a real zenoh router; a real processor turns them into map points; the
   viewer (a subprocess, as in `aerotwin up`) sends them to Debian's chromium (Playwright). A WebSocket hook
   in the page stamps every batch of decoded messages as it reaches the page's main thread (viser decodes in a
   Web Worker) and counts its points; scan k's latency is the time from its publication until 90 % of the
   points the processor accepted from it have arrived (merged re-sends of older points are not counted twice:
   a publication's batch ends where the next publication starts). If the processor
   cannot run, the same is measured from map-points publication (and said so in `latency_path`).
   Peer, same browser, same rate: a bare viser server in this process adding each scan's points itself
   (no bus, no tiling) — viser's own floor.
2. Memory: 5 M points published as map points; the viewer's RSS (psutil) once it holds them all, against a
   peer that keeps them in one viser point cloud (what a naive viewer does).

    .venv/bin/python bench/viewer.py [--scans 100] [--points 5000000]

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

from aerotwin.bus_schema import Health, MapPoints, Scan, Telemetry, keys  # noqa: E402
from aerotwin.common.bus import zenoh_config  # noqa: E402

GEO = (35.0456, -85.3097, 210.0)
VLP16_HZ = 10.0
VLP16_POINTS = 16 * 1800

PAGE_HOOK = """
window.__frames = [];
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
        if (p && p.length !== undefined) n += p.length / 3;
      }
      if (n > 0) window.__frames.push([performance.timeOrigin + performance.now(), n]);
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


def vlp16_scan(rng: np.random.Generator) -> np.ndarray:
    """28,800 returns of a 16-channel, ±15°, 0.2° LiDAR in a random 5–80 m scene (sensor frame)."""
    el = np.deg2rad(np.repeat(np.linspace(-15, 15, 16), 1800))
    az = np.deg2rad(np.tile(np.arange(1800) * 0.2, 16))
    r = rng.uniform(5.0, 80.0, el.size)
    return np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)].astype(np.float32)


def latencies(sent: list[tuple[float, int]], frames: list[tuple[float, int]]) -> list[float]:
    """ms from each publication until (90 % of) its points reached the page; frames = (time ms, points)."""
    out, j = [], 0
    frames = sorted(frames)
    for k, (t_pub, n) in enumerate(sent):
        t_next = sent[k + 1][0] if k + 1 < len(sent) else float("inf")
        need, got = 0.9 * n, 0
        while j < len(frames) and frames[j][0] < t_pub * 1000:
            j += 1
        while j < len(frames) and got < need:
            got += frames[j][1]
            j += 1
        if got >= need and n > 0:
            out.append(frames[j - 1][0] - t_pub * 1000)
        while j < len(frames) and frames[j][0] < t_next * 1000 and got >= need:
            j += 1  # the rest of this publication's batch (merges) is not the next one's
    return out


class Browser:
    def __init__(self):
        from playwright.sync_api import sync_playwright

        from viewer_page import CHROMIUM, CHROMIUM_ARGS

        self.pw = sync_playwright().start()
        self.browser = self.pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)

    def open(self, url: str):
        page = self.browser.new_page(viewport={"width": 1000, "height": 700})
        page.add_init_script(PAGE_HOOK)
        page.goto(url)
        page.wait_for_selector("canvas", timeout=60000)
        time.sleep(2.0)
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


def bench_latency(session, endpoint: str, browser: Browser, n_scans: int, with_processor: bool) -> dict:
    import zenoh

    fleet = "benchlat"
    port = free_port()
    viewer = start_viewer(endpoint, fleet, port, 5_000_000)
    proc = None
    if with_processor:
        proc = subprocess.Popen([sys.executable, "-m", "aerotwin.processor", "--mode", "client", "--connect",
                                 endpoint, "--no-multicast-scouting", "--fleet", fleet, "--store", "",
                                 "--c-range", "100", "--instance", "bench", "--log-level", "WARNING"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_heartbeat(session, "viewer", "bench", lambda h: "bus_ok" in h.values, 60), "viewer did not start"
        time.sleep(0.5)  # subscriptions declared: let them reach the router
        if proc is not None and wait_heartbeat(session, "processor", "bench", lambda h: True, 60) is None:
            print("processor did not start: measuring from map-points publication instead")
            proc.terminate()
            proc = None
        page = browser.open(f"http://127.0.0.1:{port}/")
        rng = np.random.default_rng(0)
        accepted: dict[float, int] = {}
        sub = session.declare_subscriber(keys.map_points(fleet),
                                         lambda s: accepted.__setitem__(*(lambda m: (m.t, len(m.points)))(
                                             MapPoints.decode(s.payload.to_bytes()))))
        stop = threading.Event()
        pos = np.array([0.0, 0.0, 40.0])

        def telemetry():
            pub = session.declare_publisher(keys.telemetry(fleet, "d0"))
            k = 0
            while not stop.is_set():
                pub.put(Telemetry(t=time.time(), seq=k, position=pos.copy(), attitude=np.zeros(3),
                                  velocity=np.array([2.0, 0, 0]), geo_zero=GEO).encode())
                k += 1
                stop.wait(0.005)

        sent: list[tuple[float, int]] = []
        if proc is not None:
            threading.Thread(target=telemetry, daemon=True).start()
            time.sleep(1.0)
            scan_pub = session.declare_publisher(keys.scan(fleet, "d0"),
                                                 congestion_control=zenoh.CongestionControl.BLOCK)
        pts_pub = session.declare_publisher(keys.map_points(fleet), congestion_control=zenoh.CongestionControl.BLOCK)
        t_scans = []
        next_t = time.monotonic()
        for k in range(n_scans):
            pos[0] += 2.0 / VLP16_HZ
            pts = vlp16_scan(rng)
            t = time.time()
            if proc is not None:
                scan_pub.put(Scan(t=t, seq=k, points=pts, step=k).encode())
            else:
                world = pts + pos.astype(np.float32)
                pts_pub.put(MapPoints(t=t, seq=k, drone="d0", points=world, sensor_origins=world * 0 + pos.astype(
                    np.float32), geo_zero=GEO).encode())
                sent.append((t, len(world)))
            t_scans.append(t)
            next_t += 1.0 / VLP16_HZ
            time.sleep(max(0.0, next_t - time.monotonic()))
        frames = drain(page)
        stop.set()
        page.close()
        sub.undeclare()
        if proc is not None:
            sent = [(t, accepted.get(t, 0)) for t in t_scans]
            if sum(n for _, n in sent) == 0:
                print("the processor published no map points for the scans (timestamps did not match?)")
        lat = latencies(sent, frames)
        return {"latency_ms": lat, "path": "scan→processor→viewer→browser" if proc is not None
                else "map points→viewer→browser", "points_per_message": float(np.mean([n for _, n in sent]))}
    finally:
        for p in (proc, viewer):
            if p is not None:
                p.terminate()
                p.wait(15)


def bench_peer_latency(browser: Browser, n_scans: int) -> list[float]:
    """A bare viser server: each scan's points added as one node, straight from this process."""
    import viser

    port = free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    page = browser.open(f"http://127.0.0.1:{port}/")
    rng = np.random.default_rng(0)
    sent = []
    next_t = time.monotonic()
    for k in range(n_scans):
        pts = vlp16_scan(rng) + np.float32([k * 0.2, 0, 40])
        t = time.time()
        server.scene.add_point_cloud(f"/scan{k}", pts, np.full((len(pts), 3), 128, np.uint8), point_size=0.25,
                                     precision="float16")
        sent.append((t, len(pts)))
        next_t += 1.0 / VLP16_HZ
        time.sleep(max(0.0, next_t - time.monotonic()))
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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=100, help="scans in the latency run (10 s at 10 Hz)")
    ap.add_argument("--points", type=int, default=5_000_000, help="points for the memory figure")
    ap.add_argument("--no-processor", action="store_true", help="measure from map-points publication only")
    a = ap.parse_args(argv)

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint], no_multicast_scouting=True))
    session = zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))
    browser = Browser()
    try:
        lat = bench_latency(session, endpoint, browser, a.scans, not a.no_processor)
        direct = bench_latency(session, endpoint, browser, a.scans, False) if not a.no_processor else lat
        peer = bench_peer_latency(browser, a.scans)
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
        "latency_p50_ms": pct(lat["latency_ms"], 50), "latency_p95_ms": pct(lat["latency_ms"], 95),
        "latency_path": lat["path"], "latency_samples": len(lat["latency_ms"]),
        "points_per_message": round(lat["points_per_message"], 1),
        "viewer_only_latency_p50_ms": pct(direct["latency_ms"], 50),
        "viewer_only_latency_p95_ms": pct(direct["latency_ms"], 95),
        "peer_viser_direct_latency_p50_ms": pct(peer, 50), "peer_viser_direct_latency_p95_ms": pct(peer, 95),
        "viewer_rss_mb_5m": round(mem["viewer_rss_mb"], 1), "viewer_rss_idle_mb": round(mem["viewer_rss_idle_mb"], 1),
        "peer_naive_viser_rss_mb_5m": round(peer_mem, 1),
        "rss_ratio_vs_naive_viser": round(mem["viewer_rss_mb"] / peer_mem, 3),
        "points_received_5m": mem["points_received"], "points_shown_5m": mem["points_shown"],
        "tiles_5m": mem["tiles"], "ingest_5m_s": round(mem["ingest_s"], 2), "vlp16_hz": VLP16_HZ,
    }
    print(f"latency ({figures['latency_path']}, {figures['latency_samples']} scans at {VLP16_HZ:.0f} Hz, "
          f"{figures['points_per_message']:.0f} points each): p50 {figures['latency_p50_ms']} ms, "
          f"p95 {figures['latency_p95_ms']} ms")
    print(f"viewer only (map points → browser): p50 {figures['viewer_only_latency_p50_ms']} ms, "
          f"p95 {figures['viewer_only_latency_p95_ms']} ms; peer bare viser: p50 "
          f"{figures['peer_viser_direct_latency_p50_ms']} ms, p95 {figures['peer_viser_direct_latency_p95_ms']} ms")
    print(f"memory with {a.points:,} points: viewer {figures['viewer_rss_mb_5m']} MB "
          f"({figures['points_shown_5m']:,} shown in {figures['tiles_5m']} tiles, ingested in "
          f"{figures['ingest_5m_s']} s) vs naive viser {figures['peer_naive_viser_rss_mb_5m']} MB")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
