"""Screened Poisson reconstruction (Open3D) of oriented points, trimmed by density, cropped to a tile."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray   # (V,3) float64
    triangles: np.ndarray  # (T,3) int64, counter-clockwise seen from outside
    normals: np.ndarray    # (V,3) float64 unit vertex normals

    def __len__(self) -> int:
        return len(self.triangles)


def screened_poisson(points: np.ndarray, normals: np.ndarray, depth: int = 8, scale: float = 1.1,
                     density_quantile: float = 0.0, n_threads: int = 1, max_gap: float | None = None,
                     support: np.ndarray | None = None) -> Mesh:
    """Open3D's screened Poisson (Kazhdan & Hoppe 2013) of points with outward normals.

    Poisson closes every surface, inventing sheets where no point was seen. Two trims remove them:
    vertices farther than ``max_gap`` from every ``support`` point (default: the input points),
    i.e. where the data's density is zero at that scale; and vertices whose Poisson density (Open3D's
    second return: how many samples support them) is below the ``density_quantile`` of all."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(depth), scale=float(scale), linear_fit=False, n_threads=int(n_threads))
    dens = np.asarray(dens)
    drop = np.zeros(len(dens), bool)
    if len(dens) and density_quantile > 0:
        drop |= dens < np.quantile(dens, density_quantile)
    if max_gap is not None and len(dens):
        from scipy.spatial import cKDTree

        ref = np.asarray(points if support is None else support, dtype=np.float64)
        gap = cKDTree(ref).query(np.asarray(mesh.vertices), distance_upper_bound=float(max_gap))[0]
        drop |= ~np.isfinite(gap)
    if drop.any():
        mesh.remove_vertices_by_mask(drop)
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return Mesh(np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).astype(np.int64),
                np.asarray(mesh.vertex_normals).copy())


def crop_xy(mesh: Mesh, bounds: np.ndarray) -> Mesh:
    """Keep the triangles whose centroid lies in [xmin, ymin, xmax, ymax): neighbouring tiles, each
    solved with a margin, then meet along the tile edge without overlap (each triangle in one tile)."""
    if len(mesh.triangles) == 0:
        return mesh
    c = mesh.vertices[mesh.triangles].mean(axis=1)
    xmin, ymin, xmax, ymax = bounds
    keep = (c[:, 0] >= xmin) & (c[:, 0] < xmax) & (c[:, 1] >= ymin) & (c[:, 1] < ymax)
    return compact(Mesh(mesh.vertices, mesh.triangles[keep], mesh.normals))


def compact(mesh: Mesh) -> Mesh:
    """Drop vertices no triangle uses; renumber."""
    used = np.zeros(len(mesh.vertices), bool)
    used[mesh.triangles.ravel()] = True
    remap = np.cumsum(used) - 1
    return Mesh(mesh.vertices[used], remap[mesh.triangles].reshape(-1, 3), mesh.normals[used])


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly on the mesh surface (area-weighted triangles, uniform barycentrics)."""
    if len(mesh.triangles) == 0:
        return np.zeros((0, 3))
    tri = mesh.vertices[mesh.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    k = rng.choice(len(tri), size=int(n), p=area / area.sum())
    u, v = rng.random(int(n)), rng.random(int(n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[k]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
