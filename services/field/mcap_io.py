"""Recording and replay of bus topics in MCAP (readable by Foxglove and the ``mcap`` tools).

A recording holds our raw msgpack payloads, one MCAP channel per key expression, message encoding
``msgpack`` (schema-less: every payload names its own kind and version, docs/design.md §3.2). A
message's log time is when it was seen on the bus (recording) or its capture time (importers);
replay republishes with those gaps, divided by ``--speed``.

    aerotwin record OUT.mcap [--keys KEY ...] [--duration S]
    aerotwin replay IN.mcap [--speed X] [--from-s S] [--to-s S] [--fleet F] [--drone D]
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from aerotwin.bus_schema import keys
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
    speed: float = option(1.0, "time scale: 2 = twice as fast; 0 = as fast as the bus takes it (congestion Block)")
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
    sent = 0
    aligned = None
    if getattr(cfg, "align", False):
        from .live_align import ReplayAlignment

        aligned = ReplayAlignment(node, positions=cfg.align_positions, recording=cfg.recording)
    for key, t_ns, payload in read_recording(cfg.recording, cfg.from_s, cfg.to_s, cfg.topics or None):
        if not pacer.wait(t_ns):
            break
        out_key = remap_key(key, cfg.fleet or None, cfg.drone or None)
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
