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
                 config_file: str | None = None, no_multicast_scouting: bool = False,
                 certs: str | None = None, identity: str | None = None) -> zenoh.Config:
    """``certs`` (a folder from ``aerotwin certs``) with ``identity`` makes every link mutual TLS as that identity
    (:func:`secure`); a ``tcp/`` endpoint then is an error, never a plain link."""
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
    if certs:
        secure(conf, certs, identity or "", [*connect, *listen])
    return conf


TLS_ONLY = ["tls"]
"""The link protocols of a secure session: zenoh itself then opens and accepts nothing but TLS."""


def secure(conf: zenoh.Config, certs: str, identity: str, endpoints: list[str] | tuple = ()) -> zenoh.Config:
    """Mutual TLS as ``identity`` (zenoh 1.x ``transport/link/tls``): the CA ``ca.pem`` verifies the other side,
    ``{identity}.pem``/``.key`` are presented both when listening and when connecting, ``enable_mtls`` makes a
    listener require a client certificate signed by the CA, ``verify_name_on_connect`` checks the router's name
    against its certificate, ``close_link_on_expiration`` drops a link when the peer's certificate expires, and
    ``protocols: ["tls"]`` refuses every other link. The files are checked first
    (:func:`aerotwin.common.certs.check_identity`); any problem, or an endpoint that is not ``tls/``, raises
    :class:`~aerotwin.common.certs.CertError` (one line)."""
    from .certs import CertError, check_endpoints, check_identity

    if not identity:
        raise CertError(f"--certs {certs} needs an --identity (the certificate to present)")
    check_endpoints(certs, endpoints)
    p = check_identity(certs, identity)
    tls = {"root_ca_certificate": str(p.ca.resolve()), "listen_private_key": str(p.key.resolve()),
           "listen_certificate": str(p.cert.resolve()), "connect_private_key": str(p.key.resolve()),
           "connect_certificate": str(p.cert.resolve()), "enable_mtls": True, "verify_name_on_connect": True,
           "close_link_on_expiration": True}
    for k, v in tls.items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    conf.insert_json5("transport/link/protocols", json.dumps(TLS_ONLY))
    return conf


def open_session(cfg) -> zenoh.Session:
    """A session from any :class:`ServiceConfig` (or object with the same bus fields); with ``cfg.certs`` a
    mutual-TLS one as ``cfg.identity``."""
    return zenoh.open(zenoh_config(cfg.mode, cfg.connect, cfg.listen, cfg.zenoh_config, cfg.no_multicast_scouting,
                                   getattr(cfg, "certs", None) or None, getattr(cfg, "identity", None) or None))


def query_replies(session: zenoh.Session, selector: str, timeout: float = 10.0) -> Iterator[tuple[str, bytes]]:
    """Every reply of a query as (its key, its payload), unconsolidated (the default keeps only the last reply per
    key, which would drop all but one chunk of a chunked answer). Error replies raise SchemaError."""
    for reply in session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None:
            yield str(reply.ok.key_expr), reply.ok.payload.to_bytes()
        else:
            raise SchemaError(f"query {selector}: error reply {reply.err.payload.to_bytes()[:200]!r}")


def query_all(session: zenoh.Session, selector: str, timeout: float = 10.0) -> Iterator[bytes]:
    """Every reply payload of a query (:func:`query_replies` without the keys)."""
    return (payload for _, payload in query_replies(session, selector, timeout))
