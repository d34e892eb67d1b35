"""Field SLAM (aerotwin.field.slam) against geometric oracles: a 2D LiDAR ray-cast in a square
corridor with known walls, driven along a known path.

* a loop closure removes drift injected while the scans were blind, to within the noise;
* the GNSS prior pulls a trajectory that starts biased back within the fix's σ;
* a second session, relocated by a GNSS-sized offset, lands on the first within δ_ob;
* bad input (no returns, NaN points, an odometry jump, a lost fix) is counted and placed by the
  telemetry prior, never by a false match;
* the relative-pose metric (Kümmerle et al. 2009) against a hand-computed case;
* ``aerotwin import clf --align`` writes the corrected poses, decodable with plain msgpack;
* on the real MIT CSAIL log, a revisited place maps where it was mapped the first time (an independent ICP).
"""

from __future__ import annotations


import numpy as np

from conftest import need_data
from aerotwin.core.exploration_params import ExplorationParams
from aerotwin.core.frames import inverse_pose as inv
from aerotwin.core.frames import pose_matrix
from aerotwin.field.slam import FieldSlam, SlamParams, relative_pose_error

import support.bench_align  # noqa: F401,E402  (bench/_align.py as _align, bench/ kept off sys.path)

DELTA_OB = ExplorationParams().delta_ob
RANGE_SIGMA = 0.01


def _corridor_segments() -> np.ndarray:
    """(S, 4) wall segments x0, y0, x1, y1: a square corridor 2 m wide between a 24 m outer and a
    20 m inner square, with pillars in alcoves every few metres (what breaks the corridor's symmetry
    along its length); seeded so the alcoves differ side by side."""
    rng = np.random.default_rng(11)
    segs = []

    def box(x0, y0, x1, y1):
        segs.extend([(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)])

    box(-12, -12, 12, 12)
    box(-10, -10, 10, 10)
    for pos in np.arange(-9.0, 9.0, 2.5):  # small posts on the inner wall, jittered
        for side in range(4):
            p = pos + rng.uniform(-0.6, 0.6)
            w = rng.uniform(0.2, 0.5)
            if side == 0:
                box(p, -10.4, p + w, -10.0)
            elif side == 1:
                box(10.0, p, 10.4, p + w)
            elif side == 2:
                box(p, 10.0, p + w, 10.4)
            else:
                box(-10.4, p, -10.0, p + w)
    return np.asarray(segs, float)


SEGMENTS = _corridor_segments()


def _scan(x: float, y: float, yaw: float, rng, n: int = 360, max_range: float = 8.0) -> np.ndarray:
    """Ray-cast a 360° planar scan from (x, y, yaw) against SEGMENTS: points in the sensor frame,
    range noise σ RANGE_SIGMA, misses dropped. The oracle geometry."""
    a = np.linspace(-np.pi, np.pi, n, endpoint=False)
    d = np.stack([np.cos(a + yaw), np.sin(a + yaw)], 1)  # (n, 2) world directions
    p, q = SEGMENTS[:, :2], SEGMENTS[:, 2:] - SEGMENTS[:, :2]  # (S, 2)
    o = np.array([x, y])
    denom = d[:, None, 0] * q[None, :, 1] - d[:, None, 1] * q[None, :, 0]  # (n, S)
    w = p[None] - o
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * q[None, :, 1] - w[..., 1] * q[None, :, 0]) / denom
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, np.inf).min(axis=1)
    hit = t < max_range
    r = t[hit] + rng.normal(0, RANGE_SIGMA, hit.sum())
    return np.stack([r * np.cos(a[hit]), r * np.sin(a[hit]), np.zeros(hit.sum())], 1).astype(np.float32)


