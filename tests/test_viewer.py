"""The viewer: tiling/decimation core against brute force, the twin's rules, the node over a real bus, and the
page in Debian's chromium (Playwright) with real airborne LiDAR points and a mesh tile."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import REPO, bus_argv, client_session, free_port, need_data, wait_for

from aerotwin.bus_schema import Health, MapPoints, MeshTile, SchemaError, Telemetry, TrainerMetrics, keys
from aerotwin.viewer.colors import PALETTE, _RAMP, height_colors
from aerotwin.viewer.geo import reframe
from aerotwin.viewer.point_budget import INBOX, DropChunk, PutChunk, TileCloud, tile_index
from aerotwin.viewer.twin import PutMesh, TileVisibility, Twin

GEO = (35.0456, -85.3097, 210.0)


def _nocolor(p, d):
    return np.zeros((len(p), 3), np.uint8)


class Browser:
    """What a browser holds after applying the viewer's operations in order (the oracle for 'what is shown')."""

    def __init__(self):
        self.nodes: dict[tuple[str, str], np.ndarray] = {}
        self.sent = 0

    def apply(self, ops):
        for op in ops:
            if isinstance(op, PutChunk):
                assert (op.tile, op.chunk) not in self.nodes, "a chunk name was reused while still shown"
                self.nodes[(op.tile, op.chunk)] = op.points + op.origin.astype(np.float32)
                self.sent += len(op.points)
            elif isinstance(op, DropChunk):
                del self.nodes[(op.tile, op.chunk)]  # KeyError = dropping what was never sent

    def points(self, tile=None) -> np.ndarray:
        arrs = [v for (t, _), v in self.nodes.items() if tile is None or t == tile]
        return np.concatenate(arrs) if arrs else np.zeros((0, 3), np.float32)


