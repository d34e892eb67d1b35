"""The whole local stack from outside: ``aerotwin up`` on a free port, watched with a plain zenoh
session and plain msgpack (not bus_schema), then fed malformed payloads on every drone topic the
services subscribe to; every service must keep heartbeating with its ``rejected`` counter up."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import zenoh

from conftest import REPO, free_port, interrupt, wait_for

SERVICES = {"sim", "processor", "trainer", "recon", "viewer"}


def plain_session(endpoint: str) -> zenoh.Session:
    """A plain zenoh client, once the launcher's router accepts connections."""
    from aerotwin.launcher import wait_port

    host, port = endpoint.split("/")[1].rsplit(":", 1)
    assert wait_port(host, int(port), 30), f"the launcher's router on {endpoint} never came up"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def malformed(valid_scan: bytes) -> list[bytes]:
    good = msgpack.unpackb(valid_scan)
    short = dict(good)
    short["points"] = {"dtype": "<f4", "shape": [1000, 3], "data": b"\0" * 12}  # data shorter than its shape
    wrong_v = dict(good, v=999)
    return [b"", os.urandom(64), msgpack.packb(wrong_v), msgpack.packb(short), msgpack.packb([1, 2, 3]),
            msgpack.packb("not a map")]


@pytest.fixture
def stack(tmp_path, request):
    """``aerotwin up`` on free ports; ``@pytest.mark.parametrize("stack", [N], indirect=True)`` sets --drones."""
    drones = getattr(request, "param", 1)
    port, http = free_port(), free_port()
    router = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # --no-restart: these tests want today's fail-fast launcher (tests/test_healing.py covers supervision)
    # --duration: a bound for a test that hangs; the live-twin test watches it for 120 s and a few screenshots
    proc = subprocess.Popen([sys.executable, "-m", "aerotwin", "up", "--duration", "240", "--no-browser",
                             "--no-restart", "--drones", str(drones), "--port", str(http), "--router", router,
                             "--state-dir", str(tmp_path)],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    yield router, http, proc, lines
    interrupt(proc)


POINTS_BY_S, POINTS_MIN = 60.0, 100_000  # issue 13: "Points shown" >= 100,000 within 60 s of `aerotwin up`
MESH_BY_S = 45.0  # ... and a first mesh tile within 45 s
SHOTS_S = (30.0, 120.0)  # screenshots kept as artifacts (the README shows the 120 s one)


@pytest.mark.parametrize("stack", [2], indirect=True)
def test_up_serves_a_live_twin_and_survives_malformed_input(stack, artifacts_dir):
    """One `aerotwin up` with its demo defaults (2 drones), watched from outside with plain zenoh + msgpack and in
    Debian's chromium: every service heartbeats; the page's own panel shows >= 100,000 points within 60 s and a mesh
    tile within 45 s, and its pixels show points and meshes; malformed payloads on every drone topic and every topic
    the viewer reads are rejected and counted by each subscriber, and the page keeps drawing after them."""
    from viewer_page import PageReport, changed_pixels, open_page, point_pixels, read_panel, stable_screenshot

    router, http, proc, lines = stack
    t0 = time.monotonic()  # `aerotwin up` was started just before
    beats: dict[str, dict] = {}  # "service/instance" -> its last heartbeat
    scans: list[bytes] = []
    lock = threading.Lock()

    def on_health(sample):
        try:
            h = msgpack.unpackb(sample.payload.to_bytes())
            name = f"{h['service']}/{h['instance']}"
        except Exception:  # our own malformed payloads on health/sim/bogus
            return
        with lock:
            beats[name] = {**h, "_at": time.monotonic()}

    s = plain_session(router)
    s.declare_subscriber("aerotwin/health/**", on_health)
    s.declare_subscriber("aerotwin/*/drone/*/scan", lambda smp: scans.append(smp.payload.to_bytes()))

    def seen() -> set[str]:
        with lock:
            return {k.split("/")[0] for k in beats}

    def died() -> str:
        return "aerotwin up exited:\n" + "".join(lines[-40:]) if proc.poll() is not None else ""

    # The bound: every service heartbeats within 30 s of `aerotwin up`.
    wait_for(lambda: SERVICES <= seen() or died(), timeout=30, what="every service heartbeat")
    assert not died(), died()
    with lock:
        for name, h in beats.items():
            assert {"received", "published", "rejected", "queue_depth", "uptime_s"} <= set(h), name

    report = PageReport(f"http://127.0.0.1:{http}/", artifacts_dir / "up_live_twin_120s.png")
    when: dict[str, float] = {}  # condition -> seconds after `aerotwin up` it was first seen in the panel
    history: list[str] = []

    def look(page) -> None:
        try:
            read_panel(page.inner_text("body", timeout=15_000), report)
        except Exception as e:  # the page is still building its DOM (or busy drawing)
            history.append(f"{time.monotonic() - t0:.0f}s: panel not readable ({type(e).__name__})")
            return
        now = time.monotonic() - t0
        history.append(f"{now:.0f}s: {report.points_shown:,} points, {report.mesh_tiles} mesh tiles")
        if report.points_shown >= POINTS_MIN:
            when.setdefault("points", now)
        if report.mesh_tiles >= 1:
            when.setdefault("mesh", now)

    def until(page, t_s: float) -> None:
        while time.monotonic() - t0 < t_s and not died():
            look(page)
            time.sleep(0.5)

    with open_page(report.url) as page:
        until(page, SHOTS_S[0])
        png30 = page.screenshot(path=str(artifacts_dir / "up_live_twin_30s.png"))
        until(page, max(POINTS_BY_S, MESH_BY_S))
        assert not died(), died()
        trace = "; ".join(history[-8:])
        assert when.get("mesh", 1e9) <= MESH_BY_S, f"no mesh tile in the panel within {MESH_BY_S:.0f} s: {trace}"
        assert when.get("points", 1e9) <= POINTS_BY_S, \
            f"'Points shown' below {POINTS_MIN:,} {POINTS_BY_S:.0f} s after aerotwin up: {trace}"
        assert point_pixels(png30) > 500, "the 30 s screenshot shows no points"
        print(f"first mesh tile at {when['mesh']:.0f} s, {POINTS_MIN:,} points at {when['points']:.0f} s; {trace}")

        # Malformed payloads on every drone topic of both fleets (the twin's and the policy's) and on every topic
        # the viewer reads; each subscriber counts them, and the page keeps drawing.
        wait_for(lambda: scans, timeout=30, what="a scan from a sim")
        with lock:
            before = {name: h["rejected"] for name, h in beats.items()}
        shown_before = report.points_shown
        bad = malformed(scans[-1])
        topics = [f"aerotwin/{f}/drone/d0/{t}" for f in ("city", "city-policy")
                  for t in ("telemetry", "scan", "cmd", "step")]
        topics += ["aerotwin/city/map/points", "aerotwin/city/map/mesh/0_0", "aerotwin/city/trainer/metrics",
                   "aerotwin/health/sim/bogus"]
        for topic in topics:
            for payload in bad:
                s.put(topic, payload)
        sent_at = time.monotonic()
        n = len(bad)
        # each subscriber's topics among those (FIFO topics count every payload; the viewer's LATEST topics at least
        # the last payload per key: trainer/metrics and health/sim/bogus, which nothing else publishes on)
        expected = {"sim/d0": n, "processor/local": 2 * n, "processor/policy": 2 * n, "trainer/local": n,
                    "recon/local": n, "viewer/local": n + 2}

        def counted():
            with lock:
                fresh = all(n in beats and beats[n]["_at"] > sent_at + 1.0 for n in expected)
                got = {n: beats[n]["rejected"] - before.get(n, 0) for n in expected if n in beats}
            return fresh and all(got.get(name, 0) >= k for name, k in expected.items()) and got

        try:
            wait_for(counted, timeout=30, what="fresh heartbeats with every subscriber's rejected counter up")
        except BaseException:
            with lock:
                state = {n: (beats[n]["rejected"] - before.get(n, 0), round(time.monotonic() - beats[n]["_at"], 1))
                         for n in expected if n in beats}
            raise AssertionError(f"(rejected since, seconds since last heartbeat) per subscriber: {state}; "
                                 f"expected at least: {expected}")
        until(page, SHOTS_S[1])
        assert not died(), died()
        assert report.points_shown > shown_before, f"the page stopped drawing after the malformed payloads: " \
                                                   f"{shown_before:,} then {report.points_shown:,} points"
        png = stable_screenshot(page, str(report.screenshot), settle_s=1.0, timeout=10.0)
        # force: a page drawing ~0.5 M points in software WebGL is seldom "stable" for Playwright's actionability wait
        page.get_by_label("Show mesh tiles").click(force=True, timeout=60_000)
        without = stable_screenshot(page, str(artifacts_dir / "up_live_twin_120s_nomesh.png"), settle_s=1.0,
                                    timeout=10.0)
        page.get_by_label("Show mesh tiles").click(force=True, timeout=60_000)
        assert point_pixels(png) > 500 and changed_pixels(png, without) > 500, \
            f"points {point_pixels(png)} px, meshes {changed_pixels(png, without)} px in {report.screenshot}"
    s.close()


def test_up_exits_nonzero_naming_a_dead_service(stack, tmp_path):
    """kill -9 one service: the launcher says which one died, stops the rest, and exits non-zero. Before that, the
    resolved configurations it and its processor wrote (STATE_DIR/config.json, STORE/config.json) rebuild the
    processes that run."""
    import psutil

    from aerotwin.launcher import plan, read_resolved
    from aerotwin.processor.config import ProcessorConfig

    router, _http, proc, lines = stack
    s = plain_session(router)
    seen: set[str] = set()
    s.declare_subscriber("aerotwin/health/**", lambda smp: seen.add(msgpack.unpackb(smp.payload.to_bytes())["service"]))
    wait_for(lambda: "processor" in seen or proc.poll() is not None, timeout=30, what="the processor's heartbeat")
    children = psutil.Process(proc.pid).children()
    running = sorted(c.cmdline() for c in children)
    assert running == sorted(argv for _, argv in plan(read_resolved(tmp_path / "config.json")))
    (mapping,) = [c.cmdline() for c in children if "aerotwin.processor" in c.cmdline() and "local" in c.cmdline()]
    assert ProcessorConfig.read_resolved(tmp_path / "store" / "config.json") == \
        ProcessorConfig.from_args(mapping[mapping.index("aerotwin.processor") + 1:])
    victims = [c for c in children if "aerotwin.processor" in c.cmdline() and "local" in c.cmdline()]  # not policy
    assert len(victims) == 1
    victims[0].kill()
    assert proc.wait(30) != 0
    out = "".join(lines)
    assert "processor exited" in out, out[-3000:]
    left = [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    assert not left, f"the launcher left services running: {[c.cmdline() for c in left]}"
    s.close()