def _loop_path(laps: float = 1.25, step: float = 0.25) -> np.ndarray:
    """(K, 3) x, y, yaw round the corridor's centre line (a 22 m square), counter-clockwise; a
    drone needs not face its way: the heading swings smoothly by ±17° (0.3 rad)."""
    corners = np.array([(-11.0, -11.0), (11.0, -11.0), (11.0, 11.0), (-11.0, 11.0)])
    pts = []
    total = laps * 88.0
    s = 0.0
    while s <= total:
        k = int(s // 22.0) % 4
        f = (s % 22.0) / 22.0
        a, b = corners[k], corners[(k + 1) % 4]
        pts.append((*(a + f * (b - a)), 0.3 * np.sin(s / 7.0)))
        s += step
    return np.asarray(pts)


def _truth(path):
    return np.stack([pose_matrix([x, y, 0.0], [0.0, 0.0, yaw]) for x, y, yaw in path])


def _run(slam: FieldSlam, path, prior_xyyaw, rng, fix=0, dark=(), dt=0.1):
    """Feed the scans of ``path`` with the telemetry ``prior_xyyaw``; scans in ``dark`` have no returns."""
    res = []
    for k, ((x, y, yaw), (px, py, pyaw)) in enumerate(zip(path, prior_xyyaw)):
        pts = np.empty((0, 3), np.float32) if k in dark else _scan(x, y, yaw, rng)
        vel = None
        if k:
            vel = (np.array([x, y, 0.0]) - np.array([*path[k - 1][:2], 0.0])) / dt
        f = fix[k] if isinstance(fix, (list, np.ndarray)) else fix
        res.append(slam.add_scan(k * dt, pts, pose_matrix([px, py, 0.0], [0.0, 0.0, pyaw]), vel, f))
    return res


def _drifting_odometry(path, dark: range, slip: float) -> np.ndarray:
    """Odometry equal to the truth's steps, except that each step inside ``dark`` is ``slip`` times
    too long (wheel slip while the LiDAR was blind): an injected drift."""
    out = [path[0].copy()]
    for k in range(1, len(path)):
        dx, dy = path[k][:2] - path[k - 1][:2]
        c, s = np.cos(path[k - 1][2]), np.sin(path[k - 1][2])
        local = np.array([c * dx + s * dy, -s * dx + c * dy])
        dyaw = path[k][2] - path[k - 1][2]
        if k in dark:
            local = local * slip
        x, y, yaw = out[-1]
        c, s = np.cos(yaw), np.sin(yaw)
        out.append(np.array([x + c * local[0] - s * local[1], y + s * local[0] + c * local[1], yaw + dyaw]))
    return np.asarray(out)


def _params(**kw) -> SlamParams:
    base = dict(positions_are_gnss=False, max_range=8.0, voxel=0.1, kf_distance=0.5, loop_min_travel=10.0,
                loop_radius=4.0, loop_every_kf=1)
    base.update(kw)
    return SlamParams(**base)


def _revisit_error(est, truth, path) -> float:
    """Mean |translation| of δ_est ⊖ δ_true between the first-lap poses and the same places on the
    second pass (the relations a loop closure is for)."""
    n_lap = int(round(88.0 / 0.25))
    pairs = np.array([(i, i + n_lap) for i in range(0, len(path) - n_lap)])
    return relative_pose_error(est, truth, pairs)["trans_m"]


def test_loop_closure_removes_injected_drift_to_within_the_noise():
    path = _loop_path(1.25)
    truth = _truth(path)
    dark = range(110, 150)  # 10 m blind on the second side, longer than the range: the odometry slips 10 % (1 m)
    odo = _drifting_odometry(path, dark, slip=1.10)

    # the same flight without loop closures: the drift stays (the oracle that there is drift to remove)
    no_loops = FieldSlam(_params(loop_every_kf=10**9))
    _run(no_loops, path, odo, np.random.default_rng(1), dark=set(dark))
    _, est0 = no_loops.trajectory()
    drift = _revisit_error(est0, truth, path)
    assert drift > 0.5, f"the injected drift should show without loop closure (got {drift:.3f} m)"

    slam = FieldSlam(_params())
    res = _run(slam, path, odo, np.random.default_rng(1), dark=set(dark))
    _, est = slam.trajectory()
    assert slam.counters["loops_closed"] >= 1, slam.counters
    assert slam.counters["no_returns"] == len(dark)
    assert any(r.loop_closed for r in res)
    err = _revisit_error(est, truth, path)
    # within the noise: the relative error of neighbouring scans, which only noise makes
    seq = relative_pose_error(est, truth, np.c_[np.arange(len(path) - 4), np.arange(4, len(path))])["trans_m"]
    assert err < max(3 * seq, 5 * RANGE_SIGMA), f"revisit error {err:.3f} m (drift {drift:.3f} m, noise {seq:.3f} m)"


def test_gnss_prior_pulls_a_biased_trajectory_back_within_its_sigma():
    path = _loop_path(0.5)
    truth = _truth(path)
    rng = np.random.default_rng(2)
    sigma = SlamParams().gnss_sigma[5]  # RTK float
    bias = np.array([2.0, -1.5])  # the first pose (and the odometry frame) starts 2.5 m off
    gnss = path.copy()
    gnss[:, :2] += rng.normal(0, sigma, (len(path), 2))
    gnss[0, :2] = path[0, :2] + bias
    gnss[:, 2] = path[:, 2] + rng.normal(0, np.radians(1.0), len(path))  # AHRS heading
    slam = FieldSlam(_params(positions_are_gnss=True, loop_every_kf=10**9))
    _run(slam, path, gnss, rng, fix=5)
    _, est = slam.trajectory()
    err = np.linalg.norm(est[:, :2, 3] - truth[:, :2, 3], axis=1)
    assert err[0] < sigma, f"the first pose is still {err[0]:.2f} m off (bias {np.linalg.norm(bias):.2f} m)"
    assert err.mean() < sigma and err.max() < 2 * sigma, (err.mean(), err.max())
    assert slam.counters["gnss_factors"] >= slam.counters["keyframes"] - 1


def test_a_relocated_second_session_lands_on_the_first_within_delta_ob():
    path = _loop_path(0.55)
    truth = _truth(path)
    first = FieldSlam(_params(loop_every_kf=10**9))
    _run(first, path, path, np.random.default_rng(3))
    site = first.map_points()
    # the second flight covers the first's ground from a frame 0.5 m, −0.4 m and 2° off (an SBAS-sized offset)
    off = pose_matrix([0.5, -0.4, 0.0], [0.0, 0.0, np.radians(2.0)])
    second_path = path[20:180]
    second_truth = truth[20:180]
    moved = np.stack([off @ T for T in second_truth])
    prior = np.c_[moved[:, :2, 3], np.arctan2(moved[:, 1, 0], moved[:, 0, 0])]
    second = FieldSlam(_params(loop_every_kf=10**9), prior_map=site)
    _run(second, second_path, prior, np.random.default_rng(4))
    _, est = second.trajectory()
    assert second.counters["prior_map_matches"] >= 1, second.counters
    err = np.linalg.norm(est[:, :2, 3] - second_truth[:, :2, 3], axis=1)
    raw = np.linalg.norm(moved[:, :2, 3] - second_truth[:, :2, 3], axis=1)
    assert raw.mean() > 2 * DELTA_OB
    # after its first match (within the first few keyframes) every pose is within δ_ob of the truth
    assert np.percentile(err[10:], 95) < DELTA_OB, (err[:12], err.mean())
    assert err[10:].mean() < DELTA_OB / 2


def test_bad_input_is_counted_and_placed_by_the_prior():
    path = _loop_path(0.3)
    rng = np.random.default_rng(5)
    slam = FieldSlam(_params(positions_are_gnss=True, gnss_sigma={4: 0.02}))
    prior = path.copy()
    fix = np.full(len(path), 4)
    fix[60:70] = 0  # the fix is lost for a second
    for k, (x, y, yaw) in enumerate(path):
        pts = _scan(x, y, yaw, rng)
        if k == 30:
            pts = np.empty((0, 3), np.float32)  # no returns
        if k == 31:
            pts = np.full((50, 3), np.nan, np.float32)  # a garbled frame
        vel = None if k == 0 else (np.r_[path[k][:2] - path[k - 1][:2], 0.0]) / 0.1
        if k == 45:
            vel = np.array([300.0, 0.0, 0.0])  # the telemetry's velocity jumps: 30 m in one scan
        r = slam.add_scan(k * 0.1, pts, pose_matrix([*prior[k][:2], 0.0], [0, 0, prior[k][2]]), vel, int(fix[k]))
        if k == 30:
            assert r.status == "no_returns"
            # placed by the prior: the previous pose moved by the telemetry's motion (velocity × dt)
            assert np.linalg.norm(r.pose[:2, 3] - np.r_[x, y]) < 0.05
        if k == 45:
            assert np.linalg.norm(r.pose[:2, 3] - np.r_[x, y]) < 0.1, "the jump was believed"
    c = slam.counters
    assert c["no_returns"] == 2 and c["odometry_jumps"] == 1 and c["fix_lost"] == 1, c
    _, est = slam.trajectory()
    err = np.linalg.norm(est[:, :2, 3] - path[:, :2], axis=1)
    assert err.max() < 0.1, err.max()


def test_relative_pose_error_against_a_hand_computed_case():
    # truth: 1 m steps along x; estimate: the same, each step 10 cm too long and the whole of it moved
    # and turned (the metric ignores the frame): every relation of one step errs by 0.1 m, 0°
    truth = np.stack([pose_matrix([k, 0, 0], [0, 0, 0]) for k in range(5)])
    frame = pose_matrix([3.0, -2.0, 1.0], [0.1, -0.2, 0.7])
    est = np.stack([frame @ pose_matrix([1.1 * k, 0, 0], [0, 0, 0]) for k in range(5)])
    r = relative_pose_error(est, truth, np.c_[np.arange(4), np.arange(1, 5)])
    assert abs(r["trans_m"] - 0.1) < 1e-9 and r["rot_deg"] < 1e-6
    # a 2° turn between two poses 2 m apart, seen from the first: 2°, and the endpoint's offset
    est2 = truth.copy()
    est2[1] = truth[1] @ pose_matrix([0, 0, 0], [0, 0, np.radians(2.0)])
    r = relative_pose_error(est2, truth, np.array([[0, 1]]))
    assert abs(r["rot_deg"] - 2.0) < 1e-9 and r["trans_m"] < 1e-9
    assert np.allclose(inv(frame) @ frame, np.eye(4))


def test_import_clf_align_writes_the_corrected_trajectory(tmp_path):
    import msgpack
    from mcap.reader import make_reader

    from aerotwin.field.importers import main as import_main

    log = need_data("b_2d_laser_scans", "intel.clf.bz2")
    out = tmp_path / "intel.mcap"
    assert import_main(["clf", str(log), str(out), "--count", "300", "--align"]) == 0
    def arr(a):  # the contract's array map, read with numpy alone
        return np.frombuffer(a["data"], a["dtype"]).reshape(a["shape"]) if isinstance(a, dict) else np.asarray(a)

    tel, scans = {}, []
    with open(out, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            obj = msgpack.unpackb(msg.data, raw=False)  # plain msgpack, per the contract
            if ch.topic.endswith("/telemetry"):
                t = arr(obj["times"]) if "times" in obj else np.array([obj["t"]])  # a block (v2) or one sample (v1)
                pos, att = arr(obj["position"]).reshape(-1, 3), arr(obj["attitude"])
                for i, ti in enumerate(t):  # one sample or a block of them
                    tel[round(float(ti), 6)] = (pos[i], att.reshape(-1, 3)[i])
            elif ch.topic.endswith("/scan"):
                scans.append(obj["t"])
    # the same code on the same scans: the poses written at the scan times are the SLAM's trajectory
    from aerotwin.field.importers import read_clf
    from aerotwin.field.slam import slam_track

    tr = read_clf(log, count=300)
    _, rep = slam_track(tr, SlamParams(positions_are_gnss=False))
    assert len(scans) == len(rep["t"]) == 300
    from aerotwin.core.frames import rotation_zyx

    for ts, T in zip(rep["t"], rep["poses"]):
        pos, att = tel[round(ts, 6)]  # position and attitude at every scan time
        assert np.allclose(pos, T[:3, 3], atol=1e-6)
        assert np.allclose(rotation_zyx(att), T[:3, :3], atol=1e-6)


def _live_corridor() -> tuple[np.ndarray, list]:
    """The live alignment (the hook of the field node and replay) on the corridor loop, with wheel slip while the
    LiDAR is blind: two telemetry samples per scan (the second at the scan's time), then the scan. Returns the path
    and every message it sent — telemetry, scans and trajectories — in the order it sent them."""
    from aerotwin.bus_schema import Scan, Telemetry
    from aerotwin.field.live_align import LiveAlignment

    path = _loop_path(1.25)
    dark = range(110, 150)
    odo = _drifting_odometry(path, dark, slip=1.10)
    rng = np.random.default_rng(1)
    out: list = []
    live = LiveAlignment(_params(), out.append, out.append, out.append)
    for k, ((x, y, yaw), (px, py, pyaw)) in enumerate(zip(path, odo)):
        t = k * 0.1
        for dt_ in (0.05, 0.0):
            live.telemetry_port.put(Telemetry(t=t - dt_, seq=0, position=np.array([px, py, 0.0]),
                                              attitude=np.array([0.0, 0.0, pyaw]), velocity=np.zeros(3), fix=0,
                                              geo_zero=(35.0, -85.0, 200.0)).encode())
        pts = np.empty((0, 3), np.float32) if k in dark else _scan(x, y, yaw, rng)
        live.scan_port.put(Scan(t=t, seq=k, points=pts).encode())
    live.close()
    return path, out


def test_live_alignment_publishes_corrections_of_the_past_after_a_loop():
    """The hook the field node and replay use: telemetry leaves corrected and in order, a sample at
    every scan time carries the scan's SLAM pose, and after the loop closes the corrected trajectory
    of the past comes out, nearer the truth than what was sent for those times before."""
    from aerotwin.bus_schema import Scan, Telemetry, Trajectory

    path, out = _live_corridor()
    tel = [m for m in out if isinstance(m, Telemetry)]
    scans = [m for m in out if isinstance(m, Scan)]
    trajs = [m for m in out if isinstance(m, Trajectory)]
    assert len(scans) == len(path)
    times = np.concatenate([m.times for m in tel])
    assert np.all(np.diff(times) > 0), "telemetry left out of order"
    sent = {round(float(tt), 6): m.position[i] for m in tel for i, tt in enumerate(m.times)}
    assert all(round(k * 0.1, 6) in sent for k in range(len(path)))
    assert trajs and all(isinstance(m, Trajectory) for m in trajs)
    last = trajs[-1]
    truth_at = lambda tt: path[int(round(tt / 0.1)), :2]  # noqa: E731
    # the keyframes of the first lap's last side, as sent live and as corrected after the loop
    lap_end = [i for i, tt in enumerate(last.times) if 200 * 0.1 <= tt <= 340 * 0.1]
    err_live = np.mean([np.linalg.norm(sent[round(float(last.times[i]), 6)][:2] - truth_at(last.times[i]))
                        for i in lap_end])
    err_fixed = np.mean([np.linalg.norm(last.position[i, :2] - truth_at(last.times[i])) for i in lap_end])
    # the graph spreads the slip over the blind edges and the lap's, by their σ: most of it is taken out
    assert err_live > 0.5 and err_fixed < err_live / 2, (err_live, err_fixed)


def _wall_distance(points: np.ndarray) -> np.ndarray:
    """Distance (m, in the plane) of each point to the nearest wall of SEGMENTS: brute force over all walls."""
    p = np.asarray(points, float)[:, None, :2]
    a, b = SEGMENTS[None, :, :2], SEGMENTS[None, :, 2:]
    ab = b - a
    u = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[..., None] * ab), axis=-1).min(axis=1)