def _matched(a: np.ndarray, b: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """For each point of a, the index of the point of b it equals (to float32 round-off), or -1."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return np.full(len(a), -1)
    d, i = cKDTree(np.asarray(b, np.float64)).query(np.asarray(a, np.float64))
    return np.where(d <= tol, i, -1)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """The same multiset of points (a bijection up to float32 round-off; the inputs have no duplicates)."""
    m = _matched(a, b)
    return len(a) == len(b) and (m >= 0).all() and len(np.unique(m)) == len(m)


def _subset(a: np.ndarray, b: np.ndarray) -> bool:
    m = _matched(a, b)
    return (m >= 0).all() and len(np.unique(m)) == len(m)


# ---------------------------------------------------------------- core: tiles, budget, decimation
def test_under_budget_every_point_is_shown_exactly_once_in_its_own_tile():
    rng = np.random.default_rng(1)
    tc = TileCloud(20.0, 10**9, 8, np.random.default_rng(0), _nocolor)
    b = Browser()
    allp = []
    for _ in range(60):
        p = np.c_[rng.uniform(-50, 90, (700, 2)), rng.uniform(0, 30, 700)].astype(np.float32)
        allp.append(p)
        b.apply(tc.add(p, np.zeros(len(p), np.uint16)))
    allp = np.concatenate(allp)
    shown = b.points()
    assert _same(shown, allp)  # brute force: all, once
    for (tile, _), pts in b.nodes.items():  # each chunk holds only its own tile's points
        ix, iy = (int(s) for s in tile.split("_"))
        assert (tile_index(pts, 20.0) == [ix, iy]).all()
    # increments, not resends: each point went out O(log k) times (tiered merging, k = increments its tile
    # received = 60 here), not once per message as a whole-cloud resend would
    assert b.sent <= len(allp) * (1 + np.log2(60))
    assert b.sent < sum(700 * (i + 1) for i in range(60)) / 4  # vs resending the whole cloud per message
    assert max(sum(1 for (t, _) in b.nodes if t == k) for k in tc.tiles) <= 8


def test_fresh_points_go_out_as_one_node_and_are_filed_into_their_tiles_on_commit():
    rng = np.random.default_rng(6)
    tc = TileCloud(20.0, 10**9, 8, np.random.default_rng(0), _nocolor)
    b = Browser()
    allp = []
    for k in range(7):
        p = np.c_[rng.uniform(0, 100, (900, 2)), rng.uniform(0, 30, 900)].astype(np.float32)
        allp.append(p)
        ops = tc.add(p, np.zeros(len(p), np.uint16), fresh=True, hidden={"0_0"})
        b.apply(ops)
        (put,) = ops  # one node per message, whatever the tiles it touches
        outside_00 = p[~(tile_index(p, 20.0) == [0, 0]).all(axis=1)]  # tile 0_0 is under a mesh: held back
        assert put.tile == INBOX and _same(put.points + put.origin.astype(np.float32), outside_00)
        if k == 3:
            b.apply(tc.commit())
            assert not any(t == INBOX for t, _ in b.nodes)  # the inbox is emptied into the tiles
    b.apply(tc.commit())
    allp = np.concatenate(allp)
    assert _same(b.points(), allp)  # every point once, now in its own tile
    for (tile, _), pts in b.nodes.items():
        assert tile != INBOX and (tile_index(pts, 20.0) == [int(v) for v in tile.split("_")]).all()
    assert tc.shown == len(allp) and tc.commit() == []


def test_budget_thins_dense_tiles_first_and_keeps_sparse_tiles_whole():
    rng = np.random.default_rng(2)
    budget = 20_000
    tc = TileCloud(10.0, budget, 16, np.random.default_rng(0), _nocolor)
    b = Browser()
    sparse = np.c_[rng.uniform(100, 110, (500, 2)), rng.uniform(0, 5, 500)].astype(np.float32)  # one tile
    b.apply(tc.add(sparse, np.zeros(500, np.uint16)))
    dense = []
    for _ in range(40):
        p = np.c_[rng.uniform(0, 20, (2000, 2)), rng.uniform(0, 5, 2000)].astype(np.float32)  # four tiles
        dense.append(p)
        ops = tc.add(p, np.zeros(len(p), np.uint16))
        b.apply(ops)
        assert len(b.points()) == tc.shown <= budget  # the budget holds after every message
        assert all(op.tile != "10_10" for op in ops)  # the sparse tile is never touched again
    assert _same(b.points("10_10"), sparse)
    dense = np.concatenate(dense)
    shown = b.points()
    assert _subset(shown, np.concatenate([dense, sparse]))  # a subset of what arrived, nothing invented
    assert len(shown) > budget // 2  # thinned by halving: never below half the budget
    # decimation is even across the dense tiles (each keeps about 1/2^level of its points)
    frac = [len(b.points(t)) / len(tc.points_of(t)) for t in ("0_0", "0_1", "1_0", "1_1")]
    assert max(frac) / min(frac) < 2.5


def test_held_budget_keeps_a_nested_subset_per_tile_and_counts_what_it_lets_go():
    """The server side holds at most ``held_budget`` points. Oracle: an unbounded cloud fed the same messages with
    the same seed draws the same ranks, so each bounded tile must hold exactly the unbounded tile's points of rank
    below its kept level; what a browser is shown is a subset of what is held; received = held + evicted."""
    rng = np.random.default_rng(7)
    held_budget = 12_000
    ref = TileCloud(10.0, 100_000, 16, np.random.default_rng(3), _nocolor)
    tc = TileCloud(10.0, 100_000, 16, np.random.default_rng(3), _nocolor, held_budget=held_budget)
    b = Browser()
    for k in range(30):
        p = np.c_[rng.uniform(0, 30, (1500, 2)), rng.uniform(0, 5, 1500)].astype(np.float32)
        ref.add(p, np.zeros(len(p), np.uint16), fresh=k % 2 == 0)
        b.apply(tc.add(p, np.zeros(len(p), np.uint16), fresh=k % 2 == 0))
        b.apply(tc.commit())
        ref.commit()
        assert tc.held <= held_budget
        assert tc.received == tc.held + tc.evicted == ref.received
    assert tc.evicted > 0 and max(t.keep_level for t in tc.tiles.values()) > 0
    for key, tile in tc.tiles.items():
        pts, _, rnk = ref.tiles[key].merge_from(0)
        assert _same(tc.points_of(key), pts[rnk < (1 << 16) >> tile.keep_level]), key
        assert tile.level >= tile.keep_level
        assert _subset(b.points(key), tc.points_of(key))
    assert tc.stats()["points_evicted"] == tc.evicted


def test_recolor_resends_every_tile_once_with_the_new_colours():
    tc = TileCloud(20.0, 10**6, 8, np.random.default_rng(0), lambda p, d: PALETTE[d % 10])
    b = Browser()
    p = np.random.default_rng(3).uniform(0, 60, (3000, 3)).astype(np.float32)
    b.apply(tc.add(p, np.arange(3000, dtype=np.uint16) % 3))
    tc.colorize = lambda p, d: np.full((len(p), 3), 7, np.uint8)
    ops = tc.recolor()
    b.apply(ops)
    puts = [op for op in ops if isinstance(op, PutChunk)]
    assert len(puts) == len(tc.tiles) and all((op.colors == 7).all() for op in puts)
    assert _same(b.points(), p)


def test_height_ramp_ends_and_midpoints():
    z = np.array([-5.0, 0.0, 40.0, 99.0, 2.5])
    c = height_colors(z, 0.0, 40.0)
    assert (c[0] == _RAMP[0]).all() and (c[1] == _RAMP[0]).all()  # clipped below
    assert (c[2] == _RAMP[-1]).all() and (c[3] == _RAMP[-1]).all()  # clipped above
    # halfway to the 2nd anchor, to the lookup table's step (1/1024 of the range: < 0.3 of a colour level here)
    assert np.abs(c[4].astype(float) - (_RAMP[0] + _RAMP[1]) / 2).max() <= 1.0


# ---------------------------------------------------------------- twin: sessions, meshes, bad input, bus state
def _twin(**kw) -> Twin:
    args = dict(tile_size=20.0, point_budget=10**6, chunks_per_tile=8, height_range=(0, 40), color_by="height",
                trajectory_step=0.5, trajectory_len=100, rng=np.random.default_rng(0))
    args.update(kw)
    return Twin(**args)


def test_two_sessions_with_different_zeros_make_one_scene():
    import pymap3d

    rng = np.random.default_rng(4)
    truth = np.c_[rng.uniform(0, 40, (200, 2)), rng.uniform(0, 10, 200)]  # ENU around zero A
    zero_b = pymap3d.enu2geodetic(150.0, -80.0, 3.0, *GEO)  # session 2's zero, 170 m away
    in_b = np.stack(pymap3d.geodetic2enu(*pymap3d.enu2geodetic(*truth.T, *GEO), *zero_b), axis=1)
    tw = _twin()
    b = Browser()
    b.apply(tw.add_points("city", MapPoints(t=0.0, seq=0, drone="d0", points=truth.astype(np.float32),
                                            sensor_origins=truth.astype(np.float32), geo_zero=GEO)))
    b.apply(tw.add_points("city", MapPoints(t=0.0, seq=0, drone="d1", points=in_b.astype(np.float32),
                                            sensor_origins=in_b.astype(np.float32), geo_zero=zero_b)))
    from scipy.spatial import cKDTree

    shown = b.points()
    d, i = cKDTree(truth).query(shown)
    # every point of both sessions lands on its true place (1 cm: float32 at ~170 m offsets), each exactly twice
    assert len(shown) == 400 and d.max() < 0.01 and (np.bincount(i, minlength=200) == 2).all()
    assert len(tw.fleets["city"].cloud.tiles) == len({tuple(k) for k in tile_index(truth, 20.0)})
    assert np.allclose(reframe(reframe(truth, GEO, zero_b), zero_b, GEO), truth, atol=1e-6)


def test_mesh_tile_hides_exactly_its_tile_and_the_toggle_brings_it_back():
    tw = _twin()
    p = np.c_[np.random.default_rng(5).uniform(0, 60, (3000, 2)), np.full(3000, 2.0)].astype(np.float32)
    tw.add_points("city", MapPoints(t=0.0, seq=0, drone="d0", points=p, sensor_origins=p, geo_zero=GEO))
    v = np.array([[20, 0, 2], [40, 0, 2], [40, 20, 2], [20, 20, 2]], np.float32)
    mesh = MeshTile(t=0.0, seq=0, tile="1_0", vertices=v, triangles=np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
                    geo_zero=GEO,
                    bounds=np.array([20.0, 0.0, 40.0, 20.0]))
    ops = tw.add_mesh("city", "1_0", mesh)
    assert isinstance(ops[0], PutMesh) and [o for o in ops[1:]] == [TileVisibility("1_0", False)]
    assert tw.set_meshes_replace_points(False) == [("city", TileVisibility("1_0", True))]
    assert tw.set_meshes_replace_points(True) == [("city", TileVisibility("1_0", False))]
    # an older build arriving late changes nothing; a malformed one is rejected, the good one stays
    newer = MeshTile(t=0.0, seq=0, tile="1_0", vertices=v, triangles=mesh.triangles, geo_zero=GEO,
                     bounds=mesh.bounds, version=3)
    tw.add_mesh("city", "1_0", newer)
    assert tw.add_mesh("city", "1_0", mesh) == []
    bad = MeshTile(t=0.0, seq=0, tile="1_0", vertices=v, triangles=np.array([[0, 1, 9]], np.uint32), geo_zero=GEO,
                   bounds=mesh.bounds, version=4)
    with pytest.raises(SchemaError):
        tw.add_mesh("city", "1_0", bad)
    with pytest.raises(SchemaError):
        tw.add_mesh("city", "2_0", newer)  # tile id disagrees with its key
    assert tw.fleets["city"].meshes["1_0"].version == 3  # the version only: the page holds the geometry


def test_live_updates_keep_the_budget_and_bulk_loads_skip_the_inbox():
    tw = _twin(point_budget=10_000)
    b = Browser()
    rng = np.random.default_rng(7)
    for k in range(6):
        p = rng.uniform(0, 100, (4000, 3)).astype(np.float32)
        prepared = tw.prepare_points("f", MapPoints(t=0.0, seq=k, drone="d0", points=p, sensor_origins=p,
                                                    geo_zero=GEO))
        b.apply([op for op in tw.add_prepared("f", [prepared], now=float(k)) if not isinstance(op, TileVisibility)])
        assert len(b.points()) == tw.fleets["f"].cloud.shown <= 10_000
    bulk = rng.uniform(0, 100, (150_000, 3)).astype(np.float32)  # a map/cloud-sized reply
    ops = tw.add_prepared("f", [tw.prepare_points("f", MapPoints(t=0.0, seq=9, drone="d0", points=bulk,
                                                                  sensor_origins=bulk, geo_zero=GEO))])
    b.apply([op for op in ops if not isinstance(op, TileVisibility)])
    assert not any(t == INBOX for t, _ in b.nodes) and len(b.points()) <= 10_000


def test_per_episode_a_drones_new_episode_removes_exactly_its_earlier_points():
    """Training fleets (``--per-episode``): the page holds, per drone, the points of its current episode only —
    brute force: the union of each drone's newest-episode messages; a mapping fleet's view keeps growing."""
    rng = np.random.default_rng(11)
    tw, grow = _twin(per_episode=True, point_budget=10**9), _twin(point_budget=10**9)
    b, bg = Browser(), Browser()
    current: dict[str, list] = {"d0": [], "d1": []}
    episode = {"d0": 0, "d1": 0}
    every = []
    for k in range(24):
        drone = ("d0", "d1")[k % 2]
        if k in (6, 13, 19):  # d0 at 6, d1 at 13, d0 again at 19 start a new episode
            episode[drone] += 1
            current[drone] = []
        p = np.c_[rng.uniform(-30, 70, (500, 2)), rng.uniform(0, 20, 500)].astype(np.float32)
        current[drone].append(p)
        every.append(p)
        msg = MapPoints(t=float(k), seq=k, drone=drone, points=p, sensor_origins=p, geo_zero=GEO,
                        episode=episode[drone])
        for twin, br in ((tw, b), (grow, bg)):
            ops = list(twin.episode_change("f", msg))
            ops += twin.add_prepared("f", [twin.prepare_points("f", msg)], now=float(k))
            br.apply([op for op in ops if not isinstance(op, TileVisibility)])
        if k % 5 == 4:
            for twin, br in ((tw, b), (grow, bg)):
                br.apply([op for op in twin.commit("f") if not isinstance(op, TileVisibility)])
        assert _same(b.points(), np.concatenate(current["d0"] + current["d1"]))
        assert len(b.points()) == tw.fleets["f"].cloud.shown
    assert _same(bg.points(), np.concatenate(every))


def test_node_names_are_reused_so_a_long_live_run_sends_a_bounded_set_of_names():
    """viser keeps every node name it was ever sent (a removal stays in its replay buffer), so the names must
    come from a bounded set: over 300 live updates with merges, budget thinning and per-episode drops, the
    names ever sent to each tile are no more than the most nodes it held at once — and the page still shows,
    brute force, each drone's current episode."""
    rng = np.random.default_rng(12)
    tw = _twin(per_episode=True, point_budget=40_000, chunks_per_tile=6)
    b = Browser()
    current: dict[str, list] = {"d0": [], "d1": []}
    episode = {"d0": 0, "d1": 0}
    ever: dict[str, set] = {}
    live_max: dict[str, int] = {}
    for k in range(300):
        drone = ("d0", "d1")[k % 2]
        if k % 80 in (40, 41):
            episode[drone] += 1
            current[drone] = []
        p = np.c_[rng.uniform(-40, 60, (300, 2)), rng.uniform(0, 20, 300)].astype(np.float32)
        current[drone].append(p)
        msg = MapPoints(t=float(k), seq=k, drone=drone, points=p, sensor_origins=p, geo_zero=GEO,
                        episode=episode[drone])
        ops = list(tw.episode_change("f", msg))
        ops += tw.add_prepared("f", [tw.prepare_points("f", msg)], now=float(k))
        if k % 3 == 2:
            ops += tw.commit("f")
        ops = [op for op in ops if not isinstance(op, TileVisibility)]
        for op in ops:  # one at a time: a merge's new chunk may be shown a moment beside the ones it replaces
            b.apply([op])
            if isinstance(op, PutChunk):
                ever.setdefault(op.tile, set()).add(op.chunk)
                live = sum(1 for t, _ in b.nodes if t == op.tile)
                live_max[op.tile] = max(live_max.get(op.tile, 0), live)
    assert all(len(ever[t]) <= live_max[t] for t in ever), {t: (len(ever[t]), live_max[t]) for t in ever}
    b.apply([op for op in tw.commit("f") if not isinstance(op, TileVisibility)])
    assert _subset(b.points(), np.concatenate(current["d0"] + current["d1"]))  # thinned by the budget
    assert len(b.points()) == tw.fleets["f"].cloud.shown


def test_drone_colours_and_cloud_chunks_with_drone_ids():
    tw = _twin(color_by="drone")
    p = np.zeros((4, 3), np.float32)
    ops = tw.add_points("f", MapPoints(t=0.0, seq=0, drone="", points=p, sensor_origins=p, geo_zero=GEO,
                                       drone_ids=np.array([0, 1, 1, 0], np.uint16),
                                       drone_names={"0": "alpha", "1": "beta"}))
    (put,) = [o for o in ops if isinstance(o, PutChunk)]
    assert {tuple(c) for c in put.colors} == {tuple(PALETTE[0]), tuple(PALETTE[1])}
    with pytest.raises(SchemaError):
        tw.add_points("f", MapPoints(t=0.0, seq=0, drone="", points=p, sensor_origins=p, geo_zero=GEO,
                                     drone_ids=np.array([0, 5, 1, 0], np.uint16), drone_names={"0": "a"}))


def test_bus_status_needs_a_link_and_another_services_heartbeat():
    tw = _twin()
    me = ("viewer", "v1")
    assert tw.bus_status(10.0, False, 3.0, me)[0] is False
    tw.add_health(Health(t=0.0, seq=0, service="viewer", instance="v1", received=0, published=0, rejected=0,
                         queue_depth=0,
                         uptime_s=1.0), 10.0)
    ok, why = tw.bus_status(10.0, True, 3.0, me)
    assert not ok and "no heartbeat" in why  # its own heartbeat proves nothing
    tw.add_health(Health(t=0.0, seq=0, service="sim", instance="d0", received=0, published=0, rejected=0, queue_depth=0,
                         uptime_s=1.0), 10.0)
    assert tw.bus_status(12.0, True, 3.0, me)[0] is True
    assert tw.bus_status(14.0, True, 3.0, me)[0] is False  # three missed heartbeats


def test_trajectory_samples_by_distance():
    tw = _twin()
    for i in range(200):  # 200 Hz for 1 s along x at 2 m/s: 2 m of flight
        tw.add_telemetry("f", "d0", Telemetry(t=0.0, seq=0, position=np.array([i * 0.01, 0, 30.0]),
                                              attitude=np.zeros(3),
                                              velocity=np.zeros(3), geo_zero=GEO), float(i))
    tr = tw.fleets["f"].tracks["d0"]
    assert len(tr.vertices) == 4 and np.allclose(np.diff(tr.vertices[:, 0]), 0.5, atol=0.011)
    assert np.allclose(tr.position, [1.99, 0, 30])
    assert len(tr.segments()) == 4  # 3 between vertices + the last one to the current position
    # a new episode starts 80 m away: a new piece (3 old segments, 2 new), no line across the city
    for i in range(100):
        tw.add_telemetry("f", "d0", Telemetry(t=0.0, seq=0, position=np.array([80.0 + i * 0.01, 0, 30.0]),
                                              attitude=np.zeros(3), velocity=np.zeros(3), geo_zero=GEO), 300.0 + i)
    seg = tr.segments()
    assert len(seg) == 3 + 2 and np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1).max() < 0.6


