"""The benchmarks' and tests' map measures and the Open3D peer aligner (not part of the wheel: Open3D is outside
the ``field`` extra; moved out of ``aerotwin.field``). Import it with ``bench/`` on ``sys.path`` (a bench script
has it; a test inserts it).

Scan-to-map alignment (the peer): ICP of each scan against the local map, to correct GNSS (or
odometry) error where scans overlap — consumer GPS errs by metres while δ_ob is centimetres.

:func:`align_track` walks a recorded :class:`~aerotwin.field.importers.Track` in time order. Each scan
is placed with its recorded pose and the running correction T (a rigid transform of the world); ICP
(Open3D's point-to-point registration, KISS-ICP-style: a voxelised local map of the last scans, a
correspondence cap) against the local map refines T; the scan joins the map at the corrected pose.
Telemetry samples get the correction of the latest scan at or before them. Points are numpy in,
numpy out; no bus.

:func:`sharpness` is the issue's measure of a map: the mean distance of each new scan's points to the
map built before it (points farther than ``cap`` — new ground — are left out and counted).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from aerotwin.core.frames import pose_matrix, rpy_from_rotation
from aerotwin.field.slam import voxel_filter as _voxel

log = logging.getLogger(__name__)


@dataclass
class AlignParams:
    voxel: float = 0.05
    """local-map voxel size, m (a fifth of the processor's δ_ob: the map keeps its detail)."""
    max_correspondence: float = 0.5
    """ICP correspondence cap, m (odometry drifts by decimetres between scans; farther pairs are other walls)."""
    local_scans: int = 100
    """scans kept in the local map (≈ 20 s of the Intel log: local, so old drift is not locked in)."""
    min_points: int = 30
    """a scan with fewer points is placed without ICP (too little to register)."""
    max_step: float = 0.5
    """an ICP update moving the correction more than this (m) is refused as a false match."""
    iterations: int = 30


def place(points: np.ndarray, T: np.ndarray, mount: np.ndarray | None = None) -> np.ndarray:
    M = T if mount is None else T @ mount
    return np.asarray(points, float) @ M[:3, :3].T + M[:3, 3]


def _icp(src: np.ndarray, dst: np.ndarray, init: np.ndarray, p: AlignParams) -> tuple[np.ndarray, float]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    a, b = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    a.points = o3d.utility.Vector3dVector(src)
    b.points = o3d.utility.Vector3dVector(dst)
    res = reg.registration_icp(a, b, p.max_correspondence, init, reg.TransformationEstimationPointToPoint(),
                               reg.ICPConvergenceCriteria(max_iteration=p.iterations))
    return np.asarray(res.transformation), float(res.fitness)


def sharpness(scans_world: list[np.ndarray], cap: float = 1.0, voxel: float = 0.05) -> dict:
    """Mean distance (m) of each scan's points to the map of all scans before it; points beyond ``cap``
    are new ground and left out (their fraction is reported)."""
    from scipy.spatial import cKDTree

    dists, far, total = [], 0, 0
    map_pts = np.empty((0, 3))
    tree = None
    pending: list[np.ndarray] = []
    for k, pts in enumerate(scans_world):
        if tree is not None and len(pts):
            d, _ = tree.query(pts, distance_upper_bound=cap)
            near = np.isfinite(d)
            dists.append(d[near])
            far += int((~near).sum())
            total += len(pts)
        pending.append(pts)
        if tree is None or len(pending) >= 10:  # rebuilding per scan is quadratic; 10 scans ≈ 2 s of log
            map_pts = _voxel(np.concatenate([map_pts] + pending), voxel)
            pending = []
            tree = cKDTree(map_pts)
    d = np.concatenate(dists) if dists else np.empty(0)
    return {"mean_m": float(d.mean()) if len(d) else float("nan"), "median_m": float(np.median(d)) if len(d) else float("nan"),
            "new_ground_fraction": far / max(total, 1), "points": int(total)}


def align_track(track, params: AlignParams | None = None, prior_map: np.ndarray | None = None,
                init_correction: np.ndarray | None = None):
    """(corrected Track, report). The report holds the corrections applied and the sharpness of the
    map before and after. ``prior_map`` (M, 3): the fleet's map from earlier sessions, always part of
    the ICP target (a second session aligns onto the first); ``init_correction`` (4, 4): the correction
    to start from (identity: the recorded poses are right to within ``max_correspondence``)."""
    p = params or AlignParams()
    prior = _voxel(np.asarray(prior_map, float), p.voxel) if prior_map is not None and len(prior_map) else None
    mount = pose_matrix(track.mount_offset, track.mount_rpy)
    t_pose = track.t
    local: deque[np.ndarray] = deque(maxlen=p.local_scans)
    T_corr = np.eye(4) if init_correction is None else np.asarray(init_correction, float).copy()
    corr_t, corr_T = [], []
    raw_world, new_world, aligned_scans = [], [], []
    refused = 0
    for ts, pts in track.scans:
        k = int(np.clip(np.searchsorted(t_pose, ts), 0, len(t_pose) - 1))
        T_raw = pose_matrix(track.position[k], track.attitude[k])
        P = place(pts, T_raw, mount)
        raw_world.append(P)
        if (local or prior is not None) and len(P) >= p.min_points:
            target = _voxel(np.concatenate(list(local) + ([prior] if prior is not None else [])), p.voxel)
            T_new, fitness = _icp(P, target, T_corr, p)
            if np.linalg.norm(T_new[:3, 3] - T_corr[:3, 3]) <= p.max_step and fitness > 0.3:
                T_corr = T_new
            else:
                refused += 1
        Q = place(P, T_corr)
        new_world.append(Q)
        aligned_scans.append(Q)
        local.append(_voxel(Q, p.voxel))
        corr_t.append(ts)
        corr_T.append(T_corr.copy())
    # telemetry: each sample with the correction of the latest scan at or before it
    ct = np.asarray(corr_t)
    idx = np.clip(np.searchsorted(ct, t_pose, side="right") - 1, 0, len(ct) - 1)
    pos = np.empty_like(track.position)
    att = np.empty_like(track.attitude)
    vel = np.empty_like(track.velocity)
    for i, j in enumerate(idx):
        T = corr_T[j] @ pose_matrix(track.position[i], track.attitude[i])
        pos[i], att[i] = T[:3, 3], rpy_from_rotation(T[:3, :3])
        vel[i] = corr_T[j][:3, :3] @ track.velocity[i]
    att[:, 2] = np.unwrap(att[:, 2])
    before, after = sharpness(raw_world), sharpness(new_world)
    final = corr_T[-1] if corr_T else np.eye(4)
    report = {"final_correction": final.copy(), "aligned_points": np.concatenate(aligned_scans) if aligned_scans else np.empty((0, 3)),
              "sharpness_before": before["mean_m"], "sharpness_after": after["mean_m"], "before": before,
              "after": after, "icp_refused": refused, "scans": len(track.scans),
              "final_correction_m": float(np.linalg.norm(final[:3, 3])),
              "final_correction_deg": float(np.degrees(np.arccos(np.clip((np.trace(final[:3, :3]) - 1) / 2, -1, 1))))}
    log.info("alignment: sharpness %.4f m → %.4f m over %d scans (%d ICP updates refused)", before["mean_m"],
             after["mean_m"], len(track.scans), refused)
    return replace(track, position=pos, attitude=att, velocity=vel), report


def surface_distances(reference: np.ndarray, query: np.ndarray, k: int = 5, near: float = 1.0) -> np.ndarray:
    """Distance of each query point to the reference's local surface: the line (colinear neighbours,
    or any neighbours of a map that lies in one plane, as from a 2D LiDAR) or the plane through its
    ``k`` nearest reference points, by PCA.
    NaN where the nearest reference point is farther than ``near`` (outside the overlap)."""
    from scipy.spatial import cKDTree

    ref = np.asarray(reference, float)
    q = np.asarray(query, float)
    # a 2D map (all points in one plane, as from a 2D LiDAR on a level robot): its surfaces are lines
    # in that plane, and a "plane" through neighbours would be the scan plane itself (distance 0)
    both = np.concatenate([ref, q])
    ev = np.linalg.eigvalsh(np.cov((both - both.mean(0)).T))
    planar_map = ev[0] < 1e-6 * max(ev[2], 1e-12)
    d, idx = cKDTree(ref).query(q, k=min(k, len(ref)))
    out = np.full(len(q), np.nan)
    ok = d[:, 0] <= near
    nb = ref[idx[ok]]  # (M, k, 3)
    c = nb.mean(axis=1)
    X = nb - c[:, None, :]
    w, v = np.linalg.eigh(np.einsum("mki,mkj->mij", X, X) / k)  # ascending eigenvalues
    r = q[ok] - c
    line = (w[:, 1] < 0.1 * w[:, 2]) | planar_map  # on a line: distance to the line along the top eigenvector
    top = v[:, :, 2]
    d_line = np.linalg.norm(r - np.einsum("mi,mi->m", r, top)[:, None] * top, axis=1)
    d_plane = np.abs(np.einsum("mi,mi->m", r, v[:, :, 0]))
    out[ok] = np.where(line, d_line, d_plane)
    return out


def overlap_agreement(map_a: np.ndarray, map_b: np.ndarray, near: float = 1.0) -> dict:
    """How well two maps of one site agree where they overlap (the points of ``map_b`` within ``near``
    of ``map_a``): the distance of each to ``map_a``'s local surface (:func:`surface_distances`).
    Two maps of the same walls agree to the sensor's noise; a shifted session shows its shift."""
    if len(map_a) < 6 or len(map_b) == 0:
        return {"overlap_points": 0, "overlap_fraction": 0.0, "mean_m": float("nan"), "median_m": float("nan"),
                "p90_m": float("nan")}
    d = surface_distances(map_a, map_b, near=near)
    d = d[np.isfinite(d)]
    return {"overlap_points": int(len(d)), "overlap_fraction": len(d) / len(map_b),
            "mean_m": float(d.mean()) if len(d) else float("nan"),
            "median_m": float(np.median(d)) if len(d) else float("nan"),
            "p90_m": float(np.percentile(d, 90)) if len(d) else float("nan")}


def align_sessions(tracks, params: AlignParams | None = None, carry_correction: bool = False):
    """Separate sessions over one site, in flight order: each is aligned onto the map of those before
    it (what a later flight does against the fleet's map). ``carry_correction``: each session starts
    from the previous one's final correction — right for parts of one recording, whose poses share
    one drifting frame (odometry); for independent GNSS flights leave it off. Returns (aligned
    tracks, reports)."""
    out, reports, prior, init = [], [], None, None
    for tr in tracks:
        a, rep = align_track(tr, params, prior_map=prior, init_correction=init if carry_correction else None)
        init = rep["final_correction"]
        out.append(a)
        reports.append(rep)
        pts = rep["aligned_points"]
        prior = pts if prior is None else np.concatenate([prior, pts])
    return out, reports
