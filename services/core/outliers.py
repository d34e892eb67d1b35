"""Outlier removal (docs/design.md §4.7, the paper's 3.4.1), in both modes.

A point is removed when the mean distance to its ω nearest neighbours (itself excluded) exceeds a
threshold Ω:

* :func:`threshold_outlier_mask`: a fixed Ω, as in the paper;
* :func:`statistical_outlier_mask`: Ω = mean + k·std of those mean distances over the cloud, the
  convention of PCL's ``StatisticalOutlierRemoval`` (``convention="pcl"``: mean over ``mean_k``
  neighbours excluding the point, sample std, kept iff ≤ Ω) and of Open3D's
  ``remove_statistical_outlier`` (``convention="open3d"``: the ``mean_k`` neighbours include the
  point itself at distance 0, kept iff 0 < d < Ω).

Both return the (N,) bool mask of the points KEPT. Neighbours come from scipy's cKDTree, distances
in float64.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def mean_neighbour_distance(points: np.ndarray, k: int, include_self: bool = False) -> np.ndarray:
    """(N,) mean Euclidean distance of each point to its k nearest neighbours."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(pts)
    if n == 0:
        return np.zeros(0)
    kk = min(k if include_self else k + 1, n)
    d, _ = cKDTree(pts).query(pts, k=kk)
    d = d.reshape(n, kk)
    if include_self:
        return d.sum(axis=1) / k if kk == k else d.mean(axis=1)
    # The query point itself is among the results at distance 0 (with duplicates possibly another
    # point at 0 comes first: the same distances either way), so drop one zero column.
    return d[:, 1:].mean(axis=1) if kk > 1 else np.zeros(n)


def statistical_outlier_mask(points: np.ndarray, mean_k: int = 50, std_ratio: float = 1.0,
                             convention: str = "pcl") -> np.ndarray:
    """Kept points (N,) bool with Ω = mean + std_ratio · std of the mean neighbour distances."""
    if convention not in ("pcl", "open3d"):
        raise ValueError(f"convention must be 'pcl' or 'open3d', got {convention!r}")
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return np.ones(len(pts), bool)
    if convention == "pcl":
        md = mean_neighbour_distance(pts, mean_k)
        mean = md.sum() / len(md)
        var = (np.square(md).sum() - md.sum() ** 2 / len(md)) / (len(md) - 1)
        return md <= mean + std_ratio * np.sqrt(max(var, 0.0))
    md = mean_neighbour_distance(pts, mean_k, include_self=True)
    valid = md > 0
    mean = md[valid].sum() / valid.sum()
    std = np.sqrt(np.square(md[valid] - mean).sum() / (valid.sum() - 1))
    return valid & (md < mean + std_ratio * std)


def threshold_outlier_mask(points: np.ndarray, neighbours: int, omega: float) -> np.ndarray:
    """Kept points (N,) bool: mean distance to the ω = ``neighbours`` nearest ≤ Ω = ``omega`` (the paper)."""
    return mean_neighbour_distance(points, neighbours) <= omega
