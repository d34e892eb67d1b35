"""``aerotwin trainer``: argv → TrainerConfig → run (bus training, in-process training or deploy)."""

from __future__ import annotations

from aerotwin.common.runtime import setup_logging

from .config import TrainerConfig


def main(argv: list[str] | None = None) -> int:
    cfg = TrainerConfig.from_args(argv)
    setup_logging(cfg.log_level)
    from .node import run

    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
