"""Who may do what on the secure bus: one table of identities (certificate common names, see
:mod:`aerotwin.common.certs`) and the keys each may put, subscribe to, query and answer. The router's zenoh
``access_control`` config is generated from it (:func:`access_control`), and so is the README's table
(:func:`markdown`); ``tests/test_secure.py`` checks the table against the keys each service's code declares.

Exact meaning of a row, as zenoh applies it on the router (``default_permission: deny``; *ingress* is what the
router receives from that client, *egress* what it sends to it; a rule matches a message only when one of its
key expressions *includes* the message's key expression, so a wildcard subscription needs a rule at least as
wide):

- ``put``: ``put`` ingress on these keys (nothing else the client publishes is routed anywhere).
- ``sub``: ``declare_subscriber`` ingress on these keys; ``receive`` (default: the same keys): ``put`` egress,
  the samples the router delivers. The processor declares one subscription over every drone topic (it keeps the
  order of a drone's telemetry and scans) but is not delivered the topics it skips unread (:data:`PROCESSOR_SKIPS`).
- ``query``: ``query`` ingress and ``reply`` egress; ``serve``: ``declare_queryable`` ingress, ``query`` egress
  and ``reply`` ingress.
- ``token`` / ``watch``: liveliness tokens it may declare / liveliness it may query and subscribe to.
- Routing information: a publisher learns which subscribers exist (zenoh routes a put only where one is
  declared), so an identity with ``put`` gets ``declare_subscriber`` egress on ``aerotwin/**``, one with
  ``query`` gets ``declare_queryable`` egress, one with ``watch`` gets ``liveliness_token`` egress. These say
  which key expressions are subscribed to, never any data.

``drone-{d}`` rows exist for the drones the router is told about (:func:`table`); a drone without a row can do
nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from aerotwin.bus_schema import keys

from .certs import drone_identity

ANY = "*"
EVERYTHING = f"{keys.ROOT}/**"
_DRONE_SLOT = "DRONESLOT"  # stands for {d} while a drone row is rendered for the README


@dataclass(frozen=True)
class Grant:
    """One identity's row. ``runs``: the programs that connect with it (``aerotwin X``; ``launcher``: ``up``)."""

    identity: str
    what: str
    runs: tuple[str, ...] = ()
    put: tuple[str, ...] = ()
    sub: tuple[str, ...] = ()
    receive: tuple[str, ...] | None = None
    query: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch: tuple[str, ...] = ()

    @property
    def delivered(self) -> tuple[str, ...]:
        return self.sub if self.receive is None else self.receive


def drone_grant(drone: str) -> Grant:
    """``drone-{d}``: a simulated (``aerotwin sim``) or real (``aerotwin field``) drone writes its own telemetry and
    scans and its own heartbeats, and hears only its own commands."""
    return Grant(
        identity=drone_identity(drone), runs=("sim", "field"),
        what="one drone: its own telemetry, scans, SLAM trajectory and heartbeat; hears only its own cmd",
        put=(keys.telemetry(ANY, drone), keys.scan(ANY, drone), keys.trajectory(ANY, drone), keys.health("sim", drone),
             keys.health("field", drone)),
        sub=(keys.cmd(ANY, drone),))


PROCESSOR_SKIPS = ("step", "cmd")
"""The drone topics the processor's one subscription skips unread (its node.py): the router does not deliver them."""

SERVICE_GRANTS: tuple[Grant, ...] = (
    Grant("processor", "the point processor", runs=("processor",),
          put=(keys.step(), keys.map_points(), keys.health("processor")),
          sub=(keys.drone_all(),),
          receive=tuple(getattr(keys, t)() for t in keys.DRONE_TOPICS if t not in PROCESSOR_SKIPS),
          serve=(keys.map_cloud(),), token=(keys.processor_claim(),), watch=(keys.processor_claim(),)),
    Grant("trainer", "DQN training or a deployed policy", runs=("trainer",),
          put=(keys.cmd(), keys.trainer_metrics(), keys.health("trainer")),
          sub=(keys.step(), keys.map_points())),
    Grant("recon", "surface reconstruction", runs=("recon",),
          put=(keys.map_mesh(), keys.health("recon")),
          sub=(keys.map_points(),), query=(keys.map_cloud(),), serve=(keys.map_mesh(),)),
    Grant("viewer", "the browser view", runs=("viewer",),
          put=(keys.health("viewer"),),
          sub=(keys.map_points(), keys.map_mesh(), keys.ALL_TELEMETRY, keys.trainer_metrics(), keys.ALL_HEALTH),
          query=(keys.map_cloud(), keys.map_mesh())),
    Grant("foxglove", "the Foxglove bridge (`aerotwin foxglove`, `aerotwin up --foxglove`): what the viewer reads, "
                      "and the scans and SLAM trajectories", runs=("foxglove",),
          put=(keys.health("foxglove"),),
          sub=(keys.map_points(), keys.map_mesh(), keys.ALL_TELEMETRY, keys.ALL_SCANS, keys.trajectory(),
               keys.trainer_metrics(), keys.ALL_HEALTH),
          query=(keys.map_cloud(), keys.map_mesh())),
    Grant("field", "a ground gateway for several drones (and `aerotwin replay` of field recordings); a drone "
                   "flying by itself uses its own drone-{d}", runs=("field", "replay"),
          put=(keys.ALL_TELEMETRY, keys.ALL_SCANS, keys.trajectory(), keys.health("field"), keys.health("replay"))),
    Grant("router", "the router, and `aerotwin up` watching the heartbeats", runs=("router", "launcher"),
          put=(keys.health("launcher"),), sub=(keys.ALL_HEALTH,)),
    Grant("observer", "read-only outside tools (`aerotwin export`, `record`, your own subscribers); puts nothing",
          runs=("export", "record"),
          sub=(EVERYTHING,), query=(EVERYTHING,), watch=(EVERYTHING,)),
)


