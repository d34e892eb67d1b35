"""Importers of real recorded data into our telemetry + scan stream, written as MCAP recordings.

    aerotwin import clf INTEL.clf.bz2 OUT.mcap          # CARMEN log: FLASER/RLASER/ROBOTLASER/RAWLASER + ODOM
    aerotwin import kitti-oxts DRIVE_DIR OUT.mcap       # KITTI raw OXTS packets (GNSS/INS), telemetry only
    aerotwin import boreas SEQUENCE_DIR OUT.mcap        # Boreas applanix/lidar_poses.csv, telemetry only
    aerotwin import av2 LOG_DIR OUT.mcap                # Argoverse 2 sweeps + city_SE3_egovehicle poses
    aerotwin import pcap IN.pcap OUT.mcap               # Velodyne / Ouster packet captures (aerotwin.field.pcap_import)
    aerotwin import rosbag IN OUT.mcap --points TOPIC   # ROS 1 / ROS 2 bags, ROS MCAP (aerotwin.field.rosbag_import)

Each writes Telemetry (position/attitude/velocity in local ENU around ``--geo-zero``) and, where
the data has points, Scan (points in the sensor frame, the mount in the body frame), published on
``aerotwin/{fleet}/drone/{drone}/...`` with their capture times as MCAP log times, so
``aerotwin replay`` plays them with the recorded timing. Telemetry is written as blocks (schema
version 2: arrays over the samples of ≤ 0.05 s, as the field adapter sends them) and always carries a
sample at each scan's capture time, in the block just before the scan, so the processor can place
every scan.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from aerotwin.bus_schema import Scan, Telemetry, keys

from .geodesy import (geodetic_to_enu, quaternion_to_rotation, rotation_zyx, rpy_from_rotation,
                      utm_grid_rotation, utm_to_geodetic)

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- the neutral form

@dataclass
class Track:
    """A recorded flight in our frames: poses (telemetry) and scans, both time-sorted."""

    geo_zero: tuple
    t: np.ndarray  # (K,) s
    position: np.ndarray  # (K, 3) ENU m
    attitude: np.ndarray  # (K, 3) roll, pitch, yaw rad
    velocity: np.ndarray  # (K, 3) ENU m/s
    fix: np.ndarray  # (K,) NMEA GGA quality
    scans: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (t, (N, 3) float32 sensor frame)
    mount_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mount_rpy: np.ndarray = field(default_factory=lambda: np.zeros(3))
    truth: str = ""  # what the poses are (for the metadata)
    intensity: dict = field(default_factory=dict)  # scan time -> (N,) float32 0..1, where the sensor gives one


def finite_difference_velocity(t: np.ndarray, p: np.ndarray, half_window: float = 0.25) -> np.ndarray:
    """Velocity as the central difference over ±``half_window`` s (interpolated positions): logged
    poses come with jittery stamps (two Intel ODOM lines 0.6 ms apart), where neighbour differences
    would give absurd speeds."""
    if len(t) < 2:
        return np.zeros_like(p)
    lo = np.clip(t - half_window, t[0], t[-1])
    hi = np.clip(t + half_window, t[0], t[-1])
    span = np.maximum(hi - lo, 1e-9)
    dp = np.stack([np.interp(hi, t, p[:, k]) - np.interp(lo, t, p[:, k]) for k in range(p.shape[1])], 1)
    return dp / span[:, None]


def strictly_increasing(t: np.ndarray) -> np.ndarray:
    """Indices of the samples kept so that time strictly increases (the first of equal times)."""
    order = np.argsort(t, kind="stable")
    ts = t[order]
    keep = np.ones(len(ts), bool)
    keep[1:] = np.diff(ts) > 0
    return order[keep]


def split_track(track: Track, t_split: float) -> tuple[Track, Track]:
    """The part up to ``t_split`` and the part after it: two sessions from one recording."""
    from dataclasses import replace

    a = track.t <= t_split

    def part(m, scans):
        return replace(track, t=track.t[m], position=track.position[m], attitude=track.attitude[m],
                       velocity=track.velocity[m], fix=track.fix[m], scans=scans)

    return (part(a, [s for s in track.scans if s[0] <= t_split]), part(~a, [s for s in track.scans if s[0] > t_split]))


def write_tracks(tracks: list[Track], out: str | Path, fleet: str, drone: str, source: str = "") -> None:
    """Several tracks (sessions, in time order) into one recording."""
    from .mcap_io import McapRecorder

    with McapRecorder(out, {"source": source, "sessions": str(len(tracks))}) as rec:
        for tr in tracks:
            for key, ns, payload in track_messages(tr, fleet, drone):
                rec.add(key, payload, ns)


# ---------------------------------------------------------------- CARMEN (clf)

def read_clf(path: str | Path, max_range: float = 40.0, height: float = 0.0, first: int = 0,
             count: int | None = None, geo_zero=(35.0456, -85.3097, 210.0)) -> Track:
    """CARMEN log (every laser message: ``FLASER``/``RLASER``, ``ROBOTLASER1/2``, ``RAWLASER1-4`` with ``ODOM``,
    the ``PARAM`` laser offsets; :mod:`aerotwin.field.carmen`). Ranges ≥ ``max_range`` are the sensor's
    no-return value (81.83 in the Intel log); the world z is ``height``; ``first``/``count`` select scans (by
    index) and the poses within their time span."""
    from .carmen import read_carmen

    c = read_carmen(path, max_range, height, first, count)
    return Track(tuple(geo_zero), c.t, c.position, c.attitude, finite_difference_velocity(c.t, c.position),
                 np.ones(len(c.t), int), c.scans, mount_offset=c.mount_offset, mount_rpy=c.mount_rpy,
                 truth=f"wheel odometry (raw, not SLAM-corrected; CARMEN {c.kinds})")


# ---------------------------------------------------------------- KITTI OXTS

def read_kitti_oxts(drive_dir: str | Path, geo_zero=None) -> Track:
    """KITTI raw ``oxts/data/*.txt`` (30 values: lat lon alt roll pitch yaw vn ve vf vl vu …) with
    ``oxts/timestamps.txt``. KITTI's angles are already ours: roll left side up, pitch front down
    (a rotation about y = left), yaw from east counter-clockwise, applied Z·Y·X. The zero defaults to
    the first packet."""
    from datetime import datetime, timezone

    root = Path(drive_dir)
    oxts = next(root.rglob("oxts"))
    stamps = [ln.strip() for ln in (oxts / "timestamps.txt").read_text().splitlines() if ln.strip()]
    files = sorted((oxts / "data").glob("*.txt"))
    rows, times = [], []
    for fpath in files:
        i = int(fpath.stem)
        v = np.asarray(fpath.read_text().split(), float)
        rows.append(v)
        s = stamps[i]
        base, frac = s.split(".") if "." in s else (s, "0")
        dt = datetime.strptime(base, "%Y-%m-%d %H:%M:%S").replace(tzinfo=timezone.utc)
        times.append(dt.timestamp() + float("0." + frac))
    V = np.asarray(rows)
    zero = tuple(geo_zero) if geo_zero else (float(V[0, 0]), float(V[0, 1]), float(V[0, 2]))
    pos = geodetic_to_enu(V[:, 0], V[:, 1], V[:, 2], zero).reshape(-1, 3)
    vel = np.stack([V[:, 7], V[:, 6], V[:, 10]], 1)  # ve, vn, vu
    # posmode (index 27): 0 no GPS, 1 GPS, 2 DGPS/SBAS, 4 RTK fixed, 5 RTK float... as OXTS's gps_mode
    fix = np.where(V[:, 27] >= 4, 4, np.where(V[:, 27] >= 1, 1, 0)).astype(int)
    return Track(zero, np.asarray(times), pos, V[:, 3:6].copy(), vel, fix, truth="OXTS RT3003 GNSS/INS")


# ---------------------------------------------------------------- Boreas

# Boreas' Applanix frame is x right, y forward, z up; our body is x forward, y left, z up.
R_APPLANIX_BODY = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def boreas_attitude(roll, pitch, heading, R_applanix_lidar, grid_rotation=0.0) -> np.ndarray:
    """Boreas ``lidar_poses.csv`` roll/pitch/heading (rad) → our roll, pitch, yaw of the vehicle body.

    The file holds the pose of the LiDAR frame. Its convention is not stated in the file; we fixed
    it against the recorded motion itself (the oracle: a car moves along its forward axis):
    R_grid_lidar = Rz(−heading)·Ry(pitch)·Rx(roll) puts the vehicle's forward axis (Applanix y,
    through ``T_applanix_lidar``) within 1° (median) of the recorded velocity over 7,500 moving
    samples, and its vertical component correlates with the road grade; the other sign and order
    candidates do not (``tests/test_field_importers.py``)."""
    rpy = np.stack([np.asarray(roll, float), np.asarray(pitch, float),
                    np.asarray(grid_rotation, float) - np.asarray(heading, float)], -1)
    R_al = np.asarray(R_applanix_lidar, float)
    return rpy_from_rotation(rotation_zyx(rpy) @ R_al.T @ R_APPLANIX_BODY)


def read_boreas(seq_dir: str | Path, geo_zero=None, zone: int = 17) -> Track:
    """Boreas ``applanix/lidar_poses.csv`` (UTM zone 17N easting/northing, altitude, ENU velocity,
    roll/pitch/heading of the LiDAR), velocities along the grid axes: post-processed GNSS/INS poses,
    one per LiDAR scan; telemetry only (the demo sequence's scans are empty placeholders). The
    telemetry is the LiDAR's position with the vehicle's attitude. The zero defaults to the first pose."""
    path = Path(seq_dir) / "applanix" / "lidar_poses.csv"
    D = np.loadtxt(path, delimiter=",", skiprows=1)
    R_al = np.loadtxt(Path(seq_dir) / "calib" / "T_applanix_lidar.txt")[:3, :3]
    t = D[:, 0] * 1e-6
    lat, lon = utm_to_geodetic(D[:, 1], D[:, 2], zone)
    zero = tuple(geo_zero) if geo_zero else (float(lat[0]), float(lon[0]), float(D[0, 3]))
    pos = geodetic_to_enu(lat, lon, D[:, 3], zero).reshape(-1, 3)
    grid = utm_grid_rotation(D[:, 1], D[:, 2], zone, zero)
    att = boreas_attitude(D[:, 7], D[:, 8], D[:, 9], R_al, grid)
    c, s = np.cos(grid), np.sin(grid)
    vel = np.stack([c * D[:, 4] - s * D[:, 5], s * D[:, 4] + c * D[:, 5], D[:, 6]], 1)  # grid axes → ENU
    idx = strictly_increasing(t)
    return Track(zero, t[idx], pos[idx], att[idx], vel[idx], np.full(len(idx), 4), truth="Applanix POS LV, post-processed")


# ---------------------------------------------------------------- Argoverse 2

AV2_CITY_ORIGINS = {"PIT": (40.44177902989321, -80.01294377242584)}  # per av2's geometry/utm.py


def read_av2(log_dir: str | Path, city: str = "PIT", geo_zero=None, max_range: float = 100.0) -> Track:
    """Argoverse 2 log: ``city_SE3_egovehicle.feather`` (ego → city poses, ~200 Hz) and
    ``sensors/lidar/*.feather`` sweeps (points in the ego frame; named by their timestamp, ns). City
    coordinates are metres added to the city origin's UTM easting/northing (av2's geometry/utm.py);
    we go city → UTM → WGS84 → local ENU. Scans are given in the ego (body) frame, so the mount is
    the identity. Needs pyarrow to read Feather."""
    try:
        import pyarrow.feather as feather
    except ImportError as e:  # optional: only this importer needs it
        raise RuntimeError("aerotwin import av2 needs pyarrow (pip install pyarrow)") from e
    from .geodesy import geodetic_to_utm, utm_zone_of

    root = Path(log_dir)
    poses = feather.read_table(root / "city_SE3_egovehicle.feather").to_pydict()
    t_ns = np.asarray(poses["timestamp_ns"], np.int64)
    q = np.stack([poses[k] for k in ("qw", "qx", "qy", "qz")], 1).astype(float)
    city_xyz = np.stack([poses[k] for k in ("tx_m", "ty_m", "tz_m")], 1).astype(float)
    lat0, lon0 = AV2_CITY_ORIGINS[city]
    zone = utm_zone_of(lon0)
    e0, n0 = geodetic_to_utm(lat0, lon0, zone)
    lat, lon = utm_to_geodetic(e0 + city_xyz[:, 0], n0 + city_xyz[:, 1], zone)
    zero = tuple(geo_zero) if geo_zero else (float(lat[0]), float(lon[0]), float(city_xyz[0, 2]))
    pos = geodetic_to_enu(lat, lon, city_xyz[:, 2], zero).reshape(-1, 3)
    grid = utm_grid_rotation(e0 + city_xyz[:, 0], n0 + city_xyz[:, 1], zone, zero)
    att = rpy_from_rotation(rotation_zyx(np.stack([np.zeros_like(grid)] * 2 + [grid], 1)) @ quaternion_to_rotation(q))
    att[:, 2] = np.unwrap(att[:, 2])
    t = t_ns * 1e-9
    scans = []
    for f in sorted((root / "sensors" / "lidar").glob("*.feather")):
        sw = feather.read_table(f).to_pydict()
        pts = np.stack([sw["x"], sw["y"], sw["z"]], 1).astype(np.float32)
        pts = pts[np.linalg.norm(pts, axis=1) < max_range]
        scans.append((int(f.stem) * 1e-9, pts))
    idx = strictly_increasing(t)
    return Track(zero, t[idx], pos[idx], att[idx], finite_difference_velocity(t[idx], pos[idx]),
                 np.ones(len(idx), int), scans, truth="Argo AI vehicle localisation")


# ---------------------------------------------------------------- Track → messages → MCAP

def track_messages(track: Track, fleet: str, drone: str, block_s: float = 0.05) -> Iterator[tuple[str, int, bytes]]:
    """(key, log_time_ns, payload) in time order: telemetry blocks of up to ``block_s`` of samples (as the field
    adapter sends them), with a sample interpolated at each scan's time (unless one exists there); the block
    holding it is written just before the scan. A block's log time is its newest sample's."""
    from .mavlink import TelemetryBlocker, TelemetrySample

    tel_key, scan_key = keys.telemetry(fleet, drone), keys.scan(fleet, drone)
    events: list[tuple[float, int, int]] = [(float(t), 0, i) for i, t in enumerate(track.t)]
    have = set(track.t.tolist())
    extra = []
    for j, (ts, _) in enumerate(track.scans):
        if track.t[0] <= ts <= track.t[-1]:
            if ts not in have:
                extra.append(ts)
            events.append((ts, 2, j))
    extra = np.asarray(sorted(set(extra)))
    ex_pos = np.stack([np.interp(extra, track.t, track.position[:, k]) for k in range(3)], 1) if len(extra) else None
    ex_att = np.stack([np.interp(extra, track.t, track.attitude[:, k]) for k in range(3)], 1) if len(extra) else None
    ex_vel = np.stack([np.interp(extra, track.t, track.velocity[:, k]) for k in range(3)], 1) if len(extra) else None
    events += [(float(t), 1, i) for i, t in enumerate(extra)]
    events.sort()
    blocker = TelemetryBlocker(block_s)
    seq = {"tel": 0, "scan": 0}

    def blocks(bs):
        for b in bs:
            if b is not None:
                msg = Telemetry(t=float(b.times[-1]), seq=seq["tel"], times=b.times, position=b.position,
                                attitude=b.attitude, velocity=b.velocity, fix=b.fix, geo_zero=track.geo_zero)
                seq["tel"] += 1
                yield tel_key, int(round(float(b.times[-1]) * 1e9)), msg.encode()

    for t, kind, i in events:
        if kind == 0:
            yield from blocks(blocker.add(TelemetrySample(t, track.position[i], track.attitude[i], track.velocity[i],
                                                          int(track.fix[i]))))
        elif kind == 1:
            yield from blocks(blocker.add(TelemetrySample(t, ex_pos[i], ex_att[i], ex_vel[i], 1)))
        else:
            yield from blocks([blocker.flush()])  # the pose at its capture is on the bus before the scan
            ts, pts = track.scans[i]
            inten = track.intensity.get(ts)
            msg = Scan(t=ts, seq=seq["scan"], points=pts, step=seq["scan"], mount_offset=track.mount_offset,
                       mount_rpy=track.mount_rpy,
                       intensity=inten if inten is not None and len(inten) == len(pts) else None)
            seq["scan"] += 1
            yield scan_key, int(round(t * 1e9)) + 1000, msg.encode()  # 1 µs after its pose
    yield from blocks([blocker.flush()])


def write_track(track: Track, out: str | Path, fleet: str, drone: str, source: str = "") -> tuple[int, int]:
    from .mcap_io import McapRecorder

    n_tel = n_scan = 0
    meta = {"source": source, "poses": track.truth, "geo_zero": ",".join(f"{v:.9f}" for v in track.geo_zero)}
    with McapRecorder(out, meta) as rec:
        for key, ns, payload in track_messages(track, fleet, drone):
            rec.add(key, payload, ns)
            if key.endswith("/scan"):
                n_scan += 1
            else:
                n_tel += 1
    return n_tel, n_scan


def fallback_summary(counters: dict) -> str:
    """The SLAM's fallbacks of a run, in words ('none' if it needed none): what ``--align`` reports."""
    from .slam import FALLBACKS

    parts = [f"{counters[k]} {words}" for k, words in FALLBACKS.items() if counters.get(k)]
    return ", ".join(parts) if parts else "none"


def main(argv: list[str] | None = None) -> int:
    """``aerotwin import clf|av2|kitti-oxts|boreas`` (``aerotwin.field.import_cli`` routes pcap and rosbag)."""
    from aerotwin.core.scenario import SCENARIO

    p = argparse.ArgumentParser(prog="aerotwin import", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=("clf", "av2", "kitti-oxts", "boreas"))
    p.add_argument("input", help="the log file (clf) or the dataset folder (others)")
    p.add_argument("output", help="the MCAP file to write")
    p.add_argument("--fleet", default="field", help="fleet of the written keys")
    p.add_argument("--drone", default="d0", help="drone of the written keys")
    p.add_argument("--geo-zero", default="", help="lat,lon,h of the world frame; default: the first pose for "
                   "georeferenced data, the sim's zero for clf (odometry has no geodetic position)")
    p.add_argument("--first", type=int, default=0, help="clf: first scan index")
    p.add_argument("--count", type=int, default=None, help="clf: number of scans (default all)")
    p.add_argument("--max-range", type=float, default=40.0, help="clf: ranges at or past this are no-returns "
                   "(the Intel log's 81.83)")
    p.add_argument("--height", type=float, default=0.0, help="clf: world height of the scan plane, m")
    p.add_argument("--align", action="store_true", help="correct the poses by the field SLAM before writing: "
                   "KISS-ICP odometry, loop closure, pose graph with the GNSS prior (see aerotwin.field.slam)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    zero = [float(v) for v in args.geo_zero.split(",")] if args.geo_zero else None
    if args.kind == "clf":
        track = read_clf(args.input, args.max_range, args.height, args.first, args.count, zero or list(SCENARIO.geo_zero))
    elif args.kind == "kitti-oxts":
        track = read_kitti_oxts(args.input, zero)
    elif args.kind == "boreas":
        track = read_boreas(args.input, zero)
    else:
        track = read_av2(args.input, geo_zero=zero)
    if args.align:
        # the live field SLAM, scan by scan (aerotwin.field.slam); the CARMEN logs' poses are wheel
        # odometry, the others' are GNSS/INS
        from .slam import SlamParams, slam_track

        track, report = slam_track(track, SlamParams(positions_are_gnss=args.kind != "clf",
                                                     max_range=args.max_range if args.kind == "clf" else 100.0))
        c = report["counters"]
        print(f"alignment: {c['scans']} scans, {c['keyframes']} keyframes, {c['loops_closed']} loops closed, "
              f"{c['icp_refused']} ICP updates refused, {c['no_returns']} scans without returns")
        print(f"alignment fell back on: {fallback_summary(c)}")
    n_tel, n_scan = write_track(track, args.output, args.fleet, args.drone, f"{args.kind}:{Path(args.input).name}")
    print(f"{args.output}: {n_tel} telemetry + {n_scan} scans, {track.t[-1] - track.t[0]:.1f} s, "
          f"geo zero {track.geo_zero}")
    return 0
