"""``aerotwin healthcheck [SERVICE]``: exit 0 when this host's instance of SERVICE heartbeats, 1 otherwise.

For container health checks (compose.yaml): a service's default instance name is ``{hostname}-{pid}``, so a
heartbeat on ``aerotwin/health/{SERVICE}/*`` whose instance starts with this container's hostname is the service
in this container, alive and connected to the bus (a heartbeat reaches the check only through the router).
"""

from __future__ import annotations

import logging
import socket
import threading
from dataclasses import dataclass

from aerotwin.bus_schema import Health, SchemaError, keys

from .bus import open_session
from .config import ServiceConfig, option
from .runtime import setup_logging

log = logging.getLogger(__name__)


@dataclass
class HealthcheckConfig(ServiceConfig):
    """Wait for one heartbeat of SERVICE from this host."""

    SERVICE = "healthcheck"
    STRICT = False  # it runs in the service's container, beside it, in its environment (the service's variables)
    service: str = option("*", "the service to check (sim, processor, ...); default any: a container runs one",
                          positional=True)
    max_age_s: float = option(5.0, "wait this long for a heartbeat: five 1 Hz heartbeats missed means unhealthy")
    instance_prefix: str = option("", "instances that count; default: this hostname (instances are hostname-pid)")


def main(argv: list[str] | None = None) -> int:
    cfg = HealthcheckConfig.from_args(argv)
    setup_logging(cfg.log_level)
    prefix = cfg.instance_prefix or socket.gethostname()
    heard = threading.Event()

    def on(sample) -> None:
        try:
            h = Health.decode(sample.payload.to_bytes())
        except SchemaError:
            return
        if h.instance.startswith(prefix):
            heard.set()

    try:
        session = open_session(cfg)
    except Exception as e:  # no router: unhealthy, in one line
        print(f"unhealthy: cannot reach the bus ({e})")
        return 1
    try:
        session.declare_subscriber(keys.health(cfg.service, "*"), on)
        if heard.wait(cfg.max_age_s):
            return 0
        print(f"unhealthy: no heartbeat of {cfg.service}/{prefix}* within {cfg.max_age_s:g} s")
        return 1
    finally:
        session.close()


if __name__ == "__main__":
    raise SystemExit(main())