def test_coverage_of_the_footprint_equals_brute_force_over_its_columns():
    """Coverage = share of the footprint's 2 m columns holding a point (any height); outside points count nothing.
    Oracle: a Python set of (floor(x/2), floor(y/2)) over the points inside, against the column count."""
    tw = _twin(footprint=(-60.0, -60.0, 60.0, 60.0), coverage_cell=2.0)
    rng = np.random.default_rng(3)
    seen: set[tuple[int, int]] = set()
    for k in range(4):
        p = np.c_[rng.uniform(-80, 80, (3000, 2)), rng.uniform(0, 40, 3000)].astype(np.float32)
        msg = MapPoints(t=float(k), seq=k, drone="d0", points=p, sensor_origins=p, geo_zero=GEO)
        if k % 2:
            tw.add_points("city", msg)  # a bulk load
        else:
            tw.add_prepared("city", [tw.prepare_points("city", msg)], now=float(k))  # a live update
        for x, y, _ in p.astype(np.float64):
            if -60 <= x < 60 and -60 <= y < 60:
                seen.add((int(np.floor((x + 60) / 2)), int(np.floor((y + 60) / 2))))
        assert tw.coverage() == pytest.approx(len(seen) / (60 * 60), abs=1e-12)
    assert tw.stats()["coverage_permille"] == round(1000 * len(seen) / 3600)
    assert _twin().coverage() is None  # no footprint, no figure


