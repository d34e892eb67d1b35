"""The per-tile pipeline of the paper's 3.4.2, numpy in, numpy out, no bus:

1. outlier removal (the processor's statistical filter, docs/design.md §4.7);
2. WLOP (§4.9) of the inliers;
3. normals (Open3D) of the WLOP points, each oriented by Eq. 8 toward the sensor origin of its nearest
   original point (WLOP keeps points on the surface those sensors saw, and its output is smoother, so
   its local planes are better than the raw points');
4. screened Poisson (§4.10), trimmed where no return lies within the WLOP radius (where the point
   density is zero at the scale the surface was smoothed at) and optionally by Poisson density;
5. crop to the tile (each triangle belongs to the tile holding its centroid).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from . import normals as nrm
from .poisson import Mesh, crop_xy, screened_poisson
from .wlop import wlop

log = logging.getLogger(__name__)
_warned_no_outliers = False


class DegenerateTile(ValueError):
    """A tile whose points cannot carry a surface (too few, collinear, one plane seen edge-on, ...)."""


@dataclass
class PipelineParams:
    outlier_k: int = 20            # ω of the statistical outlier filter
    outlier_std: float = 2.0       # k of Ω = mean + k·std
    normal_k: int = 20             # neighbours of the normal fit
    wlop_fraction: float = 0.25    # kept fraction
    wlop_radius: float = 1.0       # support h, m
    wlop_iterations: int = 20
    wlop_mu: float = 0.45
    wlop_kernel: str = "cgal"      # "cgal" (L2) or "huang" (the paper's L1), wlop.py says why
    poisson_depth: int = 8
    poisson_scale: float = 1.1
    density_quantile: float = 0.0  # Poisson-density trim (quantile); the distance trim below does the work
    trim_distance: float | None = None  # m: drop surface farther than this from every return; None: wlop_radius
    min_points: int = 200
    max_points: int = 150_000      # a bigger tile is randomly thinned first, bounding WLOP's neighbour lists
    crop_margin: float = 0.0       # m added around the bounds before cropping
    n_threads: int = 1             # Open3D Poisson threads: the machine is shared


@dataclass
class TileResult:
    mesh: Mesh
    points: np.ndarray         # (M,3) WLOP points (the "after processing" cloud)
    normals: np.ndarray        # (M,3) their oriented normals
    n_input: int               # points given
    n_inliers: int             # after outlier removal


def degeneracy(points: np.ndarray, origins: np.ndarray, min_points: int) -> str | None:
    """Why these points cannot carry a surface, or None.

    - fewer than ``min_points``;
    - all at one place, or on one line (the second principal extent vanishes): no plane to fit;
    - on one plane that also holds every sensor origin (a 2D LiDAR's single sweep): the fitted
      normals lie perpendicular to the sweep and Eq. 8 cannot orient them (v · w = 0).
    A plane seen from off the plane (a flat roof, a street) is fine and is meshed."""
    n = len(points)
    if n < max(int(min_points), 4):
        return f"too few points ({n} < {max(int(min_points), 4)})"
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    if s[0] <= 1e-9 * max(1.0, float(np.abs(c).max())):
        return "all points coincide"
    if s[1] <= 1e-6 * s[0]:
        return "points are collinear"
    if s[2] <= 1e-6 * s[0]:
        off = np.abs((np.asarray(origins) - c) @ vt[2])
        if np.all(off <= 1e-6 * s[0] / np.sqrt(n) + 1e-9):
            return "points and sensor origins lie in one plane (a single sweep): normals cannot be oriented"
    return None


def inlier_mask(points: np.ndarray, k: int, std_ratio: float) -> np.ndarray:
    """The processor's statistical outlier filter (docs/design.md §4.7), used in-process, never copied."""
    try:
        from aerotwin.core.outliers import statistical_outlier_mask
    except ImportError as e:  # the processor package is absent from this install: say so, keep going
        global _warned_no_outliers
        if not _warned_no_outliers:
            log.warning("outlier removal skipped: aerotwin.core.outliers unavailable (%s)", e)
            _warned_no_outliers = True
        return np.ones(len(points), dtype=bool)
    return np.asarray(statistical_outlier_mask(points, mean_k=int(k), std_ratio=float(std_ratio)), dtype=bool)


def support_radius(points: np.ndarray, radius: float) -> float:
    """WLOP's h: ``radius`` if positive, else CGAL's own default, 8 × the mean spacing to 6 neighbours
    (for objects of any scale in file mode)."""
    if radius > 0:
        return float(radius)
    from scipy.spatial import cKDTree

    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    d, _ = cKDTree(pts).query(pts, k=min(7, len(pts)))
    return 8.0 * float(d[:, 1:].mean())


def process_points(points: np.ndarray, origins: np.ndarray, params: PipelineParams,
                   rng: np.random.Generator, return_inliers: bool = False):
    """Outlier removal, oriented normals, WLOP: the "after processing" cloud of Table 4.

    Returns (WLOP points, their oriented normals, number of inliers). Raises DegenerateTile."""
    pts = np.asarray(points, dtype=np.float64)
    org = np.broadcast_to(np.asarray(origins, dtype=np.float64), pts.shape)
    finite = np.isfinite(pts).all(axis=1) & np.isfinite(org).all(axis=1)
    pts, org = pts[finite], org[finite]
    pts, first = np.unique(pts, axis=0, return_index=True)  # a map/cloud fill may repeat live points
    org = org[first]
    why = degeneracy(pts, org, params.min_points)
    if why:
        raise DegenerateTile(why)
    if len(pts) > params.max_points:  # WLOP starts from a random subset anyway; thin the input the same way
        log.info("thinning %d points to %d before WLOP", len(pts), params.max_points)
        pick = np.sort(rng.choice(len(pts), size=int(params.max_points), replace=False))
        pts, org = pts[pick], org[pick]
    keep = inlier_mask(pts, params.outlier_k, params.outlier_std)
    pts, org = pts[keep], org[keep]
    why = degeneracy(pts, org, params.min_points)
    if why:
        raise DegenerateTile(f"after outlier removal: {why}")
    x = wlop(pts, rng, fraction=params.wlop_fraction, radius=support_radius(pts, params.wlop_radius),
             iterations=params.wlop_iterations, mu=params.wlop_mu, kernel=params.wlop_kernel)
    if len(x) < 4:
        raise DegenerateTile(f"WLOP kept {len(x)} points")
    # Normals of the projected points, each oriented toward the sensor of its nearest original point.
    xn = nrm.orient_toward_origins(nrm.estimate_normals(x, params.normal_k), x, nrm.origins_for(x, pts, org))
    return (x, xn, len(pts), pts) if return_inliers else (x, xn, len(pts))


def reconstruct(points: np.ndarray, origins: np.ndarray, params: PipelineParams, rng: np.random.Generator,
                bounds: np.ndarray | None = None) -> TileResult:
    """The whole pipeline for one tile (or one object with ``bounds=None``). Raises DegenerateTile."""
    x, xn, n_in = process_points(points, origins, params, rng)
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    gap = support_radius(pts, params.wlop_radius) if params.trim_distance is None else params.trim_distance
    # The gap trim asks "was anything seen here?", so every return counts as support, outliers too:
    # they are isolated by definition and support no more than a speck, while the inliers alone would
    # also erase the sparse rims of a scan, where the surface is real.
    mesh = screened_poisson(x, xn, depth=params.poisson_depth, scale=params.poisson_scale,
                            density_quantile=params.density_quantile, n_threads=params.n_threads,
                            max_gap=gap, support=pts)
    if bounds is not None:
        b = np.asarray(bounds, dtype=np.float64) + np.array([-1, -1, 1, 1]) * params.crop_margin
        mesh = crop_xy(mesh, b)
    if len(mesh.triangles) == 0:
        raise DegenerateTile("Poisson left no surface inside the tile")
    return TileResult(mesh, x, xn, len(points), n_in)
