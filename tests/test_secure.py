"""The secure bus (issue 15): certificates checked by an independent TLS stack (Python's ``ssl``, i.e. OpenSSL),
bad certificate setups refused at start in one line, the access-control table checked against the keys each
service's code declares (read from the source, so a new topic without a rule fails here), the generated router
config enforced by a real zenoh router, and ``aerotwin up --secure`` from outside."""

from __future__ import annotations

import ast
import datetime as dt
import inspect
import json
import os
import signal
import socket
import ssl
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import msgpack
import pytest
import zenoh

from conftest import REPO, free_port, interrupt, wait_for
from aerotwin.bus_schema import keys
from aerotwin.common import acl, certs
from aerotwin.common.bus import zenoh_config
from aerotwin.common.certs import CertError

SERVICES = {"sim", "processor", "trainer", "recon", "viewer"}


@pytest.fixture(scope="module")
def certdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    certs.ensure(d, ["d0", "d1"], sans=["ground.example", "192.0.2.10"])
    return d


# ---------------------------------------------------------------------------------------------- certificates
def test_certs_cli_writes_every_identity_with_private_keys(tmp_path):
    r = subprocess.run([sys.executable, "-m", "aerotwin", "certs", str(tmp_path), "--drones", "a1,b2"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    want = {"router", "processor", "trainer", "recon", "viewer", "foxglove", "field", "observer", "drone-a1",
            "drone-b2"}
    assert {p.stem for p in tmp_path.glob("*.key")} == want | {"ca"}
    assert {p.stem for p in tmp_path.glob("*.pem")} == want | {"ca"}
    for k in tmp_path.glob("*.key"):
        assert (k.stat().st_mode & 0o777) == 0o600, k
    # Again with one more drone: the CA and the certificates already there are kept, one is added.
    before = {p.name: p.read_bytes() for p in tmp_path.glob("*.pem")}
    r = subprocess.run([sys.executable, "-m", "aerotwin", "certs", str(tmp_path), "--drones", "c3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert all((tmp_path / n).read_bytes() == b for n, b in before.items())
    certs.check_identity(tmp_path, "drone-c3")


def _tls_pair(certdir: Path, client: str, server_name: str) -> tuple[str, str]:
    """A real TLS 1.3 handshake in OpenSSL (Python's ssl) with the router's certificate on the server, requiring a
    client certificate: (the client's CN as the server saw it, the server's CN as the client saw it)."""
    srv = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    srv.load_cert_chain(certdir / "router.pem", certdir / "router.key")
    srv.load_verify_locations(certdir / "ca.pem")
    srv.verify_mode = ssl.CERT_REQUIRED
    cli = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    cli.load_verify_locations(certdir / "ca.pem")
    cli.load_cert_chain(certdir / f"{client}.pem", certdir / f"{client}.key")
    a, b = socket.socketpair()
    seen: dict[str, str] = {}

    def serve():
        try:
            with srv.wrap_socket(a, server_side=True) as s:
                seen["client"] = dict(x[0] for x in s.getpeercert()["subject"])["commonName"]
        except ssl.SSLError as e:  # the client refused us (the other test's point)
            seen["client"] = f"refused: {e}"

    th = threading.Thread(target=serve)
    th.start()
    with cli.wrap_socket(b, server_hostname=server_name) as c:
        server_cn = dict(x[0] for x in c.getpeercert()["subject"])["commonName"]
    th.join(10)
    return seen["client"], server_cn


@pytest.mark.parametrize("name", ["localhost", "127.0.0.1", "ground.example", "192.0.2.10"])
def test_router_certificate_verifies_in_openssl_for_each_name(certdir, name):
    assert _tls_pair(certdir, "drone-d0", name) == ("drone-d0", "router")


def test_router_certificate_is_refused_for_another_name(certdir):
    with pytest.raises(ssl.SSLCertVerificationError):
        _tls_pair(certdir, "observer", "elsewhere.example")


def _bad(certdir: Path, tmp_path: Path, case: str) -> Path:
    """A copy of ``certdir`` broken one way for identity drone-d0."""
    d = tmp_path / case
    d.mkdir()
    for p in certdir.iterdir():
        (d / p.name).write_bytes(p.read_bytes())
        os.chmod(d / p.name, 0o600 if p.suffix == ".key" else 0o644)
    ca_key, ca_cert = certs._load_ca(certdir)
    if case == "expired":
        key, cert = certs.make_leaf("drone-d0", ca_key, ca_cert, days=1,
                                    not_before=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=3))
        certs.write_leaf(d, "drone-d0", key, cert)
    elif case == "wrongly-signed":
        other_key, other_ca = certs.make_ca()
        key, cert = certs.make_leaf("drone-d0", other_key, other_ca)
        certs.write_leaf(d, "drone-d0", key, cert)
    elif case == "missing-key":
        (d / "drone-d0.key").unlink()
    elif case == "open-key":
        os.chmod(d / "drone-d0.key", 0o644)
    return d


BAD = {"expired": "expired on", "wrongly-signed": "is not signed by the CA", "missing-key": "missing private key",
       "open-key": "open permissions 0644"}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_certificates_are_one_line_at_start_and_never_plain_tcp(certdir, tmp_path, case):
    d = _bad(certdir, tmp_path, case)
    with pytest.raises(CertError, match=BAD[case]):
        zenoh_config("client", [f"tls/127.0.0.1:{free_port()}"], certs=str(d), identity="drone-d0")
    # The program: exit 2 with exactly one line, which names the file; no traceback, no session opened.
    r = subprocess.run([sys.executable, "-m", "aerotwin", "field", "--emulate", "--mode", "client", "--connect",
                        f"tls/127.0.0.1:{free_port()}", "--certs", str(d), "--drone", "d0", "--no-multicast-scouting"],
                       capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
    assert lines[0].startswith("aerotwin field: error: ") and BAD[case] in lines[0] and "drone-d0" in lines[0]


def test_a_tcp_endpoint_with_certificates_is_refused(certdir):
    with pytest.raises(CertError, match="is not tls/"):
        zenoh_config("client", [f"tcp/127.0.0.1:{free_port()}"], certs=str(certdir), identity="observer")
    port = free_port()
    r = subprocess.run([sys.executable, "-m", "aerotwin", "router", "--listen", f"tcp/127.0.0.1:{port}", "--certs",
                        str(certdir), "--no-multicast-scouting"], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "is not tls/; refusing a plain link" in lines[0], r.stderr


# ---------------------------------------------------------------------------------------------- the table vs the code
PROGRAMS = {  # program -> (modules it runs from, the identity it connects as)
    "sim": ("aerotwin.sim.node", "drone-d0"),
    "field": ("aerotwin.field.node", "drone-d0"),
    "processor": ("aerotwin.processor.node", "processor"),
    "trainer": ("aerotwin.trainer.node", "trainer"),
    "recon": ("aerotwin.recon.node", "recon"),
    "viewer": ("aerotwin.viewer.node", "viewer"),
    "foxglove": ("aerotwin.viewer.foxglove", "foxglove"),
    "launcher": ("aerotwin.launcher", "router"),
}
# The bus verbs a key reaches: Node's and zenoh.Session's. liveliness().get/declare_subscriber are "watch".
VERBS = {"publisher": "put", "declare_publisher": "put", "put": "put", "subscribe": "sub",
         "declare_subscriber": "sub", "queryable": "serve", "declare_queryable": "serve", "query": "query",
         "get": "query", "query_all": "query", "declare_token": "token"}
IGNORED = {"reject", "info", "warning", "debug", "error", "exception", "format", "str", "print", "append", "add"}
NOT_KEYS = {"parse_drone_key", "parse_fleet_key", "parse_mesh_key", "parse_health_key", "parse_claim_key",
            "KeyError_", "ROOT", "DRONE_TOPICS", "DEFAULT_FLEET"}


def _modules(root: str) -> list[tuple[str, ast.Module]]:
    """The module and every module of the same package it imports (transitively), parsed."""
    import importlib.util

    package = root.rsplit(".", 1)[0]
    seen, todo, out = set(), [root], []
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        tree = ast.parse(Path(importlib.util.find_spec(name).origin).read_text())
        out.append((name, tree))
        if package == "aerotwin":  # the launcher: a module of its own
            continue
        for n in ast.walk(tree):
            if isinstance(n, ast.ImportFrom):
                if n.level == 1:
                    mods = [f"{package}.{n.module}"] if n.module else [f"{package}.{a.name}" for a in n.names]
                else:
                    mods = [n.module or ""]
                todo += [m for m in mods if m.startswith(package + ".") and importlib.util.find_spec(m) is not None]
    return out


def _parents(tree: ast.AST) -> dict[ast.AST, ast.AST]:
    return {c: p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}


def _verb(call: ast.Call) -> str | None:
    f = call.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
    if name is None:
        return None
    on_liveliness = (isinstance(f, ast.Attribute) and isinstance(f.value, ast.Call)
                     and isinstance(f.value.func, ast.Attribute) and f.value.func.attr == "liveliness")
    if on_liveliness:
        return {"declare_token": "token", "get": "watch", "declare_subscriber": "watch"}.get(name)
    return VERBS.get(name)


def _key_value(ref: ast.AST, drone: str | None) -> str:
    """The key expression of a ``keys.X(...)`` call or ``keys.X`` constant: literal string arguments as written,
    a ``drone`` argument as the identity's own drone, everything else ``*``."""
    if isinstance(ref, ast.Attribute):
        return getattr(keys, ref.attr)
    fn = getattr(keys, ref.func.attr)
    params = list(inspect.signature(fn).parameters)
    args = {}
    for i, a in enumerate(ref.args):
        args[params[i]] = a
    for kw in ref.keywords:
        args[kw.arg] = kw.value
    vals = {p: (a.value if isinstance(a, ast.Constant) and isinstance(a.value, str) else
                drone if (p == "drone" and drone) else "*") for p, a in args.items()}
    return fn(**vals)


def declared_uses(program: str) -> tuple[set[tuple[str, str]], list[str]]:
    """What ``program``'s code does on the bus: {(verb, key expression)}, plus the places it could not follow.
    A key built with ``keys`` reaches a bus verb directly, through a local variable, through a ``for`` loop over
    a list of keys, or through a parameter of a function of the same module; a ``Node(service, ...)`` heartbeats
    on ``health/{service}/*`` (a drone's on ``health/{service}/{drone}``)."""
    root, identity = PROGRAMS[program]
    drone = identity[len(certs.DRONE_PREFIX):] if identity.startswith(certs.DRONE_PREFIX) else None
    uses: set[tuple[str, str]] = set()
    lost: list[str] = []
    for modname, tree in _modules(root):
        parent = _parents(tree)
        funcs = {n.name: n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}

        def scope_of(n: ast.AST) -> ast.AST:
            while n in parent and not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Module)):
                n = parent[n]
            return n

        def follow_name(name: str, scope: ast.AST, depth: int) -> set[str]:
            """The verbs a variable (or parameter) named ``name`` reaches inside ``scope``."""
            found: set[str] = set()
            for n in ast.walk(scope):
                if isinstance(n, ast.Name) and n.id == name and isinstance(n.ctx, ast.Load):
                    found |= reach(n, depth + 1)
            return found

        def reach(node: ast.AST, depth: int = 0) -> set[str]:
            """The verbs ``node`` (a key, or a list holding it) flows into."""
            if depth > 4:
                return set()
            n = node
            while n in parent:
                p = parent[n]
                if isinstance(p, ast.Call) and n is not p.func:
                    v = _verb(p)
                    if v:
                        return {v}
                    fname = p.func.attr if isinstance(p.func, ast.Attribute) else getattr(p.func, "id", None)
                    if fname in IGNORED:
                        return set()
                    if isinstance(p.func, ast.Name) and fname in funcs:  # a local function: follow its parameter
                        f = funcs[fname]
                        pos = p.args.index(n) if n in p.args else None
                        params = [a.arg for a in f.args.args]
                        if pos is not None and pos < len(params):
                            return follow_name(params[pos], f, depth)
                    return set()
                if isinstance(p, (ast.Assign, ast.AnnAssign)) and n is p.value:
                    tgt = p.targets[0] if isinstance(p, ast.Assign) else p.target
                    return follow_name(tgt.id, scope_of(p), depth) if isinstance(tgt, ast.Name) else set()
                if isinstance(p, ast.comprehension) and n is p.iter:
                    return set()
                if isinstance(p, ast.For) and n is p.iter and isinstance(p.target, ast.Name):
                    return follow_name(p.target.id, p, depth)
                if isinstance(p, (ast.List, ast.Tuple, ast.ListComp, ast.Starred)):
                    n = p
                    continue
                if isinstance(p, (ast.Compare, ast.JoinedStr, ast.FormattedValue, ast.Subscript, ast.Return,
                                  ast.keyword)):
                    return set()
                n = p
            return set()

        for n in ast.walk(tree):
            ref = None
            if (isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and isinstance(n.func.value, ast.Name)
                    and n.func.value.id == "keys" and n.func.attr not in NOT_KEYS):
                ref = n
            elif (isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "keys"
                  and n.attr not in NOT_KEYS and not (n in parent and isinstance(parent[n], ast.Call)
                                                      and parent[n].func is n)):
                ref = n
            if ref is not None:
                verbs = reach(ref)
                where = f"{modname}:{ref.lineno} keys.{ref.func.attr if isinstance(ref, ast.Call) else ref.attr}"
                if not verbs and not _only_logged(ref, parent):
                    lost.append(where)
                for v in verbs:
                    uses.add((v, _key_value(ref, drone)))
            if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "Node" and n.args:
                a0 = n.args[0]
                service = a0.value if isinstance(a0, ast.Constant) else program
                uses.add(("put", keys.health(service, drone or "*")))
    return uses, lost


def _only_logged(ref: ast.AST, parent) -> bool:
    """A key used only in a log line or an error (not on the bus)."""
    n = ref
    while n in parent:
        p = parent[n]
        if isinstance(p, ast.Call) and n is not p.func:
            f = p.func
            return (f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)) in IGNORED
        n = p
    return False


def _includes(wide: str, narrow: str) -> bool:
    return zenoh.KeyExpr(wide).includes(zenoh.KeyExpr(narrow))


def routed(put, arrived, what: str, timeout: float = 20.0) -> None:
    """Put a probe again and again until it arrives: the subscriptions have reached the publisher's session (zenoh
    routes a put only where a subscriber is declared; ~50 ms here, longer on a busy machine)."""
    wait_for(lambda: (put(), arrived())[1], timeout=timeout, period=0.1, what=what)


FIELD = {"put": "put", "sub": "sub", "serve": "serve", "query": "query", "token": "token", "watch": "watch"}


@pytest.mark.parametrize("program", sorted(PROGRAMS))
def test_acl_allows_exactly_what_each_program_declares(program):
    uses, lost = declared_uses(program)
    assert not lost, f"{program}: keys used in a way this test cannot follow (pass them straight to a bus call): {lost}"
    assert uses, f"{program}: found no bus use at all"
    g = acl.grant(PROGRAMS[program][1], ["d0"])
    # Everything the code does is allowed: a rule includes each declared key expression ...
    for verb, key in sorted(uses):
        allowed = getattr(g, FIELD[verb])
        assert any(_includes(a, key) for a in allowed), (
            f"{program} ({g.identity}) does {verb} on {key}, which its row in aerotwin.common.acl does not allow: "
            f"add it to the {FIELD[verb]!r} of {g.identity!r}")
    # ... and nothing more: every grant of a service's row is used by its code (tools and gateways are wider).
    if g.identity in ("observer", "field"):
        return
    runs_here = [p for p, (_, ident) in PROGRAMS.items() if ident == g.identity]
    all_uses = set().union(*(declared_uses(p)[0] for p in runs_here))
    for f in FIELD.values():
        for allowed in getattr(g, f):
            assert any(v == f and zenoh.KeyExpr(allowed).intersects(zenoh.KeyExpr(k)) for v, k in all_uses), (
                f"{g.identity!r} may {f} {allowed}, which none of {runs_here} does: drop it from the table")
    for r in g.receive or ():
        assert any(_includes(s, r) for s in g.sub), f"{g.identity}: delivered {r} outside its subscriptions"


def test_the_processor_is_delivered_what_it_does_not_skip():
    """Its one subscription covers every drone topic; the router delivers all but those its code skips by key (the
    ``topic in (...)`` test of its node), so a new drone topic reaches it without a rule change."""
    import importlib.util

    tree = ast.parse(Path(importlib.util.find_spec("aerotwin.processor.node").origin).read_text())
    skipped = [tuple(e.value for e in n.comparators[0].elts) for n in ast.walk(tree)
               if isinstance(n, ast.Compare) and isinstance(n.left, ast.Name) and n.left.id == "topic"
               and isinstance(n.ops[0], ast.In) and isinstance(n.comparators[0], ast.Tuple)]
    assert len(skipped) == 1, f"expected one `topic in (...)` skip in the processor's node, found {skipped}"
    assert set(skipped[0]) == set(acl.PROCESSOR_SKIPS)
    want = {getattr(keys, t)() for t in keys.DRONE_TOPICS if t not in skipped[0]}
    assert set(acl.grant("processor").delivered) == want


def test_a_new_topic_without_a_rule_fails(tmp_path, monkeypatch):
    """The check above is not vacuous: a node that publishes a key its row lacks is named."""
    src = ("from aerotwin.bus_schema import keys\nfrom aerotwin.common.runtime import Node\n"
           "def run(cfg):\n    with Node('recon', cfg) as node:\n"
           "        k = keys.trainer_metrics(cfg.fleet)\n        pub = node.publisher(k)\n")
    pkg = tmp_path / "fake_recon"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "node.py").write_text(src)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(PROGRAMS, "fake", ("fake_recon.node", "recon"))
    uses, lost = declared_uses("fake")
    assert ("put", keys.trainer_metrics("*")) in uses and not lost
    with pytest.raises(AssertionError, match="does put on aerotwin/\\*/trainer/metrics"):
        test_acl_allows_exactly_what_each_program_declares("fake")


def test_readme_renders_the_table():
    readme = (REPO / "docs" / "security.md").read_text()
    assert acl.markdown() in readme, "docs/security.md's identity table is stale: paste aerotwin.common.acl.markdown()"


# ---------------------------------------------------------------------------------------------- a real router
def _concrete(k: str) -> str:
    """One key a grant's key expression stands for (fleet ``city``, drone ``d0``, other chunks ``x``)."""
    parts = k.split("/")
    fill = {1: "city", 3: "d0"} if len(parts) > 3 and parts[2] == "drone" else {}
    return "/".join(fill.get(i, "x") if p in ("*", "**") else p for i, p in enumerate(parts))


@pytest.fixture
def secure_router(certdir):
    from aerotwin.common.router import RouterConfig, router_config

    endpoint = f"tls/127.0.0.1:{free_port()}"
    cfg = RouterConfig.from_args(["--listen", endpoint, "--certs", str(certdir), "--no-multicast-scouting"], env={})
    router = zenoh.open(router_config(cfg))
    sessions: list[zenoh.Session] = []

    def client(identity: str | None, ep: str = endpoint, conf: zenoh.Config | None = None) -> zenoh.Session:
        conf = conf or zenoh_config("client", [ep], no_multicast_scouting=True,
                                    certs=str(certdir) if identity else None, identity=identity)
        s = zenoh.open(conf)
        sessions.append(s)
        return s

    yield endpoint, client
    for s in sessions:
        s.close()
    router.close()


def test_router_enforces_the_table(secure_router):
    """Every identity's put keys reach an observer; the same keys put by any identity whose row lacks them never do
    (the observer may receive everything, so a put it does not get was dropped at the router's ingress)."""
    _endpoint, client = secure_router
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    watcher = client("observer")
    watcher.declare_subscriber(acl.EVERYTHING, lambda s: (lock.acquire(), got.append((str(s.key_expr),
                                                         s.payload.to_bytes())), lock.release()))
    table = acl.table(["d0", "d1"])
    sessions = {g.identity: client(g.identity) for g in table}
    keys_ = sorted({_concrete(k) for g in table for k in g.put})
    expected, sent = set(), 0
    for g in table:  # each session knows of the watcher's subscription before the matrix starts
        if g.put:
            k, probe = _concrete(g.put[0]), b"last|" + g.identity.encode()
            routed(lambda: sessions[g.identity].put(k, probe), lambda: any(p == probe for _, p in got),
                   f"{g.identity}'s first put at the observer")
    with lock:
        got.clear()
    for g in table:
        for k in keys_:
            allowed = any(_includes(a, k) for a in g.put)
            payload = f"{g.identity}|{k}".encode()
            sessions[g.identity].put(k, payload)
            sent += 1
            if allowed:
                expected.add((k, payload))
    # A last allowed put from every session: once each has arrived, everything sent before it on that link has too.
    for g in table:
        if g.put:
            k = _concrete(g.put[0])
            sessions[g.identity].put(k, b"last|" + g.identity.encode())
    wait_for(lambda: {p for _, p in got if p.startswith(b"last|")} >= {b"last|" + g.identity.encode() for g in table
                                                                     if g.put},
             timeout=20, what="the last put of every identity at the observer")
    with lock:
        seen = {(k, p) for k, p in got if not p.startswith(b"last|")}
    assert seen == expected, (f"delivered but not allowed: {sorted(seen - expected)[:5]}; "
                              f"allowed but lost: {sorted(expected - seen)[:5]}")
    assert not any(p.startswith(b"observer|") for _, p in seen) and len(expected) < sent


def test_router_delivers_only_allowed_keys_and_answers_allowed_queries(secure_router):
    _endpoint, client = secure_router
    drone0, drone1, trainer = client("drone-d0"), client("drone-d1"), client("trainer")
    processor, recon, viewer = client("processor"), client("recon"), client("viewer")
    cmds0, cmds1, steps_at_processor = [], [], []
    for d in ("d0", "d1"):  # d1's is denied at declaration (not in drone-d0's row)
        drone0.declare_subscriber(keys.cmd("city", d), lambda s: cmds0.append(str(s.key_expr)))
    drone1.declare_subscriber(keys.cmd("city", "d1"), lambda s: cmds1.append(str(s.key_expr)))
    processor.declare_subscriber(keys.drone_all("city", "*"), lambda s: steps_at_processor.append(str(s.key_expr)))
    processor.declare_queryable(keys.map_cloud("city"), lambda q: q.reply(keys.map_cloud("city"), b"cloud"))
    trainer.put(keys.step("city", "d0"), b"s")  # not the trainer's to put
    routed(lambda: [trainer.put(keys.cmd("city", d), b"c") for d in ("d0", "d1")], lambda: cmds0 and cmds1,
           "each drone's own cmd")
    assert keys.cmd("city", "d1") not in cmds0
    # drone-d0 asked for d1's cmd too but is delivered only its own; the processor none of the cmds or steps.
    routed(lambda: drone1.put(keys.scan("city", "d1"), b"x"), lambda: keys.scan("city", "d1") in steps_at_processor,
           "d1's scan at the processor")
    assert set(cmds0) == {keys.cmd("city", "d0")}
    assert not [k for k in steps_at_processor if k.endswith(("/cmd", "/step"))]

    def ask(s):
        return [r.ok.payload.to_bytes() for r in s.get(keys.map_cloud("city"), timeout=5) if r.ok is not None]

    assert ask(recon) == [b"cloud"] and ask(viewer) == [b"cloud"]
    assert ask(trainer) == []  # not in the trainer's row


def test_plain_and_foreign_clients_get_nothing(secure_router, certdir, tmp_path):
    endpoint, client = secure_router
    port = endpoint.rsplit(":", 1)[1]
    foreign = tmp_path / "foreign"
    certs.ensure(foreign, ["d0"])  # a complete setup, but of another CA
    trials = {"tcp": None, "tls without a client certificate": None, "tls signed by another CA": None}
    tcp = zenoh_config("client", [f"tcp/127.0.0.1:{port}"], no_multicast_scouting=True)
    nocert = zenoh_config("client", [endpoint], no_multicast_scouting=True)
    nocert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certdir / "ca.pem")))
    other = zenoh_config("client", [endpoint], no_multicast_scouting=True)
    for k, v in {"root_ca_certificate": certdir / "ca.pem", "connect_certificate": foreign / "drone-d0.pem",
                 "connect_private_key": foreign / "drone-d0.key"}.items():
        other.insert_json5(f"transport/link/tls/{k}", json.dumps(str(v)))
    other.insert_json5("transport/link/tls/enable_mtls", "true")
    got: dict[str, list] = {}
    for name, conf in zip(trials, (tcp, nocert, other)):
        conf.insert_json5("connect/timeout_ms", "1000")
        conf.insert_json5("connect/exit_on_failure", "false")
        try:
            s = client(None, conf=conf)
        except zenoh.ZError:
            trials[name] = "refused at open"
            continue
        got[name] = []
        s.declare_subscriber(acl.EVERYTHING, lambda smp, name=name: got[name].append(str(smp.key_expr)))
        s.put(keys.cmd("city", "d0"), b"forged")
    legit, seen = client("drone-d0"), []
    client("observer").declare_subscriber(acl.EVERYTHING, lambda smp: seen.append(smp.payload.to_bytes()))
    routed(lambda: legit.put(keys.scan("city", "d0"), b"real"), lambda: len(seen) >= 20,
           "20 of the real drone's scans at the observer")
    assert b"forged" not in seen
    assert all(v == [] for v in got.values()), got


