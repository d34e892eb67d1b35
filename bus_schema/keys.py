"""Every key expression of the bus (docs/design.md §3.1), as functions and wildcard constants.

No other module writes a literal key string: build it here, parse it here.

| key                                          | producer          | consumers                 | rate            |
|----------------------------------------------|-------------------|---------------------------|-----------------|
| aerotwin/{fleet}/drone/{drone}/telemetry     | sim, field        | processor, viewer         | ~200 Hz         |
| aerotwin/{fleet}/drone/{drone}/scan          | sim, field        | processor                 | LiDAR frame rate|
| aerotwin/{fleet}/drone/{drone}/cmd           | trainer, operator | sim                       | one per RL step |
| aerotwin/{fleet}/drone/{drone}/step          | processor         | trainer                   | one per scan    |
| aerotwin/{fleet}/drone/{drone}/trajectory    | field, replay     | processor, recon, viewer  | after each loop |
| aerotwin/{fleet}/map/points                  | processor         | recon, viewer             | one per scan    |
| aerotwin/{fleet}/map/mesh/{tile}             | recon (+ query)   | viewer                    | slow (s–min)    |
| aerotwin/{fleet}/map/cloud                   | processor (query) | recon, viewer, tools      | on request      |
| aerotwin/{fleet}/trainer/metrics             | trainer           | viewer, tools             | ~1 Hz           |
| aerotwin/health/{service}/{instance}         | every service     | launcher, viewer, tests   | 1 Hz            |
| aerotwin/{fleet}/processor/claim/{rank}      | processor (token) | processors                | liveliness      |
"""

from __future__ import annotations

import re

ROOT = "aerotwin"
DEFAULT_FLEET = "city"
"""The fleet every part uses when none is named: the launcher's mapping fleet, the sims, the field adapter, the
deployed policy, recon. A fleet is one world and one map."""
ANY_FLEET = "*"
"""A fleet selector that matches every fleet (processor and viewer default: serve/show all)."""
DRONE_TOPICS = ("telemetry", "scan", "cmd", "step", "trajectory")

# A fleet, drone, tile, service or instance name is one key chunk: no '/', no wildcards.
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


class KeyError_(ValueError):
    """A name that cannot be one chunk of a key expression, or a key that does not parse."""


def _chunk(what: str, value: str, wildcard_ok: bool = True) -> str:
    value = str(value)
    if wildcard_ok and value in ("*", "**"):
        return value
    if not _NAME.match(value):
        raise KeyError_(f"{what} {value!r} is not a valid key chunk (letters, digits, '_', '-', '.')")
    return value


def _drone_key(fleet: str, drone: str, topic: str) -> str:
    return f"{ROOT}/{_chunk('fleet', fleet)}/drone/{_chunk('drone', drone)}/{topic}"


def telemetry(fleet: str = "*", drone: str = "*") -> str:
    return _drone_key(fleet, drone, "telemetry")


def scan(fleet: str = "*", drone: str = "*") -> str:
    return _drone_key(fleet, drone, "scan")


def cmd(fleet: str = "*", drone: str = "*") -> str:
    return _drone_key(fleet, drone, "cmd")


def step(fleet: str = "*", drone: str = "*") -> str:
    return _drone_key(fleet, drone, "step")


def trajectory(fleet: str = "*", drone: str = "*") -> str:
    """The field SLAM's corrections of the past: a drone's whole corrected trajectory after a loop closed."""
    return _drone_key(fleet, drone, "trajectory")


def drone_all(fleet: str = "*", drone: str = "*") -> str:
    """Every topic of one drone (or of all drones with the defaults)."""
    return f"{ROOT}/{_chunk('fleet', fleet)}/drone/{_chunk('drone', drone)}/*"


def map_points(fleet: str = "*") -> str:
    return f"{ROOT}/{_chunk('fleet', fleet)}/map/points"


