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

from conftest import REPO, free_port, wait_for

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
    proc = subprocess.Popen([sys.executable, "-m", "aerotwin", "up", "--duration", "150", "--no-browser",
                             "--no-restart", "--drones", str(drones), "--port", str(http), "--router", router,
                             "--state-dir", str(tmp_path)],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    yield router, http, proc, lines
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_up_heartbeats_and_survives_malformed_input(stack):
    router, _http, proc, lines = stack
    beats: dict[str, list[dict]] = {}
    scans: list[bytes] = []
    lock = threading.Lock()

    def on_health(sample):
        h = msgpack.unpackb(sample.payload.to_bytes())
        with lock:
            beats.setdefault(h["service"], []).append({**h, "_at": time.monotonic()})

    s = plain_session(router)
    s.declare_subscriber("aerotwin/health/**", on_health)
    s.declare_subscriber("aerotwin/city/drone/*/scan", lambda smp: scans.append(smp.payload.to_bytes()))
    # The bound: every service heartbeats within 30 s of `aerotwin up`.
    wait_for(lambda: SERVICES <= set(beats) or proc.poll() is not None, timeout=30, what="every service heartbeat")
    assert proc.poll() is None, "aerotwin up exited:\n" + "".join(lines[-40:])
    assert SERVICES <= set(beats), f"no heartbeat from {SERVICES - set(beats)}"
    for h in (beats[name][-1] for name in SERVICES):
        assert {"received", "published", "rejected", "queue_depth", "uptime_s"} <= set(h)

    wait_for(lambda: scans, timeout=30, what="a scan from the sim")
    before = {name: beats[name][-1]["rejected"] for name in SERVICES}
    bad = malformed(scans[-1])
    for topic in ("telemetry", "scan", "cmd", "step"):
        for payload in bad:
            s.put(f"aerotwin/city/drone/d0/{topic}", payload)
    for topic in ("map/points",):
        for payload in bad:
            s.put(f"aerotwin/city/{topic}", payload)

    # Every subscriber of those topics counts them; every service keeps heartbeating afterwards.
    sent_at = time.monotonic()
    time.sleep(3.0)

    def all_alive_and_counted():
        with lock:
            fresh = all(beats[n][-1]["_at"] > sent_at + 1.0 for n in SERVICES)
            counted = {n: beats[n][-1]["rejected"] - before[n] for n in SERVICES}
        return fresh and all(v > 0 for v in counted.values()) and counted

    try:
        counted = wait_for(all_alive_and_counted, timeout=20, what="fresh heartbeats with rejected counters up")
    except BaseException:
        with lock:
            state = {n: (beats[n][-1]["rejected"] - before[n], round(time.monotonic() - beats[n][-1]["_at"], 1))
                     for n in SERVICES}
        raise AssertionError(f"(rejected since, seconds since last heartbeat) per service: {state}")
    assert proc.poll() is None, "a service died:\n" + "".join(lines[-40:])
    for n, v in counted.items():
        assert v >= len(bad), f"{n} counted only {v} of the {len(bad)} malformed payloads on its topics"
    s.close()


def test_up_exits_nonzero_naming_a_dead_service(stack):
    """kill -9 one service: the launcher says which one died, stops the rest, and exits non-zero."""
    import psutil

    router, _http, proc, lines = stack
    s = plain_session(router)
    seen: set[str] = set()
    s.declare_subscriber("aerotwin/health/**", lambda smp: seen.add(msgpack.unpackb(smp.payload.to_bytes())["service"]))
    wait_for(lambda: "processor" in seen or proc.poll() is not None, timeout=30, what="the processor's heartbeat")
    children = psutil.Process(proc.pid).children()
    victims = [c for c in children if "aerotwin.processor" in " ".join(c.cmdline())]
    assert len(victims) == 1
    victims[0].kill()
    assert proc.wait(30) != 0
    out = "".join(lines)
    assert "processor exited" in out, out[-3000:]
    left = [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    assert not left, f"the launcher left services running: {[c.cmdline() for c in left]}"
    s.close()


@pytest.mark.parametrize("stack", [2], indirect=True)
def test_up_serves_a_live_twin_with_points_and_a_mesh_tile(stack, artifacts_dir):
    """The page `aerotwin up` serves, in Debian's chromium: points and a mesh tile appear, seen in the page's own
    panel and in its rendered pixels; the screenshot is kept as an artifact."""
    from viewer_page import check_page

    router, http, proc, lines = stack
    plain_session(router).close()  # the router is up
    report = check_page(f"http://127.0.0.1:{http}/", artifacts_dir / "up_live_twin.png", min_points=500,
                        min_meshes=1, timeout=150)
    assert proc.poll() is None, "aerotwin up exited:\n" + "".join(lines[-40:])
    assert not report.bus_unreachable, report.summary()
    assert report.points_shown >= 500 and report.mesh_tiles >= 1, report.summary()
    assert report.point_pixels > 500 and report.mesh_pixels > 500, report.summary()
    assert report.screenshot.exists()