def test_each_drones_rate_counts_its_own_live_points_over_the_window():
    tw = _twin()
    for k in range(20):  # d0: 300 points/s in 2 updates/s, d1: 50 points in one update per second, for 10 s
        t = k * 0.5
        p = np.full((150, 3), k, np.float32)
        tw.add_prepared("city", [tw.prepare_points("city", MapPoints(t=t, seq=k, drone="d0", points=p,
                                                                     sensor_origins=p, geo_zero=GEO))], now=t)
        if k % 2 == 0:
            q = np.full((50, 3), k, np.float32)
            tw.add_prepared("city", [tw.prepare_points("city", MapPoints(t=t, seq=k, drone="d1", points=q,
                                                                         sensor_origins=q, geo_zero=GEO))], now=t)
    rates = tw.drone_rates("city", now=10.0)  # the window is the last 10 s: updates at 0.0 ... 9.5
    assert rates["d0"] == pytest.approx((2.0, 300.0))
    assert rates["d1"] == pytest.approx((1.0, 50.0))
    assert tw.drone_rates("city", now=30.0)["d0"] == (0.0, 0.0)  # silent for longer than the window


def test_framing_puts_every_corner_of_the_box_inside_the_view():
    """Oracle: a pinhole camera at eye looking at look_at (z up) with a 75° vertical field of view and a 16:10
    image; every corner of the box must project inside the image."""
    from aerotwin.viewer.scene import framing

    for lo, hi in [((-60, -60, 0), (60, 60, 40)), ((0, 0, 0), (5, 3, 1)), ((-200, 10, -5), (-20, 300, 80))]:
        eye, look = (np.array(v) for v in framing(np.array(lo, float), np.array(hi, float)))
        fwd = (look - eye) / np.linalg.norm(look - eye)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        tan_v = np.tan(np.deg2rad(75) / 2)
        for c in np.array(np.meshgrid(*zip(lo, hi))).T.reshape(-1, 3):
            d = c - eye
            z = d @ fwd
            assert z > 0, "a corner behind the camera"
            assert abs(d @ up / z) <= tan_v and abs(d @ right / z) <= 1.6 * tan_v, (lo, hi, c)


