"""Flight-controller telemetry over MAVLink (pymavlink): GPS, attitude, altitude → our telemetry.

:class:`TelemetryTracker` is the core (decoded messages in, telemetry samples out, no I/O):

* only messages from the flight controller's system id are used; others (a second vehicle on the
  same radio, a ground station) are counted and logged once per foreign id;
* GPS_RAW_INT gives the fix; below a 3D fix the position is not trusted: the loss is logged and
  counted, samples are held back until the fix returns (the flight goes on, nothing accepted is
  touched);
* GLOBAL_POSITION_INT gives lat/lon/altitude/velocity (NED), ATTITUDE gives roll/pitch/yaw (body
  FRD in NED); both are turned into our frames (ENU world, FLU body) around the geographic zero;
* the operator's one-time altitude zeroing (:class:`~aerotwin.field.geodesy.AltitudeZero`) is done
  on the first position with a good fix unless done explicitly before.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from .geodesy import AltitudeZero, attitude_ned_to_enu, geodetic_to_enu, ned_to_enu

log = logging.getLogger(__name__)

# MAVLink GPS_FIX_TYPE → NMEA GGA quality (our Telemetry.fix): 0 none, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float
FIX_TO_NMEA = {0: 0, 1: 0, 2: 1, 3: 1, 4: 2, 5: 5, 6: 4, 7: 1, 8: 1}
GPS_FIX_3D = 3


@dataclass
class TelemetrySample:
    t: float
    position: np.ndarray  # (3,) ENU m
    attitude: np.ndarray  # (3,) roll, pitch, yaw rad (FLU in ENU, Z·Y·X)
    velocity: np.ndarray  # (3,) ENU m/s
    fix: int  # NMEA GGA quality


@dataclass
class TrackerStats:
    accepted: int = 0
    foreign_sysid: int = 0
    fix_lost: int = 0  # fix-loss events
    held_no_fix: int = 0  # positions held back while the fix was lost
    bad_data: int = 0
    last_error: str = ""
    foreign_ids: set = field(default_factory=set)


class TelemetryTracker:
    def __init__(self, geo_zero, sysid: int = 1, altitude: AltitudeZero | None = None, min_fix_type: int = GPS_FIX_3D):
        self.geo_zero = tuple(float(v) for v in geo_zero)
        self.sysid = int(sysid)
        self.altitude = altitude if altitude is not None else AltitudeZero(self.geo_zero[2])
        self.min_fix_type = int(min_fix_type)
        self.stats = TrackerStats()
        self.fix_type: int | None = None  # unknown until the first GPS_RAW_INT
        self.attitude: np.ndarray | None = None
        self.fix_ok = True

    def _report(self, text: str) -> None:
        self.stats.last_error = text
        log.warning("%s", text)

    def feed(self, msg: Any, t: float) -> TelemetrySample | None:
        """One decoded pymavlink message (``get_type()``, ``get_srcSystem()``) → a sample or None."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.stats.bad_data += 1
            if self.stats.bad_data <= 3:
                self._report(f"MAVLink: undecodable bytes #{self.stats.bad_data}")
            return None
        src = msg.get_srcSystem()
        if src != self.sysid:
            self.stats.foreign_sysid += 1
            if src not in self.stats.foreign_ids:
                self.stats.foreign_ids.add(src)
                self._report(f"MAVLink: ignoring {kind} from system id {src} (flight controller is {self.sysid})")
            return None
        if kind == "GPS_RAW_INT":
            self._on_fix(int(msg.fix_type), t)
        elif kind == "ATTITUDE":
            self.attitude = attitude_ned_to_enu(np.array([msg.roll, msg.pitch, msg.yaw], float))
        elif kind == "GLOBAL_POSITION_INT":
            return self._on_position(msg, t)
        return None

    def _on_fix(self, fix_type: int, t: float) -> None:
        self.fix_type = fix_type
        ok = fix_type >= self.min_fix_type
        if self.fix_ok and not ok:
            self.stats.fix_lost += 1
            self._report(f"GPS fix lost at t={t:.3f} (fix_type {fix_type}); holding positions and scans until it returns")
        elif ok and not self.fix_ok:
            log.info("GPS fix back at t=%.3f (fix_type %d)", t, fix_type)
        self.fix_ok = ok

    def _on_position(self, msg: Any, t: float) -> TelemetrySample | None:
        if self.fix_type is None or not self.fix_ok or self.attitude is None:
            if self.fix_type is not None and not self.fix_ok:
                self.stats.held_no_fix += 1
            return None
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3  # deg, deg, m (AMSL)
        if not self.altitude.zeroed:
            off = self.altitude.zero(alt)
            log.info("altitude zeroed: measured %.2f m on the ground → %.2f m (offset %+.2f m)", alt,
                     self.altitude.ground_height, off)
        h = float(self.altitude.apply(alt))
        pos = geodetic_to_enu(lat, lon, h, self.geo_zero)
        vel = ned_to_enu(np.array([msg.vx, msg.vy, msg.vz], float) * 0.01)
        self.stats.accepted += 1
        return TelemetrySample(t, pos, self.attitude.copy(), vel, FIX_TO_NMEA.get(self.fix_type, 1))


@dataclass
class TelemetryBlock:
    """K consecutive accepted samples as arrays (a ``Telemetry`` block's fields)."""

    times: np.ndarray  # (K,) strictly increasing
    position: np.ndarray  # (K, 3)
    attitude: np.ndarray  # (K, 3)
    velocity: np.ndarray  # (K, 3)
    fix: int


class TelemetryBlocker:
    """Samples in, blocks out (telemetry at sensor rate without a message per sample). A block closes when
    its first sample is ``block_s`` old (sample time), when the fix quality changes (one ``fix`` per block),
    before a sample that is not newer than the last (a block's times strictly increase), or on
    :meth:`flush` — called before each scan, so the pose at its capture time is on the bus before it."""

    def __init__(self, block_s: float = 0.05):
        self.block_s = float(block_s)
        self._rows: list[TelemetrySample] = []

    def add(self, s: TelemetrySample) -> list[TelemetryBlock]:
        out = []
        if self._rows and (s.fix != self._rows[0].fix or not s.t > self._rows[-1].t):
            out.append(self.flush())
        self._rows.append(s)
        if self._rows[-1].t - self._rows[0].t >= self.block_s:
            out.append(self.flush())
        return [b for b in out if b is not None]

    def flush(self) -> TelemetryBlock | None:
        rows, self._rows = self._rows, []
        if not rows:
            return None
        return TelemetryBlock(np.array([r.t for r in rows], float), np.array([r.position for r in rows], float),
                              np.array([r.attitude for r in rows], float), np.array([r.velocity for r in rows], float),
                              rows[0].fix)


def connect(device: str, baud: int = 57600):
    """A pymavlink connection (serial device path, or 'udpin:0.0.0.0:14550' etc.)."""
    from pymavlink import mavutil

    return mavutil.mavlink_connection(device, baud=baud, source_system=255, dialect="common", autoreconnect=True)


def iter_telemetry(conn, tracker: TelemetryTracker, stop_event=None, timeout: float = 0.5) -> Iterator[TelemetrySample]:
    """Read ``conn`` until ``stop_event`` is set; yield each accepted sample (UNIX arrival time)."""
    while stop_event is None or not stop_event.is_set():
        msg = conn.recv_match(blocking=True, timeout=timeout)
        if msg is None:
            continue
        sample = tracker.feed(msg, time.time())
        if sample is not None:
            yield sample
