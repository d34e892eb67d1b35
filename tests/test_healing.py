"""Self-healing (issue 16): the launcher's supervision (backoff, crash loop, fail-fast), the whole stack
surviving ``kill -9`` of its router and of its processor with every accepted point kept, then of recon, the
viewer and the lock-step sim (each catches up); a restarted sim's clean episode (no transition across the gap)
and a kill -9'd trainer resuming from its checkpoint; the replay buffer's memory fixed from the start; and the
map store surviving a full disk (one error, keeps serving, appends again without a torn record)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from conftest import REPO, bus_argv, client_session, free_port, wait_for

from aerotwin.bus_schema import Health, MapPoints, keys
from aerotwin.common.bus import query_all, zenoh_config
from aerotwin.launcher import Child, Supervision, supervise, wait_port
from aerotwin.processor.store import MapStore, read_records

SERVICES = {"sim", "processor", "trainer", "recon", "viewer"}
GEO = (35.0456, -85.3097, 210.0)


# ---------------------------------------------------------------- supervision

def _dying_child(tmp_path: Path, name: str, code: int = 3) -> Child:
    return Child(name, [sys.executable, "-c", f"import sys; print('about to fail'); sys.exit({code})"],
                 tmp_path / f"{name}.log")


def _run_until_stopped(children, sup, timeout: float):
    env = {**os.environ}
    for c in children:
        c.start(env)
    starts: list[float] = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        restarted, why = supervise(children, sup, env, time.monotonic())
        if restarted:
            starts.append(children[0].started)
        if why is not None:
            return why, starts
        time.sleep(0.01)
    pytest.fail(f"supervise() never stopped the stack within {timeout}s")


def test_a_dying_child_is_restarted_with_doubling_delays_until_a_crash_loop(tmp_path, caplog):
    sup = Supervision(backoff_s=0.1, backoff_max_s=0.3, stable_s=30.0, loop_deaths=4, loop_window_s=60.0)
    c = _dying_child(tmp_path, "processor")
    first = time.monotonic()
    with caplog.at_level(logging.INFO, logger="aerotwin.up"):
        why, starts = _run_until_stopped([c], sup, timeout=60)
    assert "processor" in why and "crash-looping" in why, why
    assert c.restarts == 3 and len(c.deaths) == 4
    # each restart waits backoff·2^(k-1) after the k-th death in a row, capped: 0.1, 0.2, 0.3 s
    gaps = [s - d for s, d in zip(starts, c.deaths)]
    assert all(g >= want - 0.02 for g, want in zip(gaps, (0.1, 0.2, 0.3))), gaps
    assert starts[0] > first
    text = caplog.text
    assert "processor exited (exit code 3); restart 1 in 0.1 s" in text and "about to fail" in text, text
    assert "a crash loop" in text


def test_no_restart_stops_at_the_first_death(tmp_path):
    c = _dying_child(tmp_path, "recon", code=0)
    why, starts = _run_until_stopped([c], Supervision(restart=False), timeout=60)
    assert why == "recon exited (exit code 0)" and not starts and c.restarts == 0


def test_a_finished_job_is_not_restarted_but_a_crashed_one_is(tmp_path):
    """The --train trainer is a job: exit code 0 means its run is done (the stack then stops cleanly, exit 0),
    any other exit a crash, restarted like every child. (A 30-min soak once restarted a finished trainer 26
    times, each start resuming at its last step and exiting again.)"""
    done, crashed = _dying_child(tmp_path, "trainer", code=0), _dying_child(tmp_path, "trainer-b", code=3)
    done.job = crashed.job = True
    sup = Supervision(backoff_s=0.05, backoff_max_s=0.05)
    env = {**os.environ}
    for c in (done, crashed):
        c.start(env)
    end = time.monotonic() + 60
    while crashed.restarts == 0 and time.monotonic() < end:
        assert supervise([done, crashed], sup, env, time.monotonic())[1] is None
        time.sleep(0.01)
    assert done.finished and done.restarts == 0 and done.due is None
    assert crashed.restarts == 1 and not crashed.finished


def test_deaths_outside_the_window_are_no_crash_loop(tmp_path):
    """The oracle is the definition: k deaths within the window, not k deaths ever."""
    c = _dying_child(tmp_path, "viewer")
    sup = Supervision(backoff_s=0.0, backoff_max_s=0.0, loop_deaths=3, loop_window_s=60.0)
    c.started = 0.0
    assert not c.died(100.0, sup) and not c.died(130.0, sup)
    assert not c.died(200.0, sup)  # 100 and 130 are more than 60 s before 200
    assert c.died(201.0, sup) is False and c.died(202.0, sup) is True


# ---------------------------------------------------------------- memory fixed from the start

def test_a_committed_replay_buffer_is_resident_at_once_and_does_not_grow_as_it_fills():
    """ReplayBuffer.commit (TrainingRun runs it in a thread at start): RSS rises by the buffer's full size (the
    oracle is the arrays' nbytes), then filling it costs no more; transitions stored before and while it runs
    (the learner does not wait for it) are intact."""
    psutil = pytest.importorskip("psutil")
    from aerotwin.trainer.replay import ReplayBuffer

    proc = psutil.Process()
    obs = lambda t: {"density": np.full(512, (t % 200) / 200.0), "closeness": np.zeros(512),  # noqa: E731
                     "state": np.full(4, float(t), np.float32), "mask": np.arange(5) % 2 == t % 2}
    buf = ReplayBuffer(capacity=200_000, map_shape=(32, 16), state_dim=4, mask_dim=5)
    size = buf.bytes_per_transition() * buf.capacity
    rss0 = proc.memory_info().rss
    buf.start(0, obs(0))
    for t in range(1, 50):
        buf.add(0, t % 5, float(t), obs(t), False)
    try:
        th = threading.Thread(target=buf.commit, kwargs={"chunk_bytes": 1 << 20})
        th.start()
        for t in range(50, 2_050):  # stored while the commit runs
            buf.add(0, t % 5, float(t), obs(t), False)
        th.join(60)
    except OSError as e:
        pytest.skip(f"no MADV_POPULATE_WRITE on this kernel ({e}): TrainingRun warns and the buffer grows")
    rss1 = proc.memory_info().rss
    assert rss1 - rss0 >= 0.9 * size, f"RSS rose {(rss1 - rss0) / 1e6:.0f} MB of the buffer's {size / 1e6:.0f} MB"
    for t in range(2_050, 22_050):  # 10 % of the buffer: ~22 MB of pages that an uncommitted buffer would add
        buf.add(0, t % 5, float(t), obs(t), False)
    grown = proc.memory_info().rss - rss1
    assert grown < 5e6, f"RSS grew {grown / 1e6:.1f} MB filling a committed buffer"
    assert np.array_equal(buf.rewards[:22_049], np.arange(1, 22_050, dtype=np.float32))
    assert np.array_equal(buf.states[:22_050, 0], np.arange(22_050, dtype=np.float32))
    assert buf.masks[49].tolist() == (np.arange(5) % 2 == 1).tolist() and buf.masks[30_000].all()
    assert len(buf) == 22_049 and (buf.nsteps[:1000] == 1).all()


# ---------------------------------------------------------------- a sim or the trainer lost mid-flight

def _marked_step(gen: int, episode: int, step: int) -> "Step":
    """A Step whose position encodes (gen, step) as x = 100·gen + step (the state's first entry, scaled by the
    bounds 0..1000, decodes it): gen 1 is the sim before its kill -9, gen 2 the restarted process."""
    from aerotwin.bus_schema import Step

    maps = np.full((16, 8), 0.5, np.float32)
    return Step(t=float(step), seq=step, episode=episode, step=step, density=maps, closeness=maps,
                position=np.array([100.0 * gen + step, 0.5, 0.5]), collision=False, reward=1.0 + step,
                new_points=1, done=False)


def test_a_restarted_lock_step_sim_starts_a_clean_episode_and_no_transition_spans_the_gap():
    """A sim killed at step 6 of episode 1 and restarted: its first scan is episode 1, step 0 again (a reset).
    The trainer's own code (StreamTracker → Learner.observe, as node.py runs them) opens a new history on it:
    every stored transition joins two observations of the same process, k steps apart (the oracle: the marks)."""
    from aerotwin.trainer.learner import make_learner
    from aerotwin.trainer.dqn_params import DQNParams
    from aerotwin.trainer.streams import StreamTracker

    bounds = (0, 0, 0, 1000, 1, 1)
    for n_step in (1, 3):
        tracker = StreamTracker(("f",), observation="paper")
        learner = make_learner((16, 8), 4, 7, DQNParams(buffer_size=100, learning_starts=10**6, n_step=n_step), 0)
        for gen, last in ((1, 6), (2, 5)):  # the old process answers cmds up to step 6, the new one up to 5
            for k in range(last + 1):
                inp = tracker.accept("f", "d0", _marked_step(gen, 1, k), float(k), bounds)
                assert inp is not None and inp.first == (k == 0), (gen, k)
                assert learner.observe([inp])[("f", "d0")] is not None
        buf = learner.buffer
        mark = lambda seq: int(round((buf.states[seq % buf.obs_capacity, 0] + 1.0) * 500.0))  # noqa: E731
        pairs = [(mark(buf.s_seq[j]), mark(buf.next_seq[j]), int(buf.nsteps[j])) for j in range(buf.written)]
        assert all(a // 100 == b // 100 and b - a == k for a, b, k in pairs), pairs
        # n = 1: 6 + 5 transitions; n = 3: each history's last n − 1 steps wait for their n-th (never stored)
        assert buf.written == 6 + 5 - 2 * (n_step - 1) and learner.global_step == 11, (n_step, pairs)


def test_the_trainer_kill_9d_after_a_checkpoint_resumes_from_it(zenoh_router, tmp_path):
    """The bus trainer learning from a lock-step peer, kill -9'd after a checkpoint, started again on the same
    folder: it resumes at the checkpoint's global step (read from the file), not 0, and trains on."""
    import torch

    from aerotwin.bus_schema import TrainerMetrics
    from support.doubles import ToyLockstepPeer

    s = client_session(zenoh_router)
    peer = ToyLockstepPeer(s, "rf", "d0", seed=0, republish_s=0.5)  # the new trainer hears it at once
    metrics: list[tuple[float, TrainerMetrics]] = []
    s.declare_subscriber(keys.trainer_metrics("rf"),
                         lambda x: metrics.append((time.monotonic(), TrainerMetrics.decode(x.payload.to_bytes()))))
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "aerotwin.trainer", *bus_argv(zenoh_router), "--no-progress", "--fleets", "rf",
            "--drone", "d0", "--total-steps", "100000", "--learning-starts", "50", "--batch-size", "16",
            "--buffer-size", "2000", "--checkpoint-every", "150", "--out", str(run), "--area-bounds", "0,0,0,19,19,2",
            "--observation", "paper", "--metrics-period-s", "0.3", "--instance", "resume-test"]
    logs = [tmp_path / "trainer1.log", tmp_path / "trainer2.log"]
    procs = []
    try:
        procs.append(subprocess.Popen(argv, cwd=REPO, stdout=open(logs[0], "w"), stderr=subprocess.STDOUT))
        wait_for(lambda: (run / "state.pt").is_file() or procs[0].poll() is not None, 90,
                 what="the first checkpoint (150 steps)")
        procs[0].send_signal(signal.SIGKILL)
        procs[0].wait(10)
        killed = time.monotonic()
        at = int(torch.load(run / "state.pt", weights_only=False)["global_step"])  # the oracle: the file
        assert at >= 150, logs[0].read_text()[-2000:]
        procs.append(subprocess.Popen(argv, cwd=REPO, stdout=open(logs[1], "w"), stderr=subprocess.STDOUT))
        first = wait_for(lambda: next((m for t, m in metrics if t > killed), None), 60,
                         what="a metric from the restarted trainer")
        wait_for(lambda: metrics[-1][1].global_step >= at + 100 or procs[1].poll() is not None, 60,
                 what=f"the restarted trainer to train on from step {at}")
        procs[1].send_signal(signal.SIGTERM)
        assert procs[1].wait(60) == 0, logs[1].read_text()[-2000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        peer.close()
        s.close()
    text = logs[1].read_text()
    assert f"at step {at} (" in text and "resumed" in text, text[-2000:]
    assert first.global_step >= at, f"the restarted trainer reported step {first.global_step}, its checkpoint {at}"
    sd = torch.load(run / "state.pt", weights_only=False)
    assert sd["global_step"] >= at + 100 and len(sd["buffer"]["rewards"]) == min(sd["global_step"], 2000)


# ---------------------------------------------------------------- disk full

@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs (root only); yields (path, grow) where grow() makes it 8 MiB; unmounted always."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or 'mount failed'}); "
                    "test_store_under_a_file_size_limit covers the same path")

    def grow():
        subprocess.run(["mount", "-o", "remount,size=8m", str(mnt)], check=True)

    try:
        yield mnt, grow
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _scan_points(k: int, n: int = 300) -> np.ndarray:
    rng = np.random.default_rng(k)
    return rng.uniform(-50, 50, size=(n, 3)).astype(np.float32)


