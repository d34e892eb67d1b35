"""``aerotwin up``: the whole stack on this machine, without Docker (DESIGN.md §3.4).

One zenoh router (a Python session in router mode) and every service as a child process connected
to it as a client. Prints where the viewer is, watches the heartbeats, stops everything cleanly on
Ctrl-C or after ``--duration``, and exits non-zero naming the service that died.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import webbrowser
from dataclasses import dataclass, field
from pathlib import Path

from aerotwin.bus_schema import keys

log = logging.getLogger("aerotwin.up")

PACKAGE = Path(__file__).resolve().parent
DEFAULT_CHECKPOINT = PACKAGE / "trainer" / "checkpoints" / "dqn.pt"


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    log_file: object = field(default=None, repr=False)

    def start(self, env: dict[str, str]) -> None:
        self.log_file = open(self.log_path, "ab", buffering=0)
        self.proc = subprocess.Popen(self.argv, stdout=self.log_file, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="aerotwin up", description=__doc__,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--drones", type=int, default=2, help="simulated drones mapping one shared fleet")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--no-browser", action="store_true", help="do not open the viewer in a browser")
    p.add_argument("--port", type=int, default=8080, help="viewer HTTP port")
    p.add_argument("--router", default="tcp/127.0.0.1:7447", help="endpoint the local zenoh router listens on")
    p.add_argument("--fleet", default=keys.DEFAULT_FLEET, help="the mapping fleet the drones share")
    p.add_argument("--city-seed", type=int, default=7, help="procedural city seed")
    p.add_argument("--lidar", default="paper", help="LiDAR preset of the sims (the policy was trained with 'paper')")
    p.add_argument("--altitude-lock", action=argparse.BooleanOptionalAction, default=True,
                   help="sims hold their altitude (five actions), as the committed policy was trained")
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="DQN policy the drones fly")
    p.add_argument("--state-dir", default="var", help="map store, logs (relative to the working directory)")
    p.add_argument("--fresh", action="store_true", help="start with an empty map (delete the fleet's store first)")
    return p.parse_args(argv)


def plan(a: argparse.Namespace) -> list[tuple[str, list[str]]]:
    """(name, argv) of every child, router first."""
    py = [sys.executable, "-m"]
    bus = ["--mode", "client", "--connect", a.router, "--no-multicast-scouting"]
    store = str(Path(a.state_dir) / "store")
    drones = [f"d{i}" for i in range(a.drones)]
    out = [("router", py + ["aerotwin.common.router", "--listen", a.router, "--no-multicast-scouting",
                            "--instance", "local"])]
    for d in drones:
        out.append((f"sim-{d}", py + ["aerotwin.sim", *bus, "--instance", d, "--fleet", a.fleet, "--drone", d,
                                      "--city-seed", str(a.city_seed), "--lidar", a.lidar, "--run", "lockstep",
                                      *(["--altitude-lock"] if a.altitude_lock else [])]))
    out.append(("processor", py + ["aerotwin.processor", *bus, "--instance", "local", "--fleet", a.fleet,
                                   "--store", store]))
    deploy = ["--deploy", a.checkpoint, "--fleet", a.fleet]
    for d in drones:
        deploy += ["--drone", d]
    out.append(("trainer", py + ["aerotwin.trainer", *bus, "--instance", "local", *deploy]))
    out.append(("recon", py + ["aerotwin.recon", *bus, "--instance", "local", "--fleet", a.fleet]))
    out.append(("viewer", py + ["aerotwin.viewer", *bus, "--instance", "local", "--fleet", a.fleet,
                                "--port", str(a.port)]))
    return out


def _endpoint_addr(endpoint: str) -> tuple[str, int]:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    return host.strip("[]"), int(port)


def wait_port(host: str, port: int, timeout: float) -> bool:
    """True once ``host:port`` accepts TCP connections, False after ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


class HealthWatch:
    """Listens to every heartbeat on the router; says once when every service has been heard."""

    def __init__(self, router: str, expected: set[str]):
        from aerotwin.bus_schema import Health, SchemaError, keys
        from aerotwin.common.bus import zenoh_config
        import zenoh

        self.expected, self.seen, self.lock = set(expected), {}, threading.Lock()
        self.announced = False

        def on(sample: zenoh.Sample) -> None:
            try:
                h = Health.decode(sample.payload.to_bytes())
            except SchemaError:
                return
            with self.lock:
                self.seen[h.service] = h

        self.session = zenoh.open(zenoh_config("client", connect=[router], no_multicast_scouting=True))
        self.sub = self.session.declare_subscriber(keys.ALL_HEALTH, on)

    def check(self) -> None:
        with self.lock:
            missing = self.expected - set(self.seen)
        if not missing and not self.announced:
            self.announced = True
            log.info("every service heartbeats: %s", ", ".join(sorted(self.expected)))

    def close(self) -> None:
        self.session.close()


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    state = Path(a.state_dir)
    logs = state / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    if a.fresh:
        import shutil
        shutil.rmtree(state / "store" / a.fleet, ignore_errors=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    children = [Child(name, argv_, logs / f"{name}.log") for name, argv_ in plan(a)]

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    host, port = _endpoint_addr(a.router)
    router, services = children[0], children[1:]
    router.start(env)
    if not wait_port(host, port, 15.0):
        log.error("the zenoh router did not come up on %s (port in use?):\n%s", a.router, router.tail())
        _stop_all(children)
        return 1
    for c in services:
        c.start(env)
    watch = HealthWatch(a.router, {"sim", "processor", "trainer", "recon", "viewer"})
    url = f"http://127.0.0.1:{a.port}"
    log.info("aerotwin is up: %d drones in fleet %r; router %s; logs in %s", a.drones, a.fleet, a.router, logs)
    log.info("live twin: %s", url)
    if not a.no_browser:
        threading.Timer(3.0, lambda: webbrowser.open(url)).start()

    rc, end = 0, (time.monotonic() + a.duration) if a.duration else None
    try:
        while not stop.is_set():
            dead = [c for c in children if c.proc.poll() is not None]
            if dead:
                for c in dead:
                    log.error("%s exited with code %s; its last lines:\n%s", c.name, c.proc.returncode, c.tail())
                rc = 1
                break
            watch.check()
            if end is not None and time.monotonic() >= end:
                log.info("--duration %.0fs reached", a.duration)
                break
            stop.wait(0.5)
    finally:
        watch.close()
        _stop_all(children)
    log.info("stopped%s", "" if rc == 0 else f" (a service died: exit {rc})")
    return rc


def _stop_all(children: list[Child], grace: float = 10.0) -> None:
    """SIGTERM services first and the router last; SIGKILL whatever outlives the grace period."""
    for group in (children[1:], children[:1]):
        for c in group:
            if c.proc is not None and c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        end = time.monotonic() + grace
        for c in group:
            if c.proc is None:
                continue
            try:
                c.proc.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0fs; killing it", c.name, grace)
                c.proc.kill()
                c.proc.wait()
            if c.log_file is not None:
                c.log_file.close()


if __name__ == "__main__":
    raise SystemExit(main())
