"""Packet captures: the UDP datagrams inside a pcap / pcapng file, and their replay over UDP.

Our own reader of the two documented file formats (no libpcap, no dpkt):

* classic libpcap (``0xA1B2C3D4`` µs or ``0xA1B23C4D`` ns timestamps, either byte order): a 24-byte file
  header (link type at byte 20), then records of a 16-byte header (seconds, sub-seconds, captured and original
  length) and the captured bytes;
* pcapng (``0x0A0D0D0A`` section header): interface description blocks give each interface's link type and
  timestamp resolution (``if_tsresol``), enhanced/simple packet blocks carry the frames.

Link layers: Ethernet (1, with 802.1Q VLAN tags), Linux cooked SLL (113) and SLL2 (276), BSD loopback (0)
and raw IP (101, 228). Network: IPv4 (with fragment reassembly: an Ouster legacy lidar packet is 12,608 bytes,
eight Ethernet frames) and IPv6; only UDP is kept. A truncated file or record ends the reading with one error
line naming the file; what was read before it is kept (``PcapStats``).
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Datagram:
    """One UDP datagram of a capture: capture time (s, epoch), addresses, ports, payload."""

    t: float
    src: str
    dst: str
    sport: int
    dport: int
    payload: bytes


@dataclass
class PcapStats:
    frames: int = 0
    datagrams: int = 0
    not_udp: int = 0  # frames of other protocols (ARP, TCP, ...)
    fragments_dropped: int = 0  # IPv4 fragments whose datagram never completed
    truncated: int = 0  # a record cut short (snap length or end of file)
    errors: list[str] = field(default_factory=list)


class PcapError(ValueError):
    """A file that is not a capture we can read."""


LINK_NULL, LINK_ETHERNET, LINK_RAW, LINK_SLL, LINK_IPV4, LINK_SLL2 = 0, 1, 101, 113, 228, 276


def _network_payload(link: int, frame: bytes) -> tuple[int, bytes] | None:
    """(ethertype, network-layer bytes) of one link-layer frame; None for what is not IP."""
    if link == LINK_ETHERNET:
        if len(frame) < 14:
            return None
        etype, off = struct.unpack_from(">H", frame, 12)[0], 14
        while etype in (0x8100, 0x88A8) and len(frame) >= off + 4:  # VLAN tags
            etype, off = struct.unpack_from(">H", frame, off + 2)[0], off + 4
        return etype, frame[off:]
    if link == LINK_SLL:
        return (struct.unpack_from(">H", frame, 14)[0], frame[16:]) if len(frame) >= 16 else None
    if link == LINK_SLL2:
        return (struct.unpack_from(">H", frame, 0)[0], frame[20:]) if len(frame) >= 20 else None
    if link == LINK_NULL:
        if len(frame) < 4:
            return None
        fam = struct.unpack_from("<I", frame, 0)[0]
        if fam > 0xFFFF:
            fam = struct.unpack_from(">I", frame, 0)[0]
        return (0x0800 if fam == 2 else 0x86DD), frame[4:]
    if link in (LINK_RAW, LINK_IPV4):
        if not frame:
            return None
        return (0x0800 if frame[0] >> 4 == 4 else 0x86DD), frame
    return None


class _Reassembler:
    """IPv4 fragments → whole datagrams (keyed by source, destination, protocol, identification)."""

    def __init__(self, max_pending: int = 64):
        self.pending: dict[tuple, dict[int, bytes]] = {}
        self.last: dict[tuple, int] = {}
        self.max_pending = max_pending
        self.dropped = 0

    def add(self, key: tuple, offset: int, more: bool, data: bytes) -> bytes | None:
        parts = self.pending.setdefault(key, {})
        parts[offset] = data
        if not more:
            self.last[key] = offset + len(data)
        total = self.last.get(key)
        if total is not None and sum(len(p) for p in parts.values()) >= total:
            buf, pos = bytearray(), 0
            for off in sorted(parts):
                if off != pos:
                    break
                buf += parts[off]
                pos += len(parts[off])
            del self.pending[key], self.last[key]
            if pos == total:
                return bytes(buf)
            self.dropped += 1
            return None
        if len(self.pending) > self.max_pending:  # the oldest incomplete datagram is given up
            old = next(iter(self.pending))
            self.pending.pop(old)
            self.last.pop(old, None)
            self.dropped += 1
        return None


def _udp(etype: int, net: bytes, reasm: _Reassembler) -> tuple[str, str, int, int, bytes] | None:
    if etype == 0x0800 and len(net) >= 20:
        ihl = (net[0] & 0x0F) * 4
        total, ident, frag, proto = struct.unpack_from(">HHHxB", net, 2)
        if proto != 17:
            return None
        src, dst = socket.inet_ntoa(net[12:16]), socket.inet_ntoa(net[16:20])
        body = net[ihl:total] if total >= ihl else net[ihl:]
        more, offset = bool(frag & 0x2000), (frag & 0x1FFF) * 8
        if more or offset:
            body = reasm.add((src, dst, proto, ident), offset, more, body)
            if body is None:
                return None
    elif etype == 0x86DD and len(net) >= 40:
        if net[6] != 17:
            return None
        src, dst = socket.inet_ntop(socket.AF_INET6, net[8:24]), socket.inet_ntop(socket.AF_INET6, net[24:40])
        body = net[40:]
    else:
        return None
    if len(body) < 8:
        return None
    sport, dport, ulen = struct.unpack_from(">HHH", body, 0)
    return src, dst, sport, dport, body[8:ulen] if ulen >= 8 else body[8:]


def _classic_records(f, path, stats: PcapStats, head: bytes) -> Iterator[tuple[int, float, bytes]]:
    magic = struct.unpack("<I", head[:4])[0]
    endian = "<" if magic in (0xA1B2C3D4, 0xA1B23C4D) else ">"
    magic = struct.unpack(endian + "I", head[:4])[0]
    scale = 1e-9 if magic == 0xA1B23C4D else 1e-6
    link = struct.unpack_from(endian + "I", head, 20)[0] & 0x0FFFFFFF
    while True:
        rh = f.read(16)
        if not rh:
            return
        if len(rh) < 16:
            stats.truncated += 1
            stats.errors.append(f"{path}: truncated record header after {stats.frames} frames")
            return
        sec, sub, incl, orig = struct.unpack(endian + "IIII", rh)
        if incl > 0x4000000:
            stats.errors.append(f"{path}: record {stats.frames} claims {incl} bytes: file corrupt")
            return
        data = f.read(incl)
        if len(data) < incl:
            stats.truncated += 1
            stats.errors.append(f"{path}: truncated record {stats.frames} ({len(data)} of {incl} bytes)")
            return
        if incl < orig:
            stats.truncated += 1
        yield link, sec + sub * scale, data


def _pcapng_records(f, path, stats: PcapStats, head: bytes) -> Iterator[tuple[int, float, bytes]]:
    endian, ifaces = "<", []
    buf = head
    while True:
        if len(buf) < 8:
            buf += f.read(8 - len(buf))
            if not buf:
                return
            if len(buf) < 8:
                stats.truncated += 1
                stats.errors.append(f"{path}: truncated pcapng block header after {stats.frames} frames")
                return
        btype = struct.unpack_from(endian + "I", buf, 0)[0]
        if btype == 0x0A0D0D0A:
            bom = f.read(4) if len(buf) == 8 else buf[8:12]
            endian = "<" if bom == b"\x4d\x3c\x2b\x1a" else ">"
            blen = struct.unpack_from(endian + "I", buf, 4)[0]
            rest = f.read(blen - 12)
            ifaces = []
        else:
            blen = struct.unpack_from(endian + "I", buf, 4)[0]
            if blen < 12 or blen > 0x4000000:
                stats.errors.append(f"{path}: pcapng block of {blen} bytes: file corrupt")
                return
            rest = f.read(blen - 8)
        if len(rest) < blen - 12 or (btype != 0x0A0D0D0A and len(rest) < blen - 8):
            stats.truncated += 1
            stats.errors.append(f"{path}: truncated pcapng block after {stats.frames} frames")
            return
        body = rest[:-4] if btype != 0x0A0D0D0A else rest[4:-4]
        buf = b""
        if btype == 1:  # interface description: link type, options (if_tsresol = 9)
            link = struct.unpack_from(endian + "H", body, 0)[0]
            res, pos = 1e-6, 8
            while pos + 4 <= len(body):
                code, ln = struct.unpack_from(endian + "HH", body, pos)
                if code == 0:
                    break
                if code == 9 and ln >= 1:
                    v = body[pos + 4]
                    res = 2.0 ** -(v & 0x7F) if v & 0x80 else 10.0 ** -v
                pos += 4 + ((ln + 3) & ~3)
            ifaces.append((link, res))
        elif btype == 6:  # enhanced packet
            iface, hi, lo, cap = struct.unpack_from(endian + "IIII", body, 0)
            if iface >= len(ifaces):
                stats.errors.append(f"{path}: packet of an undeclared interface {iface}")
                continue
            link, res = ifaces[iface]
            yield link, ((hi << 32) | lo) * res, body[20:20 + cap]
        elif btype == 3 and ifaces:  # simple packet: no time
            yield ifaces[0][0], 0.0, body[4:]


def read_datagrams(path: str | Path, stats: PcapStats | None = None) -> Iterator[Datagram]:
    """The UDP datagrams of a pcap or pcapng file, in file order (IPv4 fragments reassembled).

    Raises :class:`PcapError` for a file that is no capture; a truncated one yields what it holds and records
    one error line in ``stats.errors`` (also logged)."""
    stats = stats if stats is not None else PcapStats()
    reasm = _Reassembler()
    with open(path, "rb") as f:
        head = f.read(24)
        if len(head) < 8:
            raise PcapError(f"{path}: {len(head)} bytes: not a pcap file")
        m = head[:4]
        if m in (b"\xd4\xc3\xb2\xa1", b"\xa1\xb2\xc3\xd4", b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d"):
            if len(head) < 24:
                raise PcapError(f"{path}: truncated pcap file header")
            records = _classic_records(f, path, stats, head)
        elif m == b"\x0a\x0d\x0d\x0a":
            f.seek(0)
            records = _pcapng_records(f, path, stats, f.read(8))
        else:
            raise PcapError(f"{path}: magic {m.hex()} is neither pcap nor pcapng")
        for link, t, frame in records:
            stats.frames += 1
            net = _network_payload(link, frame)
            u = _udp(*net, reasm) if net else None
            if u is None:
                stats.not_udp += 1
                continue
            stats.datagrams += 1
            yield Datagram(t, *u)
    stats.fragments_dropped = reasm.dropped + len(reasm.pending)
    for e in stats.errors:
        log.error("%s", e)


# ---------------------------------------------------------------- replay (aerotwin field --emulate-pcap)

class PcapReplayer:
    """Sends a capture's UDP payloads to ``host`` (each to its recorded destination port, or to
    ``port_map[port]``) at the recorded rate, on a thread: the sensor as the live path hears it.
    ``loops`` repeats the capture; ``speed`` scales the rate (2.0: twice as fast)."""

    def __init__(self, path: str | Path, host: str = "127.0.0.1", port_map: dict[int, int] | None = None,
                 speed: float = 1.0, loops: int = 1, start_delay: float = 0.0):
        self.path, self.host, self.port_map = Path(path), host, dict(port_map or {})
        self.speed, self.loops, self.start_delay = speed, loops, start_delay
        self.sent = 0
        self.done = threading.Event()
        self._stop = threading.Event()
        self._th: threading.Thread | None = None

    def start(self) -> "PcapReplayer":
        self._th = threading.Thread(target=self._run, name="pcap replay", daemon=True)
        self._th.start()
        return self

    def _run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
        try:
            if self._stop.wait(self.start_delay):
                return
            grams = list(read_datagrams(self.path))
            for _ in range(self.loops):
                t0_rec, t0 = (grams[0].t if grams else 0.0), time.monotonic()
                for g in grams:
                    due = t0 + (g.t - t0_rec) / self.speed
                    delay = due - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        return
                    sock.sendto(g.payload, (self.host, self.port_map.get(g.dport, g.dport)))
                    self.sent += 1
        finally:
            sock.close()
            self.done.set()

    def close(self) -> None:
        self._stop.set()
        if self._th is not None:
            self._th.join(timeout=2.0)
