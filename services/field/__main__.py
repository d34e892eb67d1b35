"""``aerotwin field``: argv → FieldConfig → the node."""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from aerotwin.common.runtime import setup_logging

    from .config import FieldConfig

    cfg = FieldConfig.from_args(argv)
    setup_logging(cfg.log_level)
    from .node import run

    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
