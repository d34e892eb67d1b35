"""``aerotwin up``: the whole stack on this machine, without Docker (docs/design.md §3.4).

One zenoh router (a Python session in router mode) and every service as a child process connected
to it as a client. Prints where the viewer is, watches the heartbeats, stops everything cleanly on
Ctrl-C or after ``--duration``. A child that dies is restarted with exponential backoff (:class:`Supervision`);
only a crash loop, or any death under ``--no-restart``, stops the stack with a non-zero exit naming it.
The launcher heartbeats too (``aerotwin/health/launcher/local``, ``values``: ``restarts/{service}/{instance}``).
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
from dataclasses import asdict, dataclass, field
from pathlib import Path

from aerotwin.common.config import read_resolved_json, write_resolved_json
from aerotwin.stack import DEFAULT_CHECKPOINT, StackOptions, plan as stack_plan

log = logging.getLogger("aerotwin.up")

@dataclass
class Supervision:
    """How ``aerotwin up`` treats a child that dies: restarted after ``backoff_s`` · 2^(k−1) seconds (k: its
    deaths in a row, capped at ``backoff_max_s``; a child that stayed up ``stable_s`` starts again at k = 1),
    unless it died ``loop_deaths`` times within ``loop_window_s`` seconds, a crash loop, which stops the stack.
    ``restart=False`` is the fail-fast mode: the first death stops the stack."""

    restart: bool = True
    backoff_s: float = 0.5  # a router or service killed once is back before the clients' 1 s retry period ends
    backoff_max_s: float = 30.0  # a dependency that stays away (a full disk, a lost device) is retried twice a minute
    stable_s: float = 30.0  # up this long after a restart: the next death is a new incident, not the same one
    loop_deaths: int = 5  # the crash loop: 5 deaths within 60 s
    loop_window_s: float = 60.0


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    log_file: object = field(default=None, repr=False)
    restarts: int = 0
    deaths: list[float] = field(default_factory=list)  # monotonic times of its deaths
    in_a_row: int = 0  # deaths since it last stayed up ``stable_s``
    job: bool = False  # a run that ends by itself (the --train trainer): exit code 0 = done, not restarted
    finished: bool = False  # a job that exited 0: the stack stops cleanly
    started: float = 0.0
    due: float | None = None  # when a dead child is started again

    @property
    def health_key(self) -> str:
        """``{service}/{instance}`` as the child heartbeats (the launcher's ``restarts/...`` values use it)."""
        inst = self.argv[self.argv.index("--instance") + 1] if "--instance" in self.argv else "local"
        return f"{self.name.split('-', 1)[0]}/{inst}"

    def start(self, env: dict[str, str]) -> None:
        if self.log_file is not None:
            self.log_file.close()
        self.log_file = open(self.log_path, "ab", buffering=0)
        self.proc = subprocess.Popen(self.argv, stdout=self.log_file, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)
        self.started, self.due = time.monotonic(), None

    def exit_status(self) -> str:
        rc = self.proc.returncode if self.proc is not None else None
        if rc is not None and rc < 0:
            try:
                return f"killed by {signal.Signals(-rc).name}"
            except ValueError:
                return f"killed by signal {-rc}"
        return f"exit code {rc}"

    def died(self, now: float, sup: Supervision) -> bool:
        """Record a death and schedule the restart; True when it makes a crash loop."""
        self.in_a_row = 1 if now - self.started >= sup.stable_s else self.in_a_row + 1
        self.deaths = [t for t in self.deaths if now - t < sup.loop_window_s] + [now]
        self.due = now + min(sup.backoff_max_s, sup.backoff_s * 2 ** (self.in_a_row - 1))
        return len(self.deaths) >= sup.loop_deaths

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="aerotwin up", description=__doc__,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d = StackOptions()  # the defaults, each with its reason, live in the stack's declaration (services/stack.py)
    p.add_argument("--drones", type=int, default=d.drones, help="simulated drones mapping one shared fleet")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--no-browser", action="store_true", help="do not open the viewer in a browser")
    p.add_argument("--port", type=int, default=d.port, help="viewer HTTP port")
    p.add_argument("--router", default=d.router, help="endpoint the local zenoh router listens on")
    p.add_argument("--fleet", default=d.fleet, help="the mapping fleet the drones share")
    p.add_argument("--city-seed", type=int, default=d.city_seed, help="procedural city seed")
    p.add_argument("--lidar", default=d.lidar, help="LiDAR preset of the sims (the policy was trained with 'paper')")
    # The demo's twin (issue 13): the policy keeps the paper LiDAR and the per-episode maps it was trained on, in a
    # fleet of its own; each sim also casts a mapping LiDAR at the same poses into the twin's fleet (README, "The
    # live twin").
    p.add_argument("--map-lidar", default=d.map_lidar,
                   help="the twin's mapping LiDAR, cast at every step beside --lidar ('' = the twin maps the policy's "
                        "own scans)")
    p.add_argument("--map-range", type=float, default=d.map_range,
                   help="C_range of the twin's map, m: a third of a VLP-16's range, across a third of the 120 m city, "
                        "while the ground far outside it stays out (the policy's maps keep the paper's 10 m)")
    p.add_argument("--altitude", default=",".join(f"{x:g}" for x in d.altitude), metavar="LO,HI",
                   help="start altitudes of the drones, m (held with --altitude-lock); within the policy's 4-25 m")
    p.add_argument("--episode-steps", type=int, default=d.episode_steps,
                   help="steps per episode, as the policy was trained; each new episode starts somewhere else")
    p.add_argument("--altitude-lock", action=argparse.BooleanOptionalAction, default=d.altitude_lock,
                   help="sims hold their altitude (five actions; for checkpoints/dqn_lock.pt); the committed "
                        "policy flies the paper's seven actions")
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="DQN policy the drones fly (after a --train "
                   "run: STATE_DIR/train/policy.pt, the newest)")
    p.add_argument("--train", action="store_true", help="train instead of deploying: --drones lock-step sims, each in "
                   "a training fleet FLEET-train{i} of its own, one processor, the trainer learning from all of them "
                   "(checkpoints and TensorBoard in STATE_DIR/train, its curve in the viewer's trainer panel)")
    p.add_argument("--train-steps", type=int, default=None, help="with --train: environment steps of the run, all "
                   "sims together (default: the trainer's --total-steps); when the trainer is done the stack stops")
    p.add_argument("--buffer-size", type=int, default=d.buffer_size,
                   help="with --train: replay transitions (the committed checkpoint's recipe, ~2 GiB with the "
                        "explorer's observation, committed at start; the trainer's own default is the paper's 10^6, "
                        "~12.5 GiB)")
    p.add_argument("--foxglove", nargs="?", type=int, const=0, default=None, metavar="PORT", help="also run the "
                   "Foxglove bridge (aerotwin foxglove: the mapping fleet in Foxglove's well-known schemas) on PORT, "
                   "default the bridge's own (8765)")
    p.add_argument("--ros2", action="store_true", help="also publish the map, /tf and paths as ROS 2 topics over "
                   "rmw_zenoh on the router (the bridge's --ros2; without --foxglove, no WebSocket); not with --secure")
    p.add_argument("--state-dir", default=d.state_dir, help="map store, logs (relative to the working directory)")
    p.add_argument("--fresh", action="store_true", help="start with an empty map (delete the fleet's store first)")
    p.add_argument("--capacity-check", action=argparse.BooleanOptionalAction, default=True, help="say at start whether "
                   "this machine serves the drones at full rate (a ~1 s measurement), and when a service drops")
    p.add_argument("--secure", action="store_true", help="mutual TLS on every link (the router on tls/, the --router "
                   "port) and access control by certificate, default deny (README, \"Secure bus\")")
    p.add_argument("--certs", default=None, help="with --secure: the `aerotwin certs` folder (default: STATE_DIR/certs, "
                   "made on first use; missing drone certificates are added)")
    sup = Supervision()
    p.add_argument("--no-restart", action="store_true",
                   help="fail fast: the first child that dies stops the stack (non-zero exit naming it)")
    p.add_argument("--crash-loop", default=f"{sup.loop_deaths}/{sup.loop_window_s:g}", metavar="DEATHS/SECONDS",
                   help="a child that dies this often stops the stack (non-zero exit naming it)")
    p.add_argument("--backoff", default=f"{sup.backoff_s:g}/{sup.backoff_max_s:g}", metavar="FIRST/MAX",
                   help="restart delay in seconds: the first, doubled per death in a row up to the max")
    a = p.parse_args(argv)
    if a.ros2 and a.secure:
        p.error("--ros2 with --secure: the router's access control has no rule for ROS keys")
    if a.secure:  # the same host and port, scheme tls
        a.router = "tls/" + a.router.split("/", 1)[-1]
        a.certs = a.certs or str(Path(a.state_dir) / "certs")
    return a