def test_trajectory_goes_in_pieces_and_only_the_newest_is_resent():
    from aerotwin.viewer import scene as sc

    page = sc.Page("127.0.0.1", free_port(), 0.25)
    try:
        tw = _twin(trajectory_len=10_000)
        sent: list[str] = []
        orig = page.server.scene.add_line_segments
        page.server.scene.add_line_segments = lambda name, *a, **k: (sent.append(name), orig(name, *a, **k))[1]
        for k in range(3 * sc.TRAJECTORY_PIECE):  # a drone flying 0.5 m per telemetry message
            tw.add_telemetry("city", "d0", Telemetry(t=float(k), seq=k, position=np.array([0.5 * k, 0.0, 8.0]),
                                                     attitude=np.zeros(3), velocity=np.zeros(3), geo_zero=GEO), 0.0)
            page.render(tw, True, "", 0.0, 3.0)
        track = tw.fleets["city"].tracks["d0"]
        seg = track.segments()
        pieces = -(-len(seg) // sc.TRAJECTORY_PIECE)
        names = [f"/f_city/tr_d0/p{i}" for i in range(pieces)]
        assert set(n for n in page._nodes if "/tr_" in n) == set(names)
        for i, name in enumerate(names):  # together the pieces are the whole trajectory
            np.testing.assert_allclose(page._nodes[name].points,
                                       seg[i * sc.TRAJECTORY_PIECE:(i + 1) * sc.TRAJECTORY_PIECE], atol=1e-4)
        # each update re-sent one piece (two where one piece filled up), never the whole history
        assert len(sent) <= 3 * sc.TRAJECTORY_PIECE + pieces
    finally:
        page.close()


def test_page_selects_fleets_and_toggles_meshes_on_a_real_viser_server():
    from aerotwin.viewer.scene import ALL_FLEETS, Page

    page = Page("127.0.0.1", free_port(), 0.25)
    try:
        tw = _twin()
        for fleet in ("a", "b"):
            p = np.random.default_rng(0).uniform(0, 30, (500, 3)).astype(np.float32)
            page.apply([(fleet, op) for op in tw.add_points(fleet, MapPoints(
                t=0.0, seq=0, drone="d0", points=p, sensor_origins=p, geo_zero=GEO))])
        v = np.array([[0, 0, 1], [20, 0, 1], [20, 20, 1]], np.float32)
        page.apply([("a", op) for op in tw.add_mesh("a", "0_0", MeshTile(
            t=0.0, seq=0, tile="0_0", vertices=v, triangles=np.array([[0, 1, 2]], np.uint32), geo_zero=GEO,
            bounds=np.array([0, 0, 20, 20.0])))])
        assert page.fleet_dd.options == (ALL_FLEETS, "a", "b")
        assert page._frames["/f_a/t_0_0"].visible is False and page._frames["/f_b/t_0_0"].visible is True
        page.select_fleet("b")
        assert not page._frames["/f_a"].visible and page._frames["/f_b"].visible
        page.select_fleet(ALL_FLEETS)
        assert page._frames["/f_a"].visible and page._frames["/f_b"].visible
        page.apply(tw.set_meshes_replace_points(False))
        assert page._frames["/f_a/t_0_0"].visible is True
        page.show_meshes(False)
        assert page._nodes["/f_a/m_0_0"].visible is False
    finally:
        page.close()


# ---------------------------------------------------------------- the node on a real bus, and the page
def _autzen(n_chunks: int):
    """Real airborne LiDAR (Autzen, laspy test data): feet → metres, centred, as a list of point chunks."""
    import laspy

    las = laspy.read(need_data("d_airborne_lidar", "autzen_trim.laz"))
    p = np.c_[las.x, las.y, las.z] * 0.3048
    p = (p - [p[:, 0].mean(), p[:, 1].mean(), p[:, 2].min()]).astype(np.float32)
    return np.array_split(p, n_chunks)


def _heightfield_tile(points: np.ndarray, ix: int, iy: int, size: float = 20.0, cell: float = 2.0) -> MeshTile:
    """A small surface for one tile from the real points (max height per 2 m cell), as recon would send."""
    x0, y0 = ix * size, iy * size
    n = int(size / cell)
    grid = np.full((n + 1, n + 1), np.nan)
    inside = (points[:, 0] >= x0) & (points[:, 0] < x0 + size) & (points[:, 1] >= y0) & (points[:, 1] < y0 + size)
    q = points[inside]
    gi = np.clip(np.rint((q[:, 0] - x0) / cell).astype(int), 0, n)
    gj = np.clip(np.rint((q[:, 1] - y0) / cell).astype(int), 0, n)
    np.fmax.at(grid, (gi, gj), q[:, 2])
    grid = np.where(np.isnan(grid), np.nanmedian(grid) if np.isfinite(grid).any() else 0.0, grid)
    ii, jj = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    verts = np.c_[x0 + ii.ravel() * cell, y0 + jj.ravel() * cell, grid.ravel()].astype(np.float32)
    idx = (ii * (n + 1) + jj)[:-1, :-1].ravel()
    tris = np.r_[np.c_[idx, idx + n + 1, idx + n + 2], np.c_[idx, idx + n + 2, idx + 1]].astype(np.uint32)
    return MeshTile(t=time.time(), seq=0, tile=f"{ix}_{iy}", vertices=verts, triangles=tris, geo_zero=GEO,
                    bounds=np.array([x0, y0, x0 + size, y0 + size]), source_points=int(inside.sum()))


class ViewerProcess:
    def __init__(self, argv: list[str], log_path):
        self.port = free_port()
        self.log = open(log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "aerotwin.viewer", *argv, "--port", str(self.port),
                                      "--host", "127.0.0.1", "--instance", "test"], cwd=REPO, stdout=self.log,
                                     stderr=subprocess.STDOUT)
        self.url = f"http://127.0.0.1:{self.port}/"

    def close(self):
        self.proc.terminate()
        try:
            rc = self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(5)
        self.log.close()
        return rc


