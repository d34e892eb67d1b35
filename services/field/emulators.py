"""Emulated devices on pseudo-terminals (``os.openpty``) that speak the real protocols: an RPLIDAR A2
(our reading of Slamtec's protocol, the device's side) and a MAVLink flight controller (pymavlink's
encoder). Tests and demos (``aerotwin field --emulate``) connect the live adapters to them exactly
as to hardware: through a serial device path.
"""

from __future__ import annotations

import logging
import os
import select
import struct
import threading
import time
import tty
from typing import Callable

import numpy as np

from . import rplidar as rp

log = logging.getLogger(__name__)


def open_pty() -> tuple[int, str, int]:
    """(master fd, slave device path, slave fd); both ends raw so no byte is translated."""
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    path = os.ttyname(slave)
    return master, path, slave


def room_ranges(width: float = 6.0, depth: float = 4.0, cx: float = 0.5, cy: float = -0.3) -> Callable[[np.ndarray], np.ndarray]:
    """Distances (mm) from a sensor at the origin to the walls of an axis-aligned rectangular room
    (x in [cx − width/2, cx + width/2], y likewise), for device angles (deg, clockwise from x)."""

    def f(angles_deg: np.ndarray) -> np.ndarray:
        a = np.radians(angles_deg)
        dx, dy = np.cos(a), -np.sin(a)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(dx > 0, (cx + width / 2) / dx, (cx - width / 2) / dx)
            ty = np.where(dy > 0, (cy + depth / 2) / dy, (cy - depth / 2) / dy)
        t = np.fmin(np.where(np.isfinite(tx) & (tx > 0), tx, np.inf), np.where(np.isfinite(ty) & (ty > 0), ty, np.inf))
        return t * 1000.0

    return f


class _PtyDevice(threading.Thread):
    def __init__(self, name: str):
        super().__init__(name=name, daemon=True)
        self.master, self.path, self._slave = open_pty()
        self.stop_event = threading.Event()

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self.stop_event.is_set():
            _, w, _ = select.select([], [self.master], [], 0.2)
            if w:
                try:
                    n = os.write(self.master, view)
                except (BlockingIOError, InterruptedError):
                    continue
                view = view[n:]

    def close(self) -> None:
        self.stop_event.set()
        self.join(timeout=2.0)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


