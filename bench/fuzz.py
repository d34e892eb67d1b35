"""Fuzz the running stack (issue 16, item 5): ``aerotwin up`` (every service a separate process, the launcher
supervising), then ≥ 10,000 generated payloads on every topic a service subscribes to, and queries on every
queryable. Payloads come from hypothesis strategies built from bus_schema's field specs (the ones
tests/test_bus_schema.py round-trips), then: valid, mutated (a field of the wrong type, a required field
missing, another schema version), truncated, random bytes, and huge arrays (a shape of 10^8 rows over a few
bytes, and rare real 200,000-point arrays).

Reports crashes (children the launcher had to restart, or that died: must be 0), the services' ``rejected``
counters (from their heartbeats), and every service's RSS before and after; the peer is the same stack left
idle for as long as the fuzzing took, measured first in the same run (``rss_growth_idle_mb``).

    nice -n 19 .venv/bin/python bench/fuzz.py [--payloads 10000] [--rate 400]

Last line: one JSON object with payloads, crashes, rejected, rss_growth_mb (the largest growth of one
service), rss_growth_idle_mb (the same for the idle peer), and per-service figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))

log = logging.getLogger("bench.fuzz")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """``aerotwin up`` in a temporary state folder, watched over the bus: heartbeats per service/instance (the
    launcher's included) and each child's RSS (psutil)."""

    def __init__(self, extra: list[str], drones: int = 1):
        import zenoh

        from aerotwin.bus_schema import keys
        from aerotwin.common.bus import zenoh_config
        from aerotwin.launcher import wait_port

        self.tmp = tempfile.TemporaryDirectory(prefix="aerotwin-bench-")
        port = free_port()
        self.router = f"tcp/127.0.0.1:{port}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "aerotwin", "up", "--no-browser", "--drones", str(drones), "--router", self.router,
             "--port", str(free_port()), "--state-dir", self.tmp.name, *extra], cwd=REPO,
            stdout=open(Path(self.tmp.name) / "up.log", "wb"), stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        if not wait_port("127.0.0.1", port, 60):
            raise SystemExit(f"aerotwin up did not start:\n{self.log_tail()}")
        self.lock = threading.Lock()
        self.beats: dict[str, dict] = {}
        self.queue_max: dict[str, int] = {}
        self.session = zenoh.open(zenoh_config("client", connect=[self.router], no_multicast_scouting=True))
        self.session.declare_subscriber(keys.ALL_HEALTH, self._on)

    def _on(self, sample) -> None:
        if str(sample.key_expr) == FUZZ_HEALTH_KEY:  # the fuzzer's own payloads
            return
        try:
            h = msgpack.unpackb(sample.payload.to_bytes())
            who = f"{h['service']}/{h['instance']}"
        except Exception:  # the fuzzer's own garbage on health keys
            return
        if not isinstance(h, dict) or h.get("kind") != "health":
            return
        with self.lock:
            self.beats[who] = h
            self.queue_max[who] = max(self.queue_max.get(who, 0), int(h.get("queue_depth", 0)))

    def log_tail(self, n: int = 40) -> str:
        try:
            return "\n".join((Path(self.tmp.name) / "up.log").read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def wait_services(self, services: set[str], timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                heard = {k.split("/")[0] for k in self.beats}
            if services <= heard:
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.5)
        raise SystemExit(f"not every service heartbeats ({services - heard} missing):\n{self.log_tail()}")

    def children(self) -> dict[str, object]:
        """name -> psutil.Process of each child, named by its health key (service/instance)."""
        import psutil

        out = {}
        for c in psutil.Process(self.proc.pid).children():
            try:
                argv = c.cmdline()
                mod = next(a for a in argv if a.startswith("aerotwin."))
                inst = argv[argv.index("--instance") + 1] if "--instance" in argv else "?"
                out[f"{mod.split('.')[-1]}/{inst}"] = c
            except Exception:
                continue
        return out

    def rss_mb(self) -> dict[str, float]:
        out = {}
        for name, c in self.children().items():
            try:
                out[name] = c.memory_info().rss / 2**20
            except Exception:
                continue
        return out

    def counters(self) -> dict[str, dict]:
        with self.lock:
            return {k: dict(v) for k, v in self.beats.items()}

    def restarts(self) -> int:
        with self.lock:
            return int(self.beats.get("launcher/local", {}).get("values", {}).get("restarts", 0))

    def close(self) -> None:
        try:
            self.session.close()
        finally:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
                try:
                    self.proc.wait(60)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
            self.tmp.cleanup()


# ---------------------------------------------------------------- payloads

def topics(fleets: list[str]) -> list[str]:
    """Every key a service subscribes to (bus_schema/README.md's table), for the given fleets."""
    from aerotwin.bus_schema import keys

    out = []
    for f in fleets:
        out += [keys.telemetry(f, "d0"), keys.scan(f, "d0"), keys.cmd(f, "d0"), keys.step(f, "d0"),
                keys.map_points(f), keys.map_mesh(f, "0_0"), keys.trainer_metrics(f)]
    return out + [FUZZ_HEALTH_KEY]


FUZZ_HEALTH_KEY = "aerotwin/health/fuzz/x"
KINDS = ("valid", "wrong_type", "missing", "version", "truncated", "random", "huge_shape", "huge_array")
WEIGHTS = np.array([25, 20, 10, 5, 20, 10, 9.5, 0.5]) / 100.0


def mutate(wire: dict, kind: str, rng: np.random.Generator) -> bytes:
    from aerotwin.bus_schema import pack

    if kind == "valid":
        return pack(wire)
    if kind == "version":
        return pack({**wire, "v": int(rng.integers(2, 1000))})
    fields = [k for k in wire if k not in ("v", "kind")]
    if kind == "missing":
        return pack({k: v for k, v in wire.items() if k != fields[int(rng.integers(len(fields)))]})
    if kind == "wrong_type":
        bad = [None, "x" * int(rng.integers(0, 50)), [1, 2, 3], {"a": 1}, 2**63 - 1, -1.5, True, b"\xff" * 7,
               {"dtype": "<f4", "shape": [2, 3], "data": b"\0" * 3}]
        k = fields[int(rng.integers(len(fields)))]
        return pack({**wire, k: bad[int(rng.integers(len(bad)))]})
    if kind == "huge_shape":
        arrays = [k for k, v in wire.items() if isinstance(v, dict) and "shape" in v] or fields[:1]
        k = arrays[int(rng.integers(len(arrays)))]
        return pack({**wire, k: {"dtype": "<f4", "shape": [10**8, 3], "data": b"\0" * 24}})
    raise ValueError(kind)


def huge_points(rng: np.random.Generator, n: int = 200_000) -> bytes:
    """A valid MapPoints of n points (2.4 MB per array): real work for recon and the viewer."""
    from aerotwin.bus_schema import MapPoints

    pts = rng.uniform(-60, 60, (n, 3)).astype(np.float32)
    return MapPoints(t=0.0, seq=0, drone="fuzz", points=pts, sensor_origins=pts + np.float32(5),
                     geo_zero=(35.0456, -85.3097, 210.0)).encode()


def fuzz(session, n: int, rate: float, fleets: list[str], seed: int) -> dict[str, int]:
    """Publish ``n`` payloads round-robin over every subscribed topic (and query each queryable now and then)."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import strategies as st

    from aerotwin.bus_schema import MESSAGE_TYPES, keys
    from test_bus_schema import messages

    rng = np.random.default_rng(seed)
    keys_ = topics(fleets)
    queries = [keys.map_cloud(f) for f in fleets] + [keys.map_mesh(f, "*") for f in fleets]
    classes = list(MESSAGE_TYPES.values())
    sent = {k: 0 for k in KINDS}
    sent["queries"] = 0
    period, t_next = 1.0 / rate, time.monotonic()

    def publish(payload: bytes) -> None:
        nonlocal t_next
        i = sum(sent[k] for k in KINDS)
        session.put(keys_[i % len(keys_)], payload)
        if i % 500 == 499:
            q = queries[(i // 500) % len(queries)]
            for _ in session.get(f"{q}?fuzz={'x' * int(rng.integers(0, 200))}", timeout=5.0):
                pass
            sent["queries"] += 1
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))

    weighted = [k for k, w in zip(KINDS, WEIGHTS) for _ in range(int(round(w * 200)))]
    np.random.default_rng(seed).shuffle(weighted)  # hypothesis leans to the first element: let it be any kind

    @settings(max_examples=n, deadline=None, database=None, derandomize=True, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(st.data())
    def one(data) -> None:
        # every choice is a hypothesis draw (it replays them); numpy only fills bytes from a drawn seed
        kind = data.draw(st.sampled_from(weighted))
        local = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
        if kind == "random":
            payload = data.draw(st.binary(max_size=512))
        elif kind == "huge_array":
            payload = huge_points(local)
        else:
            msg = data.draw(messages(data.draw(st.sampled_from(classes))))
            payload = msg.encode() if kind in ("valid", "truncated") else mutate(msg.to_wire(), kind, local)
            if kind == "truncated" and len(payload) > 1:
                payload = payload[: data.draw(st.integers(0, len(payload) - 2))]
        publish(payload)
        sent[kind] += 1

    one()
    return sent


def wait_drained(stack: Stack, timeout: float) -> None:
    """Until every service's latest heartbeat says its queues are empty (or ``timeout``)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if all(int(h.get("queue_depth", 0)) == 0 for h in stack.counters().values()):
            return
        time.sleep(1.0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--payloads", type=int, default=10_000)
    p.add_argument("--rate", type=float, default=400.0, help="payloads per second")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    stack = Stack([])
    try:
        stack.wait_services({"sim", "processor", "trainer", "recon", "viewer"}, 120)
        time.sleep(10.0)  # past start-up: imports done, first fills and meshes made
        fleets = sorted({str(h.get("values", {}).get("fleet", "")) for h in stack.counters().values()} - {""})
        fleets = fleets or ["city", "city-policy"]
        expected_s = a.payloads / a.rate
        log.info("idle peer: %.0f s of the same stack without fuzz", expected_s)
        idle0 = stack.rss_mb()
        time.sleep(expected_s)
        idle1 = stack.rss_mb()
        before_counts, before_rss, restarts0 = stack.counters(), stack.rss_mb(), stack.restarts()
        pids0 = {k: c.pid for k, c in stack.children().items()}
        log.info("fuzzing %d payloads at %.0f/s on %s", a.payloads, a.rate, ", ".join(topics(["city", "city-policy"])))
        t0 = time.monotonic()
        sent = fuzz(stack.session, a.payloads, a.rate, ["city", "city-policy"], a.seed)
        took = time.monotonic() - t0
        wait_drained(stack, 60)
        time.sleep(3.0)  # one more heartbeat after the last payload
        after_counts, after_rss = stack.counters(), stack.rss_mb()
        pids1 = {k: c.pid for k, c in stack.children().items()}
        died = sorted(k for k in pids0 if pids1.get(k) != pids0[k])
        crashes = max(stack.restarts() - restarts0, len(died)) + (stack.proc.poll() is not None)
        rejected = {k: int(after_counts[k].get("rejected", 0)) - int(before_counts.get(k, {}).get("rejected", 0))
                    for k in after_counts if k != "launcher/local"}
        growth = {k: round(after_rss[k] - before_rss[k], 1) for k in after_rss if k in before_rss}
        idle_growth = {k: round(idle1[k] - idle0[k], 1) for k in idle1 if k in idle0}
    finally:
        stack.close()
    figures = {
        "payloads": sum(sent[k] for k in KINDS), "queries": sent["queries"], "seconds": round(took, 1),
        "crashes": crashes, "died": died, "rejected": sum(rejected.values()),
        "rss_growth_mb": max(growth.values()) if growth else None,
        "rss_growth_idle_mb": max(idle_growth.values()) if idle_growth else None,
        "by_kind": {k: sent[k] for k in KINDS}, "rejected_by_service": rejected,
        "rss_before_mb": {k: round(v, 1) for k, v in before_rss.items()},
        "rss_after_mb": {k: round(v, 1) for k, v in after_rss.items()},
        "rss_growth_by_service_mb": growth, "rss_growth_idle_by_service_mb": idle_growth,
    }
    print(f"{figures['payloads']} payloads in {took:.0f} s: {crashes} crashes, {figures['rejected']} rejected; "
          f"largest RSS growth {figures['rss_growth_mb']} MB (idle peer {figures['rss_growth_idle_mb']} MB)")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
