"""Will this machine serve the drones ``aerotwin up`` was asked for at full rate? (issue 32, item 3)

At start, :func:`estimate` measures what one mapping scan costs the twin's processor HERE (a short run of the
processor's own path on synthetic scans of the requested mapping LiDAR: encode, decode, the sensor-to-world
transform, the novelty filter; ~1 s) and compares the scans per second one processor can place with what the
drones send (:data:`DEPLOY_STEPS_PER_S` lock-step steps a second each, one mapping scan per step). When they do
not fit it says how many processors would (each serving one mapping fleet: ``--shard I/M``), which mapping LiDAR
would, and that the processor's overload policy will drop the oldest waiting scans of each drone meanwhile.

While the stack runs, :class:`OverloadWatch` listens to every heartbeat and says, in one line, when a service starts
dropping (its heartbeat's ``behind``: the policy and the amount), at most once a minute while it goes on, and
when it is current again.

The synthetic scan: the LiDAR's beam pattern at 8 m altitude (the launcher's start altitudes) in a static scene,
flat ground and four facades around a 60 m × 50 m square; the drone moves 1 m a scan, so each scan mostly sees
what the map holds and brings some new points, as a flight does."""

from __future__ import annotations

import atexit
import logging
import math
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from aerotwin.bus_schema import Health, Scan, SchemaError, keys
from aerotwin.core.exploration import ExplorationCore
from aerotwin.core.frames import scan_to_world
from aerotwin.core.lidar import PRESETS
from aerotwin.core.exploration_params import ExplorationParams

log = logging.getLogger("aerotwin.up")

DEPLOY_STEPS_PER_S = 6.0
"""Lock-step steps a second of one deployed drone in ``aerotwin up`` on the 2-core machine (the issue 32 run: 4
drones flew 15 episodes of 150 steps in 390 s, 5.8 steps/s each): one mapping scan each."""
BUSY_MAX = 0.7
"""A processor planned at most 70 % busy keeps its queue short (as sharding.py plans M)."""


def processor_share(cores: int | None = None) -> float:
    """The share of one core the twin's processor gets beside the sims, the policy loop, recon and the viewer: all of
    one core from 4 cores up, two thirds of one on 2 cores (the stack's other busy processes take the rest)."""
    cores = cores or os.cpu_count() or 1
    return min(1.0, cores / 3.0)


def synthetic_scan(lidar: str, position: np.ndarray, altitude: float = 8.0) -> np.ndarray:
    """A LiDAR's points in its sensor frame at ``position`` (x, y; z = ``altitude``): the beams' first hits in a
    static scene, flat ground and four 25 m facades around a 60 m × 50 m square (as the module docstring says)."""
    p = PRESETS[lidar]
    d = p.directions().astype(np.float64)
    o = np.array([position[0], position[1], altitude])
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = [np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)]  # the ground
        for axis, wall in ((0, 30.0), (1, 25.0)):
            hits.append(np.where(d[:, axis] != 0, (np.sign(d[:, axis]) * wall - o[axis]) / d[:, axis], np.inf))
    r = np.min(np.where(np.stack(hits) > 0, np.stack(hits), np.inf), axis=0)
    z = o[2] + r * d[:, 2]
    hit = (r >= p.min_range_m) & (r <= p.range_m) & (z <= 25.0)
    return (d[hit] * r[hit, None]).astype(np.float32)


