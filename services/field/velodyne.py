"""Velodyne data and position packets: our own vectorised decoder of the documented layout.

Why our own and not velodyne-decoder (PyPI 3.1.0): its wheel is built against numpy 1.x's ABI and brings dpkt
and PyYAML readers we do not need; the layout is small and fully documented, a numpy decode of a batch of
packets is ~40× real time on one core (bench/field_ingest.py, where velodyne-decoder is the peer, and the
tests hold it against an independent per-spec decode).

A data packet (UDP 2368, 1206 bytes, from the VLP-16 / VLP-32C / HDL-32E manuals): 12 blocks of 100 bytes —
flag ``0xFFEE``, azimuth (u16, 0.01°), 32 × (distance u16 in the product's unit, intensity u8) — then a u32
timestamp (µs past the hour, of the packet's first firing) and two factory bytes: return mode (0x37
strongest, 0x38 last, 0x39 dual) and product id (0x21 HDL-32E, 0x22 VLP-16, 0x24 Puck Hi-Res, 0x28 VLP-32C).

* Firing times (the manuals' timing tables): VLP-16 / Puck Hi-Res fire 16 lasers 2.304 µs apart, two
  sequences of 55.296 µs per block; VLP-32C fires its 32 lasers in pairs 2.304 µs apart, one 55.296 µs
  sequence per block; HDL-32E fires 32 lasers 1.152 µs apart, one 46.08 µs sequence per block. In dual-return
  mode two consecutive blocks (last, strongest) hold the same firing.
* Each firing's azimuth is interpolated between its block's and the next firing block's azimuth by its time
  (the manuals' "precise azimuth"); the packet's last firing block uses the gap before it, and a step over
  ``MAX_STEP_RATIO`` × the packet's median (a stale block) the median.
* Point (the manual's spherical → Cartesian, with the calibration's per-laser corrections as the ROS
  driver's calibration files define them): α = azimuth − rot_correction, ω = vert_correction,
  d = raw·resolution + dist_correction, xy = d·cos ω − vert_offset·sin ω, then in the sensor frame x forward,
  y left, z up: x = xy·cos α + horiz_offset·sin α, y = −xy·sin α + horiz_offset·cos α,
  z = d·sin ω + vert_offset·cos ω. Distance 0 is no return. (The two-point distance correction of the
  HDL-64 calibrations and the intensity focal corrections are not applied: none of the supported products
  has them.)

A position packet (UDP 8308, 512 bytes) carries the GPS receiver's NMEA sentence (``$GPRMC`` / ``$GPGGA``)
from byte 206; :func:`parse_position_packet` reads it into an :class:`NmeaFix`.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .sweeps import PacketPoints, empty_points

log = logging.getLogger(__name__)

PACKET_BYTES = 1206
POSITION_BYTES = 512
DATA_PORT, POSITION_PORT = 2368, 8308
SYNC_TOLERANCE_S = 2.0  # a sensor clock within this of the host's is taken as synced (GPS / PTP)
MAX_STEP_RATIO = 4.0  # a firing block's azimuth step beyond this × its packet's median is not the rotation
RETURN_MODES = {0x37: "strongest", 0x38: "last", 0x39: "dual"}


class VelodyneError(ValueError):
    """A packet that is not a Velodyne data packet we can decode (size, block flags, product, mode)."""


@dataclass(frozen=True)
class Product:
    name: str
    lasers: int  # lasers per firing sequence
    sequences: int  # firing sequences per block (2 on the 16-laser pucks)
    resolution: float  # m per distance unit
    laser_dt: float  # s between lasers of a sequence (VLP-32C: between pairs)
    pairs: bool  # lasers fire two at a time (VLP-32C)
    sequence_dt: float  # s per firing sequence
    elevation_deg: tuple  # default vertical angle of each laser id
    azimuth_offset_deg: tuple  # default horizontal offset of each laser id (α = azimuth + offset)
    vert_offset_mm: tuple = ()  # default vertical offset of each laser's origin (the VLP-16 manual's table)


_VLP16_ELEV = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)
# VLP-16 manual, table "laser ID, vertical angle, vertical correction (mm)": the lasers' origins are offset
_VLP16_VERT_MM = (11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2)
_HIRES_ELEV = (-10.0, 0.67, -8.67, 2.0, -7.33, 3.33, -6.0, 4.67, -4.67, 6.0, -3.33, 7.33, -2.0, 8.67, -0.67, 10.0)
_HDL32_ELEV = (-30.67, -9.33, -29.33, -8.0, -28.0, -6.67, -26.67, -5.33, -25.33, -4.0, -24.0, -2.67, -22.67, -1.33,
               -21.33, 0.0, -20.0, 1.33, -18.67, 2.67, -17.33, 4.0, -16.0, 5.33, -14.67, 6.67, -13.33, 8.0, -12.0,
               9.33, -10.67, 10.67)
# VLP-32C manual, table "laser ID, vertical angle, azimuth offset"
_VLP32C_ELEV = (-25.0, -1.0, -1.667, -15.639, -11.31, 0.0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333,
                1.333, 0.667, -4.0, -4.667, 1.667, 1.0, -3.667, -3.333, 3.333, 2.333, -2.667, -3.0, 7.0, 4.667,
                -2.333, -2.0, 15.0, 10.333, -1.333)
_VLP32C_AZ = (1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4, 1.4, -4.2,
              1.4, -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4)

PRODUCTS = {
    0x22: Product("VLP-16", 16, 2, 0.002, 2.304e-6, False, 55.296e-6, _VLP16_ELEV, (0.0,) * 16, _VLP16_VERT_MM),
    0x24: Product("Puck Hi-Res", 16, 2, 0.002, 2.304e-6, False, 55.296e-6, _HIRES_ELEV, (0.0,) * 16),
    0x28: Product("VLP-32C", 32, 1, 0.004, 2.304e-6, True, 55.296e-6, _VLP32C_ELEV, _VLP32C_AZ),
    0x21: Product("HDL-32E", 32, 1, 0.002, 1.152e-6, False, 46.08e-6, _HDL32_ELEV, (0.0,) * 32),
}
PRODUCT_BY_NAME = {p.name: code for code, p in PRODUCTS.items()}


@dataclass
class Calibration:
    """Per-laser corrections (radians, metres), as the ROS driver's calibration files define them."""

    vert: np.ndarray  # (L,) rad vertical angle
    rot: np.ndarray  # (L,) rad rot_correction (α = azimuth − rot)
    dist: np.ndarray  # (L,) m added to the distance
    vert_offset: np.ndarray  # (L,) m
    horiz_offset: np.ndarray  # (L,) m
    resolution: float | None = None  # m per distance unit, where the file says

    def lasers(self, n: int, product: str) -> "Calibration":
        """The first ``n`` lasers' corrections (a db.xml lists 64)."""
        if len(self.vert) < n:
            raise VelodyneError(f"the calibration has {len(self.vert)} lasers, the {product} {n}")
        return Calibration(self.vert[:n], self.rot[:n], self.dist[:n], self.vert_offset[:n], self.horiz_offset[:n],
                           self.resolution)

    @staticmethod
    def of_product(p: Product) -> "Calibration":
        n = p.lasers
        vo = np.asarray(p.vert_offset_mm, float) * 1e-3 if p.vert_offset_mm else np.zeros(n)
        return Calibration(np.radians(p.elevation_deg), -np.radians(p.azimuth_offset_deg), np.zeros(n), vo,
                           np.zeros(n), p.resolution)


