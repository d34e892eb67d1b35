"""The trainer over a real zenoh router: a short training run against lock-step peers that publish
real Step messages, bad input (unknown drone, NaN reward, a sim that stops mid-episode) counted while
training goes on, and --deploy flying a drone from a checkpoint."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest
import torch

from aerotwin.bus_schema import Health, Step, TrainerMetrics, keys, pack
from conftest import REPO, assert_same_weights, bus_argv, client_session, wait_for
from support.doubles import ToyExploreEnv, ToyLockstepPeer

PY = sys.executable
TOY_BOUNDS = "0,0,0,19,19,2"


def _trainer(endpoint: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([PY, "-m", "aerotwin.trainer", *bus_argv(endpoint), "--no-progress", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc: subprocess.Popen) -> str:
    """SIGTERM, then its output; SIGKILL if it has not exited within a minute (a busy machine's clean exit)."""
    proc.terminate()
    try:
        return proc.communicate(timeout=60)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[0]


class _Collect:
    def __init__(self, session, key, cls):
        self.items, self.cls = [], cls
        self.sub = session.declare_subscriber(key, lambda s: self.items.append(cls.decode(s.payload.to_bytes())))


def _bad_steps(fleet: str) -> list[tuple[str, bytes]]:
    env = ToyExploreEnv(city_seed=0)
    obs, _ = env.reset(seed=0)
    good = Step(t=0.0, seq=0, episode=1, step=0, density=obs["density"], closeness=obs["closeness"],
                position=np.zeros(3), collision=False, reward=1.0, new_points=1, done=False)
    nan = good.to_wire()
    nan["reward"] = float("nan")
    return [(keys.step(fleet, "intruder"), good.encode()),  # unknown drone
            (keys.step(fleet, "d0"), pack(nan)),  # NaN reward
            (keys.step(fleet, "d0"), b"\x00not msgpack")]


def test_short_training_run_over_the_bus_survives_bad_input_and_a_dead_sim(zenoh_router, tmp_path):
    s = client_session(zenoh_router)
    peers = [ToyLockstepPeer(s, f"f{i}", "d0", seed=i) for i in range(3)]
    health = _Collect(s, keys.health("trainer", "*"), Health)
    metrics = _Collect(s, keys.trainer_metrics("*"), TrainerMetrics)
    proc = _trainer(zenoh_router, "--fleets", "f0,f1,f2", "--drone", "d0", "--total-steps", "100000",
                    "--learning-starts", "100", "--batch-size", "16", "--buffer-size", "5000",
                    "--target-update-interval", "100", "--out", str(tmp_path / "run"), "--area-bounds", TOY_BOUNDS,
                    "--stall-timeout-s", "2", "--metrics-period-s", "0.3", "--instance", "bus-test",
                    "--observation", "paper")  # the toy peer publishes steps only (no map/points)
    try:
        wait_for(lambda: sum(p.steps for p in peers) >= 150, 120, what="the trainer to drive the peers",
                 progress=lambda: sum(p.steps for p in peers))  # 120 s without a step (start-up at load 30)
        peers[2].stop()  # a sim that stops answering mid-episode
        stopped_at = peers[2].steps
        for key, payload in _bad_steps("f0"):
            s.put(key, payload)
        stall = wait_for(lambda: next((m for m in metrics.items if m.values.get("stalls", 0) >= 1), None), 30,
                         what="the stall to be reported")
        wait_for(lambda: metrics.items[-1].global_step >= stall.global_step + 300, 30,
                 what="training to go on with the other sims", progress=lambda: metrics.items[-1].global_step)
        proc.terminate()  # SIGTERM: the run writes its files and exits cleanly
        rc = proc.wait(timeout=60)
        out = proc.stdout.read()
        assert rc == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in peers:
            p.close()
    assert "stopped answering" in out and "f2/d0" in out
    assert peers[2].steps == stopped_at
    assert stall.values["live_sims"] == 2
    rejected = max((h.rejected for h in health.items), default=0)
    assert rejected >= 3, [h.last_error for h in health.items[-3:]]
    assert any(m.global_step > 0 and m.values.get("stalls", 0) >= 1 for m in metrics.items)
    run = tmp_path / "run"
    with open(run / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) > 5 and {r["stream"] for r in rows} >= {"('f0', 'd0')", "('f1', 'd0')"}
    sd = torch.load(run / "state.pt", weights_only=False)
    assert sd["global_step"] >= stall.global_step + 300 and sd["updates"] > 0
    # every stored transition is consistent with what a peer published: rewards are the toy env's
    assert len(sd["buffer"]["rewards"]) == sd["global_step"]
    assert (run / "policy.pt").is_file() and (run / "fig9_reward_per_episode.png").is_file()
    # the policy says how it was trained, as an in-process one does: the flags given above, every DQN parameter
    from aerotwin.trainer.checkpoint import load_policy
    from aerotwin.trainer.config import BusTrainingConfig

    _, meta = load_policy(run / "policy.pt")
    assert meta["source"] == "bus" and meta["fleets"] == ["f0", "f1", "f2"]
    assert (meta["params"]["batch_size"], meta["params"]["buffer_size"], meta["params"]["learning_starts"]) == \
        (16, 5000, 100)
    resolved = BusTrainingConfig.read_resolved(run / "config.json")  # the run's resolved configuration beside it
    assert resolved.fleets == ["f0", "f1", "f2"] and resolved.batch_size == 16 and resolved.instance == "bus-test"
    s.close()


def test_deploy_flies_a_drone_from_a_checkpoint(zenoh_router, tmp_path):
    from aerotwin.trainer.checkpoint import save_policy
    from aerotwin.trainer.dqn import DQN
    from aerotwin.trainer.dqn_params import DQNParams

    torch.manual_seed(0)
    save_policy(DQN((16, 8), 4, 7, DQNParams()), tmp_path / "p.pt", {"area_bounds": [0, 0, 0, 19, 19, 2],
                                                                        "map_shape": [16, 8]})
    s = client_session(zenoh_router)
    peer = ToyLockstepPeer(s, "demo", "d0", seed=1)
    other = ToyLockstepPeer(s, "demo", "d1", seed=2)  # not ours: must not be flown
    health = _Collect(s, keys.health("trainer", "*"), Health)
    proc = _trainer(zenoh_router, "--deploy", str(tmp_path / "p.pt"), "--fleet", "demo", "--drone", "d0",
                    "--instance", "deploy-test")
    try:
        wait_for(lambda: peer.steps >= 80 or peer.episode >= 3 or proc.poll() is not None, 120,
                 what="the deployed policy to fly d0", progress=lambda: peer.steps)
        assert proc.poll() is None, proc.communicate()[0]
        wait_for(lambda: any(h.rejected > 0 for h in health.items), 10, what="d1's steps to be rejected")
        assert other.steps == 0
        assert any(h.values.get("policy") == "dqn" for h in health.items)
    finally:
        out = _stop(proc)
        peer.close()
        other.close()
    assert "deploying DQN policy" in out
    s.close()


def test_deploy_without_a_checkpoint_falls_back_to_a_random_walk(zenoh_router, tmp_path):
    s = client_session(zenoh_router)
    peer = ToyLockstepPeer(s, "demo", "d0", seed=1)
    proc = _trainer(zenoh_router, "--deploy", str(tmp_path / "missing.pt"), "--fleet", "demo", "--drone", "d0",
                    "--area-bounds", TOY_BOUNDS)
    try:
        wait_for(lambda: peer.steps >= 20, 120, what="the random walk to fly d0", progress=lambda: peer.steps)
    finally:
        out = _stop(proc)
        peer.close()
    assert "RANDOM WALK" in out
    s.close()


def test_training_against_real_sim_and_processor_nodes(zenoh_router, tmp_path):
    """The whole loop: two lock-step `aerotwin sim` nodes, one `aerotwin processor --training`, the
    trainer over the router; every step the learner stores was published by the processor."""
    pytest.importorskip("pybullet")
    pytest.importorskip("aerotwin.sim.node")
    pytest.importorskip("aerotwin.processor.node")
    bus = bus_argv(zenoh_router)
    procs = [subprocess.Popen([PY, "-m", "aerotwin.sim", *bus, "--fleet", f"t{i}", "--drone", "d0", "--city-seed",
                               str(10 + i), "--run", "lockstep", "--episode-steps", "40"], cwd=REPO,
                              stdout=(tmp_path / f"sim{i}.log").open("w"), stderr=subprocess.STDOUT)
             for i in range(2)]  # each service's log kept beside the run, for the failure message
    procs.append(subprocess.Popen([PY, "-m", "aerotwin.processor", *bus, "--fleet", "t0,t1", "--training",
                                   "--episode-steps", "40"], cwd=REPO, stdout=(tmp_path / "processor.log").open("w"),
                                  stderr=subprocess.STDOUT))
    s = client_session(zenoh_router)
    steps = _Collect(s, keys.step("*", "d0"), Step)
    try:
        out = subprocess.run([PY, "-m", "aerotwin.trainer", *bus, "--no-progress", "--fleets", "t0,t1",
                              "--total-steps", "250", "--learning-starts", "100", "--buffer-size", "5000",
                              "--out", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True, timeout=150)
        logs = "".join(f"\n--- {f.name}\n" + f.read_text()[-2000:] for f in sorted(tmp_path.glob("*.log")))
        assert out.returncode == 0, out.stdout + out.stderr + logs
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    sd = torch.load(tmp_path / "run" / "state.pt", weights_only=False)
    assert sd["global_step"] >= 250 and sd["updates"] > 0
    published = {np.float32(m.reward) for m in steps.items}  # the buffer keeps rewards as float32
    stored = set(sd["buffer"]["rewards"].tolist())
    published = {float(x) for x in published}
    assert stored <= published  # the learner stored exactly what the processor published
    assert {m.episode for m in steps.items if m.done} and len(sd["episodes"]) >= 2
    s.close()


def _two_stream_steps(n_steps: int, seed: int):
    """StepInput batches of two toy envs in lock-step (what the bus trainer's loop hands the learner), with the
    actions fed back through ``act``; yields each batch and receives the learner's answer."""
    from aerotwin.trainer.learner import StepInput

    envs = [ToyExploreEnv(city_seed=i) for i in range(2)]
    batch = [StepInput((f"f{i}", "d0"), e.reset(seed=seed + i)[0], first=True) for i, e in enumerate(envs)]
    for _ in range(n_steps):
        acts = yield batch
        batch = []
        for i, e in enumerate(envs):
            a = acts[(f"f{i}", "d0")]
            if a is None:
                batch.append(StepInput((f"f{i}", "d0"), e.reset()[0], first=True))
                continue
            obs, r, term, trunc, info = e.step(a)
            batch.append(StepInput((f"f{i}", "d0"), obs, r, term, trunc, new_points=info["new_points"]))


def _learn_two_streams(L, defer: bool = False) -> tuple[list, int]:
    """``_two_stream_steps`` through a learner (``defer``: learn() after each observe, as the bus trainer does);
    the actions it chose and the gradient steps learn() reported."""
    gen, actions, made = _two_stream_steps(70, seed=7), [], 0
    batch = next(gen)
    try:
        while True:
            acts = L.observe(batch, defer=defer)
            actions.append(dict(acts))
            if defer:
                made += L.learn()
            batch = gen.send(acts)
    except StopIteration:
        pass
    return actions, made


def test_deferred_learning_leaves_the_learner_as_inline_learning_does():
    """The bus trainer sends its cmds before the gradient steps that fell due (observe(defer=True), then
    learn()); the in-process path lets observe() run them. Fed the same steps, both end bit-identical:
    the same actions, weights, optimiser state, and one gradient step per train_freq env steps past
    learning_starts (counted here by brute force over the steps)."""
    from aerotwin.trainer.learner import make_learner
    from aerotwin.trainer.dqn_params import DQNParams

    p = DQNParams(buffer_size=2000, learning_starts=30, batch_size=8, train_freq=3, target_update_interval=25,
                  total_steps=400, learning_rate=1e-3, n_step=2)
    runs, made = [], 0
    for defer in (False, True):
        L = make_learner((16, 8), 4, 7, p, seed=3)
        actions, m = _learn_two_streams(L, defer)
        made += m
        runs.append((L, actions))
    (a, acts_a), (b, acts_b) = runs
    assert acts_a == acts_b and a.global_step == b.global_step
    due = sum(1 for g in range(1, a.global_step + 1) if g > p.learning_starts and g % p.train_freq == 0)
    assert a.dqn.updates == b.dqn.updates == made == due * p.gradient_steps
    assert_same_weights(a.dqn, b.dqn)
    assert not b.due  # nothing left owed


def test_a_learner_thread_makes_inline_learnings_gradient_steps():
    """``--learner-thread``: the due batches are drawn at once, in order, and the gradient steps run on a second
    thread while the next steps are collected. With ε = 1 the actions never read the network, so both runs store
    the same transitions: the networks and the optimiser end bit-identical to inline learning, with one gradient
    step per train_freq env steps past learning_starts, each made on the learner thread."""
    import threading

    from aerotwin.trainer.learner import make_learner
    from aerotwin.trainer.dqn_params import DQNParams

    p = DQNParams(buffer_size=2000, learning_starts=30, batch_size=8, train_freq=3, target_update_interval=25,
                  total_steps=400, learning_rate=1e-3, n_step=2, eps_start=1.0, eps_end=1.0)
    runs = []
    for pipelined in (False, True):
        L = make_learner((16, 8), 4, 7, p, seed=3)
        L.pipelined = pipelined
        threads: set = set()
        update = L.dqn.update

        def traced(batch, update=update, threads=threads):
            threads.add(threading.current_thread().name)
            return update(batch)

        L.dqn.update = traced
        actions, _ = _learn_two_streams(L)
        L.wait()
        runs.append((L, actions, threads))
    (a, acts_a, th_a), (b, acts_b, th_b) = runs
    assert acts_a == acts_b
    due = sum(1 for g in range(1, a.global_step + 1) if g > p.learning_starts and g % p.train_freq == 0)
    assert a.dqn.updates == b.dqn.updates == due * p.gradient_steps > 0
    assert th_a == {threading.current_thread().name} and len(th_b) == 1 and th_b.pop().startswith("learner")
    assert_same_weights(a.dqn, b.dqn)


def test_a_step_waits_for_its_own_map_points_batch():
    """The processor publishes a step's map/points batch just before the step, on another key (another
    worker thread here): the explorer view must not observe a step before its batch. The oracle: the
    coverage grid holds exactly the points of the batches published up to that step."""
    from aerotwin.bus_schema import MapPoints
    from aerotwin.trainer.streams import SIM_DEFAULT_BOUNDS, StreamTracker

    rng = np.random.default_rng(0)
    tr = StreamTracker(("f",), (), 10.0, observation="explorer", bounds=tuple(SIM_DEFAULT_BOUNDS), n_actions=5)
    lo, hi = np.asarray(SIM_DEFAULT_BOUNDS[:3]), np.asarray(SIM_DEFAULT_BOUNDS[3:])

    def step(k: int, new: int) -> Step:
        return Step(t=0.0, seq=k, episode=1, step=k, density=np.zeros((32, 16), np.float32),
                    closeness=np.ones((32, 16), np.float32), position=(lo + hi) / 2, collision=False, reward=0.0,
                    new_points=new, done=False)

    published = 0
    for k in range(6):
        new = 0 if k == 3 else int(rng.integers(1, 50))  # step 3 saw nothing new: no batch for it
        s = step(k, new)
        if new:
            assert tr.points_missing("f", "d0", s)  # the step overtook its batch
            pts = rng.uniform(lo, hi, (new, 3)).astype(np.float32)
            mp = MapPoints(t=0.0, seq=k, drone="d0", points=pts, sensor_origins=pts, episode=1, geo_zero=(0, 0, 0))
            tr.add_points("f", "d0", mp.points, mp.episode, mp.sensor_origins)
            published += new
        assert not tr.points_missing("f", "d0", s)
        assert tr.accept("f", "d0", s, 0.0, SIM_DEFAULT_BOUNDS) is not None
        assert int(tr.state[("f", "d0")].view.coverage.counts.sum()) == published
        assert not tr.points_missing("f", "d0", s)  # re-published (a late cmd): no new batch to wait for
        assert tr.accept("f", "d0", s, 0.0, SIM_DEFAULT_BOUNDS) is None
