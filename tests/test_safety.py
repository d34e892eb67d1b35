"""The shield beyond the closeness map: the obstacle rangers and the obstacle memory against brute force
and against the sim's ground truth (its own sphere sweep along a move), and the paper LiDAR's columns
turning with the firing phase that Table 3's rates imply."""

from __future__ import annotations

import math

import numpy as np
import pytest
from aerotwin.core.coverage import CoverageMap
from aerotwin.core.rangers import RANGERS
from aerotwin.core.safety import DIRECTIONS, ActionShield, SafetyParams

pytest.importorskip("pybullet")

from aerotwin.sim.simulator import make_simulator
from conftest import sweep_collides

SP = SafetyParams()


def _objects(city, lo: float, hi: float):
    """(centre, top) of each object whose footprint's longer side is within [lo, hi] m."""
    v, t, g = city.vertices, city.triangles, city.groups
    for obj in range(1, int(g.max()) + 1):
        vv = v[t[g == obj]].reshape(-1, 3)
        a, b = vv.min(0), vv.max(0)
        if lo <= (b[:2] - a[:2]).max() <= hi:
            yield (a + b) / 2, float(b[2]), a, b


def _segment_min_distance(q: np.ndarray, d: np.ndarray, length: float, samples: int = 4001) -> np.ndarray:
    """Brute force: each point's smallest distance to samples along the segment from 0 to length·d."""
    s = np.linspace(0.0, length, samples)[:, None] * d
    return np.sqrt(((q[:, None, :] - s[None, :, :]) ** 2).sum(axis=2)).min(axis=1)


def test_rangers_mask_every_move_into_a_pole_or_a_roof_the_lidar_cannot_see():
    """Beside each street pole of a city (the move passes through it) and above each flat roof (the descent
    lands on it), the sim's sphere sweep says the move collides; the rangers' reading masks every one of
    them, while the paper LiDAR's closeness map alone allows most (a 0.2 m pole between two of its ~19°
    columns, a roof below its −15° beams)."""
    from aerotwin.core.exploration import ExplorationCore, ExplorationParams

    sim = make_simulator(city_seed=4)
    shield = ActionShield(SP)
    core = ExplorationCore(ExplorationParams())
    cases = masked = lidar_allowed = away_allowed = 0
    for centre, top, _, _ in _objects(sim.city, 0.0, 0.5):  # poles
        for k in range(4):
            x = centre - DIRECTIONS[k] * 1.4
            x[2] = top / 2
            if not sim.drone.free(x):
                continue
            frame = sim.reset(seed=0, start=x)
            assert sweep_collides(sim, x, DIRECTIONS[k], SP.c_step, SP.radius), (centre, k)
            cases += 1
            ok = shield.ranger_clear(frame.ranges)
            masked += not ok[k]
            away_allowed += bool(ok[k ^ 1])
            pts, _ = sim.world_points(frame, truth=True)
            core.reset()
            lidar_allowed += bool(shield.collision_free(core.step(pts, x, False).closeness)[k])
    assert cases >= 20, cases
    assert masked == cases, (masked, cases)
    # not a blanket ban: most moves straight away stay allowed (a kerbside building may mask some)
    assert away_allowed >= cases * 3 // 4 and lidar_allowed >= cases // 2, (away_allowed, lidar_allowed, cases)
    roofs = 0
    for centre, top, a, b in _objects(sim.city, 8.0, 80.0):  # buildings: 1.8 m above the roof's centre
        x = np.array([centre[0], centre[1], top + 1.8])
        if (b[:2] - a[:2]).min() < 4 or not sim.drone.free(x) or x[2] > sim.city.bounds[5] - 1:
            continue
        if sim.scene.segment_hit(x, x - [0, 0, 2.5]) is None:  # not over its roof (an L or a tower)
            continue
        frame = sim.reset(seed=0, start=x)
        assert sweep_collides(sim, x, DIRECTIONS[5], SP.c_step, SP.radius)
        assert not shield.ranger_clear(frame.ranges)[5], x
        assert shield.ranger_clear(frame.ranges)[4]
        roofs += 1
    assert roofs >= 5, roofs
    sim.close()


