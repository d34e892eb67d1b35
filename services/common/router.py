"""``aerotwin router``: a zenoh router as a Python session in router mode (DESIGN.md §3.4).

compose.yaml runs the ``eclipse/zenoh`` router image instead; this one needs nothing but the
Python binding, so the local stack and the tests run without Docker.
"""

from __future__ import annotations

import logging
import signal
import threading
from dataclasses import dataclass

from .bus import open_session
from .config import ServiceConfig, option
from .runtime import setup_logging

log = logging.getLogger(__name__)


@dataclass
class RouterConfig(ServiceConfig):
    """A zenoh router for the local stack."""

    SERVICE = "router"
    mode: str = option("router", "zenoh mode (a router, normally)", choices=("peer", "client", "router"))
    listen: list[str] = option(["tcp/127.0.0.1:7447"], "endpoints to listen on")


def main(argv: list[str] | None = None) -> int:
    cfg = RouterConfig.from_args(argv)
    setup_logging(cfg.log_level)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(cfg)
    log.info("zenoh router %s listening on %s", session.info.zid(), ", ".join(cfg.listen))
    try:
        stop.wait()
    finally:
        session.close()
        log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
