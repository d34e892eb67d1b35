"""The one TF tree of every tool outside the bus (``bus_schema/README.md``, "Frames outside the bus").

    map ── drone/{drone} ── drone/{drone}/lidar

Frame names come from :data:`aerotwin.bus_schema.doc.TF_FRAMES` (the README is generated from it); the
rotations are the bus's Z·Y·X roll/pitch/yaw (``aerotwin.core.frames.rotation_zyx``) as unit quaternions.
"""

from __future__ import annotations

import numpy as np

from aerotwin.bus_schema.doc import TF_FRAMES

MAP, _DRONE, _LIDAR = (name for name, _parent, _what in TF_FRAMES)


def drone_frame(drone: str) -> str:
    return _DRONE.format(drone=drone)


def lidar_frame(drone: str) -> str:
    return _LIDAR.format(drone=drone)


def quaternion_zyx(rpy) -> np.ndarray:
    """(..., 3) roll, pitch, yaw (rad) → (..., 4) unit quaternions (x, y, z, w) of Rz(yaw)·Ry(pitch)·Rx(roll)."""
    rpy = np.asarray(rpy, np.float64)
    h = rpy * 0.5
    cr, sr = np.cos(h[..., 0]), np.sin(h[..., 0])
    cp, sp = np.cos(h[..., 1]), np.sin(h[..., 1])
    cy, sy = np.cos(h[..., 2]), np.sin(h[..., 2])
    return np.stack([sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy,
                     cr * cp * cy + sr * sp * sy], axis=-1)


def stamp(t: float) -> tuple[int, int]:
    """Seconds (float) → (sec, nanosec), nanoseconds in [0, 1e9): the timestamp of both Foxglove and ROS."""
    ns = int(round(float(t) * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def in_fleet(fleet: str | None, frame: str) -> str:
    """``frame`` of one fleet's tree: the name itself where a tool serves one fleet; ``{fleet}/{frame}`` where it serves
    several (each fleet's ``map`` is its own ENU around its own geographic zero, so two fleets' trees must not merge:
    ``city/map`` → ``city/drone/d0`` and ``farm/map`` → ``farm/drone/d0`` are two roots)."""
    return f"{fleet}/{frame}" if fleet else frame
