"""Graceful overload (issue 32): a real processor process on a real zenoh router, fed scans several times faster
than it places them, keeps its queue bounded, places each drone's newest scans within the age bound, counts
every scan it did not place, and is current again once the load drops.

The oracle is what the test sent against what came out: every scan carries one marker point at a lattice site of
its own (nothing else lands there), so each placed scan gives exactly one MapPoints holding it; sent = placed
(seen on the bus) + counted (the heartbeat's ``dropped``). Rates and deadlines come from the processor's rate,
measured here first."""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh
from conftest import client_session, wait_for

from aerotwin.bus_schema import Health, MapPoints, Scan, Telemetry, keys

from test_processor_node import GEO, start

FLEET = "ov"
MAX_SCANS = 4  # --max-scans-per-drone
MAX_AGE_S = 1.5  # --max-scan-age-s
MAX_QUEUE = 64  # --max-queue: telemetry past it makes the bus wait
BULK = 20_000  # points a scan, in one box below the drone: the novelty filter's work (soon nothing new there)
K = 20  # telemetry samples a block (0.1 s at 200 Hz), one block before each scan, as the sim sends them
HOVER = np.array([0.0, 0.0, 20.0])


class Drone:
    """A drone hovering at HOVER that sends one telemetry block and one scan per call of :meth:`send`."""

    def __init__(self, session, name: str, index: int, rng: np.random.Generator, bulk: int = BULK):
        block = zenoh.CongestionControl.BLOCK
        self.name, self.index, self.rng, self.bulk = name, index, rng, bulk
        self.tel = session.declare_publisher(keys.telemetry(FLEET, name), congestion_control=block)
        self.scan = session.declare_publisher(keys.scan(FLEET, name), congestion_control=block)
        self.k = 0
        self.sent: dict[float, float] = {}  # scan t -> monotonic time it was sent

    def marker(self) -> np.ndarray:
        """This scan's lattice site (1 m spacing, above the drone, 5-15 m up): unique per (drone, scan)."""
        j = self.index * 2601 * 3 + self.k
        x, y, z = j % 51 - 25, (j // 51) % 51 - 25, 5 + (j // 2601) % 11
        return np.array([[x, y, z]], np.float32)

    def payloads(self) -> tuple[bytes, bytes, float]:
        """The next telemetry block and scan (encoded) and the scan's time."""
        t0 = self.k * 0.1
        times = np.round(t0 + 0.005 * np.arange(1, K + 1), 6)
        tel = Telemetry(t=float(times[-1]), seq=self.k, times=times, position=np.tile(HOVER, (K, 1)),
                        attitude=np.zeros((K, 3)), velocity=np.zeros((K, 3)), geo_zero=GEO).encode()
        bulk = self.rng.uniform([-15, -15, -20], [15, 15, -12], (self.bulk, 3)).astype(np.float32)
        t = float(times[-1])
        scan = Scan(t=t, seq=self.k, points=np.vstack([bulk, self.marker()]), step=self.k).encode()
        self.k += 1
        return tel, scan, t

    def send(self) -> float:
        tel, scan, t = self.payloads()
        self.tel.put(tel)
        self.scan.put(scan)
        self.sent[t] = time.monotonic()
        return t


class Watch:
    """Map points (drone, scan t) -> when they came, and the processor's heartbeats."""

    def __init__(self, session):
        self.lock = threading.Lock()
        self.placed: dict[tuple[str, float], float] = {}
        self.duplicates = 0
        self.health: list[Health] = []
        self.subs = [session.declare_subscriber(keys.map_points(FLEET), self._points),
                     session.declare_subscriber(keys.health("processor", "t"), self._health)]

    def _points(self, sample) -> None:
        m = MapPoints.decode(sample.payload.to_bytes())
        with self.lock:
            if (m.drone, m.t) in self.placed:
                self.duplicates += 1
            self.placed[(m.drone, m.t)] = time.monotonic()

    def _health(self, sample) -> None:
        with self.lock:
            self.health.append(Health.decode(sample.payload.to_bytes()))

    def has(self, drone: Drone, t: float) -> bool:
        with self.lock:
            return (drone.name, t) in self.placed

    def last(self) -> Health | None:
        with self.lock:
            return self.health[-1] if self.health else None


def test_a_processor_fed_faster_than_it_places_stays_bounded_current_and_counts_every_scan(
        zenoh_router, tmp_path, proc_guard):
    s = client_session(zenoh_router)
    watch = Watch(s)
    proc_guard.append(start(zenoh_router, "--fleet", FLEET, "--store", "", "--delta-ob", "0.5",
                            "--max-scans-per-drone", str(MAX_SCANS), "--max-scan-age-s", str(MAX_AGE_S),
                            "--max-queue", str(MAX_QUEUE), log=tmp_path / "processor.log"))
    wait_for(lambda: (h := watch.last()) is not None and h.seq >= 1, 60, what="the processor's heartbeat")
    rng = np.random.default_rng(32)

    # 1. Its rate: one drone's scans with at most MAX_SCANS - 1 waiting (none dropped), 30 of them after a warm-up.
    probe = Drone(s, "m", 9, rng)
    time.sleep(0.5)  # the new publishers routed
    for _ in range(3):
        t = probe.send()
        wait_for(lambda: watch.has(probe, t), 30, what="a warm-up scan's map points")
    t0, n = time.monotonic(), 30
    for _ in range(n):
        wait_for(lambda: sum(not watch.has(probe, t) for t in probe.sent) < MAX_SCANS - 1, 30,
                 what="the probe's scans placed", period=0.002)
        probe.send()
    wait_for(lambda: all(watch.has(probe, t) for t in probe.sent), 30, what="every probe scan placed", period=0.002)
    rate = n / (time.monotonic() - t0)  # scans/s

    # 2. Overload: three drones at 4x that rate together, for 6 s.
    drones = [Drone(s, f"d{i}", i, rng) for i in range(3)]
    time.sleep(0.5)
    start_t, period, sent = time.monotonic(), 1.0 / (4 * rate), 0
    while time.monotonic() - start_t < 6.0:
        drones[sent % 3].send()
        sent += 1
        time.sleep(max(0.0, start_t + sent * period - time.monotonic()))
    injected = sent / (time.monotonic() - start_t)
    # at least twice what it places (the sender shares the 2 cores: on a busy machine it reached 2.98x of a 4x aim)
    assert injected >= 2 * rate, f"the sender reached only {injected:.1f} scans/s against the processor's {rate:.1f}"
    overload_end = time.monotonic()

    # Each drone's newest scan is placed (its newest always is), and the queue drains.
    round_s = len(drones) / rate  # one scan of every drone
    drain_s = MAX_AGE_S + (MAX_SCANS + 1) * round_s
    for d in drones:
        newest = max(d.sent)
        wait_for(lambda: watch.has(d, newest), drain_s + 30, what=f"{d.name}'s newest scan")
    wait_for(lambda: (h := watch.last()) is not None and h.queue_depth == 0 and h.t > time.time() - 1.0,
             drain_s + 30, what="an empty queue after the overload")
    drained_s = time.monotonic() - overload_end

    # 3. Load drops: 3 drones at a third of its rate together; every scan is placed, promptly.
    before = watch.last().dropped
    calm = []
    for k in range(9):
        d = drones[k % 3]
        calm.append((d, d.send()))
        time.sleep(1.0 / (rate / 3))
    for d, t in calm:
        wait_for(lambda: watch.has(d, t), 30, what=f"{d.name}'s scan t={t} after the load dropped")
    wait_for(lambda: watch.last().queue_depth == 0 and watch.last().t > time.time() - 1.0, 30, what="idle")
    time.sleep(1.5)  # one more heartbeat after the last placement
    h = watch.last()

    # The oracle: every scan sent was placed (its marker on the bus) or counted, none both, none twice.
    with watch.lock:
        placed = dict(watch.placed)
        beats = list(watch.health)
    everyone = [probe, *drones]
    sent_keys = {(d.name, t) for d in everyone for t in d.sent}
    assert set(placed) <= sent_keys and watch.duplicates == 0
    counted = sum(v for k, v in h.values.items() if k.startswith(f"dropped/{FLEET}/"))
    assert h.dropped == counted and counted > 0, h.values
    assert len(sent_keys) == len(placed) + h.dropped, (len(sent_keys), len(placed), h.values)
    assert h.dropped == before, "a scan was dropped after the load dropped"
    assert not any(k.startswith("bad/") and v for k, v in h.values.items()), h.values  # every scan had its pose
    # Bounded: the stated bound (non-droppable messages ≤ --max-queue, each drone's waiting scans ≤ its cap).
    depth = max(b.queue_depth for b in beats)
    assert depth <= MAX_QUEUE + (len(everyone)) * MAX_SCANS, depth
    assert any(b.behind for b in beats) and "newest always placed" in next(b.behind for b in beats if b.behind)
    # Current: each drone was served throughout, and every scan it placed had waited no longer than the age bound
    # plus what the scans ahead of it cost (the cap of its own and one round of the others').
    bound = MAX_AGE_S + (MAX_SCANS + 1) * round_s + 0.5
    for d in drones:
        lat = [placed[(d.name, t)] - sent_t for t, sent_t in d.sent.items() if (d.name, t) in placed]
        assert len(lat) >= 6, f"{d.name} placed only {len(lat)} scans of {len(d.sent)} in 6 s of overload"
        assert max(lat) <= bound, (d.name, max(lat), bound, rate)
    assert max(b.oldest_wait_s for b in beats) <= bound
    assert drained_s <= drain_s + 5.0, (drained_s, drain_s)
    s.close()


def test_a_replay_as_fast_as_possible_paces_itself_on_the_processor_and_loses_no_scan(
        zenoh_router, tmp_path, proc_guard):
    """``aerotwin replay --speed 0`` into a processor with its default overload limits: every scan placed (its
    marker on the bus), none dropped. The control, in the same run: the same kind of recording replayed at
    --speed 1e6 (unpaced, as fast as the bus takes it) loses scans to the mapping policy, so the load is real."""
    from aerotwin.common.runtime import Node
    from aerotwin.field.mcap_io import McapRecorder, ReplayConfig, replay

    s = client_session(zenoh_router)
    watch = Watch(s)
    proc_guard.append(start(zenoh_router, "--fleet", FLEET, "--store", "", "--delta-ob", "0.5",
                            log=tmp_path / "processor.log"))
    wait_for(lambda: (h := watch.last()) is not None and h.seq >= 1, 60, what="the processor's heartbeat")
    rng = np.random.default_rng(33)
    n = 64  # scans per drone: twice the processor's 32 a drone (its --max-scans-per-drone default)

    def record(path, names, base):
        drones = [Drone(s, name, base + i, rng, bulk=5000) for i, name in enumerate(names)]
        rec, scans = McapRecorder(path), []
        for k in range(n):
            for d in drones:
                tel, scan, t = d.payloads()
                rec.add(keys.telemetry(FLEET, d.name), tel, int(t * 1e9) - 1000)
                rec.add(keys.scan(FLEET, d.name), scan, int(t * 1e9))
                scans.append((d.name, t))
        rec.close()
        return scans

    def play(path, speed):
        from conftest import bus_argv

        cfg = ReplayConfig.from_args([str(path), *bus_argv(zenoh_router), "--speed", str(speed)])
        with Node("replay", cfg, install_signals=False) as node:
            time.sleep(0.3)
            return replay(cfg, node)

    def placed(scans):
        with watch.lock:
            return sum(k in watch.placed for k in scans)

    def settled():
        h = watch.last()
        return h is not None and h.queue_depth == 0 and h.t > time.time() - 1.0

    control = record(tmp_path / "control.mcap", ["a0", "a1"], 20)
    paced = record(tmp_path / "paced.mcap", ["b0", "b1"], 22)
    try:
        assert play(tmp_path / "control.mcap", 1e6) == 4 * n
        # the ledger: every control scan placed (its marker on the bus) or counted (the heartbeat's dropped)
        wait_for(lambda: settled() and placed(control) + watch.last().dropped == len(control), 120,
                 progress=lambda: placed(control),
                 what=lambda: f"the unpaced replay's scans placed or counted: {placed(control)} placed, "
                              f"{watch.last().dropped} dropped of {len(control)}")
        dropped = watch.last().dropped
        assert dropped > 0, "the unpaced replay did not overload the processor: the control shows nothing"
        assert play(tmp_path / "paced.mcap", 0) == 4 * n
        wait_for(lambda: placed(paced) == len(paced), 120, progress=lambda: placed(paced),
                 what=lambda: f"every paced scan placed ({placed(paced)} of {len(paced)})")
        wait_for(settled, 30, what="idle")
        time.sleep(1.5)  # one more heartbeat
        assert watch.last().dropped == dropped, watch.last().values  # none of the paced replay's scans dropped
    finally:
        s.close()


def test_lane_intake_keeps_each_lanes_order_bounds_and_newest_against_a_ledger():
    """LaneIntake alone, driven by random offers and takes (several seeds): the ledger of what was offered is the
    oracle. Every message is handed on, dropped (counted) or still waiting, never two of these; a lane's messages
    come out in the order they went in; no lane ever holds more than its cap of droppable messages; nothing that is
    not droppable is dropped; a droppable message handed on had waited no longer than the age bound unless it was
    its lane's newest; and each lane's newest droppable message is handed on."""
    from aerotwin.common.runtime import Item, LaneIntake

    stop = threading.Event()
    for seed in range(5):
        rng = np.random.default_rng(seed)
        q = LaneIntake(lambda k: None if k.startswith("skip") else k.split("/")[0], lambda k: k.endswith("/scan"),
                       max_per_lane=3, max_age_s=1.0, maxsize=10_000, policy="test", ends_turn=None)
        offered, out, lane_of = [], [], {}
        for i in range(3000):
            if rng.random() < 0.55:
                lane = f"l{rng.integers(3)}"
                kind = "skip" if rng.random() < 0.05 else ("scan" if rng.random() < 0.5 else "tel")
                key = f"skip/{i}" if kind == "skip" else f"{lane}/{i}/{kind}"
                age = float(rng.uniform(0.0, 2.0))
                q.offer(Item(b"", key, "", time.monotonic() - age), stop)
                if kind != "skip":
                    offered.append(key)
                    lane_of[key] = lane
                    assert max(q.droppables.values(), default=0) <= 3
            else:
                newest = {ln: next((it.key for it, d, _ in reversed(dq) if d), None) for ln, dq in q.lanes.items()}
                it = q.take(0.0)
                if it is not None:
                    newest = newest[lane_of[it.key]] == it.key
                    assert not it.key.endswith("/scan") or newest or time.monotonic() - it.arrived <= 1.0 + 0.05
                    out.append(it.key)
        while (it := q.take(0.0)) is not None:
            out.append(it.key)
        handed = set(out)
        assert len(handed) == len(out) and handed <= set(offered)
        dropped = set(offered) - handed
        assert all(k.endswith("/scan") for k in dropped)  # telemetry never
        assert len(dropped) == q.dropped["count"] + q.dropped["age"] and q.depth() == 0 and q.skipped > 0
        for ln in ("l0", "l1", "l2"):
            mine = [k for k in out if lane_of[k] == ln]
            assert mine == [k for k in offered if lane_of[k] == ln and k in handed]  # in order
            scans = [k for k in offered if lane_of[k] == ln and k.endswith("/scan")]
            assert scans[-1] in out  # its newest


def test_the_viewers_health_panel_marks_a_service_that_is_behind():
    """On a real viser page: a service whose heartbeat names a policy it applied (``behind``), or whose oldest
    waiting message is older than the bound, is marked and says why; one that keeps up is not."""
    from conftest import free_port

    from aerotwin.viewer.scene import Page
    from aerotwin.viewer.twin import BEHIND_WAIT_S, Twin

    tw = Twin(tile_size=20.0, point_budget=10**6, chunks_per_tile=8, height_range=(0, 40), color_by="height",
              trajectory_step=0.5, trajectory_len=100, rng=np.random.default_rng(0))
    beat = dict(t=0.0, seq=0, received=10, published=5, rejected=0, queue_depth=3, uptime_s=9.0)
    tw.add_health(Health(service="processor", instance="local", dropped=40, oldest_wait_s=1.9,
                         behind="city: keep the map current: dropped 40 by age", **beat), 10.0)
    tw.add_health(Health(service="viewer", instance="local", oldest_wait_s=BEHIND_WAIT_S + 2.0, **beat), 10.0)
    tw.add_health(Health(service="recon", instance="local", oldest_wait_s=0.1, **beat), 10.0)
    page = Page("127.0.0.1", free_port(), 0.25)
    try:
        page.render(tw, True, "3 services heard", 10.5, 3.0)
        md = page.health_md.content
    finally:
        page.close()
    rows = {ln.split("|")[1].strip(): ln for ln in md.splitlines() if ln.startswith("| ") and "/" in ln.split("|")[1]}
    assert "behind" in rows["processor/local ⏳ behind"] and "| 40 |" in rows["processor/local ⏳ behind"]
    assert "viewer/local ⏳ behind" in rows and "recon/local" in rows
    assert "**processor/local is behind**: city: keep the map current: dropped 40 by age" in md
    assert f"oldest waiting message {BEHIND_WAIT_S + 2.0:.0f} s old" in md


def test_up_says_when_a_service_starts_dropping_and_when_it_is_current_again(zenoh_router, caplog):
    """The launcher's watch (capacity.OverloadWatch) on a real bus: heartbeats published by another session. A line
    when the processor starts dropping, none for the next beats within the minute, one when it is current again; and
    the measured rates line from the sims' and the processor's counters (the oracle: the counts the beats carry)."""
    import logging

    from aerotwin.common.capacity import OverloadWatch

    s, pub_s = client_session(zenoh_router), client_session(zenoh_router)
    watch = OverloadWatch(s, every_s=60.0, measure_s=1.0)
    time.sleep(0.5)  # the subscription routed
    beat = dict(t=0.0, received=0, published=0, rejected=0, queue_depth=0, uptime_s=1.0)

    def put(service, instance, seq, **kw):
        pub_s.put(keys.health(service, instance), Health(service=service, instance=instance, seq=seq,
                                                         **beat, **kw).encode())

    with caplog.at_level(logging.INFO, logger="aerotwin.up"):
        for seq in range(3):
            put("sim", "d0", seq, values={"scans": 10 * seq})
            put("processor", "local", seq, values={"scans_placed": 8 * seq}, dropped=5 * seq,
                behind="city: keep the map current: dropped 5 by count", oldest_wait_s=1.2)
            time.sleep(0.6)
        put("processor", "local", 3, values={"scans_placed": 30}, dropped=15)
        wait_for(lambda: any("current again" in r.message for r in caplog.records), 10, what="the 'current again' line")
    lines = [r.message for r in caplog.records]
    assert sum("processor/local starts dropping" in ln for ln in lines) == 1, lines
    assert not any("still behind" in ln for ln in lines)
    assert any("keep the map current: dropped 5 by count" in ln for ln in lines)
    measured = [ln for ln in lines if ln.startswith("capacity (measured")]
    assert len(measured) == 1 and "1 drones sent" in measured[0] and "it drops the oldest scans" in measured[0]
    s.close()
    pub_s.close()


def test_the_capacity_advice_adds_up():
    """The start-up estimate's arithmetic: M processors are the fewest whose capacity covers the demand, the drones
    at full rate the most whose demand one processor covers, and a LiDAR it names fits by points a scan."""
    from aerotwin.common.capacity import DEPLOY_STEPS_PER_S, PRESETS, Estimate, advice

    for ms, drones in ((5.0, 2), (20.0, 4), (20.0, 8), (60.0, 8)):
        cap = 0.7 * 1000.0 / ms
        e = Estimate("vlp16", ms, 25_000, cap, drones * DEPLOY_STEPS_PER_S)
        assert e.processors * cap >= e.demand > (e.processors - 1) * cap or (e.fits and e.processors == 1)
        assert e.drones_at_full_rate * DEPLOY_STEPS_PER_S <= cap < (e.drones_at_full_rate + 1) * DEPLOY_STEPS_PER_S
        text = " ".join(advice(e, drones))
        assert ("fits at full rate" in text) == e.fits
        if not e.fits:
            assert f"{e.processors} processors" in text and f"at most {e.drones_at_full_rate} drones" in text
            named = text.split("--map-lidar ")[1].rstrip(")") if "--map-lidar" in text else None
            assert named is None or PRESETS[named].points_per_scan <= 25_000 * cap / e.demand
