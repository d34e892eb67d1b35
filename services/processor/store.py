"""The crash-safe map store (issue 4, item 6): one append-only, checksummed log per mapping fleet.

File ``{dir}/{fleet}/points.log``: an 8-byte magic, then records

    <u32 payload length> <u32 CRC-32 of the payload> <payload: one msgpack map>

with the payload ``{"drone", "t", "episode", "geo_zero", "points" (N×3 <f4), "origins" (N×3 <f4)}``
(arrays as bus_schema array maps). A record is written with one ``write`` and flushed (and
fsynced when asked) before its points are published, so everything published survives ``kill -9``.
On opening, the records are read back in order; the first record that is short (a torn write) or
fails its checksum ends the log: it is logged, the file is truncated there, and writing goes on.
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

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
    pts = np.array(decode_array(obj["points"], "points"), dtype=np.float32).reshape(-1, 3)
    org = np.array(decode_array(obj["origins"], "origins"), dtype=np.float32).reshape(-1, 3)
    if pts.shape != org.shape:
        raise ValueError("points and origins differ in shape")
    return Record(drone=str(obj["drone"]), t=float(obj["t"]), episode=int(obj["episode"]),
                  geo_zero=tuple(float(x) for x in obj["geo_zero"]), points=pts, origins=org)


class MapStore:
    """The append-only log of one fleet's accepted points."""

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
        elif torn:
            os.truncate(self.path, good)
        self._f = open(self.path, "ab")
        self.records = len(self.recovered)

    def __iter__(self) -> Iterator[Record]:
        return iter(self.recovered)

    def append(self, drone: str, t: float, episode: int, geo_zero: tuple, points: np.ndarray,
               origins: np.ndarray) -> None:
        """Write one scan's accepted points; returns once the OS has them (and the disk, with fsync)."""
        payload = pack({"drone": drone, "t": float(t), "episode": int(episode), "geo_zero": [float(x) for x in geo_zero],
                        "points": np.ascontiguousarray(points, np.float32),
                        "origins": np.ascontiguousarray(origins, np.float32)})
        self._f.write(_HEAD.pack(len(payload), zlib.crc32(payload)) + payload)
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())
        self.records += 1

    def close(self) -> None:
        try:
            self._f.close()
        except OSError:
            pass