def options(a: argparse.Namespace) -> StackOptions:
    """The launcher's flags as the stack's options (services/stack.py, the one wiring declaration)."""
    try:
        lo, hi = (float(x) for x in str(a.altitude).split(","))
    except ValueError:
        raise SystemExit(f"aerotwin up: --altitude LO,HI in metres, not {a.altitude!r}") from None
    return StackOptions(drones=a.drones, fleet=a.fleet, city_seed=a.city_seed, lidar=a.lidar, map_lidar=a.map_lidar,
                        map_range=a.map_range, altitude=(lo, hi), episode_steps=a.episode_steps,
                        altitude_lock=a.altitude_lock, checkpoint=a.checkpoint, port=a.port, router=a.router,
                        state_dir=a.state_dir, secure=a.secure, certs=a.certs or "", train=a.train,
                        train_steps=a.train_steps, buffer_size=a.buffer_size)


def plan(a: argparse.Namespace) -> list[tuple[str, list[str]]]:
    """(name, argv) of every child, router first: the stack's plan (services/stack.py) as processes."""
    return stack_plan(options(a)).children(sys.executable)


def write_resolved(a: argparse.Namespace) -> str:
    """STATE_DIR/config.json, beside the store, logs and training run it makes: the launcher's flags as resolved
    (``config``, what :func:`read_resolved` rebuilds), the stack's options and every child's argv, for the reader."""
    return write_resolved_json(a.state_dir, "up", vars(a), stack=asdict(options(a)), children=plan(a))


