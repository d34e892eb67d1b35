"""Scan → world points (DESIGN.md §2): p = x + R_body · (mount_offset + R_mount · s).

Attitudes are roll, pitch, yaw in radians applied Z·Y·X: R = Rz(yaw) · Ry(pitch) · Rx(roll).
"""

from __future__ import annotations

import numpy as np


def rotation_zyx(rpy: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll) for rpy = (roll, pitch, yaw): (3, 3) float64."""
    r, p, y = (float(a) for a in np.asarray(rpy, np.float64).reshape(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def sensor_origin(position: np.ndarray, attitude: np.ndarray, mount_offset: np.ndarray) -> np.ndarray:
    """World position of the sensor: x + R_body · mount_offset, (3,) float64."""
    return np.asarray(position, np.float64) + rotation_zyx(attitude) @ np.asarray(mount_offset, np.float64)


def scan_to_world(points: np.ndarray, position: np.ndarray, attitude: np.ndarray,
                  mount_offset: np.ndarray = np.zeros(3), mount_rpy: np.ndarray = np.zeros(3)) -> np.ndarray:
    """Sensor-frame points (N, 3) to world ENU (N, 3) float32 (computed in float64)."""
    s = np.asarray(points, np.float64).reshape(-1, 3)
    rb = rotation_zyx(attitude)
    rot = rb @ rotation_zyx(mount_rpy)
    t = np.asarray(position, np.float64) + rb @ np.asarray(mount_offset, np.float64)
    return (s @ rot.T + t).astype(np.float32)