def load_calibration(path: str | Path) -> Calibration:
    """A ROS-driver / nebula YAML (``lasers: [{laser_id, rot_correction, vert_correction, ...}]``, radians and
    metres) or a Velodyne ``db.xml`` (``points_/item/px``: degrees and centimetres)."""
    path = Path(path)
    text = path.read_text()
    if text.lstrip().startswith("<"):
        import xml.etree.ElementTree as ET

        root = ET.fromstring(text)
        rows = {}
        for px in root.iter("px"):
            g = {c.tag.rstrip("_"): float(c.text) for c in px if c.text is not None}
            rows[int(g["id"])] = g
        lsb = root.find(".//distLSB_")
        # a db.xml lists 64 lasers (an HDL-64's); a product with fewer uses the first ones (Calibration.lasers)
        g = [rows[i] for i in sorted(rows)]
        cm = 0.01
        return Calibration(np.radians([r["vertCorrection"] for r in g]), np.radians([r["rotCorrection"] for r in g]),
                           np.asarray([r.get("distCorrection", 0.0) * cm for r in g]),
                           np.asarray([r.get("vertOffsetCorrection", 0.0) * cm for r in g]),
                           np.asarray([r.get("horizOffsetCorrection", 0.0) * cm for r in g]),
                           float(lsb.text) * cm if lsb is not None and lsb.text else None)
    doc = _load_yaml(text, path)
    lasers = sorted(doc["lasers"], key=lambda r: int(r["laser_id"]))
    return Calibration(np.asarray([float(r["vert_correction"]) for r in lasers]),
                       np.asarray([float(r.get("rot_correction", 0.0)) for r in lasers]),
                       np.asarray([float(r.get("dist_correction", 0.0)) for r in lasers]),
                       np.asarray([float(r.get("vert_offset_correction", 0.0)) for r in lasers]),
                       np.asarray([float(r.get("horiz_offset_correction", 0.0)) for r in lasers]),
                       float(doc["distance_resolution"]) if "distance_resolution" in doc else None)


