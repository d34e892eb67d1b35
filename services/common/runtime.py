"""The node runtime every service runs in: a zenoh session, typed subscriptions with a stated drop
policy, counted publishers, a 1 Hz heartbeat, and a clean shutdown on SIGINT/SIGTERM.

    with Node("processor", cfg) as node:
        node.subscribe(keys.ALL_SCANS, Scan, on_scan, policy=FIFO)   # never drop: map points depend on it
        points = node.publisher(keys.map_points(cfg.fleet), block=True)
        node.spin()                                                   # until SIGINT/SIGTERM or node.stop()

Bad input (docs/design.md §3.3) never reaches a handler: a payload that fails to decode is logged as one
line (key, publisher, reason) and counted in ``rejected``. A handler may raise :class:`SchemaError`
itself for input that decodes but makes no sense (an unknown drone); that is counted the same way.

Overload (input faster than a handler): every subscription has an :class:`Intake`, its stated policy —
:class:`FifoIntake` (``FIFO``: keep all, in order; a full queue blocks the bus callback: back-pressure),
:class:`LatestIntake` (``LATEST``: the newest per key; a replaced one is counted as ``superseded``) or
:class:`LaneIntake` (per-lane FIFOs bounded by count and age: the oldest droppable messages of a lane go first,
its newest always stays; the processor's per-drone scans). Every message an intake did not hand on is counted
(heartbeat ``dropped``, per subscription and reason in ``values`` as ``dropped/{name}/{reason}``); the heartbeat
carries the age of the oldest waiting message (``oldest_wait_s``) and ``behind`` (the policy applied in the last
minute and the amount, '' while it keeps up), and a node that dropped logs ONE warning line a minute saying so.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections import Counter as Tally, deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import zenoh

from aerotwin.bus_schema import Health, Message, SchemaError, keys

from .bus import open_session, query_replies

log = logging.getLogger(__name__)

FIFO = "fifo"
"""Keep every message in order; when the queue is full the bus callback blocks (back-pressure)."""
LATEST = "latest"
"""Keep only the newest message per key; older ones waiting are replaced (viewers, reconstruction)."""
LINK_WATCH_S = 0.5
"""How often a node looks at its session's links (to see a lost router come back): a zenoh client retries every
second at most (bus.RECONNECT), so a re-sync starts at most half a second after the link is back."""
WARN_EVERY_S = 60.0
"""A node whose intakes dropped says so in one warning line at most this often; its heartbeat's ``behind`` names
the policy and the amount dropped within the last such window."""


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


@dataclass(frozen=True)
class Item:
    """One received sample, as the bus callback queued it."""

    payload: bytes
    key: str
    publisher: str
    arrived: float  # time.monotonic() when the callback queued it


class Intake:
    """A subscription's queue and its overload policy: :meth:`offer` runs in the bus callback, :meth:`take` on the
    worker thread. ``policy`` says in words what happens when input outruns the worker; ``dropped`` counts, per
    reason, every message it did not hand on."""

    policy = ""
    normal: frozenset = frozenset()
    """Reasons that are the policy working as meant, not a service falling behind (counted, never in ``behind``)."""

    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.dropped: Tally = Tally()

    def offer(self, item: Item, stopping: threading.Event) -> None:
        raise NotImplementedError

    def take(self, timeout: float) -> Item | None:
        """The next message to handle, or None after ``timeout`` seconds without one."""
        raise NotImplementedError

    def depth(self) -> int:
        raise NotImplementedError

    def oldest_arrival(self) -> float | None:
        """When the oldest waiting message arrived (monotonic), None when nothing waits."""
        raise NotImplementedError

    def wake(self) -> None:
        with self.cv:
            self.cv.notify_all()


class FifoIntake(Intake):
    """Every message, in order; at ``maxsize`` waiting the bus callback blocks until the worker takes one
    (back-pressure onto the publisher, whose Block congestion control waits in turn). Nothing is dropped;
    ``blocked_s`` sums how long callbacks waited."""

    def __init__(self, maxsize: int = 256):
        super().__init__()
        self.maxsize, self.q, self.blocked_s = maxsize, deque(), 0.0
        self.policy = f"FIFO, back-pressure at {maxsize} waiting"

    def offer(self, item: Item, stopping: threading.Event) -> None:
        with self.cv:
            if len(self.q) >= self.maxsize:
                t0 = time.monotonic()
                while len(self.q) >= self.maxsize and not stopping.is_set():
                    self.cv.wait(0.5)
                self.blocked_s += time.monotonic() - t0
                if stopping.is_set():
                    return
            self.q.append(item)
            self.cv.notify_all()

    def take(self, timeout: float) -> Item | None:
        with self.cv:
            if not self.q:
                self.cv.wait(timeout)
            if not self.q:
                return None
            item = self.q.popleft()
            self.cv.notify_all()  # a blocked callback may queue again
            return item

    def depth(self) -> int:
        return len(self.q)

    def oldest_arrival(self) -> float | None:
        q = self.q
        return q[0].arrived if q else None


class LatestIntake(Intake):
    """The newest message per key: a newer one replaces the one waiting (counted as ``superseded``); keys are
    served in the order they first waited."""

    policy = "latest per key (a waiting message is superseded by a newer one)"
    normal = frozenset({"superseded"})  # only the newest matters: a consumer drawing a pose at 10 Hz is not behind

    def __init__(self) -> None:
        super().__init__()
        self.latest: dict[str, Item] = {}

    def offer(self, item: Item, stopping: threading.Event) -> None:
        with self.cv:
            if item.key in self.latest:
                self.dropped["superseded"] += 1
            self.latest[item.key] = item
            self.cv.notify_all()

    def take(self, timeout: float) -> Item | None:
        with self.cv:
            if not self.latest:
                self.cv.wait(timeout)
            if not self.latest:
                return None
            return self.latest.pop(next(iter(self.latest)))

    def depth(self) -> int:
        return len(self.latest)

    def oldest_arrival(self) -> float | None:
        with self.cv:
            return min((it.arrived for it in self.latest.values()), default=None)


class LaneIntake(Intake):
    """Per-lane FIFOs (a lane: one drone), served in turns, bounded by count and by age. A lane's turn hands on
    its messages in order up to and including the first that ``ends_turn`` (default: a droppable one; the
    processor's: a scan, so a drone's telemetry never waits more than one round behind the other drones' scans).

    * A lane holds at most ``max_per_lane`` droppable messages: one more drops the lane's oldest droppable one
      (reason ``count``).
    * A droppable message that waited longer than ``max_age_s`` when its turn comes is dropped (``age``), unless
      it is its lane's newest droppable one: every lane's newest is always handed on.
    * A message that is not droppable (the processor's telemetry: a scan is placed with the pose before it) is
      never dropped; with ``maxsize`` messages waiting in all, the bus callback blocks until the worker takes one.
    * ``lane(key)`` None: the message is skipped unread (counted in ``skipped``, never queued).

    ``policy`` is the caller's sentence for it (what is dropped and why that is right for the data)."""

    def __init__(self, lane: Callable[[str], Any], droppable: Callable[[str], bool], max_per_lane: int,
                 max_age_s: float, maxsize: int, policy: str, ends_turn: Callable[[str], bool] | None = None):
        super().__init__()
        self.lane, self.droppable, self.policy = lane, droppable, policy
        self.ends_turn = ends_turn or droppable
        self.max_per_lane, self.max_age_s, self.maxsize = max_per_lane, max_age_s, maxsize
        self.lanes: dict[Any, deque] = {}  # lane -> deque of (Item, droppable, ends the lane's turn)
        self.droppables: Tally = Tally()  # lane -> droppable messages waiting in it
        self.turn: deque = deque()  # lanes with a message waiting, in serving order
        self.n = 0
        self.skipped = 0

    def offer(self, item: Item, stopping: threading.Event) -> None:
        lane = self.lane(item.key)
        with self.cv:
            if lane is None:
                self.skipped += 1
                return
            drop = self.droppable(item.key)
            while not drop and self.n >= self.maxsize and not stopping.is_set():
                self.cv.wait(0.5)
            q = self.lanes.setdefault(lane, deque())
            if not q:
                self.turn.append(lane)
            q.append((item, drop, self.ends_turn(item.key)))
            self.n += 1
            if drop:
                self.droppables[lane] += 1
                if self.droppables[lane] > self.max_per_lane:
                    self._drop_oldest(lane)
            self.cv.notify_all()

    def _drop_oldest(self, lane: Any) -> None:
        q = self.lanes[lane]
        i = next(i for i, (_, d, _) in enumerate(q) if d)
        del q[i]
        self.droppables[lane] -= 1
        self.n -= 1
        self.dropped["count"] += 1

    def take(self, timeout: float) -> Item | None:
        with self.cv:
            if not self.turn:
                self.cv.wait(timeout)
            now = time.monotonic()
            while self.turn:
                lane = self.turn[0]
                q = self.lanes[lane]
                item, drop, last = q.popleft()
                self.n -= 1
                if drop:
                    self.droppables[lane] -= 1
                # too old, and a newer droppable message of this lane waits: not handed on; the lane goes on
                stale = drop and self.droppables[lane] > 0 and now - item.arrived > self.max_age_s
                if not q:
                    self.turn.popleft()
                    del self.lanes[lane]
                    self.droppables.pop(lane, None)
                elif last and not stale:
                    self.turn.rotate(-1)  # its turn is over: the next lane's
                if stale:
                    self.dropped["age"] += 1
                    continue
                self.cv.notify_all()  # a blocked callback may queue again
                return item
            self.cv.notify_all()
            return None

    def depth(self) -> int:
        return self.n

    def oldest_arrival(self) -> float | None:
        with self.cv:
            return min((q[0][0].arrived for q in self.lanes.values() if q), default=None)


class _Subscription:
    """One subscription: the zenoh callback only queues bytes into its intake; a worker thread decodes and handles."""

    def __init__(self, node: "Node", key: str, msg_type: type[Message] | None, handler: Callable[[Any, str], None],
                 intake: Intake, name: str, remote_only: bool = False):
        self.node, self.key, self.msg_type, self.handler, self.intake, self.name = (node, key, msg_type, handler,
                                                                                    intake, name)
        self._worker = threading.Thread(target=self._run, name=f"sub:{key}", daemon=True)
        self._worker.start()
        # remote_only: what this session publishes itself never comes back into this queue (a node that
        # subscribes to a wildcard covering its own outputs would otherwise queue them, and block on them)
        kw = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        self._sub = node.session.declare_subscriber(key, self._on_sample, **kw)

    def depth(self) -> int:
        return self.intake.depth()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.node.counters.add("received")
        self.intake.offer(Item(sample.payload.to_bytes(), str(sample.key_expr), _publisher(sample), time.monotonic()),
                          self.node.stopping)

    def _run(self) -> None:
        while True:
            item = self.intake.take(0.2)
            if item is None:
                if self.node.stopping.is_set():
                    return
                continue
            try:
                msg = self.msg_type.decode(item.payload) if self.msg_type is not None else item.payload
                self.handler(msg, item.key)
            except SchemaError as e:
                self.node.reject(item.key, item.publisher, str(e))
            except Exception:  # a bug, not bad input: say so loudly, keep serving
                self.node.counters.add("errors")
                log.exception("handler for %s failed on a message from %s", item.key, item.publisher)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # already closed with the session
            pass
        self.intake.wake()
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

    def __init__(self, node: "Node", key: str, block: bool, express: bool = False, remote_only: bool = False):
        self.node, self.key = node, key
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        kw = {"allowed_destination": zenoh.Locality.REMOTE} if remote_only else {}
        self._pub = node.session.declare_publisher(key, congestion_control=cc, express=express, **kw)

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
        self._drops: deque = deque()  # (monotonic time, dropped so far per subscription and reason), one per beat
        self._warned: tuple[float, Tally] = (-WARN_EVERY_S, Tally())  # the last overload warning: when, its counts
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
                  policy: str | Intake = FIFO, maxsize: int = 256, name: str = "", remote_only: bool = False) -> None:
        """Deliver decoded messages of ``key`` to ``handler(msg, key)`` on a worker thread.
        ``msg_type=None`` delivers raw bytes. ``policy``: FIFO, LATEST or an :class:`Intake`; say at the call site
        why it is right. ``name`` labels its counters (default: the key); ``remote_only``: not what this session
        publishes itself."""
        intake = FifoIntake(maxsize) if policy == FIFO else LatestIntake() if policy == LATEST else policy
        if not isinstance(intake, Intake):
            raise ValueError(f"subscription policy {policy!r}: FIFO, LATEST or an Intake")
        name = name or key.removeprefix(keys.ROOT + "/")
        self._subs.append(_Subscription(self, key, msg_type, handler, intake, name, remote_only))

    def publisher(self, key: str, block: bool = False, express: bool = False, remote_only: bool = False) -> Publisher:
        """``block=True`` for what must never be dropped (map points, RL transitions); ``express=True`` sends each
        message at once instead of batching it with others (a lock-step loop waits on every message);
        ``remote_only``: never delivered to this session's own subscriptions (nor counted in ``matching``)."""
        p = Publisher(self, key, block, express, remote_only)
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
                    # Block, not zenoh's default Drop for replies: a reply is asked for and has no later sample to
                    # stand in for it (one chunk of a chunked answer dropped under congestion leaves it incomplete)
                    query.reply(reply_key, msg.encode(), congestion_control=zenoh.CongestionControl.BLOCK)
                    self.counters.add("published")
            except SchemaError as e:
                self.reject(str(query.key_expr), "query", str(e))
                query.reply_err(str(e).encode())
            except Exception as e:
                self.counters.add("errors")
                log.exception("queryable %s failed", key)
                query.reply_err(f"{type(e).__name__}: {e}".encode())

        self._queryables.append(self.session.declare_queryable(key, on_query))

    def query(self, selector: str, msg_type: type[Message], timeout: float = 10.0, with_keys: bool = False) -> list:
        """All replies to a query, decoded (with ``with_keys``: (reply key, message) pairs, for a wildcard query);
        bad replies are rejected and counted, an error reply or a failed query is one warning line, not raised."""
        out = []
        try:
            for key, payload in query_replies(self.session, selector, timeout):
                try:
                    msg = msg_type.decode(payload)
                except SchemaError as e:
                    self.reject(key, "query reply", str(e))
                    continue
                out.append((key, msg) if with_keys else msg)
        except Exception as e:  # SchemaError (an error reply) or zenoh's own error: the query failed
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
        now = time.monotonic()
        drops = self.dropped()
        behind = self._overload(now, drops)
        arrivals = [a for a in (s.intake.oldest_arrival() for s in self._subs) if a is not None]
        values = {f"dropped/{name}/{why}": n for (name, why), n in sorted(drops.items())}
        values.update({f"blocked_s/{s.name}": round(s.intake.blocked_s, 1) for s in self._subs
                       if getattr(s.intake, "blocked_s", 0.0) > 0})
        c = self.counters
        with c.lock:
            msg = Health(t=time.time(), seq=self._hb_seq, service=self.service, instance=self.instance,
                         received=c.received, published=c.published, rejected=c.rejected,
                         queue_depth=sum(s.depth() for s in self._subs), uptime_s=now - self.started,
                         last_error=c.last_error, values={"errors": c.errors, **values, **self.values},
                         dropped=sum(drops.values()), oldest_wait_s=max(0.0, now - min(arrivals, default=now)),
                         behind=behind)
        self._hb_seq += 1
        self._hb_pub.put(msg.encode())

    def dropped(self) -> Tally:
        """Every message an intake did not hand on so far, per (subscription name, reason)."""
        out: Tally = Tally()
        for s in self._subs:
            with s.intake.cv:
                out.update({(s.name, why): n for why, n in s.intake.dropped.items()})
        return out

    def _overload(self, now: float, drops: Tally) -> str:
        """``behind`` of the heartbeat (the policy and the amount dropped within the last WARN_EVERY_S; '' when
        nothing was), and the one warning line a window: at the first drop, then at most once a WARN_EVERY_S."""
        normal = {s.name: s.intake.normal for s in self._subs}
        drops = Tally({k: n for k, n in drops.items() if k[1] not in normal.get(k[0], ())})
        self._drops.append((now, drops))
        while now - self._drops[0][0] > WARN_EVERY_S:
            self._drops.popleft()
        window = drops - self._drops[0][1]
        since = drops - self._warned[1]
        if since and now - self._warned[0] >= WARN_EVERY_S:
            log.warning("%s/%s is behind: %s", self.service, self.instance, self._describe(since))
            self._warned = (now, drops)
        return self._describe(window) if window else ""

    def _describe(self, drops: Tally) -> str:
        policy = {s.name: s.intake.policy for s in self._subs}
        names = dict.fromkeys(name for name, _ in drops)
        return "; ".join(f"{name}: {policy.get(name, '?')}: dropped " + ", ".join(
            f"{n} by {why}" for (nm, why), n in sorted(drops.items()) if nm == name) for name in names)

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
