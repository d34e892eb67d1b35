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

    nice -n 10 .venv/bin/python bench/overload.py                    # the issue's runs: 5 minutes each, ~17 min
    nice -n 10 .venv/bin/python bench/overload.py --minutes 2 --drones 2,8

Last line: one JSON object, {"runs": {"2": {...}, "4": {...}, "8": {...}}, "minutes": M, "cpu_count": ...}.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fuzz import Stack  # noqa: E402  (aerotwin up in a temporary state folder, heartbeats and RSS over the bus)

log = logging.getLogger("bench.overload")
TWIN = "processor/local"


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


def p95(xs: list[float]) -> float:
    return float(np.percentile(xs, 95)) if xs else 0.0


def watch_run(drones: int, minutes: float, sample_s: float, extra: list[str]) -> tuple[Watch, list, float, float, str]:
    """Run the stack for ``minutes`` after every service heartbeats: (watch, RSS samples, t0, t1, up's log)."""
    stack = Stack(extra, drones=drones)
    try:
        watch = Watch(stack)
        stack.wait_services({"sim", "processor", "trainer", "recon", "viewer"}, 300)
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
        stack.close()
    return watch, rss, t0, t1, up_log


def figures(drones: int, minutes: float, watch: Watch, rss: list, t0: float, t1: float, up_log: str) -> dict:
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
        "sim_steps_per_s": round(sum(grew(k, "scans") for k in beats if k.startswith("sim/")) / span, 2),
        "scans_placed_per_s": round(grew(TWIN, "scans_placed") / span, 2),
        "restarts": int((beats.get("launcher/local") or [(0, {})])[-1][1].get("values", {}).get("restarts", 0)),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=5.0, help="per run, after every service heartbeats")
    p.add_argument("--drones", default="2,4,8", help="the runs, comma-separated (2: the baseline)")
    p.add_argument("--sample-s", type=float, default=5.0, help="RSS sampling period")
    p.add_argument("--up-args", default="", help="more flags for aerotwin up (e.g. '--map-lidar os1-64': a mapping "
                   "LiDAR of 65,536 beams, ~2.3x a VLP-16's cost a scan, to overload with fewer drones)")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    runs, error = {}, None
    try:
        for n in (int(x) for x in a.drones.split(",")):
            log.info("aerotwin up --drones %d for %.1f min", n, a.minutes)
            runs[str(n)] = figures(n, a.minutes, *watch_run(n, a.minutes, a.sample_s, a.up_args.split()))
            log.info("%s", json.dumps(runs[str(n)]))
    except (Exception, SystemExit) as e:  # the figures measured so far still make the last line
        error = f"{type(e).__name__}: {e}"[:2000]
    print(json.dumps({"runs": runs, "minutes": a.minutes, "up_args": a.up_args, "cpu_count": os.cpu_count(),
                      "load_avg_1m_at_end": round(os.getloadavg()[0], 2), "error": error}))


if __name__ == "__main__":
    main()