def _load_yaml(text: str, path) -> dict:
    """PyYAML where installed, else ruamel.yaml (the field extra's rosbags brings it)."""
    try:
        import yaml

        return yaml.safe_load(text)
    except ImportError:
        pass
    try:
        from ruamel.yaml import YAML

        return YAML(typ="safe", pure=True).load(text)
    except ImportError:
        raise RuntimeError(f"{path}: a YAML calibration needs PyYAML or ruamel.yaml (pip install 'aerotwin[field]')")


_BLOCK = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("ch", [("d", "<u2"), ("i", "u1")], (32,))])
_PACKET = np.dtype([("blocks", _BLOCK, (12,)), ("stamp", "<u4"), ("mode", "u1"), ("product", "u1")])
assert _PACKET.itemsize == PACKET_BYTES


def hour_start(t_host: float, us_past_hour: float) -> float:
    """The top of the hour that puts ``us_past_hour`` nearest the host time ``t_host`` (s, epoch)."""
    h = math.floor(t_host / 3600.0) * 3600.0
    cands = np.array([h - 3600.0, h, h + 3600.0])
    return float(cands[np.argmin(np.abs(cands + us_past_hour * 1e-6 - t_host))])


class VelodyneDecoder:
    """Velodyne data packets → :class:`PacketPoints`; the product from each packet's factory byte.

    ``calibration``: a ROS/nebula YAML or a db.xml (or a :class:`Calibration`); default: the product's angles
    from its manual. ``product`` forces a product (for packets whose factory byte is 0, old HDL-32E firmware)."""

    def __init__(self, calibration: str | Path | Calibration | None = None, product: str | None = None):
        self.calibration = load_calibration(calibration) if isinstance(calibration, (str, Path)) else calibration
        self.forced = PRODUCT_BY_NAME[product] if product else None
        if product and product not in PRODUCT_BY_NAME:
            raise ValueError(f"unknown Velodyne product {product!r}; known: {sorted(PRODUCT_BY_NAME)}")
        self.product: str | None = None
        self.return_mode: str | None = None
        self._tables: dict[int, tuple] = {}
        self._offset: float | None = None  # s added to the stamp (s past the hour) to give epoch time
        self._last_stamp: int | None = None
        self.clock = ""  # "sensor" (its clock agrees with the host's hour: GPS / PTP synced) or "host"

    def _table(self, code: int):
        tab = self._tables.get(code)
        if tab is None:
            p = PRODUCTS[code]
            cal = (self.calibration or Calibration.of_product(p)).lasers(p.lasers, p.name)
            res = cal.resolution or p.resolution
            lid = np.arange(p.lasers)
            k = lid // 2 if p.pairs else lid
            seq = np.arange(p.sequences)
            # per channel of a block (sequences × lasers): its firing's time after the block's first, its laser
            dt = (seq[:, None] * p.sequence_dt + k[None, :] * p.laser_dt).reshape(-1)
            ids = np.tile(lid, p.sequences)
            block_dt = p.sequences * p.sequence_dt
            f32 = np.float32
            corrected = bool(np.any(cal.dist) or np.any(cal.vert_offset) or np.any(cal.horiz_offset))
            per = dict(frac=(dt / block_dt).astype(f32), rot=cal.rot[ids].astype(f32),
                       cos_vert=np.cos(cal.vert[ids]).astype(f32), sin_vert=np.sin(cal.vert[ids]).astype(f32),
                       dist=cal.dist[ids].astype(f32), vert_offset=cal.vert_offset[ids].astype(f32),
                       horiz_offset=cal.horiz_offset[ids].astype(f32), corrected=corrected)
            tab = (p, cal, res, dt, ids.astype(np.uint16), block_dt, per)
            self._tables[code] = tab
        return tab

    def _packet_times(self, stamp_us: np.ndarray, t_host) -> np.ndarray:
        """Each packet's first firing time. The stamp counts µs past the hour: where the sensor's clock agrees
        with the host's (within ``SYNC_TOLERANCE_S``: a GPS / PTP synced sensor) its hour is the one nearest the
        host time; otherwise the sensor's clock is mapped onto the host's by one offset fixed at the first
        packet (so relative times stay the sensor's own). A fall of the stamp by more than half an hour is the
        hour rolling over."""
        st = stamp_us.astype(np.int64)
        prev = np.concatenate([[st[0] if self._last_stamp is None else self._last_stamp], st[:-1]])
        rolls = np.cumsum(st - prev < -1_800_000_000)
        self._last_stamp = int(st[-1])
        s = st * 1e-6
        if self._offset is None:
            if t_host is None:
                self._offset, self.clock = 0.0, "sensor"
            else:
                th = float(np.asarray(t_host, np.float64).reshape(-1)[0])
                hour = hour_start(th, float(st[0]))
                if abs(hour + s[0] - th) <= SYNC_TOLERANCE_S:
                    self._offset, self.clock = hour, "sensor"
                else:
                    self._offset, self.clock = th - s[0], "host"
                    log.info("Velodyne clock is %.1f s off the host's hour: times are the host's at the first packet "
                             "plus the sensor's own", hour + s[0] - th)
        if rolls[-1]:
            self._offset += 3600.0 * float(rolls[-1])
            return s + self._offset - 3600.0 * (rolls[-1] - rolls)
        return s + self._offset

    def decode(self, payload: bytes, t_host: float | None = None) -> PacketPoints:
        """One 1206-byte data packet; ``t_host`` (s, epoch) its arrival, which fixes the hour of the packet's
        timestamp (without it, times are seconds past the hour)."""
        return self.decode_batch([payload], None if t_host is None else [t_host])

    def decode_batch(self, payloads, t_host=None) -> PacketPoints:
        """Several data packets of one sensor at once (the same points as one by one, faster). Raises
        :class:`VelodyneError` naming what is wrong with the first bad packet; callers that must keep the good
        ones use :meth:`decode_each`."""
        if not len(payloads):
            return empty_points()
        if isinstance(payloads, np.ndarray):
            buf = np.ascontiguousarray(payloads, np.uint8).reshape(-1)
        else:
            for j, p in enumerate(payloads):
                if len(p) != PACKET_BYTES:
                    raise VelodyneError(f"packet {j}: {len(p)} bytes, a Velodyne data packet has {PACKET_BYTES}")
            buf = np.frombuffer(b"".join(payloads), np.uint8)
        P = len(buf) // PACKET_BYTES

        def view(dtype, offset, shape, strides):  # a field of every packet / block / channel, no copy
            return np.ndarray(shape, dtype, buffer=buf, offset=offset, strides=strides)

        flags = view("<u2", 0, (P, 12), (PACKET_BYTES, 100))
        if (flags != 0xEEFF).any():
            j, k = (int(v[0]) for v in np.nonzero(flags != 0xEEFF))
            raise VelodyneError(f"packet {j}: block flag {int(flags[j, k]):#06x} is not 0xEEFF (an upper-block "
                                f"HDL-64 or not a Velodyne packet)")
        product = view("u1", 1205, (P,), (PACKET_BYTES,))
        same = product.min() == product.max()  # cheaper than unique for the usual one-product batch
        codes = (product[:1] if same else np.unique(product)) if self.forced is None else np.array([self.forced])
        if len(codes) != 1 or int(codes[0]) not in PRODUCTS:
            bad = [int(c) for c in codes if int(c) not in PRODUCTS] or [int(c) for c in codes]
            raise VelodyneError(f"unknown Velodyne product id {bad[0]:#04x} (known: "
                                + ", ".join(f"{c:#04x} {p.name}" for c, p in PRODUCTS.items()) + ")")
        modes = view("u1", 1204, (P,), (PACKET_BYTES,))
        modes = modes[:1] if modes.min() == modes.max() else np.unique(modes)
        if len(modes) != 1 or int(modes[0]) not in RETURN_MODES:
            raise VelodyneError(f"unknown return mode {int(modes[0]):#04x} (known: 0x37 strongest, 0x38 last, "
                                f"0x39 dual)")
        code, mode = int(codes[0]), int(modes[0])
        p, cal, res, fire_dt, lid, block_dt, tab = self._table(code)
        self.product, self.return_mode = p.name, RETURN_MODES[mode]
        dual = mode == 0x39
        n_ch = p.sequences * p.lasers  # channels of a block that carry data (32 on all supported products)
        d = view("<u2", 4, (P, 12, n_ch), (PACKET_BYTES, 100, 3))
        az = view("<u2", 2, (P, 12), (PACKET_BYTES, 100)).astype(np.float32) * np.float32(np.pi / 18000.0)
        # a firing block: every block, or the first of each pair in dual mode (last, strongest of one firing)
        firing = np.arange(12) // 2 if dual else np.arange(12)
        az_f = az[:, ::2] if dual else az
        gap = np.empty_like(az_f)
        gap[:, :-1] = np.mod(az_f[:, 1:] - az_f[:, :-1], np.float32(2 * np.pi))
        gap[:, -1] = gap[:, -2]
        # a step larger than a firing can turn (a stale or spliced block: seen in recorded VLP-32C packets) is not
        # the rotation: such a firing takes its packet's median step
        suspect = np.flatnonzero((gap > MAX_STEP_RATIO * gap.min(axis=1, keepdims=True) + np.float32(1e-4)).any(axis=1))
        if len(suspect):  # rare: only these packets pay for their median
            med = np.median(gap[suspect], axis=1, keepdims=True)
            gap[suspect] = np.where(gap[suspect] > MAX_STEP_RATIO * med + np.float32(1e-4), med, gap[suspect])
        if dual:
            gap = np.repeat(gap, 2, axis=1)
        keep = d > 0
        if dual:  # the second block of a pair repeats a return that is both the last and the strongest
            keep[:, 1::2] &= d[:, 1::2] != d[:, 0::2]
        idx = np.flatnonzero(keep)
        ch, pb = idx % n_ch, idx // n_ch  # channel in its block, (packet, block) flat
        # times: the packet stamp (µs past the hour) + firing block · block time + the firing's offset
        base = self._packet_times(view("<u4", 1200, (P,), (PACKET_BYTES,)), t_host)
        t_pb = (base[:, None] + firing[None, :] * block_dt).reshape(-1)
        t = t_pb[pb] + fire_dt[ch]
        azimuth = az.reshape(-1)[pb] + gap.reshape(-1)[pb] * tab["frac"][ch]  # the precise firing azimuth
        alpha = azimuth - tab["rot"][ch]
        dist = d.reshape(-1)[idx].astype(np.float32) * np.float32(res)
        if tab["corrected"]:
            dist += tab["dist"][ch]
        ca, sa = np.cos(alpha), np.sin(alpha)
        xyz = np.empty((len(idx), 3), np.float32)
        if tab["corrected"]:
            xy = dist * tab["cos_vert"][ch] - tab["vert_offset"][ch] * tab["sin_vert"][ch]
            ho = tab["horiz_offset"][ch]
            xyz[:, 0] = xy * ca + ho * sa
            xyz[:, 1] = -xy * sa + ho * ca
            xyz[:, 2] = dist * tab["sin_vert"][ch] + tab["vert_offset"][ch] * tab["cos_vert"][ch]
        else:
            xy = dist * tab["cos_vert"][ch]
            xyz[:, 0] = xy * ca
            xyz[:, 1] = -xy * sa
            xyz[:, 2] = dist * tab["sin_vert"][ch]
        inten = view("u1", 6, (P, 12, n_ch), (PACKET_BYTES, 100, 3)).reshape(-1)[idx].astype(np.float32)
        azimuth = np.where(azimuth >= np.float32(2 * np.pi), azimuth - np.float32(2 * np.pi), azimuth)
        return PacketPoints(t, xyz, inten, lid[ch], azimuth.astype(np.float64), None, P)

    def decode_each(self, payloads, t_host=None, errors: list[str] | None = None) -> PacketPoints:
        """As :meth:`decode_batch`, but a bad packet is dropped (its reason appended to ``errors``) and the
        others are kept."""
        try:
            return self.decode_batch(payloads, t_host)
        except VelodyneError:
            pass
        parts = []
        for j, p in enumerate(payloads):
            try:
                parts.append(self.decode(p, None if t_host is None else t_host[j]))
            except VelodyneError as e:
                if errors is not None:
                    errors.append(str(e).replace("packet 0", "packet", 1))
        return PacketPoints.concat(parts)


