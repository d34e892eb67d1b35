"""The Must-show flights on a real bus: the Intel Research Lab log imported, replayed through the
processor (a subprocess on a test router), the map read back from ``map/cloud``; the log's two halves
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

N_SCANS = 240
DELTA_OB = 0.25
PROC_FLAGS = ["--store", "", "--delta-ob", str(DELTA_OB), "--c-range", "40",
              # wheel odometry is centimetre-precise locally: let the Kalman filter follow it
              "--sigma-xy", "0.005", "--sigma-z", "0.005", "--sigma-v", "5.0", "--accel-q", "100"]


@pytest.fixture
def processor(zenoh_router):
    if not (REPO / "services" / "processor" / "__main__.py").exists():
        pytest.skip("the processor service is not in this tree")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "services.processor", "--fleet", "intel", "--fleet", "intelb", *PROC_FLAGS,
           *bus_argv(zenoh_router), "--log-level", "WARNING"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _replay(endpoint, path, **kw):
    from services.common.runtime import Node
    from services.field.mcap_io import ReplayConfig, replay

    argv = [str(path), *bus_argv(endpoint), "--speed", "0"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    cfg = ReplayConfig.from_args(argv)
    with Node("replay", cfg, install_signals=False) as node:
        time.sleep(0.3)
        return replay(cfg, node)


def _cloud(session, fleet):
    from bus_schema import MapPoints, keys
    from services.common.bus import query_all

    chunks = [MapPoints.decode(p) for p in query_all(session, keys.map_cloud(fleet), timeout=10)]
    pts = np.concatenate([np.asarray(c.points) for c in chunks])
    ids = np.concatenate([np.asarray(c.drone_ids) for c in chunks])
    names = chunks[0].drone_names or {}
    return pts, np.array([names[str(i)] for i in ids])


def test_intel_log_through_the_processor_two_sessions_one_map(zenoh_router, processor, tmp_path):
    from bus_schema import Step, keys
    from scipy.spatial import cKDTree
    from services.field.align import overlap_agreement, pose_matrix, place
    from services.field.importers import read_clf, write_track
    from services.field.mcap_io import recording_span

    track = read_clf(need_data("b_2d_laser_scans", "intel.clf.bz2"), count=N_SCANS)
    rec = tmp_path / "intel.mcap"
    write_track(track, rec, "intel", "robot", "clf:intel")
    first, last, _ = recording_span(rec)
    mid = (last - first) * 1e-9 / 2

    steps = {"a": 0, "b": 0, "b2": 0}
    with client_session(zenoh_router) as s:
        def count(name):
            return lambda sample: steps.__setitem__(name, steps[name] + 1)

        subs = [s.declare_subscriber(keys.step("intel", "a"), count("a")),
                s.declare_subscriber(keys.step("intel", "b"), count("b")),
                s.declare_subscriber(keys.step("intelb", "b"), count("b2"))]
        # the processor is up when it answers map/cloud for its fleet
        wait_for(lambda: _try_cloud(s, "intel"), timeout=30, what="the processor's map/cloud queryable")
        n_a = _replay(zenoh_router, rec, to_s=mid, drone="a")
        n_b = _replay(zenoh_router, rec, from_s=mid, drone="b")
        _replay(zenoh_router, rec, from_s=mid, drone="b", fleet="intelb")  # session B alone, for comparison
        scans_a = sum(1 for ts, _ in track.scans if ts - track.t[0] < mid)
        scans_b = N_SCANS - scans_a
        wait_for(lambda: steps["a"] >= scans_a and steps["b"] >= scans_b and steps["b2"] >= scans_b, timeout=60,
                 what=f"a step for every scan ({steps})")
        pts, who = _cloud(s, "intel")
        pts_b_alone, _ = _cloud(s, "intelb")
        for sub in subs:
            sub.undeclare()
    assert n_a + n_b == len(list(__import__("services.field.mcap_io", fromlist=["x"]).read_recording(rec)))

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
    assert agree["median_m"] < 0.05  # B's own map sits on A's walls where they overlap (cm, not δ_ob)
    # the same measure sees a session shifted by a consumer-GPS-like 0.5 m error
    shifted = overlap_agreement(a_pts, pts_b_alone + np.array([0.5, 0.0, 0.0], np.float32), near=1.0)
    assert shifted["median_m"] > 4 * agree["median_m"]


def _try_cloud(session, fleet):
    try:
        from bus_schema import MapPoints, keys
        from services.common.bus import query_all

        return bool(list(query_all(session, keys.map_cloud(fleet), timeout=2)))
    except Exception:
        return False
