"""Trajectory corrections re-place the past (issue 17, item 2): after the field SLAM closes a loop it sends a
``Trajectory``; the processor moves every point the drone's scans placed so far to where the corrected poses put
them, records the correction in its store, and sends the drone's points again whole (``MapPoints.replace``).

Oracles: the placement of each scan with the true pose (``scan_to_world``), a Kabsch fit of the last keyframe's
scan for the scans after it, brute-force distances for the novelty index."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from conftest import client_session, wait_for
from test_processor_node import Listener, cloud, start

from aerotwin.bus_schema import MapPoints, Scan, Telemetry, Trajectory, keys
from aerotwin.core.exploration import ExplorationParams
from aerotwin.core.frames import pose_corrections, scan_to_world
from aerotwin.core.novelty import NoveltyMap
from aerotwin.processor.kalman import KalmanParams
from aerotwin.processor.pipeline import BadInput, Pipeline

GEO = (35.0456, -85.3097, 210.0)
SCANS = 20
KEY_EVERY = 3  # a keyframe every third scan, the last one three scans before the end


def true_pose(t):
    """A straight flight at 4 m/s with a constant yaw rate: linear in position and yaw, so the trajectory's
    linear interpolation between keyframes is exact."""
    t = np.asarray(t, float)
    pos = np.stack([4.0 * t, 1.0 * t, np.full_like(t, 20.0)], -1)
    att = np.stack([np.full_like(t, 0.03), np.full_like(t, -0.02), 0.2 * t], -1)
    return pos, att


def drifted(t):
    """What the consumer GPS and the AHRS report: metres of drift growing with time, and a heading drift."""
    pos, att = true_pose(t)
    t = np.asarray(t, float)
    return pos + np.stack([0.3 * t, -0.5 * t, 0.05 * t], -1), att + np.stack([0 * t, 0 * t, 0.04 * t], -1)


def sensor_points(k: int) -> np.ndarray:
    """Scan k: a 6 × 6 grid (1 m) on a layer of its own (0.5 m apart): every point is new to a δ 0.3 m map."""
    g = np.stack(np.meshgrid(np.arange(6.0) - 2.5, np.arange(6.0) - 2.5), -1).reshape(-1, 2)
    return np.column_stack([g, np.full(len(g), -20.0 - 0.5 * k)]).astype(np.float32)


def scan_time(k: int) -> float:
    return round(0.1 * (k + 1), 6)


def telemetry_block(t0: float, t1: float, seq: int) -> Telemetry:
    times = np.round(np.arange(t0 + 0.005, t1 + 1e-9, 0.005), 6)
    pos, att = drifted(times)
    vel = np.tile([4.3, 0.5, 0.05], (len(times), 1))
    return Telemetry(t=float(times[-1]), seq=seq, times=times, position=pos, attitude=att, velocity=vel, geo_zero=GEO)


def flight() -> list:
    """The messages of the drifted flight, in order: a telemetry block up to each scan, then the scan."""
    out, t = [], 0.0
    for k in range(SCANS):
        out.append(telemetry_block(t, scan_time(k), k))
        t = scan_time(k)
        out.append(Scan(t=t, seq=k, points=sensor_points(k), step=k))
    return out


def trajectory(revision: int = 1, shift=(0.0, 0.0, 0.0)) -> Trajectory:
    kt = np.array([scan_time(k) for k in range(0, SCANS - KEY_EVERY, KEY_EVERY)])
    pos, att = true_pose(kt)
    return Trajectory(t=kt[-1], seq=revision - 1, times=kt, position=pos + np.asarray(shift), attitude=att,
                      revision=revision, loops=1, geo_zero=GEO)


def truth(k: int, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    pos, att = true_pose([scan_time(k)])
    return scan_to_world(sensor_points(k), pos[0] + np.asarray(shift), att[0])


def kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion (R, d) with b ≈ R·a + d, least squares."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    R = vt.T @ s @ u.T
    return R, cb - R @ ca


def pipeline(store=None) -> Pipeline:
    return Pipeline(ExplorationParams(delta_ob=0.3, c_range=60.0), KalmanParams(), training=False, store_dir=store,
                    fsync=False)


def feed(pipe: Pipeline) -> list[np.ndarray]:
    """The flight into a pipeline; each scan's placed points (all of them are new)."""
    placed = []
    for msg in flight():
        if isinstance(msg, Telemetry):
            pipe.on_telemetry("f", "d0", msg)
        else:
            res = pipe.on_scan("f", "d0", msg)
            assert res.map_points is not None and len(res.map_points.points) == len(msg.points)
            placed.append(np.asarray(res.map_points.points, np.float64))
    return placed


