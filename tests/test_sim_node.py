"""The sim on a real zenoh router: lock-step (first scan, one step per cmd, 200 Hz telemetry between,
reset, re-publish when idle), bad cmds rejected and counted without desynchronising the episode,
free-running at a rate, and two sims side by side."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from aerotwin.bus_schema import Cmd, Health, Scan, Telemetry, keys
from conftest import bus_argv, client_session, wait_for
from aerotwin.common.runtime import Node
from aerotwin.sim.config import SimConfig
from aerotwin.sim.node import SimNode
from aerotwin.sim.simulator import make_simulator


class Listener:
    def __init__(self, session, fleet, drone):
        self.scans: list[Scan] = []
        self.raw: list[bytes] = []
        self.tel: list[Telemetry] = []
        self.health: list[Health] = []
        self.lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(keys.scan(fleet, drone), self._scan),
            session.declare_subscriber(keys.telemetry(fleet, drone), self._tel),
            session.declare_subscriber(keys.health("sim", "*"), self._health),
        ]

    def _scan(self, s):
        b = s.payload.to_bytes()
        with self.lock:
            self.raw.append(b)
            self.scans.append(Scan.decode(b))

    def _tel(self, s):
        with self.lock:
            self.tel.append(Telemetry.decode(s.payload.to_bytes()))

    def _health(self, s):
        with self.lock:
            self.health.append(Health.decode(s.payload.to_bytes()))


def start_sim(endpoint, *args):
    cfg = SimConfig.from_args(bus_argv(endpoint) + ["--instance", "t"] + list(args), env={})
    sim = make_simulator(cfg.city_seed, cfg.city_file, cfg.city_size, cfg.lidar, cfg.noise, cfg.c_step, cfg.speed,
                         cfg.radius, cfg.telemetry_hz, cfg.seed, cfg.altitude_lock)
    node = Node("sim", cfg, install_signals=False)
    SimNode(node, sim, cfg)
    return node, sim, cfg


def stop_sim(node, sim):
    node.close()
    sim.close()


@pytest.fixture
def bus(zenoh_router):
    s = client_session(zenoh_router)
    yield zenoh_router, s
    s.close()


def test_lockstep_steps_rejects_and_resets(bus):
    ep, s = bus
    lis = Listener(s, "f1", "d0")
    cmd_pub = s.declare_publisher(keys.cmd("f1", "d0"))
    time.sleep(0.3)  # let the subscribers reach the router before the first scan goes out
    node, sim, cfg = start_sim(ep, "--fleet", "f1", "--drone", "d0", "--noise", "sbas", "--republish-s", "30")
    try:
        wait_for(lambda: lis.scans, what="the first scan")
        first = lis.scans[0]
        assert first.reset and first.step == 0 and first.episode == 1
        assert first.eval_truth_pose is not None
        np.testing.assert_allclose(first.mount_offset, sim.lidar.mount_offset)
        n_tel = len(lis.tel)

        cmd_pub.put(Cmd(t=0.0, seq=0, action=0, step=1).encode())  # asks for step 1
        wait_for(lambda: len(lis.scans) >= 2, what="the scan of step 1")
        s1 = lis.scans[1]
        assert s1.step == 1 and not s1.reset and s1.episode == 1
        wait_for(lambda: len(lis.tel) >= n_tel + 1, what="telemetry of the step")
        assert len(lis.tel) == n_tel + 1  # one block per step, not a message per sample
        tel = lis.tel[n_tel]
        ts = tel.times
        assert len(ts) >= 100  # C_step at the cruise speed: 0.5 s of motion
        np.testing.assert_allclose(np.diff(ts), 1 / 200, atol=1e-9)  # 200 Hz of sim time
        assert ts[-1] == pytest.approx(s1.t) and tel.t == ts[-1]
        truth = tel.eval_truth_position
        np.testing.assert_allclose(truth[-1], s1.eval_truth_pose[:3])
        np.testing.assert_allclose(s1.eval_truth_pose[:3] - first.eval_truth_pose[:3], [cfg.c_step, 0, 0])
        meas = tel.position
        assert np.abs(meas - truth).max() > 0  # sbas: telemetry is the noisy measurement
        assert tel.fix == 2 and tel.geo_zero == tuple(cfg.geo_zero)

        # Bad cmds: garbage, unknown actions, out-of-order steps. None moves the drone.
        before = node.counters.rejected
        cmd_pub.put(b"\x00garbage")
        cmd_pub.put(Cmd(t=0.0, seq=1, action=9, step=2).encode())
        cmd_pub.put(Cmd(t=0.0, seq=2, action=-3, step=2).encode())
        cmd_pub.put(Cmd(t=0.0, seq=3, action=2, step=0).encode())  # stale
        cmd_pub.put(Cmd(t=0.0, seq=4, action=2, step=5).encode())  # from the future
        # A resent cmd (the one that produced step 1) is not bad input, and not a new step either.
        cmd_pub.put(Cmd(t=0.0, seq=0, action=0, step=1).encode())
        wait_for(lambda: node.counters.rejected >= before + 5, what="five rejections")
        wait_for(lambda: node.values.get("duplicate_cmds") == 1, what="the duplicate counted")
        time.sleep(0.2)
        assert len(lis.scans) == 2 and sim.step_index == 1 and node.counters.rejected == before + 5
        cmd_pub.put(Cmd(t=0.0, seq=5, action=2, step=2).encode())
        wait_for(lambda: len(lis.scans) >= 3, what="the scan of step 2")
        assert lis.scans[2].step == 2
        np.testing.assert_allclose(lis.scans[2].eval_truth_pose[:3] - s1.eval_truth_pose[:3], [0, cfg.c_step, 0])
        wait_for(lambda: any(h.rejected >= before + 5 for h in lis.health), what="rejections in the heartbeat")

        cmd_pub.put(Cmd(t=0.0, seq=6, action=-1, reset=True, seed=11).encode())
        cmd_pub.put(Cmd(t=0.0, seq=6, action=-1, reset=True, seed=11).encode())  # resent: one new episode only
        wait_for(lambda: len(lis.scans) >= 4, what="the reset scan")
        wait_for(lambda: node.values.get("duplicate_cmds") == 2, what="the resent reset counted")
        assert len(lis.scans) == 4 and sim.episode == 2
        r = lis.scans[3]
        assert r.reset and r.step == 0 and r.episode == 2 and not r.collision
        assert sim.drone.free(r.eval_truth_pose[:3])
        assert r.t > lis.scans[2].t  # sim time never runs backwards across episodes
        wait_for(lambda: lis.tel[-1].t == r.t, what="the reset's telemetry sample")
    finally:
        stop_sim(node, sim)


def test_lockstep_republishes_when_no_cmd_comes(bus):
    ep, s = bus
    lis = Listener(s, "f2", "d0")
    time.sleep(0.3)  # let the subscribers reach the router before the first scan goes out
    node, sim, _ = start_sim(ep, "--fleet", "f2", "--republish-s", "0.5")
    try:
        wait_for(lambda: len(lis.raw) >= 3, timeout=10, what="re-published scans")
        assert lis.raw[1] == lis.raw[0] == lis.raw[2]  # the same scan, byte for byte (same seq)
        # each time after its pose (the telemetry sample at capture), for a processor that joined late
        assert len(lis.tel) >= 3 and {m.t for m in lis.tel} == {lis.scans[0].t}
    finally:
        stop_sim(node, sim)


def test_free_running_and_two_sims_side_by_side(bus):
    ep, s = bus
    a, b = Listener(s, "f3", "a"), Listener(s, "f3", "b")
    time.sleep(0.3)  # let the subscribers reach the router before the first scan goes out
    na, sa, cfg = start_sim(ep, "--fleet", "f3", "--drone", "a", "--run", "free", "--rate", "10")
    nb, sb, _ = start_sim(ep, "--fleet", "f3", "--drone", "b", "--run", "free", "--rate", "10", "--seed", "5")
    try:
        wait_for(lambda: len(a.scans) >= 3 and len(b.scans) >= 3, what="free-running scans of both sims")
        pa = [m.eval_truth_pose[:3] for m in a.scans[:3]]
        np.testing.assert_allclose(pa[1], pa[0])  # no cmd: hover
        s.put(keys.cmd("f3", "a"), Cmd(t=0.0, seq=0, action=4, step=123).encode())  # +z, step ignored when free
        wait_for(lambda: any(m.eval_truth_pose[2] > pa[0][2] + 1.0 for m in a.scans), what="a climbs")
        steps = [m.step for m in a.scans]
        assert steps == sorted(steps) and len(set(steps)) == len(steps)
        # b never got a cmd: it hovers where it started, a different start (other seed).
        zb = {round(m.eval_truth_pose[2], 9) for m in b.scans}
        assert len(zb) == 1
        assert not np.allclose(b.scans[0].eval_truth_pose[:3], a.scans[0].eval_truth_pose[:3])
    finally:
        stop_sim(na, sa)
        stop_sim(nb, sb)


def test_episode_cap_starts_a_new_episode(bus):
    ep, s = bus
    lis = Listener(s, "f4", "d0")
    time.sleep(0.3)  # let the subscribers reach the router before the first scan goes out
    node, sim, _ = start_sim(ep, "--fleet", "f4", "--episode-steps", "2", "--republish-s", "30")
    try:
        wait_for(lambda: lis.scans, what="the first scan")
        for k in range(3):
            s.put(keys.cmd("f4", "d0"), Cmd(t=0.0, seq=k, action=6, step=k + 1).encode())
            wait_for(lambda: len(lis.scans) >= k + 2, what=f"scan {k + 1}")
        assert [(m.episode, m.step, m.reset) for m in lis.scans] == [(1, 0, True), (1, 1, False), (1, 2, False),
                                                                      (2, 0, True)]
    finally:
        stop_sim(node, sim)


def test_service_process_runs_and_stops_cleanly(zenoh_router):
    """`python -m aerotwin.sim` on the router: its first scan arrives; SIGINT stops it with status 0."""
    import signal
    import subprocess
    import sys

    from conftest import REPO

    s = client_session(zenoh_router)
    lis = Listener(s, "f5", "d9")
    time.sleep(0.3)
    proc = subprocess.Popen([sys.executable, "-m", "aerotwin.sim", *bus_argv(zenoh_router), "--fleet", "f5",
                             "--drone", "d9", "--lidar", "rplidar-a2", "--noise", "consumer-gps"], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: lis.scans or proc.poll() is not None, timeout=30, what="the service's first scan")
        assert proc.poll() is None, proc.stderr.read()
        assert lis.scans[0].reset and lis.tel[-1].fix == 1
        wait_for(lambda: lis.health, timeout=5, what="a heartbeat")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        s.close()


def test_main_help_is_fast_and_works():
    import subprocess
    import sys

    from conftest import REPO

    out = subprocess.run([sys.executable, "-m", "aerotwin.sim", "--help"], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and "--city-seed" in out.stdout and "--episode-steps" in out.stdout
