"""Trainer benchmark: the trainer's own bus protocol against in-process vectorised envs; learner
updates/s against Stable-Baselines3's DQN gradient steps on the same batch size; replay bytes per
transition.

The protocol figure is NOT the bus loop: its peer is ``tests/support/doubles.py``'s ``LockstepPeer``,
a test double (the gym env run inside this benchmark, answering the trainer's cmds with Step messages
through a zenoh router), so no sim or processor service is on the path. It measures what the trainer's
side of the protocol costs (``trainer_protocol_vs_inprocess_ratio``). The real loop — router, N
``aerotwin sim`` processes, the processor and the trainer — is ``bench/loop.py``
(``real_bus_vs_inprocess_2``).

    .venv/bin/python bench/train.py [--env aerotwin-test/Toy-v0|aerotwin/DroneLidar-v0] [--steps K]

The committed network's gradient step (``committed_gradient_step_ms``: services/trainer/checkpoints/dqn.pt's
spec and recipe, batch 64, real env observations) is timed step by step against a CleanRL-style step on the
same network and batches (``gradient_step_vs_cleanrl``).

Last line: one JSON object with trainer_protocol_vs_inprocess_ratio and learner_updates_per_s (and more).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))  # test material: support.doubles, support.scenes

import numpy as np  # noqa: E402
import torch  # noqa: E402
from support import register_toy_env  # noqa: E402

from aerotwin.core.env_id import ENV_ID  # noqa: E402

TOY = register_toy_env()

torch.set_num_threads(1)

N_ENVS = 2
WARM = 700  # steps before the timed window (learning starts at 500: the window includes gradient steps)


def _params(total: int):
    from aerotwin.trainer.dqn_params import DQNParams

    return DQNParams(buffer_size=50_000, learning_starts=500, total_steps=total, target_update_interval=1000)


def _env(env_id: str, city: int):
    from aerotwin.trainer.env_factory import make_env

    # the paper's state with the contract's (n, m) maps (the env's default is the explorer observation)
    return make_env(env_id, city) if env_id == TOY else make_env(env_id, city, lidar="paper", max_steps=150,
                                                                  observation="paper", flatten_maps=False)


def inprocess(env_id: str, steps: int) -> float:
    import gymnasium as gym

    from aerotwin.trainer.learner import make_learner, run_vector_env

    envs = gym.vector.SyncVectorEnv([lambda i=i: _env(env_id, i) for i in range(N_ENVS)])
    sp = envs.single_observation_space
    L = make_learner(tuple(sp["density"].shape), sp["state"].shape[0], int(envs.single_action_space.n),
                     _params(WARM + steps), seed=0)
    marks = {}

    def tick(learner):
        if "t0" not in marks and learner.global_step >= WARM:
            marks["t0"], marks["s0"] = time.perf_counter(), learner.global_step

    run_vector_env(L, envs, WARM + steps, seed=0, on_tick=tick)
    rate = (L.global_step - marks["s0"]) / (time.perf_counter() - marks["t0"])
    envs.close()
    return rate, L


def over_test_double(env_id: str, steps: int) -> float:
    """The trainer process against LockstepPeer test doubles (not the sim/processor services)."""
    import zenoh

    from aerotwin.bus_schema import TrainerMetrics, keys
    from aerotwin.common.bus import zenoh_config
    from support.doubles import LockstepPeer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(zenoh_config("router", listen=[ep], no_multicast_scouting=True))
    sess = zenoh.open(zenoh_config("client", connect=[ep], no_multicast_scouting=True))
    envs = [_env(env_id, i) for i in range(N_ENVS)]
    peers = [LockstepPeer(sess, f"bench{i}", "d0", env=envs[i], seed=i) for i in range(N_ENVS)]
    if env_id == TOY:
        bounds = "0,0,0,19,19,2"
    else:
        bounds = ",".join(str(float(b)) for b in envs[0].unwrapped.sim.city.bounds)
    marks, lock = [], threading.Lock()

    def on_metrics(sample):
        m = TrainerMetrics.decode(sample.payload.to_bytes())
        with lock:
            marks.append((time.perf_counter(), m.global_step))

    sub = sess.declare_subscriber(keys.trainer_metrics("bench0"), on_metrics)
    p = _params(WARM + steps)
    try:  # the sessions closed whatever happens: their threads would keep a failed run's process alive
        with tempfile.TemporaryDirectory() as out:
            cmd = [sys.executable, "-m", "aerotwin.trainer", "--mode", "client", "--connect", ep,
                   "--no-multicast-scouting", "--fleets", ",".join(f"bench{i}" for i in range(N_ENVS)),
                   "--total-steps", str(WARM + steps), "--buffer-size", str(p.buffer_size),
                   "--learning-starts", str(p.learning_starts), "--target-update-interval",
                   str(p.target_update_interval), f"--area-bounds={bounds}", "--metrics-period-s", "0.2", "--out", out,
                   "--no-progress", "--log-level", "WARNING"]
            proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
            if proc.returncode != 0:
                raise RuntimeError(proc.stdout + proc.stderr)
    finally:
        sub.undeclare()
        for peer in peers:
            peer.close()
        for e in envs:
            e.close()
        sess.close()
        router.close()
    window = [(t, s) for t, s in marks if s >= WARM]
    (t0, s0), (t1, s1) = window[0], window[-1]
    return (s1 - s0) / (t1 - t0)


def updates(L, n: int = 200) -> float:
    rng = np.random.default_rng(0)
    batches = [L.buffer.sample(64, rng) for _ in range(n)]
    t = time.perf_counter()
    for b in batches:
        L.dqn.update(b)
    return n / (time.perf_counter() - t)


def committed_gradient_step(n: int = 60, fill: int = 400) -> dict:
    """One gradient step of the committed network (services/trainer/checkpoints/dqn.pt: its spec and recipe — the
    explorer observation's top-down view, dueling head, double DQN, 3-step returns, the shield's mask), batch 64,
    from a replay buffer of real env observations, against a CleanRL-style step on the same network and the
    same batches (cleanrl/dqn.py's update: the TD target under no_grad, the loss, zero_grad, backward, a
    plain Adam step; nothing else), interleaved step by step. ms per step, wall and CPU."""
    import dataclasses

    import torch.nn.functional as F

    from aerotwin.trainer.checkpoint import load_policy
    from aerotwin.trainer.dqn import QNetwork, to_tensors
    from aerotwin.trainer.dqn_params import DQNParams
    from aerotwin.trainer.env_factory import make_env
    from aerotwin.trainer.learner import make_learner

    net, meta = load_policy(REPO / "services/trainer/checkpoints/dqn.pt")
    spec = net.spec()
    fields = {f.name for f in dataclasses.fields(DQNParams)}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["params"].items() if k in fields}
    params = DQNParams(**{**kw, "buffer_size": 5000})
    L = make_learner(tuple(spec["map_shape"]), spec["state_dim"], spec["n_actions"], params, seed=0,
                     topdown_shape=tuple(spec["topdown_shape"]), mask=True)
    env = make_env(ENV_ID, 0, lidar="paper", max_steps=150)
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=0)
    s = L.buffer.start(0, {**obs, "mask": info["action_mask"]})
    for _ in range(fill):
        a = int(rng.integers(spec["n_actions"]))
        obs, r, term, trunc, info = env.step(a)
        s2 = L.buffer.store({**obs, "mask": info["action_mask"]})
        L.buffer.add_transition(s, a, float(r), s2, bool(term), 1)
        s = s2
        if term or trunc:
            obs, info = env.reset()
            s = L.buffer.store({**obs, "mask": info["action_mask"]})
    env.close()
    batches = [L.buffer.sample(64, rng) for _ in range(n + 5)]
    torch.manual_seed(0)
    q, q_target = QNetwork.from_spec(spec), QNetwork.from_spec(spec)
    q_target.load_state_dict(q.state_dict())
    opt = torch.optim.Adam(q.parameters(), lr=params.learning_rate)

    def cleanrl(b) -> None:
        ob = {k: v for k, v in b["obs"].items() if k != "maps"}  # CleanRL's buffer: the observation as stored
        nx = {k: v for k, v in b["next_obs"].items() if k != "maps"}
        with torch.no_grad():
            target_max = q_target(*to_tensors(nx, "cpu", q.map_shape)).max(dim=1).values
            td = torch.tensor(b["reward"]) + params.gamma * target_max * (1 - torch.tensor(b["done"]))
        old = q(*to_tensors(ob, "cpu", q.map_shape)).gather(1, torch.tensor(b["action"]).unsqueeze(1)).squeeze(1)
        loss = F.mse_loss(td, old)
        opt.zero_grad()
        loss.backward()
        opt.step()

    for b in batches[:5]:
        L.dqn.update(b)
        cleanrl(b)
    ours, peer = [], []
    for b in batches[5:]:
        t, c = time.perf_counter(), time.process_time()
        L.dqn.update(b)
        ours.append((time.perf_counter() - t, time.process_time() - c))
        t, c = time.perf_counter(), time.process_time()
        cleanrl(b)
        peer.append((time.perf_counter() - t, time.process_time() - c))
    o, p = np.array(ours), np.array(peer)
    return {"ms": float(np.median(o[:, 0])) * 1e3, "cpu_ms": float(np.median(o[:, 1])) * 1e3,
            "cleanrl_ms": float(np.median(p[:, 0])) * 1e3, "cleanrl_cpu_ms": float(np.median(p[:, 1])) * 1e3,
            "vs_cleanrl": float(np.median(o[:, 0] / p[:, 0]))}


def sb3_updates(env_id: str, n: int = 200) -> float | None:
    try:
        from stable_baselines3 import DQN
    except ImportError:
        return None
    import gymnasium as gym

    if env_id == TOY:
        env = gym.wrappers.FlattenObservation(_env(env_id, 0))
        policy = "MlpPolicy"
    else:
        from aerotwin.trainer.env_factory import make_env

        env, policy = make_env(env_id, 0, lidar="paper", max_steps=150, observation="paper"), "MultiInputPolicy"
    model = DQN(policy, env, learning_starts=300, batch_size=64, buffer_size=5000, train_freq=10_000, seed=0,
                device="cpu", verbose=0)
    model.learn(total_timesteps=400)
    t = time.perf_counter()
    model.train(gradient_steps=n, batch_size=64)
    rate = n / (time.perf_counter() - t)
    env.close()
    return rate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default=None, help="default: the real env if the sim imports, else toy")
    ap.add_argument("--steps", type=int, default=2000, help="timed environment steps per path")
    a = ap.parse_args()
    env_id = a.env
    if env_id is None:
        try:
            import aerotwin.sim.env  # noqa: F401

            env_id = ENV_ID
        except Exception:
            env_id = TOY
    import logging

    logging.basicConfig(level=logging.WARNING)
    ip, L = inprocess(env_id, a.steps)
    proto = over_test_double(env_id, a.steps)
    ups = updates(L)
    sb3 = sb3_updates(env_id)
    gs = committed_gradient_step() if env_id == ENV_ID else None
    shape = L.buffer.map_shape
    from aerotwin.trainer.replay import ReplayBuffer

    bpt = ReplayBuffer(1_000_000, shape, 4).bytes_per_transition()
    naive = 2 * (2 * shape[0] * shape[1] * 4 + 4 * 4) + 8 + 4 + 1  # SB3-style: float32 s and s' stored apiece
    print(f"env {env_id}, {N_ENVS} envs, {a.steps} timed steps each way, CPU threads 1, cores {os.cpu_count()}")
    print(f"  in-process vectorised envs : {ip:8.1f} env steps/s")
    print(f"  trainer protocol, test double peers (LockstepPeer, no sim/processor services; the real loop is "
          f"bench/loop.py): {proto:8.1f} env steps/s   ratio {proto / ip:.3f}")
    print(f"  learner updates (batch 64) : {ups:8.1f} /s" + (f"   SB3 DQN train(): {sb3:.1f} /s" if sb3 else ""))
    print(f"  replay bytes/transition    : {bpt:8.1f}   (float32 s and s' stored apiece: {naive})")
    if gs is not None:
        print(f"  committed network, one gradient step (batch 64): {gs['ms']:.2f} ms ({gs['cpu_ms']:.2f} ms CPU); "
              f"CleanRL-style step, same network and batches: {gs['cleanrl_ms']:.2f} ms ({gs['cleanrl_cpu_ms']:.2f} "
              f"ms CPU) = {gs['vs_cleanrl']:.3f}x")
    out = {"env": env_id, "n_envs": N_ENVS, "inprocess_steps_per_s": round(ip, 2),
           "trainer_protocol_steps_per_s": round(proto, 2), "trainer_protocol_peer": "LockstepPeer (test double)",
           "trainer_protocol_vs_inprocess_ratio": round(proto / ip, 4), "learner_updates_per_s": round(ups, 2),
           "sb3_updates_per_s": None if sb3 is None else round(sb3, 2),
           "updates_vs_sb3_ratio": None if not sb3 else round(ups / sb3, 3),
           "replay_bytes_per_transition": round(bpt, 1), "replay_bytes_naive_float32": naive}
    if gs is not None:
        out.update({"committed_gradient_step_ms": round(gs["ms"], 3), "committed_gradient_step_cpu_ms":
                    round(gs["cpu_ms"], 3), "cleanrl_step_ms": round(gs["cleanrl_ms"], 3),
                    "gradient_step_vs_cleanrl": round(gs["vs_cleanrl"], 4)})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
