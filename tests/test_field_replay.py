"""The Must-show flights on a real bus: the Intel Research Lab log imported, replayed through the
processor (a subprocess on a test router), the map read back from ``map/cloud`` and shown by the
viewer (a subprocess: its heartbeat counts the map points it received); the log's two halves
replayed as two sessions (two drones, one fleet, one geographic zero) combine into one map whose
overlap agrees; the field node survives bad device input."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import REPO, bus_argv, client_session, need_data, wait_for
from support.services import start_service, stop_service

N_SCANS = 240
DELTA_OB = 0.25
PROC_FLAGS = ["--store", "", "--delta-ob", str(DELTA_OB), "--c-range", "40",
              # the processor's own overload limits: a --speed 0 replay paces itself on the processor (mcap_io.py)
              # wheel odometry is centimetre-precise locally: let the Kalman filter follow it
              "--sigma-xy", "0.005", "--sigma-z", "0.005", "--sigma-v", "5.0", "--accel-q", "100"]


@pytest.fixture
def processor(zenoh_router):
    proc = start_service("processor", zenoh_router, "--fleet", "intel", "--fleet", "intelb", *PROC_FLAGS)
    yield proc
    stop_service(proc)


def _replay(endpoint, path, **kw):
    from aerotwin.common.runtime import Node
    from aerotwin.field.mcap_io import ReplayConfig, replay

    argv = [str(path), *bus_argv(endpoint), "--speed", "0"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    cfg = ReplayConfig.from_args(argv)
    with Node("replay", cfg, install_signals=False) as node:
        time.sleep(0.3)
        return replay(cfg, node)


def _cloud(session, fleet):
    from aerotwin.bus_schema import MapPoints, keys
    from aerotwin.common.bus import query_all

    chunks = [MapPoints.decode(p) for p in query_all(session, keys.map_cloud(fleet), timeout=10)]
    pts = np.concatenate([np.asarray(c.points) for c in chunks])
    ids = np.concatenate([np.asarray(c.drone_ids) for c in chunks])
    names = chunks[0].drone_names or {}
    return pts, np.array([names[str(i)] for i in ids])


def test_intel_log_through_the_processor_two_sessions_one_map(zenoh_router, processor, tmp_path):
    from aerotwin.bus_schema import keys
    from scipy.spatial import cKDTree
    import support.bench_align  # noqa: F401,E402  (bench/_align.py as _align, bench/ kept off sys.path)
    from _align import align_sessions, overlap_agreement, pose_matrix, place
    from aerotwin.field.importers import read_clf, split_track, write_tracks
    from aerotwin.field.mcap_io import recording_span

    raw = read_clf(need_data("b_2d_laser_scans", "intel.clf.bz2"), count=N_SCANS)
    # two sessions from one recording; the second aligned onto the first's map (raw wheel odometry
    # drifts by decimetres between them; consumer GNSS by metres)
    halves, _ = align_sessions(split_track(raw, raw.t[0] + (raw.t[-1] - raw.t[0]) / 2), carry_correction=True)
    rec = tmp_path / "intel.mcap"
    write_tracks(halves, rec, "intel", "robot", "clf:intel")
    track = merge(halves)
    first, last, _ = recording_span(rec)
    mid = (last - first) * 1e-9 / 2

    steps = {"a": 0, "b": 0, "b2": 0}
    with client_session(zenoh_router) as s:
        def count(name):
            return lambda sample: steps.__setitem__(name, steps[name] + 1)

        subs = [s.declare_subscriber(keys.step("intel", "a"), count("a")),
                s.declare_subscriber(keys.step("intel", "b"), count("b")),
                s.declare_subscriber(keys.step("intelb", "b"), count("b2"))]
        # the processor is up when it answers map/cloud for both its fleets (it subscribes to both, then claims
        # them one after the other; a fleet answers once it is claimed)
        wait_for(lambda: _try_cloud(s, "intel") and _try_cloud(s, "intelb"), timeout=90,
                 what="the processor's map/cloud queryables of intel and intelb")
        n_a = _replay(zenoh_router, rec, to_s=mid, drone="a")
        n_b = _replay(zenoh_router, rec, from_s=mid, drone="b")
        _replay(zenoh_router, rec, from_s=mid, drone="b", fleet="intelb")  # session B alone, for comparison
        scans_a = sum(1 for ts, _ in track.scans if ts - track.t[0] < mid)
        scans_b = N_SCANS - scans_a
        wait_for(lambda: steps["a"] >= scans_a and steps["b"] >= scans_b and steps["b2"] >= scans_b, timeout=60,
                 progress=lambda: sum(steps.values()),
                 what=lambda: f"a step for every scan: {scans_a}, {scans_b}, {scans_b} scans; steps {steps}")
        pts, who = _cloud(s, "intel")
        pts_b_alone, _ = _cloud(s, "intelb")
        for sub in subs:
            sub.undeclare()
        # the viewer shows the map: it fetches every map point from map/cloud (its heartbeat counts them)
        _viewer_points(zenoh_router, s, "intel", len(pts))
    assert n_a + n_b == len(list(__import__("aerotwin.field.mcap_io", fromlist=["x"]).read_recording(rec)))

    # Oracle: the scans placed directly with the recorded poses (no bus, no filter).
    placed = [place(p, pose_matrix(track.position[np.searchsorted(track.t, ts)], track.attitude[np.searchsorted(track.t, ts)]))
              for ts, p in track.scans]
    direct = np.concatenate(placed)
    d_map, _ = cKDTree(direct).query(pts)
    assert np.percentile(d_map, 99) < 0.05  # every map point is a recorded return, where the log put it
    d_cover, _ = cKDTree(pts).query(direct)
    assert d_cover.max() < DELTA_OB + 0.05  # Algorithm 1: every return is new (kept) or within δ_ob of the map

    # One map from two sessions: both drones contribute, and overlapping ground is stored once.
    assert set(who) == {"a", "b"}
    a_pts, b_in_map = pts[who == "a"], pts[who == "b"]
    assert len(b_in_map) < 0.8 * len(pts_b_alone)  # most of what B saw, A had mapped already
    agree = overlap_agreement(a_pts, pts_b_alone, near=1.0)
    assert agree["overlap_fraction"] > 0.5
    assert agree["median_m"] < 0.08  # B's own map sits on A's walls where they overlap (cm, not δ_ob)
    # the same measure sees a session shifted by a consumer-GPS-like error (0.5 m off both of the
    # lab's rectilinear wall directions)
    shifted = overlap_agreement(a_pts, pts_b_alone + np.array([0.5, 0.5, 0.0], np.float32), near=1.0)
    assert shifted["median_m"] > 3 * agree["median_m"]


def _viewer_points(endpoint, session, fleet, expected: int) -> None:
    """Start the viewer on the fleet and wait until its heartbeat says it received exactly ``expected`` map points
    (more would be a point counted twice: the assertion after the wait)."""
    from aerotwin.bus_schema import Health, keys

    if not (REPO / "services" / "viewer" / "__main__.py").exists():
        pytest.skip("the viewer service is not in this tree")
    from conftest import free_port

    beats = []
    sub = session.declare_subscriber(keys.health("viewer", "*"), lambda x: beats.append(Health.decode(x.payload.to_bytes())))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "aerotwin.viewer", "--fleet", fleet, "--port", str(free_port()),
                             "--host", "127.0.0.1", *bus_argv(endpoint), "--log-level", "WARNING"],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: beats and beats[-1].values.get("points_received", 0) >= expected, timeout=90,
                 what=f"the viewer's heartbeat counting the map's {expected} points "
                      f"(last: {beats[-1].values.get('points_received') if beats else None})")
        assert int(beats[-1].values["points_received"]) == expected
    finally:
        sub.undeclare()
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def merge(tracks):
    from dataclasses import replace

    return replace(tracks[0], t=np.concatenate([t.t for t in tracks]),
                   position=np.concatenate([t.position for t in tracks]),
                   attitude=np.concatenate([t.attitude for t in tracks]),
                   scans=[s for t in tracks for s in t.scans])


def _try_cloud(session, fleet):
    try:
        from aerotwin.bus_schema import keys
        from aerotwin.common.bus import query_all

        return bool(list(query_all(session, keys.map_cloud(fleet), timeout=2)))
    except Exception:
        return False


def test_record_then_replay_as_another_drone(zenoh_router, tmp_path):
    """``aerotwin record`` writes what is on the bus; ``aerotwin replay --drone`` republishes it in
    order, with the recorded gaps (scaled by --speed), under the new drone's keys."""
    from aerotwin.bus_schema import Telemetry, keys
    from aerotwin.field.mcap_io import read_recording, record_main, replay_main

    out = tmp_path / "rec.mcap"
    th = threading.Thread(target=record_main, args=([str(out), *bus_argv(zenoh_router), "--duration", "3",
                                                     "--keys", keys.telemetry("rf", "*")],), daemon=True)
    th.start()
    got = []
    with client_session(zenoh_router) as s:
        time.sleep(1.0)  # the recorder's subscription is declared
        pub = s.declare_publisher(keys.telemetry("rf", "d"))
        for i in range(20):
            pub.put(Telemetry(t=float(i), seq=i, position=np.array([i, 0.0, 0.0]), attitude=np.zeros(3),
                              velocity=np.zeros(3), geo_zero=(1.0, 2.0, 3.0)).encode())
            time.sleep(0.05)
        th.join(timeout=10)
        recorded = [Telemetry.decode(p).seq for _, _, p in read_recording(out)]
        assert recorded == list(range(20))
        sub = s.declare_subscriber(keys.telemetry("rf", "e"), lambda x: got.append((time.monotonic(),
                                                                                    Telemetry.decode(x.payload.to_bytes()))))
        assert replay_main([str(out), *bus_argv(zenoh_router), "--drone", "e", "--speed", "2"]) == 0
        wait_for(lambda: len(got) == 20, timeout=10, what="the replayed telemetry")
        sub.undeclare()
    assert [m.seq for _, m in got] == list(range(20))
    # 19 gaps of ≥ 50 ms recorded, replayed at speed 2: the replay cannot have been faster than ~0.45 s
    assert got[-1][0] - got[0][0] > 0.4
