"""One LiDAR's UDP payloads (and its GPS / IMU) in arrival order → sweeps, GNSS fixes, IMU samples.

:class:`PacketStream` is the one path from packets to sweeps: the live node (``aerotwin field --lidar
velodyne://…``) feeds it datagrams from its socket, ``aerotwin import pcap`` (``pcap_import``) the datagrams of a
capture, so a replayed capture gives the Scans its import gives. It writes no recording and uses no bus.
"""

from __future__ import annotations

import logging
from collections import Counter


from .sweeps import Sweep, SweepAssembler

log = logging.getLogger(__name__)

BATCH = 32  # packets decoded together (the decode is vectorised over them; results do not depend on it)


class PacketStream:
    """UDP payloads of one LiDAR (and its GPS / IMU) in arrival order → sweeps, GNSS fixes, IMU samples.

    ``kind``: "auto" (Velodyne by its packets; Ouster when ``metadata`` is given), "velodyne" or "ouster".
    Bad packets are dropped and counted; each distinct reason is kept once in ``errors`` with its count."""

    def __init__(self, kind: str = "auto", metadata=None, calibration=None, source: str = "", batch: int = BATCH,
                 log_errors: bool = True):
        from .ouster import OusterDecoder
        from .velodyne import VelodyneDecoder

        self.kind, self.source, self.batch, self.log_errors = kind, source, batch, log_errors
        self.velodyne = VelodyneDecoder(calibration) if kind in ("auto", "velodyne") else None
        self.ouster = OusterDecoder(metadata) if metadata is not None and kind in ("auto", "ouster") else None
        self.assembler: SweepAssembler | None = None
        self.sensor = ""
        self._pending: list[bytes] = []
        self._pending_t: list[float] = []
        self._pending_kind = ""
        self.fixes: list = []
        self.imu: list = []
        self._kinds: dict[tuple, str] = {}  # (port, size, first bytes) → what the datagram is
        self.counters = Counter()
        self.errors: Counter = Counter()

    def _error(self, msg: str) -> None:
        if msg not in self.errors and self.log_errors:
            log.error("%s: %s", self.source or "packets", msg)
        self.errors[msg] += 1
        self.counters["bad_packets"] += 1

    def _classify(self, dport: int, payload: bytes) -> str:
        from .ouster import IMU_BYTES
        from .velodyne import PACKET_BYTES, POSITION_BYTES, POSITION_PORT

        if self.ouster is not None:
            info = self.ouster.info
            if dport == info.lidar_port or (dport != info.imu_port and len(payload) == info.packet_bytes):
                return "ouster"
            if dport == info.imu_port or len(payload) == IMU_BYTES:
                return "ouster_imu"
        if self.velodyne is not None:
            if len(payload) == PACKET_BYTES or (len(payload) > 2 and payload[:2] == b"\xff\xee"):
                return "velodyne"
            if len(payload) == POSITION_BYTES or dport == POSITION_PORT:
                return "velodyne_position"
        if self.ouster is None and dport in (7502, 7503):
            return "ouster_no_metadata"
        return "other"

    def add(self, t_host: float, dport: int, payload: bytes) -> list[Sweep]:
        key = (dport, len(payload), payload[:2])
        kind = self._kinds.get(key)
        if kind is None:
            kind = self._kinds[key] = self._classify(dport, payload)
        self.counters[kind] += 1
        out: list[Sweep] = []
        if kind in ("velodyne", "ouster"):
            if self._pending_kind and kind != self._pending_kind:
                self._error(f"{kind} packets among {self._pending_kind} ones: one LiDAR per stream, ignored")
                return out
            self._pending_kind = kind
            self._pending.append(payload)
            self._pending_t.append(t_host)
            if len(self._pending) >= self.batch:
                out = self.decode_pending()
        elif kind == "velodyne_position":
            from .velodyne import parse_position_packet

            fix = parse_position_packet(payload)
            if fix is None:
                self.counters["position_no_fix"] += 1
            elif not self.fixes or fix.t != self.fixes[-1].t:  # the receiver repeats a sentence until the next
                self.fixes.append(fix)
        elif kind == "ouster_imu":
            try:
                self.imu.append(self.ouster.decode_imu(payload, t_host))
            except ValueError as e:
                self._error(str(e))
        elif kind == "ouster_no_metadata":
            self._error("packets on Ouster's ports 7502/7503 but no --metadata SENSOR.json: not decoded")
        return out

    def decode_pending(self) -> list[Sweep]:
        if not self._pending:
            return []
        payloads, times = self._pending, self._pending_t
        self._pending, self._pending_t = [], []
        errs: list[str] = []
        if self._pending_kind == "velodyne":
            pts = self.velodyne.decode_each(payloads, times, errs)
            product = self.velodyne.product
        else:
            pts = self.ouster.decode_each(payloads, times, errs)
            product = self.ouster.product
        for e in errs:
            self._error(e)
        self.counters["packets_decoded"] += pts.packets
        if self.assembler is None:
            if not product:
                return []
            self.sensor = product
            self.assembler = SweepAssembler(product)
        return self.assembler.add(pts)

    def flush(self) -> list[Sweep]:
        out = self.decode_pending()
        if self.assembler is not None:
            out += self.assembler.flush()
        return out

    def report(self) -> str:
        c = self.counters
        parts = [f"{c['packets_decoded']} {self.sensor or 'LiDAR'} packets decoded"]
        for k, what in (("velodyne_position", "position packets"), ("ouster_imu", "IMU packets"),
                        ("bad_packets", "bad packets"), ("other", "other datagrams")):
            if c[k]:
                parts.append(f"{c[k]} {what}")
        if self.fixes:
            parts.append(f"{len(self.fixes)} GNSS fixes")
        return ", ".join(parts)
