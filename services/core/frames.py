"""Frames: the one rotation convention and scan → world (docs/design.md §2).

Attitudes are (roll, pitch, yaw) in radians applied Z·Y·X: R = Rz(yaw) · Ry(pitch) · Rx(roll), body frame
x forward, y left, z up, world frame local ENU. A sensor-frame point s lands at

    p = x + R_body · (mount_offset + R_mount · s)

and the sensor origin is x + R_body · mount_offset. The sim's LiDAR, the processor's scan placement, the
gym environment and the field adapters all use these functions, so the convention is written once.
"""

from __future__ import annotations

import numpy as np


def rotation_zyx(rpy) -> np.ndarray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll) for (..., 3) roll, pitch, yaw (rad) → (..., 3, 3) float64."""
    rpy = np.asarray(rpy, np.float64)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(rpy.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def rpy_from_rotation(R) -> np.ndarray:
    """Inverse of :func:`rotation_zyx` (pitch in [-π/2, π/2]): (..., 3, 3) → (..., 3)."""
    R = np.asarray(R, np.float64)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def rotate(v: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Rows of v (N, 3) rotated by r (3, 3), i.e. v @ r.T, column by column (numpy's matmul with an
    inner dimension of 3 is several times slower for large N)."""
    return v[:, 0:1] * r[:, 0] + v[:, 1:2] * r[:, 1] + v[:, 2:3] * r[:, 2]


def sensor_origin(position, attitude, mount_offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """World position of the sensor: x + R_body · mount_offset, (3,) float64."""
    return np.asarray(position, np.float64).reshape(3) + rotation_zyx(attitude) @ np.asarray(mount_offset, np.float64)


def scan_to_world(points, position, attitude, mount_offset=(0.0, 0.0, 0.0),
                  mount_rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Sensor-frame points (N, 3) → world ENU (N, 3) float32, computed in float64."""
    s = np.asarray(points, np.float64).reshape(-1, 3)
    rb = rotation_zyx(attitude)
    t = sensor_origin(position, attitude, mount_offset)
    return (rotate(s, rb @ rotation_zyx(mount_rpy)) + t).astype(np.float32)


def interpolate_pose(t_key, position, attitude, t) -> tuple[np.ndarray, np.ndarray]:
    """(positions (M, 3), roll-pitch-yaw (M, 3)) at times ``t`` on the straight line between the key poses
    around each (positions and the unwrapped angles linearly), clamped to the ends. ``t_key`` increasing."""
    tk = np.asarray(t_key, np.float64).reshape(-1)
    t = np.asarray(t, np.float64).reshape(-1)
    p = np.asarray(position, np.float64).reshape(-1, 3)
    a = np.unwrap(np.asarray(attitude, np.float64).reshape(-1, 3), axis=0)
    pos = np.stack([np.interp(t, tk, p[:, k]) for k in range(3)], 1)
    att = np.stack([np.interp(t, tk, a[:, k]) for k in range(3)], 1)
    return pos, att


def pose_corrections(t, old_position, old_attitude, t_key, new_position, new_attitude
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motions x ↦ R·x + d (R (M, 3, 3), d (M, 3)) that move what was placed with the body pose
    (``old_position``, ``old_attitude``) at each time ``t`` (increasing) to where a corrected trajectory puts
    it. Within the trajectory's keyframes (``t_key`` increasing) the new pose is interpolated between them;
    before the first and after the last, the correction at that end is held (the scans after the last
    keyframe move with it rather than onto it)."""
    t = np.asarray(t, np.float64).reshape(-1)
    tk = np.asarray(t_key, np.float64).reshape(-1)
    tc = np.clip(t, tk[0], tk[-1])
    new_p, new_a = interpolate_pose(tk, new_position, new_attitude, tc)
    old_p, old_a = interpolate_pose(t, old_position, old_attitude, tc)  # exact where tc == t (a knot)
    R = rotation_zyx(new_a) @ np.swapaxes(rotation_zyx(old_a), -1, -2)
    d = new_p - np.einsum("mij,mj->mi", R, old_p)
    return R, d


# ---------------------------------------------------------------- poses as 4 × 4 matrices (SE(3))

def pose_matrix(position, attitude) -> np.ndarray:
    """The 4 × 4 body → world transform of a position and a roll-pitch-yaw attitude (Z·Y·X)."""
    T = np.eye(4)
    T[:3, :3] = rotation_zyx(np.asarray(attitude, np.float64))
    T[:3, 3] = np.asarray(position, np.float64)
    return T


def pose_parts(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, roll-pitch-yaw) of a pose matrix: the inverse of :func:`pose_matrix`."""
    return np.array(T[:3, 3], np.float64), rpy_from_rotation(T[:3, :3])


def inverse_pose(T: np.ndarray) -> np.ndarray:
    """T⁻¹ of a rigid transform (the rotation transposed, not a general matrix inverse)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def rotation_angle(R: np.ndarray) -> float:
    """The angle (rad) of a rotation matrix (or of a pose's rotation part)."""
    return float(np.arccos(np.clip((np.trace(R[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def orthonormal_pose(T: np.ndarray) -> np.ndarray:
    """T with its rotation made exactly orthonormal, the nearest rotation by SVD (products of poses drift by 1e-10;
    KISS-ICP's Sophus aborts the process on a rotation that is not orthogonal to its tolerance)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.array(T, np.float64)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def transform_points(points, T: np.ndarray) -> np.ndarray:
    """Points (N, 3) moved by the 4 × 4 transform T, float64."""
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]
