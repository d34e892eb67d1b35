"""The neutral form of a 3D LiDAR's data: packets' points, one rotation (a Sweep), and how it becomes a Scan.

Contract shared by the packet decoders (velodyne.py, ouster.py), the pcap and rosbag importers and the live
node (the interface of issue 26; keep the signatures stable):

* a decoder turns sensor packets into :class:`PacketPoints` — every return with its own capture time (the
  firing time / the column timestamp), its point in the sensor frame (x forward, y left, z up; metres), its
  raw intensity, its ring (laser / beam index, 0 = the sensor's channel 0 as its manual numbers them) and the
  rotation's azimuth it was fired at (plus the frame id where the sensor sends one);
* :class:`SweepAssembler` cuts the stream into one :class:`Sweep` per rotation: at the frame id's change
  (Ouster) or where the firing azimuth wraps past 0 (Velodyne);
* :func:`deskew` moves every point into the sensor frame at the sweep's reference time ``t_ref()`` (its
  last point's time) with the body poses interpolated at each point's own time (aerotwin.core.frames), and
  :func:`sweep_scan` makes the Scan the bus carries (stamped ``t_ref()``, intensity scaled to 0..1).

The decoders (all return PacketPoints; the batch forms are the same points, faster, and what the importers use):
``VelodyneDecoder(calibration=None).decode(payload, t_host=None)`` / ``.decode_batch(payloads, t_hosts)`` /
``.decode_each(payloads, t_hosts, errors)`` (drops and names bad packets), ``velodyne.parse_position_packet``;
``OusterDecoder(metadata).decode_lidar(payload, t_host=None)`` / ``.decode_lidar_batch`` / ``.decode_each`` /
``.decode_imu(payload, t_host=None)``. ``t_host`` (s, epoch: the packet's arrival or its ROS stamp) fixes the
clock: a sensor clock that agrees with it within 2 s is kept (GPS / PTP synced), otherwise one offset fixed at
the first packet maps the sensor's time onto it. ``packets.PacketStream`` (datagrams → sweeps, fixes, IMU)
and ``pcap_import.sweeps_to_track`` (sweeps + fixes → ``importers.Track``, deskewed) serve the importers and the
live node alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aerotwin.bus_schema import Scan
from aerotwin.core.frames import interpolate_pose, rotation_zyx


@dataclass
class PacketPoints:
    """The returns of one or more packets, in firing order."""

    t: np.ndarray  # (N,) float64 s: each point's capture time
    xyz: np.ndarray  # (N, 3) float32 m, sensor frame
    intensity: np.ndarray  # (N,) float32, the sensor's raw scale (Velodyne 0..255, Ouster reflectivity 0..255)
    ring: np.ndarray  # (N,) uint16
    azimuth: np.ndarray  # (N,) float64 rad: the rotation's firing azimuth, increasing within a rotation
    frame_id: np.ndarray | None = None  # (N,) int64, where the sensor numbers its frames (Ouster)
    packets: int = 1  # how many packets these points came from (0 for a slice of them)

    def __len__(self) -> int:
        return len(self.t)

    def take(self, sel) -> "PacketPoints":
        return PacketPoints(self.t[sel], self.xyz[sel], self.intensity[sel], self.ring[sel], self.azimuth[sel],
                            None if self.frame_id is None else self.frame_id[sel], 0)

    @staticmethod
    def concat(parts: list["PacketPoints"]) -> "PacketPoints":
        if not parts:
            return empty_points()
        fid = None if any(p.frame_id is None for p in parts) else np.concatenate([p.frame_id for p in parts])
        return PacketPoints(np.concatenate([p.t for p in parts]), np.concatenate([p.xyz for p in parts]),
                            np.concatenate([p.intensity for p in parts]), np.concatenate([p.ring for p in parts]),
                            np.concatenate([p.azimuth for p in parts]), fid, sum(p.packets for p in parts))


def empty_points() -> PacketPoints:
    return PacketPoints(np.zeros(0), np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.uint16),
                        np.zeros(0), None, 0)


@dataclass
class Sweep:
    """One rotation's returns (no-returns dropped)."""

    t: np.ndarray  # (N,) float64 s: each point's own capture time
    xyz: np.ndarray  # (N, 3) float32 m, sensor frame (x fwd, y left, z up)
    intensity: np.ndarray  # (N,) float32, the sensor's raw intensity/reflectivity scale
    ring: np.ndarray  # (N,) uint16 laser/beam index
    sensor: str = ""  # e.g. "VLP-16", "OS-1-128"
    complete: bool = True  # False for the partial rotations at a recording's start and end
    extra: dict = field(default_factory=dict)

    def t_ref(self) -> float:
        """The reference (end) time the deskewed Scan is stamped with: the sweep's last point."""
        return float(self.t.max()) if len(self.t) else 0.0


