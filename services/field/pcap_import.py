"""``aerotwin import pcap``: a Velodyne / Ouster packet capture → our telemetry + scan recording (MCAP).

    aerotwin import pcap IN.pcap OUT.mcap [--metadata SENSOR.json] [--calibration FILE] [--fleet F --drone D]

The sensor is detected from the packets: 1206-byte datagrams with Velodyne's block flag are Velodyne data
(product from the factory byte), 512-byte ones on port 8308 its position packets (NMEA → GNSS track); with
``--metadata`` (the sensor's JSON) datagrams on its lidar / IMU ports are Ouster packets. One Scan per rotation
(:class:`aerotwin.field.sweeps.SweepAssembler`), deskewed with each point's own time and the telemetry, stamped
with the rotation's last point; telemetry blocks as the field adapter sends them (``importers.track_messages``).

Telemetry: with GNSS fixes in the capture, the positions of the fixes (held between and beyond them), the
geographic zero at the first fix; without, the sensor standing at the zero (``--geo-zero``, default the sim's),
so the processor places every rotation. Attitude is unknown from packets alone (zero: the sensor level, facing
east — give ``--mount-rpy`` for its real heading).

Bad input never stops the import: a truncated file, an unknown product or return mode, packets that do not
match the metadata — one line names the file and what was wrong (with how many packets), the rest is imported.

:class:`PacketStream` — datagrams in, sweeps / fixes / IMU samples out — is the same code the live node runs
(``aerotwin field --lidar velodyne://…``), so a replayed capture gives the Scans its import gives.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from .packets import PacketStream
from .sweeps import Sweep, deskew, scan_intensity

log = logging.getLogger(__name__)

def telemetry_for(sweeps: list[Sweep], fixes: list, geo_zero=None):
    """(times, positions, attitudes, velocities, fix quality, geo_zero, what they are) covering every sweep:
    the GNSS fixes' positions held between and beyond them, or the sensor standing at the zero."""
    from aerotwin.core.scenario import SCENARIO

    from .geodesy import geodetic_to_enu

    span = [float(s.t.min()) for s in sweeps if len(s.t)] + [s.t_ref() for s in sweeps if len(s.t)]
    good = [f for f in fixes if f.valid]
    if good:
        f0 = good[0]
        h0 = next((f.height for f in good if f.height is not None), None)
        zero = tuple(geo_zero) if geo_zero else (f0.lat, f0.lon, float(h0) if h0 is not None else 0.0)
        if h0 is None and not geo_zero:
            log.warning("the capture's NMEA ($GPRMC) carries no altitude: the zero's height is 0 m (give --geo-zero "
                        "lat,lon,h for the real one)")
        ft = np.asarray([f.t for f in good])
        fp = geodetic_to_enu([f.lat for f in good], [f.lon for f in good],
                             [f.height if f.height is not None else zero[2] for f in good], zero).reshape(-1, 3)
        t = np.unique(np.concatenate([ft, span]))
        pos = np.stack([np.interp(t, ft, fp[:, k]) for k in range(3)], 1)
        vel = np.zeros_like(pos)
        if len(ft) > 1:
            from .importers import finite_difference_velocity

            vel = finite_difference_velocity(t, pos)
        return t, pos, np.zeros_like(pos), vel, np.ones(len(t), int), zero, "GNSS fixes of the capture (NMEA)"
    zero = tuple(geo_zero) if geo_zero else tuple(SCENARIO.geo_zero)
    t = np.unique(np.asarray(span, float))
    z = np.zeros((len(t), 3))
    return t, z, z.copy(), z.copy(), np.ones(len(t), int), zero, "none: the sensor standing at the zero (no GNSS)"


