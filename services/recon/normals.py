"""Normals: an Open3D local-plane fit, then Eq. 8's orientation toward each point's own sensor origin.

The paper's Eq. 8 keeps v when v · (p − x) ≥ 0; docs/design.md §4.8 reads it the other way round, with the
normal facing the sensor, v · (x − p) ≥ 0: the outward convention Open3D's screened Poisson expects
(a surface is seen from outside, so the sensor lies on the outer side of it). One dot product per
point: linear time, against the minimum-spanning-tree propagation the paper timed at 4 h for 10⁴ points.
"""

from __future__ import annotations

import numpy as np


def estimate_normals(points: np.ndarray, k: int = 20) -> np.ndarray:
    """Unit normals (N,3) float64 of the local plane through each point's k nearest neighbours
    (Open3D's covariance fit). Their sign is arbitrary until :func:`orient_toward_origins`."""
    import open3d as o3d

    pts = np.ascontiguousarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros((0, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=max(3, min(int(k), len(pts)))))
    return np.asarray(pcd.normals).copy()


def orient_toward_origins(normals: np.ndarray, points: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """Eq. 8: flip each normal v so that v · (x − p) ≥ 0, x the sensor origin that point was seen from.

    ``origins`` is (N,3) (one origin per point) or (3,) (one sensor position for all)."""
    normals = np.asarray(normals, dtype=np.float64)
    w = np.asarray(origins, dtype=np.float64) - np.asarray(points, dtype=np.float64)  # toward the sensor
    flip = np.einsum("ij,ij->i", normals, np.broadcast_to(w, normals.shape)) < 0.0
    out = normals.copy()
    out[flip] *= -1.0
    return out


def orientation_agreement(normals: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of points whose normal points to the same side as the true normal (dot > 0)."""
    if len(normals) == 0:
        return float("nan")
    return float(np.mean(np.einsum("ij,ij->i", normals, truth) > 0.0))


def origins_for(points: np.ndarray, sources: np.ndarray, source_origins: np.ndarray, k: int = 1) -> np.ndarray:
    """Sensor origins for new points (WLOP output) from the nearest source point's origin.

    WLOP moves points but keeps them on the surface the sensors saw, so the nearest original point's
    sensor still lies on the outer side."""
    from scipy.spatial import cKDTree

    if len(sources) == 0:
        return np.zeros((len(points), 3))
    _, idx = cKDTree(sources).query(points, k=1)
    return np.asarray(source_origins, dtype=np.float64)[idx]
