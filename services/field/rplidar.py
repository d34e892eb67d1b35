"""Slamtec RPLIDAR A-series serial protocol (A2), from Slamtec's published "RPLIDAR Interface
Protocol and Application Notes": our own implementation over pyserial.

Requests are ``0xA5 cmd [size payload… checksum]`` (checksum: XOR of every byte before it).
A response starts with a 7-byte descriptor ``0xA5 0x5A`` + 30-bit length | 2-bit send mode + type.

* SCAN (0x20) answers with 5-byte samples; their integrity check is the pair of start bits
  (S and ¬S) and the check bit C = 1 — a sample failing it is a bad frame.
* EXPRESS_SCAN (0x82, legacy mode) answers with 84-byte capsules carrying an 8-bit XOR checksum
  of bytes 2..83 split over the two sync bytes; a capsule failing it is dropped and counted, and the
  reader re-synchronises on the next sync nibbles. A capsule's 32 angles need the next capsule's
  start angle, so decoding lags one capsule.

Samples are gathered into revolutions (a new one starts at each sample with S = 1, or when the
angle wraps). Angles are clockwise seen from above (the device's convention); :func:`revolution_points`
turns a revolution into points of our sensor frame (x forward, y left, z up, z = 0).
"""

from __future__ import annotations

import logging
import struct
import time
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

log = logging.getLogger(__name__)

SYNC = 0xA5
SYNC2 = 0x5A
CMD_STOP = 0x25
CMD_RESET = 0x40
CMD_SCAN = 0x20
CMD_EXPRESS_SCAN = 0x82
CMD_GET_INFO = 0x50
CMD_GET_HEALTH = 0x52
CMD_SET_MOTOR_PWM = 0xF0

TYPE_INFO = 0x04
TYPE_HEALTH = 0x06
TYPE_SCAN = 0x81
TYPE_EXPRESS = 0x82

SCAN_SAMPLE_BYTES = 5
CAPSULE_BYTES = 84
HEALTH_STATUS = {0: "good", 1: "warning", 2: "error"}


class FrameError(ValueError):
    """A response or sample that fails the protocol's integrity check."""


class ChecksumError(FrameError):
    """An express-scan capsule whose XOR checksum does not match."""


# ---------------------------------------------------------------- encoding / decoding (pure)

def checksum(data: bytes) -> int:
    c = 0
    for b in data:
        c ^= b
    return c


def request(cmd: int, payload: bytes = b"") -> bytes:
    """One request packet; commands with a payload carry size and checksum."""
    if not payload:
        return bytes([SYNC, cmd])
    body = bytes([SYNC, cmd, len(payload)]) + bytes(payload)
    return body + bytes([checksum(body)])


def descriptor(length: int, mode: int, dtype: int) -> bytes:
    return bytes([SYNC, SYNC2]) + struct.pack("<I", (length & 0x3FFFFFFF) | (mode << 30)) + bytes([dtype])


def parse_descriptor(b: bytes) -> tuple[int, int, int]:
    """7 bytes → (length, send mode, data type)."""
    if len(b) != 7 or b[0] != SYNC or b[1] != SYNC2:
        raise FrameError(f"bad response descriptor {bytes(b).hex()}")
    v = struct.unpack("<I", b[2:6])[0]
    return v & 0x3FFFFFFF, v >> 30, b[6]


def encode_scan_sample(start: bool, quality: int, angle_deg: float, distance_mm: float) -> bytes:
    a = int(round(angle_deg * 64.0)) & 0x7FFF
    d = int(round(distance_mm * 4.0)) & 0xFFFF
    b0 = ((quality & 0x3F) << 2) | ((0 if start else 1) << 1) | (1 if start else 0)
    return bytes([b0, ((a & 0x7F) << 1) | 1, a >> 7]) + struct.pack("<H", d)


