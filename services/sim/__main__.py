"""``aerotwin sim``: argv → SimConfig → the node."""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from services.common.runtime import setup_logging

    from .config import SimConfig

    cfg = SimConfig.from_args(argv)
    setup_logging(cfg.log_level)
    from .node import run

    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
