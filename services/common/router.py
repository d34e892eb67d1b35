"""``aerotwin router``: a zenoh router as a Python session in router mode (docs/design.md §3.4).

compose.yaml runs the ``eclipse/zenoh`` router image instead; this one needs nothing but the
Python binding, so the local stack and the tests run without Docker.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from dataclasses import dataclass

import zenoh

from .bus import zenoh_config
from .certs import drones_in
from .config import ServiceConfig, option
from .runtime import setup_logging

log = logging.getLogger(__name__)


@dataclass
class RouterConfig(ServiceConfig):
    """A zenoh router for the local stack."""

    SERVICE = "router"
    mode: str = option("router", "zenoh mode (a router, normally)", choices=("peer", "client", "router"))
    listen: list[str] = option(["tcp/127.0.0.1:7447"], "endpoints to listen on")
    drones: list[str] = option([], "secure bus: the drones admitted (a drone-{d} row each in the access control); "
                                   "default: every drone-{d}.pem in --certs")


def router_config(cfg: RouterConfig) -> zenoh.Config:
    """The router's zenoh config; with ``--certs``: mutual TLS as ``router`` (a client without a certificate signed
    by the CA cannot open a link) and access control by certificate common name, default deny
    (:func:`aerotwin.common.acl.access_control`)."""
    conf = zenoh_config(cfg.mode, cfg.connect, cfg.listen, cfg.zenoh_config, cfg.no_multicast_scouting,
                        cfg.certs or None, cfg.identity or None)
    if cfg.certs:
        from .acl import access_control

        conf.insert_json5("access_control", json.dumps(access_control(cfg.drones or drones_in(cfg.certs))))
    return conf


def main(argv: list[str] | None = None) -> int:
    cfg = RouterConfig.from_args(argv)
    setup_logging(cfg.log_level)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(router_config(cfg))
    log.info("zenoh router %s listening on %s", session.info.zid(), ", ".join(cfg.listen))
    if cfg.certs:
        log.info("secure: mutual TLS only (CA %s/ca.pem), access control by certificate, default deny; drones %s",
                 cfg.certs, ", ".join(cfg.drones or drones_in(cfg.certs)) or "none")
    try:
        stop.wait()
    finally:
        session.close()
        log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