def table(drones: list[str] | tuple[str, ...]) -> list[Grant]:
    """Every row: the services' and one per drone."""
    return [*SERVICE_GRANTS, *(drone_grant(d) for d in drones)]


def grant(identity: str, drones: list[str] | tuple[str, ...] = ()) -> Grant:
    for g in table(drones):
        if g.identity == identity:
            return g
    raise KeyError(identity)


def _rules(g: Grant) -> list[dict]:
    out: list[dict] = []

    def rule(name: str, messages: list[str], flow: str, key_exprs) -> None:
        if key_exprs:
            out.append({"id": f"{g.identity}/{name}", "permission": "allow", "flows": [flow],
                        "messages": messages, "key_exprs": list(dict.fromkeys(key_exprs))})

    rule("put", ["put"], "ingress", g.put)
    rule("learn-subscribers", ["declare_subscriber"], "egress", [EVERYTHING] if g.put else [])
    rule("subscribe", ["declare_subscriber"], "ingress", g.sub)
    rule("receive", ["put"], "egress", g.delivered)
    rule("query", ["query"], "ingress", g.query)
    rule("replies", ["reply"], "egress", g.query)
    rule("learn-queryables", ["declare_queryable"], "egress", [EVERYTHING] if g.query else [])
    rule("serve", ["declare_queryable", "reply"], "ingress", g.serve)
    rule("queries", ["query"], "egress", g.serve)
    rule("token", ["liveliness_token"], "ingress", g.token)
    rule("watch", ["liveliness_query", "declare_liveliness_subscriber"], "ingress", g.watch)
    rule("tokens", ["liveliness_token", "reply"], "egress", g.watch)
    return out


def access_control(drones: list[str] | tuple[str, ...]) -> dict:
    """The router's zenoh ``access_control`` section: default deny, one subject per identity (its certificate
    common name), one policy tying each subject to its rules."""
    rules, subjects, policies = [], [], []
    for g in table(drones):
        rs = _rules(g)
        if not rs:
            continue
        rules += rs
        subjects.append({"id": g.identity, "cert_common_names": [g.identity]})
        policies.append({"id": g.identity, "rules": [r["id"] for r in rs], "subjects": [g.identity]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# ---------------------------------------------------------------------------------------------- README
def _short(k: str) -> str:
    k = k.replace(_DRONE_SLOT, "{d}")
    if k == EVERYTHING:
        return "`aerotwin/**`"
    return "`" + k.removeprefix(f"{keys.ROOT}/*/").removeprefix(f"{keys.ROOT}/") + "`"


def _cell(ks) -> str:
    return ", ".join(_short(k) for k in ks) or "—"


def markdown() -> str:
    """The README's "what each identity may do" table (keys relative to ``aerotwin/{fleet}/``, any fleet)."""
    rows = ["| identity | who | may put | may subscribe to (is delivered) | may query | answers queries on | "
            "liveliness: declares / watches |",
            "|---|---|---|---|---|---|---|"]
    for g in [*SERVICE_GRANTS, drone_grant(_DRONE_SLOT)]:
        ident = g.identity.replace(_DRONE_SLOT, "{d}")
        sub = _cell(g.sub) + (f" ({_cell(g.receive)} only)" if g.receive is not None else "")
        live = "—" if not (g.token or g.watch) else f"{_cell(g.token)} / {_cell(g.watch)}"
        rows.append(f"| `{ident}` | {g.what} | {_cell(g.put)} | {sub} | {_cell(g.query)} | {_cell(g.serve)} | "
                    f"{live} |")
    return "\n".join(rows)