def test_corrections_of_the_past_re_place_the_processors_map_onto_the_walls():
    """Issue 17 item 2 end to end (no bus): the live alignment's telemetry, scans and trajectories, in the order
    they leave it, through the processor's pipeline. The scans of the first lap were placed, as they came, with
    the slipping odometry's drift; the trajectories after the loop closes move them. Oracles: each scan placed with
    the last trajectory's pose (what the map must hold after the corrections), and the corridor's walls (nearer
    than the map placed as the scans came)."""
    from aerotwin.bus_schema import Scan, Telemetry, Trajectory
    from aerotwin.core.frames import interpolate_pose, scan_to_world
    from aerotwin.processor.config import ProcessorConfig
    from aerotwin.processor.pipeline import Pipeline

    _, out = _live_corridor()
    assert any(isinstance(m, Trajectory) for m in out)
    cfg = ProcessorConfig.from_args(["--store", "", "--sigma-xy", "0.005", "--sigma-z", "0.005", "--sigma-v", "5",
                                     "--accel-q", "100"], env={})
    runs = {}
    for correct in (False, True):
        pipe = Pipeline(cfg.exploration(), cfg.kalman(), training=False)
        resent = None
        for m in out:
            if isinstance(m, Telemetry):
                pipe.on_telemetry("f", "d0", m)
            elif isinstance(m, Scan):
                pipe.on_scan("f", "d0", m)
            elif correct:
                resent = pipe.on_trajectory("f", "d0", m)
        runs[correct] = (pipe.fleets["f"].core.map.points.copy(), resent, pipe.fleets["f"].core.map)
    # (the two maps differ a little in size: scans after a correction are tested against the moved points)
    before, after = _wall_distance(runs[False][0]), _wall_distance(runs[True][0])
    resent = np.concatenate([c.points for c in runs[True][1]])
    np.testing.assert_array_equal(np.sort(resent, axis=0), np.sort(runs[True][0], axis=0))
    # the oracle of the re-placement: each point is its scan's point placed with the last trajectory's pose
    last = [m for m in out if isinstance(m, Trajectory)][-1]
    scans = {round(m.t, 6): m for m in out if isinstance(m, Scan)}
    m = runs[True][2]
    for t in np.unique(m.times):
        p, a = interpolate_pose(last.times, last.position, last.attitude, [t])
        want = scan_to_world(scans[round(float(t), 6)].points, p[0], a[0]).astype(np.float64)
        got = m.points[m.times == t].astype(np.float64)
        gap = np.linalg.norm(got[:, None] - want[None], axis=-1).min(axis=1)
        assert gap.max() < 1e-3, (t, gap.max())
    # and the corrected trajectory is nearer the truth than what was sent live: so is the map to the walls
    assert np.mean(after) < 0.75 * np.mean(before) and np.percentile(after, 90) < 0.75 * np.percentile(before, 90), (
        np.mean(before), np.mean(after), np.percentile(before, 90), np.percentile(after, 90))


