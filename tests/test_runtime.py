"""The service runtime on a real zenoh router: config layering, heartbeats, rejection, drop policies,
clean shutdown on SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import dataclass

import msgpack
import numpy as np

from aerotwin.bus_schema import Health, Scan, keys
from conftest import REPO, bus_argv, client_session, wait_for
from aerotwin.common.config import ServiceConfig, option
from aerotwin.common.runtime import FIFO, LATEST, Node


@dataclass
class DemoConfig(ServiceConfig):
    SERVICE = "demo"
    fleet: str = option("f", "fleet")
    rate: float = option(2.5, "a rate")
    drones: list[str] = option(["a"], "drones")
    fast: bool = option(False, "go fast")


def test_config_defaults_env_then_flags():
    cfg = DemoConfig.from_args([], env={})
    assert (cfg.fleet, cfg.rate, cfg.drones, cfg.fast, cfg.mode) == ("f", 2.5, ["a"], False, "peer")
    env = {"AEROTWIN_FLEET": "g", "AEROTWIN_RATE": "4", "AEROTWIN_DRONES": "x,y", "AEROTWIN_FAST": "true",
           "AEROTWIN_CONNECT": "tcp/1.2.3.4:7447", "AEROTWIN_MODE": "client"}
    cfg = DemoConfig.from_args([], env=env)
    assert (cfg.fleet, cfg.rate, cfg.drones, cfg.fast, cfg.mode) == ("g", 4.0, ["x", "y"], True, "client")
    assert cfg.connect == ["tcp/1.2.3.4:7447"]
    cfg = DemoConfig.from_args(["--fleet", "h", "--drones", "p", "--drones", "q,r", "--no-fast",
                                "--connect", "tcp/127.0.0.1:1"], env=env)
    assert (cfg.fleet, cfg.drones, cfg.fast, cfg.connect) == ("h", ["p", "q", "r"], False, ["tcp/127.0.0.1:1"])
    assert {"AEROTWIN_FLEET", "AEROTWIN_MODE", "AEROTWIN_ZENOH_CONFIG", "AEROTWIN_NO_MULTICAST_SCOUTING"} <= \
        DemoConfig.env_vars()


def _node(endpoint: str, **kw) -> Node:
    cfg = DemoConfig.from_args(bus_argv(endpoint) + ["--instance", "t1"], env={})
    return Node("demo", cfg, install_signals=False, heartbeat_period=0.2, **kw)


def _health_listener(endpoint: str):
    seen: list[Health] = []
    s = client_session(endpoint)
    sub = s.declare_subscriber(keys.health("demo", "t1"), lambda smp: seen.append(Health.decode(smp.payload.to_bytes())))
    return s, sub, seen


def test_heartbeat_counts_received_and_rejected(zenoh_router):
    got: list[Scan] = []
    listener, _sub, beats = _health_listener(zenoh_router)
    with _node(zenoh_router) as node, client_session(zenoh_router) as pub_s:
        node.subscribe(keys.scan("f", "d"), Scan, lambda m, k: got.append(m), policy=FIFO)
        wait_for(lambda: beats, what="a heartbeat")
        time.sleep(0.5)  # subscription propagated through the router
        good = Scan(t=1.0, seq=0, points=np.ones((3, 3), np.float32))
        bad_payloads = [b"", b"\x00\x01garbage", msgpack.packb({"v": 99, "kind": "scan"}), msgpack.packb([1, 2]),
                        msgpack.packb({**good.to_wire(), "points": {"dtype": "<f4", "shape": [9, 3], "data": b"\0" * 12}})]
        for p in bad_payloads:
            pub_s.put(keys.scan("f", "d"), p)
        pub_s.put(keys.scan("f", "d"), good.encode())
        wait_for(lambda: got, what="the good scan")
        wait_for(lambda: beats and beats[-1].rejected == len(bad_payloads), what="rejected count in a heartbeat")
        h = beats[-1]
        assert h.received == len(bad_payloads) + 1 and len(got) == 1 and got[0] == good
        assert h.uptime_s > 0 and h.service == "demo" and h.instance == "t1"
        assert "scan.points" in h.last_error
    listener.close()


def test_fifo_keeps_order_and_latest_keeps_newest(zenoh_router):
    fifo, latest = [], []
    gate = threading.Event()

    def slow(m, k):
        gate.wait(5)
        latest.append(m.seq)

    with _node(zenoh_router) as node, client_session(zenoh_router) as s:
        node.subscribe(keys.scan("f", "a"), Scan, lambda m, k: fifo.append(m.seq), policy=FIFO)
        node.subscribe(keys.scan("f", "b"), Scan, slow, policy=LATEST)
        time.sleep(0.5)
        for i in range(50):
            s.put(keys.scan("f", "a"), Scan(t=0.0, seq=i, points=np.zeros((0, 3), np.float32)).encode())
            s.put(keys.scan("f", "b"), Scan(t=0.0, seq=i, points=np.zeros((0, 3), np.float32)).encode())
        wait_for(lambda: len(fifo) == 50, what="all FIFO messages")
        time.sleep(0.3)
        gate.set()
        wait_for(lambda: latest and latest[-1] == 49, what="the newest LATEST message")
    assert fifo == list(range(50))
    assert len(latest) < 50 and latest[-1] == 49  # older ones were superseded while the handler was busy


def test_sigterm_shuts_down_cleanly_and_runs_closers(zenoh_router, tmp_path):
    out = tmp_path / "flushed.txt"
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {str(REPO)!r}); sys.path.insert(0, {str(REPO / 'tests')!r})
        from test_runtime import DemoConfig
        from aerotwin.common.runtime import Node
        cfg = DemoConfig.from_args({bus_argv(zenoh_router) + ['--instance', 't1']!r}, env={{}})
        with Node("demo", cfg) as node:
            node.on_close(lambda: open({str(out)!r}, "w").write("flushed"))
            node.spin()
    """)
    listener, _sub, beats = _health_listener(zenoh_router)
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO)
    try:
        wait_for(lambda: beats, timeout=20, what="the child's heartbeat")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0
    finally:
        proc.kill()
        listener.close()
    assert out.read_text() == "flushed"


@dataclass
class OptionalConfig(ServiceConfig):
    path: str | None = option(None, "a path")
    limit: float | None = option(None, "a limit")


def test_optional_fields_parse_from_flags_and_env():
    cfg = OptionalConfig.from_args(["--path", "/x/y.pt"], env={"AEROTWIN_LIMIT": "2.5"})
    assert cfg.path == "/x/y.pt" and cfg.limit == 2.5
    assert OptionalConfig.from_args([], env={}).path is None
