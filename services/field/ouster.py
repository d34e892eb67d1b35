"""Ouster OS-0/1/2 lidar and IMU packets, decoded from the sensor's metadata JSON (our own implementation of
Ouster's documented packet formats and beam-intrinsics formula; ouster-sdk is the oracle in the tests, in its
own environment, as it pins numpy<2).

The metadata (the flat FW 2.x JSON, or the nested one of FW 2.4+ / SDK 0.10+) gives ``columns_per_packet``,
``pixels_per_column``, ``columns_per_frame``, the lidar profile, ``beam_altitude_angles`` /
``beam_azimuth_angles`` (deg), ``lidar_origin_to_beam_origin_mm`` (or ``beam_to_lidar_transform``),
``lidar_to_sensor_transform`` and ``imu_to_sensor_transform`` (4×4 row-major, mm), the ``initialization_id``
and ``prod_sn`` a packet of this sensor carries.

Lidar packets:

* LEGACY: per column a 16-byte header (timestamp u64 ns, measurement id u16, frame id u16, encoder count u32),
  ``pixels_per_column`` × 12 bytes (range u32 low 20 bits mm, reflectivity u16, signal u16, NIR u16, reserved),
  a u32 status (0xFFFFFFFF: valid).
* profiles (FW ≥ 2.2): a 32-byte packet header (packet type u16, frame id u16, init id u24, serial u40, ...),
  per column a 12-byte header (timestamp u64 ns, measurement id u16, status u16 whose bit 0 is "valid"), the
  pixels, a 32-byte footer. Pixel layouts: RNG19_RFL8_SIG16_NIR16 (12 B: range u32 & 0x7FFFF mm @0,
  reflectivity @4, signal @6, NIR @8), RNG19_RFL8_SIG16_NIR16_DUAL (16 B: range @0, reflectivity @3, range2 @4,
  reflectivity2 @7, signal @8, signal2 @10, NIR @12), RNG15_RFL8_NIR8 (4 B, low bandwidth: range u16 & 0x7FFF
  in 8 mm units, reflectivity @2, NIR @3).

A pixel of beam i (0 = the top beam) in the column of measurement id m at range r (mm) is, in the lidar frame
(Ouster's "Lidar Range to XYZ"): θ_e = 2π(1 − m/W), θ_a = −2π·azimuth_i/360, φ = 2π·altitude_i/360,
n = lidar_origin_to_beam_origin_mm,

    x = (r − n)·cos(θ_e + θ_a)·cos φ + n·cos θ_e,  y = (r − n)·sin(θ_e + θ_a)·cos φ + n·sin θ_e,
    z = (r − n)·sin φ,

then into the sensor frame by ``lidar_to_sensor_transform`` (mm → m). Range 0 is no return. Every point keeps
its column's timestamp.

IMU packets (48 bytes): three u64 timestamps (ns: diagnostic, accelerometer, gyroscope), acceleration x y z
(float32, g) and angular velocity x y z (float32, deg/s) in the IMU frame, turned into the sensor frame by
``imu_to_sensor_transform``.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .sweeps import PacketPoints, empty_points

log = logging.getLogger(__name__)

LIDAR_PORT, IMU_PORT = 7502, 7503
IMU_BYTES = 48
G = 9.80665
SYNC_TOLERANCE_S = 2.0  # a column timestamp within this of the host's clock is taken as synced (PTP / GPS)

# profile → (bytes per pixel, {field: (byte offset, numpy dtype, mask, scale)})
PROFILES = {
    "RNG19_RFL8_SIG16_NIR16": (12, {"range": (0, "<u4", 0x7FFFF, 1), "reflectivity": (4, "u1", 0xFF, 1)}),
    "RNG19_RFL8_SIG16_NIR16_DUAL": (16, {"range": (0, "<u4", 0x7FFFF, 1), "reflectivity": (3, "u1", 0xFF, 1),
                                         "range2": (4, "<u4", 0x7FFFF, 1), "reflectivity2": (7, "u1", 0xFF, 1)}),
    "RNG15_RFL8_NIR8": (4, {"range": (0, "<u2", 0x7FFF, 8), "reflectivity": (2, "u1", 0xFF, 1)}),
    "LEGACY": (12, {"range": (0, "<u4", 0xFFFFF, 1), "reflectivity": (4, "<u2", 0xFFFF, 1)}),
}
PACKET_HEADER, PACKET_FOOTER, COLUMN_HEADER = 32, 32, 12
LEGACY_COLUMN_HEADER, LEGACY_COLUMN_FOOTER = 16, 4


_KERNEL: list = []


def _pixels_kernel():
    """The pixel pass compiled with numba where the field extra installed it (cached on disk); None: numpy.
    Both give the same points in the same order (tests/test_field_pcap.py runs the oracle on both)."""
    if _KERNEL:
        return _KERNEL[0]
    kernel = None
    if os.environ.get("AEROTWIN_NO_NUMBA", "") != "1":
        try:
            import numba as nb

            kernel = nb.njit(cache=True, nogil=True)(_pixels)
        except ImportError:
            kernel = None
    _KERNEL.append(kernel)
    return kernel


def _pixels(buf, P, B, cb, px0, C, H, pbytes, o1, n1, m1, s1, fo1, fn1, o2, n2, m2, s2, fo2, fn2, valid, col_mid,
            t_col, fid, dirs, offs, az_tab, xyz, refl, ring, t, az, fids):
    """Every return of the packets, column by column (first returns, then second ones), as the numpy path."""
    n = 0
    for p in range(P):
        for c in range(C):
            j = p * C + c
            if not valid[j]:
                continue
            m = col_mid[j]
            base = p * B + px0 + c * cb
            for ret in range(2):
                ro, rn, rm, rs, fo, fn = (o1, n1, m1, s1, fo1, fn1) if ret == 0 else (o2, n2, m2, s2, fo2, fn2)
                if ro < 0:
                    break
                for b in range(H):
                    at = base + b * pbytes
                    q = at + ro  # little-endian u16 / u32
                    r = np.int64(buf[q]) | (np.int64(buf[q + 1]) << 8)
                    if rn == 4:
                        r |= (np.int64(buf[q + 2]) << 16) | (np.int64(buf[q + 3]) << 24)
                    r &= rm
                    if r == 0:
                        continue
                    rr = np.float32(r) * rs
                    for k in range(3):
                        xyz[n, k] = dirs[m, b, k] * rr + offs[m, b, k]
                    refl[n] = buf[at + fo] if fn == 1 else buf[at + fo] | (np.int64(buf[at + fo + 1]) << 8)
                    ring[n] = b
                    t[n] = t_col[j]
                    az[n] = az_tab[m]
                    fids[n] = fid[j]
                    n += 1
    return n


class OusterError(ValueError):
    """A packet that does not match the sensor's metadata (size, profile, initialization id, serial)."""