def test_the_ranger_rule_equals_a_brute_force_capsule_test():
    """Random readings: a move is masked exactly when some return lies within radius + ranger_margin of
    samples along its segment (cases within 5 mm of the radius skipped); no return at all masks nothing."""
    shield = ActionShield(SP)
    rr = SP.radius + SP.ranger_margin
    dirs = RANGERS.directions()
    z = RANGERS.zones ** 2
    assert dirs.shape == (6, z, 3) and np.allclose(np.linalg.norm(dirs, axis=2), 1.0)
    # each sensor looks along its axis: every zone within the 45° square field of view's corner angle
    half = math.radians(RANGERS.fov_deg / 2)
    cos_corner = 1.0 / math.sqrt(1.0 + 2.0 * math.tan(half) ** 2)
    for k in range(6):
        assert (dirs[k] @ DIRECTIONS[k] >= cos_corner - 1e-9).all()
    rng = np.random.default_rng(3)
    checked = masked = 0
    for _ in range(300):
        r = rng.uniform(0.2, RANGERS.range_m, (6, z)).astype(np.float32)
        r[rng.random((6, z)) < 0.994] = np.inf  # a couple of returns per reading
        q = dirs[np.isfinite(r)] * r[np.isfinite(r)][:, None].astype(np.float64)
        ok = shield.ranger_clear(r)
        for k in range(6):
            d = _segment_min_distance(q, DIRECTIONS[k], SP.c_step) if len(q) else np.array([np.inf])
            if np.abs(d - rr).min() < 5e-3:
                continue
            checked += 1
            masked += not ok[k]
            assert ok[k] == bool((d >= rr).all()), (k, d.min())
    assert checked > 1500 and 200 < masked < checked - 200, (checked, masked)
    assert shield.ranger_clear(np.full((6, z), np.inf, np.float32)).all()
    with pytest.raises(ValueError, match="ranges must be"):
        shield.ranger_clear(np.ones((5, z), np.float32))


def _columns_brute(pts: np.ndarray, cov: CoverageMap) -> dict:
    """Each accepted point's fine column (its square), the column's highest point; outside x–y bounds left out."""
    c, lo = cov.params.column_cell, cov.lo
    tops: dict = {}
    for p in pts:
        if not (lo[0] <= p[0] < cov.hi[0] and lo[1] <= p[1] < cov.hi[1]):
            continue
        key = (int(np.floor((p[0] - lo[0]) / c)), int(np.floor((p[1] - lo[1]) / c)))
        tops[key] = max(tops.get(key, -np.inf), float(p[2]))
    return tops


def test_obstacle_memory_equals_a_brute_force_over_the_maps_points():
    """The memory's rule (module docstring of aerotwin.core.safety) computed by brute force: every point's
    column as the solid square below its highest point, the sphere's clearance from each column at samples
    along the move, against ``ActionShield.remembered_clear``."""
    bounds = (-20.0, -20.0, 0.0, 20.0, 20.0, 30.0)
    shield = ActionShield(SP)
    rho = shield.rho
    rng = np.random.default_rng(5)
    checked = masked = 0
    for trial in range(40):
        cov = CoverageMap(bounds)
        c = cov.params.column_cell
        x = np.array([rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(2, 20)])
        n = int(rng.integers(5, 60))
        pts = np.concatenate([x + rng.normal(0, 2.0, (n, 3)),                           # clutter near the drone
                              rng.uniform([-20, -20, 0], [20, 20, 25], (n, 3))])      # and anywhere
        cov.add(pts.astype(np.float32))
        tops = _columns_brute(pts.astype(np.float32).astype(np.float64), cov)
        keys = np.array(list(tops), float).reshape(-1, 2)
        t = np.array(list(tops.values()))
        q0 = np.asarray(bounds[:2]) + keys * c
        q1 = q0 + c
        ok = shield.remembered_clear(cov, x)

        def clearance(p, q0=q0, q1=q1, t=t):  # (S, 3) sphere centres → (S, columns) clearance
            h = np.maximum(0.0, np.maximum(q0[None] - p[:, None, :2], p[:, None, :2] - q1[None]))
            g = np.maximum(0.0, p[:, None, 2] - t[None])
            return np.sqrt((h ** 2).sum(axis=2) + g ** 2)

        here = clearance(x[None])[0]
        for k in range(6):
            s = x + np.linspace(0, SP.c_step, 801)[:, None] * DIRECTIONS[k]
            d = clearance(s).min(axis=0)
            bound = np.minimum(rho, here)
            margin = d - bound
            if ((np.abs(margin) < 5e-3) & (np.abs(margin) > 1e-9)).any():  # within sampling error (ties stay)
                continue
            checked += 1
            masked += not ok[k]
            assert ok[k] == bool((margin >= 0).all()), (trial, k, margin.min())
    assert checked > 180 and masked > 20 and checked - masked > 20, (checked, masked)


