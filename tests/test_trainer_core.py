"""Trainer core: TD target by hand, replay ring wrap-around and sampling, exact checkpoint resume,
and a tiny real learning run against the random walk (oracle: the random walk on the same env)."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from conftest import assert_same_weights

from aerotwin.trainer.checkpoint import atomic_torch_save, load_policy, load_state, save_policy, save_state
from aerotwin.trainer.dqn import DQN, td_target
from aerotwin.trainer.learner import StepInput, make_learner
from aerotwin.trainer.dqn_params import DQNParams
from aerotwin.trainer.replay import ReplayBuffer, dequantise, quantise
from support.doubles import ToyExploreEnv

torch.set_num_threads(1)  # small networks on a shared 2-core machine: threads only contend


# ---------------------------------------------------------------- TD target

def test_td_target_dqn_hand_computed():
    r = torch.tensor([1.0, 2.0, -1.0])
    done = torch.tensor([0.0, 1.0, 0.0])
    next_q = torch.tensor([[1.0, 3.0], [5.0, 2.0], [0.0, -2.0]])
    # y = r + γ (1 - done) max_a Q'(s', a): 1 + 0.9·3, 2 (terminal), −1 + 0.9·0
    assert torch.allclose(td_target(r, done, 0.9, next_q), torch.tensor([3.7, 2.0, -1.0]))


def test_td_target_double_dqn_hand_computed():
    r = torch.tensor([1.0, 2.0, -1.0])
    done = torch.tensor([0.0, 1.0, 0.0])
    next_q_target = torch.tensor([[1.0, 3.0], [5.0, 2.0], [0.0, -2.0]])
    next_q_online = torch.tensor([[2.0, 1.0], [0.0, 1.0], [-1.0, 4.0]])  # argmax: 0, 1, 1
    # y = r + γ (1 - done) Q'(s', argmax_a Q(s', a)): 1 + 0.9·1, 2, −1 + 0.9·(−2)
    y = td_target(r, done, 0.9, next_q_target, next_q_online)
    assert torch.allclose(y, torch.tensor([1.9, 2.0, -2.8]))


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_update_fits_terminal_rewards_and_clips_gradients():
    """On terminal transitions the TD target is the (scaled) reward itself: repeated updates on one
    batch must drive Q(s, a) there; a huge reward must not blow the weights up (gradient clipping)."""
    torch.manual_seed(0)
    p = DQNParams(learning_rate=3e-3, reward_scale=0.5, max_grad_norm=1.0)
    dqn = DQN((8, 4), 4, 3, p)
    rng = np.random.default_rng(0)
    obs = {"density": rng.random((4, 8, 4), dtype=np.float32), "closeness": rng.random((4, 8, 4), dtype=np.float32),
           "state": rng.uniform(-1, 1, (4, 4)).astype(np.float32)}
    batch = {"obs": obs, "next_obs": obs, "action": np.array([0, 1, 2, 0]), "reward": np.array([2.0, -4.0, 6.0, 2.0]),
             "done": np.ones(4, np.float32)}
    for _ in range(300):
        dqn.update(batch)
    from aerotwin.trainer.dqn import to_tensors

    q = dqn.q(*to_tensors(obs)).detach().numpy()
    np.testing.assert_allclose(q[[0, 1, 2, 3], [0, 1, 2, 0]], [1.0, -2.0, 3.0, 1.0], atol=0.05)
    before = [t.detach().clone() for t in dqn.q.parameters()]
    big = dict(batch, reward=np.full(4, 1e9))
    dqn.update(big)  # Adam's step is bounded by lr anyway; check the clipped gradient norm directly
    norm = torch.sqrt(sum((t.grad ** 2).sum() for t in dqn.q.parameters() if t.grad is not None))
    assert norm <= p.max_grad_norm + 1e-4
    assert all(torch.isfinite(t).all() for t in dqn.q.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, dqn.q.parameters()))


def test_hard_target_update_copies_weights():
    torch.manual_seed(1)
    dqn = DQN((8, 4), 4, 3, DQNParams())
    with torch.no_grad():
        for t in dqn.q.parameters():
            t.add_(1.0)
    assert not all(torch.equal(a, b) for a, b in zip(dqn.q.parameters(), dqn.q_target.parameters()))
    dqn.sync_target()
    assert all(torch.equal(a, b) for a, b in zip(dqn.q.parameters(), dqn.q_target.parameters()))


# ---------------------------------------------------------------- replay

def _obs(stream: int, t: int, shape=(4, 3)):
    """An observation that names itself: state = (stream, t, ..); maps from a seeded generator."""
    rng = np.random.default_rng(1000 * stream + t)
    return {"density": rng.random(shape, dtype=np.float32), "closeness": rng.random(shape, dtype=np.float32),
            "state": np.array([stream, t, 0.5, 0.0], np.float32)}


def test_quantisation_error_bound():
    x = np.linspace(0, 1, 10001, dtype=np.float32)
    assert np.abs(dequantise(quantise(x)) - x).max() <= 1 / 510 + 1e-7
    assert quantise(np.array([-0.5, 1.5])).tolist() == [0, 255]


def test_replay_wraps_around_and_samples_only_stored_transitions():
    buf = ReplayBuffer(capacity=5, map_shape=(4, 3), state_dim=4)
    buf.start("a", _obs(0, 0))
    for t in range(1, 13):  # 12 transitions into a ring of 5
        buf.add("a", action=t % 7, reward=float(t), next_obs=_obs(0, t), done=False)
    assert len(buf) == 5 and buf.written == 12
    b = buf.sample(200, np.random.default_rng(0))
    rewards = b["reward"]
    assert set(rewards.tolist()) == {8.0, 9.0, 10.0, 11.0, 12.0}  # the oldest 7 were overwritten
    for k in range(200):
        t = int(rewards[k])
        assert b["obs"]["state"][k, 1] == t - 1 and b["next_obs"]["state"][k, 1] == t  # s, s' of step t
        assert b["action"][k] == t % 7
        np.testing.assert_allclose(dequantise(b["next_obs"]["density"][k]), _obs(0, t)["density"], atol=1 / 510 + 1e-7)
        np.testing.assert_allclose(dequantise(b["obs"]["closeness"][k]), _obs(0, t - 1)["closeness"],
                                   atol=1 / 510 + 1e-7)


def test_replay_interleaved_streams_store_each_observation_once():
    buf = ReplayBuffer(capacity=100, map_shape=(4, 3), state_dim=4)
    for s in (1, 2, 3):
        buf.start(s, _obs(s, 0))
    for t in range(1, 11):
        for s in (3, 1, 2) if t % 2 else (1, 2, 3):
            buf.add(s, action=s, reward=100 * s + t, next_obs=_obs(s, t), done=(t == 10))
    assert buf.written == 30 and buf.obs_written == 33  # 3 first observations + one per transition
    b = buf.sample(300, np.random.default_rng(1))
    s_ = b["obs"]["state"][:, 0]
    t_ = b["obs"]["state"][:, 1]
    assert np.array_equal(b["next_obs"]["state"][:, 0], s_)  # never mixes streams
    assert np.array_equal(b["next_obs"]["state"][:, 1], t_ + 1)
    assert np.array_equal(b["reward"], 100 * s_ + t_ + 1)
    assert np.array_equal(b["done"], (t_ + 1 == 10).astype(np.float32))


def test_replay_never_samples_a_transition_whose_observation_was_overwritten():
    # many one-step episodes: 2 observations per transition, so the observation ring (6) runs out first
    buf = ReplayBuffer(capacity=5, map_shape=(4, 3), state_dim=4, obs_capacity=6)
    for t in range(20):
        buf.start("a", _obs(0, 2 * t))
        buf.add("a", action=0, reward=float(t), next_obs=_obs(0, 2 * t + 1), done=True)
    b = buf.sample(300, np.random.default_rng(2))
    assert set(b["reward"].tolist()) == {17.0, 18.0, 19.0}  # the 3 whose s is still in the ring
    assert np.array_equal(b["obs"]["state"][:, 1], 2 * b["reward"])
    assert len(buf) == 3


def test_million_transition_buffer_is_bounded():
    psutil = pytest.importorskip("psutil")
    proc = psutil.Process()
    rss0 = proc.memory_info().rss
    buf = ReplayBuffer(capacity=1_000_000, map_shape=(32, 16), state_dim=4)
    per = buf.bytes_per_transition()
    # two uint8 maps + 4 float32 per observation (ring ~6 % larger), plus the transition record
    assert per <= 1.07 * (2 * 32 * 16 + 4 * 4) + 8 + 8 + 1 + 4 + 1
    buf.start(0, _obs(0, 0, (32, 16)))
    for t in range(1, 1001):
        buf.add(0, 1, 1.0, _obs(0, t, (32, 16)), False)
    grown = proc.memory_info().rss - rss0
    assert grown < 200e6, f"RSS grew {grown / 1e6:.0f} MB for 1000 of 10^6 transitions"


# ---------------------------------------------------------------- learner + checkpoints

def _drive(learner, env, obs, steps: int, log: list, pending=None):
    """Feed env steps through Learner.observe (the one code path), single stream; ``obs`` None starts afresh."""
    if obs is None:
        obs, _ = env.reset(seed=0)
    for _ in range(steps):
        if pending is None:
            pending = learner.observe([StepInput(0, obs, first=True)])
        a = pending[0]
        obs, r, term, trunc, info = env.step(a)
        log.append(a)
        pending = learner.observe([StepInput(0, obs, r, term, trunc, new_points=info["new_points"])])
        if pending[0] is None:
            obs, _ = env.reset()
            pending = None
    return obs, pending


def _params():
    return DQNParams(buffer_size=2000, learning_starts=50, batch_size=16, train_freq=2, target_update_interval=40,
                     total_steps=400, learning_rate=1e-3)


def test_checkpoint_resume_is_exact(tmp_path):
    env = ToyExploreEnv(city_seed=3, max_steps=30)
    a = make_learner((16, 8), 4, 7, _params(), seed=5)
    obs, pending = _drive(a, env, None, 150, [])
    save_state(a, tmp_path / "state.pt")
    env_b = copy.deepcopy(env)
    b = make_learner((16, 8), 4, 7, _params(), seed=99)  # different seed: everything must come from the file
    load_state(b, tmp_path / "state.pt")
    log_a, log_b = [], []
    # both continue from the same env state with the same pending action
    obs_a = obs
    _drive_cont(a, env, obs_a, 150, log_a)
    _drive_cont(b, env_b, obs_a, 150, log_b)
    assert log_a == log_b
    assert a.global_step == b.global_step and a.dqn.updates == b.dqn.updates
    assert_same_weights(a.dqn, b.dqn)
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    assert np.array_equal(a.buffer.maps, b.buffer.maps) and np.array_equal(a.buffer.rewards, b.buffer.rewards)
    assert a.epsilon == b.epsilon and [e.reward for e in a.episodes] == [e.reward for e in b.episodes]


def test_checkpoint_buffer_travels_as_tensors_and_old_numpy_checkpoints_still_load(tmp_path):
    env = ToyExploreEnv(city_seed=4, max_steps=30)
    a = make_learner((16, 8), 4, 7, _params(), seed=6)
    _drive(a, env, None, 120, [])
    save_state(a, tmp_path / "state.pt")
    raw = torch.load(tmp_path / "state.pt", weights_only=False)["buffer"]
    no = min(a.buffer.obs_written, a.buffer.obs_capacity)
    assert isinstance(raw["maps"], torch.Tensor) and np.array_equal(raw["maps"].numpy(), a.buffer.maps[:no])
    # the form written before tensors: numpy copies of the same arrays, pickled
    old = a.state_dict()
    old["buffer"] = {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in old["buffer"].items()}
    old["extra"] = {}
    torch.save(old, tmp_path / "old.pt")
    for name in ("state.pt", "old.pt"):
        b = make_learner((16, 8), 4, 7, _params(), seed=99)
        load_state(b, tmp_path / name)
        for field in ("maps", "states", "s_seq", "next_seq", "actions", "rewards", "dones", "nsteps"):
            assert np.array_equal(getattr(a.buffer, field), getattr(b.buffer, field)), (name, field)
        assert b.buffer.last == a.buffer.last and b.buffer.written == a.buffer.written


def _drive_cont(learner, env, obs, steps, log):
    """Go on from a (resumed) learner's pending actions, or from a new episode if it has none."""
    pending = dict(learner.pending) if learner.pending else None
    if pending is None:
        obs, _ = env.reset()
    _drive(learner, env, obs, steps, log, pending)


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "x.pt"
    atomic_torch_save({"v": 1}, path)

    def broken(obj, f, *a, **k):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(OSError):
        atomic_torch_save({"v": 2}, path)
    monkeypatch.undo()
    assert torch.load(path)["v"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["x.pt"]  # no temporary left behind


def test_policy_file_round_trip(tmp_path):
    torch.manual_seed(0)
    dqn = DQN((16, 8), 4, 7, DQNParams())
    save_policy(dqn, tmp_path / "p.pt", {"area_bounds": [0, 0, 0, 1, 1, 1]})
    obj = torch.load(tmp_path / "p.pt", weights_only=True)  # loads without unpickling code
    assert obj["meta"]["area_bounds"] == [0, 0, 0, 1, 1, 1]
    net, meta = load_policy(tmp_path / "p.pt")
    x = (torch.rand(3, 2, 16, 8), torch.rand(3, 4))
    assert torch.equal(net(*x), dqn.q(*x))


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_learner_beats_random_walk_on_toy_env():
    """A tiny real run through the vector-env path; oracle: the random walk on the same env."""
    import gymnasium as gym

    from aerotwin.trainer.learner import run_vector_env
    from aerotwin.trainer.train import random_walk_rollout

    p = DQNParams(buffer_size=10000, learning_starts=300, total_steps=2500, target_update_interval=250,
                  learning_rate=5e-4, eps_fraction=0.5)
    envs = gym.vector.SyncVectorEnv([lambda i=i: ToyExploreEnv(city_seed=i) for i in range(2)])
    L = make_learner((16, 8), 4, 7, p, seed=0)
    run_vector_env(L, envs, p.total_steps, seed=0)
    rw = random_walk_rollout(envs, 1500, seed=1)
    dqn_mean = np.mean([e.reward for e in L.episodes[-30:]])
    assert dqn_mean > 2 * np.mean(rw["episode_rewards"]), (dqn_mean, np.mean(rw["episode_rewards"]))


class _MaskedToy(ToyExploreEnv):
    """The toy env with ``info["action_mask"]``: a move into a block (a collision) is masked."""

    def _mask(self) -> np.ndarray:
        from support.doubles import _MOVES

        ok = np.ones(7, bool)
        for a, d in enumerate(_MOVES[:6]):
            x, y, z = self.pos + d
            ok[a] = 0 <= x < self.size and 0 <= y < self.size and 0 <= z <= 2 and not self.blocks[x, y]
        return ok

    def reset(self, **kw):
        obs, info = super().reset(**kw)
        info["action_mask"] = self._mask()
        return obs, info

    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        info["action_mask"] = self._mask()
        return obs, r, term, trunc, info


class _Corridor(gym.Env):
    """A corridor of ``length`` cells whose optimum is known: +x every step from any start (the goal at the far end
    pays 1, every step costs 0.1). Only +x, -x and hover are allowed (the rest masked; -x masked at the near end).
    The maps carry the position as a one-hot column, so the learner's convolutional path sees it too."""

    def __init__(self, length: int = 6, n: int = 16, m: int = 8, max_steps: int = 30):
        self.length, self.n, self.m, self.max_steps = length, n, m, max_steps
        self.observation_space = spaces.Dict({
            "density": spaces.Box(0.0, 1.0, (n, m), np.float32),
            "closeness": spaces.Box(0.0, 1.0, (n, m), np.float32),
            "state": spaces.Box(-1.0, 1.0, (4,), np.float32)})
        self.action_space = spaces.Discrete(7)

    def _obs(self) -> dict:
        d = np.zeros((self.n, self.m), np.float32)
        d[self.x, :] = 1.0
        state = np.array([self.x / (self.length - 1) * 2 - 1, 0, 0, 0], np.float32)
        return {"density": d, "closeness": 1.0 - d, "state": state}

    def _mask(self) -> np.ndarray:
        ok = np.zeros(7, bool)
        ok[[0, 6]] = True
        ok[1] = self.x > 0
        return ok

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = int(self.np_random.integers(self.length - 1)), 0
        return self._obs(), {"action_mask": self._mask()}

    def step(self, action):
        self.t += 1
        self.x = int(np.clip(self.x + {0: 1, 1: -1}.get(int(action), 0), 0, self.length - 1))
        goal = self.x == self.length - 1
        return (self._obs(), (1.0 if goal else 0.0) - 0.1, goal, self.t >= self.max_steps and not goal,
                {"action_mask": self._mask()})


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_short_training_run_finds_the_known_optimum(seed):
    """The kept Rainbow parts together (3-step returns, dueling, double DQN, masked acting and targets) on a problem
    whose optimal policy is known: after a short run the greedy, masked policy moves +x from every start, for each
    of three seeds (no seed chosen: the problem is learned with a margin, not by luck); a masked learner never
    stores a masked action."""
    from aerotwin.trainer.learner import run_vector_env

    p = DQNParams(buffer_size=10000, learning_starts=200, total_steps=2000, target_update_interval=100,
                  learning_rate=5e-4, eps_fraction=0.4, n_step=3, dueling=True, double_dqn=True)
    envs = gym.vector.SyncVectorEnv([lambda: _Corridor() for _ in range(2)])
    L = make_learner((16, 8), 4, 7, p, seed=seed, mask=True)
    run_vector_env(L, envs, p.total_steps, seed=seed)
    env = _Corridor()
    env.reset(seed=0)
    obs = []
    for x in range(env.length - 1):
        env.x = x
        obs.append({**env._obs(), "mask": env._mask()})
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    assert L.dqn.greedy(batch).tolist() == [0] * (env.length - 1), seed  # the optimum: +x from every start
    n = min(L.buffer.written, L.buffer.capacity)
    b = L.buffer
    allowed = b.masks[b.s_seq[:n] % b.obs_capacity, b.actions[:n]]
    assert allowed.all()  # every stored action was allowed in the state it was taken in
    assert set(np.unique(b.nsteps[:n])) <= {1, 2, 3} and (b.nsteps[:n] == 3).mean() > 0.5
