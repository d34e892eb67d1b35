"""Graceful overload (issue 32): ``aerotwin up --drones N`` for N = 2 (the baseline), 4 and 8, ``--minutes`` each,
watched from outside over a plain zenoh client (msgpack only, no aerotwin decoding): the map points the twin
publishes per minute, every service's heartbeat (queue depth, ``oldest_wait_s``, ``dropped``, ``behind``) and every
child's RSS (psutil).

Per run: ``map_points_per_min`` (points on ``map/points`` in each whole minute: it must never be 0),
``processor_queue_max`` and ``oldest_wait_s_p95`` of the twin's processor (``processor/local``), ``dropped`` (its
count; > 0 where it had to drop, 0 for the baseline), ``dropped_by`` (the policy's reasons), ``behind_lines``
(``aerotwin up``'s "starts dropping" / "still behind" lines), ``rss_growth_pct`` of every service from the end of
the first minute to the end (and ``rss_mb_per_100k_map_points``: what grows with the map's content, which recon
and the processor keep by design), ``sim_steps_per_s`` (all sims: what the drones sent, one mapping scan a step) and
``scans_placed_per_s`` (the processor), and ``oldest_wait_s_p95_all`` (the p95 of every service).

A run named ``N+Kf`` (e.g. ``8+4f``) adds K **free-running** drones to ``aerotwin up --drones N``: sims started by
the bench (``--run free --rate R``, the mapping LiDAR into the twin's fleet) whose LiDAR scans at its own rate,
``--free-rate`` (10 Hz: a VLP-16's), whatever the twin does, flown by a random-walk pilot here (a cmd each tick,
keeping a direction for a few seconds). The lock-step drones slow down with the twin; these do not: the
processor must drop there (its mapping policy: a drone's oldest waiting scans, each drone's newest placed).

    nice -n 10 .venv/bin/python bench/overload.py                    # the issue's runs: 5 minutes each, ~17 min
    nice -n 10 .venv/bin/python bench/overload.py --minutes 2 --drones 2,8
    nice -n 10 .venv/bin/python bench/overload.py --minutes 3 --drones 8+4f

Last line: one JSON object, {"runs": {"2": {...}, "4": {...}, "8": {...}}, "minutes": M, "cpu_count": ...}.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fuzz import REPO, Stack  # noqa: E402  (aerotwin up in a temporary state folder, heartbeats and RSS over the bus)

log = logging.getLogger("bench.overload")
TWIN = "processor/local"
HELD = ("points", "points_resident", "tiles", "tiles_built", "tiles_spilled", "tiles_loaded", "points_received",
        "points_shown", "points_held", "points_evicted", "mesh_tiles", "chunks")


class Watch:
    """What an outside client sees: map points as they come, and each service's heartbeats over time."""

    def __init__(self, stack: Stack, fleet: str = "city"):
        self.lock = threading.Lock()
        self.points: list[tuple[float, int]] = []  # (monotonic, points in one MapPoints)
        self.beats: dict[str, list[tuple[float, dict]]] = {}
        self.subs = [stack.session.declare_subscriber(f"aerotwin/{fleet}/map/points", self._points),
                     stack.session.declare_subscriber("aerotwin/health/*/*", self._health)]

    def _points(self, sample) -> None:
        m = msgpack.unpackb(sample.payload.to_bytes())
        with self.lock:
            self.points.append((time.monotonic(), int(m["points"]["shape"][0])))

    def _health(self, sample) -> None:
        h = msgpack.unpackb(sample.payload.to_bytes())
        with self.lock:
            self.beats.setdefault(f"{h['service']}/{h['instance']}", []).append((time.monotonic(), h))


