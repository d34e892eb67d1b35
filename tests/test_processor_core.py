"""Eq. 1, the Gall–Peters maps (Eqs. 2–7), the reward (Eq. 10), scan → world, the Kalman filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotwin.core.exploration import ExplorationCore, ExplorationParams
from aerotwin.core.frames import rotation_zyx, scan_to_world, sensor_origin
from aerotwin.processor.kalman import KalmanParams, PoseTracker, filter_track
from aerotwin.core.observation import (c_max, closeness_map, density_map, information_gain, project)


def test_information_gain_matches_the_papers_example():
    x = np.zeros(3)
    r10, r20, r100 = information_gain(np.array([[10, 0, 0], [0, 20, 0], [0, 0, 100]]), x, a=1.0, xi=2.0, delta_td=10.0)
    assert r10 == pytest.approx(2 * r20)          # one point at 10 m = two points at 20 m
    assert r10 / r100 == pytest.approx(512)       # "about 1000 points 100 units away" (2^9)


def _maps_by_hand(points, x, n, m, c_range):
    """Eqs. 2–7 point by point, straight from the text."""
    counts = np.zeros((n, m))
    closest = np.full((n, m), np.inf)
    for p in np.asarray(points, np.float64):
        d = p - x
        r = math.sqrt(d @ d)
        if r > c_range:
            continue
        u = math.atan2(d[1], d[0])
        v = 2 * d[2] / r if r > 0 else 0.0
        i = min(max(math.floor((u + math.pi) / (2 * math.pi / n)), 0), n - 1)
        j = min(max(math.floor((v + 2) / (4 / m)), 0), m - 1)
        counts[i, j] += 1
        closest[i, j] = min(closest[i, j], r)
    return counts, closest


def test_maps_equal_the_equations_point_by_point():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (3000, 3)).astype(np.float32)
    pts[:5] = [[10, 0, 0], [0, 0, 10], [0, 0, -10], [-10, 0, 0], [0, -1e-3, 0]]  # u = ±π, v = ±2 edges
    x = np.array([0.0, 0.0, 0.0])
    counts, closest = _maps_by_hand(pts, x, 32, 16, 25.0)
    c2, cl2 = project(pts, x, 25.0, 32, 16)
    np.testing.assert_array_equal(c2, counts)
    np.testing.assert_allclose(cl2, closest)
    dm = density_map(pts, x, 32, 16, 25.0, 0.25)
    np.testing.assert_allclose(dm, np.clip(counts / c_max(25.0, 0.25, 32, 16), 0, 1), rtol=1e-6)
    cm = closeness_map(pts, x, 32, 16, 25.0)
    np.testing.assert_allclose(cm, np.where(np.isfinite(closest), closest / 25.0, 1.0), rtol=1e-6)
    assert dm.dtype == cm.dtype == np.float32 and dm.min() >= 0 and cm.max() <= 1


def test_gall_peters_cells_are_equal_area():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(400_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    counts, _ = project(d * 10, np.zeros(3), 20.0, 8, 4)
    expected = len(d) / 32
    assert np.abs(counts - expected).max() < 5 * math.sqrt(expected)  # uniform directions fill cells evenly


def test_c_max_is_a_full_sheet_at_the_range_limit():
    # one cell = solid angle 4π/(n·m); a sphere of radius C_range tiled at hexagonal spacing δ
    # holds (4π C²) · 2/(√3 δ²) points, i.e. n·m·C_max
    assert 8 * 4 * c_max(20.0, 0.5, 8, 4) == pytest.approx(4 * math.pi * 400 * 2 / (math.sqrt(3) * 0.25))


def test_step_reward_is_information_gain_of_new_points_plus_collision_penalty():
    p = ExplorationParams(delta_ob=0.5, c_range=30.0, n=8, m=4, c_col=-7.0)
    core = ExplorationCore(p)
    x = np.array([0.0, 0.0, 10.0])
    pts = np.array([[10, 0, 10], [10.1, 0, 10], [0, 20, 10], [0, 50, 10]], np.float32)
    r = core.step(pts, x, collision=False)
    assert r.accepted.tolist() == [True, False, True, False] and r.new_points == 2
    assert r.reward == pytest.approx(information_gain(pts[[0, 2]], x).sum())
    r2 = core.step(pts, x, collision=True)
    assert r2.new_points == 0 and r2.reward == pytest.approx(-7.0)
    assert r2.density.shape == r2.closeness.shape == (8, 4)
    assert core.map_points().shape == (2, 3)
    core.reset()
    assert len(core.map_points()) == 0


def test_rotation_is_z_y_x():
    rng = np.random.default_rng(2)
    for rpy in rng.uniform(-math.pi, math.pi, (20, 3)):
        ref = Rotation.from_euler("ZYX", [rpy[2], rpy[1], rpy[0]]).as_matrix()
        np.testing.assert_allclose(rotation_zyx(rpy), ref, atol=1e-12)
    # yaw 90°: the body's x (forward) points north (world +y)
    np.testing.assert_allclose(rotation_zyx([0, 0, math.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_scan_to_world_with_mount_offset_and_rotation():
    x = np.array([100.0, 50.0, 30.0])
    att = np.array([0.0, 0.0, math.pi / 2])
    mount = np.array([0.2, 0.0, -0.1])
    mount_rpy = np.array([0.0, math.pi / 2, 0.0])  # pitched 90° down: sensor x looks down
    s = np.array([[5.0, 0.0, 0.0]], np.float32)
    w = scan_to_world(s, x, att, mount, mount_rpy)
    np.testing.assert_allclose(w[0], [100.0, 50.2, 30.0 - 0.1 - 5.0], atol=1e-5)
    np.testing.assert_allclose(sensor_origin(x, att, mount), [100.0, 50.2, 29.9], atol=1e-12)


def _noisy_track(seed: int):
    """A smooth 60 s flight at 200 Hz (ground truth) and its telemetry through the sim's
    consumer-gps white-noise profile."""
    from aerotwin.core.noise import profile

    prof = profile("consumer-gps")
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 60.0, 1 / 200)
    truth = np.column_stack([20 * np.sin(0.1 * t) + 2 * t, 15 * np.cos(0.07 * t), 30 + 2 * np.sin(0.2 * t)])
    vel = np.column_stack([2 * np.cos(0.1 * t) + 2, -1.05 * np.sin(0.07 * t), 0.4 * np.cos(0.2 * t)])
    meas = np.array([prof.measure_position(rng, p) for p in truth])
    vmeas = np.array([prof.measure_velocity(rng, v) for v in vel])
    return t, truth, meas, vmeas, prof


@pytest.mark.parametrize("use_velocity", [True, False])
def test_kalman_halves_the_rmse_of_consumer_gps(use_velocity):
    t, truth, meas, vmeas, prof = _noisy_track(11)
    kp = KalmanParams(sigma_xy=prof.sigma_x, sigma_z=prof.sigma_z, sigma_v=max(prof.sigma_v, 0.05),
                      use_velocity=use_velocity)
    f = filter_track(t, meas, vmeas, kp)
    raw = np.sqrt(np.mean(np.sum((meas - truth) ** 2, axis=1)))
    filt = np.sqrt(np.mean(np.sum((f - truth) ** 2, axis=1)))
    assert filt <= 0.5 * raw, (filt, raw)


def test_scan_pose_is_interpolated_at_capture_time_and_bad_telemetry_refused():
    tr = PoseTracker(KalmanParams(sigma_xy=0.01, sigma_z=0.01, sigma_v=0.01))
    assert tr.pose_at(0.0) == "no telemetry yet"
    for k in range(201):  # 1 m/s east, yaw turning 0 → 0.2 rad
        tk = k / 200
        assert tr.update(tk, [tk, 0, 10], [0, 0, 0.2 * tk], [1, 0, 0]) in ("ok", "init")
    pos, att = tr.pose_at(0.5025)
    assert pos == pytest.approx([0.5025, 0, 10], abs=5e-3) and att[2] == pytest.approx(0.1005)
    assert tr.update(0.5, [0.5, 0, 10], [0, 0, 0], [1, 0, 0]) == "held"  # out of order: held aside
    assert tr.update(1.005, [1.005, 0, 10], [0, 0, 0], [1, 0, 0]) == "ok"  # ... and a stray after all
    assert [(t, k) for t, k, _ in tr.take_strays()] == [(0.5, "out_of_order")]
    assert tr.update(1.01, [500, 0, 10], [0, 0, 0], [1, 0, 0]) == "held"  # a jump
    assert tr.position == pytest.approx([1.005, 0, 10], abs=0.02)  # the glitch left no trace
    statuses = [tr.update(1.02 + k / 200, [500 + k / 200, 0, 10], [0, 0, 0], [1, 0, 0]) for k in range(5)]
    # with the jump at 1.01, five held samples running forward together: a real relocation at the fifth
    assert statuses[:4] == ["held", "held", "held", "relocated"] and tr.position[0] == pytest.approx(500.02, abs=0.1)
    assert tr.take_strays() == []
    assert isinstance(tr.pose_at(10.0), str)  # far past the latest telemetry
    # a sim episode reset: the clock restarts at 0 at a new start, then the reset scan at t = 0
    assert tr.update(0.0, [50, 50, 10], [0, 0, 0], [0, 0, 0]) == "held"
    assert tr.restart_from_held(until=0.0)
    pos, _ = tr.pose_at(0.0)
    assert pos == pytest.approx([50, 50, 10])


def test_kalman_on_the_sims_own_consumer_gps_telemetry_halves_the_rmse():
    """Ground truth from the sim: its telemetry (consumer-gps white noise) over a random flight, and
    the pose of every scan at its capture time against the sim's true pose."""
    pytest.importorskip("pybullet")
    from aerotwin.core.noise import profile
    from aerotwin.sim.simulator import make_simulator

    prof = profile("consumer-gps")
    sim = make_simulator(city_seed=7, noise="consumer-gps", seed=5)
    try:
        rng = np.random.default_rng(5)
        tr = PoseTracker(KalmanParams(sigma_xy=prof.sigma_x, sigma_z=prof.sigma_z, sigma_v=max(prof.sigma_v, 0.05)))
        sim.reset(seed=5)
        est, meas, truth, scan_est, scan_raw, scan_truth = [], [], [], [], [], []
        t_off = 0.0
        for k in range(120):
            tel, frame = sim.step(int(rng.integers(0, 4)))  # horizontal moves: the drone keeps flying
            if frame.collision:
                break
            for t, x, a, v, xt in zip(tel.t, tel.position, tel.attitude, tel.velocity, tel.truth_position):
                tr.update(float(t) + t_off, x, a, v)
                est.append(tr.position)
                meas.append(x)
                truth.append(xt)
            pose = tr.pose_at(frame.t + t_off)
            assert not isinstance(pose, str), pose
            scan_est.append(pose[0])
            scan_raw.append(frame.measured_position)
            scan_truth.append(frame.truth_pose[:3])
    finally:
        sim.close()
    assert len(est) > 2000

    def rmse(a, b):
        return float(np.sqrt(np.mean(np.sum((np.asarray(a) - np.asarray(b)) ** 2, axis=1))))

    skip = 200  # the first second: the filter starts from one noisy sample
    assert rmse(est[skip:], truth[skip:]) <= 0.5 * rmse(meas[skip:], truth[skip:])
    assert rmse(scan_est[2:], scan_truth[2:]) <= 0.5 * rmse(scan_raw[2:], scan_truth[2:])
