"""The stack's one wiring declaration (docs/deploy.md): which services run, with which options, fleets, LiDARs,
policy, identities, volumes, health checks and restart policy, as typed data.

Two renderings read it and nothing else: ``aerotwin up`` (:mod:`aerotwin.launcher`) runs :meth:`Stack.children`
as processes on this machine, and ``aerotwin compose`` prints :func:`compose_yaml`, the committed ``compose.yaml``
(tests/test_stack_plan.py fails when the two differ). An option is a field of the service's config class
(``aerotwin.<service>.config``): a flag ``--field-name`` for the launcher, an environment variable
``AEROTWIN_FIELD_NAME`` in a container. Defaults come from the shared core (:data:`aerotwin.core.scenario.SCENARIO`).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from aerotwin.bus_schema import keys
from aerotwin.core.scenario import SCENARIO

PACKAGE = Path(__file__).resolve().parent
DEFAULT_CHECKPOINT = PACKAGE / "trainer" / "checkpoints" / "dqn.pt"
VERSION = "0.1.0"  # the images' tag: pyproject's version (tests/test_stack_plan.py)
APP = "/app"  # the Dockerfile's WORKDIR: the source tree inside every image
ZENOH = "1.10.2"  # the router image matches the Python binding (eclipse-zenoh==1.10.2, a test)
ROUTER_PORT = 7447  # zenoh's own default port
BASE_IMAGE = "python:3.11-slim-bookworm"  # the Dockerfile's ARG BASE (a test): users keep the official image


@dataclass(frozen=True)
class Site:
    """A value that depends on where the stack runs: on this machine (``aerotwin up``) or in a container."""

    local: Any
    container: Any


@dataclass(frozen=True)
class StackOptions:
    """The stack's knobs (``aerotwin up``'s flags); each default has its reason here or in the core."""

    drones: int = 2
    """simulated drones mapping one shared fleet (compose: the sim service's replicas, ``--scale sim=N``)."""
    fleet: str = keys.DEFAULT_FLEET
    city_seed: int = SCENARIO.city_seed
    lidar: str = SCENARIO.lidar
    """the policy's LiDAR: the committed checkpoint was trained on it."""
    map_lidar: str = "vlp16"
    """the twin's mapping LiDAR, cast at every step beside ``lidar`` (issue 13); '' = the twin maps the policy's own
    scans. A horizontal VLP-16 (±15°) sees the ground from 30 m out and the facades around it."""
    map_range: float = 40.0
    """C_range of the twin's map, m: a third of a VLP-16's range, across a third of the 120 m city, while the ground
    far outside it stays out (the policy's maps keep the paper's 10 m)."""
    altitude: tuple[float, float] = (6.0, 10.0)
    """start altitudes of the drones, m (held with ``altitude_lock``); within the policy's 4-25 m."""
    episode_steps: int = SCENARIO.max_steps
    """steps per episode, as the policy was trained; each new episode starts somewhere else."""
    altitude_lock: bool = False
    """the committed policy flies the paper's seven actions; True (five actions) is for checkpoints/dqn_lock.pt."""
    checkpoint: str = str(DEFAULT_CHECKPOINT)
    port: int = 8080
    """the viewer's HTTP port: viser's own default."""
    router: str = f"tcp/127.0.0.1:{ROUTER_PORT}"
    """where the launcher's router listens (compose: ``tcp/router:7447`` on the stack's network)."""
    state_dir: str = "var"
    secure: bool = False
    certs: str = ""
    # --train
    train: bool = False
    train_steps: int | None = None
    buffer_size: int = 150_000
    """replay transitions of a --train run: the committed checkpoint's recipe, ~2 GiB with the explorer's
    observation, committed at start (the trainer's own default is the paper's 10^6, ~12.5 GiB)."""

    @property
    def drone_names(self) -> list[str]:
        return [f"d{i}" for i in range(self.drones)]

    @property
    def policy_fleet(self) -> str:
        """With a mapping LiDAR the policy's loop (scans, steps, cmds) runs in a fleet of its own, with a processor
        of its own in training mode (one map per drone and episode: what the policy learned on)."""
        return f"{self.fleet}-policy" if self.map_lidar else self.fleet


@dataclass(frozen=True)
class Service:
    """One service of the stack: an ``aerotwin`` subcommand and the config fields it is given."""

    name: str
    command: str
    options: dict[str, Any]
    doc: str = ""
    identity: str = ""  # the secure profile's certificate; "" = the command's name
    instance: str = "local"  # the launcher's --instance (compose leaves it to hostname-pid, which health checks read)
    drone: str = ""  # a sim's drone: compose scales one sim service (drone 'auto') instead of one per drone
    volumes: tuple[tuple[str, str], ...] = ()  # (named volume, mount point in the container)
    ports: tuple[int, ...] = ()
    job: bool = False  # a run that ends by itself (the --train trainer): exit 0 = done, not restarted


@dataclass(frozen=True)
class Stack:
    options: StackOptions
    services: tuple[Service, ...]
    router: Service = field(default_factory=lambda: Service("router", "router", {}))

    @property
    def expected(self) -> set[str]:
        """The services that heartbeat (the launcher's health watch and the compose health checks)."""
        return {s.command for s in self.services}

    def children(self, python: str = sys.executable) -> list[tuple[str, list[str]]]:
        """(name, argv) of every process of ``aerotwin up``, router first."""
        o = self.options
        py = [python, "-m"]
        out = [("router", py + ["aerotwin.common.router", "--listen", o.router, "--no-multicast-scouting",
                                "--instance", "local"] + self._identity("router"))]
        bus = ["--mode", "client", "--connect", o.router, "--no-multicast-scouting"]
        for s in self.services:
            argv = py + [MODULES[s.command], *bus, "--instance", s.instance]
            for k, v in s.options.items():
                argv += flag(k, v.local if isinstance(v, Site) else v)
            out.append((s.name, argv + self._identity(s.identity or s.command)))
        return out

    def _identity(self, ident: str) -> list[str]:
        return ["--certs", self.options.certs, "--identity", ident] if self.options.secure else []


MODULES = {"sim": "aerotwin.sim", "processor": "aerotwin.processor", "trainer": "aerotwin.trainer",
           "recon": "aerotwin.recon", "viewer": "aerotwin.viewer", "router": "aerotwin.common.router"}


def flag(name: str, value: Any) -> list[str]:
    """A config field's value as the flag its config parser takes (aerotwin.common.config)."""
    f = "--" + name.replace("_", "-")
    if isinstance(value, bool):
        return [f if value else "--no-" + name.replace("_", "-")]
    return [f, env_value(value)]


def env_value(value: Any) -> str:
    """A config field's value as its ``AEROTWIN_*`` environment variable reads it (lists comma-separated)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return ""
    if isinstance(value, (list, tuple)):
        return ",".join(env_value(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def plan(o: StackOptions = StackOptions()) -> Stack:
    """The mapping stack: sims flying the deployed policy, the twin's processor with its store, the policy's
    processor, the trainer serving actions, recon and the viewer."""
    if o.train:
        return train_plan(o)
    policy = o.policy_fleet
    mapping = {"map_lidar": o.map_lidar, "map_fleet": o.fleet} if o.map_lidar else {}
    store = Site(str(Path(o.state_dir) / "store"), "/data/store")
    checkpoint = Site(o.checkpoint, f"{APP}/services/trainer/checkpoints/{Path(DEFAULT_CHECKPOINT).name}")
    services = [
        Service(f"sim-{d}", "sim", {"fleet": policy, "drone": d, "city_seed": o.city_seed, "lidar": o.lidar,
                                    "run": "lockstep", "altitude_lock": o.altitude_lock, **mapping,
                                    "start_altitude": list(o.altitude), "episode_steps": o.episode_steps},
                doc="a simulated drone: the policy's LiDAR into its fleet, the mapping LiDAR into the twin's",
                identity=f"drone-{d}", instance=d, drone=d)
        for d in o.drone_names]
    services.append(Service("processor", "processor",
                            {"fleet": [o.fleet], "store": store, **({"c_range": o.map_range} if o.map_lidar else {})},
                            doc="the twin's map: novelty filter and the map store (on its volume: kept across "
                                "restarts)", volumes=(("map-store", "/data/store"),)))
    if o.map_lidar:
        services.append(Service("processor-policy", "processor",
                                {"fleet": [policy], "training": True, "store": "", "episode_steps": o.episode_steps},
                                doc="the policy's maps (one per drone and episode, as it was trained): nothing stored",
                                identity="processor", instance="policy"))
    services.append(Service("trainer", "trainer", {"deploy": checkpoint, "fleet": policy,
                                                   "drone": Site(o.drone_names, [])},
                            doc="the deployed policy: actions for every drone of the policy's fleet (compose: "
                                "however many sims are scaled up)"))
    services.append(Service("recon", "recon", {"fleet": o.fleet, "max_tiles_per_round": 1, "rebuild_period_s": 2.0},
                            doc="mesh tiles; one per rebuild round every 2 s: the first is out seconds after its "
                                "points, not after four"))
    services.append(Service("viewer", "viewer", {"fleet": [o.fleet], "port": o.port},
                            doc="the live twin in a browser", ports=(o.port,)))
    return Stack(o, tuple(services))


def train_plan(o: StackOptions) -> Stack:
    """``--train``: N lock-step sims in training fleets {fleet}-train{i} (city seed + i each), one processor in
    training mode serving them all (per-drone maps reset every episode, truncated at the episode length), the
    trainer learning from every fleet into STATE_DIR/train (state.pt, policy.pt, tb/), recon idle on the mapping
    fleet and the viewer on the training fleets (their drones, points and the trainer panel)."""
    fleets = [f"{o.fleet}-train{i}" for i in range(o.drones)]
    services = [Service(f"sim-d{i}", "sim", {"fleet": f, "drone": "d0", "city_seed": o.city_seed + i,
                                              "lidar": o.lidar, "run": "lockstep", "seed": i,
                                              "altitude_lock": o.altitude_lock, "start_altitude": list(o.altitude)},
                        identity="drone-d0", instance=f"d{i}", drone="d0")
                for i, f in enumerate(fleets)]
    services.append(Service("processor", "processor", {"fleet": fleets, "training": True, "store": "",
                                                       "episode_steps": o.episode_steps}))
    steps = {"total_steps": o.train_steps} if o.train_steps else {}
    # --learner-thread: ~1.3x the env steps/s on 2 cores (bench/loop.py); bus training is not bit-reproducible
    # anyway (which sims' steps share a batch depends on timing), so nothing is given up by acting one update behind
    services.append(Service("trainer", "trainer", {"fleets": fleets, "altitude_lock": o.altitude_lock,
                                                   "max_steps": o.episode_steps,
                                                   "out": str(Path(o.state_dir) / "train"), "progress": False,
                                                   "buffer_size": o.buffer_size, "learner_thread": True, **steps},
                            job=True))
    services.append(Service("recon", "recon", {"fleet": o.fleet}))
    services.append(Service("viewer", "viewer", {"fleet": fleets, "port": o.port, "per_episode": True},
                            ports=(o.port,)))
    return Stack(o, tuple(services))


# ---------------------------------------------------------------------------------------------------- compose
# healthy: a heartbeat of this container's instance within 10 s (ten 1 Hz heartbeats); the check is a fresh Python
# process with a zenoh session, which on a busy 2-core machine takes 10-20 s to start, hence the 60 s timeout
HEALTHCHECK = {"test": ["CMD", "aerotwin", "healthcheck", "--max-age-s", "10"], "interval": "30s", "timeout": "60s",
               "retries": 3, "start_period": "120s"}
RESTART = "unless-stopped"  # a container that dies is started again; `docker compose stop` stops it for good
ROUTER_IMAGE = f"${{AEROTWIN_ROUTER_IMAGE:-eclipse/zenoh:{ZENOH}}}"
SECRETS_DIR = "./var/certs"
CERTS = "/certs"

HEADER = f"""\
# GENERATED by `aerotwin compose` from services/stack.py, the stack's one wiring declaration (the same plan
# `aerotwin up` runs); edit that, then `aerotwin compose > compose.yaml` (tests/test_stack_plan.py compares them).
#
# The full stack in containers: `docker compose up`, more drones with `docker compose up --scale sim=4`.
# Each service has its own image, built from the one Dockerfile with its extra (EXTRA): the sim image carries no
# torch, the viewer image no open3d, the trainer's torch is the CPU build; AEROTWIN_BASE swaps the base image
# (default python:3.11-slim-bookworm; .ci/compose/check.py builds one from Debian's archive where no registry is).
# The router: eclipse/zenoh:{ZENOH} (the Python binding's version); offline, the project's own
# `aerotwin router` image: `docker build --target router -t aerotwin-router:{VERSION} .` and
# AEROTWIN_ROUTER_IMAGE=aerotwin-router:{VERSION}. Every service is a client of the router, reached by explicit
# endpoint: multicast scouting does not cross container networks, so it is off everywhere (in the image).
# Health: `aerotwin healthcheck` in each container (one heartbeat through the router from this container's
# instance, named hostname-pid, within 10 s); the router image has no Python to check it.
#
# The secure profile (README, "Secure bus"): the same stack over mutual TLS with access control by certificate,
# default deny. Certificates first, valid for the router's name on this network:
#   aerotwin certs var/certs --drones {{drones}} --san router-secure
# then `docker compose --profile secure up viewer-secure`. Each container gets the CA and only its own key and
# certificate, as secrets under {CERTS}.
"""


def _build(extra: str | None) -> dict:
    """A service image's build: its extra, or the router target; the base image from AEROTWIN_BASE."""
    args = {"EXTRA": extra} if extra else {}
    args["BASE"] = "${AEROTWIN_BASE:-" + BASE_IMAGE + "}"
    return {"context": ".", "args": args} if extra else {"context": ".", "target": "router", "args": args}


def _image(command: str) -> str:
    return f"aerotwin-{command}:{VERSION}"


def _env(s: Service, connect: str) -> dict[str, str]:
    env = {"AEROTWIN_CONNECT": connect}
    for k, v in s.options.items():
        env["AEROTWIN_" + k.upper()] = env_value(v.container if isinstance(v, Site) else v)
    return env


def _secrets(ident: str) -> list[dict]:
    return [{"source": "ca", "target": f"{CERTS}/ca.pem"},
            {"source": f"{ident}-cert", "target": f"{CERTS}/{ident}.pem"},
            {"source": f"{ident}-key", "target": f"{CERTS}/{ident}.key"}]


def compose(stack: Stack | None = None) -> dict:
    """The compose file of the plan, as data: the plain stack (one sim service with ``drones`` replicas, each drone
    named after its container) and the ``secure`` profile (one sim per drone: a certificate is one drone's)."""
    stack = stack or plan()
    o = stack.options
    services: dict[str, dict] = {"router": {
        "image": ROUTER_IMAGE, "command": ["--no-multicast-scouting", "--listen", f"tcp/0.0.0.0:{ROUTER_PORT}"],
        "ports": [f"{ROUTER_PORT}:{ROUTER_PORT}"], "restart": RESTART}}
    built: set[str] = set()
    for s in stack.services:
        if s.drone and s.drone != o.drone_names[0]:
            continue  # one sim service, scaled
        name = "sim" if s.drone else s.name
        svc: dict[str, Any] = {"image": _image(s.command)}
        if s.command not in built:
            svc["build"] = _build(s.command)
            built.add(s.command)
        env = _env(s, f"tcp/router:{ROUTER_PORT}")
        if s.drone:
            env["AEROTWIN_DRONE"] = "auto"  # each replica names itself after its container
        svc.update({"command": [s.command], "environment": env, "restart": RESTART,
                    "depends_on": {"router": {"condition": "service_started"}}, "healthcheck": dict(HEALTHCHECK)})
        if s.drone:
            svc["deploy"] = {"replicas": o.drones}
        if s.volumes:
            svc["volumes"] = [f"{v}:{target}" for v, target in s.volumes]
        if s.ports:
            svc["ports"] = [f"{p}:{p}" for p in s.ports]
        services[name] = svc

    secure: list[str] = []
    router = {"profiles": ["secure"], "image": _image("router"), "build": _build(None),
              "command": ["--listen", f"tls/0.0.0.0:{ROUTER_PORT}"],
              "environment": {"AEROTWIN_CERTS": CERTS, "AEROTWIN_IDENTITY": "router",
                              "AEROTWIN_DRONES": env_value(o.drone_names)},
              "restart": RESTART, "secrets": _secrets("router"), "ports": [f"{ROUTER_PORT}:{ROUTER_PORT}"]}
    services["router-secure"] = router
    idents = {"router"}
    for s in stack.services:
        ident = s.identity or s.command
        idents.add(ident)
        env = _env(s, f"tls/router-secure:{ROUTER_PORT}")
        env.update({"AEROTWIN_CERTS": CERTS, "AEROTWIN_IDENTITY": ident})
        if s.drone:
            env["AEROTWIN_INSTANCE"] = s.drone  # a drone's row allows health/{service}/{drone} only
        name = f"{s.name}-secure"
        svc = {"profiles": ["secure"], "image": _image(s.command), "command": [s.command], "environment": env,
               "restart": RESTART, "depends_on": {"router-secure": {"condition": "service_started"}},
               "secrets": _secrets(ident)}
        if s.volumes:
            svc["volumes"] = [f"{v}:{target}" for v, target in s.volumes]
        if s.ports:
            svc["ports"] = [f"{p}:{p}" for p in s.ports]
        services[name] = svc
        secure.append(name)
    last = secure[-1]  # the viewer: `up viewer-secure` starts the whole profile
    services[last]["depends_on"] = {n: {"condition": "service_started"} for n in ["router-secure", *secure[:-1]]}
    volumes = {v: {} for s in stack.services for v, _ in s.volumes}
    secrets = {"ca": {"file": f"{SECRETS_DIR}/ca.pem"}}
    for ident in sorted(idents, key=lambda i: (i.startswith("drone-"), i)):
        secrets[f"{ident}-cert"] = {"file": f"{SECRETS_DIR}/{ident}.pem"}
        secrets[f"{ident}-key"] = {"file": f"{SECRETS_DIR}/{ident}.key"}
    return {"name": "aerotwin", "services": services, "volumes": volumes, "secrets": secrets}


# A small YAML writer: the compose file is block mappings, flow lists of scalars and flow mappings of scalars inside
# lists; strings are double-quoted (JSON's escapes are YAML's) unless plainly safe. Deterministic, so the committed
# file can be compared as text, and no YAML library in the base install.
_PLAIN = re.compile(r"^[A-Za-z_/.][A-Za-z0-9_./@-]*$")
_KEYWORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null", "~"}


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return str(v)
    s = str(v)
    return s if _PLAIN.match(s) and s.lower() not in _KEYWORDS else json.dumps(s)


def _flow(v: Any) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_scalar(k)}: {_flow(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(_flow(x) for x in v) + "]"
    return _scalar(v)


def _flat(v: Any) -> bool:
    return not isinstance(v, (dict, list)) or all(not isinstance(x, (dict, list)) for x in
                                                  (v.values() if isinstance(v, dict) else v))


def _block(d: dict, indent: int, comments: dict[str, str] | None = None) -> list[str]:
    out, pad = [], " " * indent
    for k, v in d.items():
        if comments and comments.get(k):
            out += _wrap(comments[k], pad + "# ")
        if isinstance(v, dict) and v:
            out.append(f"{pad}{_scalar(k)}:")
            out += _block(v, indent + 2)
        elif isinstance(v, list) and not _flat(v):
            out.append(f"{pad}{_scalar(k)}:")
            out += [f"{pad}  - {_flow(x)}" for x in v]
        else:
            out.append(f"{pad}{_scalar(k)}: {_flow(v)}")
    return out


def _wrap(text: str, prefix: str, width: int = 118) -> list[str]:
    lines, line = [], prefix
    for word in text.split():
        if len(line) + len(word) + 1 > width and line != prefix:
            lines.append(line.rstrip())
            line = prefix
        line += word + " "
    return lines + [line.rstrip()]


def compose_yaml(stack: Stack | None = None) -> str:
    stack = stack or plan()
    doc = compose(stack)
    notes = {"router": "the zenoh router; AEROTWIN_ROUTER_IMAGE=aerotwin-router:" + VERSION + " offline",
             "router-secure": "--- the secure profile: the project's router with the access control from acl.py"}
    for s in stack.services:
        notes["sim" if s.drone else s.name] = s.doc
    out = [HEADER.replace("{drones}", env_value(stack.options.drone_names)).rstrip(), f"name: {doc['name']}", ""]
    out += ["services:"] + _block(doc["services"], 2, notes) + [""]
    out += ["volumes:"] + _block(doc["volumes"], 2) + [""]
    out += ["secrets:  # from `aerotwin certs var/certs --drones " + env_value(stack.options.drone_names)
            + " --san router-secure`; the secure profile only"] + _block(doc["secrets"], 2)
    return "\n".join(out) + "\n"


def compose_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="aerotwin compose", description="Print the compose file generated from the "
                                "stack's one wiring declaration (services/stack.py): "
                                "`aerotwin compose > compose.yaml`.")
    p.add_argument("--drones", type=int, default=StackOptions.drones, help="sim replicas and secure-profile drones")
    a = p.parse_args(argv)
    sys.stdout.write(compose_yaml(plan(replace(StackOptions(), drones=a.drones))))
    return 0