class RPLidarEmulator(_PtyDevice):
    """Answers GET_INFO, GET_HEALTH, SCAN, EXPRESS_SCAN, STOP, SET_MOTOR_PWM. Streams revolutions of
    ``samples_per_rev`` samples of ``ranges(angles_deg)`` at ``rev_hz``. ``corrupt`` is a set of
    frame indices (capsules in express mode, samples in standard mode) sent with a broken checksum /
    broken check bits, counting from 0 since the scan started."""

    def __init__(self, ranges: Callable[[np.ndarray], np.ndarray] | None = None, samples_per_rev: int = 384,
                 rev_hz: float = 10.0, corrupt: set[int] | None = None, serial: bytes = bytes(range(16))):
        super().__init__("rplidar-emulator")
        self.ranges = ranges or room_ranges()
        self.samples_per_rev = samples_per_rev
        self.rev_hz = rev_hz
        self.corrupt = set(corrupt or ())
        self.serial = serial
        self.mode: str | None = None  # None, 'scan' or 'express'
        self.pwm = 0
        self.frames_sent = 0
        self.revolutions_sent = 0

    def _handle(self, buf: bytearray) -> bytearray:
        while buf:
            if buf[0] != rp.SYNC:
                del buf[0]
                continue
            if len(buf) < 2:
                break
            cmd = buf[1]
            if cmd & 0x80 or cmd == rp.CMD_SET_MOTOR_PWM:  # commands with payload
                if len(buf) < 3 or len(buf) < 4 + buf[2]:
                    break
                size = buf[2]
                packet = bytes(buf[: 4 + size])
                del buf[: 4 + size]
                if rp.checksum(packet[:-1]) != packet[-1]:
                    log.warning("emulator: request %#x with a bad checksum ignored", cmd)
                    continue
                payload = packet[3:-1]
            else:
                del buf[:2]
                payload = b""
            self._command(cmd, payload)
        return buf

    def _command(self, cmd: int, payload: bytes) -> None:
        if cmd == rp.CMD_GET_INFO:
            self.write(rp.descriptor(20, 0, rp.TYPE_INFO) + bytes([0x28, 24, 1, 6]) + self.serial)
        elif cmd == rp.CMD_GET_HEALTH:
            self.write(rp.descriptor(3, 0, rp.TYPE_HEALTH) + bytes([0, 0, 0]))
        elif cmd == rp.CMD_SET_MOTOR_PWM:
            self.pwm = struct.unpack("<H", payload)[0]
        elif cmd in (rp.CMD_STOP, rp.CMD_RESET):
            self.mode = None
        elif cmd == rp.CMD_SCAN:
            self.write(rp.descriptor(5, 1, rp.TYPE_SCAN))
            self.mode, self.frames_sent = "scan", 0
        elif cmd == rp.CMD_EXPRESS_SCAN:
            self.write(rp.descriptor(84, 1, rp.TYPE_EXPRESS))
            self.mode, self.frames_sent = "express", 0

    def _revolution_bytes(self, first: bool) -> bytes:
        n = self.samples_per_rev
        step = 360.0 / n
        out = bytearray()
        if self.mode == "scan":
            angles = np.arange(n) * step
            dist = self.ranges(angles)
            for k in range(n):
                frame = bytearray(rp.encode_scan_sample(k == 0, 47, angles[k], dist[k]))
                if self.frames_sent in self.corrupt:
                    frame[1] &= 0xFE  # clear the check bit C
                out += frame
                self.frames_sent += 1
        else:  # 32 samples per capsule; offsets 0 so the sample angles are start + k·Δ/32
            for c in range(n // 32):
                start = (c * 32 * step) % 360.0
                angles = start + np.arange(32) * step
                frame = bytearray(rp.encode_capsule(start, first and c == 0, self.ranges(angles), np.zeros(32)))
                if self.frames_sent in self.corrupt:
                    frame[10] ^= 0x5A  # payload changed, checksum not
                out += frame
                self.frames_sent += 1
        return bytes(out)

    def run(self) -> None:
        buf = bytearray()
        first = True
        next_rev = time.monotonic()
        while not self.stop_event.is_set():
            r, _, _ = select.select([self.master], [], [], 0.005)
            if r:
                try:
                    buf += os.read(self.master, 4096)
                except OSError:
                    return
                was = self.mode
                buf = self._handle(buf)
                if self.mode != was:
                    first, next_rev = True, time.monotonic()
            if self.mode and time.monotonic() >= next_rev:
                self.write(self._revolution_bytes(first))
                self.revolutions_sent += 1
                first = False
                next_rev += 1.0 / self.rev_hz


class MavlinkEmulator(_PtyDevice):
    """A flight controller (system id ``sysid``) sending HEARTBEAT, GPS_RAW_INT, GLOBAL_POSITION_INT
    and ATTITUDE at ``rate`` Hz along ``trajectory(k) -> (lat, lon, alt_amsl, (roll, pitch, yaw) NED,
    (vn, ve, vd))`` for message set k = 0 … ``count`` − 1. ``fix_lost`` is a range of k with fix_type 1
    (no fix); ``foreign`` a set of k after which a second system (id ``foreign_sysid``) sends a
    GLOBAL_POSITION_INT of a far-away position."""

    def __init__(self, trajectory: Callable[[int], tuple], count: int, rate: float = 50.0, sysid: int = 1,
                 fix_lost: range = range(0), foreign: set[int] | None = None, foreign_sysid: int = 42,
                 start_delay: float = 0.3):
        super().__init__("mavlink-emulator")
        from pymavlink.dialects.v20 import common as mavlink2

        self._mod = mavlink2
        self.trajectory, self.count, self.rate = trajectory, count, rate
        self.fix_lost, self.foreign = fix_lost, set(foreign or ())
        self.start_delay = start_delay
        self.mav = mavlink2.MAVLink(self, srcSystem=sysid, srcComponent=1)
        self.foreign_mav = mavlink2.MAVLink(self, srcSystem=foreign_sysid, srcComponent=1)
        self.sent = 0
        self.done = threading.Event()

    def run(self) -> None:
        m = self._mod
        if self.stop_event.wait(self.start_delay):
            return
        for k in range(self.count):
            if self.stop_event.is_set():
                return
            lat, lon, alt, rpy, vel = self.trajectory(k)
            ms = int(k * 1000 / self.rate)
            fix = 1 if k in self.fix_lost else 3
            if k % 10 == 0:
                self.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, m.MAV_STATE_ACTIVE)
            self.mav.gps_raw_int_send(ms * 1000, fix, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                      int(round(alt * 1000)), 80, 120, 0, 0, 12 if fix >= 3 else 0)
            self.mav.attitude_send(ms, float(rpy[0]), float(rpy[1]), float(rpy[2]), 0.0, 0.0, 0.0)
            self.mav.global_position_int_send(ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                              int(round(alt * 1000)), int(round(vel[0] * 100)),
                                              int(round(vel[1] * 100)), int(round(vel[2] * 100)), 0)
            self.sent += 1
            if k in self.foreign:
                self.foreign_mav.global_position_int_send(ms, int((lat + 0.5) * 1e7), int(lon * 1e7), int(alt * 1000),
                                                          0, 0, 0, 0, 0)
            time.sleep(1.0 / self.rate)
        self.done.set()


def circle_trajectory(geo_zero, radius: float = 20.0, height: float = 30.0, rate: float = 50.0, period: float = 60.0,
                      baro_bias: float = 3.0) -> Callable[[int], tuple]:
    """A drone on a horizontal circle around the zero (for demos and tests); the first second sits on
    the ground (the zeroing), with the flight controller's altitude biased by ``baro_bias`` m."""
    from .geodesy import enu_to_geodetic

    def f(k: int) -> tuple:
        t = k / rate
        if t < 1.0:
            e, n, u, yaw_enu, v = radius, 0.0, 0.0, np.pi / 2, (0.0, 0.0, 0.0)
        else:
            w = 2 * np.pi / period
            ph = w * (t - 1.0)
            up = min(height, 5.0 * (t - 1.0))
            e, n, u = radius * np.cos(ph), radius * np.sin(ph), up
            yaw_enu = ph + np.pi / 2
            v = (radius * w * np.cos(ph), -radius * w * np.sin(ph), 0.0)  # (north, east, down)
        lat, lon, h = enu_to_geodetic(np.array([e, n, u]), geo_zero)
        yaw_ned = np.pi / 2 - yaw_enu
        return float(lat), float(lon), float(h) + baro_bias, (0.0, 0.0, float(yaw_ned)), v

    return f