def _heartbeats(session, stop: threading.Event):
    """A stand-in service's 1 Hz heartbeat, so the page sees a live bus."""
    pub = session.declare_publisher(keys.health("sim", "test"))
    k = 0
    while not stop.is_set():
        pub.put(Health(t=time.time(), seq=k, service="sim", instance="test", received=0, published=k, rejected=0,
                       queue_depth=0, uptime_s=float(k)).encode())
        k += 1
        stop.wait(0.5)


def test_node_counts_bad_input_and_keeps_what_it_accepted(zenoh_router, artifacts_dir):
    chunks = [np.random.default_rng(i).uniform(0, 50, (1000, 3)).astype(np.float32) for i in range(3)]
    viewer = ViewerProcess([*bus_argv(zenoh_router), "--fleet", "city"], artifacts_dir / "viewer_node.log")
    s = client_session(zenoh_router)
    beats = []
    s.declare_subscriber(keys.health("viewer", "test"), lambda smp: beats.append(Health.decode(smp.payload.to_bytes())))
    try:
        # a heartbeat with the render's figures comes after every subscription is declared; then give the
        # declarations a moment to reach the router
        wait_for(lambda: beats and "bus_ok" in beats[-1].values, 30, what="the viewer wired to the bus")
        time.sleep(0.5)
        pub = s.declare_publisher(keys.map_points("city"))
        pub.put(MapPoints(t=0.0, seq=0, drone="d0", points=chunks[0], sensor_origins=chunks[0], geo_zero=GEO).encode())
        pub.put(b"\x93not msgpack of a message")
        bad = chunks[1].copy()
        bad[5, 2] = np.nan
        pub.put(MapPoints(t=0.0, seq=0, drone="d0", points=bad, sensor_origins=bad, geo_zero=GEO).encode())
        pub.put(MapPoints(t=0.0, seq=0, drone="d0", points=chunks[2], sensor_origins=chunks[2], geo_zero=GEO).encode())
        s.put(keys.map_mesh("city", "0_0"), MeshTile(t=0.0, seq=0, tile="0_0", vertices=np.zeros((3, 3), np.float32),
                                                      triangles=np.array([[0, 1, 7]], np.uint32), geo_zero=GEO,
                                                      bounds=np.array([0, 0, 20, 20.0])).encode())
        last = wait_for(lambda: beats[-1] if beats[-1].values.get("points_received") == 2000
                        and beats[-1].rejected >= 3 else None, 20, what="2000 points and 3 rejections")
        assert last.values["points_shown"] == 2000 and last.values["mesh_tiles"] == 0
        assert viewer.proc.poll() is None  # still serving
    finally:
        s.close()
        assert viewer.close() == 0


