"""``aerotwin processor --fleet F [--fleet G ...|'*'] [--training] [--store DIR]``."""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from .config import ProcessorConfig

    cfg = ProcessorConfig.from_args(argv)
    from aerotwin.common.runtime import setup_logging

    from .node import run

    setup_logging(cfg.log_level)
    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
