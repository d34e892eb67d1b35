"""``aerotwin import KIND ...``: one command, one importer module per kind of recording.

3D LiDAR captures (``pcap``) and ROS bags (``rosbag``) have importers of their own, with their own options; the
logs and datasets (``clf``, ``av2``, ``kitti-oxts``, ``boreas``) share ``aerotwin.field.importers``. The routing
lives here, above all of them, so none imports another's command (they share ``importers.Track``).
"""

from __future__ import annotations

import sys

ROUTES = {"pcap": "pcap_import", "rosbag": "rosbag_import"}


def main(argv: list[str] | None = None) -> int:
    import importlib

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in ROUTES:
        return importlib.import_module(f"aerotwin.field.{ROUTES[argv[0]]}").main(argv[1:])
    from .importers import main as importers_main

    return importers_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