# ---------------------------------------------------------------- position packets: NMEA

@dataclass(frozen=True)
class NmeaFix:
    """One GNSS fix from an NMEA sentence."""

    t: float  # s, epoch UTC (RMC: date + time; GGA: time of day only, on the date given to the parser)
    lat: float  # deg
    lon: float  # deg
    height: float | None  # m, WGS84 ellipsoidal (GGA: altitude + geoid separation), None for RMC
    valid: bool  # RMC status A / GGA quality > 0
    quality: int  # GGA fix quality (RMC: 1 when valid)
    speed: float | None = None  # m/s (RMC)
    course: float | None = None  # deg true (RMC)
    sentence: str = ""


_NMEA = re.compile(rb"\$(GP|GN|GL)(RMC|GGA),[^\r\n*]*\*[0-9A-Fa-f]{2}")


def nmea_checksum_ok(sentence: str) -> bool:
    body, _, cs = sentence.lstrip("$").partition("*")
    c = 0
    for ch in body.encode():
        c ^= ch
    return len(cs) >= 2 and int(cs[:2], 16) == c


def _deg(v: str, hemi: str) -> float:
    x = float(v)
    deg = math.floor(x / 100.0)
    out = deg + (x - deg * 100.0) / 60.0
    return -out if hemi in ("S", "W") else out