def read_resolved(path: str | os.PathLike) -> argparse.Namespace:
    """The flags of the ``aerotwin up`` that wrote ``path``: ``plan(read_resolved(path))`` is its plan again."""
    return argparse.Namespace(**read_resolved_json(path, "up")["config"])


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
    """Listens to every heartbeat on the router; says when every service has been heard (again, after a
    restart); publishes the launcher's own heartbeat (``launcher/local``: the ``restarts`` per child)."""

    def __init__(self, router: str, expected: set[str], certs: str | None = None):
        from aerotwin.bus_schema import Health, SchemaError, keys
        from aerotwin.common.bus import zenoh_config
        import zenoh

        self.expected, self.seen, self.lock = set(expected), {}, threading.Lock()
        self.heard: dict[str, float] = {}  # service -> monotonic time of its last heartbeat
        self.since: float | None = 0.0  # announce once every service was heard after this time
        self.received, self.seq, self.started = 0, 0, time.monotonic()

        def on(sample: zenoh.Sample) -> None:
            try:
                h = Health.decode(sample.payload.to_bytes())
            except SchemaError:
                return
            with self.lock:
                self.seen[h.service] = h
                self.heard[h.service] = time.monotonic()
                self.received += 1

        self.session = zenoh.open(zenoh_config("client", connect=[router], no_multicast_scouting=True, certs=certs,
                                               identity="router" if certs else None))
        self.sub = self.session.declare_subscriber(keys.ALL_HEALTH, on)
        self.pub = self.session.declare_publisher(keys.health("launcher", "local"))

    def restarted(self) -> None:
        """A child was restarted: say again when every service heartbeats."""
        self.since = time.monotonic()

    def check(self) -> None:
        if self.since is None:
            return
        with self.lock:
            missing = {s for s in self.expected if self.heard.get(s, -1.0) < self.since}
        if not missing:
            log.info("every service heartbeats%s: %s", " again" if self.since else "", ", ".join(sorted(self.expected)))
            self.since = None

    def beat(self, children: list[Child]) -> None:
        """The launcher's heartbeat (bus_schema ``health``; its ``values`` are this documented extension):
        ``restarts`` (all children), ``restarts/{service}/{instance}`` per child, ``running`` children."""
        from aerotwin.bus_schema import Health

        values = {"restarts": sum(c.restarts for c in children),
                  "running": sum(c.proc is not None and c.proc.poll() is None for c in children)}
        values.update({f"restarts/{c.health_key}": c.restarts for c in children})
        with self.lock:
            received = self.received
        msg = Health(t=time.time(), seq=self.seq, service="launcher", instance="local", received=received,
                     published=self.seq, rejected=0, queue_depth=0, uptime_s=time.monotonic() - self.started,
                     values=values)
        self.seq += 1
        try:
            self.pub.put(msg.encode())
        except Exception as e:  # the router is away: the next beat goes out once the session reconnects
            log.debug("launcher heartbeat not sent: %s", e)

    def close(self) -> None:
        self.session.close()


