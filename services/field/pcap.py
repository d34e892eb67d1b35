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


def read_datagrams(path: str | Path, stats: PcapStats | None = None, log_errors: bool = True) -> Iterator[Datagram]:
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
    for e in stats.errors if log_errors else ():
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


# ---------------------------------------------------------------- live: the sensor's UDP stream (field --lidar)

@dataclass
class LidarAddress:
    """``velodyne://HOST:PORT[?position=PORT]`` or ``ouster://HOST[:PORT][?imu=PORT]`` parsed: the kind, the
    address to bind, the ports to listen on and (Ouster) the sensor host whose datagrams are kept."""

    kind: str
    bind: str
    ports: dict[str, int]
    sensor_host: str = ""


def parse_lidar_address(url: str, metadata: str | None = None) -> LidarAddress:
    """Velodyne: HOST is the local address to bind (0.0.0.0: every interface), PORT the data port (2368);
    position packets on ``position`` (default 8308, 0: none). Ouster: HOST is the sensor (its datagrams only;
    0.0.0.0 or empty: any sender), PORT the lidar port, ``imu`` the IMU port (defaults: the metadata's
    udp_port_lidar / udp_port_imu, else 7502 / 7503). The sensor must already send to this machine (its
    ``udp_dest``)."""
    from urllib.parse import parse_qs, urlsplit

    u = urlsplit(url)
    q = {k: v[-1] for k, v in parse_qs(u.query).items()}
    try:
        port = u.port
    except ValueError:
        raise ValueError(f"--lidar {url}: bad port") from None
    if u.scheme == "velodyne":
        ports = {"data": port or 2368, "position": int(q.get("position", 8308))}
        return LidarAddress("velodyne", u.hostname or "0.0.0.0", {k: v for k, v in ports.items() if v})
    if u.scheme == "ouster":
        if not metadata:
            raise ValueError(f"--lidar {url}: an Ouster needs --metadata SENSOR.json (its beam angles and packet "
                             f"format)")
        from .ouster import OusterDecoder

        info = OusterDecoder(metadata).info
        ports = {"lidar": port or info.lidar_port, "imu": int(q.get("imu", info.imu_port))}
        host = u.hostname or ""
        return LidarAddress("ouster", "0.0.0.0", {k: v for k, v in ports.items() if v},
                            "" if host in ("", "0.0.0.0") else socket.gethostbyname(host))
    raise ValueError(f"--lidar {url}: expected velodyne://HOST:PORT or ouster://HOST[:PORT]")


def replayer_for(path, addr: LidarAddress, ports: list[int], speed: float = 1.0) -> PcapReplayer:
    """A :class:`PcapReplayer` of a capture onto a live receiver's ports (the capture's standard ports mapped
    onto the receiver's, in order: data/lidar first, then position/IMU)."""
    std = {"data": [2368], "position": [8308], "lidar": [7502], "imu": [7503]}
    port_map = {}
    for (name, _), port in zip(addr.ports.items(), ports):
        for p in std.get(name, []):
            port_map[p] = port
    host = "127.0.0.1" if addr.bind in ("0.0.0.0", "") else addr.bind
    return PcapReplayer(path, host, port_map, speed=speed)


SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: the kernel's count of datagrams dropped on a full buffer


class UdpReceiver:
    """The sensor's datagrams on its ports, in arrival order, stamped with the host clock.

    Queue policy: the socket's receive buffer (``rcvbuf`` bytes, ~2 s of a VLP-16 or an OS-1-128's 1024×10) is
    the bounded queue; when decoding falls behind, the kernel drops the newest datagrams, and their count
    (SO_RXQ_OVFL, Linux) is kept in ``dropped``."""

    def __init__(self, addr: LidarAddress, rcvbuf: int = 1 << 25):
        import selectors

        self.addr = addr
        self.sel = selectors.DefaultSelector()
        self.socks = []
        self.dropped = 0
        self.foreign = 0  # datagrams from another host than the sensor's
        self._ovfl: dict[int, int] = {}
        for name, port in addr.ports.items():
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            except OSError:
                pass
            s.bind((addr.bind, port))
            s.setblocking(False)
            self.sel.register(s, 1, port)
            self.socks.append(s)

    def ports(self) -> list[int]:
        return [s.getsockname()[1] for s in self.socks]

    def receive(self, timeout: float) -> list[tuple[float, int, bytes]]:
        """Every datagram waiting (up to a few hundred), or [] after ``timeout`` s without one."""
        out = []
        for key, _ in self.sel.select(timeout):
            s, port = key.fileobj, key.data
            for _ in range(256):
                try:
                    data, anc, _flags, src = s.recvmsg(65535, 64)
                except BlockingIOError:
                    break
                for level, kind, val in anc:
                    if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(val) >= 4:
                        total = struct.unpack("I", val[:4])[0]
                        self.dropped += max(0, total - self._ovfl.get(port, 0))
                        self._ovfl[port] = total
                if self.addr.sensor_host and src[0] != self.addr.sensor_host:
                    self.foreign += 1
                    continue
                out.append((time.time(), port, data))
        out.sort(key=lambda r: r[0])
        return out

    def sweeps(self, stream, stop: threading.Event, idle_s: float = 0.2, end_s: float = 1.0):
        """Datagrams through a :class:`aerotwin.field.packets.PacketStream`, its sweeps yielded as they
        complete. Waiting packets are decoded after ``idle_s`` without new ones; after ``end_s`` (the sensor
        stopped) the rotation in progress is given out as it is."""
        ports = {v: k for k, v in self.addr.ports.items()}
        std = {"data": 2368, "position": 8308, "lidar": 7502, "imu": 7503}
        if getattr(stream, "ouster", None) is not None:
            std.update(lidar=stream.ouster.info.lidar_port, imu=stream.ouster.info.imu_port)
        quiet_since = None
        while not stop.is_set():
            got = self.receive(idle_s)
            if got:
                quiet_since = None
                for t, port, data in got:
                    # the stream classifies by the sensor's standard ports: map ours onto them
                    yield from stream.add(t, std.get(ports.get(port, ""), port), data)
            elif quiet_since is None:
                quiet_since = time.monotonic()
                yield from stream.decode_pending()
            elif time.monotonic() - quiet_since >= end_s and stream.assembler is not None:
                yield from stream.flush()
                quiet_since = float("inf")  # once per silence

    def close(self) -> None:
        for s in self.socks:
            self.sel.unregister(s)
            s.close()

    def __enter__(self) -> "UdpReceiver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
