"""Evaluation metrics against geometry and scipy, the frontier explorer's occupancy grid on an
analytic wall, the bus observation against the env's own, and `aerotwin eval --json`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aerotwin.bus_schema import Cmd, Step
from support import register_toy_env
from aerotwin.trainer.baselines import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from aerotwin.trainer.evaluate import ci95, coverage, main as eval_main, mesh_samples
from aerotwin.trainer.streams import bus_action, step_to_obs


def test_mesh_samples_are_area_uniform_and_clipped_to_the_area():
    # two triangles: area 0.5 in [0,1]², area 4.5 in [1,4]×[0,3]; bounds keep x ≤ 2
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [4, 0, 0], [1, 3, 0]], float)
    t = np.array([[0, 1, 2], [3, 4, 5]])
    s = mesh_samples(v, t, [-10, -10, 0, 10, 10, 10], 2000.0, np.random.default_rng(0))
    frac_small = np.mean(s[:, 0] + s[:, 1] <= 1.0 + 1e-9) - np.mean((s[:, 0] >= 1.0) & (s[:, 0] + s[:, 1] <= 1.0))
    assert abs(frac_small - 0.5 / 5.0) < 0.01
    clipped = mesh_samples(v, t, [-10, -10, 0, 2, 10, 10], 2000.0, np.random.default_rng(0))
    assert clipped[:, 0].max() <= 2.0
    # area of the big triangle left of x = 2: 4.5 − (2/3)²·4.5 = 2.5; plus 0.5 → 3.0 of 5.0
    assert abs(len(clipped) / len(s) - 3.0 / 5.0) < 0.01


def test_coverage_of_a_half_covered_square():
    v = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    t = np.array([[0, 1, 2], [0, 2, 3]])
    s = mesh_samples(v, t, [-1, -1, -1, 11, 11, 1], 400.0, np.random.default_rng(1))
    g = np.arange(0.0, 5.0001, 0.25)
    pts = np.array([[x, y, 0.0] for x in g for y in np.arange(0.0, 10.0001, 0.25)])  # covers x ≤ 5 (+0.5 m rim)
    cov = coverage(s, pts, 0.5)
    assert abs(cov - 0.55) < 0.01  # x ≤ 5.5 of 10 m
    assert coverage(s, np.zeros((0, 3)), 0.5) == 0.0


def test_ci95_matches_scipy_t_interval():
    from scipy import stats

    x = np.random.default_rng(2).normal(10, 3, 25)
    lo, hi = ci95(x)
    want = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert np.allclose([lo, hi], want)


def test_occupancy_grid_of_a_wall():
    grid = OccupancyGrid([0, 0, 0, 40, 40, 20], cell=2.0, band=2.0)
    origin = np.array([11.0, 21.0, 5.0])
    ys = np.arange(13.0, 29.0, 0.5)
    wall = np.stack([np.full_like(ys, 19.0), ys, np.full_like(ys, 5.0)], 1)  # x = 19, in the band
    grid.integrate(origin, wall, 5.0)
    grid.clear_sweep(origin, wall[:, :2], 9.6)
    g = grid.grid
    assert g[9, 10] == OCCUPIED  # (19, 21) lies in cell (9, 10)
    assert g[7, 10] == FREE  # between the drone and the wall
    assert g[11, 10] == UNKNOWN  # behind the wall
    assert g[5, 10] == FREE  # the drone's own cell
    assert g[0, 0] == UNKNOWN  # out of reach
    f = grid.frontier_mask()
    assert f.any() and not f[9, 10] and (g[f] == FREE).all()


def test_altitude_lock_actions_map_to_bus_ids():
    assert [bus_action(k, 5) for k in range(5)] == [0, 1, 2, 3, 6]  # ±x, ±y, hover
    assert [bus_action(k, 7) for k in range(7)] == list(range(7))


def test_bus_observation_equals_the_envs_own():
    """A Step built from the env's own outputs, plus the accepted points as map/points carries them,
    gives the trainer the env's observation exactly: maps, explorer state, top-down view and mask (with the
    obstacle rangers' reading the Step carries)."""
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("pybullet")
    import aerotwin.sim  # noqa: F401
    from aerotwin.trainer.streams import StreamTracker

    env = gym.make("aerotwin/DroneLidar-v0", city_seed=3)
    u = env.unwrapped
    n, m = u.params.n, u.params.m
    bounds = tuple(u.sim.city.bounds)
    tracker = StreamTracker(("f",), observation="explorer", bounds=bounds, n_actions=7)
    obs, info = env.reset(seed=4)
    seen = 0

    def bus_step(k, obs, info, r=0.0, done=False):
        nonlocal seen
        pts, origins = u.map_points(), u.core.map.origins
        tracker.add_points("f", "d0", pts[seen:], 1, origins[seen:])  # what map/points publishes for this scan
        seen = len(pts)
        step = Step(t=0.0, seq=k, episode=1, step=k, density=obs["density"].reshape(n, m),
                    closeness=obs["closeness"].reshape(n, m), position=u.sim.last_frame.measured_position,
                    collision=info["collision"], reward=r, new_points=info["new_points"], done=done,
                    ranges=u.sim.last_frame.ranges)
        return tracker.accept("f", "d0", step, 0.0, bounds).obs

    got = bus_step(0, obs, info)
    for k, a in enumerate((0, 2, 4, 6, 3), start=1):
        for key in ("density", "closeness", "state", "topdown"):
            np.testing.assert_array_equal(got[key], obs[key], err_msg=key)
        np.testing.assert_array_equal(got["mask"], info["action_mask"])
        tracker.sent(("f", "d0"), Cmd(t=0.0, seq=k, action=a, step=k), 0.0)
        obs, r, term, trunc, info = env.step(a)
        got = bus_step(k, obs, info, r, term or trunc)
    env.close()