def supervision(a: argparse.Namespace) -> Supervision:
    """The ``--no-restart``, ``--crash-loop`` and ``--backoff`` flags as a :class:`Supervision`."""
    try:
        deaths, window = a.crash_loop.split("/")
        first, most = a.backoff.split("/")
        sup = Supervision(restart=not a.no_restart, backoff_s=float(first), backoff_max_s=float(most),
                          loop_deaths=int(deaths), loop_window_s=float(window))
    except ValueError:
        raise SystemExit(f"aerotwin up: --crash-loop DEATHS/SECONDS and --backoff FIRST/MAX, not "
                         f"{a.crash_loop!r} and {a.backoff!r}") from None
    if sup.loop_deaths < 1 or sup.backoff_s < 0 or sup.backoff_max_s < sup.backoff_s:
        raise SystemExit("aerotwin up: --crash-loop needs at least 1 death; --backoff needs 0 <= FIRST <= MAX")
    return sup


def supervise(children: list[Child], sup: Supervision, env: dict[str, str], now: float) -> tuple[int, str | None]:
    """One pass over the children: restart those whose backoff ran out, schedule those that just died.
    Returns (restarted, why the stack must stop or None)."""
    restarted = 0
    for c in children:
        if c.proc is None or c.proc.poll() is None or c.finished:
            continue
        if c.due is None:  # it just died
            if c.job and c.proc.returncode == 0:
                log.info("%s finished its run (exit code 0): nothing to restart", c.name)
                c.finished = True
                continue
            if not sup.restart:
                log.error("%s exited (%s); its last lines:\n%s", c.name, c.exit_status(), c.tail())
                return restarted, f"{c.name} exited ({c.exit_status()})"
            loop = c.died(now, sup)
            if loop:
                log.error("%s exited (%s): %d deaths within %.0f s, a crash loop; its last lines:\n%s", c.name,
                          c.exit_status(), len(c.deaths), sup.loop_window_s, c.tail())
                return restarted, f"{c.name} is crash-looping ({len(c.deaths)} deaths within {sup.loop_window_s:.0f} s)"
            log.error("%s exited (%s); restart %d in %.1f s; its last lines:\n%s", c.name, c.exit_status(),
                      c.restarts + 1, c.due - now, c.tail())
        elif now >= c.due:
            c.start(env)
            c.restarts += 1
            restarted += 1
            log.info("%s restarted (restart %d, pid %d)", c.name, c.restarts, c.proc.pid)
    return restarted, None