@dataclass(frozen=True)
class ImuSample:
    t: float  # s: the accelerometer's read time (the decoder's clock, as the lidar points')
    accel: np.ndarray  # (3,) m/s², sensor frame
    gyro: np.ndarray  # (3,) rad/s, sensor frame
    t_gyro: float = 0.0


def _get(meta: dict, *path, default=None):
    for p in path:
        cur = meta
        for k in p.split("."):
            if not isinstance(cur, dict) or k not in cur:
                cur = None
                break
            cur = cur[k]
        if cur is not None:
            return cur
    return default


@dataclass
class OusterInfo:
    """What the decoder needs from the metadata JSON."""

    prod_line: str
    serial: int
    init_id: int
    profile: str
    columns_per_packet: int
    pixels_per_column: int
    columns_per_frame: int
    altitude_deg: np.ndarray
    azimuth_deg: np.ndarray
    beam_to_lidar: np.ndarray  # (4, 4) mm
    lidar_to_sensor: np.ndarray  # (4, 4) mm
    imu_to_sensor: np.ndarray  # (4, 4) mm
    lidar_port: int = LIDAR_PORT
    imu_port: int = IMU_PORT

    @staticmethod
    def parse(meta: dict, source: str = "metadata") -> "OusterInfo":
        try:
            fmt = _get(meta, "lidar_data_format", "data_format")
            alt = np.asarray(_get(meta, "beam_intrinsics.beam_altitude_angles", "beam_altitude_angles"), float)
            az = np.asarray(_get(meta, "beam_intrinsics.beam_azimuth_angles", "beam_azimuth_angles"), float)
            b2l = _get(meta, "beam_intrinsics.beam_to_lidar_transform", "beam_to_lidar_transform")
            if b2l is None:
                b2l = np.eye(4)
                b2l[0, 3] = float(_get(meta, "beam_intrinsics.lidar_origin_to_beam_origin_mm",
                                       "lidar_origin_to_beam_origin_mm", default=0.0))
            l2s = _get(meta, "lidar_intrinsics.lidar_to_sensor_transform", "lidar_to_sensor_transform")
            i2s = _get(meta, "imu_intrinsics.imu_to_sensor_transform", "imu_to_sensor_transform")
            profile = _get(meta, "config_params.udp_profile_lidar") or fmt.get("udp_profile_lidar") or "LEGACY"
            info = OusterInfo(
                str(_get(meta, "sensor_info.prod_line", "prod_line", default="Ouster")),
                int(_get(meta, "sensor_info.prod_sn", "prod_sn", default=0) or 0),
                int(_get(meta, "sensor_info.initialization_id", "initialization_id", default=0) or 0),
                str(profile), int(fmt["columns_per_packet"]), int(fmt["pixels_per_column"]),
                int(fmt["columns_per_frame"]), alt, az, np.asarray(b2l, float).reshape(4, 4),
                np.asarray(l2s, float).reshape(4, 4), np.asarray(i2s if i2s is not None else np.eye(4),
                                                                 float).reshape(4, 4),
                int(_get(meta, "config_params.udp_port_lidar", "udp_port_lidar", default=LIDAR_PORT) or LIDAR_PORT),
                int(_get(meta, "config_params.udp_port_imu", "udp_port_imu", default=IMU_PORT) or IMU_PORT))
        except (KeyError, TypeError, ValueError) as e:
            raise OusterError(f"{source}: not Ouster sensor metadata ({type(e).__name__}: {e})") from None
        if info.profile not in PROFILES:
            raise OusterError(f"{source}: lidar profile {info.profile!r} is not supported (known: {sorted(PROFILES)})")
        if len(alt) != info.pixels_per_column or len(az) != info.pixels_per_column:
            raise OusterError(f"{source}: {len(alt)} beam angles for {info.pixels_per_column} pixels per column")
        return info

    @property
    def packet_bytes(self) -> int:
        px = PROFILES[self.profile][0] * self.pixels_per_column
        if self.profile == "LEGACY":
            return self.columns_per_packet * (LEGACY_COLUMN_HEADER + px + LEGACY_COLUMN_FOOTER)
        return PACKET_HEADER + self.columns_per_packet * (COLUMN_HEADER + px) + PACKET_FOOTER