def test_eval_cli_prints_json_last(tmp_path, capsys):
    import torch

    from aerotwin.trainer.checkpoint import save_policy
    from aerotwin.trainer.dqn import DQN
    from aerotwin.trainer.dqn_params import DQNParams

    torch.manual_seed(0)
    save_policy(DQN((16, 8), 4, 7, DQNParams()), tmp_path / "p.pt", {})
    rc = eval_main(["--env", register_toy_env(), "--policy", "random", "--policy", str(tmp_path / "p.pt"), "--city-seeds", "1-3",
                    "--episodes", "6", "--json"])
    assert rc == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    res = json.loads(last)
    assert set(res) == {"random", str(tmp_path / "p.pt")}
    for r in res.values():
        assert r["ci95"][0] <= r["mean_reward"] <= r["ci95"][1] and r["episodes"] == 6


def test_eval_logs_each_collision_with_the_sims_truth():
    """One record per episode that ended in a collision, with where the sim stopped the drone."""
    pytest.importorskip("pybullet")
    import aerotwin.sim  # noqa: F401
    from aerotwin.core.env_id import ENV_ID
    from aerotwin.trainer.evaluate import evaluate

    rows: list = []
    res = evaluate(["random"], [1000, 1001], 4, ENV_ID, {"max_steps": 60}, seed=0, collisions=rows)["random"]
    assert len(rows) == round(res["collision_rate"] * 4) > 0
    for r in rows:
        assert r["action"] in range(6) and len(r["mask"]) == 7 and r["step"] <= 60
        moved = np.asarray(r["stop"]) - np.asarray(r["position"])
        assert np.linalg.norm(moved) <= 2.0 + 1e-6  # stopped at or before one C_step
        assert {"swept_top_seen", "swept_known_free", "surface_below", "hit", "points_within_1m_of_contact"} <= set(r)


def test_the_shielded_frontier_explorer_only_makes_moves_the_mask_allows():
    """``frontier-shield`` plans its first move among the ones the env's mask allows: over two cities' episodes
    every action it picks is allowed (so the env's shield never replaces one), and it still explores."""
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("pybullet")
    import aerotwin.sim  # noqa: F401
    from aerotwin.trainer.evaluate import make_policy

    pol = make_policy("frontier-shield", 7, 0)
    moves = 0
    for city in (1000, 1003):  # cities where the plain frontier explorer picks masked moves (37 and 146 of 150)
        env = gym.make("aerotwin/DroneLidar-v0", city_seed=city, max_steps=80, **pol.env_kwargs)
        obs, info = env.reset(seed=city)
        pol.reset(env)
        for _ in range(80):
            a = pol.act(obs, env, info)
            assert info["action_mask"][a], (city, a, info["action_mask"])
            moves += a != 6
            obs, r, term, trunc, info = env.step(a)
            assert not info["shielded"]
            if term or trunc:
                break
        env.close()
    assert moves > 30, moves


@pytest.mark.parametrize("name", ["dqn.pt", "dqn_lock.pt"])
def test_committed_checkpoints_load_small_and_act(name):
    """The default checkpoint (seven actions, the explorer observation) and the named 5-action one."""
    from pathlib import Path

    import torch

    from conftest import REPO
    from aerotwin.trainer.policy import DQNPolicy

    path = Path(REPO) / "services/trainer/checkpoints" / name
    assert path.stat().st_size <= 5e6
    obj = torch.load(path, weights_only=True)  # plain tensors and numbers: no code runs on load
    meta, spec = obj["meta"], obj["net_spec"]
    assert len(meta["area_bounds"]) == 6 and meta["global_step"] > 0
    assert meta["n_actions"] == (7 if name == "dqn.pt" else 5)
    pol = DQNPolicy.load(path, epsilon=0.0)
    n, m = meta["map_shape"]
    obs = {"density": np.zeros(n * m, np.float32), "closeness": np.ones(n * m, np.float32),
           "state": np.zeros(spec["state_dim"], np.float32)}
    if spec.get("topdown_shape"):
        obs["topdown"] = np.zeros(spec["topdown_shape"], np.uint8)
    assert 0 <= pol.act(obs) < meta["n_actions"]
    if pol.masked:  # a mask that allows only hover gets hover
        only_hover = np.zeros(meta["n_actions"], bool)
        only_hover[-1] = True
        assert pol.act(dict(obs, mask=only_hover)) == meta["n_actions"] - 1


def test_help_is_fast_to_import():
    import subprocess
    import sys

    from conftest import REPO

    out = subprocess.run([sys.executable, "-c", "import sys; import aerotwin.trainer.__main__ as m; "
                          "m.main(['--help'])" ], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert "--deploy" in out.stdout and "--fleets" in out.stdout
    out = subprocess.run([sys.executable, "-c", "import aerotwin.trainer.__main__, aerotwin.trainer.evaluate, sys; "
                          "print('torch' in sys.modules)"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False"  # torch is imported only when something runs