def by_scan(pipe: Pipeline) -> dict[float, np.ndarray]:
    m = pipe.fleets["f"].core.map
    return {t: m.points[m.times == t].astype(np.float64) for t in np.unique(m.times)}


def test_pose_corrections_map_a_drifted_placement_onto_the_trajectory():
    t = np.array([0.1, 0.25, 0.4, 0.7, 0.9])
    old_p, old_a = drifted(t)
    kt = np.array([0.1, 0.4, 0.7])
    R, d = pose_corrections(t, old_p, old_a, kt, *true_pose(kt))
    s = np.random.default_rng(0).normal(size=(10, 3)) * 5
    for i in range(4):  # inside the keyframes (and 0.25: between two) the corrected placement is the true one
        placed = scan_to_world(s, old_p[i], old_a[i]).astype(np.float64)
        want = scan_to_world(s, *[x[0] for x in true_pose([t[i]])])
        np.testing.assert_allclose(placed @ R[i].T + d[i], want, atol=1e-4)
    np.testing.assert_allclose(R[4], R[3], atol=1e-12)  # after the last keyframe: its correction is held
    np.testing.assert_allclose(d[4], d[3], atol=1e-9)
    np.testing.assert_allclose(R[0] @ R[0].T, np.eye(3), atol=1e-12)


def test_moved_points_are_where_the_novelty_filter_tests_new_ones():
    rng = np.random.default_rng(1)
    m = NoveltyMap(delta=0.5, max_range=1e3)
    pts = rng.uniform(-20, 20, (3000, 3)).astype(np.float32)
    m.insert(pts, np.zeros(3))
    n = len(m)
    idx = np.arange(0, n, 2)
    moved = m.points[idx] + np.float32([100.0, 0.0, 0.0])
    m.move(idx, moved, m.origins[idx])
    P = m.points.astype(np.float64)
    c = np.array([105.0, 3.0, -2.0])  # the index answers as brute force does
    np.testing.assert_array_equal(m.within(c, 6.0), np.flatnonzero(np.linalg.norm(P - c, axis=1) <= 6.0))
    probe = np.vstack([moved[:50] + 0.1, pts[idx[:50]]]).astype(np.float32)  # near the new place / the old one
    acc = m.insert(probe, np.zeros(3))
    d_min = np.array([np.min(np.linalg.norm(P - q, axis=1)) for q in probe.astype(np.float64)])
    np.testing.assert_array_equal(acc[:50], False)
    assert acc[50:].any()
    # Algorithm 1 against the map as moved (the probe's own accepted points included, in order)
    seen = P.copy()
    for q, a in zip(probe.astype(np.float64), acc):
        assert a == (np.min(np.linalg.norm(seen - q, axis=1)) >= 0.5)
        if a:
            seen = np.vstack([seen, q])
    assert d_min[:50].max() < 0.5


def test_a_trajectory_re_places_every_scan_and_survives_a_restart(tmp_path):
    pipe = pipeline(tmp_path)
    placed = feed(pipe)
    err_before = max(np.abs(placed[k] - truth(k)).max() for k in range(SCANS))
    assert err_before > 0.5  # the drift is metres: the correction has something to do
    last_key = (SCANS - KEY_EVERY - 1) // KEY_EVERY * KEY_EVERY
    out = pipe.on_trajectory("f", "d0", trajectory())
    assert all(mp.replace and mp.drone == "d0" for mp in out) and [mp.chunk for mp in out] == list(range(len(out)))
    sent = np.concatenate([mp.points for mp in out])
    assert len(sent) == sum(len(p) for p in placed) == pipe.map_size()
    got = by_scan(pipe)
    for k in range(last_key + 1):  # at and between keyframes: the true placement
        np.testing.assert_allclose(got[scan_time(k)], truth(k), atol=2e-3, err_msg=f"scan {k}")
    R, d = kabsch(placed[last_key], truth(last_key))  # after the last keyframe: moved with its correction
    for k in range(last_key + 1, SCANS):
        np.testing.assert_allclose(got[scan_time(k)], placed[k] @ R.T + d, atol=2e-3, err_msg=f"scan {k}")
    pipe.close()

    again = pipeline(tmp_path)  # the store replays the points, then the correction
    again.fleet("f")
    rec = by_scan(again)
    assert rec.keys() == got.keys()
    for t in got:
        np.testing.assert_allclose(rec[t], got[t], atol=1e-5)
    # a second revision after the restart starts from the corrected poses: 1 m east of revision 1 everywhere
    again.on_trajectory("f", "d0", trajectory(2, shift=(1.0, 0.0, 0.0)))
    moved = by_scan(again)
    for t in got:
        np.testing.assert_allclose(moved[t] - got[t], np.tile([1.0, 0.0, 0.0], (len(got[t]), 1)), atol=2e-3)
    again.close()


