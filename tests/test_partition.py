"""Multi-host without Docker (issue 16, item 4): the router, the sims and the rest of the stack in three network
namespaces joined by veth pairs, talking over real interfaces by explicit endpoint; the sims' link goes down for
10 s and comes back; the stack heals and map/cloud holds every point the processor accepted.

Needs root and ``ip netns`` (CI runs as root); skipped with the reason elsewhere. Traffic stays inside the
namespaces this test creates, and it deletes them (and so their veths) whatever happens."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO

OBSERVER = textwrap.dedent("""
    # Runs inside the rest-of-the-stack namespace: every map/points message the processor publishes (what it
    # accepted) and every heartbeat; on each stdin line, one JSON line of state (and the arrays, saved).
    import json, sys, threading, time
    import numpy as np, zenoh
    from aerotwin.bus_schema import Health, MapPoints, keys
    from aerotwin.common.bus import query_all, zenoh_config

    fleet, endpoint, out = sys.argv[1], sys.argv[2], sys.argv[3]
    lock, accepted, heard = threading.Lock(), [], {}
    end = time.monotonic() + 60
    while True:  # the router is starting: a client cannot open without one
        try:
            s = zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))
            break
        except Exception:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)

    def on_points(sample):
        m = MapPoints.decode(sample.payload.to_bytes())
        with lock:
            accepted.append(m.points)

    def on_health(sample):
        h = Health.decode(sample.payload.to_bytes())
        with lock:
            heard[f"{h.service}/{h.instance}"] = time.monotonic()

    s.declare_subscriber(keys.map_points(fleet), on_points)
    s.declare_subscriber(keys.ALL_HEALTH, on_health)
    print("ready", flush=True)
    for line in sys.stdin:
        with lock:  # what was accepted before the query, so every point of it must be in the answer
            acc = np.concatenate(accepted) if accepted else np.zeros((0, 3), np.float32)
            ages = {k: time.monotonic() - t for k, t in heard.items()}
        try:
            chunks = [MapPoints.decode(p) for p in query_all(s, keys.map_cloud(fleet), timeout=10.0)]
        except Exception:
            chunks = []  # no processor reachable right now
        cloud = np.concatenate([c.points for c in chunks]) if chunks else np.zeros((0, 3), np.float32)
        np.save(out + "/cloud.npy", cloud)
        np.save(out + "/accepted.npy", acc)
        print(json.dumps({"cloud": len(cloud), "accepted": len(acc), "ages": ages}), flush=True)
