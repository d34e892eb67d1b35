"""``aerotwin viewer``: argv → config → run (the page on ``--port``, the bus per the usual flags)."""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from .config import ViewerConfig

    cfg = ViewerConfig.from_args(argv)  # --help exits here, before zenoh or viser are imported
    from aerotwin.common.runtime import setup_logging

    setup_logging(cfg.log_level)
    from .node import run

    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
