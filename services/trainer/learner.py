"""The learner: one code path that turns environment steps into replay transitions, ε-greedy
actions and gradient steps, whatever produced the steps — in-process vectorised gymnasium
environments (:func:`run_vector_env`) or lock-step sims over the bus (``node.py``).

Every source hands :meth:`Learner.observe` a list of :class:`StepInput` (one per stream that moved)
and gets back the next action of each stream (``None``: the episode ended, reset it).

Order within one call, the same for every source: store the transitions (each counts one env step
and may make a gradient step or a target copy due: ``train_freq``, ``gradient_steps``,
``target_update_interval`` count env steps), choose the actions with the network as it is, then run
the due gradient steps and copies in the order they fell due (:meth:`Learner.learn`). A source that
can use the time passes ``defer=True`` and calls :meth:`Learner.learn` itself once the actions are
out: the bus trainer sends its cmds first, so the sims step while it learns; the learner's state
after the call is the same either way.

``Learner.pipelined`` (``--learner-thread``): :meth:`Learner.learn` draws the due batches at once (the same
draws, in the same order, from the buffer as it is then) and leaves the gradient steps to a second thread,
so the next steps are collected — in-process envs stepped, bus messages decoded and observed — while the
network learns; one round of gradient steps is in flight at most (the next ``learn`` and every checkpoint wait
for it). The one difference: an action may be chosen before the last round's gradient steps are in the
network. With the same transitions the network ends bit-identical (a test holds it to inline learning).
"""

from __future__ import annotations

import logging
import math
import time
from array import array
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Hashable

import numpy as np
import torch

from .dqn import DQN
from .dqn_params import DQNParams
from .replay import ReplayBuffer

log = logging.getLogger(__name__)


@dataclass
class StepInput:
    """One step of one stream. ``first``: ``obs`` opens an episode (reward and flags are ignored)."""

    stream: Hashable
    obs: dict
    reward: float = 0.0
    terminated: bool = False
    truncated: bool = False
    first: bool = False
    new_points: int = 0
    guide: int | None = None  # a guide policy's action for this observation (guided exploration), if any


@dataclass
class Episode:
    stream: Hashable
    reward: float
    length: int
    new_points: int
    global_step: int


