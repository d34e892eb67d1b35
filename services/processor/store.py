"""The crash-safe map store (issue 4, item 6): one append-only, checksummed log per mapping fleet.

File ``{dir}/{fleet}/points.log``: an 8-byte magic, then records

    <u32 payload length> <u32 CRC-32 of the payload> <payload: one msgpack map>

with the payload ``{"drone", "t", "episode", "geo_zero", "points" (N×3 <f4), "origins" (N×3 <f4), "pose"}``
(arrays as bus_schema array maps; ``pose``: the body position and roll-pitch-yaw the scan was placed with, six
floats, absent in logs written before trajectory corrections), or a trajectory correction
``{"drone", "t", "correction": {"times", "position", "attitude"}}`` (a ``Trajectory``'s keyframes: on reading,
the drone's points recorded before it are re-placed by it, as they were when it came). A record is written
with one ``write`` before its points are published, so everything published survives ``kill -9``. With fsync, a
record is also on the disk before its points are published (it survives a power loss): either each append
fsyncs (``append(sync=True)``), or appends only write and one :meth:`MapStore.sync` makes every record written
so far durable at once (group commit: the processor's publishing thread syncs before it publishes what those
records hold, so a 10 Hz scan stream pays one fsync per group, not per scan, and waits for none on its own thread).
On opening, the records are read back in order; the first record that is short (a torn write) or
fails its checksum ends the log: it is logged, the file is truncated there, and writing goes on.

A full disk (ENOSPC, EDQUOT, or EFBIG past a file-size limit) or any other write error is not fatal: the
partly written record is cut off again (the file ends on a record boundary), one error line says so, and
the record waits in memory, in order, with every later one; each :meth:`MapStore.append` first retries the
backlog, and the first that succeeds writes it all and says so in one line. The caller's map keeps serving
every point meanwhile; only a ``kill -9`` during the outage loses what was waiting (``pending_records``).

The processor's two ways to sync live here too: :class:`Outbox` (sync, then publish: nothing published before it
is on the disk) and :class:`SyncTimer` (publish at once, sync every window).
"""

from __future__ import annotations

import errno
import logging
import os
import queue
import struct
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from aerotwin.bus_schema import SchemaError, decode_array, pack, unpack

log = logging.getLogger(__name__)

MAGIC = b"ATMAP01\n"
_HEAD = struct.Struct("<II")
MAX_RECORD = 1 << 30


@dataclass
class Record:
    drone: str
    t: float
    episode: int
    geo_zero: tuple
    points: np.ndarray
    origins: np.ndarray
    pose: tuple | None = None  # (position, attitude) the scan was placed with (None: an older log)
    correction: tuple | None = None  # (times, position, attitude) of a trajectory correction record


def store_path(root: str | os.PathLike, fleet: str) -> Path:
    return Path(root) / fleet / "points.log"


def read_records(path: str | os.PathLike) -> tuple[list[Record], int, int]:
    """Every intact record of a log: (records, bytes of intact log, bytes of torn tail)."""
    path = Path(path)
    if not path.exists():
        return [], 0, 0
    data = path.read_bytes()
    if len(data) < len(MAGIC) or data[: len(MAGIC)] != MAGIC:
        return [], 0, len(data)
    records: list[Record] = []
    off = len(MAGIC)
    while off < len(data):
        if off + _HEAD.size > len(data):
            break
        length, crc = _HEAD.unpack_from(data, off)
        start, end = off + _HEAD.size, off + _HEAD.size + length
        if length > MAX_RECORD or end > len(data):
            break
        payload = data[start:end]
        if zlib.crc32(payload) != crc:
            break
        try:
            records.append(_decode(payload))
        except (SchemaError, KeyError, TypeError, ValueError):
            break
        off = end
    return records, off, len(data) - off


def _decode(payload: bytes) -> Record:
    obj = unpack(payload)
    if "correction" in obj:
        c = obj["correction"]
        times = np.array(decode_array(c["times"], "times"), dtype=np.float64).reshape(-1)
        pos = np.array(decode_array(c["position"], "position"), dtype=np.float64).reshape(-1, 3)
        att = np.array(decode_array(c["attitude"], "attitude"), dtype=np.float64).reshape(-1, 3)
        if not (len(times) == len(pos) == len(att)) or len(times) == 0:
            raise ValueError("a correction's times, positions and attitudes differ in length")
        empty = np.zeros((0, 3), np.float32)
        return Record(drone=str(obj["drone"]), t=float(obj["t"]), episode=0, geo_zero=(0.0, 0.0, 0.0),
                      points=empty, origins=empty, correction=(times, pos, att))
    pts = np.array(decode_array(obj["points"], "points"), dtype=np.float32).reshape(-1, 3)
    org = np.array(decode_array(obj["origins"], "origins"), dtype=np.float32).reshape(-1, 3)
    if pts.shape != org.shape:
        raise ValueError("points and origins differ in shape")
    pose = obj.get("pose")
    if pose is not None:
        pose = (np.asarray(pose[:3], np.float64), np.asarray(pose[3:6], np.float64))
    return Record(drone=str(obj["drone"]), t=float(obj["t"]), episode=int(obj["episode"]),
                  geo_zero=tuple(float(x) for x in obj["geo_zero"]), points=pts, origins=org, pose=pose)