def test_store_on_a_full_disk_says_so_once_and_appends_again_without_a_torn_record(small_disk, caplog):
    mnt, grow = small_disk
    path = mnt / "city" / "points.log"
    store = MapStore(path, fsync=True)
    sent, ok = [], []
    with caplog.at_level(logging.INFO, logger="aerotwin.processor.store"):
        for k in range(40):  # 40 records of ~7 KiB: several times the 64 KiB disk
            sent.append(_scan_points(k))
            ok.append(store.append("d0", float(k), 1, GEO, sent[-1], sent[-1] + 1))
        assert not all(ok) and ok[0], "the disk never filled (or the first record failed)"
        recs, good, torn = read_records(path)
        assert torn == 0, f"a torn record of {torn} bytes was left on the full disk"
        on_disk = ok.index(False)
        assert len(recs) == on_disk and path.stat().st_size == good
        errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errors) == 1 and "disk is full" in errors[0].getMessage(), [r.getMessage() for r in errors]
        assert store.pending_records == 40 - on_disk and store.full

        grow()
        assert store.append("d0", 40.0, 1, GEO, _scan_points(40), _scan_points(40) + 1)
        sent.append(_scan_points(40))
    assert store.pending_records == 0 and not store.full and "writing again" in caplog.text
    store.close()
    recs, good, torn = read_records(path)
    assert torn == 0 and len(recs) == 41
    for k, (r, p) in enumerate(zip(recs, sent)):
        assert r.t == float(k) and np.array_equal(r.points, p) and np.array_equal(r.origins, p + 1)


