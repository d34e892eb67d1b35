"""aerotwin/DroneLidar-v0: both environment checkers without warnings, determinism under a seed,
no state shared between two environments in one process, and the contract's observation/info."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import aerotwin.sim  # noqa: F401  (registers the id)
from aerotwin.sim import ENV_ID


@pytest.fixture(params=[False, True], ids=["7-actions", "altitude-lock"])
def env(request):
    e = gym.make(ENV_ID, altitude_lock=request.param, max_steps=40)
    yield e
    e.close()


def test_gymnasium_checker_without_warnings(env):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("lock", [False, True])
def test_sb3_checker_without_warnings(lock):
    """With flatten_maps (n·m vectors) SB3's checker has nothing to say. With the contract's (n, m)
    maps its one remark is the advisory that a 2-D Box is neither an image nor a vector."""
    from stable_baselines3.common.env_checker import check_env

    flat = gym.make(ENV_ID, altitude_lock=lock, max_steps=40, flatten_maps=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(flat.unwrapped, warn=True)
    flat.close()
    env = gym.make(ENV_ID, altitude_lock=lock, max_steps=40)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, warn=True)
    assert {str(w.message).split(" has ")[0] for w in caught} <= {"Your observation density",
                                                                  "Your observation closeness"}
    env.close()


def test_spaces_follow_the_contract(env):
    lock = env.unwrapped.altitude_lock
    assert env.action_space.n == (5 if lock else 7)
    p = env.unwrapped.params
    obs, info = env.reset(seed=3)
    assert obs["density"].shape == obs["closeness"].shape == (p.n, p.m)
    assert obs["state"].shape == (4,) and obs["state"].dtype == np.float32
    assert {"new_points", "collision", "position"} <= set(info)
    z0 = info["position"][2]
    for a in range(env.action_space.n):
        obs, r, term, trunc, info = env.step(a)
        assert env.observation_space.contains(obs)
        if lock:
            assert info["position"][2] == pytest.approx(z0)
        if term:
            assert info["collision"] and obs["state"][3] == 1.0
            break


def rollout(env, seed, n=60):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs["state"].copy()]
    rewards = []
    for _ in range(n):
        obs, r, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
        out.append(np.concatenate([obs["state"], obs["density"].ravel(), obs["closeness"].ravel()]))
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
        tb.append(np.concatenate([obs["state"], obs["density"].ravel(), obs["closeness"].ravel()]))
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