class MapStore:
    """The append-only log of one fleet's accepted points.

    ``pending_records``/``pending_bytes``: records accepted but not yet on disk (a write failed; retried on
    each append); ``write_errors``: failed write attempts; ``full``: the last write failed."""

    def __init__(self, path: str | os.PathLike, fsync: bool = True):
        self.path = Path(path)
        self.fsync = fsync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.recovered, good, torn = read_records(self.path)
        if torn:
            log.warning("store %s: dropped a torn or corrupt tail of %d bytes after %d intact records",
                        self.path, torn, len(self.recovered))
        if good == 0:  # new, or not even the magic survived
            with open(self.path, "wb") as f:
                f.write(MAGIC)
            good = len(MAGIC)
        elif torn:
            os.truncate(self.path, good)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        self._size = good  # bytes of intact log on disk: where a failed write is cut back to
        self._synced = good  # bytes known to be on the disk (fsynced); records after it are in _unsynced
        self._unsynced: list[tuple[int, bytes]] = []  # (end offset, record) written but not yet fsynced
        self._lock = threading.RLock()  # append (the scan thread) against sync (the publishing thread)
        self._closed = False
        self._pending: list[bytes] = []
        self.pending_bytes = 0
        self.write_errors = 0
        self.full = False
        self.records = len(self.recovered)

    def __iter__(self) -> Iterator[Record]:
        return iter(self.recovered)

    @property
    def pending_records(self) -> int:
        return len(self._pending)

    def append(self, drone: str, t: float, episode: int, geo_zero: tuple, points: np.ndarray,
               origins: np.ndarray, sync: bool = True, pose: tuple | None = None) -> bool:
        """Write one scan's accepted points after any backlog; True once the OS has them all (and the disk,
        with fsync and ``sync``; without ``sync`` a later :meth:`sync` puts them there), False when they wait
        in memory because the disk refused them (see the module docstring). ``pose``: (position, attitude)
        the scan was placed with, so that a later trajectory correction can re-place it after a restart."""
        rec = {"drone": drone, "t": float(t), "episode": int(episode), "geo_zero": [float(x) for x in geo_zero],
               "points": np.ascontiguousarray(points, np.float32), "origins": np.ascontiguousarray(origins, np.float32)}
        if pose is not None:
            rec["pose"] = [float(x) for x in np.r_[np.ravel(pose[0]), np.ravel(pose[1])]]
        return self._append(pack(rec), sync)

    def append_correction(self, drone: str, t: float, times: np.ndarray, position: np.ndarray,
                          attitude: np.ndarray, sync: bool = True) -> bool:
        """Write a trajectory correction of ``drone`` (its keyframes), as :meth:`append` writes points."""
        return self._append(pack({"drone": drone, "t": float(t), "correction": {
            "times": np.ascontiguousarray(times, np.float64), "position": np.ascontiguousarray(position, np.float64),
            "attitude": np.ascontiguousarray(attitude, np.float64)}}), sync)

    def _append(self, payload: bytes, sync: bool) -> bool:
        with self._lock:
            self._pending.append(_HEAD.pack(len(payload), zlib.crc32(payload)) + payload)
            self.pending_bytes += len(self._pending[-1])
            self.records += 1
            return self.flush_pending(sync)

    def sync(self) -> bool:
        """Group commit: fsync every record written so far (one fsync for all of them); True when all are on the
        disk. The fsync runs outside the lock, so appends go on meanwhile. A failed fsync is a failed write: the
        log is cut back to the last synced record and the unsynced records wait in memory, first, in order."""
        with self._lock:
            if not self.fsync or not self._unsynced or self._closed:
                return not self._pending
            upto = self._size
        try:
            os.fsync(self._fd)
        except OSError as e:
            with self._lock:
                if self._closed:  # closed meanwhile (close() synced itself); the descriptor is not ours any more
                    return False
                self._cut_back_unsynced()
                self._failed(e)
            return False
        with self._lock:
            self._synced = max(self._synced, upto)
            self._unsynced = [(end, rec) for end, rec in self._unsynced if end > upto]
            return not self._pending

    def _cut_back_unsynced(self) -> None:
        """Put the records written since the last fsync back in front of the backlog and cut the log to it."""
        recs = [rec for _, rec in self._unsynced]
        self._unsynced = []
        self._pending[:0] = recs
        self.pending_bytes += sum(len(r) for r in recs)
        self._size = self._synced
        try:
            os.ftruncate(self._fd, self._size)
        except OSError as e:
            log.error("store %s: cannot cut unsynced records back to %d bytes (%s); the next open drops them",
                      self.path, self._size, e.strerror or e)

    def _failed(self, e: OSError) -> None:
        self.write_errors += 1
        if not self.full:
            kind = "the disk is full" if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) else "a write failed"
            log.error("store %s: %s (%s); %d records (%d bytes) wait in memory and are retried at each append",
                      self.path, kind, e.strerror or e, len(self._pending), self.pending_bytes)
        self.full = True

    def flush_pending(self, sync: bool = True) -> bool:
        """Write the backlog in order; True when nothing is left waiting."""
        written = 0
        try:
            while self._pending:
                rec = self._pending[0]
                self._write(rec, sync)
                self._pending.pop(0)
                self.pending_bytes -= len(rec)
                written += 1
        except OSError as e:
            self._failed(e)
            return False
        if self.full:
            log.info("store %s: writing again: %d waiting records written, %d failed attempts",
                     self.path, written, self.write_errors)
            self.full = False
        return True

    def _write(self, rec: bytes, sync: bool = True) -> None:
        """One record, whole or not at all: a short or failed write (or fsync) is cut back to the last record."""
        try:
            if os.fstat(self._fd).st_size != self._size:  # an earlier failed write could not be cut back
                os.ftruncate(self._fd, self._size)
            view, done = memoryview(rec), 0
            while done < len(rec):
                done += os.write(self._fd, view[done:])
            if self.fsync and sync:
                os.fsync(self._fd)
        except OSError:
            try:
                os.ftruncate(self._fd, self._size)  # shrinking needs no space; the log ends on a record again
            except OSError as e:
                log.error("store %s: cannot cut a failed write back to %d bytes (%s); the next open drops it",
                          self.path, self._size, e.strerror or e)
            raise
        self._size += len(rec)
        if self.fsync and sync:
            self._synced, self._unsynced = self._size, []  # this fsync covered every record before it too
        elif self.fsync:
            self._unsynced.append((self._size, rec))

    def close(self) -> None:
        with self._lock:
            if self._pending:
                self.flush_pending()
        self.sync()
        if self._pending:
            log.error("store %s: closing with %d records (%d bytes) never written: the disk stayed full",
                      self.path, len(self._pending), self.pending_bytes)
        with self._lock:
            self._closed = True
            try:
                os.close(self._fd)
            except OSError:
                pass