def sweeps_to_track(sweeps: list[Sweep], fixes: list, geo_zero=None, mount_offset=(0.0, 0.0, 0.0),
                    mount_rpy=(0.0, 0.0, 0.0), min_points: int = 1):
    """Sweeps (deskewed here with the telemetry) and fixes → an ``importers.Track``."""
    from .importers import Track

    sweeps = [s for s in sweeps if len(s.t) >= min_points]
    if not sweeps:
        raise ValueError("no LiDAR rotations decoded")
    t, pos, att, vel, fix, zero, truth = telemetry_for(sweeps, fixes, geo_zero)
    scans = [(s.t_ref(), deskew(s, t, pos, att, mount_offset, mount_rpy)) for s in sweeps]
    return Track(zero, t, pos, att, vel, fix, scans, np.asarray(mount_offset, float), np.asarray(mount_rpy, float),
                 truth, intensity={s.t_ref(): scan_intensity(s) for s in sweeps})


def read_pcap(path, metadata=None, calibration=None, kind: str = "auto", log_errors: bool = True) -> PacketStream:
    """Every datagram of a capture through a :class:`PacketStream`; the stream's ``sweeps`` hold the result."""
    from .pcap import PcapStats, read_datagrams

    stats = PcapStats()
    stream = PacketStream(kind, metadata, calibration, source=str(path), log_errors=log_errors)
    sweeps: list[Sweep] = []
    for g in read_datagrams(path, stats, log_errors):
        sweeps += stream.add(g.t, g.dport, g.payload)
    sweeps += stream.flush()
    stream.sweeps = sweeps
    stream.pcap_stats = stats
    return stream


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="aerotwin import pcap", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", help="the packet capture (pcap or pcapng)")
    p.add_argument("output", help="the MCAP file to write")
    p.add_argument("--metadata", default=None, help="the Ouster sensor's metadata JSON (needed for Ouster packets)")
    p.add_argument("--calibration", default=None, help="Velodyne calibration: ROS/nebula YAML or db.xml (default: "
                   "the product's angles from its manual)")
    p.add_argument("--fleet", default="field", help="fleet of the written keys")
    p.add_argument("--drone", default="d0", help="drone of the written keys")
    p.add_argument("--geo-zero", default="", help="lat,lon,h of the world frame; default: the first GNSS fix, "
                   "else the sim's zero")
    p.add_argument("--mount-offset", default="0,0,0", help="the LiDAR's position in the body frame, m")
    p.add_argument("--mount-rpy", default="0,0,0", help="the LiDAR's roll,pitch,yaw in the body frame, rad")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from .importers import write_track
    from .ouster import OusterError
    from .pcap import PcapError

    try:
        stream = read_pcap(args.input, args.metadata, args.calibration, log_errors=False)  # summed up below
    except (PcapError, OusterError, OSError) as e:
        print(f"error: {e}")
        return 2
    zero = [float(v) for v in args.geo_zero.split(",")] if args.geo_zero else None
    problems = [f"{msg} ({n} packets)" for msg, n in stream.errors.items()] + list(stream.pcap_stats.errors)
    try:
        track = sweeps_to_track(stream.sweeps, stream.fixes, zero, [float(v) for v in args.mount_offset.split(",")],
                                [float(v) for v in args.mount_rpy.split(",")])
    except ValueError as e:
        why = problems[0] if problems else str(e)
        print(f"error: {args.input}: nothing imported: {why.replace(str(args.input) + ': ', '')} ({stream.report()})")
        for p_ in problems[1:]:
            print(f"{args.input}: {p_}" if not p_.startswith(str(args.input)) else p_)
        return 2
    n_tel, n_scan = write_track(track, args.output, args.fleet, args.drone, f"pcap:{Path(args.input).name}")
    for p_ in problems:  # one line per kind of bad input, naming the file; the rest is imported
        print(f"{args.input}: {p_}" if not p_.startswith(str(args.input)) else p_)
    print(f"{args.output}: {n_tel} telemetry + {n_scan} scans from the {stream.sensor} ({stream.report()}), "
          f"{track.t[-1] - track.t[0]:.2f} s, geo zero {track.geo_zero}")
    return 0
