"""The drone's obstacle rangers: six multizone time-of-flight sensors, one along each move axis (beyond
the paper, whose only sensor is the LiDAR).

    rays = RANGERS.directions()            # (6, Z, 3) unit vectors, body frame, ±x ±y ±z (ACTIONS order)
    off = RANGERS.offsets(ranges)          # (K, 3) the returns relative to the drone, body frame

Why. The paper LiDAR (1 m above the drone, ±15°, 19 columns, 10 m) cannot see the space a move sweeps:
nothing below 1.59 m under the drone, nor a 0.2 m street pole between two columns ~19° apart. Small drones
carry short-range obstacle sensors for exactly this (Bitcraze's Multi-ranger deck: five ToF rangers on the
Crazyflie's axes; DJI's omnidirectional obstacle sensing). The model is ST's VL53L5CX: 8 × 8 zones over a
45° × 45° field of view, 4 m range (datasheet). Sensor k looks along move k of ``bus_schema.ACTIONS``
from the drone's centre; zone (i, j) is cast as its centre ray, at tan-spaced angles. A zone reports the
distance to the first surface its ray meets, +inf where nothing lies within range.

The drone flies level and never yaws (heading east), so body and world axes agree; a reading on the bus
(``Scan.ranges``, ``Step.ranges``) is (6, Z) float32 in this order and needs nothing else to be placed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
"""The six move axes in ``bus_schema.ACTIONS`` order (+x, −x, +y, −y, +z, −z): sensor k looks along AXES[k]."""


@dataclass(frozen=True)
class RangerParams:
    """The rangers' constants (VL53L5CX datasheet)."""

    zones: int = 8
    """zones per side: an 8 × 8 grid."""
    fov_deg: float = 45.0
    """field of view per side, degrees."""
    range_m: float = 4.0
    """maximum range, m: more than a move sweeps ahead (C_step + radius + margin = 2.75 m)."""

    def directions(self) -> np.ndarray:
        """(6, zones², 3) unit ray directions, body frame, sensor k along ``AXES[k]``."""
        z = self.zones
        half = math.radians(self.fov_deg) / 2
        a = np.tan(np.linspace(-half, half, 2 * z + 1)[1::2])  # zone centres
        u, v = np.meshgrid(a, a, indexing="ij")
        fan = np.stack([np.ones(u.size), u.ravel(), v.ravel()], axis=1)
        fan /= np.linalg.norm(fan, axis=1, keepdims=True)
        out = np.empty((6, z * z, 3))
        for k in range(6):
            d = AXES[k]
            up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.5 else np.array([1.0, 0.0, 0.0])
            s = np.cross(d, up)
            s /= np.linalg.norm(s)
            out[k] = fan @ np.stack([d, s, np.cross(d, s)])
        return out

    def offsets(self, ranges: np.ndarray) -> np.ndarray:
        """(K, 3) float64: each finite reading of a (6, zones²) ``ranges`` as a point relative to the drone's
        centre (body frame). Raises ValueError on another shape."""
        r = np.asarray(ranges, np.float64)
        if r.shape != (6, self.zones * self.zones):
            raise ValueError(f"ranges must be (6, {self.zones * self.zones}), got {r.shape}")
        hit = np.isfinite(r)
        return self.rays[hit] * r[hit][:, None]

    @cached_property
    def rays(self) -> np.ndarray:
        """:meth:`directions`, computed once per instance (read-only)."""
        d = self.directions()
        d.flags.writeable = False
        return d


RANGERS = RangerParams()