@pytest.fixture
def live_viewer(zenoh_router, artifacts_dir):
    viewer = ViewerProcess([*bus_argv(zenoh_router), "--fleet", "autzen"], artifacts_dir / "viewer_browser.log")
    s = client_session(zenoh_router)
    stop = threading.Event()
    th = threading.Thread(target=_heartbeats, args=(s, stop), daemon=True)
    th.start()
    try:
        yield viewer, s
    finally:
        stop.set()
        th.join(2)
        s.close()
        viewer.close()


def test_browser_shows_real_points_and_a_mesh_tile(live_viewer, artifacts_dir):
    from viewer_page import check_page

    viewer, s = live_viewer
    chunks = _autzen(20)
    ready = []
    s.declare_subscriber(keys.health("viewer", "test"),
                         lambda smp: ready.append("bus_ok" in Health.decode(smp.payload.to_bytes()).values))
    wait_for(lambda: any(ready), 30, what="the viewer wired to the bus")
    time.sleep(0.5)
    pub = s.declare_publisher(keys.map_points("autzen"), congestion_control=__import__("zenoh").CongestionControl.BLOCK)
    for i, c in enumerate(chunks):
        pub.put(MapPoints(t=time.time(), seq=i, drone=f"d{i % 2}", points=c, sensor_origins=c + [0, 0, 40],
                          geo_zero=GEO).encode())
    allp = np.concatenate(chunks)
    for ix in (-1, 0):  # a 40 m × 40 m block of four mesh tiles in the middle of the scan
        for iy in (-1, 0):
            mesh = _heightfield_tile(allp, ix, iy)
            # Block: the contract lets the bus drop a mesh under congestion (the next build supersedes it), and
            # this test has no next build; 110,000 points went out just ahead of these four
            s.put(keys.map_mesh("autzen", mesh.tile), mesh.encode(),
                  congestion_control=__import__("zenoh").CongestionControl.BLOCK)
    tel = s.declare_publisher(keys.telemetry("autzen", "d0"))
    for k in range(40):  # a drone flying 20 m east at 40 m
        tel.put(Telemetry(t=time.time(), seq=k, position=np.array([-10.0 + k * 0.5, 0.0, 40.0]), attitude=np.zeros(3),
                          velocity=np.array([5.0, 0, 0]), geo_zero=GEO).encode())
        time.sleep(0.01)
    s.put(keys.trainer_metrics("autzen"), TrainerMetrics(t=time.time(), seq=0, global_step=12345, episodes=7,
                                                         epsilon=0.25, steps_per_s=50.0, loss=0.01).encode())
    report = check_page(viewer.url, artifacts_dir / "viewer_browser.png", min_points=len(allp), min_meshes=4)
    print(report.summary())
    assert report.points_received == len(allp) == 110_000  # the page's own state: every real point arrived
    assert report.points_shown == len(allp)  # under the 2 M budget nothing is decimated
    assert report.mesh_tiles == 4
    assert report.drones == 1 and "autzen/d0: (9.5, 0.0, 40.0) m" in report.panel_text  # its last position
    assert "step 12,345" in report.panel_text and "episodes 7" in report.panel_text  # trainer metrics
    assert not report.bus_unreachable, report.bus_line
    assert report.point_pixels > 5000, "no point pixels rendered"
    assert report.mesh_pixels > 300, "no mesh pixels rendered"
    assert report.screenshot.stat().st_size > 10_000


def test_page_says_when_the_bus_is_unreachable(artifacts_dir):
    from viewer_page import check_page

    nowhere = f"tcp/127.0.0.1:{free_port()}"  # nothing listens here
    viewer = ViewerProcess([*bus_argv(nowhere), "--fleet", "city"], artifacts_dir / "viewer_unreachable.log")
    try:
        report = check_page(viewer.url, artifacts_dir / "viewer_unreachable.png", expect_unreachable=True,
                            timeout=40, settle_s=0.5)
        assert report.bus_unreachable, report.panel_text[:500]
        assert "cannot open a zenoh session" in report.bus_line
        assert viewer.proc.poll() is None
    finally:
        assert viewer.close() == 0


def test_page_says_so_when_the_bus_goes_away(artifacts_dir):
    import zenoh

    from aerotwin.common.bus import zenoh_config
    from viewer_page import open_page, wait_panel

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint], no_multicast_scouting=True))
    viewer = ViewerProcess([*bus_argv(endpoint), "--fleet", "city", "--stale-s", "2"],
                           artifacts_dir / "viewer_bus_lost.log")
    s = client_session(endpoint)
    stop = threading.Event()
    th = threading.Thread(target=_heartbeats, args=(s, stop), daemon=True)
    th.start()
    try:
        with open_page(viewer.url) as page:
            up = wait_panel(page, lambda r: r.bus_line.startswith("Bus: connected"), 40)
            assert up.bus_line.startswith("Bus: connected"), up.bus_line
            stop.set()
            th.join(2)
            s.close()
            router.close()  # the bus is gone
            down = wait_panel(page, lambda r: r.bus_unreachable, 30)
            page.screenshot(path=str(artifacts_dir / "viewer_bus_lost.png"))
            assert down.bus_unreachable, down.bus_line
            assert viewer.proc.poll() is None
    finally:
        stop.set()
        for closable in (s, router):
            try:
                closable.close()
            except Exception:  # already closed above
                pass
        assert viewer.close() == 0