@dataclass
class Estimate:
    lidar: str
    ms_per_scan: float  # one scan through the processor's path here
    points_per_scan: int
    capacity: float  # scans/s one processor places here at BUSY_MAX of its share
    demand: float  # scans/s the drones send

    @property
    def fits(self) -> bool:
        return self.demand <= self.capacity

    @property
    def processors(self) -> int:
        return max(1, math.ceil(self.demand / self.capacity))

    @property
    def drones_at_full_rate(self) -> int:
        return int(self.capacity // DEPLOY_STEPS_PER_S)


def measure(lidar: str, c_range: float, scans: int = 12) -> tuple[float, int]:
    """(ms per scan, points per scan) of the processor's path on ``scans`` synthetic scans after one warm-up."""
    core = ExplorationCore(ExplorationParams(c_range=c_range))
    times, n = [], 0
    for k in range(scans + 1):
        position = np.array([float(k), 0.0, 8.0])  # 1 m a scan, as a drone flies
        pts = synthetic_scan(lidar, position)
        t0 = time.perf_counter()
        msg = Scan.decode(Scan(t=0.1 * k, seq=k, points=pts, step=k).encode())
        world = scan_to_world(msg.points, position, np.zeros(3), np.zeros(3), np.zeros(3))
        core.step(world, position, False, sensor_origin=position, observe=False)
        times.append(time.perf_counter() - t0)
        n = len(pts)
    return 1000.0 * float(np.median(times[1:])), n


def estimate(drones: int, lidar: str, c_range: float) -> Estimate:
    ms, n = measure(lidar, c_range)
    capacity = BUSY_MAX * processor_share() * 1000.0 / ms
    return Estimate(lidar, ms, n, capacity, drones * DEPLOY_STEPS_PER_S)


def advice(e: Estimate, drones: int) -> list[str]:
    """What to say about an estimate: one line when it fits, the ways out when it does not."""
    head = (f"capacity: the twin's processor places a {e.lidar} scan ({e.points_per_scan:,} points) in "
            f"{e.ms_per_scan:.1f} ms here: ~{e.capacity:.0f} scans/s at {BUSY_MAX:.0%} of the "
            f"{processor_share():.2g} core it gets; {drones} drones send up to ~{e.demand:.0f} scans/s "
            f"({DEPLOY_STEPS_PER_S:g} steps/s each on an idle machine; a minute in, the measured rates follow)")
    if e.fits:
        return [f"{head}: fits at full rate (up to {e.drones_at_full_rate} drones)"]
    per_point = e.ms_per_scan / max(1, e.points_per_scan)
    fitting = [name for name, p in sorted(PRESETS.items(), key=lambda kv: -kv[1].points_per_scan)
               if p.points_per_scan * per_point <= e.ms_per_scan * e.capacity / e.demand]
    return [f"{head}: more than one processor places at that rate",
            f"capacity: if the sims reach it, the processor keeps the map current by dropping each drone's oldest "
            f"waiting scans (~{1 - e.capacity / e.demand:.0%} of them); at full rate it needs {e.processors} "
            f"processors (split the drones over {e.processors} mapping fleets, one processor each, --shard "
            f"I/{e.processors}), or at most "
            f"{e.drones_at_full_rate} drones, or a mapping LiDAR of at most "
            f"{int(e.points_per_scan * e.capacity / e.demand):,} points a scan"
            + (f" (--map-lidar {fitting[0]})" if fitting else "")]


class OverloadWatch:
    """Every heartbeat on the bus: one line when a service starts dropping (its ``behind``), at most one a
    minute while it goes on, one when it is current again; and, ``measure_s`` after the twin's processor is first
    heard, the measured counterpart of :func:`estimate`: the mapping scans the sims sent a second and those the
    twin's processor placed (the sims' ``scans`` and its ``scans_placed`` over that time)."""

    def __init__(self, session, every_s: float = 60.0, measure_s: float = 60.0, twin: str = "processor/local"):
        self.every_s, self.measure_s, self.twin, self.lock = every_s, measure_s, twin, threading.Lock()
        self.said: dict[tuple[str, str], float] = {}  # (service, instance) -> when its last line went out
        self.first: dict[str, tuple[float, float]] = {}  # "sim/d0" or the twin -> (when, its count) first heard
        self.last: dict[str, tuple[float, float]] = {}  # ... and last heard
        self.measured: str | None = None
        import zenoh

        # a direct callback (on zenoh's own thread): zenoh-python's default runs a Python callback on a thread of its
        # own that outlives the launcher's main() and keeps the interpreter from exiting before atexit closes us
        self.sub = session.declare_subscriber(keys.ALL_HEALTH, zenoh.handlers.Callback(self._on, indirect=False))

    def _on(self, sample) -> None:
        try:
            h = Health.decode(sample.payload.to_bytes())
        except SchemaError:
            return
        now = time.monotonic()
        self.seen(h, now)
        self.rates(h, now)

    def rates(self, h: Health, now: float) -> str | None:
        """The measured line, once, ``measure_s`` after the twin's processor was first heard (logged too)."""
        who = f"{h.service}/{h.instance}"
        count = h.values.get("scans_placed") if who == self.twin else h.values.get("scans") if h.service == "sim" \
            else None
        if not isinstance(count, (int, float)):
            return None
        with self.lock:
            t0, c0 = self.first.setdefault(who, (now, float(count)))
            self.last[who] = (now, float(count))
            if self.measured is not None or who != self.twin or now - t0 < self.measure_s:
                return None
            sims = [k for k in self.first if k.startswith("sim/")]
            sent = sum((self.last[k][1] - self.first[k][1]) / max(1e-9, self.last[k][0] - self.first[k][0])
                       for k in sims)
            placed = (count - c0) / (now - t0)
            self.measured = (f"capacity (measured over {now - t0:.0f} s): {len(sims)} drones sent {sent:.1f} mapping "
                             f"scans/s ({sent / max(1, len(sims)):.1f} each), the twin's processor placed "
                             f"{placed:.1f}/s, {h.dropped} dropped, oldest waiting {h.oldest_wait_s:.1f} s: "
                             + ("it keeps up" if h.dropped == 0 and not h.behind else "it drops the oldest scans"))
        log.info("%s", self.measured)
        return self.measured

    def seen(self, h: Health, now: float) -> str | None:
        """The line to say about this heartbeat, if any (logged too)."""
        who = (h.service, h.instance)
        with self.lock:
            last = self.said.get(who)
            if h.behind and (last is None or now - last >= self.every_s):
                self.said[who] = now
                line = (f"{h.service}/{h.instance} {'starts dropping' if last is None else 'is still behind'}: "
                        f"{h.behind}; oldest waiting {h.oldest_wait_s:.1f} s, {h.dropped} dropped so far")
                log.warning("%s", line)
                return line
            if not h.behind and last is not None:
                del self.said[who]
                line = f"{h.service}/{h.instance} is current again (oldest waiting {h.oldest_wait_s:.1f} s)"
                log.info("%s", line)
                return line
        return None


def on_up(a) -> OverloadWatch:
    """``aerotwin up``'s hook (its ``--capacity-check``): say whether the drones fit, then watch for drops (the
    returned watch, on a client session of its own, closed at exit). ``a``: the launcher's parsed arguments."""
    if getattr(a, "train", False):
        log.info("capacity: training: the lock-step sims wait for the processor (back-pressure), nothing is dropped")
    else:
        lidar = a.map_lidar or a.lidar
        for line in advice(estimate(a.drones, lidar, a.map_range if a.map_lidar else 10.0), a.drones):
            (log.info if "fits" in line else log.warning)("%s", line)
    import zenoh

    from aerotwin.common.bus import zenoh_config

    certs = a.certs if a.secure else None
    session = zenoh.open(zenoh_config("client", connect=[a.router], no_multicast_scouting=True, certs=certs,
                                      identity="router" if certs else None))
    atexit.register(session.close)
    return OverloadWatch(session)