""")


class Netns:
    """Three namespaces (router, sims, rest) and two veth pairs: router<->sims, router<->rest."""

    def __init__(self):
        tag = f"at{os.getpid() % 100000}"
        self.names = {"router": f"{tag}r", "sims": f"{tag}s", "rest": f"{tag}m"}
        self.sim_if = f"{tag}s0"
        self.created: list[str] = []
        net = 10 + os.getpid() % 200  # 10.<net>.1.0/24 router<->sims, 10.<net>.2.0/24 router<->rest
        self.router_ip = {"sims": f"10.{net}.1.1", "rest": f"10.{net}.2.1"}
        self.plan = [("sims", f"{tag}r0", f"{tag}s0", f"10.{net}.1.1/24", f"10.{net}.1.2/24"),
                     ("rest", f"{tag}r1", f"{tag}m0", f"10.{net}.2.1/24", f"10.{net}.2.2/24")]

    def ip(self, *args: str) -> None:
        r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
        if r.returncode != 0:
            raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")

    def up(self) -> None:
        for ns in self.names.values():
            self.ip("netns", "add", ns)
            self.created.append(ns)
            self.ip("-n", ns, "link", "set", "lo", "up")
        r = self.names["router"]
        for side, r_if, o_if, r_addr, o_addr in self.plan:
            o = self.names[side]
            self.ip("link", "add", r_if, "netns", r, "type", "veth", "peer", "name", o_if, "netns", o)
            self.ip("-n", r, "addr", "add", r_addr, "dev", r_if)
            self.ip("-n", o, "addr", "add", o_addr, "dev", o_if)
            self.ip("-n", r, "link", "set", r_if, "up")
            self.ip("-n", o, "link", "set", o_if, "up")

    def sims_link(self, up: bool) -> None:
        self.ip("-n", self.names["sims"], "link", "set", self.sim_if, "up" if up else "down")

    def run(self, where: str, argv: list[str], log: Path) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", self.names[where], *argv], cwd=REPO, stdout=open(log, "wb"),
                                stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def down(self) -> None:
        for ns in self.created:  # deleting a namespace deletes its end of each veth, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


@pytest.fixture
def netns():
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (CI runs as root)")
    if shutil.which("ip") is None:
        pytest.skip("iproute2's `ip` is not installed")
    n = Netns()
    try:
        n.up()
    except RuntimeError as e:
        n.down()
        pytest.skip(f"network namespaces are unavailable here: {e}")
    try:
        yield n
    finally:
        n.down()


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    end = time.monotonic() + 15
    for p in procs:
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_a_partitioned_sim_heals_and_no_accepted_point_is_lost(netns, tmp_path):
    from aerotwin.launcher import parse_args, plan

    port = 7447  # inside the router's own namespace: nothing else listens there
    a = parse_args(["--drones", "1", "--router", f"tcp/0.0.0.0:{port}", "--state-dir", str(tmp_path),
                    "--port", "8080", "--no-browser"])
    procs: list[subprocess.Popen] = []
    observer = None
    logs = tmp_path / "logs"
    logs.mkdir()
    try:
        children = plan(a)
        procs.append(netns.run("router", children[0][1], logs / "router.log"))
        endpoint = f"tcp/{netns.router_ip['rest']}:{port}"
        observer = subprocess.Popen(["ip", "netns", "exec", netns.names["rest"], sys.executable, "-c", OBSERVER,
                                     a.fleet, endpoint, str(tmp_path)], cwd=REPO, stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, stderr=open(logs / "observer.log", "wb"), text=True)
        assert observer.stdout.readline().strip() == "ready", (logs / "observer.log").read_text()[-2000:]
        for name, argv in children[1:]:  # the router listens: the services connect to it from their sides
            where = "sims" if name.startswith("sim-") else "rest"
            argv = list(argv)
            argv[argv.index("--connect") + 1] = f"tcp/{netns.router_ip[where]}:{port}"
            procs.append(netns.run(where, argv, logs / f"{name}.log"))

        def state() -> dict:
            observer.stdin.write("\n")
            observer.stdin.flush()
            line = observer.stdout.readline()
            assert line, f"the observer died: {(logs / 'observer.log').read_text()[-2000:]}"
            return json.loads(line)

        def tails() -> str:
            return "\n".join(f"--- {p.name}\n" + p.read_text(errors="replace")[-800:] for p in sorted(logs.iterdir()))

        def wait(pred, timeout: float, what: str) -> dict:
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                st = state()
                if pred(st):
                    return st
                dead = [p.args for p in procs if p.poll() is not None]
                assert not dead, f"a service died: {dead}\n{tails()}"
                time.sleep(1.0)
            pytest.fail(f"timed out after {timeout}s waiting for {what}; last state {st}\n{tails()}")

        services = {"sim", "processor", "trainer", "recon", "viewer"}
        wait(lambda st: services <= {k.split("/")[0] for k, age in st["ages"].items() if age < 3}
             and st["cloud"] >= 200, 150, "every service's heartbeat and 200 points in map/cloud")
        before = np.load(tmp_path / "cloud.npy")

        netns.sims_link(False)
        cut = time.monotonic()
        # the partition is real: the sim's heartbeats stop reaching the rest of the stack
        wait(lambda st: st["ages"].get("sim/d0", 0) > 3, 9, "the sim's heartbeat to stop behind the downed link")
        time.sleep(max(0.0, 10.0 - (time.monotonic() - cut)))
        netns.sims_link(True)
        healed = wait(lambda st: st["ages"].get("sim/d0", 99) < 2 and st["cloud"] > len(before), 60,
                      "the sim heartbeating again and the map growing after the link came back")
        final = state()
        cloud, accepted = np.load(tmp_path / "cloud.npy"), np.load(tmp_path / "accepted.npy")
        rows = lambda x: {tuple(r) for r in x.tolist()}  # noqa: E731
        print(f"map/cloud points: {len(before)} before the 10 s partition, {healed['cloud']} once healed, "
              f"{final['cloud']} at the end; {final['accepted']} published by the processor meanwhile")
        assert rows(before) <= rows(cloud), f"{len(rows(before) - rows(cloud))} points lost over the partition"
        assert rows(accepted) <= rows(cloud), f"{len(rows(accepted) - rows(cloud))} accepted points missing"
    finally:
        if observer is not None:
            observer.stdin.close()
            _stop([observer])
        _stop(procs[1:])
        _stop(procs[:1])