# ---------------------------------------------------------------------------------------------- aerotwin up --secure
def test_up_secure_end_to_end(tmp_path):
    """``aerotwin up --secure``, watched as ``observer``: every service heartbeats and map points arrive; drone-d0's
    puts on d1's scan and cmd and every put by an observer reach no subscriber (a second observer, allowed to
    receive everything, gets none, and sim d1 rejects nothing), while drone-d0's own scan topic works (the second
    observer gets those payloads and the processor counts them as rejected: they are not scans); a plain tcp/
    session to the same port gets nothing."""
    from aerotwin.launcher import parse_args, wait_port

    port, http = free_port(), free_port()
    one_fleet = ["--map-lidar", ""] if "map_lidar" in vars(parse_args([])) else []  # every topic in fleet city
    proc = subprocess.Popen([sys.executable, "-m", "aerotwin", "up", "--secure", "--duration", "150", "--no-browser",
                             "--drones", "2", *one_fleet, "--no-restart", "--port", str(http),
                             "--router", f"tcp/127.0.0.1:{port}", "--state-dir", str(tmp_path)],
                            cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    sessions: list[zenoh.Session] = []
    try:
        assert wait_port("127.0.0.1", port, 60), "the secure router never came up:\n" + "".join(lines[-30:])
        endpoint, cdir = f"tls/127.0.0.1:{port}", str(tmp_path / "certs")

        def session(identity: str) -> zenoh.Session:
            s = zenoh.open(zenoh_config("client", [endpoint], no_multicast_scouting=True, certs=cdir,
                                        identity=identity))
            sessions.append(s)
            return s

        beats: dict[tuple[str, str], dict] = {}
        points: list[int] = []
        lock = threading.Lock()

        def on_health(smp):
            h = msgpack.unpackb(smp.payload.to_bytes())
            with lock:
                beats[(h["service"], h["instance"])] = {**h, "_at": time.monotonic()}

        watcher = session("observer")
        watcher.declare_subscriber(keys.ALL_HEALTH, on_health)
        watcher.declare_subscriber(keys.map_points("city"), lambda smp: points.append(len(smp.payload.to_bytes())))
        wait_for(lambda: SERVICES <= {s for s, _ in beats} or proc.poll() is not None, timeout=60,
                 what="every service's heartbeat over mutual TLS")
        assert proc.poll() is None, "aerotwin up exited:\n" + "".join(lines[-40:])
        wait_for(lambda: points, timeout=60, what="map points from the processor")

        # A plain tcp/ session to the same port, and a second observer that may receive everything.
        plain_got: list[str] = []
        tcp = zenoh_config("client", [f"tcp/127.0.0.1:{port}"], no_multicast_scouting=True)
        tcp.insert_json5("connect/timeout_ms", "1000")
        tcp.insert_json5("connect/exit_on_failure", "false")
        try:
            plain = zenoh.open(tcp)
            sessions.append(plain)
            plain.declare_subscriber(acl.EVERYTHING, lambda smp: plain_got.append(str(smp.key_expr)))
        except zenoh.ZError:
            pass  # refused outright: it gets nothing either
        second: list[bytes] = []
        session("observer").declare_subscriber(acl.EVERYTHING, lambda smp: second.append(smp.payload.to_bytes()))
        drone0 = session("drone-d0")
        probe = b"probe-" + uuid.uuid4().hex.encode()  # on drone-d0's own heartbeat key: no counter of ours moves
        routed(lambda: drone0.put(keys.health("sim", "d0"), probe), lambda: probe in second,
               "drone-d0's probe at the second observer")
        with lock:
            before = {k: v["rejected"] for k, v in beats.items()}
            # a busy processor's per-drone queue may drop a waiting payload unread (counted in `dropped`, the
            # mapping fleets' overload policy): delivered all the same
            dropped_before = {k: v.get("dropped", 0) for k, v in beats.items()}
        tag = uuid.uuid4().hex.encode()
        for k in (keys.scan("city", "d1"), keys.cmd("city", "d1")):
            for i in range(5):
                drone0.put(k, b"forged-" + tag + b"-%d" % i)
        for k in (keys.scan("city", "d0"), keys.cmd("city", "d0")):
            for i in range(5):
                watcher.put(k, b"forged-" + tag + b"-obs%d" % i)
        list(watcher.get(keys.map_cloud("city"), timeout=10))  # the router has handled the observer's puts
        controls = [b"control-" + tag + b"-%d" % i for i in range(5)]
        for c in controls:
            drone0.put(keys.scan("city", "d0"), c)  # allowed; not a scan, so the processor rejects each
        sent = time.monotonic()
        wait_for(lambda: set(controls) <= set(second), timeout=20, what="drone-d0's own scan puts at the observer")

        def counted():
            with lock:
                p = beats[("processor", "local")]
                s1 = beats.get(("sim", "d1"))
            handled = p["rejected"] + p.get("dropped", 0) - before[("processor", "local")] - \
                dropped_before[("processor", "local")]
            return p["_at"] > sent and handled >= len(controls) and \
                s1 is not None and s1["_at"] > sent + 1.0 and (p, s1)

        p, s1 = wait_for(counted, timeout=30, what="the processor counting drone-d0's own 5 payloads, sim d1 beating")
        assert not [m for m in second if m.startswith(b"forged-" + tag)], "a denied put reached a subscriber"
        assert s1["rejected"] == before[("sim", "d1")], "sim d1 was delivered drone-d0's forged cmds"
        assert plain_got == [], f"a plain tcp/ session received {plain_got[:3]}"
        assert proc.poll() is None, "a service died:\n" + "".join(lines[-40:])
    finally:
        for s in sessions:
            s.close()
        interrupt(proc)


def test_compose_secure_profile():
    """The secure profile validates against the Compose specification; each container gets the CA and exactly its
    own identity's key and certificate under AEROTWIN_CERTS, connects over tls/, and has a row in the router's
    table; a sim heartbeats as its drone (the health key its row allows)."""
    import jsonschema
    import yaml

    compose = yaml.safe_load((REPO / "compose.yaml").read_text())
    spec_file = REPO.parent / "shared" / "reference" / "compose-spec.json"
    if not spec_file.exists():
        pytest.skip(f"the Compose specification {spec_file} is not here")
    spec = json.loads(spec_file.read_text())
    jsonschema.Draft7Validator(spec).validate(compose)  # the spec says draft-07 (its URL lacks the trailing '#')
    secure = {n: s for n, s in compose["services"].items() if "secure" in s.get("profiles", [])}
    router = secure["router-secure"]
    drones = router["environment"]["AEROTWIN_DRONES"].split(",")
    assert [e for e in router["command"] if e.startswith("tls/")] == ["tls/0.0.0.0:7447"]
    assert set(compose["services"]["viewer-secure"]["depends_on"]) == set(secure) - {"viewer-secure"}
    for name, svc in secure.items():
        env = svc["environment"]
        ident, where = env["AEROTWIN_IDENTITY"], env["AEROTWIN_CERTS"]
        acl.grant(ident, drones)  # a row exists
        mounted = {m["target"]: compose["secrets"][m["source"]]["file"] for m in svc["secrets"]}
        assert mounted == {f"{where}/ca.pem": "./var/certs/ca.pem", f"{where}/{ident}.pem": f"./var/certs/{ident}.pem",
                           f"{where}/{ident}.key": f"./var/certs/{ident}.key"}, name
        if name != "router-secure":
            assert env["AEROTWIN_CONNECT"] == "tls/router-secure:7447", name
        if svc["command"][0] == "sim":
            assert ident == f"drone-{env['AEROTWIN_DRONE']}" and env["AEROTWIN_INSTANCE"] == env["AEROTWIN_DRONE"]