class SweepAssembler:
    """Packets' points in, one Sweep per full rotation out.

    A rotation ends where the frame id changes (when the decoder gives one) or where the firing azimuth falls
    by more than half a turn between two consecutive returns (the wrap past 0). The first rotation of a stream
    and the one :meth:`flush` returns are marked ``complete=False`` (they may cover part of a turn)."""

    def __init__(self, sensor: str = "", min_points: int = 1):
        self.sensor, self.min_points = sensor, min_points
        self._parts: list[PacketPoints] = []
        self._last_az: float | None = None
        self._last_fid: int | None = None
        self._first = True

    def _emit(self, complete: bool) -> list[Sweep]:
        if not self._parts:
            return []
        parts, self._parts = self._parts, []
        if sum(len(q) for q in parts) < self.min_points:
            return []
        cat = (lambda f: np.concatenate([getattr(q, f) for q in parts])) if len(parts) > 1 else (
            lambda f: getattr(parts[0], f))  # only what a Sweep keeps
        return [Sweep(cat("t"), cat("xyz"), cat("intensity"), cat("ring"), self.sensor, complete)]

    def add(self, pts: PacketPoints) -> list[Sweep]:
        out: list[Sweep] = []
        if len(pts) == 0:
            return out
        if pts.frame_id is not None:
            fid = pts.frame_id
            prev = np.concatenate([[fid[0] if self._last_fid is None else self._last_fid], fid[:-1]])
            cuts = np.flatnonzero(fid != prev)
            self._last_fid = int(fid[-1])
        else:
            az = pts.azimuth
            prev = np.concatenate([[az[0] if self._last_az is None else self._last_az], az[:-1]])
            cuts = np.flatnonzero(az < prev - np.pi)
            self._last_az = float(az[-1])
        start = 0
        for c in cuts:
            if c > start:
                self._parts.append(pts.take(slice(start, c)))
            out += self._emit(complete=not self._first)
            self._first = False
            start = c
        self._parts.append(pts.take(slice(start, None)))
        return out

    def flush(self) -> list[Sweep]:
        return self._emit(complete=False)


def deskew(sweep: Sweep, times, positions, attitudes, mount_offset=(0.0, 0.0, 0.0),
           mount_rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(N, 3) float32: each point moved into the sensor frame at ``sweep.t_ref()``.

    A point s_i captured at t_i lands in the world at p_i = x(t_i) + R(t_i)·(m + R_m·s_i) (docs/design.md §2,
    aerotwin.core.frames), with the body pose x, R interpolated at t_i from the telemetry (``times``
    increasing, ``positions`` ENU m, ``attitudes`` roll-pitch-yaw rad); it is given back as seen by the sensor
    at t_ref: R_m^T·(R(t_ref)^T·(p_i − x(t_ref)) − m). Identity where no motion is known (no telemetry, or
    one pose)."""
    if times is None or len(times) < 2 or len(sweep.t) == 0:
        return sweep.xyz.astype(np.float32, copy=False)
    if not (np.ptp(np.asarray(positions, float), axis=0).any() or np.ptp(np.asarray(attitudes, float), axis=0).any()):
        return sweep.xyz.astype(np.float32, copy=False)  # standing still: nothing to undo
    m = np.asarray(mount_offset, np.float64).reshape(3)
    Rm = rotation_zyx(mount_rpy)
    t = np.concatenate([sweep.t, [sweep.t_ref()]])
    pos, att = interpolate_pose(times, positions, attitudes, t)
    Rb = rotation_zyx(att)  # (N+1, 3, 3)
    s_body = sweep.xyz.astype(np.float64) @ Rm.T + m
    world = np.einsum("nij,nj->ni", Rb[:-1], s_body) + pos[:-1]
    local = (world - pos[-1]) @ Rb[-1]  # R_ref^T·(p − x_ref), row-wise
    return ((local - m) @ Rm).astype(np.float32)


def deskew_samples(sweep: Sweep, samples, mount_offset=(0.0, 0.0, 0.0), mount_rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """:func:`deskew` with telemetry samples (``.t``, ``.position``, ``.attitude``: the live node's recent
    MAVLink poses, time-ordered); identity without two of them."""
    if len(samples) < 2:
        return sweep.xyz.astype(np.float32, copy=False)
    return deskew(sweep, np.asarray([s.t for s in samples]), np.asarray([s.position for s in samples]),
                  np.asarray([s.attitude for s in samples]), mount_offset, mount_rpy)


def scan_intensity(sweep: Sweep, scale: float = 1.0 / 255.0) -> np.ndarray:
    """The Scan's intensity (0..1) of a sweep's raw 8-bit intensity / reflectivity: the live path and the importers
    scale it the same way."""
    return np.clip(sweep.intensity * scale, 0.0, 1.0).astype(np.float32)


def sweep_scan(sweep: Sweep, seq: int, points: np.ndarray | None = None, mount_offset=(0.0, 0.0, 0.0),
               mount_rpy=(0.0, 0.0, 0.0), intensity_scale: float = 1.0 / 255.0) -> Scan:
    """The bus Scan of one sweep (``points``: its deskewed points, default the raw ones), stamped t_ref."""
    pts = sweep.xyz if points is None else points
    inten = scan_intensity(sweep, intensity_scale)
    return Scan(t=sweep.t_ref(), seq=seq, points=np.ascontiguousarray(pts, np.float32), intensity=inten, step=seq,
                mount_offset=np.asarray(mount_offset, float), mount_rpy=np.asarray(mount_rpy, float))