class Outbox:
    """Group commit before publishing (``--fsync-window-s 0``): items (fleet, map points publisher, points, step
    publisher, step) queue up while the disk syncs; each round syncs the stores of the fleets in it once
    (``sync(fleet)``), then publishes every item in arrival order, so nothing is published before it is on the
    disk. Bounded: a scan thread that gets ``maxsize`` items ahead of the disk waits (back-pressure)."""

    def __init__(self, sync: Callable[[str], bool], maxsize: int = 256):
        self.sync = sync
        self.stopping = threading.Event()
        self.q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.thread = threading.Thread(target=self._run, name="outbox", daemon=True)
        self.thread.start()

    def put(self, item: tuple) -> None:
        self.q.put(item)

    def _take_all(self, timeout: float) -> list[tuple]:
        try:
            items = [self.q.get(timeout=timeout)]
        except queue.Empty:
            return []
        while True:
            try:
                items.append(self.q.get_nowait())
            except queue.Empty:
                return items

    def _run(self) -> None:
        while not self.stopping.is_set():
            items = self._take_all(0.2)
            if items:
                self.publish(items)

    def publish(self, items: list[tuple]) -> None:
        for fleet in dict.fromkeys(it[0] for it in items):
            self.sync(fleet)  # a disk that refuses: the records wait in memory; the points go out anyway
        for _, points_pub, mp, step_pub, step in items:
            try:
                if mp is not None:
                    points_pub.put(mp)
                if step is not None:
                    step_pub.put(step)
            except Exception:  # a closed session at shutdown
                log.exception("publishing a stored fleet's points failed")

    def close(self) -> None:
        """Publish what is still queued (the node is closing)."""
        self.stopping.set()
        self.thread.join(timeout=5.0)
        items = self._take_all(0.0)
        if items:
            self.publish(items)


class SyncTimer:
    """Group commit after publishing (``--fsync-window-s W`` > 0): every ``window_s`` seconds, ``sync(fleet)`` for
    each of ``stored()`` (the fleets with a store), on a thread of its own: scans go on while the disk syncs."""

    def __init__(self, stored: Callable[[], list[str]], sync: Callable[[str], bool], window_s: float,
                 stopping: threading.Event):
        self.stored, self.sync, self.window_s, self.stopping = stored, sync, window_s, stopping
        self.thread = threading.Thread(target=self._run, name="fsync", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stopping.wait(self.window_s):
            for fleet in self.stored():
                self.sync(fleet)