def test_store_under_a_file_size_limit(tmp_path):
    """The same path without root: RLIMIT_FSIZE in a subprocess makes writes past it fail with EFBIG."""
    path = tmp_path / "city" / "points.log"
    script = textwrap.dedent(f"""
        import json, resource, signal, numpy as np
        from aerotwin.processor.store import MapStore
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # EFBIG instead of being killed
        hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, hard))
        s = MapStore({str(path)!r}, fsync=False)
        ok = []
        for k in range(10):
            p = np.random.default_rng(k).uniform(-50, 50, (300, 3)).astype(np.float32)
            ok.append(s.append("d0", float(k), 1, (0.0, 0.0, 0.0), p, p))
        full = s.pending_records
        resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
        p = np.random.default_rng(10).uniform(-50, 50, (300, 3)).astype(np.float32)
        ok.append(s.append("d0", 10.0, 1, (0.0, 0.0, 0.0), p, p))
        s.close()
        print(json.dumps({{"ok": ok, "pending_when_full": full}}))
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["ok"][0] and not all(out["ok"][:10]) and out["ok"][10], out
    assert r.stderr.count("disk is full") == 1, r.stderr[-2000:]
    recs, _, torn = read_records(path)
    assert torn == 0 and [rec.t for rec in recs] == [float(k) for k in range(11)]


def test_the_processor_keeps_serving_when_its_disk_fills(small_disk, zenoh_router, tmp_path):
    """The real processor with its store on a 64 KiB disk: scans keep giving steps and map points, map/cloud
    answers every accepted point, the log says so once, and once there is space the store holds every record."""
    from test_processor_node import Drone, Listener, cloud, start

    mnt, grow = small_disk
    s = client_session(zenoh_router)
    lis = Listener(s, "ff")
    log_path = tmp_path / "processor.log"
    p = start(zenoh_router, "--fleet", "ff", "--store", str(mnt), "--delta-ob", "0.5", log=log_path)
    try:
        wait_for(lis.ready, 30, what="processor heartbeat")
        d = Drone(s, "ff", "d0", velocity=(100.0, 0.0, 0.0))  # 10 m per scan: 100 new points each time
        n = 30  # ~2.4 KiB + 2.4 KiB of origins per record: the 64 KiB disk fills after about a dozen
        for k in range(n):
            d.telemetry(0.1)
            d.send_scan(k, shift=0.0)
            wait_for(lambda: len(lis.steps) > k, 20, what=f"the step of scan {k}")
        with lis.lock:
            published = np.concatenate([m.points for m in lis.points])
        assert len(published) >= 100 * (n - 2), f"only {len(published)} points accepted of {n} scans"
        on_full = read_records(mnt / "ff" / "points.log")
        assert on_full[2] == 0 and 0 < len(on_full[0]) < n, "the disk never filled, or a torn record was left"
        served = cloud(s, "ff")
        assert {tuple(r) for r in served.tolist()} == {tuple(r) for r in published.tolist()}
        h0 = lis.last_health()
        wait_for(lambda: lis.last_health().seq > h0.seq, 10, what="a heartbeat after the disk filled")

        grow()
        d.telemetry(0.1)
        d.send_scan(n, shift=0.0)
        wait_for(lambda: len(lis.steps) > n, 20, what="the step of the scan after space came back")
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(20)
    text = log_path.read_text()
    assert text.count("disk is full") == 1 and "writing again" in text, text[-3000:]
    with lis.lock:
        published = np.concatenate([m.points for m in lis.points])
    recs, _, torn = read_records(mnt / "ff" / "points.log")
    assert torn == 0 and len(recs) == len(lis.points)
    assert np.array_equal(np.concatenate([r.points for r in recs]), published)
    s.close()


# ---------------------------------------------------------------- the whole stack

class Watch:
    """A client of the stack's router: every heartbeat with the time it arrived."""

    def __init__(self, router: str):
        self.lock = threading.Lock()
        self.beats: dict[str, list[tuple[float, dict]]] = {}
        self.session = zenoh.open(zenoh_config("client", connect=[router], no_multicast_scouting=True))
        self.tiles: list[tuple[float, str]] = []  # (arrival, tile) of every mesh tile recon published
        self.session.declare_subscriber(keys.ALL_HEALTH, self._on)
        self.session.declare_subscriber(keys.map_mesh("city"), self._on_mesh)

    def _on(self, sample) -> None:
        h = msgpack.unpackb(sample.payload.to_bytes())
        with self.lock:
            self.beats.setdefault(f"{h['service']}/{h['instance']}", []).append((time.monotonic(), h))

    def _on_mesh(self, sample) -> None:
        with self.lock:
            self.tiles.append((time.monotonic(), keys.parse_mesh_key(str(sample.key_expr))[1]))

    def tiles_since(self, t: float) -> set[str]:
        with self.lock:
            return {tile for at, tile in self.tiles if at > t}

    def new_beat(self, who: str, since: float) -> dict | None:
        """The latest heartbeat of ``who`` from a process started after monotonic time ``since`` (its uptime
        is shorter than the time since then), or None."""
        with self.lock:
            b = self.beats.get(who, [])
            if b and b[-1][0] > since and b[-1][1]["uptime_s"] < b[-1][0] - since:
                return b[-1][1]
        return None

    def heard_since(self, t: float) -> set[str]:
        """``service/instance`` of every heartbeat that arrived after monotonic time ``t``."""
        with self.lock:
            return {s for s, b in self.beats.items() if b and b[-1][0] > t}

    def last(self, who: str) -> dict:
        with self.lock:
            return self.beats[who][-1][1]

    def cloud(self, fleet: str = "city") -> set:
        chunks = [MapPoints.decode(p) for p in query_all(self.session, keys.map_cloud(fleet), timeout=10.0)]
        if chunks:
            assert len(chunks) == chunks[0].chunks, "a map/cloud answer lost chunks"
        return {tuple(r) for c in chunks for r in c.points.tolist()}


def _child(up: subprocess.Popen, module: str, instance: str = "local"):
    """The launcher's child running ``aerotwin.{module}`` as ``--instance {instance}``."""
    import psutil

    found = []
    for c in psutil.Process(up.pid).children():
        try:
            argv = c.cmdline()
            if f"aerotwin.{module}" in argv and instance in argv and c.status() != psutil.STATUS_ZOMBIE:
                found.append(c)
        except psutil.Error:  # gone, or a zombie the launcher has not reaped yet
            pass
    assert len(found) <= 1, [c.cmdline() for c in found]
    return found[0] if found else None


def test_the_stack_heals_after_kill_9_of_its_router_processor_recon_viewer_and_sim(tmp_path):
    port, http = free_port(), free_port()
    router = f"tcp/127.0.0.1:{port}"
    up = subprocess.Popen([sys.executable, "-m", "aerotwin", "up", "--duration", "240", "--no-browser", "--drones", "1",
                           "--port", str(http), "--router", router, "--state-dir", str(tmp_path)],
                          cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(up.stdout.readline, "")), daemon=True).start()
    out = lambda: "".join(lines[-60:])  # noqa: E731
    w = None
    try:
        assert wait_port("127.0.0.1", port, 30), f"the launcher's router never came up:\n{out()}"
        w = Watch(router)
        services = lambda heard: {k.split("/")[0] for k in heard}  # noqa: E731
        wait_for(lambda: SERVICES <= services(w.heard_since(0.0)) or up.poll() is not None, 60,
                 what="every service heartbeat")
        assert up.poll() is None, out()
        wait_for(lambda: len(w.cloud()) >= 200, 90, period=1.0, what="200 points in map/cloud")
        everyone = w.heard_since(0.0) - {"launcher/local"}
        report = {}
        for victim in ("common.router", "processor"):
            before = w.cloud()
            old = _child(up, victim)
            assert old is not None, f"no {victim} child of aerotwin up:\n{out()}"
            old.send_signal(signal.SIGKILL)
            new = wait_for(lambda: (c := _child(up, victim)) is not None and c.pid != old.pid and c, 30,
                           what=f"the launcher to restart the {victim}")
            restarted = time.monotonic()
            if victim == "common.router":
                assert wait_port("127.0.0.1", port, 10), "the restarted router does not listen"
            # The bound: within 10 s of the restart every service heartbeats again (the processor's
            # heartbeat must come from the new process: its uptime started after the restart).
            wait_for(lambda: everyone <= w.heard_since(restarted), 10,
                     what=f"a heartbeat of each of {sorted(everyone)} within 10 s of the {victim}'s restart")
            if victim == "processor":  # and the processor's from the new process
                assert w.last("processor/local")["uptime_s"] < time.monotonic() - restarted + 1.0
            after = w.cloud()
            assert before <= after, f"{len(before - after)} of {len(before)} points lost after kill -9 of {victim}"
            report[victim] = (len(before), len(after), new.pid)
        # recon, the viewer and the lock-step sim, kill -9'd together: each is restarted and catches up.
        built = w.tiles_since(0.0)  # every tile the old recon published
        held = len(w.cloud())
        victims = {"recon/local": ("recon", "local"), "viewer/local": ("viewer", "local"), "sim/d0": ("sim", "d0")}
        olds = {who: _child(up, *mi) for who, mi in victims.items()}
        assert all(olds.values()) and built, (olds, built, out())
        for c in olds.values():
            c.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        for who, (m, inst) in victims.items():
            wait_for(lambda: (c := _child(up, m, inst)) is not None and c.pid != olds[who].pid, 30,
                     what=f"the launcher to restart {who}")
        # the sim: a new process in lock-step again (a clean episode; two cmds answered after its first scan)
        sim = wait_for(lambda: (h := w.new_beat("sim/d0", killed)) and h["values"].get("scans", 0) >= 3 and h, 60,
                       what="the restarted sim to step on cmds")
        # the viewer: a new process whose count reaches what map/cloud held before the kill
        viewer = wait_for(lambda: (h := w.new_beat("viewer/local", killed))
                          and h["values"].get("points_received", 0) >= held and h, 60,
                          what=f"the restarted viewer to receive the {held} points map/cloud held")
        # recon: filled from map/cloud, then publishing tiles again, at least as many as the old process had built
        # (its own order: the map has grown, so not necessarily the same ones first). One tile per 2 s round in
        # this stack (--max-tiles-per-round 1): the deadline allows 4 s a tile on a busy machine.
        wait_for(lambda: (h := w.new_beat("recon/local", killed)) and h["values"].get("points", 0) >= held, 60,
                 what=f"the restarted recon to hold the {held} points map/cloud held")
        wait_for(lambda: len(w.tiles_since(killed)) >= len(built), 30 + 4.0 * len(built),
                 what=f"the restarted recon to publish as many tiles as the {len(built)} it had built")
        report["recon/viewer/sim"] = (held, viewer["values"]["points_received"], len(w.tiles_since(killed)),
                                      sim["values"]["episode"], sim["values"]["step"])
        report["recon/viewer/sim caught up after (s)"] = round(time.monotonic() - killed, 1)
        restarts = wait_for(lambda: (v := w.last("launcher/local")["values"]).get("restarts") == 5 and v,
                            10, what="the launcher's heartbeat counting five restarts")
        assert all(restarts[f"restarts/{who}"] == 1 for who in ("router/local", "processor/local", *victims)), restarts
        # and the stack maps on: the drone's loop picks up again (the sim re-publishes a scan nobody answered)
        n = len(w.cloud())
        wait_for(lambda: len(w.cloud()) > n, 60, period=1.0, what="the map growing again after the restarts")
        print("points before/after kill -9 (router, processor); (cloud, viewer's count, tiles published again, sim "
              "episode, step) after recon+viewer+sim:", report)
        assert up.poll() is None, out()
    finally:
        if w is not None:  # also on a failure: an open zenoh session keeps pytest from exiting
            w.session.close()
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                up.kill()
    assert up.returncode == 0, out()
    assert "processor restarted (restart 1" in "".join(lines) and "router restarted (restart 1" in "".join(lines)