class Learner:
    def __init__(self, dqn: DQN, buffer: ReplayBuffer, params: DQNParams, rng: np.random.Generator):
        self.dqn, self.buffer, self.params, self.rng = dqn, buffer, params, rng
        self.global_step = 0
        self.episodes: list[Episode] = []
        # every step's reward in order (Figure 10): 8 bytes a step (a list of floats took 32)
        self.step_rewards = array("d")
        self.pending: dict[Hashable, int] = {}  # stream → the action it is executing
        self.running: dict[Hashable, list] = {}  # stream → [reward, length, new_points] of its episode
        self.last_loss: float | None = None
        self.last_q: float | None = None
        self.on_episode: list[Callable[[Episode], None]] = []
        self.guide_fraction = 0.0  # share of exploratory actions taken from a guide policy (0: plain ε-greedy)
        self.windows: dict[Hashable, list] = {}  # stream → its last < n steps [s_seq, action, reward] (n-step returns)
        self.due: list[str] = []  # "update" / "sync" that fell due in observe(), run by learn() in this order
        self.pipelined = False  # gradient steps on a learner thread (module docstring)
        self._pool: ThreadPoolExecutor | None = None
        self._inflight: Future | None = None

    @property
    def epsilon(self) -> float:
        return 1.0 if self.global_step < self.params.learning_starts else self.params.epsilon(self.global_step)

    def recent_reward(self, k: int = 20) -> float | None:
        if not self.episodes:
            return None
        return float(np.mean([e.reward for e in self.episodes[-k:]]))

    # -- the one code path
    def observe(self, steps: list[StepInput], defer: bool = False) -> dict[Hashable, int | None]:
        """Store the steps, choose the next actions, then run the gradient steps that fell due
        (``defer``: leave them to the caller's :meth:`learn`)."""
        out = self._observe(steps)
        if not defer:
            self.learn()
        return out

    def learn(self) -> int:
        """Run the gradient steps and target copies that fell due, in order; returns the gradient steps made
        (``pipelined``: handed to the learner thread, their batches drawn now)."""
        p = self.params
        due, self.due = self.due, []
        jobs = []
        for what in due:
            if what == "update":
                jobs += [self.buffer.sample(p.batch_size, self.rng) for _ in range(p.gradient_steps)]
            else:
                jobs.append(None)  # a target copy, in its place
        if not jobs:
            return 0
        if not self.pipelined:
            self._run(jobs)
        else:
            self.wait()  # one round in flight at most
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="learner")
            self._inflight = self._pool.submit(self._run, jobs)
        return sum(j is not None for j in jobs)

    def _run(self, jobs: list) -> None:
        for batch in jobs:
            if batch is None:
                self.dqn.sync_target()
            else:
                stats = self.dqn.update(batch)
                self.last_loss, self.last_q = stats.loss, stats.q_mean

    def wait(self) -> None:
        """The learner thread's gradient steps in flight, done (a no-op unless ``pipelined``); re-raises its error."""
        f, self._inflight = self._inflight, None
        if f is not None:
            f.result()

    def _observe(self, steps: list[StepInput]) -> dict[Hashable, int | None]:
        need_action: list[StepInput] = []
        out: dict[Hashable, int | None] = {}
        for s in steps:
            if s.first or s.stream not in self.pending:
                self.pending.pop(s.stream, None)
                if not s.first:  # a stream we never sent an action to (joined mid-episode): start here
                    log.info("stream %s: no pending action, its step opens a new history", s.stream)
                self.buffer.start(s.stream, s.obs)
                self.windows[s.stream] = []
                self.running[s.stream] = [0.0, 0, 0]
            else:
                action = self.pending.pop(s.stream)
                reward = float(s.reward)
                self._store(s.stream, action, reward, s.obs, bool(s.terminated), bool(s.terminated or s.truncated))
                run = self.running.setdefault(s.stream, [0.0, 0, 0])
                run[0] += reward
                run[1] += 1
                run[2] += int(s.new_points)
                self.step_rewards.append(reward)
                self.global_step += 1
                self._learn_if_due()
                if s.terminated or s.truncated:
                    self._end_episode(s.stream)
                    out[s.stream] = None
                    continue
            need_action.append(s)
        if need_action:
            keys = need_action[0].obs.keys()
            obs = {k: np.stack([np.asarray(s.obs[k]) for s in need_action]) for k in keys}
            actions = self._explore(obs, need_action)
            for s, a in zip(need_action, actions):
                self.pending[s.stream] = int(a)
                out[s.stream] = int(a)
        return out

    def _store(self, stream: Hashable, action: int, reward: float, next_obs: dict, terminated: bool,
               ended: bool) -> None:
        """n-step returns (Sutton 1988; Hessel 2018): the transition from s_t is stored once s_{t+n} is
        known, with Σ_{i<n} γ^i r_{t+i}; at an episode's end the last < n steps are stored with what is
        left (k < n steps, bootstrapping from the last observation unless the episode terminated)."""
        s_seq = self.buffer.last[stream]
        s2 = self.buffer.store(next_obs)
        self.buffer.last[stream] = s2
        win = self.windows.setdefault(stream, [])
        win.append([s_seq, action, reward])
        n, g = max(1, self.params.n_step), self.params.gamma

        def emit(i: int) -> None:
            ret = sum(g ** j * win[i + j][2] for j in range(len(win) - i))
            self.buffer.add_transition(win[i][0], win[i][1], ret, s2, terminated, len(win) - i)

        if ended:
            for i in range(len(win)):
                emit(i)
            win.clear()
        elif len(win) >= n:
            emit(0)
            win.pop(0)

    def _explore(self, obs: dict, steps: list[StepInput]) -> np.ndarray:
        """ε-greedy; an exploratory action is the guide's (when the step has one) with probability
        ``guide_fraction``, else uniform. Q-learning is off-policy: the guide changes which data is
        collected, not what is learned."""
        from .dqn import random_allowed

        greedy = self.dqn.greedy(obs)
        n = len(greedy)
        explore = self.rng.random(n) < self.epsilon
        random = random_allowed(obs.get("mask"), n, self.dqn.n_actions, self.rng)
        if self.guide_fraction > 0:
            guided = self.rng.random(n) < self.guide_fraction
            for i, s in enumerate(steps):
                if guided[i] and s.guide is not None:
                    random[i] = int(s.guide)
        return np.where(explore, random, greedy).astype(np.int64)

    def drop_stream(self, stream: Hashable) -> None:
        """A stream stopped answering: forget its pending action and partial episode (transitions
        already stored stay)."""
        self.pending.pop(stream, None)
        self.running.pop(stream, None)
        self.windows.pop(stream, None)
        self.buffer.end(stream)

    def _learn_if_due(self) -> None:
        """After env step ``global_step``: a gradient step is due every ``train_freq`` steps past
        ``learning_starts`` (once the buffer holds a batch), a target copy every ``target_update_interval``."""
        p = self.params
        if self.global_step <= p.learning_starts or len(self.buffer) < p.batch_size:
            return
        if self.global_step % p.train_freq == 0:
            self.due.append("update")
        if self.global_step % p.target_update_interval == 0:
            self.due.append("sync")

    def _end_episode(self, stream: Hashable) -> None:
        r, n, pts = self.running.pop(stream, [0.0, 0, 0])
        ep = Episode(stream, r, n, pts, self.global_step)
        self.episodes.append(ep)
        for fn in self.on_episode:
            fn(ep)

    # -- exact resume
    def state_dict(self) -> dict:
        self.wait()
        return {"global_step": self.global_step, "episodes": [vars(e) for e in self.episodes],
                "step_rewards": np.asarray(self.step_rewards, dtype=np.float64), "pending": dict(self.pending),
                "running": {k: list(v) for k, v in self.running.items()}, "last_loss": self.last_loss,
                "windows": {k: [list(w) for w in v] for k, v in self.windows.items()}, "due": list(self.due),
                "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "q": self.dqn.q.state_dict(), "q_target": self.dqn.q_target.state_dict(),
                "optimizer": self.dqn.optimizer.state_dict(), "updates": self.dqn.updates,
                "net_spec": self.dqn.q.spec(), "params": vars(self.params).copy(),
                "buffer": self.buffer.state_dict()}

    def load_state_dict(self, sd: dict) -> None:
        self.wait()
        self.global_step = int(sd["global_step"])
        self.episodes = [Episode(**e) for e in sd["episodes"]]
        self.step_rewards = array("d", np.asarray(sd["step_rewards"], dtype=np.float64).tobytes())
        self.pending, self.running = dict(sd["pending"]), {k: list(v) for k, v in sd["running"].items()}
        self.last_loss = sd["last_loss"]
        self.windows = {k: [list(w) for w in v] for k, v in sd.get("windows", {}).items()}
        self.due = list(sd.get("due", []))
        self.rng.bit_generator.state = sd["rng"]
        torch.set_rng_state(sd["torch_rng"])
        self.dqn.q.load_state_dict(sd["q"])
        self.dqn.q_target.load_state_dict(sd["q_target"])
        self.dqn.optimizer.load_state_dict(sd["optimizer"])
        self.dqn.updates = int(sd["updates"])
        self.buffer = ReplayBuffer.from_state_dict(sd["buffer"])


