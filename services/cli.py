"""``aerotwin``: one console script, a subcommand per service and tool.

Each subcommand is a ``main(argv) -> int`` somewhere in ``services``; it is imported only when it
runs, so ``aerotwin --help`` and every ``aerotwin X --help`` stay fast.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module:function, one line of help)
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("aerotwin.launcher:main", "run the whole stack locally (router + every service) and open the live twin"),
    "router": ("aerotwin.common.router:main", "run a zenoh router (a Python session in router mode)"),
    "healthcheck": ("aerotwin.common.healthcheck:main", "exit 0 if this host's instance of a service heartbeats"),
    "certs": ("aerotwin.common.certs:main", "make a CA and a key + certificate per identity for the secure bus"),
    "sim": ("aerotwin.sim.__main__:main", "simulated drone: pybullet city, LiDAR, telemetry (lock-step or free)"),
    "processor": ("aerotwin.processor.__main__:main", "Kalman smoothing, novelty filter, reward and maps, the map store"),
    "trainer": ("aerotwin.trainer.__main__:main", "DQN training over the bus, or --deploy a checkpoint to drones"),
    "recon": ("aerotwin.recon.__main__:main", "per-tile surface reconstruction (service), or IN OUT for files"),
    "viewer": ("aerotwin.viewer.__main__:main", "the live twin in a browser"),
    "field": ("aerotwin.field.__main__:main", "a real drone: RPLIDAR + MAVLink adapters onto the bus"),
    "clean": ("aerotwin.processor.tools:clean_main", "remove outliers from a PCD/PLY/LAS/LAZ file"),
    "export": ("aerotwin.processor.tools:export_main", "export a fleet's map to PLY/LAS/LAZ"),
    "eval": ("aerotwin.trainer.evaluate:main", "evaluate policies (DQN, random, frontier, SB3) on unseen cities"),
    "record": ("aerotwin.field.mcap_io:record_main", "record bus topics to MCAP"),
    "replay": ("aerotwin.field.mcap_io:replay_main", "replay an MCAP recording onto the bus"),
    "import": ("aerotwin.field.import_cli:main", "import recorded data (clf, av2, kitti-oxts, boreas, pcap, rosbag) to MCAP"),
    "accuracy": ("aerotwin.recon.accuracy:main", "accuracy analysis: Table 4 metric, Chamfer/Hausdorff, --model"),
    "compose": ("aerotwin.stack:compose_main", "print the compose file generated from the stack's one wiring declaration"),
    "foxglove": ("aerotwin.viewer.foxglove:main", "a Foxglove WebSocket bridge: the twin in Foxglove's well-known schemas"),
    "convert": ("aerotwin.field.foxglove_mcap:convert_main", "convert a recording: IN.mcap OUT.mcap --foxglove"),
}


# name -> (the extra a command needs, modules that extra brings): checked before the command is imported, so a
# base install (a drone: contract, runtime, router, field adapters, recording) says in one line what to add.
# Commands not listed run on the base install.
EXTRAS: dict[str, tuple[str, tuple[str, ...]]] = {
    "up": ("all", ("pybullet", "torch", "viser", "open3d", "numba")),
    "sim": ("sim", ("pybullet", "gymnasium", "numba")),
    "processor": ("processor", ("numba", "laspy")),
    "trainer": ("trainer", ("torch", "gymnasium", "pybullet")),
    "recon": ("recon", ("open3d", "CGAL", "pygltflib", "numba")),
    "viewer": ("viewer", ("viser",)),
    "clean": ("processor", ("open3d", "scipy")),
    "export": ("processor", ("laspy",)),
    "eval": ("trainer", ("torch", "gymnasium", "pybullet")),
    "import": ("field", ("scipy",)),
    "accuracy": ("recon", ("open3d", "scipy")),
    "foxglove": ("viewer", ("foxglove",)),
}


def missing_extra(name: str) -> str | None:
    """One line naming the extra to install if a module of ``name``'s extra is absent, else None."""
    import importlib.util

    extra, modules = EXTRAS.get(name, ("", ()))
    absent = [m for m in modules if importlib.util.find_spec(m) is None]
    if not absent:
        return None
    return (f"aerotwin {name}: needs the '{extra}' extra (missing: {', '.join(absent)}); "
            f"install it with: pip install 'aerotwin[{extra}]'")


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: aerotwin COMMAND [options]   (aerotwin COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def resolve(name: str):
    target, _ = COMMANDS[name]
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"aerotwin: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    need = missing_extra(name)
    if need:
        print(need, file=sys.stderr)
        return 2
    try:
        fn = resolve(name)
    except (ImportError, AttributeError) as e:
        print(f"aerotwin {name}: not available in this build ({e})", file=sys.stderr)
        return 2
    rc = fn(rest)
    return int(rc or 0)


if __name__ == "__main__":
    raise SystemExit(main())
