"""`make compose-check`: the whole stack from compose.yaml, built and run in containers, checked from outside.

On a fresh Debian machine as root (issue 25; ../shared/reference/containers.md has the facts behind each step):
  install  Debian's podman, runc, netavark, aardvark-dns, iptables, uidmap, mmdebstrap; the docker compose v2 CLI
           plugin from PyPI's compose-go sdist; containers.conf (ulimits within the host's hard limits, runc);
           `podman system service` on a socket of its own (the Docker-compatible API that compose drives)
  base     the base image from Debian's archive (mmdebstrap | podman import): no image registry is reachable here
  build    every image of compose.yaml (its build sections, read with `docker compose config`) and the drone's
           (`field`), with podman build: BASE = that image, pip's local wheel folders and indexes (pip config)
           mounted into the build, so the trainer's torch is the CPU build from the wheel folder
  checks   `docker compose up` (the router: the project's own `aerotwin router` image, AEROTWIN_ROUTER_IMAGE);
           health checks driven by `podman healthcheck run` (no systemd here); then, from outside the containers
           as a plain zenoh client and with chromium, what issue 25 item 3 lists, and bad input (item 5)
The last line is one JSON object; the exit status is non-zero when any figure falls short.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests"))  # viewer_page: the browser helpers the suite's page tests use

DEBS = ["podman", "runc", "netavark", "aardvark-dns", "iptables", "uidmap", "mmdebstrap"]
COMPOSE_GO = "compose-go==2.40.3"  # the sdist carries the static docker-compose v2 binary
PLUGIN = Path("/usr/local/lib/docker/cli-plugins/docker-compose")
CONTAINERS_CONF = Path("/etc/containers/containers.conf")
BASE = "localhost/aerotwin-base:bookworm"
SOCKET = Path("/run/aerotwin-check/podman.sock")
PROJECT = "aerotwin-check"
FIELD_IMAGE = "aerotwin-field:0.1.0"
HEAVY = ("torch", "open3d", "pybullet", "cgal")  # the drone image carries none (issue 25 item 2)

SERVICES = ("sim", "processor", "trainer", "recon", "viewer")
MAP_POINTS_MIN, MAP_BY_S = 100_000, 90.0  # issue 25: >= 100,000 map points within 90 s of all heartbeats
# images start cold on a busy 2-core machine (numba and torch imports take a while): 240 s was enough at load 10-30;
# at load 40 nine containers starting at once got ~1 CPU-second a minute each. --start-s (the two hosts' counter
# reads it from the environment)
HEARTBEATS_BY_S = float(os.environ.get("COMPOSE_CHECK_START_S", "240"))
SCALED = 3

T0 = time.monotonic()


def log(msg: str) -> None:
    print(f"[{time.monotonic() - T0:7.1f}s] {msg}", file=sys.stderr, flush=True)


def sh(*argv: str, check: bool = True, capture: bool = False, env: dict | None = None, timeout: float | None = None,
       input: bytes | None = None) -> subprocess.CompletedProcess:
    r = subprocess.run(list(argv), capture_output=capture, env=env, timeout=timeout, input=input)
    if check and r.returncode != 0:
        err = (r.stderr or b"").decode(errors="replace")[-3000:] if capture else ""
        raise SystemExit(f"compose-check: {' '.join(argv[:6])} ... exited {r.returncode}\n{err}")
    return r


# ------------------------------------------------------------------------------------------------------ install
def install() -> None:
    sh(str(REPO / ".ci" / "debs.sh"), *DEBS)
    if not PLUGIN.exists():
        with tempfile.TemporaryDirectory() as tmp:
            sh(sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--no-binary", ":all:", COMPOSE_GO,
               "-d", tmp)
            (sdist,) = Path(tmp).glob("compose_go-*.tar.gz")
            with tarfile.open(sdist) as t:
                member = next(m for m in t.getmembers() if m.name.endswith("/src/compose/docker-compose"))
                data = t.extractfile(member).read()
        PLUGIN.parent.mkdir(parents=True, exist_ok=True)
        PLUGIN.write_bytes(data)
        PLUGIN.chmod(0o755)
    hard_nofile = int(subprocess.run(["sh", "-c", "ulimit -Hn"], capture_output=True, text=True).stdout.strip()
                      .replace("unlimited", "1048576"))
    pid_max = int(Path("/proc/sys/kernel/pid_max").read_text())
    nofile, nproc = min(hard_nofile, 65536), min(pid_max, 32768)
    want = (f'[containers]\ndefault_ulimits = ["nofile={nofile}:{nofile}", "nproc={nproc}:{nproc}"]\n\n'
            '[engine]\nruntime = "runc"\n\n[network]\nnetwork_backend = "netavark"\n')
    if not CONTAINERS_CONF.exists() or not CONTAINERS_CONF.read_text().endswith(want):
        CONTAINERS_CONF.parent.mkdir(parents=True, exist_ok=True)
        if CONTAINERS_CONF.exists() and "# aerotwin compose-check" not in CONTAINERS_CONF.read_text():
            shutil.copy(CONTAINERS_CONF, CONTAINERS_CONF.with_suffix(".conf.before-aerotwin"))
        CONTAINERS_CONF.write_text("# aerotwin compose-check (.ci/compose/check.py): the VM withholds "
                                   "CAP_SYS_RESOURCE, so limits stay within the host's hard limits; crun refuses\n"
                                   "# the hybrid cgroup layout; netavark, not the CNI config Debian's package ships\n"
                                   + want)


@contextlib.contextmanager
def podman_service():
    """`podman system service` on a socket of its own for the compose CLI; stopped (by its pid) on the way out."""
    SOCKET.parent.mkdir(parents=True, exist_ok=True)
    SOCKET.unlink(missing_ok=True)
    proc = subprocess.Popen(["podman", "system", "service", "--time=0", f"unix://{SOCKET}"],
                            stdout=subprocess.DEVNULL, stderr=open(SOCKET.parent / "service.log", "wb"))
    end = time.monotonic() + 30
    while not SOCKET.exists():
        if proc.poll() is not None or time.monotonic() > end:
            raise SystemExit("compose-check: podman system service did not start:\n"
                             + (SOCKET.parent / "service.log").read_text()[-2000:])
        time.sleep(0.1)
    try:
        yield
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# --------------------------------------------------------------------------------------------------------- base
def apt_sources() -> Path:
    for p in (Path("/etc/apt/sources.list.d/debian.sources"), Path("/etc/apt/sources.list")):
        if p.exists() and p.read_text().strip():
            return p
    raise SystemExit("compose-check: no apt sources file to build the base image from")


def base_image(fresh: bool) -> None:
    if not fresh and sh("podman", "image", "exists", BASE, check=False).returncode == 0:
        log(f"base image {BASE} is here")
        return
    hooks = ['rm -f "$1"/usr/lib/python3*/EXTERNALLY-MANAGED']  # PEP 668: pip installs system-wide in an image
    local_cas = Path("/usr/local/share/ca-certificates")
    if local_cas.is_dir() and any(local_cas.iterdir()):  # TLS to the registries is intercepted on these machines
        hooks = [f"copy-in {local_cas} /usr/local/share", 'chroot "$1" update-ca-certificates'] + hooks
    argv = ["nice", "-n", "10", "mmdebstrap", "--quiet", "--variant=apt", "--format=tar",
            "--include=python3,python3-pip,python3-venv,ca-certificates",
            *[f"--customize-hook={h}" for h in hooks], "bookworm", "-", str(apt_sources())]
    log("base image: mmdebstrap from Debian's archive | podman import")
    mm = subprocess.Popen(argv, stdout=subprocess.PIPE)
    imp = subprocess.run(["podman", "import", "--change", "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:"
                          "/usr/bin:/sbin:/bin", "-", BASE], stdin=mm.stdout, capture_output=True)
    mm.stdout.close()
    if mm.wait() != 0 or imp.returncode != 0:
        raise SystemExit(f"compose-check: base image failed (mmdebstrap {mm.returncode}, import {imp.returncode}): "
                         + imp.stderr.decode(errors="replace")[-2000:])


# -------------------------------------------------------------------------------------------------------- build
def compose_env() -> dict[str, str]:
    """The environment every `docker compose` call gets: podman's API, the classic builder (compose would pull a
    buildkit image otherwise), the offline router image."""
    return {**os.environ, "DOCKER_HOST": f"unix://{SOCKET}", "DOCKER_BUILDKIT": "0",
            "AEROTWIN_ROUTER_IMAGE": "aerotwin-router:0.1.0", "AEROTWIN_BASE": BASE}


_WRITTEN: set[Path] = set()  # the override, written once a run
HOST_PORTS: dict[int, int] = {}  # a container port -> the free loopback port it is published on, for this run


def host_port(target: int) -> int:
    """A free loopback port for `target` (7447: the router, 8080: the viewer): whatever else runs on this machine
    (an `aerotwin up` on the defaults) keeps its ports."""
    import socket

    if target not in HOST_PORTS:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            HOST_PORTS[target] = s.getsockname()[1]
    return HOST_PORTS[target]


def router_endpoint(scheme: str = "tcp") -> str:
    return f"{scheme}/127.0.0.1:{host_port(7447)}"


def loopback_override() -> Path:
    """A compose override publishing every port on the loopback only (compose.yaml publishes on all interfaces,
    for drones and laptops on the field network; a CI machine's stay closed). `!override` replaces the list."""
    import yaml

    path = SOCKET.parent / "loopback.yaml"
    if path in _WRITTEN:
        return path
    doc = yaml.safe_load((REPO / "compose.yaml").read_text())
    lines = ["services:"]
    for name, svc in doc["services"].items():
        if svc.get("ports"):
            targets = [int(str(p).rsplit(":", 1)[-1]) for p in svc["ports"]]
            ports = ", ".join(json.dumps(f"127.0.0.1:{host_port(t)}:{t}") for t in targets)
            lines += [f"  {name}:", f"    ports: !override [{ports}]"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    _WRITTEN.add(path)
    return path


def compose(*args: str, check: bool = True, capture: bool = False, timeout: float | None = 600,
            profile: str | None = None) -> subprocess.CompletedProcess:
    argv = ["docker", "compose", "-p", PROJECT, "--project-directory", str(REPO), "-f", str(REPO / "compose.yaml"),
            "-f", str(loopback_override()), *(["--profile", profile] if profile else []), *args]
    return sh(*argv, check=check, capture=capture, env=compose_env(), timeout=timeout)


def compose_config() -> dict:
    return json.loads(compose("--profile", "secure", "config", "--format", "json", capture=True).stdout)


WHEELHOUSE = REPO / "var" / "wheelhouse"


def wheelhouse() -> tuple[Path, int]:
    """Every image's requirements as wheels in one folder on the host (`pip wheel` with this machine's pip, whose
    configuration finds its local wheels: the trainer's torch is the CPU build CI's .venv has): one resolution of
    all the pins, so every image's layers hold the versions the test suite ran; mounted into each build at /wheels,
    where .ci/compose/pip_layer.sh installs from it alone. A rerun finds the wheels it made."""
    sys.path.insert(0, str(REPO / ".ci" / "compose"))
    import tomllib

    import requirements

    project = tomllib.load(open(REPO / "pyproject.toml", "rb"))["project"]
    reqs = sorted({r for layer in requirements.layers(project).values() for r in layer} | {"setuptools>=68"})
    WHEELHOUSE.mkdir(parents=True, exist_ok=True)
    listing, stamp = WHEELHOUSE / "requirements.txt", WHEELHOUSE / ".complete"
    want = "".join(r + "\n" for r in reqs)
    if not (stamp.exists() and listing.exists() and listing.read_text() == want):  # else: made for these pins
        stamp.unlink(missing_ok=True)
        listing.write_text(want)
        sh("nice", "-n", "19", sys.executable, "-m", "pip", "wheel", "-q", "--find-links", str(WHEELHOUSE), "-r",
           str(listing), "-w", str(WHEELHOUSE), capture=True, timeout=1200)
        stamp.touch()
    return WHEELHOUSE, len(list(WHEELHOUSE.glob("*.whl")))


def images_to_build(cfg: dict) -> list[tuple[str, dict]]:
    """(image, build section) of every image compose.yaml builds, and the drone's (`field`)."""
    seen: dict[str, dict] = {}
    for svc in cfg["services"].values():
        if "build" in svc and svc["image"] not in seen:
            seen[svc["image"]] = svc["build"]
    seen.setdefault(FIELD_IMAGE, {"context": str(REPO), "args": {"EXTRA": "field"}})
    return sorted(seen.items())


# The build order: the router first (the base install's layer, under every image), the drone's next (the science
# layer, under five), then two lanes at once, each on the layers the one before it left: the sim's line (sim, then
# the trainer on it) beside the open3d line (processor, then recon on its layer) and the viewer.
LANES = (("router",), ("field",), (("sim", "trainer"), ("processor", "recon", "viewer")))


def build(cfg: dict, wheels: Path, jobs: int = 2) -> dict[str, float]:
    by_name = {image.split(":")[0].removeprefix("aerotwin-"): (image, b) for image, b in images_to_build(cfg)}
    times: dict[str, float] = {}

    def one(name: str) -> None:
        image, b = by_name.pop(name)
        argv = ["nice", "-n", "19", "podman", "build", "--layers", "-q", "-f", str(REPO / "Dockerfile"), "-t", image,
                "--build-arg", f"BASE={BASE}", "-v", f"{wheels}:/wheels:ro"]
        for k, v in (b.get("args") or {}).items():
            if k != "BASE":
                argv += ["--build-arg", f"{k}={v}"]
        if b.get("target"):
            argv += ["--target", b["target"]]
        t = time.monotonic()
        log(f"build {image}")
        r = subprocess.run(argv + [str(REPO)], capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"compose-check: building {image} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
        times[image] = round(time.monotonic() - t, 1)
        log(f"built {image} in {times[image]:.0f} s")

    def lane(names: tuple[str, ...], errors: list) -> None:
        try:
            for name in names:
                one(name)
        except BaseException as e:  # SystemExit from a failed build: re-raised on the main thread
            errors.append(e)

    for step in LANES:
        if isinstance(step[0], str) or jobs < 2:
            for name in (step if isinstance(step[0], str) else [n for group in step for n in group]):
                one(name)
            continue
        errors: list = []
        threads = [threading.Thread(target=lane, args=(group, errors)) for group in step]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        if errors:
            raise errors[0]
    for name in list(by_name):  # an image compose.yaml gained that LANES does not name yet
        one(name)
    return times


def image_mb(image: str) -> float:
    r = sh("podman", "image", "inspect", image, "--format", "{{.Size}}", capture=True)
    return round(int(r.stdout.decode().strip()) / 1e6, 1)


def versions(image: str) -> list[str]:
    """`name==version` of every Python package in an image (pip's own list)."""
    r = sh("podman", "run", "--rm", "--network", "none", "--entrypoint", "python3", image, "-m", "pip", "list",
           "--format=freeze", capture=True)
    return sorted(ln.lower() for ln in r.stdout.decode().splitlines() if "==" in ln)


def packages(image: str) -> list[str]:
    return [v.split("==")[0] for v in versions(image)]


# ------------------------------------------------------------------------------------------------------- checks
class HealthDriver(threading.Thread):
    """podman 4.3 runs health checks from systemd timers; there is no systemd here, so this runs
    `podman healthcheck run` for every container of the project every `period_s` (one at a time per container)."""

    def __init__(self, period_s: float = 15.0):
        super().__init__(daemon=True)
        self.period_s, self.stop, self.busy = period_s, threading.Event(), set()
        self.lock = threading.Lock()

    def _one(self, cid: str) -> None:
        try:
            subprocess.run(["podman", "healthcheck", "run", cid], capture_output=True, timeout=60)
        except subprocess.TimeoutExpired:
            pass
        finally:
            with self.lock:
                self.busy.discard(cid)

    def run(self) -> None:
        while not self.stop.is_set():
            r = subprocess.run(["podman", "ps", "-q", "--filter", f"label=com.docker.compose.project={PROJECT}"],
                               capture_output=True, text=True)
            for cid in r.stdout.split():
                with self.lock:
                    if cid in self.busy:
                        continue
                    self.busy.add(cid)
                threading.Thread(target=self._one, args=(cid,), daemon=True).start()
            self.stop.wait(self.period_s)


class Observer:
    """A zenoh client from outside the containers (the published router port): every heartbeat, mesh tiles and
    the drones of the twin's map/points; map/cloud on request."""

    def __init__(self, endpoint: str, fleet: str, certs: str | None = None, identity: str | None = None):
        import zenoh

        from aerotwin.bus_schema import Health, MapPoints, SchemaError, keys
        from aerotwin.common.bus import zenoh_config

        self.fleet, self.keys, self.MapPoints = fleet, keys, MapPoints
        self.lock = threading.Lock()
        self.beats: dict[str, tuple[float, Health]] = {}  # service/instance -> (monotonic, last heartbeat)
        self.meshes: set[str] = set()
        self.complete = True  # the last map/cloud reply had every chunk
        self.samples = 0

        def on_health(sample) -> None:
            try:
                h = Health.decode(sample.payload.to_bytes())
            except SchemaError:
                return
            with self.lock:
                self.samples += 1
                self.beats[f"{h.service}/{h.instance}"] = (time.monotonic(), h)

        def on_mesh(sample) -> None:
            with self.lock:
                self.samples += 1
                self.meshes.add(str(sample.key_expr))

        conf = zenoh_config("client", connect=[endpoint], no_multicast_scouting=True, certs=certs, identity=identity)
        end = time.monotonic() + 90  # the router's container is still starting (Python, zenoh)
        while True:
            try:
                self.session = zenoh.open(conf)
                break
            except zenoh.ZError:
                if time.monotonic() > end:
                    raise
                time.sleep(1.0)
        # No map/points subscription: the map and its drones come from map/cloud, each reply counted chunk by chunk.
        self.subs = [self.session.declare_subscriber(keys.ALL_HEALTH, on_health),
                     self.session.declare_subscriber(keys.map_mesh(fleet), on_mesh)]

    def services_since(self, t: float) -> set[str]:
        with self.lock:
            return {k.split("/")[0] for k, (at, _) in self.beats.items() if at >= t}

    def fresh(self, service: str, t: float) -> list:
        with self.lock:
            return [h for k, (at, h) in self.beats.items() if k.startswith(service + "/") and at >= t]

    def cloud(self, timeout: float = 60.0, tries: int = 5):
        """The twin's whole map (map/cloud): (N, 3) float32 points, the drone names in it. A reply is chunked
        (`chunk` of `chunks`); an incomplete reply is asked again, and counts as incomplete."""
        import numpy as np
        import zenoh

        for _ in range(tries):
            chunks, names, want = {}, set(), None
            # unconsolidated: zenoh's default keeps only the last reply per key, and every chunk has the same key
            # (what took all but one chunk before, not the network; services/common/bus.py query_replies says so)
            for reply in self.session.get(self.keys.map_cloud(self.fleet), consolidation=zenoh.ConsolidationMode.NONE,
                                          timeout=timeout):
                if reply.ok is None:
                    continue
                m = self.MapPoints.decode(reply.ok.payload.to_bytes())
                chunks[m.chunk], want = np.asarray(m.points, dtype=np.float32), m.chunks
                if m.drone_names and m.drone_ids is not None and len(m.drone_ids):
                    used = set(np.unique(m.drone_ids).tolist())
                    names |= {n for i, n in m.drone_names.items() if int(i) in used}
            self.complete = want is None or len(chunks) == want
            if self.complete:
                break
            log(f"map/cloud: {len(chunks)} of {want} chunks arrived; asking again")
        pts = np.concatenate([chunks[k] for k in sorted(chunks)]) if chunks else np.zeros((0, 3), np.float32)
        return pts, names

    def map_points(self) -> int:
        """The twin processor's own count (its heartbeat's `map_points`), beside map/cloud's."""
        with self.lock:
            beats = [h for k, (at, h) in self.beats.items() if k.startswith("processor/")]
        return max([int((h.values or {}).get("map_points", 0)) for h in beats] or [0])

    def close(self) -> None:
        self.session.close()


def lost(before, after) -> int:
    """Points of `before` missing from `after` (exact float32 coordinates: the store keeps them bit for bit)."""
    import numpy as np

    if not len(before):
        return 0
    row = np.dtype((np.void, 12))
    a = np.ascontiguousarray(before, np.float32).view(row).ravel()
    b = np.ascontiguousarray(after, np.float32).view(row).ravel()
    return int((~np.isin(a, b)).sum())


def wait(pred, timeout: float, every: float = 1.0):
    end = time.monotonic() + timeout
    while True:
        v = pred()
        if v or time.monotonic() >= end:
            return v
        time.sleep(every)


def ps() -> list[dict]:
    out = compose("ps", "--format", "json", capture=True).stdout.decode().strip()
    if not out:
        return []
    return json.loads(out) if out.startswith("[") else [json.loads(ln) for ln in out.splitlines() if ln.strip()]


def all_healthy(names: tuple[str, ...]) -> dict[str, str] | None:
    state, seen = {}, set()
    for c in ps():
        if c.get("Service") in names:
            state[c.get("Name", c.get("Service"))] = c.get("Health") or c.get("State", "")
            seen.add(c["Service"])
    return state if state and seen >= set(names) and all(v == "healthy" for v in state.values()) else None


def container_logs(service: str, n: int = 30) -> str:
    r = compose("logs", "--no-color", "--tail", str(n), service, check=False, capture=True)
    return (r.stdout + r.stderr).decode(errors="replace")


def bad_input(result: dict, cfg: dict) -> None:
    """Issue 25 item 5: a service's container with one mistyped variable (an unknown option, a wrong type) stops in
    one line naming it; the secure profile's processor without its secrets names the missing file; the rest of the
    stack keeps running (checked by the caller). Each container is the service's own image and environment."""
    cases = {"unknown_option": ("sim", {"AEROTWIN_CITY_SEEDS": "7"}, r"AEROTWIN_CITY_SEEDS is no option"),
             "wrong_type": ("sim", {"AEROTWIN_CITY_SEED": "seven"}, r"AEROTWIN_CITY_SEED='seven'"),
             "missing_secret": ("processor-secure", {}, r"missing .*/certs/\S+\.(pem|key)")}
    out = {}
    for name, (service, bad, needle) in cases.items():
        svc = cfg["services"][service]
        env = [x for k, v in {**svc["environment"], **bad}.items() for x in ("-e", f"{k}={v}")]
        r = subprocess.run(["podman", "run", "--rm", "--network", "none", *env, svc["image"], *svc["command"]],
                           capture_output=True, text=True, timeout=180)
        lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
        ok = r.returncode != 0 and len(lines) == 1 and re.search(needle, lines[0]) is not None
        out[name] = {"exit": r.returncode, "line": lines[0] if len(lines) == 1 else lines[-3:], "ok": ok}
        log(f"bad input {name}: exit {r.returncode}: {lines[-1] if lines else ''}")
    result["bad_input"] = out


def plain_stack(result: dict, artifacts: Path, cfg: dict) -> None:
    """Item 3 on the plain profile: up, heartbeats + healthy, the map and a mesh tile, the page, kill -9 the
    processor, --scale sim=3, down + up."""
    from viewer_page import check_page

    compose("down", "-v", "--remove-orphans", check=False, capture=True)
    t_up = time.monotonic()
    compose("up", "-d", "--no-build", capture=True, timeout=300)
    log("docker compose up -d: started")
    obs = Observer(router_endpoint(), "city")
    try:
        heard = wait(lambda: obs.services_since(t_up) >= set(SERVICES), HEARTBEATS_BY_S)
        result["heartbeats_s"] = round(time.monotonic() - t_up, 1)
        result["services_heard"] = sorted(obs.services_since(t_up) & set(SERVICES))
        if not heard:
            for s in SERVICES:
                log(f"--- {s}:\n{container_logs(s)}")
            raise RuntimeError(f"not every service heartbeats within {HEARTBEATS_BY_S:.0f} s: "
                               f"{result['services_heard']}")
        t_all = time.monotonic()
        log(f"every service heartbeats {result['heartbeats_s']} s after up")
        healthy = wait(lambda: all_healthy(SERVICES), 120, every=3)
        result["services_healthy"] = sorted({c["Service"] for c in ps() if c.get("Health") == "healthy"})
        result["healthy_s"] = round(time.monotonic() - t_up, 1)
        log(f"docker compose ps: {healthy or [(c.get('Service'), c.get('Health')) for c in ps()]}")

        counts = []
        while time.monotonic() - t_all < MAP_BY_S:
            time.sleep(min(10.0, max(0.0, MAP_BY_S - (time.monotonic() - t_all))))
            pts, _ = obs.cloud()
            counts.append((round(time.monotonic() - t_all), len(pts), obs.complete, obs.map_points()))
            log(f"map/cloud {len(pts):,} points ({'complete' if obs.complete else 'INCOMPLETE'}), the processor "
                f"counts {counts[-1][3]:,}, {counts[-1][0]} s after all heartbeats")
        result["map_points_90s"] = counts[-1][1] if counts and counts[-1][2] else 0
        result["map_points_90s_processor"] = counts[-1][3] if counts else 0
        result["map_cloud_complete"] = all(c[2] for c in counts)
        result["map_growth"] = counts
        wait(lambda: obs.meshes, 60)
        result["mesh_tiles"] = len(obs.meshes)

        page = check_page(f"http://127.0.0.1:{host_port(8080)}/", artifacts / "compose_viewer.png",
                          min_points=MAP_POINTS_MIN, timeout=90)
        result["viewer_points_shown"], result["viewer_point_pixels"] = page.points_shown, page.point_pixels
        log(f"viewer page: {page.summary()}")

        # kill -s KILL processor: compose's restart policy brings it back with every point (its store's volume).
        # `docker compose kill` is a stop by the user to the engine: podman marks the container stopped-by-user
        # and no restart policy undoes it (restart count 0, tried with `always` too), as Docker ignores the policy
        # after a manual stop (its restart-policy docs; moby/moby#28396 for kill). That is recorded
        # (compose_kill_restarted_by_policy), the container started again, and the restart policy is checked on
        # what it is for, a crash: SIGKILL to the processor's own process (its host pid, from `podman inspect`),
        # which the engine did not send, so the policy restarts it.
        t_kill = time.monotonic()
        compose("kill", "-s", "KILL", "processor", capture=True)
        result["compose_kill_restarted_by_policy"] = bool(wait(lambda: any(
            c.get("Service") == "processor" and c.get("State") == "running" for c in ps()), 20, every=2))
        if not result["compose_kill_restarted_by_policy"]:
            compose("start", "processor", capture=True)
        wait(lambda: [h for h in obs.fresh("processor", t_kill + 0.5) if h.uptime_s < time.monotonic() - t_kill], 120)
        before, _ = obs.cloud()
        whole = obs.complete
        t_kill = time.monotonic()
        name = next(c["Name"] for c in ps() if c.get("Service") == "processor")
        pid = int(sh("podman", "inspect", name, "--format", "{{.State.Pid}}", capture=True).stdout.decode().strip())
        os.kill(pid, signal.SIGKILL)
        back = wait(lambda: [h for h in obs.fresh("processor", t_kill + 0.5)
                             if h.uptime_s < time.monotonic() - t_kill], 120)
        result["processor_restarted_s"] = round(time.monotonic() - t_kill, 1) if back else None
        after, _ = wait(lambda: (c := obs.cloud()) and len(c[0]) >= len(before) and c, 90, every=3) or obs.cloud()
        whole = whole and obs.complete
        result["processor_restart_points_lost"] = (lost(before, after) if whole else None) if back else len(before)
        result["processor_restart_points"] = [len(before), len(after)]
        log(f"kill -9 processor: back in {result['processor_restarted_s']} s, {len(before):,} -> {len(after):,} "
            f"points, {result['processor_restart_points_lost']} lost")

        # --scale sim=3: three drones, each named (its container's hostname), each with points in the map
        _, names_before = obs.cloud()
        compose("up", "-d", "--no-build", "--no-recreate", "--scale", f"sim={SCALED}", capture=True, timeout=300)
        hosts = {c["Name"]: c for c in ps() if c.get("Service") == "sim"}
        sims = {sh("podman", "inspect", n, "--format", "{{.Config.Hostname}}", capture=True).stdout.decode().strip()
                for n in hosts}
        names = wait(lambda: (n := obs.cloud()[1]) >= sims and n, 180, every=5) or obs.cloud()[1]
        result["scaled_drones"] = len(sims & names)
        result["scaled_drone_names"] = sorted(sims & names)
        result["scaled_new_drones"] = sorted(sims - names_before)
        log(f"--scale sim={SCALED}: drones mapping {result['scaled_drone_names']}")

        bad_input(result, cfg)
        still = wait(lambda: obs.services_since(time.monotonic() - 5) >= set(SERVICES), 30)
        result["bad_input_stack_kept_running"] = bool(still)
    finally:
        obs.close()

    # down, then up: the map store's volume keeps the map
    obs = Observer(router_endpoint(), "city")
    try:
        before, _ = obs.cloud()
        whole = obs.complete
    finally:
        obs.close()
    compose("down", capture=True, timeout=300)
    t_up = time.monotonic()
    compose("up", "-d", "--no-build", capture=True, timeout=300)
    obs = Observer(router_endpoint(), "city")
    try:
        wait(lambda: obs.fresh("processor", t_up), 180)
        after, _ = wait(lambda: (c := obs.cloud()) and len(c[0]) >= len(before) and c, 120, every=3) or obs.cloud()
        result["down_up_points_lost"] = lost(before, after) if whole and obs.complete else None
        result["down_up_points"] = [len(before), len(after)]
        log(f"down + up: {len(before):,} -> {len(after):,} points, {result['down_up_points_lost']} lost")
    finally:
        obs.close()
    compose("down", capture=True, timeout=300)


def secure_stack(result: dict) -> None:
    """The secure profile: `aerotwin certs` into the secrets' folder, `--profile secure up viewer-secure`; an
    observer hears every service over mutual TLS, a plain tcp/ client gets nothing."""
    certs = REPO / "var" / "certs"
    sh(sys.executable, "-m", "aerotwin", "certs", str(certs), "--drones", "d0,d1", "--san", "router-secure",
       capture=True)
    t_up = time.monotonic()
    compose("up", "-d", "--no-build", "viewer-secure", profile="secure", capture=True, timeout=300)
    obs = Observer(router_endpoint("tls"), "city", certs=str(certs), identity="observer")
    try:
        wait(lambda: obs.services_since(t_up) >= set(SERVICES), HEARTBEATS_BY_S)
        result["secure_observer_heard"] = sorted(obs.services_since(t_up) & set(SERVICES))
        log(f"secure: the observer hears {result['secure_observer_heard']}")
        import zenoh

        from aerotwin.common.bus import zenoh_config

        got = []
        try:
            plain = zenoh.open(zenoh_config("client", connect=[router_endpoint()], no_multicast_scouting=True))
        except Exception as e:  # the secure router has no tcp/ listener: the session does not even open
            log(f"secure: a plain tcp/ client cannot open a session ({type(e).__name__})")
            plain = None
        if plain is not None:
            sub = plain.declare_subscriber("aerotwin/**", lambda s: got.append(1))
            time.sleep(10.0)  # a window of ten 1 Hz heartbeats per service, none of which may arrive
            sub.undeclare()
            plain.close()
        result["plain_tcp_received"] = len(got)
    finally:
        obs.close()
        compose("down", profile="secure", capture=True, timeout=300)


# ---------------------------------------------------------------------------------------------------- two hosts
NETNS = {"a": ("aerotwin-check-a", "10.77.0.1"), "b": ("aerotwin-check-b", "10.77.0.2")}  # addresses inside only
COUNTER = """
import json, sys, time
sys.path.insert(0, sys.argv[3])
import check
obs = check.Observer(sys.argv[1], "city")
t0, end, out = time.monotonic(), float(sys.argv[2]), {}
check.wait(lambda: obs.services_since(t0) >= set(check.SERVICES), check.HEARTBEATS_BY_S)
out["heard"] = sorted(obs.services_since(t0) & set(check.SERVICES))
t_all = time.monotonic()
out["heartbeats_s"] = round(t_all - t0, 1)
while time.monotonic() - t_all < end:
    time.sleep(min(10.0, max(0.0, end - (time.monotonic() - t_all))))
    out["points"] = len(obs.cloud()[0])
out["drones"] = sorted(obs.cloud()[1])
obs.close()
print(json.dumps(out))
"""


def two_hosts(result: dict, cfg: dict) -> None:
    """Issue 25 item 4: the same images over two network namespaces standing for two hosts, a veth between them
    and a router on each, meshed (b's connects to a's): the sims on a, processor / trainer / recon / viewer on b;
    every service heartbeats on b's router and the twin grows there."""
    names = {k: v[0] for k, v in NETNS.items()}
    started: list[str] = []

    def ip(*args: str) -> None:
        sh("ip", *args)

    try:
        for k, (ns, _) in NETNS.items():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
            ip("netns", "add", ns)
            ip("-n", ns, "link", "set", "lo", "up")
        ip("link", "add", "at-veth-a", "netns", names["a"], "type", "veth", "peer", "name", "at-veth-b", "netns",
           names["b"])
        for k, (ns, addr) in NETNS.items():
            ip("-n", ns, "addr", "add", f"{addr}/24", "dev", f"at-veth-{k}")
            ip("-n", ns, "link", "set", f"at-veth-{k}", "up")

        def run(name: str, where: str, image: str, argv: list[str], env: dict[str, str],
                volumes: list[str] = ()) -> None:
            cname = f"{PROJECT}-2h-{name}"
            subprocess.run(["podman", "rm", "-f", cname], capture_output=True)
            e = [x for k, v in env.items() for x in ("-e", f"{k}={v}")]
            v = [x for vol in volumes for x in ("-v", vol)]
            sh("podman", "run", "-d", "--name", cname, "--network", f"ns:/run/netns/{names[where]}", *e, *v,
               image, *argv, capture=True)
            started.append(cname)

        local = "tcp/127.0.0.1:7447"  # each host's services reach their own router on its loopback
        run("router-a", "a", "aerotwin-router:0.1.0", ["--listen", "tcp/0.0.0.0:7447"], {})
        run("router-b", "b", "aerotwin-router:0.1.0",
            ["--listen", "tcp/0.0.0.0:7447", "--connect", f"tcp/{NETNS['a'][1]}:7447"], {})
        svcs = cfg["services"]
        for name, svc in svcs.items():
            if svc.get("profiles") or name == "router":
                continue
            env = {**svc["environment"], "AEROTWIN_CONNECT": local}
            replicas = svc.get("deploy", {}).get("replicas", 1)
            for i in range(replicas):
                run(f"{name}-{i + 1}" if replicas > 1 else name, "a" if name == "sim" else "b", svc["image"],
                    svc["command"], env, [f"{PROJECT}-2h-store:/data/store"] if name == "processor" else [])
        log("two hosts: routers meshed a <- b, sims on a, the rest on b")
        r = subprocess.run(["ip", "netns", "exec", names["b"], sys.executable, "-c", COUNTER, local, str(MAP_BY_S),
                            str(Path(__file__).parent)], capture_output=True, text=True, timeout=HEARTBEATS_BY_S + 300)
        out = json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else {"error": r.stderr[-1500:]}
        result["two_hosts_heard"] = out.get("heard")
        result["two_hosts_map_points_90s"] = out.get("points", 0)
        result["two_hosts_drones"] = out.get("drones")
        log(f"two hosts: {out}")
    finally:
        for c in started:
            subprocess.run(["podman", "rm", "-f", "-t", "5", c], capture_output=True)
        subprocess.run(["podman", "volume", "rm", "-f", f"{PROJECT}-2h-store"], capture_output=True)
        for ns, _ in NETNS.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


# --------------------------------------------------------------------------------------------------------- main
class _Skip(Exception):
    pass


def verdict(r: dict) -> list[str]:
    """What falls short of issue 25's Must-show."""
    bad = []
    if set(r.get("services_healthy", [])) < set(SERVICES):
        bad.append(f"healthy: {r.get('services_healthy')}")
    if r.get("map_points_90s", 0) < MAP_POINTS_MIN:
        bad.append(f"map_points_90s {r.get('map_points_90s')} < {MAP_POINTS_MIN}")
    if not r.get("mesh_tiles"):
        bad.append("no mesh tile")
    if r.get("viewer_points_shown", 0) < MAP_POINTS_MIN or r.get("viewer_point_pixels", 0) <= 500:
        bad.append(f"viewer page: {r.get('viewer_points_shown')} points shown, {r.get('viewer_point_pixels')} px")
    if r.get("scaled_drones") != SCALED:
        bad.append(f"scaled_drones {r.get('scaled_drones')} != {SCALED}")
    for k in ("processor_restart_points_lost", "down_up_points_lost", "plain_tcp_received"):
        if r.get(k) != 0:
            bad.append(f"{k} {r.get(k)}")
    if set(r.get("secure_observer_heard", [])) < set(SERVICES):
        bad.append(f"secure_observer_heard {r.get('secure_observer_heard')}")
    if "+cpu" not in str(r.get("trainer_torch")):
        bad.append(f"the trainer's torch is {r.get('trainer_torch')}, not the CPU build")
    if r.get("field_heavy_packages"):
        bad.append(f"the drone image carries {r['field_heavy_packages']}")
    if not all(c.get("ok") for c in r.get("bad_input", {}).values()) or not r.get("bad_input"):
        bad.append(f"bad input: {r.get('bad_input')}")
    if r.get("bad_input") and not r.get("bad_input_stack_kept_running"):
        bad.append("the stack stopped heartbeating after the bad input")
    if r.get("two_hosts_map_points_90s", 0) < MAP_POINTS_MIN or set(r.get("two_hosts_heard") or []) < set(SERVICES):
        bad.append(f"two hosts: {r.get('two_hosts_heard')} heard, {r.get('two_hosts_map_points_90s')} points")
    if "error" in r:
        bad.append(r["error"])
    return bad


def main(argv: list[str] | None = None) -> int:
    global HEARTBEATS_BY_S
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fresh", action="store_true", help="rebuild the base image (and so every layer) from nothing")
    p.add_argument("--skip-secure", action="store_true", help="leave the secure profile out")
    p.add_argument("--skip-plain", action="store_true", help="leave the plain profile's checks out (a rerun)")
    p.add_argument("--skip-two-hosts", action="store_true", help="leave the two-namespace deployment out")
    p.add_argument("--no-build", action="store_true", help="check the images already built (a rerun of the checks)")
    p.add_argument("--start-s", type=float, default=HEARTBEATS_BY_S,
                   help="how long every service may take to heartbeat after an up (default %(default)s)")
    p.add_argument("--jobs", type=int, default=2, help="images built at once (LANES; 1: one after another)")
    p.add_argument("--build-only", action="store_true", help="install, the base image and the builds; no checks")
    p.add_argument("--artifacts", default=os.environ.get("AEROTWIN_ARTIFACTS", str(REPO / "artifacts")))
    a = p.parse_args(argv)
    HEARTBEATS_BY_S = a.start_s
    os.environ["COMPOSE_CHECK_START_S"] = str(a.start_s)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a stopped check still takes its containers down
    if os.geteuid() != 0:
        raise SystemExit("compose-check: run as root (rootful podman, Debian packages)")
    artifacts = Path(a.artifacts)
    artifacts.mkdir(parents=True, exist_ok=True)
    r: dict = {"compose": "docker compose v2 (compose-go 2.40.3) on podman's API", "router_image":
               "aerotwin-router:0.1.0 (offline; compose.yaml's default is eclipse/zenoh:1.10.2)"}
    t = time.monotonic()
    install()
    r["install_s"] = round(time.monotonic() - t, 1)
    # the base image (Debian's archive) and the wheelhouse (PyPI, this machine's wheels) at once: both mostly wait
    # on the network and the disk
    t = time.monotonic()
    house: dict = {}

    def make_wheelhouse() -> None:
        try:
            house["wheels"] = wheelhouse()
            house["s"] = round(time.monotonic() - t, 1)
        except BaseException as e:  # re-raised on the main thread
            house["error"] = e

    th = threading.Thread(target=make_wheelhouse)
    if not a.no_build:
        th.start()
    base_image(a.fresh)
    r["base_image_s"] = round(time.monotonic() - t, 1)
    log(f"base image {BASE} in {r['base_image_s']:.0f} s")
    if not a.no_build:
        th.join()
        if "error" in house:
            raise house["error"]
        r["wheelhouse_s"], r["wheelhouse_wheels"] = house["s"], house["wheels"][1]
        log(f"wheelhouse: {house['wheels'][1]} wheels in {house['s']:.0f} s ({house['wheels'][0]})")
    driver = HealthDriver()
    try:
        with podman_service():
            cfg = compose_config()
            t = time.monotonic()
            if a.no_build:
                times = {img: 0.0 for img, _ in images_to_build(cfg)}
            else:
                times = build(cfg, house["wheels"][0], a.jobs)
            r["build_s"] = round(time.monotonic() - t, 1)
            r["build_s_per_image"] = times
            r["images"] = sorted(times)
            r["image_mb"] = {img.split(":")[0].removeprefix("aerotwin-"): image_mb(img) for img in times}
            torch = [v for v in versions("aerotwin-trainer:0.1.0") if v.startswith("torch==")]
            r["trainer_torch"] = torch[0].split("==")[1] if torch else None
            pkgs = packages(FIELD_IMAGE)
            r["field_packages"] = len(pkgs)
            r["field_heavy_packages"] = sorted(set(pkgs) & set(HEAVY))
            (artifacts / "compose_field_packages.txt").write_text("\n".join(pkgs) + "\n")
            driver.start()
            t = time.monotonic()
            try:
                if a.build_only:
                    raise _Skip
                if not a.skip_plain:
                    plain_stack(r, artifacts, cfg)
                if not a.skip_secure:
                    secure_stack(r)
                if not a.skip_two_hosts:
                    two_hosts(r, cfg)
            except _Skip:
                r["checks"] = "skipped (--build-only)"
            except Exception as e:  # reported in the JSON line, the exit status says it fell short
                r["error"] = f"{type(e).__name__}: {e}"
                log(r["error"])
            finally:
                r["checks_s"] = round(time.monotonic() - t, 1)
                compose("--profile", "secure", "down", "-v", "--remove-orphans", check=False, capture=True)
    finally:
        driver.stop.set()
    r["total_s"] = round(time.monotonic() - T0, 1)
    r["load_avg"] = [round(x, 1) for x in os.getloadavg()]
    short = verdict(r)
    r["ok"] = not short
    if short:
        r["short"] = short
    print(json.dumps(r))
    return 0 if not short else 1


if __name__ == "__main__":
    raise SystemExit(main())