def map_mesh(fleet: str = "*", tile: str = "*") -> str:
    return f"{ROOT}/{_chunk('fleet', fleet)}/map/mesh/{_chunk('tile', tile)}"


def map_cloud(fleet: str = "*") -> str:
    return f"{ROOT}/{_chunk('fleet', fleet)}/map/cloud"


def trainer_metrics(fleet: str = "*") -> str:
    return f"{ROOT}/{_chunk('fleet', fleet)}/trainer/metrics"


def processor_claim(fleet: str = "*", claim: str = "*") -> str:
    """A processor's liveliness token saying it serves ``fleet`` (``claim``: its rank, the claim time in ns
    and its session id): the lowest rank alive serves the fleet, every other processor leaves it alone."""
    return f"{ROOT}/{_chunk('fleet', fleet)}/processor/claim/{_chunk('claim', claim)}"


def parse_claim_key(key: str) -> tuple[str, str]:
    """'aerotwin/f/processor/claim/c' -> ('f', 'c')."""
    m = _CLAIM_RE.match(str(key))
    if not m:
        raise KeyError_(f"{key!r} is not a processor claim key")
    return m.group(1), m.group(2)


def health(service: str = "*", instance: str = "*") -> str:
    return f"{ROOT}/health/{_chunk('service', service)}/{_chunk('instance', instance)}"


# Wildcard constants: subscribe to one topic across every fleet and drone.
ALL_TELEMETRY = telemetry()
ALL_SCANS = scan()
ALL_CMDS = cmd()
ALL_STEPS = step()
ALL_TRAJECTORIES = trajectory()
ALL_MAP_POINTS = map_points()
ALL_MESHES = map_mesh()
ALL_METRICS = trainer_metrics()
ALL_HEALTH = health()
ALL = f"{ROOT}/**"

_DRONE_RE = re.compile(rf"^{ROOT}/([^/]+)/drone/([^/]+)/({'|'.join(DRONE_TOPICS)})$")
_MESH_RE = re.compile(rf"^{ROOT}/([^/]+)/map/mesh/([^/]+)$")
_FLEET_RE = re.compile(rf"^{ROOT}/([^/]+)/(map/points|map/cloud|trainer/metrics)$")
_HEALTH_RE = re.compile(rf"^{ROOT}/health/([^/]+)/([^/]+)$")
_CLAIM_RE = re.compile(rf"^{ROOT}/([^/]+)/processor/claim/([^/]+)$")


def parse_drone_key(key: str) -> tuple[str, str, str]:
    """'aerotwin/f/drone/d/scan' -> ('f', 'd', 'scan')."""
    m = _DRONE_RE.match(str(key))
    if not m:
        raise KeyError_(f"{key!r} is not a drone key (aerotwin/{{fleet}}/drone/{{drone}}/{{topic}})")
    return m.group(1), m.group(2), m.group(3)


def parse_fleet_key(key: str) -> tuple[str, str]:
    """'aerotwin/f/map/points' -> ('f', 'map/points'); mesh keys give ('f', 'map/mesh/{tile}')."""
    key = str(key)
    m = _FLEET_RE.match(key)
    if m:
        return m.group(1), m.group(2)
    m = _MESH_RE.match(key)
    if m:
        return m.group(1), f"map/mesh/{m.group(2)}"
    raise KeyError_(f"{key!r} is not a fleet key")


def parse_mesh_key(key: str) -> tuple[str, str]:
    """'aerotwin/f/map/mesh/t' -> ('f', 't')."""
    m = _MESH_RE.match(str(key))
    if not m:
        raise KeyError_(f"{key!r} is not a mesh key")
    return m.group(1), m.group(2)


def parse_health_key(key: str) -> tuple[str, str]:
    m = _HEALTH_RE.match(str(key))
    if not m:
        raise KeyError_(f"{key!r} is not a health key")
    return m.group(1), m.group(2)
