"""Recording and replay of bus topics in MCAP (readable by Foxglove and the ``mcap`` tools).

A recording holds our raw msgpack payloads, one MCAP channel per key expression, message encoding
``msgpack`` (schema-less: every payload names its own kind and version, docs/design.md §3.2). A
message's log time is when it was seen on the bus (recording) or its capture time (importers);
replay republishes with those gaps, divided by ``--speed``.

``--speed 0`` (as fast as possible) paces itself on the processor that places the scans (:class:`PlacementPacer`),
so a replay never outruns it into its mapping overload policy (which drops a drone's oldest waiting scans to keep a
live map current): at most ``--pace-ahead-s`` of the processor's measured placing rate (2 to ``--pace-window``
scans) of each drone is sent and not yet placed. A scan counts as placed when the fleet's map points of that drone
reach its time, or when a heartbeat of the processor serving the fleet shows its queue empty (a scan that added no
point). With no processor serving the fleet (no heartbeat naming it in ``fleets_served``) it is not paced.

    aerotwin record OUT.mcap [--keys KEY ...] [--duration S]
    aerotwin replay IN.mcap [--speed X] [--from-s S] [--to-s S] [--fleet F] [--drone D]
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from aerotwin.bus_schema import Scan, SchemaError, keys
from aerotwin.common.config import ServiceConfig, option

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "msgpack"
PROFILE = "aerotwin"


class McapRecorder:
    """Append bus payloads to an MCAP file; one channel per key; thread-safe."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None):
        from mcap.writer import CompressionType, Writer

        self._f = open(path, "wb")
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="aerotwin")
        if metadata:
            self._w.add_metadata("aerotwin", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._lock = threading.Lock()
        self.count = 0

    def add(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        with self._lock:
            ch = self._channels.get(key)
            if ch is None:
                ch = self._channels[key] = self._w.register_channel(key, MESSAGE_ENCODING, 0, {"bus": "zenoh"})
                self._seq[key] = 0
            self._w.add_message(ch, int(log_time_ns), bytes(payload),
                                int(publish_time_ns if publish_time_ns is not None else log_time_ns), self._seq[key])
            self._seq[key] += 1
            self.count += 1

    def add_typed(self, topic: str, schema: tuple[str, str, str, bytes], payload: bytes, log_time_ns: int) -> None:
        """A message of another encoding on its own channel: ``schema`` is (name, schema encoding, message
        encoding, schema data), e.g. a Foxglove well-known schema (aerotwin.field.foxglove_mcap)."""
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                sid = self._schemas.get(schema[0])
                if sid is None:
                    sid = self._schemas[schema[0]] = self._w.register_schema(schema[0], schema[1], schema[3])
                ch = self._channels[topic] = self._w.register_channel(topic, schema[2], sid)
                self._seq[topic] = 0
            self._w.add_message(ch, int(log_time_ns), bytes(payload), int(log_time_ns), self._seq[topic])
            self._seq[topic] += 1
            self.count += 1

    def close(self) -> None:
        with self._lock:
            self._w.finish()
            self._f.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_recording(path: str | Path, from_s: float | None = None, to_s: float | None = None,
                   topics: list[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(key, log_time_ns, payload) in log-time order; ``from_s``/``to_s`` are seconds after the
    recording's first message (so a recording can be replayed in parts, as separate sessions)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        start_ns = recording_span(path)[0]
        lo = None if from_s is None else start_ns + int(from_s * 1e9)
        hi = None if to_s is None else start_ns + int(to_s * 1e9)
        for _schema, channel, msg in reader.iter_messages(topics=topics, starting_at=lo, ending_before=hi):
            if channel.message_encoding != MESSAGE_ENCODING:
                continue
            yield channel.topic, msg.log_time, msg.data


def recording_span(path: str | Path) -> tuple[int, int, int]:
    """(first log time ns, last log time ns, message count)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    return stats.message_start_time, stats.message_end_time, stats.message_count


def remap_key(key: str, fleet: str | None = None, drone: str | None = None) -> str:
    """Move a recorded drone key to another fleet and/or drone name (a replay as a new session)."""
    if not fleet and not drone:
        return key
    try:
        f, d, topic = keys.parse_drone_key(key)
    except keys.KeyError_:
        try:
            f2, _ = keys.parse_fleet_key(key)
        except keys.KeyError_:  # health and other keys stay as recorded
            return key
        return key.replace(f"{keys.ROOT}/{f2}/", f"{keys.ROOT}/{fleet or f2}/", 1)
    return getattr(keys, topic)(fleet or f, drone or d)


class Pacer:
    """Sleep so that recorded log times are reproduced at ``speed`` (0 = as fast as possible)."""

    def __init__(self, speed: float, stop: threading.Event | None = None):
        self.speed, self.stop = float(speed), stop or threading.Event()
        self._t0_wall: float | None = None
        self._t0_log = 0

    def wait(self, log_time_ns: int) -> bool:
        if self._t0_wall is None:
            self._t0_wall, self._t0_log = time.monotonic(), log_time_ns
        if self.speed <= 0:
            return not self.stop.is_set()
        due = self._t0_wall + (log_time_ns - self._t0_log) * 1e-9 / self.speed
        delay = due - time.monotonic()
        if delay > 0:
            return not self.stop.wait(delay)
        return not self.stop.is_set()


class PlacementPacer:
    """``--speed 0``: hold each drone's next scan while the processor serving its fleet has ``window`` of its
    scans not yet placed; see the module docstring. ``wait`` runs on the replay thread, the rest on the node's
    subscription threads."""

    STALE_S = 3.0  # a processor heartbeat older than this: that processor is gone (three missed 1 Hz beats)
    HB_MARGIN_S = 0.2  # a heartbeat with an empty queue acknowledges the scans sent this long before it

    def __init__(self, node, stop: threading.Event, ahead_s: float, max_window: int):
        self.node, self.stop, self.ahead_s, self.max_window = node, stop, float(ahead_s), max(2, int(max_window))
        self.cv = threading.Condition()
        self.sent: dict[tuple[str, str], deque] = {}  # (fleet, drone) -> (scan t, wall time sent), oldest first
        self.placed: dict[tuple[str, str], deque] = {}  # (fleet, drone) -> monotonic times of its recent placements
        self.serving: dict[str, float] = {}  # fleet -> monotonic time of the last heartbeat of a processor serving it
        self.fleets: set[str] = set()
        self.waited_s = 0.0
        self.paced = 0

    def _watch(self, fleet: str) -> None:
        from aerotwin.bus_schema import Health, MapPoints
        from aerotwin.common.runtime import FIFO, LATEST

        if not self.fleets:
            self.node.subscribe(keys.health("processor", "*"), Health, self._on_health, policy=LATEST, name="pace_hb")
        self.fleets.add(fleet)
        self.node.subscribe(keys.map_points(fleet), MapPoints, self._on_points, policy=FIFO, maxsize=1024,
                            name=f"pace_{fleet}")

    def _on_points(self, msg, key: str) -> None:
        if msg.replace or not msg.drone:
            return
        lane = (keys.parse_fleet_key(key)[0], msg.drone)
        with self.cv:
            q = self.sent.get(lane)
            while q and q[0][0] <= msg.t:
                q.popleft()
                self.placed.setdefault(lane, deque(maxlen=64)).append(time.monotonic())
            self.cv.notify_all()

    def _on_health(self, msg, key: str) -> None:
        fleets = set(str(msg.values.get("fleets_served", "")).split(",")) & self.fleets
        if not fleets:
            return
        with self.cv:
            for f in fleets:
                self.serving[f] = time.monotonic()
                if msg.queue_depth == 0:  # everything it had was taken: what was sent well before is placed
                    for lane, q in self.sent.items():
                        while lane[0] == f and q and q[0][1] < msg.t - self.HB_MARGIN_S:
                            q.popleft()
            self.cv.notify_all()

    def window(self, lane: tuple[str, str]) -> int:
        """Scans of a drone that may be unplaced: ``ahead_s`` of its measured placing rate, 2 to max_window."""
        times = self.placed.get(lane)
        if not times or len(times) < 2 or times[-1] <= times[0]:
            return 2
        rate = (len(times) - 1) / (times[-1] - times[0])
        return int(min(self.max_window, max(2, self.ahead_s * rate)))

    def wait(self, fleet: str, drone: str, scan_t: float) -> bool:
        """Before sending a scan of ``fleet``/``drone`` taken at ``scan_t``; False when stopped."""
        if fleet not in self.fleets:
            self._watch(fleet)
            deadline = time.monotonic() + 2.0 * self.STALE_S / 3  # two heartbeat periods to hear of a processor
            with self.cv:
                while fleet not in self.serving and time.monotonic() < deadline and not self.stop.is_set():
                    self.cv.wait(0.05)
            if fleet not in self.serving:
                log.info("replay: no processor serves fleet %s: its scans are not paced", fleet)
        lane = (fleet, drone)
        t0 = time.monotonic()
        with self.cv:
            q = self.sent.setdefault(lane, deque())
            while (len(q) >= self.window(lane) and time.monotonic() - self.serving.get(fleet, -1e9) < self.STALE_S
                   and not self.stop.is_set()):
                self.cv.wait(0.05)
            q.append((float(scan_t), time.time()))
        dt = time.monotonic() - t0
        if dt > 0.001:
            self.waited_s += dt
            self.paced += 1
        return not self.stop.is_set()


# ---------------------------------------------------------------- CLI entry points

@dataclass
class RecordConfig(ServiceConfig):
    """aerotwin record: write bus topics to an MCAP file until stopped (or --duration)."""

    SERVICE = "record"
    out: str = option("recording.mcap", "output MCAP file", positional=True)
    keys: list[str] = option([keys.ALL_TELEMETRY, keys.ALL_SCANS],
                             "key expressions to record; default the sensor stream (what replay feeds a processor)")
    duration: float = option(0.0, "stop after this many seconds (0: until SIGINT/SIGTERM)")
    foxglove: bool = option(False, "also write the topics in Foxglove's well-known schemas (map tiles, meshes, TF, "
                                   "trajectories, scans, logs: aerotwin.field.foxglove_mcap); replay reads only "
                                   "the msgpack channels")


@dataclass
class ReplayConfig(ServiceConfig):
    """aerotwin replay: republish an MCAP recording with its recorded timing."""

    SERVICE = "replay"
    recording: str = option("recording.mcap", "input MCAP file", positional=True)
    speed: float = option(1.0, "time scale: 2 = twice as fast; 0 = as fast as the processor places the scans (paced "
                               "on it: see --pace-ahead-s) and the bus takes the rest (congestion Block)")
    pace_ahead_s: float = option(1.0, "with --speed 0: each drone's scans sent ahead of the processor, in seconds of "
                                      "its measured placing rate: half its --max-scan-age-s default, so none waits "
                                      "long enough to be dropped")
    pace_window: int = option(16, "with --speed 0: scans of a drone sent and not yet placed at most (half the "
                                  "processor's --max-scans-per-drone default)")
    from_s: float | None = option(None, "start this many seconds into the recording")
    to_s: float | None = option(None, "stop this many seconds into the recording")
    fleet: str = option("", "republish into this fleet instead of the recorded one")
    drone: str = option("", "republish as this drone instead of the recorded one (a second session)")
    topics: list[str] = option([], "only these recorded keys (exact channel names); default all")
    info: bool = option(False, "print the recording's channels, span and message count, and exit")
    align: bool = option(False, "correct each drone's poses by the field SLAM as they stream (aerotwin.field.live_align)")
    align_positions: str = option("auto", "with --align: the recorded positions are 'gnss' fixes or 'odometry' (wheels, "
                                  "VIO); auto: odometry when the recording's metadata says its poses are odometry")


def record_main(argv: list[str] | None = None) -> int:
    from aerotwin.common.runtime import FIFO, Node, setup_logging

    cfg = RecordConfig.from_args(argv)
    setup_logging(cfg.log_level)
    rec = McapRecorder(cfg.out)
    tap = rec
    if cfg.foxglove:
        from aerotwin.formats.foxglove import FoxgloveTap

        tap = FoxgloveTap(rec)
    with Node("record", cfg) as node:
        for k in cfg.keys:
            # never drop: a recording with holes replays as a different flight
            node.subscribe(k, None, lambda payload, key: tap.add(key, payload, time.time_ns()), policy=FIFO, maxsize=4096)
        node.every(1.0, lambda: node.values.update(recorded=rec.count), name="figures")
        node.on_close(rec.close)
        if tap is not rec:
            node.on_close(tap.close)  # closers run last first: the Foxglove tiles are written before the file ends
        log.info("recording %s to %s", ", ".join(cfg.keys), cfg.out)
        node.spin(cfg.duration if cfg.duration > 0 else None)
    log.info("%d messages written to %s", rec.count, cfg.out)
    return 0


def replay(cfg: ReplayConfig, node) -> int:
    """Republish ``cfg.recording`` through ``node``; returns the number of messages sent."""
    pubs: dict[str, object] = {}
    pacer = Pacer(cfg.speed, node.stopping)
    placement = PlacementPacer(node, node.stopping, cfg.pace_ahead_s, cfg.pace_window) if cfg.speed <= 0 else None
    sent = 0
    aligned = None
    if getattr(cfg, "align", False):
        from .live_align import ReplayAlignment

        aligned = ReplayAlignment(node, positions=cfg.align_positions, recording=cfg.recording)
    for key, t_ns, payload in read_recording(cfg.recording, cfg.from_s, cfg.to_s, cfg.topics or None):
        if not pacer.wait(t_ns):
            break
        out_key = remap_key(key, cfg.fleet or None, cfg.drone or None)
        if placement is not None and out_key.endswith("/scan"):
            fleet, drone, _ = keys.parse_drone_key(out_key)
            try:
                scan_t = Scan.decode(payload).t
            except SchemaError:  # sent as recorded: the processor counts it as bad input
                scan_t = float("inf")
            if not placement.wait(fleet, drone, scan_t):
                break
        if aligned is not None and aligned.put(out_key, payload):  # a drone's telemetry or scan: through the SLAM
            sent += 1
            continue
        pub = pubs.get(out_key)
        if pub is None:
            pub = pubs[out_key] = node.publisher(out_key, block=True)  # replay is lossless: wait for the bus
        pub.put(payload)
        sent += 1
    if aligned is not None:
        aligned.close()
    if placement is not None and placement.paced:
        log.info("replay paced on the processor: %d scans held, %.1f s in all", placement.paced, placement.waited_s)
    return sent


def replay_main(argv: list[str] | None = None) -> int:
    from aerotwin.common.runtime import Node, setup_logging

    cfg = ReplayConfig.from_args(argv)
    setup_logging(cfg.log_level)
    if cfg.info:
        from mcap.reader import make_reader

        first, last, n = recording_span(cfg.recording)
        with open(cfg.recording, "rb") as f:
            summary = make_reader(f).get_summary()
        print(f"{cfg.recording}: {n} messages over {(last - first) * 1e-9:.3f} s")
        for cid, ch in sorted(summary.channels.items()):
            print(f"  {ch.topic}  ({ch.message_encoding}): {summary.statistics.channel_message_counts.get(cid, 0)}")
        return 0
    with Node("replay", cfg) as node:
        time.sleep(0.5)  # let the router propagate our declarations before the first put
        n = replay(cfg, node)
        node.heartbeat()
        log.info("replayed %d messages from %s", n, cfg.recording)
    return 0
