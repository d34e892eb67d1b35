"""The processor over a real zenoh router: steps and map points per scan, map/cloud, kill -9
recovery from the store, and bad input (docs/design.md §3.3)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import REPO, bus_argv, client_session, wait_for

from aerotwin.bus_schema import Cmd, Health, MapPoints, Scan, Step, Telemetry, keys
from aerotwin.common.bus import query_all

GEO = (35.0456, -85.3097, 210.0)


class Drone:
    """A fake sim drone: telemetry at 200 Hz of a hover at a fixed spot, scans of a ground patch."""

    def __init__(self, session, fleet: str, drone: str, position=(0.0, 0.0, 20.0), velocity=(0.0, 0.0, 0.0)):
        self.fleet, self.drone = fleet, drone
        self.pos = np.array(position, float)
        self.vel = np.array(velocity, float)
        block = zenoh.CongestionControl.BLOCK
        self.tel = session.declare_publisher(keys.telemetry(fleet, drone), congestion_control=block)
        self.scan = session.declare_publisher(keys.scan(fleet, drone), congestion_control=block)
        self.t = 0.0
        self.seq = 0

    def telemetry(self, dt: float = 0.1, position=None) -> None:
        end = self.t + dt
        while self.t < end - 1e-9:
            self.t = round(self.t + 0.005, 6)
            self.pos = self.pos + self.vel * 0.005
            p = self.pos if position is None else np.asarray(position, float)
            self.tel.put(Telemetry(t=self.t, seq=self.seq, position=p, attitude=np.zeros(3), velocity=self.vel,
                                   geo_zero=GEO).encode())
            self.seq += 1

    def scan_msg(self, k: int, points: np.ndarray | None = None, t: float | None = None, shift: float = 10.0,
                 **kw) -> Scan:
        if points is None:  # a 1 m grid patch of ground 20 m below, shifted per scan: new points each time
            g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2)
            points = np.column_stack([g[:, 0] + shift * k, g[:, 1], np.full(len(g), -20.0)]).astype(np.float32)
        return Scan(t=self.t if t is None else t, seq=k, points=points, step=k, **kw)

    def send_scan(self, k: int, **kw) -> Scan:
        msg = self.scan_msg(k, **kw)
        self.scan.put(msg.encode())
        return msg


class Listener:
    def __init__(self, session, fleet: str):
        self.lock = threading.Lock()
        self.steps: list[Step] = []
        self.points: list[MapPoints] = []
        self.health: list[Health] = []
        self.subs = [
            session.declare_subscriber(keys.step(fleet, "*"), lambda s: self._add(self.steps, Step, s)),
            session.declare_subscriber(keys.map_points(fleet), lambda s: self._add(self.points, MapPoints, s)),
            session.declare_subscriber(keys.health("processor", "*"), lambda s: self._add(self.health, Health, s)),
        ]

    def _add(self, lst, cls, sample):
        with self.lock:
            lst.append(cls.decode(sample.payload.to_bytes()))

    def ready(self) -> bool:  # the second heartbeat comes after the subscriptions are declared
        with self.lock:
            return any(h.seq >= 1 for h in self.health)

    def last_health(self) -> Health:
        with self.lock:
            return self.health[-1]


def start(endpoint: str, *args: str, log=None) -> subprocess.Popen:
    """The processor as a real process; its log goes to ``log`` (a path), never to an unread pipe."""
    out = open(log, "wb") if log else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, "-m", "aerotwin.processor", *bus_argv(endpoint), "--instance", "t",
                             "--c-range", "60", *args], cwd=REPO, stdout=out, stderr=subprocess.STDOUT)


def cloud(session, fleet: str) -> np.ndarray:
    chunks = [MapPoints.decode(p) for p in query_all(session, keys.map_cloud(fleet), timeout=10.0)]
    chunks.sort(key=lambda c: c.chunk)
    assert len(chunks) == (chunks[0].chunks if chunks else 0)
    return np.concatenate([c.points for c in chunks]) if chunks else np.zeros((0, 3), np.float32)


def _rows(a: np.ndarray) -> set:
    return {tuple(r) for r in np.asarray(a, np.float32).tolist()}


@pytest.mark.parametrize("window", ["0.2", "0"])  # group commit after publishing within 0.2 s / before publishing
def test_steps_map_points_and_cloud_for_two_drones_of_a_mapping_fleet(zenoh_router, tmp_path, proc_guard, window):
    s = client_session(zenoh_router)
    lis = Listener(s, "fm")
    proc_guard.append(start(zenoh_router, "--fleet", "fm", "--store", str(tmp_path), "--delta-ob", "0.5",
                            "--fsync-window-s", window))
    wait_for(lis.ready, 30, what="processor heartbeat")
    a, b = Drone(s, "fm", "d0"), Drone(s, "fm", "d1", position=(0.0, 0.0, 20.0))
    rng = np.random.default_rng(0)
    ranges = np.where(rng.random((3, 6, 64)) < 0.5, np.inf, rng.uniform(0.1, 4.0, (3, 6, 64))).astype(np.float32)
    for k in range(3):
        a.telemetry()
        b.telemetry()
        a.send_scan(k, ranges=ranges[k])  # d0 has obstacle rangers: each step carries its scan's reading
        # d1's scan after d0's is placed: the processor serves its drones' queues in turns, not in arrival order
        wait_for(lambda: len(lis.steps) >= 2 * k + 1, 20, what=f"d0's step {k}")
        b.send_scan(k)  # the same ground as d0's: a shared map, so nothing new; no rangers
    wait_for(lambda: len(lis.steps) == 6, 20, what="six steps")
    # map/points and step are separate publications: the points of d0's three scans may land after the steps
    wait_for(lambda: sum(len(m.points) for m in lis.points) >= 300, 20, what="d0's 300 new map points")
    with lis.lock:
        by = {(st.seq, st.new_points) for st in lis.steps}
        got = np.concatenate([m.points for m in lis.points])
    news = sorted(st.new_points for st in lis.steps)
    assert news == [0, 0, 0, 100, 100, 100], by
    with lis.lock:
        for st in lis.steps:
            if st.new_points:  # d0's
                np.testing.assert_array_equal(st.ranges, ranges[st.step])
            else:
                assert st.ranges is None
    assert all(m.drone == "d0" for m in lis.points) and len(got) == 300
    m = cloud(s, "fm")
    assert _rows(m) == _rows(got)
    from aerotwin.processor.store import read_records  # every published point is in the store's log

    assert _rows(np.concatenate([r.points for r in read_records(tmp_path / "fm" / "points.log")[0]])) == _rows(got)
    s.close()
    # and `aerotwin export` from the running processor's map/cloud: LAZ in ECEF with the geographic zero
    import laspy
    import pymap3d

    from aerotwin.processor.tools import export_main

    assert export_main([*bus_argv(zenoh_router), "--fleet", "fm", "--store", "", str(tmp_path / "m.laz")]) == 0
    las = laspy.read(str(tmp_path / "m.laz"))
    enu = np.column_stack(pymap3d.ecef2enu(np.asarray(las.x), np.asarray(las.y), np.asarray(las.z), *GEO))
    np.testing.assert_allclose(np.sort(enu, axis=0), np.sort(m.astype(np.float64), axis=0), atol=2e-3)


def test_kill_9_then_restart_recovers_every_published_point(zenoh_router, tmp_path, proc_guard):
    s = client_session(zenoh_router)
    lis = Listener(s, "fk")
    p = start(zenoh_router, "--fleet", "fk", "--store", str(tmp_path), "--delta-ob", "0.5", log=tmp_path / "log")
    proc_guard.append(p)
    wait_for(lis.ready, 30, what="processor heartbeat")
    d = Drone(s, "fk", "d0", velocity=(100.0, 0.0, 0.0))  # 10 m per scan: a new patch of ground each time
    stop = threading.Event()

    def fly():
        k = 0
        while not stop.is_set() and k < 400:
            d.telemetry(0.1)
            d.send_scan(k, shift=0.0)
            k += 1
            time.sleep(0.005)

    th = threading.Thread(target=fly)
    th.start()
    wait_for(lambda: len(lis.points) >= 15, 60, what="map points before the kill")  # 2-core machine under load
    os.kill(p.pid, signal.SIGKILL)  # mid-run: scans still streaming
    p.wait(10)
    time.sleep(0.3)
    stop.set()
    th.join()
    with lis.lock:
        published = np.concatenate([m.points for m in lis.points])
    assert len(published) >= 1500
    lis2 = Listener(s, "fk")
    proc_guard.append(start(zenoh_router, "--fleet", "fk", "--store", str(tmp_path), "--delta-ob", "0.5"))
    wait_for(lis2.ready, 30, what="restarted processor heartbeat")
    recovered = cloud(s, "fk")
    assert _rows(published) <= _rows(recovered)
    # and the recovered map still filters: the first scan again brings nothing new
    d.vel[:] = 0.0
    d.pos = np.array([10.0, 0.0, 20.0])
    d.telemetry(0.2, position=d.pos)  # back over the second patch (the Kalman filter relocates there)
    d.telemetry(0.1)
    d.send_scan(0, shift=0.0)
    wait_for(lambda: lis2.steps, 20, what="a step after restart")
    assert lis2.steps[-1].new_points == 0
    s.close()


def test_bad_input_is_logged_counted_and_loses_nothing(zenoh_router, tmp_path, proc_guard):
    s = client_session(zenoh_router)
    lis = Listener(s, "fb")
    p = start(zenoh_router, "--fleet", "fb", "--store", str(tmp_path), "--delta-ob", "0.5", "--c-range", "100",
              log=tmp_path / "log")
    proc_guard.append(p)
    wait_for(lis.ready, 30, what="processor heartbeat")
    d = Drone(s, "fb", "d0")
    d.send_scan(0)  # 1. a scan before any telemetry
    d.telemetry()
    d.send_scan(1)  # good: 100 points
    wait_for(lambda: len(lis.points) == 1, 20, what="the good scan's points")
    nan = d.scan_msg(2).points.copy()
    nan[3] = np.nan
    d.scan.put(Scan(t=d.t, seq=2, points=nan, step=2).encode())  # 2. NaN points
    d.scan.put(b"\x93garbage")  # 3. does not decode
    d.send_scan(3, points=np.zeros((0, 3), np.float32))  # 4. empty scan: counted, still a step
    d.tel.put(Telemetry(t=d.t - 1.0, seq=0, position=d.pos, attitude=np.zeros(3), velocity=np.zeros(3),
                        geo_zero=GEO).encode())  # 5. out-of-order telemetry
    d.tel.put(Telemetry(t=d.t + 0.005, seq=0, position=d.pos + [300, 0, 0], attitude=np.zeros(3),
                        velocity=np.zeros(3), geo_zero=GEO).encode())  # 6. a telemetry jump
    d.t += 0.005
    d.telemetry()
    d.send_scan(4, t=d.t - 0.3)  # 7. a scan older than the previous one
    d.send_scan(5)  # good again
    wait_for(lambda: len(lis.points) == 2, 20, what="the second good scan's points")

    def counted():
        h = lis.last_health()
        v = h.values
        want = ("bad/scan_before_telemetry", "bad/scan_empty", "bad/telemetry_out_of_order", "bad/telemetry_jump",
                "bad/scan_out_of_order")
        return h if all(v.get(k, 0) >= 1 for k in want) and h.rejected >= 5 else None

    h = wait_for(counted, 10, what="every bad input counted")
    assert p.poll() is None  # still up
    with lis.lock:
        assert [st.step for st in lis.steps] == [1, 3, 5] and lis.steps[1].new_points == 0
    m = cloud(s, "fb")
    assert len(m) == 200 and h.values["map_points"] == 200  # nothing accepted lost, nothing bad let in
    s.close()
    p.send_signal(signal.SIGTERM)
    p.wait(15)
    err = (tmp_path / "log").read_text()
    for reason in ("no telemetry yet", "NaN", "not valid msgpack", "has no points", "is not newer",
                   "jumps more than", "is older than the previous scan"):
        assert reason in err, reason


def test_training_fleet_maps_reset_with_each_episode_serving_every_fleet(zenoh_router, proc_guard):
    s = client_session(zenoh_router)
    lis = Listener(s, "ft")
    proc_guard.append(start(zenoh_router, "--fleet", "*", "--training", "--delta-ob", "0.5", "--store", ""))
    wait_for(lis.ready, 30, what="processor heartbeat")
    a, b = Drone(s, "ft", "a"), Drone(s, "ft", "b")
    for d in (a, b):
        d.telemetry()
        d.send_scan(0, reset=True, episode=1)
        d.telemetry()
        d.send_scan(1, episode=1)  # a new patch
        d.telemetry()
        d.send_scan(0, reset=True, episode=2)  # new episode: the first patch is new again
    wait_for(lambda: len(lis.steps) == 6, 20, what="six steps")
    with lis.lock:
        assert [st.new_points for st in lis.steps] == [100] * 6  # own maps per drone, reset per episode
    # '*' serves fleets as they appear, map/cloud included: the current episode's map of each drone
    chunks = [MapPoints.decode(p) for p in query_all(s, keys.map_cloud("ft"), timeout=10.0)]
    assert sum(len(c.points) for c in chunks) == 200
    names = chunks[0].drone_names
    assert sorted(names[str(i)] for i in np.unique(np.concatenate([c.drone_ids for c in chunks]))) == ["a", "b"]
    s.close()


def test_with_the_real_lock_step_sim_across_an_episode_reset(zenoh_router, tmp_path, proc_guard):
    """The sim restarts its clock at 0 at a new start on a reset: the processor follows, rejecting nothing."""
    pytest.importorskip("pybullet")
    s = client_session(zenoh_router)
    lis = Listener(s, "fs")
    proc_guard.append(start(zenoh_router, "--fleet", "fs", "--training", "--store", "", "--c-range", "10",
                            log=tmp_path / "proc.log"))
    wait_for(lis.ready, 30, what="processor heartbeat")
    sim_log = open(tmp_path / "sim.log", "wb")
    proc_guard.append(subprocess.Popen([sys.executable, "-m", "aerotwin.sim", *bus_argv(zenoh_router), "--fleet", "fs",
                                        "--drone", "d0", "--run", "lockstep", "--noise", "consumer-gps",
                                        "--republish-s", "0.5"], cwd=REPO, stdout=sim_log, stderr=subprocess.STDOUT))
    cmd = s.declare_publisher(keys.cmd("fs", "d0"), congestion_control=zenoh.CongestionControl.BLOCK)
    plan = [0, 2, 1, 3, "reset", 0, 2]  # actions, one per step; a reset cmd in between
    seen: list[tuple[int, int, int]] = []
    sent, sent_at = None, 0.0
    end = time.monotonic() + 60
    while time.monotonic() < end and len(seen) < len(plan) + 1:
        with lis.lock:
            last = lis.steps[-1] if lis.steps else None
        if last is not None and (not seen or seen[-1][:2] != (last.episode, last.step)):
            seen.append((last.episode, last.step, last.new_points))
            if len(seen) <= len(plan):
                a = plan[len(seen) - 1]
                sent = (Cmd(t=0.0, seq=len(seen), action=-1, reset=True, step=last.step) if a == "reset" else
                        Cmd(t=0.0, seq=len(seen), action=a, step=last.step + 1)).encode()
                cmd.put(sent)
                sent_at = time.monotonic()
        elif sent is not None and time.monotonic() - sent_at > 1.0:  # lost in routing: answer the re-published scan
            cmd.put(sent)
            sent_at = time.monotonic()
        time.sleep(0.05)
    assert [e for e, _, _ in seen] == [1] * 5 + [2] * 3, seen
    assert [st for _, st, _ in seen] == [0, 1, 2, 3, 4, 0, 1, 2]
    assert seen[0][2] > 0 and seen[5][2] > 0  # a new episode's map starts empty: its first scan is all new
    with lis.lock:  # the sim's obstacle-ranger reading rides each scan into its step (aerotwin.core.rangers)
        ranges = [st.ranges for st in lis.steps]
    assert all(r is not None and r.shape == (6, 64) for r in ranges), [None if r is None else r.shape for r in ranges]
    r = np.stack(ranges)
    assert (((r > 0) & (r <= 4.0)) | np.isposinf(r)).all()  # a distance within the 4 m range, or no return
    h = lis.last_health()
    assert h.rejected == 0, h.last_error