def ensure_certs(a: argparse.Namespace) -> None:
    """``--secure``: the certificates of every identity this stack runs, made (or completed) in ``a.certs``, then
    checked as each child will check its own (a bad one stops ``up`` here, in one line)."""
    from aerotwin.common.certs import CertError, check_identity, ensure, identities

    drones = [f"d{i}" for i in range(a.drones)]
    try:
        issued = ensure(a.certs, drones)
        for ident in identities(drones):
            check_identity(a.certs, ident)
    except CertError as e:
        raise SystemExit(f"aerotwin up: {e}") from None
    log.info("secure bus: certificates in %s%s", a.certs, f" (issued {', '.join(issued)})" if issued else "")


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    sup = supervision(a)
    if a.secure:
        ensure_certs(a)
    state = Path(a.state_dir)
    logs = state / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    if a.fresh:
        import shutil
        shutil.rmtree(state / "store" / a.fleet, ignore_errors=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    stack = stack_plan(options(a))
    write_resolved(a)
    jobs = {s.name for s in stack.services if s.job}
    children = [Child(name, argv_, logs / f"{name}.log", job=name in jobs) for name, argv_ in stack.children()]
    if a.foxglove is not None or a.ros2:  # one more router client; with --secure as the foxglove identity
        children.append(Child("foxglove", [sys.executable, "-m", "aerotwin.viewer.foxglove", "--mode", "client",
                                           "--connect", a.router, "--no-multicast-scouting", "--instance", "local",
                                           "--fleet", a.fleet] + (["--port", str(a.foxglove)] if a.foxglove else [])
                                + (["--certs", a.certs, "--identity", "foxglove"] if a.secure else [])
                                + (["--ros2"] + (["--no-websocket"] if a.foxglove is None else []) if a.ros2 else []),
                                logs / "foxglove.log"))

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
    from aerotwin.common import capacity  # issue 32: whether the drones fit, then a line when a service drops

    overload = capacity.on_up(a) if a.capacity_check else None  # noqa: F841 (it watches the heartbeats)
    for c in services:
        c.start(env)
    watch = HealthWatch(a.router, stack.expected | ({"foxglove"} if a.foxglove is not None or a.ros2 else set()),
                        a.certs if a.secure else None)
    url = f"http://127.0.0.1:{a.port}"
    log.info("aerotwin is up: %d drones in fleet %r; router %s; logs in %s; %s", a.drones, a.fleet, a.router, logs,
             f"children restarted after {sup.backoff_s:g} s doubling to {sup.backoff_max_s:g} s, a crash loop "
             f"({sup.loop_deaths} deaths in {sup.loop_window_s:g} s) stops the stack" if sup.restart
             else "--no-restart: the first child that dies stops the stack")
    log.info("live twin: %s", url)
    if not a.no_browser:
        threading.Timer(3.0, lambda: webbrowser.open(url)).start()

    rc, why, end = 0, None, (time.monotonic() + a.duration) if a.duration else None
    next_beat = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            restarted, why = supervise(children, sup, env, now)
            if why is not None:
                rc = 1
                break
            if any(c.finished for c in children):
                log.info("the training run finished (%s): stopping", Path(a.state_dir) / "train" / "policy.pt")
                break
            if restarted:
                watch.restarted()
            watch.check()
            if now >= next_beat:
                watch.beat(children)
                next_beat = now + 1.0
            if end is not None and now >= end:
                log.info("--duration %.0fs reached", a.duration)
                break
            stop.wait(0.2)
    finally:
        watch.close()
        _stop_all(children)
    log.info("stopped%s", "" if rc == 0 else f": {why} (exit {rc})")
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