def test_replay_align_streams_a_sharper_map_on_a_real_bus(zenoh_router, tmp_path):
    """``aerotwin replay --align`` on the Intel log through a router: every scan arrives with a
    telemetry sample at its time, in order, and the scans placed by what arrived make a sharper map
    than the recorded odometry (the sharpness of bench/_align.py)."""
    import time

    from conftest import bus_argv, client_session, wait_for
    from aerotwin.bus_schema import Scan, Telemetry, keys
    from _align import sharpness
    from aerotwin.field.importers import read_clf, write_track
    from aerotwin.field.mcap_io import replay_main
    from aerotwin.core.frames import transform_points as _transform

    tr = read_clf(need_data("b_2d_laser_scans", "intel.clf.bz2"), count=400)
    rec = tmp_path / "intel.mcap"
    write_track(tr, rec, "ia", "d0")
    tel, scans = [], []
    with client_session(zenoh_router) as s:
        subs = [s.declare_subscriber(keys.telemetry("ia", "d0"), lambda x: tel.append(Telemetry.decode(x.payload.to_bytes()))),
                s.declare_subscriber(keys.scan("ia", "d0"), lambda x: scans.append(Scan.decode(x.payload.to_bytes())))]
        time.sleep(0.5)
        assert replay_main([str(rec), *bus_argv(zenoh_router), "--speed", "0", "--align"]) == 0
        wait_for(lambda: len(scans) == len(tr.scans), timeout=30, what=f"{len(tr.scans)} aligned scans")
        for sub in subs:
            sub.undeclare()
    times = np.concatenate([m.times for m in tel])
    assert np.all(np.diff(times) > 0)
    pose = {round(float(tt), 6): (m.position[i], m.attitude[i]) for m in tel for i, tt in enumerate(m.times)}
    aligned = [_transform(sc.points, pose_matrix(*pose[round(sc.t, 6)])) for sc in scans]
    raw = []
    for ts, p in tr.scans:
        k = int(np.searchsorted(tr.t, ts))
        raw.append(_transform(p, pose_matrix(tr.position[k], tr.attitude[k])))
    s_raw, s_al = sharpness(raw)["mean_m"], sharpness(aligned)["mean_m"]
    assert s_al < 0.9 * s_raw, (s_raw, s_al)


