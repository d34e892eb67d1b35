"""The field node's bus wiring: device readers on their own threads → Telemetry and Scan messages.

Published exactly as the sim publishes: ``telemetry`` and ``scan`` of (fleet, drone). Scans wait
while there is no telemetry with a good fix (they could not be placed); those held are counted.
A device that fails (unplugged, not answering) is retried every 2 s; the node stays up.
"""

from __future__ import annotations

import logging
import threading
from collections import deque

import numpy as np

from aerotwin.bus_schema import Scan, Telemetry, keys
from aerotwin.common.runtime import Node

from .config import FieldConfig
from .geodesy import AltitudeZero
from .mavlink import TelemetryBlocker, TelemetryTracker, connect, iter_telemetry
from .rplidar import RPLidar, revolution_points
from .sweeps import deskew_samples, sweep_scan

log = logging.getLogger(__name__)

RETRY_S = 2.0  # a failed device is opened again after this long: a replugged USB device is back within a second


class FieldNode:
    """One drone's devices on the bus: a thread per device (MAVLink, RPLIDAR, a 3D LiDAR's UDP stream), the
    telemetry in blocks ahead of each scan it places, and the devices' faults counted in the heartbeat."""

    def __init__(self, node: Node, cfg: FieldConfig, lidar_port: str, mav_device: str, lidar_addr=None):
        self.node, self.cfg = node, cfg
        self.lidar_port, self.mav_device, self.lidar_addr = lidar_port, mav_device, lidar_addr
        self.geo_zero = tuple(cfg.geo_zero)
        ground = cfg.ground_height if cfg.ground_height is not None else self.geo_zero[2]
        self.tracker = TelemetryTracker(self.geo_zero, cfg.sysid, AltitudeZero(ground))
        self.history: deque = deque(maxlen=512)  # recent MAVLink poses: a 3D LiDAR's rotation is deskewed with them
        self.blocker, self.block_lock = TelemetryBlocker(cfg.telemetry_block_s), threading.Lock()
        self.tel_seq = self.scan_seq = self.scans_held = 0
        self.rplidar: RPLidar | None = None  # the open devices, for their counters
        self.udp_stream = self.udp_rx = self.replayer = None
        # telemetry and scans are the sensor stream: a late sample is better than none, so block
        self.tel_pub = node.publisher(keys.telemetry(cfg.fleet, cfg.drone), block=True)
        self.scan_pub = node.publisher(keys.scan(cfg.fleet, cfg.drone), block=True)
        self.live = None
        if cfg.align:  # scans enter the world frame here: the SLAM corrects telemetry before it leaves (live_align)
            from .live_align import LiveAlignment

            self.live = LiveAlignment(None, self.tel_pub.put, self.scan_pub.put,
                                      node.publisher(keys.trajectory(cfg.fleet, cfg.drone), block=True).put)
            self.tel_pub, self.scan_pub = self.live.telemetry_port, self.live.scan_port
        self.threads = [self._start(loop) for dev, loop in ((mav_device, self.mavlink_loop),
                                                            (lidar_port, self.lidar_loop),
                                                            (lidar_addr, self.udp_lidar_loop)) if dev]
        if not self.threads:
            log.warning("no --lidar-port and no --mavlink: nothing to publish (try --emulate)")
        node.every(0.5, self.figures, name="figures")
        if self.live is not None:
            node.every(1.0, lambda: node.values.update(self.live.figures()), name="slam figures")

    def _start(self, loop) -> threading.Thread:
        th = threading.Thread(target=self._guarded, args=(loop,), name=loop.__name__, daemon=True)
        th.start()
        return th

    def _guarded(self, loop) -> None:
        """Run a device loop until the node stops, opening the device again after a failure."""
        while not self.node.stopping.is_set():
            try:
                loop()
            except Exception as e:
                self.node.counters.add("errors")
                log.error("%s: %s: %s; retrying in %.0f s", loop.__name__, type(e).__name__, e, RETRY_S)
            self.node.stopping.wait(RETRY_S)

    # -- publishing
    def _put_blocks(self, blocks) -> None:
        """Telemetry blocks out in order; the caller holds ``block_lock``."""
        for b in blocks:
            if b is not None:
                self.tel_pub.put(Telemetry(t=float(b.times[-1]), seq=self.tel_seq, times=b.times, position=b.position,
                                           attitude=b.attitude, velocity=b.velocity, fix=b.fix,
                                           geo_zero=self.geo_zero))
                self.tel_seq += 1

    def _unplaceable(self) -> bool:
        """With a flight controller but no pose with a good fix, a scan could not be placed: held and counted."""
        if self.mav_device and (self.tracker.stats.accepted == 0 or not self.tracker.fix_ok):
            self.scans_held += 1
            return True
        return False

    def _put_scan(self, scan: Scan) -> None:
        with self.block_lock:  # the telemetry up to the capture goes first: the processor places the scan with it
            self._put_blocks([self.blocker.flush()])
        self.scan_pub.put(scan)
        self.scan_seq += 1

    # -- device loops (each on its own thread)
    def mavlink_loop(self) -> None:
        conn = connect(self.mav_device, self.cfg.mavlink_baud)
        try:
            for s in iter_telemetry(conn, self.tracker, self.node.stopping):
                self.history.append(s)
                with self.block_lock:
                    self._put_blocks(self.blocker.add(s))
        finally:
            conn.close()

    def lidar_loop(self) -> None:
        cfg, prev = self.cfg, self.rplidar
        lidar = self.rplidar = RPLidar(self.lidar_port, cfg.lidar_baud, stats=prev.stats if prev else None)
        mount_offset, mount_rpy = np.asarray(cfg.mount_offset, float), np.asarray(cfg.mount_rpy, float)
        try:
            log.info("RPLIDAR %s, health %s", lidar.get_info(), lidar.get_health())
            lidar.start_motor(cfg.lidar_pwm)
            for t, angles, dists in lidar.iter_revolutions(cfg.lidar_express, self.node.stopping):
                if self._unplaceable():
                    continue
                pts = revolution_points(angles, dists, cfg.lidar_min_range, cfg.lidar_max_range)
                self._put_scan(Scan(t=t, seq=self.scan_seq, points=pts, step=self.scan_seq,
                                    mount_offset=mount_offset, mount_rpy=mount_rpy))
            lidar.stop()
            lidar.stop_motor()
        finally:
            lidar.close()

    def udp_lidar_loop(self) -> None:
        from .packets import PacketStream
        from .pcap import UdpReceiver, replayer_for

        cfg = self.cfg
        self.udp_stream = PacketStream(self.lidar_addr.kind, cfg.metadata or None, cfg.calibration or None,
                                       source=cfg.lidar)
        with UdpReceiver(self.lidar_addr) as rx:
            self.udp_rx = rx
            if cfg.emulate_pcap and self.replayer is None:  # once, not again on a reconnect
                self.replayer = replayer_for(cfg.emulate_pcap, self.lidar_addr, rx.ports()).start()
            for sweep in rx.sweeps(self.udp_stream, self.node.stopping):
                if self._unplaceable():
                    continue
                pts = deskew_samples(sweep, list(self.history), cfg.mount_offset, cfg.mount_rpy)
                self._put_scan(sweep_scan(sweep, self.scan_seq, pts, cfg.mount_offset, cfg.mount_rpy))

    # -- heartbeat
    def figures(self) -> None:
        st, ls, node = self.tracker.stats, (self.rplidar.stats if self.rplidar else None), self.node
        lidar_bad = (ls.bad_frames + ls.bad_checksums) if ls else 0
        node.values.update(lidar_bad_checksums=ls.bad_checksums if ls else 0,
                           lidar_bad_frames=ls.bad_frames if ls else 0,
                           telemetry_accepted=st.accepted, foreign_sysid=st.foreign_sysid, fix_lost=st.fix_lost,
                           positions_held=st.held_no_fix, scans_held=self.scans_held, scans=self.scan_seq,
                           mavlink_bad_data=st.bad_data)
        udp, rx = self.udp_stream, self.udp_rx
        if udp is not None:
            node.values.update(lidar_packets=udp.counters["packets_decoded"],
                               lidar_bad_packets=udp.counters["bad_packets"], gnss_fixes=len(udp.fixes),
                               lidar_dropped=rx.dropped if rx else 0, lidar_foreign=rx.foreign if rx else 0)
            lidar_bad += udp.counters["bad_packets"]
        # bad input from the devices counts as rejected input of this service (docs/design.md §3.3)
        node.counters.rejected = st.foreign_sysid + st.bad_data + lidar_bad

    def close(self) -> None:
        for th in self.threads:
            th.join(timeout=3.0)
        if self.replayer is not None:
            self.replayer.close()


