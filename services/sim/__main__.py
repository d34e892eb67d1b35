"""``aerotwin sim``: argv → SimConfig → the node."""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from aerotwin.common.runtime import setup_logging

    from .config import SimConfig

    cfg = SimConfig.from_args(argv)
    setup_logging(cfg.log_level)
    if cfg.drone == "auto":  # compose replicas share one environment: each takes its container's hostname
        import re
        import socket

        cfg.drone = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())
    from .node import run

    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