def test_field_node_align_live_on_a_real_bus(zenoh_router):
    """``aerotwin field --emulate --emulate-faults --align``: the node's scans go through the SLAM as
    they are read; telemetry still arrives in order and decodable, and the heartbeat counts the
    scans the SLAM placed."""
    import threading

    from conftest import bus_argv, client_session, wait_for
    from aerotwin.bus_schema import Health, Scan, Telemetry, keys
    from aerotwin.field.config import FieldConfig
    from aerotwin.field.node import run

    cfg = FieldConfig.from_args(bus_argv(zenoh_router) + ["--emulate", "--emulate-faults", "--align", "--fleet", "fa",
                                                          "--drone", "d2"])
    got = {"tel": [], "scan": [], "health": []}
    with client_session(zenoh_router) as s:
        subs = [s.declare_subscriber(keys.telemetry("fa", "d2"), lambda x: got["tel"].append(Telemetry.decode(x.payload.to_bytes()))),
                s.declare_subscriber(keys.scan("fa", "d2"), lambda x: got["scan"].append(Scan.decode(x.payload.to_bytes()))),
                s.declare_subscriber(keys.health("field", "*"), lambda x: got["health"].append(Health.decode(x.payload.to_bytes())))]
        stop = threading.Event()
        th = threading.Thread(target=run, args=(cfg,), kwargs={"stop": stop}, daemon=True)
        th.start()
        try:
            wait_for(lambda: len(got["scan"]) >= 15 and got["health"]
                     and got["health"][-1].values.get("slam/scans", 0) >= 10, timeout=40,
                     what="15 aligned scans and a heartbeat counting them")
        finally:
            stop.set()
            th.join(timeout=10)
        for sub in subs:
            sub.undeclare()
    times = np.concatenate([m.times for m in got["tel"]])
    assert len(times) > 20 and np.all(np.diff(times) > 0)
    scan_t = {round(sc.t, 6) for sc in got["scan"]}
    assert len(scan_t & {round(float(t), 6) for t in times}) >= 10, "no telemetry sample at the scans' times"
    assert np.isfinite(np.concatenate([m.position for m in got["tel"]])).all()


