"""aerotwin/DroneLidar-v0: both environment checkers without warnings, determinism under a seed,
no state shared between two environments in one process, and the contract's observation/info; the
explorer observation's coverage map against a brute-force count of the map's points; the shield's
mask against a brute-force capsule test of the points the closeness map is made of."""

from __future__ import annotations

import warnings

import aerotwin.sim  # noqa: F401  (registers the id)
import gymnasium as gym
import numpy as np
import pytest
from aerotwin.sim import ENV_ID
from conftest import sweep_collides


@pytest.fixture(params=[False, True], ids=["7-actions", "altitude-lock"])
def env(request):
    e = gym.make(ENV_ID, altitude_lock=request.param, max_steps=40)
    yield e
    e.close()


@pytest.mark.parametrize("kw", [{}, {"altitude_lock": True}, {"observation": "paper"}, {"shield": True}],
                         ids=["default", "altitude-lock", "paper-state", "shield"])
def test_both_checkers_without_warnings(kw):
    """The issue's configuration: city seed, paper LiDAR, consumer GPS noise; the default (explorer)
    observation, the paper's state and the 5-action env all pass both checkers silently."""
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gym.make(ENV_ID, city_seed=5, lidar="paper", noise="consumer-gps", max_steps=30, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check(env.unwrapped, skip_render_check=True)
        sb3_check(env.unwrapped, warn=True)
    env.close()


def test_spaces_follow_the_contract(env):
    lock = env.unwrapped.altitude_lock
    assert env.action_space.n == (5 if lock else 7)
    p = env.unwrapped.params
    obs, info = env.reset(seed=3)
    assert obs["density"].shape == obs["closeness"].shape == (p.n * p.m,)
    assert obs["state"].shape == (4 + env.action_space.n + 7,) and obs["state"].dtype == np.float32
    assert obs["topdown"].shape == (5, 48, 48) and obs["topdown"].dtype == np.uint8
    assert {"new_points", "collision", "position", "action_mask"} <= set(info)
    assert info["action_mask"].shape == (env.action_space.n,) and info["action_mask"][-1]  # hover always allowed
    z0 = info["position"][2]
    for a in range(env.action_space.n):
        obs, r, term, trunc, info = env.step(a)
        assert env.observation_space.contains(obs)
        assert obs["state"][4 + a] == 1.0 and (obs["state"][4:4 + env.action_space.n] == 1.0).sum() == 1  # heading
        if lock:
            assert info["position"][2] == pytest.approx(z0)
        if term:
            assert info["collision"] and obs["state"][3] == 1.0
            break
    paper = gym.make(ENV_ID, observation="paper", flatten_maps=False)
    obs, _ = paper.reset(seed=3)
    assert set(obs) == {"density", "closeness", "state"} and obs["density"].shape == (p.n, p.m)
    assert obs["state"].shape == (4,)
    paper.close()


def rollout(env, seed, n=60):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs["state"].copy()]
    rewards = []
    for _ in range(n):
        obs, r, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
        out.append(np.concatenate([obs["state"], obs["density"].ravel(), obs["closeness"].ravel(),
                                   obs["topdown"].ravel()]))
        rewards.append(r)
        if term or trunc:
            obs, _ = env.reset()
    return out, rewards


def test_same_seed_same_trajectory_and_no_shared_state():
    a = gym.make(ENV_ID, noise="consumer-gps")
    b = gym.make(ENV_ID, noise="consumer-gps")
    ta, ra = rollout(a, 7)
    # Interleave a third env with b so a shared pybullet client or generator would show.
    c = gym.make(ENV_ID, city_seed=99)
    c.reset(seed=1)
    obs, _ = b.reset(seed=7)
    rng = np.random.default_rng(7)
    tb, rb = [obs["state"].copy()], []
    for _ in range(60):
        c.step(0)
        obs, r, term, trunc, _ = b.step(int(rng.integers(7)))
        tb.append(np.concatenate([obs["state"], obs["density"].ravel(), obs["closeness"].ravel(),
                                  obs["topdown"].ravel()]))
        rb.append(r)
        if term or trunc:
            b.reset()
    assert ra == rb
    for x, y in zip(ta, tb):
        np.testing.assert_array_equal(x, y)
    # Another seed, another start.
    tc, _ = rollout(a, 8, n=1)
    assert not np.array_equal(tc[0], ta[0])
    for e in (a, b, c):
        e.close()


def test_rewards_come_from_new_points_and_collisions():
    """Reward = Σ R(p) over new points + C_col on a collision: a first scan of a wall pays, a repeat
    hover scan of the same wall pays (almost) nothing, a collision costs C_col."""
    from aerotwin.core.observation import information_gain

    e = gym.make(ENV_ID).unwrapped
    e.reset(seed=0)
    map_before = len(e.map_points())
    obs, r, term, trunc, info = e.step(6)
    new = e.map_points()[map_before:]
    assert info["new_points"] == len(new)
    expected = information_gain(new, e.sim.last_frame.measured_position, e.params.a, e.params.xi,
                                e.params.delta_td).sum()
    assert r == pytest.approx(expected + (e.params.c_col if info["collision"] else 0.0), rel=1e-6)
    # city_mesh is the ground truth: every map point lies on it (ideal noise).
    import open3d as o3d

    v, t = e.city_mesh()
    if len(e.map_points()):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))
        d = scene.compute_distance(o3d.core.Tensor(e.map_points())).numpy()
        assert d.max() < 2e-3
    e.close()