def test_a_late_viewer_fetches_the_meshes_built_before_it(zenoh_router, artifacts_dir):
    """Tiles meshed before the viewer started come from recon's map/mesh/* queryable (here a stand-in answering
    one tile, as recon does): the viewer shows the mesh without any live MeshTile being published."""
    s = client_session(zenoh_router)
    tile = MeshTile(t=0.0, seq=0, tile="0_0", vertices=np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], np.float32),
                    triangles=np.array([[0, 1, 2]], np.uint32), geo_zero=GEO, bounds=np.array([0, 0, 20, 20.0]),
                    version=3)
    asked = []

    def on_query(query):
        asked.append(str(query.key_expr))
        query.reply(keys.map_mesh("city", "0_0"), tile.encode())

    qbl = s.declare_queryable(keys.map_mesh("city", "*"), on_query)
    beats = []
    s.declare_subscriber(keys.health("viewer", "test"), lambda smp: beats.append(Health.decode(smp.payload.to_bytes())))
    viewer = ViewerProcess([*bus_argv(zenoh_router), "--fleet", "city"], artifacts_dir / "viewer_late_mesh.log")
    try:
        wait_for(lambda: beats and beats[-1].values.get("mesh_tiles") == 1, 30, what="the fetched mesh tile")
        assert asked == [keys.map_mesh("city", "*")]
    finally:
        qbl.undeclare()
        s.close()
        assert viewer.close() == 0


def test_a_cloud_refetch_overlapping_live_points_counts_every_map_point_once():
    """Oracle: the processor's own map. A viewer gets part of the map live, then the whole map/cloud answer
    (a start, or a reconnect after an outage), with more live points around it: it holds exactly the map."""
    from aerotwin.processor.pipeline import Pipeline
    from aerotwin.processor.kalman import KalmanParams
    from aerotwin.core.exploration import ExplorationParams
    from aerotwin.bus_schema import Scan, Telemetry

    pipe = Pipeline(ExplorationParams(delta_ob=0.5, c_range=60.0), KalmanParams(), training=False)
    rng = np.random.default_rng(5)
    live = []
    for k in range(12):  # a drone over a rough ground patch, 4 m further each scan
        t = 0.1 * (k + 1)
        pos = np.array([4.0 * k, 0.0, 20.0])
        pipe.on_telemetry("fr", "d0", Telemetry(t=t, seq=k, position=pos, attitude=np.zeros(3),
                                                 velocity=np.zeros(3), geo_zero=GEO))
        pts = np.c_[rng.uniform(-15, 15, (400, 2)), np.full(400, -20.0) + rng.uniform(0, 3, 400)]
        res = pipe.on_scan("fr", "d0", Scan(t=t, seq=k, points=pts.astype(np.float32), step=k), observe=False)
        live.append(res.map_points)
    oracle = {tuple(r) for r in np.concatenate([c.points for c in pipe.cloud("fr", 1000)]).tolist()}
    assert len(oracle) == pipe.map_size() > 2000
    tw = _twin()
    for m in live[:8]:  # before the outage
        tw.add_prepared("fr", [tw.prepare_points("fr", m)], 1.0)
    tw.expect_overlap(100.0)
    for c in pipe.cloud("fr", 1000):  # the re-fetch, in chunks, with the last live messages on either side
        tw.add_prepared("fr", [tw.prepare_points("fr", c)], 2.0)
        if c.chunk == 1:
            tw.add_prepared("fr", [tw.prepare_points("fr", live[8])], 2.0)
    for m in live[9:]:
        tw.add_prepared("fr", [tw.prepare_points("fr", m), tw.prepare_points("fr", m)], 3.0)  # twice in one batch
    tw.commit("fr")
    cloud = tw.fleet("fr").cloud
    held = np.concatenate([cloud.points_of(k) for k in cloud.tiles])
    assert cloud.received == len(held) == len(oracle), (cloud.received, len(held), len(oracle))
    assert {tuple(r) for r in held.tolist()} == oracle
    assert tw.stats()["points_shown"] == len(oracle)


def test_a_trajectory_correction_replaces_one_drones_points_on_the_page():
    """``MapPoints.replace`` (the processor re-placed a drone's points after a loop closed): the drone's earlier
    points leave every tile, its re-placed ones take their place, another drone's stay as they were."""
    twin = _twin()
    rng = np.random.default_rng(3)
    geo = (35.0, -85.0, 200.0)
    a, b = rng.uniform(0, 60, (500, 3)).astype(np.float32), rng.uniform(0, 60, (400, 3)).astype(np.float32)

    def mp(drone: str, pts: np.ndarray, **kw) -> MapPoints:
        return MapPoints(t=1.0, seq=0, drone=drone, points=pts, sensor_origins=np.zeros_like(pts), geo_zero=geo, **kw)

    twin.add_points("f", mp("d0", a))
    twin.add_points("f", mp("d1", b))
    moved = a + np.float32([3.0, -2.0, 0.5])
    twin.replace_points("f", mp("d0", moved[:300], replace=True, chunk=0, chunks=2))
    twin.replace_points("f", mp("d0", moved[300:], replace=True, chunk=1, chunks=2))
    cloud = twin.fleet("f").cloud
    cloud.commit()
    shown = np.concatenate([cloud.points_of(k) for k in cloud.tiles])
    rows = lambda x: sorted(map(tuple, np.round(x, 4).tolist()))  # noqa: E731
    assert rows(shown) == rows(np.vstack([moved, b]))
    with pytest.raises(SchemaError, match="names its drone"):
        twin.replace_points("f", mp("", moved, replace=True))