class FreeDrones:
    """K free-running sims on the stack's router (see the module docstring) and the pilot that flies them: a cmd
    per tick per drone (a free sim hovers through a tick without one), a new direction every ~5 s (the six moves;
    the sim stops a move into a wall)."""

    def __init__(self, stack: Stack, k: int, rate: float, fleet: str = "city", seed: int = 0):
        from aerotwin.bus_schema import Cmd, keys

        self.names = [f"f{i}" for i in range(k)]
        self.procs = [subprocess.Popen(
            [sys.executable, "-m", "aerotwin.sim", "--mode", "client", "--connect", stack.router,
             "--no-multicast-scouting", "--fleet", f"{fleet}-free", "--drone", name, "--instance", name,
             "--run", "free", "--rate", str(rate), "--map-lidar", "vlp16", "--map-fleet", fleet,
             "--seed", str(seed + i + 1)],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=open(Path(stack.tmp.name) / f"{name}.log", "wb"),
            env={**os.environ, "PYTHONUNBUFFERED": "1"}) for i, name in enumerate(self.names)]
        self.rng = random.Random(seed)
        self.pubs = {n: stack.session.declare_publisher(keys.cmd(f"{fleet}-free", n)) for n in self.names}
        self.heading = {n: self.rng.randrange(4) for n in self.names}
        self.stop = threading.Event()
        self._cmd = Cmd
        self.period = 1.0 / rate
        threading.Thread(target=self._fly, name="pilot", daemon=True).start()

    def _fly(self) -> None:
        k = 0
        while not self.stop.wait(self.period):
            k += 1
            for n, pub in self.pubs.items():
                if self.rng.random() < self.period / 5.0:  # a new heading every ~5 s: x/y, sometimes up or down
                    self.heading[n] = self.rng.choice([0, 1, 2, 3, 0, 1, 2, 3, 4, 5])
                pub.put(self._cmd(t=time.time(), seq=k, action=self.heading[n], step=k).encode())

    def close(self) -> None:
        self.stop.set()
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def parse_run(name: str) -> tuple[int, int]:
    """'8' -> (8, 0); '8+4f' -> (8 lock-step drones, 4 free-running)."""
    n, _, free = name.partition("+")
    return int(n), int(free.rstrip("f") or 0)


def p95(xs: list[float]) -> float:
    return float(np.percentile(xs, 95)) if xs else 0.0


def watch_run(drones: int, minutes: float, sample_s: float, extra: list[str], free: int = 0,
              free_rate: float = 10.0) -> tuple[Watch, list, float, float, str]:
    """Run the stack for ``minutes`` after every service heartbeats: (watch, RSS samples, t0, t1, up's log)."""
    stack = Stack(extra, drones=drones)
    flyers = None
    try:
        watch = Watch(stack)
        stack.wait_services({"sim", "processor", "trainer", "recon", "viewer"}, 300)
        if free:
            flyers = FreeDrones(stack, free, free_rate)
            end = time.monotonic() + 120
            while time.monotonic() < end and not all(f"sim/{n}" in watch.beats for n in flyers.names):
                time.sleep(0.5)
        t0 = time.monotonic()
        rss: list[tuple[float, dict[str, float]]] = []
        while time.monotonic() - t0 < minutes * 60:
            rss.append((time.monotonic() - t0, stack.rss_mb()))
            time.sleep(sample_s)
            if stack.proc.poll() is not None:
                raise SystemExit(f"aerotwin up exited:\n{stack.log_tail()}")
        rss.append((time.monotonic() - t0, stack.rss_mb()))
        t1 = time.monotonic()
        up_log = (Path(stack.tmp.name) / "up.log").read_text(errors="replace")
    finally:
        if flyers is not None:
            flyers.close()
        stack.close()
    return watch, rss, t0, t1, up_log