def start_emulators(cfg: FieldConfig) -> list:
    """``--emulate``: an RPLIDAR and a flight controller on pseudo-terminals (``--emulate-faults``: with bad input)."""
    from .emulators import MavlinkEmulator, RPLidarEmulator, circle_trajectory

    faults = dict(corrupt={5, 50, 51, 200}) if cfg.emulate_faults else {}
    mfaults = dict(fix_lost=range(100, 150), foreign={20, 60, 300}) if cfg.emulate_faults else {}
    emulators = [RPLidarEmulator(**faults), MavlinkEmulator(circle_trajectory(tuple(cfg.geo_zero)), count=10**9,
                                                            **mfaults)]
    for e in emulators:
        e.start()
    return emulators


def replay_to_own_ports(cfg: FieldConfig, stop: threading.Event | None) -> int:
    """``--emulate-pcap`` without ``--lidar``: the sensor only, the capture's packets to its own ports on this host."""
    from .pcap import PcapReplayer

    rp = PcapReplayer(cfg.emulate_pcap).start()
    while not rp.done.wait(0.5) and not (stop is not None and stop.is_set()):
        pass
    rp.close()
    log.info("%s: %d datagrams replayed to 127.0.0.1", cfg.emulate_pcap, rp.sent)
    return 0


def run(cfg: FieldConfig, session=None, ready: threading.Event | None = None, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT/SIGTERM (or ``stop`` is set, for callers running it on a thread)."""
    if cfg.emulate_pcap and not cfg.lidar:
        return replay_to_own_ports(cfg, stop)
    lidar_addr = None
    if cfg.lidar:  # a 3D LiDAR's UDP stream (Velodyne / Ouster): a bad address is one line, not a retry loop
        from .pcap import parse_lidar_address

        try:
            lidar_addr = parse_lidar_address(cfg.lidar, cfg.metadata or None)
        except ValueError as e:
            log.error("%s", e)
            return 2
    emulators = start_emulators(cfg) if cfg.emulate else []
    lidar_port, mav_device = (emulators[0].path, emulators[1].path) if emulators else (cfg.lidar_port, cfg.mavlink)
    try:
        with Node("field", cfg, session=session) as node:
            field = FieldNode(node, cfg, lidar_port, mav_device, lidar_addr)
            if ready is not None:
                ready.set()
            if stop is not None:
                threading.Thread(target=lambda: (stop.wait(), node.stop()), daemon=True).start()
            node.spin()
            field.close()
    finally:
        for e in emulators:
            e.close()
    return 0
