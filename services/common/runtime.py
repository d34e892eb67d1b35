"""The node runtime every service runs in: a zenoh session, typed subscriptions with a stated drop
policy, counted publishers, a 1 Hz heartbeat, and a clean shutdown on SIGINT/SIGTERM.

    with Node("processor", cfg) as node:
        node.subscribe(keys.ALL_SCANS, Scan, on_scan, policy=FIFO)   # never drop: map points depend on it
        points = node.publisher(keys.map_points(cfg.fleet), block=True)
        node.spin()                                                   # until SIGINT/SIGTERM or node.stop()

Bad input (docs/design.md §3.3) never reaches a handler: a payload that fails to decode is logged as one
line (key, publisher, reason) and counted in ``rejected``. A handler may raise :class:`SchemaError`
itself for input that decodes but makes no sense (an unknown drone); that is counted the same way.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import zenoh

from aerotwin.bus_schema import Health, Message, SchemaError, keys

from .bus import open_session, query_all

log = logging.getLogger(__name__)

FIFO = "fifo"
"""Keep every message in order; when the queue is full the bus callback blocks (back-pressure)."""
LATEST = "latest"
"""Keep only the newest message per key; older ones waiting are replaced (viewers, reconstruction)."""
LINK_WATCH_S = 0.5
"""How often a node looks at its session's links (to see a lost router come back): a zenoh client retries every
second at most (bus.RECONNECT), so a re-sync starts at most half a second after the link is back."""


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)


@dataclass
class Counters:
    received: int = 0
    published: int = 0
    rejected: int = 0
    errors: int = 0
    last_error: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, name: str, n: int = 1) -> None:
        with self.lock:
            setattr(self, name, getattr(self, name) + n)


class _Subscription:
    """One subscription: the zenoh callback only enqueues bytes; a worker thread decodes and handles."""

    def __init__(self, node: "Node", key: str, msg_type: type[Message] | None, handler: Callable[[Any, str], None],
                 policy: str, maxsize: int):
        self.node, self.key, self.msg_type, self.handler, self.policy = node, key, msg_type, handler, policy
        self._fifo: queue.Queue = queue.Queue(maxsize=maxsize)
        self._latest: dict[str, tuple[bytes, str]] = {}
        self._latest_cv = threading.Condition()
        self._worker = threading.Thread(target=self._run, name=f"sub:{key}", daemon=True)
        self._worker.start()
        self._sub = node.session.declare_subscriber(key, self._on_sample)

    def depth(self) -> int:
        return self._fifo.qsize() + len(self._latest)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        item = (sample.payload.to_bytes(), str(sample.key_expr), _publisher(sample))
        self.node.counters.add("received")
        if self.policy == LATEST:
            with self._latest_cv:
                self._latest[item[1]] = item
                self._latest_cv.notify()
        else:
            while not self.node.stopping.is_set():
                try:
                    self._fifo.put(item, timeout=0.5)
                    return
                except queue.Full:
                    continue

    def _next(self):
        if self.policy == LATEST:
            with self._latest_cv:
                while not self._latest and not self.node.stopping.is_set():
                    self._latest_cv.wait(0.2)
                if not self._latest:
                    return None
                k = next(iter(self._latest))
                return self._latest.pop(k)
        while not self.node.stopping.is_set():
            try:
                return self._fifo.get(timeout=0.2)
            except queue.Empty:
                continue
        return None

    def _run(self) -> None:
        while True:
            item = self._next()
            if item is None:
                return
            payload, key, publisher = item
            try:
                msg = self.msg_type.decode(payload) if self.msg_type is not None else payload
                self.handler(msg, key)
            except SchemaError as e:
                self.node.reject(key, publisher, str(e))
            except Exception:  # a bug, not bad input: say so loudly, keep serving
                self.node.counters.add("errors")
                log.exception("handler for %s failed on a message from %s", key, publisher)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # already closed with the session
            pass
        with self._latest_cv:
            self._latest_cv.notify_all()
        self._worker.join(timeout=2.0)


def _publisher(sample: zenoh.Sample) -> str:
    try:
        si = sample.source_info
        if si is not None and si.source_id is not None:
            return str(si.source_id.zid)
    except Exception:
        pass
    try:
        if sample.timestamp is not None:
            return str(sample.timestamp.get_id())
    except Exception:
        pass
    return "unknown publisher"


class Publisher:
    """A declared publisher that encodes messages and counts them."""

    def __init__(self, node: "Node", key: str, block: bool, express: bool = False):
        self.node, self.key = node, key
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._pub = node.session.declare_publisher(key, congestion_control=cc, express=express)

    def put(self, msg: Message | bytes) -> None:
        self._pub.put(msg if isinstance(msg, (bytes, bytearray)) else msg.encode())
        self.node.counters.add("published")

    @property
    def matching(self) -> bool:
        """Does any subscriber (here or behind the router) match this key now? (zenoh's matching status)"""
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:  # a zenoh without matching status: assume someone listens
            return True

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:
            pass


class Node:
    """A service's presence on the bus. Use as a context manager; see the module docstring."""

    def __init__(self, service: str, cfg: Any, session: zenoh.Session | None = None,
                 heartbeat_period: float = 1.0, install_signals: bool = True):
        self.service, self.cfg = service, cfg
        self.instance = getattr(cfg, "instance", "") or "0"
        self.counters = Counters()
        self.values: dict[str, Any] = {}
        """Service-specific figures for the heartbeat (map size, steps/s, ...); set freely."""
        self.stopping = threading.Event()
        self.started = time.monotonic()
        self._own_session = session is None
        self.session = session if session is not None else open_session(cfg)
        self._subs: list[_Subscription] = []
        self._pubs: list[Publisher] = []
        self._queryables: list[Any] = []
        self._timers: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []
        self._hb_seq = 0
        self._ready = threading.Event()
        self._on_reconnect: list[Callable[[], None]] = []
        self._links: set[str] | None = None  # zids of the routers (and peers) last seen; None: not looked yet
        self.reconnects = 0
        self._hb_pub = self.session.declare_publisher(keys.health(service, self.instance))
        if install_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop())
        self.every(heartbeat_period, self.heartbeat, name="heartbeat")
        if getattr(cfg, "mode", "peer") != "router":
            self.every(LINK_WATCH_S, self._watch_link, name="link-watch")
        log.info("%s/%s up (%s mode)", service, self.instance, getattr(cfg, "mode", "?"))

    # -- bus
    def subscribe(self, key: str, msg_type: type[Message] | None, handler: Callable[[Any, str], None],
                  policy: str = FIFO, maxsize: int = 256) -> None:
        """Deliver decoded messages of ``key`` to ``handler(msg, key)`` on a worker thread.
        ``msg_type=None`` delivers raw bytes. Say at the call site why the policy is right."""
        self._subs.append(_Subscription(self, key, msg_type, handler, policy, maxsize))

    def publisher(self, key: str, block: bool = False, express: bool = False) -> Publisher:
        """``block=True`` for what must never be dropped (map points, RL transitions); ``express=True`` sends each
        message at once instead of batching it with others (a lock-step loop waits on every message)."""
        p = Publisher(self, key, block, express)
        self._pubs.append(p)
        return p

    def queryable(self, key: str, answer: Callable[[str, dict[str, str]], Iterable[Any]]) -> None:
        """Answer queries on ``key``: ``answer(query_key, parameters)`` yields the reply messages (e.g. chunks),
        each on ``key``, or ``(reply_key, message)`` pairs where ``key`` is a wildcard (a reply's key must be
        concrete and match the query)."""

        def on_query(query: zenoh.Query) -> None:
            self.counters.add("received")
            try:
                params = {k: v for k, v in query.parameters}
            except Exception:
                params = {}
            try:
                for item in answer(str(query.key_expr), params):
                    reply_key, msg = item if isinstance(item, tuple) else (key, item)
                    query.reply(reply_key, msg.encode())
                    self.counters.add("published")
            except SchemaError as e:
                self.reject(str(query.key_expr), "query", str(e))
                query.reply_err(str(e).encode())
            except Exception as e:
                self.counters.add("errors")
                log.exception("queryable %s failed", key)
                query.reply_err(f"{type(e).__name__}: {e}".encode())

        self._queryables.append(self.session.declare_queryable(key, on_query))

    def query(self, selector: str, msg_type: type[Message], timeout: float = 10.0) -> list[Message]:
        """All replies to a query, decoded; bad replies are rejected and counted, not raised."""
        out = []
        try:
            for payload in query_all(self.session, selector, timeout):
                try:
                    out.append(msg_type.decode(payload))
                except SchemaError as e:
                    self.reject(selector, "query reply", str(e))
        except SchemaError as e:
            log.warning("query %s: %s", selector, e)
        return out

    def on_reconnect(self, fn: Callable[[], None]) -> None:
        """Call ``fn()`` (on the link-watch thread) each time the session has a link again after having none, or
        (a client) a different router than before (a restarted router): zenoh re-declares subscriptions and
        queryables by itself, but what was published meanwhile never arrives, so a consumer re-queries it here."""
        self._on_reconnect.append(fn)

    def _watch_link(self) -> None:
        info = self.session.info
        links = {str(z) for z in info.routers_zid()}
        client = getattr(self.cfg, "mode", "peer") == "client"
        if not client:
            links |= {str(z) for z in info.peers_zid()}
        prev, self._links = self._links, links
        if prev is None or links == prev:
            return
        if prev and not links:
            log.warning("%s/%s: bus link lost (no router%s); zenoh retries by itself", self.service, self.instance,
                        "" if client else " or peer")
        elif links and (not prev or (client and not links & prev)):
            self.reconnects += 1
            self.values["reconnects"] = self.reconnects
            log.info("%s/%s: bus link back (%s %s); re-syncing", self.service, self.instance,
                     "router" if client else "routers/peers", ", ".join(sorted(z[:8] for z in links)))
            for fn in list(self._on_reconnect):
                try:
                    fn()
                except Exception:
                    self.counters.add("errors")
                    log.exception("re-sync after reconnect failed")

    def reject(self, key: str, publisher: str, reason: str) -> None:
        with self.counters.lock:
            self.counters.rejected += 1
            self.counters.last_error = f"{key}: {reason}"[:300]
        log.warning("rejected %s from %s: %s", key, publisher, reason)

    # -- time
    def every(self, period: float, fn: Callable[[], None], name: str = "timer") -> None:
        """Call ``fn`` every ``period`` seconds on its own thread until the node stops."""

        def loop() -> None:
            next_t = time.monotonic()
            while not self.stopping.is_set():
                try:
                    fn()
                except Exception:
                    self.counters.add("errors")
                    log.exception("%s failed", name)
                next_t += period
                self.stopping.wait(max(0.0, next_t - time.monotonic()))

        th = threading.Thread(target=loop, name=name, daemon=True)
        th.start()
        self._timers.append(th)

    def ready(self) -> None:
        """Say the node is wired (subscriptions declared): heartbeats start. :meth:`spin` calls it; a node
        that runs its own loop calls it before the loop. Without it, heartbeats start after 5 s anyway."""
        self._ready.set()

    def heartbeat(self) -> None:
        if not self._ready.is_set() and time.monotonic() - self.started < 5.0:
            return  # the first heartbeat means "wired": a test may publish as soon as it sees one
        c = self.counters
        with c.lock:
            msg = Health(t=time.time(), seq=self._hb_seq, service=self.service, instance=self.instance,
                         received=c.received, published=c.published, rejected=c.rejected,
                         queue_depth=sum(s.depth() for s in self._subs), uptime_s=time.monotonic() - self.started,
                         last_error=c.last_error, values={"errors": c.errors, **self.values})
        self._hb_seq += 1
        self._hb_pub.put(msg.encode())

    # -- life cycle
    def on_close(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` at shutdown, before the session closes (flush files, save state)."""
        self._closers.append(fn)

    def spin(self, duration: float | None = None) -> None:
        """Say :meth:`ready`, then block until SIGINT/SIGTERM, :meth:`stop`, or ``duration`` seconds."""
        self.ready()
        self.stopping.wait(duration)

    def stop(self) -> None:
        self.stopping.set()

    def close(self) -> None:
        self.stopping.set()
        for s in self._subs:
            s.close()
        for fn in reversed(self._closers):
            try:
                fn()
            except Exception:
                log.exception("shutdown step failed")
        for p in self._pubs:
            p.close()
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                pass
        for th in self._timers:
            th.join(timeout=2.0)
        try:
            self._hb_pub.undeclare()
        except Exception:
            pass
        if self._own_session:
            self.session.close()
        log.info("%s/%s stopped", self.service, self.instance)

    def __enter__(self) -> "Node":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