def decode_scan_sample(b: bytes) -> tuple[bool, int, float, float]:
    """5 bytes → (start flag, quality, angle deg, distance mm); FrameError when the check bits fail."""
    s, ns, c = b[0] & 1, (b[0] >> 1) & 1, b[1] & 1
    if s == ns or c != 1:
        raise FrameError(f"scan sample check bits fail ({bytes(b).hex()})")
    angle_q6 = (b[1] >> 1) | (b[2] << 7)
    dist_q2 = b[3] | (b[4] << 8)
    return bool(s), b[0] >> 2, angle_q6 / 64.0, dist_q2 / 4.0


@dataclass
class Capsule:
    start_angle: float  # deg
    start: bool  # S flag: first capsule of a new scan
    distances: np.ndarray  # (32,) mm, 0 = no return
    offsets: np.ndarray  # (32,) deg, the per-sample angle compensation dθ


def encode_capsule(start_angle_deg: float, start: bool, distances_mm, offsets_deg) -> bytes:
    """An 84-byte express capsule (the emulator's side of :func:`decode_capsule`)."""
    a = int(round(start_angle_deg * 64.0)) & 0x7FFF
    body = bytearray(struct.pack("<H", a | (0x8000 if start else 0)))
    d = np.asarray(distances_mm, float)
    o = np.round(np.asarray(offsets_deg, float) * 8.0).astype(int) & 0x3F  # 6-bit two's complement, q3
    for k in range(16):
        d1, d2 = int(round(d[2 * k])) & 0x3FFF, int(round(d[2 * k + 1])) & 0x3FFF
        o1, o2 = int(o[2 * k]), int(o[2 * k + 1])
        body += struct.pack("<HH", (d1 << 2) | (o1 >> 4), (d2 << 2) | (o2 >> 4))
        body.append((o1 & 0x0F) | ((o2 & 0x0F) << 4))
    c = checksum(body)
    return bytes([0xA0 | (c & 0x0F), 0x50 | (c >> 4)]) + bytes(body)


def decode_capsule(b: bytes) -> Capsule:
    if len(b) != CAPSULE_BYTES or (b[0] >> 4) != 0xA or (b[1] >> 4) != 0x5:
        raise FrameError(f"express capsule sync nibbles missing ({bytes(b[:2]).hex()})")
    want = (b[0] & 0x0F) | ((b[1] & 0x0F) << 4)
    got = checksum(b[2:])
    if want != got:
        raise ChecksumError(f"express capsule checksum {got:#04x} != {want:#04x}")
    sa = b[2] | (b[3] << 8)
    dist = np.empty(32)
    offs = np.empty(32)
    for k in range(16):
        da1, da2 = struct.unpack_from("<HH", b, 4 + 5 * k)
        ob = b[4 + 5 * k + 4]
        for j, (da, lo) in enumerate(((da1, ob & 0x0F), (da2, ob >> 4))):
            q3 = lo | ((da & 0x3) << 4)
            if q3 & 0x20:
                q3 -= 64
            dist[2 * k + j] = da >> 2
            offs[2 * k + j] = q3 / 8.0
    return Capsule((sa & 0x7FFF) / 64.0, bool(sa & 0x8000), dist, offs)