def figures(drones: int, minutes: float, watch: Watch, rss: list, t0: float, t1: float, up_log: str,
            free: int = 0) -> dict:
    with watch.lock:
        points = [(t - t0, n) for t, n in watch.points if t0 <= t <= t1]
        beats = {k: [(t - t0, h) for t, h in v if t0 <= t <= t1] for k, v in watch.beats.items()}
    per_min = [sum(n for t, n in points if m * 60 <= t < (m + 1) * 60) for m in range(int(minutes))]
    twin = [h for _, h in beats.get(TWIN, [])]
    first, last = (twin[0], twin[-1]) if twin else ({}, {})
    after = [(t, r) for t, r in rss if t >= 60.0] or rss
    growth = {k: round(100.0 * (after[-1][1][k] - after[0][1][k]) / after[0][1][k], 2)
              for k in after[0][1] if k in after[-1][1] and after[0][1][k] > 0}
    span = (beats[TWIN][-1][0] - beats[TWIN][0][0]) if len(twin) > 1 else 1.0

    def grew(who: str, name: str) -> float:
        v = beats.get(who) or []
        return (v[-1][1].get("values", {}).get(name, 0) - v[0][1].get("values", {}).get(name, 0)) if v else 0

    return {
        "drones": drones,
        "free_running_drones": free,
        "map_points_per_min": per_min,
        "minutes_without_points": sum(1 for n in per_min if n == 0),
        "processor_queue_max": max((h["queue_depth"] for h in twin), default=0),
        "oldest_wait_s_p95": round(p95([h.get("oldest_wait_s", 0.0) for h in twin]), 2),
        "oldest_wait_s_max": round(max((h.get("oldest_wait_s", 0.0) for h in twin), default=0.0), 2),
        "oldest_wait_s_p95_all": {k: round(p95([h.get("oldest_wait_s", 0.0) for _, h in v]), 2)
                                  for k, v in sorted(beats.items()) if v},
        "dropped": int(last.get("dropped", 0)),
        "dropped_by": {k: v for k, v in last.get("values", {}).items() if k.startswith("dropped/")},
        "dropped_all": {k: int(v[-1][1].get("dropped", 0)) for k, v in sorted(beats.items()) if v},
        "behind_lines": sum(1 for ln in up_log.splitlines() if "starts dropping" in ln or "still behind" in ln),
        "capacity_lines": [ln.split("aerotwin.up: ", 1)[-1] for ln in up_log.splitlines() if "capacity" in ln
                           and "aerotwin.up" in ln],
        "rss_growth_pct": growth,
        "rss_growth_pct_max": max(growth.values(), default=0.0),
        # what grows with the map itself (recon files every point, the viewer draws up to its budget, the processor
        # keeps the map): MB per 100,000 map points published after the first minute, against the queues' share
        "map_points_after_1min": sum(per_min[1:]),
        "rss_mb_per_100k_map_points": {k: round(1e5 * (after[-1][1][k] - after[0][1][k]) / max(1, sum(per_min[1:])), 1)
                                       for k in after[0][1] if k in after[-1][1]},
        "rss_mb_end": {k: round(v, 1) for k, v in after[-1][1].items()},
        "sim_steps_per_s": round(sum(grew(k, "scans") for k in beats if k.startswith("sim/")
                                     and not k.startswith("sim/f")) / span, 2),
        "free_sim_steps_per_s": round(sum(grew(k, "scans") for k in beats if k.startswith("sim/f")) / span, 2),
        "scans_placed_per_s": round(grew(TWIN, "scans_placed") / span, 2),
        "restarts": int((beats.get("launcher/local") or [(0, {})])[-1][1].get("values", {}).get("restarts", 0)),
        # what recon and the viewer hold at the end, against their budgets (--resident-points, --held-points)
        "held_end": {who: {k: v for k, v in (beats.get(who) or [(0, {})])[-1][1].get("values", {}).items() if k in HELD}
                     for who in ("recon/local", "viewer/local")},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=5.0, help="per run, after every service heartbeats")
    p.add_argument("--drones", default="2,4,8", help="the runs, comma-separated (2: the baseline; N+Kf: N lock-step "
                   "drones and K free-running ones)")
    p.add_argument("--free-rate", type=float, default=10.0, help="scans per second of each free-running drone")
    p.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period")
    p.add_argument("--up-args", default="", help="more flags for aerotwin up (e.g. '--map-lidar os1-64': a mapping "
                   "LiDAR of 65,536 beams, ~2.3x a VLP-16's cost a scan, to overload with fewer drones)")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    runs, error = {}, None
    try:
        for name in a.drones.split(","):
            n, free = parse_run(name)
            log.info("aerotwin up --drones %d%s for %.1f min", n, f" + {free} free-running at {a.free_rate:g} Hz"
                     if free else "", a.minutes)
            runs[name] = figures(n, a.minutes, *watch_run(n, a.minutes, a.sample_s, a.up_args.split(), free,
                                                          a.free_rate), free=free)
            log.info("%s", json.dumps(runs[name]))
    except (Exception, SystemExit) as e:  # the figures measured so far still make the last line
        error = f"{type(e).__name__}: {e}"[:2000]
    print(json.dumps({"runs": runs, "minutes": a.minutes, "up_args": a.up_args, "free_rate": a.free_rate,
                      "cpu_count": os.cpu_count(),
                      "load_avg_1m_at_end": round(os.getloadavg()[0], 2), "error": error}))


if __name__ == "__main__":
    main()
