"""compose.yaml, checked statically (`make compose-check` runs it for real): every service's command is a real
subcommand that answers --help, every environment variable it sets is one that service reads, and
images, endpoints, ports and volumes are consistent. (tests/test_stack_plan.py: the file is `aerotwin compose`.)"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import subprocess
import sys

import pytest
import yaml

from conftest import REPO
from aerotwin.cli import COMMANDS
from aerotwin.common.config import ServiceConfig

COMPOSE = yaml.safe_load((REPO / "compose.yaml").read_text())
SERVICES = {k: v for k, v in COMPOSE["services"].items() if k != "router"}


def command_of(svc: dict) -> list[str]:
    """The aerotwin subcommand and flags a container runs: the router target's entrypoint is `aerotwin router`."""
    return ["router", *svc["command"]] if svc.get("image", "").startswith("aerotwin-router:") else svc["command"]


def config_class(command: str) -> type[ServiceConfig]:
    module, _ = COMMANDS[command][0].split(":")
    package = module.rsplit(".", 1)[0] if module.endswith("__main__") else module
    mod = importlib.import_module(module if command == "router" else package + ".config")  # the router's is inline
    found = [c for _, c in inspect.getmembers(mod, inspect.isclass)
             if issubclass(c, ServiceConfig) and c is not ServiceConfig and c.__module__ == mod.__name__]
    assert found, f"no ServiceConfig in {mod.__name__}"
    # the command line's class: the one no other derives from (the trainer's three programs' configs share parts)
    (cli,) = [c for c in found if not any(o is not c and issubclass(o, c) for o in found)]
    return cli


def test_router_image_matches_python_binding():
    """eclipse/zenoh at the binding's version by default; offline, the project's router image takes the same
    arguments (its entrypoint is `aerotwin router`, which answers them)."""
    router = COMPOSE["services"]["router"]
    assert router["image"] == f"${{AEROTWIN_ROUTER_IMAGE:-eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}}}"
    assert "tcp/0.0.0.0:7447" in router["command"] and "--no-multicast-scouting" in router["command"]
    r = subprocess.run([sys.executable, "-m", "services", "router", *router["command"], "--help"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_service_command_answers_help(name):
    cmd = command_of(SERVICES[name])
    assert cmd[0] in COMMANDS, f"{name}: {cmd[0]!r} is not an aerotwin subcommand"
    r = subprocess.run([sys.executable, "-m", "services", *cmd, "--help"], cwd=REPO, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage" in r.stdout.lower()


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_service_environment_is_read(name):
    svc = SERVICES[name]
    env = svc.get("environment", {})
    cls = config_class(command_of(svc)[0])
    unknown = set(env) - cls.env_vars()
    assert not unknown, f"{name} sets {sorted(unknown)}, which {cls.__name__} never reads"
    # Containers reach the router by explicit endpoint (multicast does not cross container networks); the secure
    # profile's over mutual TLS (tests/test_secure.py checks that profile further).
    if command_of(svc)[0] != "router":
        want = "tls/router-secure:7447" if "secure" in svc.get("profiles", []) else "tcp/router:7447"
        assert env.get("AEROTWIN_CONNECT") == want


def test_image_defaults_are_read_by_every_service():
    dockerfile = (REPO / "Dockerfile").read_text()
    for var in ("AEROTWIN_MODE", "AEROTWIN_NO_MULTICAST_SCOUTING"):
        assert var in dockerfile and var in ServiceConfig.env_vars()


def test_ports_and_volumes_are_consistent():
    from aerotwin.viewer.config import ViewerConfig

    for name in ("viewer", "viewer-secure"):
        env = {k: v for k, v in SERVICES[name]["environment"].items() if k != "AEROTWIN_CERTS"}  # no files here
        port = ViewerConfig.from_args([], env=env).port
        assert SERVICES[name]["ports"] == [f"{port}:{port}"]
    declared = set(COMPOSE.get("volumes", {}))
    for svc in SERVICES.values():
        for v in svc.get("volumes", []):
            assert v.split(":")[0] in declared
    for name, svc in SERVICES.items():  # one image per service, built with its own extra (the router: its target)
        command = command_of(svc)[0]
        assert svc["image"].startswith(f"aerotwin-{command}:"), (name, svc["image"])
        if "build" in svc:
            assert svc["build"].get("target") == "router" if command == "router" else \
                svc["build"]["args"]["EXTRA"] == command, name
