"""The field node's bus wiring: device readers on their own threads → Telemetry and Scan messages.

Published exactly as the sim publishes: ``telemetry`` and ``scan`` of (fleet, drone). Scans wait
while there is no telemetry with a good fix (they could not be placed); those held are counted.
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


def run(cfg: FieldConfig, session=None, ready: threading.Event | None = None, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT/SIGTERM (or ``stop`` is set, for callers running it on a thread)."""
    geo_zero = tuple(cfg.geo_zero)
    emulators = []
    lidar_port, mav_device = cfg.lidar_port, cfg.mavlink
    if cfg.emulate:
        from .emulators import MavlinkEmulator, RPLidarEmulator, circle_trajectory

        faults = dict(corrupt={5, 50, 51, 200}) if cfg.emulate_faults else {}
        mfaults = dict(fix_lost=range(100, 150), foreign={20, 60, 300}) if cfg.emulate_faults else {}
        emulators = [RPLidarEmulator(**faults), MavlinkEmulator(circle_trajectory(geo_zero), count=10**9, **mfaults)]
        lidar_port, mav_device = emulators[0].path, emulators[1].path
        for e in emulators:
            e.start()
    if cfg.emulate_pcap and not cfg.lidar:  # the sensor only: the capture's packets to its own ports on this host
        from .pcap import PcapReplayer

        rp = PcapReplayer(cfg.emulate_pcap).start()
        while not rp.done.wait(0.5) and not (stop is not None and stop.is_set()):
            pass
        rp.close()
        log.info("%s: %d datagrams replayed to 127.0.0.1", cfg.emulate_pcap, rp.sent)
        return 0
    lidar_addr = None
    if cfg.lidar:  # a 3D LiDAR's UDP stream (Velodyne / Ouster): a bad address is one line, not a retry loop
        from .pcap import parse_lidar_address

        try:
            lidar_addr = parse_lidar_address(cfg.lidar, cfg.metadata or None)
        except ValueError as e:
            log.error("%s", e)
            return 2
    ground = cfg.ground_height if cfg.ground_height is not None else geo_zero[2]
    tracker = TelemetryTracker(geo_zero, cfg.sysid, AltitudeZero(ground))
    held = {"scans_held": 0}

    with Node("field", cfg, session=session) as node:
        # telemetry and scans are the sensor stream: a late sample is better than none, so block
        tel_pub = node.publisher(keys.telemetry(cfg.fleet, cfg.drone), block=True)
        scan_pub = node.publisher(keys.scan(cfg.fleet, cfg.drone), block=True)
        live = None
        if cfg.align:  # scans enter the world frame here: the SLAM corrects telemetry before it leaves (live_align)
            from .live_align import LiveAlignment

            live = LiveAlignment(None, tel_pub.put, scan_pub.put,
                                 node.publisher(keys.trajectory(cfg.fleet, cfg.drone), block=True).put)
            tel_pub, scan_pub = live.telemetry_port, live.scan_port
        seq = {"tel": 0, "scan": 0}
        devices: dict = {}
        history: deque = deque(maxlen=512)  # recent MAVLink poses: a 3D LiDAR's rotation is deskewed with them

        blocker, block_lock = TelemetryBlocker(cfg.telemetry_block_s), threading.Lock()

        def put_blocks(blocks) -> None:  # caller holds block_lock: blocks leave in order
            for b in blocks:
                if b is not None:
                    tel_pub.put(Telemetry(t=float(b.times[-1]), seq=seq["tel"], times=b.times, position=b.position,
                                          attitude=b.attitude, velocity=b.velocity, fix=b.fix, geo_zero=geo_zero))
                    seq["tel"] += 1

        def mavlink_loop() -> None:
            conn = connect(mav_device, cfg.mavlink_baud)
            try:
                for s in iter_telemetry(conn, tracker, node.stopping):
                    history.append(s)
                    with block_lock:
                        put_blocks(blocker.add(s))
            finally:
                conn.close()

        def lidar_loop() -> None:
            prev = devices.get("lidar")
            lidar = devices["lidar"] = RPLidar(lidar_port, cfg.lidar_baud, stats=prev.stats if prev else None)
            try:
                log.info("RPLIDAR %s, health %s", lidar.get_info(), lidar.get_health())
                lidar.start_motor(cfg.lidar_pwm)
                for t, angles, dists in lidar.iter_revolutions(cfg.lidar_express, node.stopping):
                    if mav_device and (tracker.stats.accepted == 0 or not tracker.fix_ok):
                        held["scans_held"] += 1  # no placeable pose: the processor could not use it
                        continue
                    pts = revolution_points(angles, dists, cfg.lidar_min_range, cfg.lidar_max_range)
                    with block_lock:  # the telemetry up to the capture goes first: the processor places the scan with it
                        put_blocks([blocker.flush()])
                    scan_pub.put(Scan(t=t, seq=seq["scan"], points=pts, step=seq["scan"],
                                      mount_offset=np.asarray(cfg.mount_offset, float),
                                      mount_rpy=np.asarray(cfg.mount_rpy, float)))
                    seq["scan"] += 1
                lidar.stop()
                lidar.stop_motor()
            finally:
                lidar.close()

        def udp_lidar_loop() -> None:
            from .pcap import UdpReceiver, replayer_for
            from .packets import PacketStream

            stream = devices["udp"] = PacketStream(lidar_addr.kind, cfg.metadata or None, cfg.calibration or None,
                                                   source=cfg.lidar)
            with UdpReceiver(lidar_addr) as rx:
                devices["udp_rx"] = rx
                if cfg.emulate_pcap and "replayer" not in devices:  # once, not again on a reconnect
                    devices["replayer"] = replayer_for(cfg.emulate_pcap, lidar_addr, rx.ports()).start()
                    emulators.append(devices["replayer"])
                for sweep in rx.sweeps(stream, node.stopping):
                    if mav_device and (tracker.stats.accepted == 0 or not tracker.fix_ok):
                        held["scans_held"] += 1  # no placeable pose
                        continue
                    pts = deskew_samples(sweep, list(history), cfg.mount_offset, cfg.mount_rpy)
                    with block_lock:  # the telemetry up to the rotation's end goes first
                        put_blocks([blocker.flush()])
                    scan_pub.put(sweep_scan(sweep, seq["scan"], pts, cfg.mount_offset, cfg.mount_rpy))
                    seq["scan"] += 1

        def guarded(fn):
            """A device that fails (unplugged, not answering) is retried every 2 s; the node stays up."""
            def wrapper() -> None:
                while not node.stopping.is_set():
                    try:
                        fn()
                    except Exception as e:
                        node.counters.add("errors")
                        log.error("%s: %s: %s; retrying in 2 s", fn.__name__, type(e).__name__, e)
                    node.stopping.wait(2.0)
            return wrapper

        threads = []
        for dev, fn in ((mav_device, mavlink_loop), (lidar_port, lidar_loop), (lidar_addr, udp_lidar_loop)):
            if dev:
                th = threading.Thread(target=guarded(fn), name=fn.__name__, daemon=True)
                th.start()
                threads.append(th)
        if not threads:
            log.warning("no --lidar-port and no --mavlink: nothing to publish (try --emulate)")

        def figures() -> None:
            st = tracker.stats
            ls = devices["lidar"].stats if "lidar" in devices else None
            lidar_bad = (ls.bad_frames + ls.bad_checksums) if ls else 0
            node.values.update(lidar_bad_checksums=ls.bad_checksums if ls else 0,
                               lidar_bad_frames=ls.bad_frames if ls else 0,
                               telemetry_accepted=st.accepted, foreign_sysid=st.foreign_sysid, fix_lost=st.fix_lost,
                               positions_held=st.held_no_fix, scans_held=held["scans_held"], scans=seq["scan"],
                               mavlink_bad_data=st.bad_data)
            udp, rx = devices.get("udp"), devices.get("udp_rx")
            if udp is not None:
                node.values.update(lidar_packets=udp.counters["packets_decoded"],
                                   lidar_bad_packets=udp.counters["bad_packets"], gnss_fixes=len(udp.fixes),
                                   lidar_dropped=rx.dropped if rx else 0, lidar_foreign=rx.foreign if rx else 0)
                lidar_bad += udp.counters["bad_packets"]
            # bad input from the devices counts as rejected input of this service (DESIGN §3.3)
            node.counters.rejected = st.foreign_sysid + st.bad_data + lidar_bad

        node.every(0.5, figures, name="figures")
        if live is not None:
            node.every(1.0, lambda: node.values.update(live.figures()), name="slam figures")
        if ready is not None:
            ready.set()
        if stop is not None:
            threading.Thread(target=lambda: (stop.wait(), node.stop()), daemon=True).start()
        node.spin()
        for th in threads:
            th.join(timeout=3.0)
    for e in emulators:
        e.close()
    return 0