def parse_nmea(sentence: str, date: datetime | None = None) -> NmeaFix | None:
    """``$GPRMC`` or ``$GPGGA`` (any talker) → :class:`NmeaFix`; None for another sentence, a bad checksum or
    empty fields."""
    if not nmea_checksum_ok(sentence):
        return None
    f = sentence.split("*")[0].split(",")
    kind = f[0][-3:]
    try:
        hh, mm, ss = int(f[1][0:2]), int(f[1][2:4]), float(f[1][4:])
        if kind == "RMC":
            d = f[9]
            yy = int(d[4:6])  # two digits: 80..99 are 1980..1999 (GPS time began in 1980)
            day = datetime((1900 if yy >= 80 else 2000) + yy, int(d[2:4]), int(d[0:2]), tzinfo=timezone.utc)
            t = day.timestamp() + hh * 3600 + mm * 60 + ss
            return NmeaFix(t, _deg(f[3], f[4]), _deg(f[5], f[6]), None, f[2] == "A", int(f[2] == "A"),
                           float(f[7]) * 0.514444 if f[7] else None, float(f[8]) if f[8] else None, sentence)
        if kind == "GGA":
            day = (date or datetime(1970, 1, 1, tzinfo=timezone.utc)).replace(hour=0, minute=0, second=0,
                                                                              microsecond=0)
            t = day.timestamp() + hh * 3600 + mm * 60 + ss
            q = int(f[6] or 0)
            # altitude above mean sea level + the geoid's separation = the WGS84 ellipsoidal height we use
            h = float(f[9]) + (float(f[11]) if len(f) > 11 and f[11] else 0.0) if f[9] else None
            return NmeaFix(t, _deg(f[2], f[3]), _deg(f[4], f[5]), h, q > 0, q, sentence=sentence)
    except (ValueError, IndexError):
        return None
    return None


def parse_position_packet(payload: bytes) -> NmeaFix | None:
    """A 512-byte Velodyne position packet → the fix of its NMEA sentence (``$GPRMC`` or ``$GPGGA``, from byte
    206); None where it holds none (no GPS connected) or the sentence fails its checksum."""
    if len(payload) != POSITION_BYTES:
        return None
    m = _NMEA.search(payload, 190)
    if m is None:
        return None
    return parse_nmea(m.group(0).decode("ascii", "replace"))
