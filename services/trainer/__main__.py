"""``aerotwin trainer``: argv → TrainerConfig → the chosen program's config → run (bus training, in-process
training or deploy)."""

from __future__ import annotations

import sys

from aerotwin.common.runtime import setup_logging

from .config import TrainerConfig


def main(argv: list[str] | None = None) -> int:
    cfg = TrainerConfig.from_args(argv)
    setup_logging(cfg.log_level)
    try:
        program = cfg.program()
    except ValueError as e:
        print(f"aerotwin trainer: error: {e}", file=sys.stderr)
        return 2
    from .node import run

    return run(program)


if __name__ == "__main__":
    raise SystemExit(main())
