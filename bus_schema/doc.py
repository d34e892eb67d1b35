"""``python -m aerotwin.bus_schema.doc``: the field tables of bus_schema/README.md, from the message classes."""

from __future__ import annotations

import dataclasses
import inspect

from .codec import READABLE_VERSIONS, SCHEMA_VERSION
from .messages import MESSAGE_TYPES, Spec

_WIRE = {"float": "float64", "int": "int", "bool": "bool", "str": "str", "geo": "[float64 ×3]",
         "map": "map str → number/str"}


def _type(spec: Spec) -> str:
    if spec.wire == "array":
        shape = ", ".join("*" if s is None else str(s) for s in spec.shape)
        return f"array `{spec.dtype}` [{shape}]"
    return _WIRE[spec.wire]


TF_FRAMES = (
    ("map", "", "the fleet's world frame: local ENU (x east, y north, z up), metres, around the fleet's geographic "
                "zero; map points, mesh tiles and trajectories are in it"),
    ("drone/{drone}", "map", "the drone's body (x forward, y left, z up): translation = telemetry `position`, "
                             "rotation = `attitude` (R = Rz(yaw)·Ry(pitch)·Rx(roll)) of the newest sample"),
    ("drone/{drone}/lidar", "drone/{drone}", "the LiDAR's sensor frame (x forward, y left, z up): translation = "
                                             "scan `mount_offset`, rotation = `mount_rpy`; a scan's points are in it"),
)
"""One TF tree for every tool outside the bus (the Foxglove bridge, Foxglove recordings, rosbag2 exports):
(frame, parent, what it is); ``{drone}`` is the drone's key chunk. A scan point s lands in ``map`` at
x + R·(mount_offset + R_mount·s), as on the bus."""


def frames_section() -> str:
    """The TF tree of :data:`TF_FRAMES` as a README section."""
    out = ["## Frames outside the bus: one TF tree\n",
           "The Foxglove bridge (`aerotwin foxglove`), Foxglove recordings (`aerotwin record --foxglove`, "
           "`aerotwin convert --foxglove`) and ROS 2 bags (`--format rosbag2`) share one tree, rooted at `map` "
           "(ROS REP 105's name for a fixed world frame; ENU as REP 103 asks). Rotations are unit quaternions "
           "(x, y, z, w) of the same Z·Y·X rotation. The live ROS 2 topics (`aerotwin foxglove --ros2`, over "
           "rmw_zenoh) use it too. A tool serving several fleets at once (`aerotwin foxglove --fleet a --fleet b`, "
           "`--fleet '*'`) prefixes every frame with its fleet (`a/map` → `a/drone/{drone}` → "
           "`a/drone/{drone}/lidar`): a tree per fleet, since each fleet's ENU is around its own geographic zero.\n",
           "| frame | parent | what it is |", "|---|---|---|"]
    out += [f"| `{name}` | {f'`{parent}`' if parent else '(root)'} | {what} |" for name, parent, what in TF_FRAMES]
    return "\n".join(out) + "\n"


def tables() -> str:
    out = []
    for kind, cls in MESSAGE_TYPES.items():
        out.append(f"### `{kind}` — {cls.__name__}\n\n{inspect.cleandoc(cls.__doc__ or '')}\n")
        out.append("| field | type | unit | frame | required | meaning |")
        out.append("|---|---|---|---|---|---|")
        out.append(f"| `v` | int | | | yes | schema version ({SCHEMA_VERSION}; versions "
                   f"{', '.join(map(str, READABLE_VERSIONS))} are read) |")
        out.append(f"| `kind` | str | | | yes | `\"{kind}\"` |")
        for f in dataclasses.fields(cls):
            spec: Spec = f.metadata["spec"]
            # a default of None on a required spec is a constructor convenience only (Telemetry.times)
            has_default = f.default is not dataclasses.MISSING and not (f.default is None and not spec.optional)
            required = "no" if (spec.optional or has_default
                                or f.default_factory is not dataclasses.MISSING) else "yes"
            out.append(f"| `{f.name}` | {_type(spec)} | {spec.unit} | {spec.frame} | {required} | {spec.doc} |")
        out.append("")
    out.append(frames_section())
    return "\n".join(out)


MARKER = "<!-- generated below by: python -m aerotwin.bus_schema.doc --write -->"


def write(readme: str) -> None:
    """Replace everything after the marker in ``readme`` with the current tables."""
    from pathlib import Path

    path = Path(readme)
    head = path.read_text().split(MARKER)[0]
    path.write_text(f"{head}{MARKER}\n\n{tables()}")


if __name__ == "__main__":
    import sys
    from pathlib import Path

    if "--write" in sys.argv:
        write(str(Path(__file__).with_name("README.md")))
    else:
        print(tables())