def test_healthcheck_passes_on_this_hosts_heartbeat_only(zenoh_router):
    """compose's health check: `aerotwin healthcheck` exits 0 on a heartbeat of an instance named after this host,
    1 (one line) when only other hosts heartbeat."""
    import socket

    import yaml

    compose = yaml.safe_load((REPO / "compose.yaml").read_text())
    test = compose["services"]["processor"]["healthcheck"]["test"]
    assert test[:3] == ["CMD", "aerotwin", "healthcheck"]
    s = client_session(zenoh_router)
    pub = s.declare_publisher(keys.health("processor", f"{socket.gethostname()}-4242"))
    stop = threading.Event()

    def beat():
        k = 0
        while not stop.is_set():
            pub.put(Health(t=time.time(), seq=k, service="processor", instance=f"{socket.gethostname()}-4242",
                           received=0, published=0, rejected=0, queue_depth=0, uptime_s=float(k)).encode())
            k += 1
            stop.wait(1.0)

    th = threading.Thread(target=beat, daemon=True)
    th.start()
    try:
        argv = [sys.executable, "-m", "aerotwin", *test[2:], *bus_argv(zenoh_router)]
        ok = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=REPO)
        assert ok.returncode == 0, ok.stdout + ok.stderr[-2000:]
        other = subprocess.run([*argv, "--instance-prefix", "another-host", "--max-age-s", "2"], capture_output=True,
                               text=True, timeout=60, cwd=REPO)
        assert other.returncode == 1 and "unhealthy: no heartbeat of */another-host*" in other.stdout, other.stdout
    finally:
        stop.set()
        th.join(2)
        s.close()