def load_metadata(metadata: str | Path | dict) -> tuple[dict, str]:
    if isinstance(metadata, dict):
        return metadata, "metadata"
    try:
        return json.loads(Path(metadata).read_text()), str(metadata)
    except (OSError, json.JSONDecodeError) as e:
        raise OusterError(f"{metadata}: cannot read the sensor metadata JSON ({e})") from None


class OusterDecoder:
    """Lidar and IMU packets of one Ouster sensor, described by its metadata JSON."""

    def __init__(self, metadata: str | Path | dict):
        meta, self.source = load_metadata(metadata)
        self.info = info = OusterInfo.parse(meta, self.source)
        self.product = info.prod_line
        H, W = info.pixels_per_column, info.columns_per_frame
        # the pixel's direction (lidar frame) and offset without the encoder: per beam, then per column id
        enc = 2 * np.pi * (1.0 - np.arange(W) / W)  # (W,)
        az = -np.radians(info.azimuth_deg)  # (H,)
        alt = np.radians(info.altitude_deg)
        n = float(np.hypot(info.beam_to_lidar[0, 3], info.beam_to_lidar[2, 3]))
        ang = enc[:, None] + az[None, :]  # (W, H)
        dirs = np.stack([np.cos(ang) * np.cos(alt), np.sin(ang) * np.cos(alt), np.broadcast_to(np.sin(alt), ang.shape)],
                        -1)  # (W, H, 3)
        offs = np.stack([np.broadcast_to((info.beam_to_lidar[0, 3] * np.cos(enc))[:, None], ang.shape),
                         np.broadcast_to((info.beam_to_lidar[0, 3] * np.sin(enc))[:, None], ang.shape),
                         np.full(ang.shape, info.beam_to_lidar[2, 3])], -1) - n * dirs
        R, tr = info.lidar_to_sensor[:3, :3], info.lidar_to_sensor[:3, 3]
        # per pixel (column id, beam): m of point per mm of range, and the offset (m), sensor frame
        self._dir = [np.ascontiguousarray(v, np.float32) for v in np.moveaxis((dirs @ R.T) * 1e-3, -1, 0)]  # 3×(W, H)
        self._off = [np.ascontiguousarray(v, np.float32) for v in np.moveaxis((offs @ R.T + tr) * 1e-3, -1, 0)]
        self._beams = np.broadcast_to(np.arange(H, dtype=np.uint16), (1 << 16, H))
        self._dir3 = np.ascontiguousarray(np.stack(self._dir, -1))  # (W, H, 3) for the numba pass
        self._off3 = np.ascontiguousarray(np.stack(self._off, -1))
        self._az = 2 * np.pi - enc  # (W,) rad: the column's turn, increasing through the frame
        self._R_imu = info.imu_to_sensor[:3, :3]
        self._offset: float | None = None
        self.clock = ""

    # -- time
    def _times(self, ts_ns: np.ndarray, t_host) -> np.ndarray:
        """Column times (s). A sensor clock within SYNC_TOLERANCE_S of the host's (PTP / GPS) is kept; an
        internal oscillator's (time since power-on) is mapped onto the host clock by one offset fixed at the
        first packet."""
        s = ts_ns.astype(np.float64) * 1e-9
        if self._offset is None:
            th = None if t_host is None else float(np.asarray(t_host, float).reshape(-1)[0])
            if th is None or abs(s.reshape(-1)[0] - th) <= SYNC_TOLERANCE_S:
                self._offset, self.clock = 0.0, "sensor"
            else:
                self._offset, self.clock = th - float(s.reshape(-1)[0]), "host"
        return s + self._offset

    def check(self, payload: bytes) -> None:
        """Raise :class:`OusterError` when a lidar packet is not of this sensor / metadata."""
        info = self.info
        if len(payload) != info.packet_bytes:
            raise OusterError(f"lidar packet of {len(payload)} bytes; {self.source} ({info.prod_line}, "
                              f"{info.profile}, {info.pixels_per_column} px × {info.columns_per_packet} columns) "
                              f"makes {info.packet_bytes}: the metadata does not match the packets")
        if info.profile != "LEGACY":
            init_id = int.from_bytes(payload[4:7], "little")
            serial = int.from_bytes(payload[7:12], "little")
            if info.init_id and init_id != info.init_id:
                raise OusterError(f"lidar packet of initialization id {init_id}, {self.source} says {info.init_id}: "
                                  f"the metadata is of another sensor or session")
            if info.serial and serial != info.serial:
                raise OusterError(f"lidar packet of serial {serial}, {self.source} says {info.serial}")

    def decode_lidar(self, payload: bytes, t_host: float | None = None) -> PacketPoints:
        """One lidar packet → its returns (the second return too, in the dual profile)."""
        return self.decode_lidar_batch([payload], None if t_host is None else [t_host])

    def decode_lidar_batch(self, payloads, t_host=None) -> PacketPoints:
        """Several lidar packets at once (the same points as one by one). Raises :class:`OusterError` at the
        first packet that does not match the metadata; :meth:`decode_each` keeps the good ones."""
        if not len(payloads):
            return empty_points()
        if any(len(p) != self.info.packet_bytes for p in payloads):
            for p in payloads:
                self.check(p)
        info = self.info
        C, H, W = info.columns_per_packet, info.pixels_per_column, info.columns_per_frame
        pbytes, fields = PROFILES[info.profile]
        buf = np.frombuffer(b"".join(payloads), np.uint8)
        P, B = len(payloads), info.packet_bytes

        def view(dtype, offset, shape, strides):  # a field of every packet / column / pixel, no copy
            return np.ndarray(shape, dtype, buffer=buf, offset=offset, strides=strides)

        if info.profile == "LEGACY":
            cb = LEGACY_COLUMN_HEADER + H * pbytes + LEGACY_COLUMN_FOOTER  # column stride
            c0, px0 = 0, LEGACY_COLUMN_HEADER
            fid = view("<u2", 10, (P, C), (B, cb)).astype(np.int64)
            valid = view("<u4", cb - 4, (P, C), (B, cb)) == 0xFFFFFFFF
        else:
            cb = COLUMN_HEADER + H * pbytes
            c0, px0 = PACKET_HEADER, PACKET_HEADER + COLUMN_HEADER
            fid = np.broadcast_to(view("<u2", 2, (P, 1), (B, 0)).astype(np.int64), (P, C))
            valid = (view("u1", c0 + 10, (P, C), (B, cb)) & 1).astype(bool)
        if info.profile != "LEGACY" and (info.init_id or info.serial):  # every packet of this sensor and session
            init = view("<u4", 4, (P,), (B,)) & 0xFFFFFF
            serial = view("<u8", 4, (P,), (B,)) >> np.uint64(24)  # bytes 7..11 (40 bits), within the 8 read
            if (info.init_id and (init != info.init_id).any()) or (info.serial and (serial != info.serial).any()):
                for p in payloads:
                    self.check(p)
        ts = view("<u8", c0, (P, C), (B, cb))
        mid = view("<u2", c0 + 8, (P, C), (B, cb))
        if (mid[valid] >= W).any():
            raise OusterError(f"measurement id {int(mid[valid].max())} ≥ {W} columns per frame of {self.source}: "
                              f"the metadata does not match the packets")
        t_col = self._times(ts, t_host).reshape(-1)  # (P·C,)
        col_mid = np.where(valid, mid, 0).astype(np.int64).reshape(-1)
        fid = fid.reshape(-1)

        def field(name):
            off, dt, mask, scale = fields[name]
            v = view(dt, px0 + off, (P, C, H), (B, cb, pbytes))
            return v if mask in (0xFF, 0xFFFF) and dt in ("u1", "<u2") and scale == 1 else (v & mask), scale

        rets = [("range", "reflectivity")] + ([("range2", "reflectivity2")] if "range2" in fields else [])
        kernel = _pixels_kernel()
        if kernel is not None:  # numba (the field extra): one pass over the pixels
            n_max = P * C * H * len(rets)
            xyz, refl = np.empty((n_max, 3), np.float32), np.empty(n_max, np.float32)
            ring, t, az, fids = (np.empty(n_max, np.uint16), np.empty(n_max), np.empty(n_max),
                                 np.empty(n_max, np.int64))
            spec = [fields[rets[r][k]] for r in range(len(rets)) for k in (0, 1)] + [(-1, "u1", 0, 1)] * 2
            (o1, d1, m1, s1), (fo1, fd1, _, _), (o2, d2, m2, s2), (fo2, fd2, _, _) = spec[:4]
            n = kernel(buf, P, B, cb, px0, C, H, pbytes, o1, np.dtype(d1).itemsize, m1, np.float32(s1), fo1,
                       np.dtype(fd1).itemsize, o2, np.dtype(d2).itemsize, m2, np.float32(s2), fo2,
                       np.dtype(fd2).itemsize, np.ascontiguousarray(valid.reshape(-1)), col_mid,
                       np.ascontiguousarray(t_col), np.ascontiguousarray(fid), self._dir3, self._off3,
                       self._az, xyz, refl, ring, t, az, fids)
            return PacketPoints(t[:n], xyz[:n], refl[:n], ring[:n], az[:n], fids[:n], P)
        # dense over every pixel of the packets (contiguous, vectorised), then the returns are compacted
        ok = valid.reshape(-1, 1)
        parts = []
        for rname, fname in rets:
            r, scale = field(rname)
            rng = r.reshape(-1, H).astype(np.float32)
            if scale != 1:
                rng *= np.float32(scale)
            keep = (rng != 0) & ok  # (P·C, H)
            xyz = np.empty((int(np.count_nonzero(keep)), 3), np.float32)
            for k in range(3):  # one coordinate at a time: the inner loops run over the H beams, contiguous
                xyz[:, k] = (self._dir[k][col_mid] * rng + self._off[k][col_mid])[keep]
            n_col = keep.sum(axis=1)
            refl = field(fname)[0].reshape(-1, H)[keep].astype(np.float32)
            parts.append(PacketPoints(np.repeat(t_col, n_col), xyz, refl, self._beams[:keep.shape[0]][keep],
                                      np.repeat(self._az[col_mid], n_col), np.repeat(fid, n_col), 0))
        if len(parts) == 1:
            out = parts[0]
        else:  # both returns of a column together, first then second, in firing (column) order
            order = np.argsort(np.concatenate([p.t for p in parts]), kind="stable")
            out = PacketPoints.concat(parts).take(order)
        out.packets = P
        return out

    def decode_each(self, payloads, t_host=None, errors: list[str] | None = None) -> PacketPoints:
        """As :meth:`decode_lidar_batch`, but a packet that does not match is dropped (its reason appended to
        ``errors``) and the others are kept."""
        good, th = [], []
        for j, p in enumerate(payloads):
            try:
                self.check(p)
                good.append(p)
                th.append(None if t_host is None else t_host[j])
            except OusterError as e:
                if errors is not None:
                    errors.append(str(e))
        try:
            return self.decode_lidar_batch(good, None if t_host is None else th)
        except OusterError as e:
            if errors is not None:
                errors.append(str(e))
            return empty_points()

    def decode_imu(self, payload: bytes, t_host: float | None = None) -> ImuSample:
        """One 48-byte IMU packet → acceleration (m/s²) and angular velocity (rad/s) in the sensor frame."""
        if len(payload) != IMU_BYTES:
            raise OusterError(f"IMU packet of {len(payload)} bytes, an Ouster IMU packet has {IMU_BYTES}")
        ts = np.frombuffer(payload, "<u8", 3, 0)
        v = np.frombuffer(payload, "<f4", 6, 24).astype(np.float64)
        t = self._times(ts, t_host)
        return ImuSample(float(t[1]), self._R_imu @ (v[:3] * G), self._R_imu @ np.radians(v[3:]), float(t[2]))
