"""The zenoh session from a service's bus flags, in one place (after zenoh-python's examples/common)."""

from __future__ import annotations

import json
from typing import Iterator

import zenoh

from aerotwin.bus_schema import SchemaError


RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
"""How a session retries a lost endpoint (a killed router, a downed link): every 250 ms, backing off to once a
second. zenoh's default backs off to 4 s, which alone could use up the 10 s a restarted router gives the stack
to heartbeat again; a retry a second costs one TCP SYN. Subscriptions, queryables and liveliness come back with
the session by themselves; what was published meanwhile is not replayed (consumers re-query, see runtime)."""


def zenoh_config(mode: str = "peer", connect: list[str] | tuple = (), listen: list[str] | tuple = (),
                 config_file: str | None = None, no_multicast_scouting: bool = False) -> zenoh.Config:
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if not config_file:  # a config file keeps its own retry settings
        conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    return conf


def open_session(cfg) -> zenoh.Session:
    """A session from any :class:`ServiceConfig` (or object with the same bus fields)."""
    return zenoh.open(zenoh_config(cfg.mode, cfg.connect, cfg.listen, cfg.zenoh_config, cfg.no_multicast_scouting))


def query_all(session: zenoh.Session, selector: str, timeout: float = 10.0) -> Iterator[bytes]:
    """Every reply payload of a query, unconsolidated (the default keeps only the last reply per key,
    which would drop all but one chunk of a chunked answer). Error replies raise SchemaError."""
    for reply in session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None:
            yield reply.ok.payload.to_bytes()
        else:
            raise SchemaError(f"query {selector}: error reply {reply.err.payload.to_bytes()[:200]!r}")
