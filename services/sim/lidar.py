"""A rotating multi-channel LiDAR: the beam pattern, the presets, and batched ray casts in pybullet.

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
  (0, 0, +1).
* ``vlp16``: Velodyne VLP-16 datasheet: 16 channels, ±15°, 0.2° azimuth at 10 Hz, 100 m.
* ``rplidar-a2``: Slamtec RPLIDAR A2 (the paper's field sensor): 2D, 360°, 0.45°, 12 m, 10 Hz.
* ``os1-64``: Ouster OS1-64 datasheet: 64 channels, 45° vertical (±22.5°), 1024 × 10 Hz, 120 m.

Ray casts go to ``rayTestBatch`` in chunks of at most 16,383 rays: pybullet silently returns nothing
for a numpy batch of exactly 16,384 (measured with pybullet 3.2.7). Misses are dropped.
"""

from __future__ import annotations

import gc
from operator import itemgetter
from dataclasses import dataclass, replace

import numpy as np

MAX_RAYS_PER_BATCH = 16_383
_FRACTION = itemgetter(2)  # rayTestBatch result: (body, link, hit fraction, position, normal)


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


def rotate(v: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Rows of v (N, 3) rotated by r (3, 3): v @ r.T, column by column (numpy's matmul with an inner
    dimension of 3 is several times slower for large N)."""
    return v[:, 0:1] * r[:, 0] + v[:, 1:2] * r[:, 1] + v[:, 2:3] * r[:, 2]


def unit_vectors(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=1)


def _paper() -> LidarPattern:
    points_per_s, rotations_per_s, channels = 3000, 10.0, 16
    n_az = max(1, round(points_per_s / rotations_per_s / channels))  # 300 points per rotation → 19 steps
    return LidarPattern(channels, -15.0, 15.0, n_az, 10.0, rotations_per_s, mount_offset=(0.0, 0.0, 1.0), name="paper")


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


def rotation_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll) (the house convention, Z·Y·X)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


@dataclass
class RayCaster:
    """Batched ray casts against one pybullet client (each sim has its own DIRECT client)."""

    client: int
    num_threads: int = 1

    def cast(self, origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """Hit fraction along each ray in [0, 1]; 1.0 (exactly) for a miss. origins/ends (N, 3)."""
        import pybullet as p

        n = len(ends)
        frac = np.empty(n)
        if origins.shape != ends.shape:  # one origin for every ray
            full = np.empty_like(ends)
            full[:] = origins
            origins = full
        # pybullet answers with a tuple of tuples per ray (~10 objects each), freed right after reading
        # the hit fraction; letting the cyclic GC scan them costs more than the cast for large batches.
        gc_was_on = gc.isenabled()
        gc.disable()
        try:
            for s in range(0, n, MAX_RAYS_PER_BATCH):
                e = min(n, s + MAX_RAYS_PER_BATCH)
                res = p.rayTestBatch(origins[s:e], ends[s:e], numThreads=self.num_threads, physicsClientId=self.client)
                if len(res) != e - s:  # pybullet's silent failure mode: never let it pass as "all misses"
                    raise RuntimeError(f"rayTestBatch returned {len(res)} results for {e - s} rays")
                frac[s:e] = np.fromiter(map(_FRACTION, res), float, e - s)  # a miss has fraction 1.0
                del res
        finally:
            if gc_was_on:
                gc.enable()
        return frac