def capsule_samples(cur: Capsule, nxt: Capsule | None, diff: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The 32 samples of ``cur`` (needs the next capsule's start angle, or the angle step ``diff`` a
    capsule spans when the next one was lost): angles deg in [0, 360), distances mm."""
    if nxt is not None:
        diff = (nxt.start_angle - cur.start_angle) % 360.0
    k = np.arange(32)
    angles = (cur.start_angle + diff / 32.0 * k - cur.offsets) % 360.0
    return angles, cur.distances.copy()


def revolution_points(angles_deg, distances_mm, min_range_m: float = 0.15, max_range_m: float = 16.0) -> np.ndarray:
    """One revolution → (N, 3) float32 points in the sensor frame (x forward, y left, z up).
    The device's angle grows clockwise seen from above, so y = −d·sin θ. Zero distances are misses."""
    a = np.radians(np.asarray(angles_deg, float))
    d = np.asarray(distances_mm, float) / 1000.0
    keep = (d >= min_range_m) & (d <= max_range_m)
    a, d = a[keep], d[keep]
    return np.stack([d * np.cos(a), -d * np.sin(a), np.zeros_like(d)], axis=1).astype(np.float32)


class RevolutionAssembler:
    """Samples in → complete revolutions out (angles deg, distances mm)."""

    def __init__(self, min_samples: int = 20):
        self.min_samples = min_samples
        self._a: list[float] = []
        self._d: list[float] = []
        self._last = -1.0

    def add(self, start: bool, angle: float, dist: float) -> tuple[np.ndarray, np.ndarray] | None:
        out = None
        wrapped = self._last >= 0 and angle + 180.0 < self._last
        if (start or wrapped) and len(self._a) >= self.min_samples:
            out = (np.asarray(self._a), np.asarray(self._d))
        if start or wrapped:
            self._a, self._d = [], []
        self._a.append(angle)
        self._d.append(dist)
        self._last = angle
        return out


# ---------------------------------------------------------------- the device over serial

@dataclass
class LidarStats:
    samples: int = 0
    revolutions: int = 0
    bad_frames: int = 0  # scan samples failing the check bits
    bad_checksums: int = 0  # express capsules failing the checksum
    resyncs: int = 0  # bytes skipped to find the next frame
    last_error: str = ""
    extra: dict = field(default_factory=dict)


class RPLidar:
    """An RPLIDAR A2 on a serial port (115200 baud for the A2M8). ``port`` may be an open serial-like
    object (tests) or a device path."""

    def __init__(self, port, baudrate: int = 115200, timeout: float = 1.0, stats: LidarStats | None = None):
        if isinstance(port, str):
            import serial

            port = serial.Serial(port, baudrate=baudrate, timeout=timeout)
        self.ser = port
        self.stats = stats if stats is not None else LidarStats()  # kept across reconnects

    # -- low level
    def _read(self, n: int) -> bytes:
        data = b""
        deadline = time.monotonic() + max(1.0, float(getattr(self.ser, "timeout", 1.0) or 1.0))
        while len(data) < n:
            chunk = self.ser.read(n - len(data))
            if chunk:
                data += chunk
            elif time.monotonic() > deadline:
                raise TimeoutError(f"RPLIDAR: {len(data)} of {n} bytes before timeout")
        return data

    def send(self, cmd: int, payload: bytes = b"") -> None:
        self.ser.write(request(cmd, payload))
        self.ser.flush()

    def _descriptor(self) -> tuple[int, int, int]:
        # skip anything before the descriptor's sync pair (left-over scan data after a stop)
        skipped = 0
        b = self._read(1)
        while True:
            if b[0] == SYNC:
                b2 = self._read(1)
                if b2[0] == SYNC2:
                    break
                b = b2
            else:
                b = self._read(1)
            skipped += 1
            if skipped > 4096:
                raise FrameError("no response descriptor within 4096 bytes")
        return parse_descriptor(bytes([SYNC, SYNC2]) + self._read(5))

    def get_info(self) -> dict:
        self.send(CMD_GET_INFO)
        length, _, dtype = self._descriptor()
        if dtype != TYPE_INFO or length != 20:
            raise FrameError(f"GET_INFO: unexpected response type {dtype:#x} length {length}")
        raw = self._read(20)
        return {"model": raw[0], "firmware": f"{raw[2]}.{raw[1]:02d}", "hardware": raw[3], "serial": raw[4:].hex().upper()}

    def get_health(self) -> tuple[str, int]:
        self.send(CMD_GET_HEALTH)
        length, _, dtype = self._descriptor()
        if dtype != TYPE_HEALTH or length != 3:
            raise FrameError(f"GET_HEALTH: unexpected response type {dtype:#x} length {length}")
        raw = self._read(3)
        return HEALTH_STATUS.get(raw[0], f"unknown({raw[0]})"), raw[1] | (raw[2] << 8)

    def start_motor(self, pwm: int = 660) -> None:
        """The A2's motor runs with DTR low (MOTOCTL) and at the PWM duty set by SET_MOTOR_PWM."""
        try:
            self.ser.dtr = False
        except Exception:  # a pseudo-terminal has no modem lines
            pass
        self.send(CMD_SET_MOTOR_PWM, struct.pack("<H", pwm))

    def stop(self) -> None:
        self.send(CMD_STOP)
        time.sleep(0.002)  # the protocol asks for ≥1 ms before the next request
        try:
            self.ser.reset_input_buffer()
        except Exception:
            pass

    def stop_motor(self) -> None:
        self.send(CMD_SET_MOTOR_PWM, struct.pack("<H", 0))
        try:
            self.ser.dtr = True
        except Exception:
            pass

    def _bad(self, kind: str, err: Exception) -> None:
        setattr(self.stats, kind, getattr(self.stats, kind) + 1)
        self.stats.last_error = str(err)
        n = getattr(self.stats, kind)
        if n <= 3 or n % 100 == 0:  # one clear line, not a flood
            log.warning("RPLIDAR %s #%d: %s", kind.replace("_", " ").rstrip("s"), n, err)

    # -- scanning
    def iter_revolutions(self, express: bool = True, stop_event=None) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        """Start a scan and yield ``(t_unix, angles_deg, distances_mm)`` per revolution; t is the time
        the revolution's first sample arrived. Bad frames are counted in :attr:`stats` and skipped."""
        asm = RevolutionAssembler()
        if express:
            self.send(CMD_EXPRESS_SCAN, bytes(5))
            length, _, dtype = self._descriptor()
            if dtype != TYPE_EXPRESS or length != CAPSULE_BYTES:
                raise FrameError(f"EXPRESS_SCAN: unexpected response type {dtype:#x} length {length}")
            samples = self._express_samples(stop_event)
        else:
            self.send(CMD_SCAN)
            length, _, dtype = self._descriptor()
            if dtype != TYPE_SCAN or length != SCAN_SAMPLE_BYTES:
                raise FrameError(f"SCAN: unexpected response type {dtype:#x} length {length}")
            samples = self._standard_samples(stop_event)
        t_rev = time.time()
        for start, angle, dist in samples:
            self.stats.samples += 1
            rev = asm.add(start, angle, dist)
            if rev is not None:
                self.stats.revolutions += 1
                yield t_rev, rev[0], rev[1]
                t_rev = time.time()

    def _standard_samples(self, stop_event):
        buf = b""
        while stop_event is None or not stop_event.is_set():
            try:
                buf += self._read(SCAN_SAMPLE_BYTES - len(buf))
            except TimeoutError:
                return
            try:
                s, _q, a, d = decode_scan_sample(buf)
                buf = b""
                yield s, a, d
            except FrameError as e:
                self._bad("bad_frames", e)
                buf = buf[1:]  # slide one byte to re-synchronise
                self.stats.resyncs += 1

    def _express_samples(self, stop_event):
        prev: Capsule | None = None
        last_diff: float | None = None
        buf = b""
        while stop_event is None or not stop_event.is_set():
            try:
                buf += self._read(CAPSULE_BYTES - len(buf))
            except TimeoutError:
                return
            try:
                cap = decode_capsule(buf)
            except ChecksumError as e:
                self._bad("bad_checksums", e)
                buf = b""
                if prev is not None and last_diff is not None:  # the lost capsule's start: prev + the usual span
                    angles, dists = capsule_samples(prev, None, last_diff)
                    for k in range(32):
                        yield (prev.start and k == 0), float(angles[k]), float(dists[k])
                prev = None
                continue
            except FrameError as e:
                self._bad("bad_frames", e)
                # re-synchronise: the next 0xA? 0x5? pair
                i = next((k for k in range(1, len(buf) - 1) if buf[k] >> 4 == 0xA and buf[k + 1] >> 4 == 0x5), None)
                self.stats.resyncs += 1
                buf = buf[i:] if i is not None else buf[-1:]
                continue
            buf = b""
            if prev is not None:  # prev's angles run up to cap's start angle
                last_diff = (cap.start_angle - prev.start_angle) % 360.0
                angles, dists = capsule_samples(prev, cap)
                for k in range(32):
                    yield (prev.start and k == 0), float(angles[k]), float(dists[k])
            prev = cap

    def close(self) -> None:
        try:
            self.ser.close()
        except Exception:
            pass