def make_learner(map_shape: tuple[int, int], state_dim: int, n_actions: int, params: DQNParams, seed: int,
                 device: str = "cpu", topdown_shape: tuple | None = None, mask: bool = False) -> Learner:
    """Seed once (torch for the network's initialisation, numpy for everything drawn later)."""
    torch.set_num_threads(1)  # a small network: more threads only contend (measured 12× slower with 2 on 2 cores)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    dqn = DQN(map_shape, state_dim, n_actions, params, device, topdown_shape)
    buf = ReplayBuffer(params.buffer_size, map_shape, state_dim, topdown_shape=topdown_shape,
                       mask_dim=n_actions if mask else 0)
    return Learner(dqn, buf, params, rng)


def _guide(info: dict, i: int) -> int | None:
    g, has = info.get("guide_action"), info.get("_guide_action")
    if g is None or (has is not None and not has[i]):
        return None
    return int(g[i])


def _unbatch(obs: dict, i: int, info: dict | None = None) -> dict:
    """One env's observation; with the env's ``info["action_mask"]`` under the key ``mask``."""
    o = {k: np.asarray(v[i]) for k, v in obs.items()}
    if info is not None and "action_mask" in info:
        o["mask"] = np.asarray(info["action_mask"][i], bool)
    return o


class Progress:
    """A tqdm bar with steps/s, the recent episode reward and ε (a null object when off)."""

    def __init__(self, total: int, enabled: bool, initial: int = 0):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)
        self.last = initial

    def update(self, learner: Learner) -> None:
        if self.bar is None:
            return
        self.bar.update(learner.global_step - self.last)
        self.last = learner.global_step
        r = learner.recent_reward()
        self.bar.set_postfix(ep_reward="-" if r is None else f"{r:.1f}", eps=f"{learner.epsilon:.3f}",
                             loss="-" if learner.last_loss is None else f"{learner.last_loss:.3g}", refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_vector_env(learner: Learner, envs, total_steps: int, seed: int,
                   on_tick: Callable[[Learner], None] | None = None, progress: bool = False,
                   should_stop: Callable[[], bool] | None = None) -> None:
    """Train on a gymnasium vector env (1.x next-step autoreset: after a done, the next ``step``
    returns the reset observation and ignores its action) until ``learner.global_step`` reaches
    ``total_steps``. ``on_tick`` runs after every vector step (checkpoints, metrics)."""
    n = envs.num_envs
    obs, info = envs.reset(seed=seed)
    steps = [StepInput(stream=i, obs=_unbatch(obs, i, info), first=True, guide=_guide(info, i)) for i in range(n)]
    bar = Progress(total_steps, progress, learner.global_step)
    t0, s0 = time.monotonic(), learner.global_step
    try:
        while learner.global_step < total_steps and not (should_stop is not None and should_stop()):
            acts = learner.observe(steps)
            actions = np.array([acts.get(i) if acts.get(i) is not None else 0 for i in range(n)], dtype=np.int64)
            restarting = {i for i in range(n) if acts.get(i) is None}
            obs, rew, term, trunc, info = envs.step(actions)
            newp = info.get("new_points", np.zeros(n, dtype=np.int64))
            steps = []
            for i in range(n):
                o = _unbatch(obs, i, info)
                if i in restarting:  # this step was the autoreset: o opens the next episode
                    steps.append(StepInput(stream=i, obs=o, first=True, guide=_guide(info, i)))
                else:
                    r = float(rew[i])
                    if not math.isfinite(r):
                        log.warning("env %d returned a non-finite reward %r; the step is recorded as 0", i, r)
                        r = 0.0
                    steps.append(StepInput(stream=i, obs=o, reward=r, terminated=bool(term[i]),
                                           truncated=bool(trunc[i]), new_points=int(np.asarray(newp)[i]),
                                           guide=_guide(info, i)))
            if on_tick is not None:
                on_tick(learner)
            bar.update(learner)
    finally:
        bar.close()
    dt = time.monotonic() - t0
    log.info("in-process training: %d steps in %.1f s (%.1f steps/s), %d episodes", learner.global_step - s0, dt,
             (learner.global_step - s0) / max(dt, 1e-9), len(learner.episodes))