def _place_residuals(track, poses, scan_kf, loops, half: int = 3) -> np.ndarray:
    """For each loop (keyframes i, k): the scans of keyframes i ± ``half`` and of k ± ``half``, placed by ``poses``,
    registered onto each other by Open3D's point-to-point ICP (bench/_align.py: another library than the
    SLAM's KISS-ICP) from where they lie; (L, 2): how far that moves the source's centroid (m) and turns it (deg)."""
    from _align import AlignParams, _icp, _voxel
    from aerotwin.core.frames import rotation_angle
    from aerotwin.core.frames import transform_points as _transform

    kf = np.asarray(scan_kf)
    out = []
    for i, k in loops:
        def part(c):
            sel = np.nonzero(np.abs(kf - c) <= half)[0]
            return _voxel(np.concatenate([_transform(track[s], poses[s]) for s in sel]), 0.05)
        src, dst = part(k), part(i)
        T, _ = _icp(src, dst, np.eye(4), AlignParams(max_correspondence=0.5, iterations=50))
        c = src.mean(axis=0)
        out.append((np.linalg.norm(_transform(c[None], T)[0] - c), np.degrees(rotation_angle(T))))
    return np.asarray(out)


def test_a_revisited_place_maps_to_the_same_place_on_the_mit_log():
    """Self-consistency of a real log (issue 28 item 3): the MIT CSAIL log's loop closures after optimisation —
    each revisited place, mapped twice, lies where it lay the first time: an independent registration of the two
    visits (Open3D ICP from where the map puts them) finds next to nothing to correct. Placed by the raw wheel
    odometry, the same places need corrections of decimetres (the oracle that the check can fail)."""
    from aerotwin.field.importers import read_clf
    from aerotwin.field.slam import slam_track

    tr = read_clf(need_data("b_2d_laser_scans", "mit-csail.clf.bz2"))
    _, rep = slam_track(tr, SlamParams(positions_are_gnss=False))
    slam = rep["slam"]
    assert len(slam.loops) >= 5, slam.counters
    pts = [tr.scans[j][1].astype(float) for j in rep["scan_index"]]
    ours = _place_residuals(pts, rep["poses"], slam.scan_kf, slam.loops)
    raw_poses = np.stack(slam.prior)
    raw = _place_residuals(pts, raw_poses, slam.scan_kf, slam.loops)
    # (measured: median 0.15 m / 1.1° after optimisation, 0.65 m / 7° by the raw odometry: better than the
    # odometry by 4×, not yet the few centimetres of graph SLAM on the benchmark logs)
    assert np.median(ours[:, 0]) < 0.5 * np.median(raw[:, 0]), (ours, raw)
    assert np.median(ours[:, 1]) < 0.5 * np.median(raw[:, 1]), (ours, raw)
    assert np.median(ours[:, 0]) < 0.3, ours