def test_unknown_kwargs_and_actions_are_refused():
    with pytest.raises(TypeError, match="delta_ob"):
        gym.make(ENV_ID, delta_obb=0.3)
    e = gym.make(ENV_ID, altitude_lock=True).unwrapped
    e.reset(seed=0)
    with pytest.raises(ValueError):
        e.step(5)
    e.close()


# ---------------------------------------------------------------- beyond the paper: coverage and shield

def test_coverage_map_is_the_count_of_the_accepted_points():
    """After each step the env's coverage grid equals a brute-force count of its map's points (every
    accepted point, nothing else), and the egocentric view is the grid read around the drone's cell."""
    from aerotwin.core.coverage import CoverageParams

    e = gym.make(ENV_ID, city_seed=11, noise="consumer-gps").unwrapped
    e.reset(seed=2)
    rng = np.random.default_rng(2)
    cov, cell = e.coverage, CoverageParams().cell
    lo = np.asarray(e.sim.city.bounds[:3], float)
    nx, ny, nz = cov.shape
    for _ in range(12):
        obs, r, term, trunc, info = e.step(int(rng.integers(7)))
        pts = e.map_points().astype(np.float64)
        counts, voxels, top = np.zeros((nx, ny), int), np.zeros((nx, ny, nz), int), np.full((nx, ny), -np.inf)
        for p in pts:  # one point at a time, clamped to the border cells
            i, j, k = (min(max(int(np.floor((p[d] - lo[d]) / cell)), 0), (nx, ny, nz)[d] - 1) for d in range(3))
            counts[i, j] += 1
            voxels[i, j, k] += 1
            top[i, j] = max(top[i, j], p[2])
        assert counts.sum() == len(pts)
        np.testing.assert_array_equal(cov.counts, counts)
        np.testing.assert_array_equal(cov.voxels, voxels)
        np.testing.assert_array_equal(cov.top, top)
        x = e.sim.last_frame.measured_position
        i0, j0, _ = (min(max(int(np.floor((x[d] - lo[d]) / cell)), 0), (nx, ny, nz)[d] - 1) for d in range(3))
        assert cov.visited[i0, j0]
        view, s = obs["topdown"], cov.params.size
        for a, b in ((s // 2, s // 2), (0, 0), (s - 1, 7), (20, 30)):
            i, j = i0 + a - s // 2, j0 + b - s // 2
            inside = 0 <= i < nx and 0 <= j < ny
            assert view[4, a, b] == (0 if inside else 255)
            want = min(255, counts[i, j] * 255 // cov.params.saturate) if inside else 0
            assert view[0, a, b] == want
        if term or trunc:
            break
    e.close()


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((p - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


def test_the_mask_never_allows_a_move_the_closeness_map_shows_would_collide():
    """Oracle: brute force over the points the closeness map is made of. For every allowed move, no
    point within C_range lies closer than radius + margin to the swept segment of one C_step; and the
    mask is not vacuous (a lone point far ahead allows the move, the same point near masks it)."""
    from aerotwin.core.observation import closeness_map
    from aerotwin.core.safety import DIRECTIONS, ActionShield, SafetyParams

    sp = SafetyParams()
    shield, rho = ActionShield(sp, 32, 16), sp.radius + sp.margin
    rng = np.random.default_rng(0)
    x = np.zeros(3)
    allowed_moves = 0
    for trial in range(400):
        k = int(rng.integers(1, 6))
        r = rng.uniform(0.3, 6.0, k) if trial % 2 else rng.uniform(0.3, 10.0, k)
        u = rng.normal(size=(k, 3))
        pts = (u / np.linalg.norm(u, axis=1, keepdims=True)) * r[:, None]
        if trial % 3 == 0:  # a wall: a dense patch of a plane somewhere near
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            e1 = np.cross(n, [0.3, 0.5, 0.8])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(n, e1)
            g = rng.uniform(-3, 3, (200, 2))
            pts = np.concatenate([pts, rng.uniform(1.0, 4.0) * n + g[:, :1] * e1 + g[:, 1:] * e2])
        c = closeness_map(pts.astype(np.float32), x, 32, 16, sp.c_range)
        mask = shield.mask(c)
        assert mask[6]
        near = pts[np.linalg.norm(pts, axis=1) <= sp.c_range]
        for a in range(6):
            if mask[a]:
                allowed_moves += 1
                d = _segment_distance(near, x, x + DIRECTIONS[a] * sp.c_step)
                assert d.min() >= rho if len(d) else True, (trial, a, d.min())
    assert allowed_moves > 300  # the oracle was exercised
    ahead = lambda dist: shield.mask(closeness_map(np.array([[dist, 0, 0]], np.float32), x, 32, 16, sp.c_range))
    assert ahead(6.0)[0] and not ahead(2.5)[0] and ahead(2.5)[1]
    # the bounds count as walls along the move's own axis
    b = (-10, -10, 0, 10, 10, 20)
    m = shield.mask(np.ones((32, 16)), np.array([9.0, 0, 5]), b)
    assert not m[0] and m[1] and m[2] and m[3]
    m = shield.mask(np.ones((32, 16)), np.array([0.0, 0, 1.0]), b)
    assert not m[5] and m[4]


def test_the_roof_rule_masks_every_descent_onto_a_roof_the_map_has_seen():
    """The roof rule (beyond the closeness mask, :meth:`ActionShield.roof_clear`) against a brute force
    over the map's points, and against the sim's ground truth. A drone 0.6 m above a flat roof, flying
    level over it: the ±15° LiDAR, 1 m above the drone, sees the roof only ~6 m away and never below
    itself, so the closeness map shows no point in the descent's path while the descent would hit the
    roof. Every such descent is masked once the map holds a point of that roof within the rule's radius.
    (A drone without the obstacle rangers: with them, their downward reading takes the rule's place.)"""
    from aerotwin.core.safety import DIRECTIONS, ActionShield, SafetyParams

    radius_m = 6.0
    e = gym.make(ENV_ID, city_seed=5, roof_radius=radius_m, blind_descent=False, rangers=False).unwrapped
    city, sim = e.sim.city, e.sim
    v, t, g = city.vertices, city.triangles, city.groups
    start = roof = None
    for obj in range(1, int(g.max()) + 1):  # a flat roof 8–25 m up under an 8 m level path
        vv = v[t[g == obj]].reshape(-1, 3)
        lo, hi = vv.min(0), vv.max(0)
        if not (8 <= hi[2] <= 25 and (hi[:2] - lo[:2]).min() >= 12):
            continue
        s = np.array([(lo[0] + hi[0]) / 2 - 4.0, (lo[1] + hi[1]) / 2, hi[2] + 0.6])
        under = [s[2] - 60 * (sim.scene.segment_hit(s + [dx, 0, 0], s + [dx, 0, -60]) or 1.0) for dx in range(0, 9)]
        if np.allclose(under, hi[2], atol=1e-3) and sim.drone.free(s):
            start, roof = s, float(hi[2])
            break
    assert start is not None, "no flat roof 12 m across in city 5"
    obs, info = e.reset(seed=0, options={"start": start})
    sp = e._shield.params
    plain = ActionShield(SafetyParams(radius=sp.radius, margin=sp.margin, c_step=sp.c_step, c_range=sp.c_range),
                         e.params.n, e.params.m)
    rho, cell, lo3 = e._shield.rho, e.coverage.params.cell, np.asarray(city.bounds[:3], float)
    caught = closeness_allowed = 0
    for _ in range(5):  # level flight +x over the roof
        x = np.asarray(sim.last_frame.measured_position, float)
        pts = e.map_points().astype(np.float64)
        # brute force: each point's column; the column's highest point; the column rectangle's distance
        tops: dict = {}
        for p in pts:
            key = tuple(int(np.clip(np.floor((p[k] - lo3[k]) / cell), 0, e.coverage.shape[k] - 1)) for k in (0, 1))
            tops[key] = max(tops.get(key, -np.inf), p[2])
        band = seen = False
        for (i, j), top in tops.items():
            dx = max(0.0, lo3[0] + i * cell - x[0], x[0] - (lo3[0] + (i + 1) * cell))
            dy = max(0.0, lo3[1] + j * cell - x[1], x[1] - (lo3[1] + (j + 1) * cell))
            if np.hypot(dx, dy) <= radius_m:
                seen = True
                band |= x[2] - sp.c_step - rho - sp.roof_clearance <= top <= x[2] + rho
        known_free = e.coverage.known_free(x + [-rho, -rho, -sp.c_step - rho], x + [rho, rho, -rho])
        closeness_ok = bool(plain.mask(obs["closeness"], x, city.bounds)[5])
        assert bool(info["action_mask"][5]) == (closeness_ok and (known_free or (seen and not band))), x
        hits_roof = sweep_collides(sim, sim.drone.position.copy(), DIRECTIONS[5], sp.c_step, sp.radius)
        on_roof = pts[np.abs(pts[:, 2] - roof) < 0.1] if len(pts) else pts
        if hits_roof and len(on_roof) and np.hypot(*(on_roof[:, :2] - x[:2]).T).min() <= radius_m:
            assert not info["action_mask"][5], x  # the roof is below and the map has seen it nearby: no descent
            caught += 1
            closeness_allowed += closeness_ok
        obs, r, term, trunc, info = e.step(0)
        assert not term, "the level flight itself collided"
    e.close()
    assert caught >= 3 and closeness_allowed >= 2, (caught, closeness_allowed)  # the rule was exercised
