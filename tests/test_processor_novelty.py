"""The novelty filter equals a brute-force Algorithm 1 (docs/design.md §4.1), exact-δ and duplicates included."""

from __future__ import annotations

import numpy as np
import pytest

from aerotwin.core.novelty import NoveltyMap


def brute_force(scans, positions, delta, c_range):
    """Algorithm 1 as written: O_t = O_{t-1} ∪ V_t, a point valid iff its distance to every point of
    O_{t-1} ∪ V_t is ≥ δ and its distance to the drone is ≤ C_range (float64 from float32 input)."""
    stored = np.zeros((0, 3))
    out = []
    for pts, x in zip(scans, positions):
        valid = np.zeros(len(pts), bool)
        for i, p in enumerate(np.asarray(pts, np.float32).astype(np.float64)):
            e = p - x
            if not np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) <= c_range:
                continue
            if len(stored):
                d = stored - p
                if (np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]) < delta).any():
                    continue
            valid[i] = True
            stored = np.vstack([stored, p])
        out.append(valid)
    return out, stored


def _scan(rng, kind, delta, n):
    if kind == "grid":  # many pairs at exactly δ (and at δ/2, √2·δ, ...): exactly representable
        step = delta * rng.choice([0.5, 1.0, 2.0])
        pts = rng.integers(-8, 8, (n, 3)) * step
    elif kind == "uniform":
        pts = rng.uniform(-5, 5, (n, 3))
    else:  # clustered near a surface, as a LiDAR sees it
        pts = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.normal(0, delta, n)])
    pts = pts.astype(np.float32)
    dup = rng.integers(0, n, n // 5)  # duplicates inside one scan
    return np.vstack([pts, pts[dup]])[rng.permutation(n + len(dup))]


@pytest.mark.parametrize("seed", range(12))
def test_equals_brute_force_on_random_cases(seed):
    rng = np.random.default_rng(seed)
    delta = float(rng.choice([0.25, 0.5, 1.0, 0.3, 0.7]))
    c_range = float(rng.choice([4.0, 6.0, 100.0]))
    kind = ("grid", "uniform", "surface")[seed % 3]
    scans = [_scan(rng, kind, delta, int(rng.integers(1, 120))) for _ in range(5)]
    positions = [rng.uniform(-2, 2, 3) for _ in scans]
    expected, stored = brute_force(scans, positions, delta, c_range)
    nm = NoveltyMap(delta, c_range, cell_factor=(1.0, 2.0, 3.0)[(seed // 3) % 3])  # any cell size gives the same set
    for pts, x, exp in zip(scans, positions, expected):
        np.testing.assert_array_equal(nm.insert(pts, x), exp)
    np.testing.assert_array_equal(nm.points.astype(np.float64), stored)


def test_point_at_exactly_delta_is_kept_and_just_inside_is_not():
    nm = NoveltyMap(0.5, 10.0)
    acc = nm.insert(np.array([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0], [0, 0, -0.5]], np.float32), np.zeros(3))
    assert acc.tolist() == [True, True, True, True]
    inside = np.nextafter(np.float32(0.5), np.float32(0))  # just under δ from the origin point
    nm2 = NoveltyMap(0.5, 10.0)
    assert nm2.insert(np.array([[0, 0, 0], [inside, 0, 0]], np.float32), np.zeros(3)).tolist() == [True, False]


def test_duplicates_in_one_scan_keep_only_the_first():
    nm = NoveltyMap(0.2, 50.0)
    p = np.array([[1, 2, 3]] * 5 + [[1.5, 2, 3]] * 3, np.float32)
    assert nm.insert(p, np.zeros(3)).tolist() == [True, False, False, False, False, True, False, False]
    assert len(nm) == 2


def test_range_cut_off_is_inclusive():
    nm = NoveltyMap(0.1, 5.0)
    acc = nm.insert(np.array([[5, 0, 0], [0, 5.001, 0], [3, 4, 0]], np.float32), np.zeros(3))
    assert acc.tolist() == [True, False, True]


def test_larger_stream_with_table_growth_equals_brute_force():
    rng = np.random.default_rng(7)
    scans = [rng.normal(0, 3, (800, 3)).astype(np.float32) for _ in range(4)]
    positions = [np.zeros(3)] * 4
    expected, _ = brute_force(scans, positions, 0.4, 7.0)
    nm = NoveltyMap(0.4, 7.0, capacity=16)  # forces several regrowths of arrays and slot table
    got = [nm.insert(s, x) for s, x in zip(scans, positions)]
    for g, e in zip(got, expected):
        np.testing.assert_array_equal(g, e)


def test_stores_origin_drone_and_time_and_resets():
    nm = NoveltyMap(0.5, 100.0)
    nm.insert(np.array([[0, 0, 0], [1, 0, 0]], np.float32), np.array([0, 0, 10.0]), drone=3, t=12.5)
    org = np.array([[0, 0, 9], [1, 1, 9]], np.float32)
    nm.insert(np.array([[5, 0, 0], [6, 0, 0]], np.float32), np.zeros(3), origins=org, drone=1, t=13.0)
    np.testing.assert_array_equal(nm.origins, [[0, 0, 10], [0, 0, 10], [0, 0, 9], [1, 1, 9]])
    assert nm.drones.tolist() == [3, 3, 1, 1] and nm.times.tolist() == [12.5, 12.5, 13.0, 13.0]
    nm.reset()
    assert len(nm) == 0 and nm.insert(np.zeros((1, 3), np.float32), np.zeros(3)).tolist() == [True]


def test_add_rebuilds_the_same_index():
    rng = np.random.default_rng(3)
    a = NoveltyMap(0.3, 20.0)
    a.insert(rng.uniform(-5, 5, (3000, 3)).astype(np.float32), np.zeros(3))
    b = NoveltyMap(0.3, 20.0)
    b.add(a.points, a.origins)
    probe = rng.uniform(-5, 5, (2000, 3)).astype(np.float32)
    np.testing.assert_array_equal(a.insert(probe, np.zeros(3)), b.insert(probe, np.zeros(3)))


def test_memory_is_at_most_48_bytes_per_point():
    rng = np.random.default_rng(0)
    nm = NoveltyMap(0.1, 1e9)
    # a LiDAR-like surface: the ground and walls sampled densely, so most cells hold one point
    n = 400_000
    pts = np.column_stack([rng.uniform(0, 60, n), rng.uniform(0, 60, n), rng.normal(0, 0.02, n)]).astype(np.float32)
    nm.insert(pts, np.zeros(3))
    assert nm.nbytes / len(nm) <= 48, nm.nbytes / len(nm)


@pytest.mark.parametrize("radius", [0.7, 3.0, 40.0])
def test_points_within_a_radius_equal_brute_force(radius):
    rng = np.random.default_rng(4)
    nm = NoveltyMap(0.2, 1e9)
    nm.insert(rng.uniform(-10, 10, (20_000, 3)).astype(np.float32), np.zeros(3))
    for x in rng.uniform(-10, 10, (5, 3)):
        d = nm.points.astype(np.float64) - x
        np.testing.assert_array_equal(nm.within(x, radius), np.flatnonzero((d * d).sum(axis=1) <= radius * radius))
