"""A rotating multi-channel LiDAR: the beam pattern and the presets (pure data; the ray casts are the sim's).

A pattern is ``channels`` beams spread evenly over a vertical field of view, swept over a horizontal
field of view in ``n_azimuth`` steps per rotation. One scan is one full rotation, taken at one pose
(at 10 Hz the drone moves a few centimetres during a rotation; the sim ignores that smear).

Presets:

* ``paper``: the paper's Table 3 (AirSim settings): 16 channels, range 10 m, 3000 points/s,
  10 rotations/s, so 300 points per rotation → 19 azimuth steps × 16 channels. Table 3's
  "VerticalFOVLower 0 / VerticalFOVUpper 360" cannot be a vertical field of view; it is read as the
  horizontal sweep 0–360°. For the vertical field of view we take ±15°, the 16-channel sensor that
  AirSim's 16-channel default models (the Velodyne VLP-16), so that with a 10 m range the drone sees
  the walls beside it rather than only the ground below. Table 3's mount "(0, 0, −1)" is in AirSim's
  NED body frame (1 m *above* the vehicle); in our x-forward, y-left, z-up body frame that is
  (0, 0, +1). 3000 points/s over 16 channels is 187.5 columns/s, 18.75 per rotation at 10 rotations/s:
  the columns do not land on the same azimuths every rotation. The model keeps 19 evenly spaced columns
  and turns them by the firing phase at capture time, ``column_hz`` · t (in columns): with a 0.5 s step
  successive scans start 0.75 columns (14.2°) apart, four phases in turn. A fixed pattern would leave a
  pole straight ahead between two beams all the way in.
* ``vlp16``: Velodyne VLP-16 datasheet: 16 channels, ±15°, 0.2° azimuth at 10 Hz, 100 m.
* ``rplidar-a2``: Slamtec RPLIDAR A2 (the paper's field sensor): 2D, 360°, 0.45°, 12 m, 10 Hz.
* ``os1-64``: Ouster OS1-64 datasheet: 64 channels, 45° vertical (±22.5°), 1024 × 10 Hz, 120 m.

The patterns are pure data (numpy in, numpy out); the sim's ray casts live in ``aerotwin.sim.raycast``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class LidarPattern:
    """A rotating LiDAR's beam pattern and mounting (body frame: x forward, y left, z up)."""

    channels: int
    vfov_lower_deg: float
    vfov_upper_deg: float
    n_azimuth: int
    range_m: float
    rotation_hz: float = 10.0
    hfov_start_deg: float = 0.0
    hfov_end_deg: float = 360.0
    mount_offset: tuple = (0.0, 0.0, 0.0)
    mount_rpy: tuple = (0.0, 0.0, 0.0)
    min_range_m: float = 0.05
    name: str = "custom"
    column_hz: float = 0.0
    """columns fired per second (points/s ÷ channels), when the sensor's firing is not locked to its rotation:
    a scan captured at time t has its columns turned by frac(column_hz · t) of a column spacing
    (:meth:`azimuth_phase`); 0 = every rotation at the same azimuths."""

    def azimuth_phase(self, t: float) -> float:
        """rad: how far a rotation captured at sim time ``t`` is turned from :meth:`azimuths`."""
        if self.column_hz <= 0.0:
            return 0.0
        span = np.deg2rad(self.hfov_end_deg - self.hfov_start_deg)
        return float(span / self.n_azimuth * ((self.column_hz * t) % 1.0))

    @property
    def points_per_scan(self) -> int:
        return self.channels * self.n_azimuth

    def elevations(self) -> np.ndarray:
        """Beam elevation angles (rad), lowest first."""
        if self.channels == 1:
            return np.array([np.deg2rad(0.5 * (self.vfov_lower_deg + self.vfov_upper_deg))])
        return np.deg2rad(np.linspace(self.vfov_lower_deg, self.vfov_upper_deg, self.channels))

    def azimuths(self) -> np.ndarray:
        """Azimuth angles (rad) of one rotation; a full 360° sweep does not repeat its first angle."""
        span = self.hfov_end_deg - self.hfov_start_deg
        full = abs(span - 360.0) < 1e-9
        a = np.linspace(self.hfov_start_deg, self.hfov_end_deg, self.n_azimuth, endpoint=not full)
        return np.deg2rad(a)

    def angles(self) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth, elevation) per beam, (N,) each, azimuth-major (one column of channels per step)."""
        az, el = np.meshgrid(self.azimuths(), self.elevations(), indexing="ij")
        return az.ravel(), el.ravel()

    def directions(self) -> np.ndarray:
        """Unit beam directions in the sensor frame, (N, 3) float64."""
        az, el = self.angles()
        return unit_vectors(az, el)


def unit_vectors(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3) for azimuth/elevation angles (rad), x forward, y left, z up."""
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=1)


def _paper() -> LidarPattern:
    points_per_s, rotations_per_s, channels = 3000, 10.0, 16
    n_az = max(1, round(points_per_s / rotations_per_s / channels))  # 300 points per rotation → 19 steps
    return LidarPattern(channels, -15.0, 15.0, n_az, 10.0, rotations_per_s, mount_offset=(0.0, 0.0, 1.0), name="paper",
                        column_hz=points_per_s / channels)


PRESETS: dict[str, LidarPattern] = {
    "paper": _paper(),
    "vlp16": LidarPattern(16, -15.0, 15.0, 1800, 100.0, 10.0, mount_offset=(0.0, 0.0, 0.1), name="vlp16"),
    "rplidar-a2": LidarPattern(1, 0.0, 0.0, 800, 12.0, 10.0, mount_offset=(0.0, 0.0, 0.1), min_range_m=0.15,
                               name="rplidar-a2"),
    "os1-64": LidarPattern(64, -22.5, 22.5, 1024, 120.0, 10.0, mount_offset=(0.0, 0.0, 0.1), min_range_m=0.3,
                           name="os1-64"),
}


def preset(name: str, **overrides) -> LidarPattern:
    """A preset by name, with optional field overrides (``preset('vlp16', range_m=30)``)."""
    try:
        base = PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown LiDAR preset {name!r}; choose from {sorted(PRESETS)}") from None
    return replace(base, **overrides) if overrides else base