def test_a_trajectory_before_any_scan_or_for_a_training_fleet_moves_nothing():
    pipe = pipeline()
    assert pipe.on_trajectory("f", "d0", trajectory()) == []
    assert pipe.bad["trajectory_early"] == 1
    train = Pipeline(ExplorationParams(), KalmanParams(), training=True)
    with pytest.raises(BadInput, match="training fleet"):
        train.on_trajectory("t", "d0", trajectory())
    assert train.bad["trajectory_training"] == 1


def test_the_processor_re_places_and_resends_a_drones_points_over_the_bus(zenoh_router, tmp_path, proc_guard):
    s = client_session(zenoh_router)
    lis = Listener(s, "fz")
    proc_guard.append(start(zenoh_router, "--fleet", "fz", "--store", str(tmp_path), "--delta-ob", "0.3",
                            log=tmp_path / "log"))
    wait_for(lis.ready, 30, what="processor heartbeat")
    block = zenoh.CongestionControl.BLOCK
    pubs = {k: s.declare_publisher(k, congestion_control=block)
            for k in (keys.telemetry("fz", "d0"), keys.scan("fz", "d0"), keys.trajectory("fz", "d0"))}
    n_points = 0
    for msg in flight():
        key = keys.telemetry("fz", "d0") if isinstance(msg, Telemetry) else keys.scan("fz", "d0")
        pubs[key].put(msg.encode())
        n_points += 0 if isinstance(msg, Telemetry) else len(msg.points)
    wait_for(lambda: sum(len(m.points) for m in lis.points) >= n_points, 30, what="every scan's map points",
             progress=lambda: sum(len(m.points) for m in lis.points))
    # behind the scans on the drone's keys, in order with them: the trajectory
    pubs[keys.trajectory("fz", "d0")].put(trajectory().encode())

    def replaced() -> list[MapPoints]:
        with lis.lock:
            return [m for m in lis.points if m.replace]

    wait_for(lambda: sum(len(m.points) for m in replaced()) >= n_points, 30, what="the re-placed points")
    sent = np.concatenate([m.points for m in replaced()]).astype(np.float64)
    last_key = (SCANS - KEY_EVERY - 1) // KEY_EVERY * KEY_EVERY
    want = np.concatenate([truth(k) for k in range(last_key + 1)])
    np.testing.assert_allclose(sent[: len(want)], want, atol=2e-3)  # insertion order: scan by scan
    m = cloud(s, "fz")  # the map answers where the points are now
    np.testing.assert_allclose(np.sort(m.astype(np.float64), axis=0), np.sort(sent, axis=0), atol=1e-5)
    s.close()



def test_a_bad_trajectory_is_rejected_whole_and_moves_nothing():
    """Keyframe times out of order or none at all: refused when decoded (one SchemaError, the runtime counts it); a
    trajectory in another geographic frame than the fleet's: refused by the pipeline, counted, the map untouched."""
    import dataclasses

    from aerotwin.bus_schema import SchemaError

    good = trajectory()
    for keep, reason in ((slice(None, None, -1), "not strictly increasing"), (slice(0, 0), "no keyframes")):
        bad = dataclasses.replace(good, times=good.times[keep], position=good.position[keep],
                                  attitude=good.attitude[keep])
        with pytest.raises(SchemaError, match=reason):
            Trajectory.decode(bad.encode())
    pipe = pipeline()
    feed(pipe)
    before = pipe.fleets["f"].core.map.points.copy()
    with pytest.raises(BadInput, match="geographic zero"):
        pipe.on_trajectory("f", "d0", dataclasses.replace(good, geo_zero=(36.0, -85.0, 0.0)))
    assert pipe.bad["trajectory_geo_zero"] == 1
    np.testing.assert_array_equal(pipe.fleets["f"].core.map.points, before)
    assert pipe.on_trajectory("f", "d0", good)  # the good one after it still applies