def test_obstacle_memory_keeps_a_pole_seen_once():
    """A pole the map holds points of (seen on an earlier scan) masks the move into it from anywhere its
    column is within reach, though no scan shows it now; the sim's sweep confirms each such move collides.
    Moving away or past it at a safe distance stays allowed."""
    sim = make_simulator(city_seed=4)
    shield = ActionShield(SP)
    poles = list(_objects(sim.city, 0.0, 0.5))
    assert len(poles) >= 5
    checked = 0
    for centre, top, a, b in poles[:8]:
        cov = CoverageMap(sim.city.bounds)
        # three returns on the pole's face, as a scan from some metres away leaves them
        face = np.array([[a[0], centre[1], z] for z in (top * 0.5, top * 0.6, top * 0.7)], np.float32)
        cov.add(face)
        for k in range(4):
            x = centre - DIRECTIONS[k] * 1.4
            x[2] = top * 0.6
            if not sim.drone.free(x):
                continue
            assert sweep_collides(sim, x, DIRECTIONS[k], SP.c_step, SP.radius)
            ok = shield.remembered_clear(cov, x)
            assert not ok[k] and ok[k ^ 1], (centre, k, ok)
            far = centre - DIRECTIONS[k] * 1.4 + np.cross(DIRECTIONS[k], [0, 0, 1]) * 2.0  # 2 m to the side
            far[2] = x[2]
            assert shield.remembered_clear(cov, far)[k]
            above = x + [0, 0, top * 0.4 + 2.0]  # the column's top lies below the whole move
            assert shield.remembered_clear(cov, above)[k]
            checked += 1
    assert checked >= 10, checked
    sim.close()


def test_paper_lidar_columns_turn_with_the_firing_phase():
    """Table 3: 3000 points/s over 16 channels is 187.5 columns/s, 18.75 per rotation at 10 rotations/s, so
    with a 0.5 s step (C_step 2 m at 4 m/s) each scan's columns sit 0.75 of a column spacing (360°/19) on from
    the last one's: four phases in turn, counted from the episode's start. The returns' own azimuths show it."""
    sim = make_simulator(city_seed=2)
    spacing = 2 * math.pi / sim.lidar.n_azimuth
    x = None
    for centre, top, a, b in _objects(sim.city, 8.0, 80.0):  # beside a building, where the beams return
        x = np.array([a[0] - 3.0, centre[1], 3.0])
        if sim.drone.free(x, 1.0):
            break
    sim.reset(seed=0, start=x)
    phases = []
    for _ in range(8):
        pts = sim.last_frame.points.astype(np.float64)
        assert len(pts) > 16
        az = np.arctan2(pts[:, 1], pts[:, 0]) % spacing / spacing  # the columns' offset, in spacings
        p = float(np.median(az))
        assert np.allclose(az, p, atol=1e-4) or np.allclose((az - p + 0.5) % 1.0 - 0.5, 0, atol=1e-4)
        phases.append(p)
        sim.step(6)  # hover: the drone waits one step
    want = [(0.75 * k) % 1.0 for k in range(8)]
    assert np.allclose(np.minimum(np.abs(np.array(phases) - want), 1 - np.abs(np.array(phases) - want)), 0,
                       atol=1e-4), phases
    sim.close()
