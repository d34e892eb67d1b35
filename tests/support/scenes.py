"""Multi-viewpoint scans of the sim's procedural city with ground-truth normals, for tests and benches.

The city and the LiDAR pattern are the sim's (``aerotwin.sim.city.generate_city``,
``aerotwin.sim.raycast.preset``), the noise its named profiles (``aerotwin.core.noise``). The rays are cast
with Open3D's ``RaycastingScene`` against the same triangle mesh, because it also returns the hit
triangle's normal: the city's triangles are counter-clockwise seen from outside, so that normal is the
ground-truth outward normal of every point.

A scan is measured from the true pose and placed with the measured (noisy) pose, as the processor
places it (georeferencing equation p = x + R·d·u, docs/design.md §4.11); each point keeps the measured
sensor origin, as the map does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CityScan:
    points: np.ndarray          # (N,3) world points as placed with the measured poses
    origins: np.ndarray         # (N,3) measured sensor origin of each point
    true_points: np.ndarray     # (N,3) exact hit points
    true_normals: np.ndarray    # (N,3) outward unit normals of the hit triangles
    scan_index: np.ndarray      # (N,) which viewpoint saw the point
    viewpoints: np.ndarray      # (K,3) true sensor positions
    vertices: np.ndarray        # city mesh
    triangles: np.ndarray


def _scene(vertices: np.ndarray, triangles: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


def _cast(scene, origins: np.ndarray, dirs: np.ndarray):
    import open3d as o3d

    rays = np.concatenate([np.broadcast_to(origins, dirs.shape), dirs], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    return ans["t_hit"].numpy().astype(np.float64), ans["primitive_normals"].numpy().astype(np.float64)


def free_viewpoints(vertices: np.ndarray, triangles: np.ndarray, bounds: np.ndarray, k: int,
                    rng: np.random.Generator, z_range: tuple[float, float] = (8.0, 45.0),
                    clearance: float = 3.0) -> np.ndarray:
    """k sensor positions in the flyable area, outside every building and ``clearance`` from surfaces."""
    import open3d as o3d

    scene = _scene(vertices, triangles)
    out: list[np.ndarray] = []
    up = np.array([[0.0, 0.0, 1.0]])
    for _ in range(100 * k):
        if len(out) == k:
            break
        p = np.array([rng.uniform(bounds[0], bounds[3]), rng.uniform(bounds[1], bounds[4]), rng.uniform(*z_range)])
        t, n = _cast(scene, p[None], up)
        if np.isfinite(t[0]) and n[0, 2] < 0:  # a roof seen from below: inside a building
            continue
        d = scene.compute_distance(o3d.core.Tensor(p[None].astype(np.float32))).numpy()[0]
        if d >= clearance:
            out.append(p)
    return np.array(out)


def city_scan(seed: int = 0, n_viewpoints: int = 8, lidar: str = "vlp16", noise: str = "ideal",
              rng: np.random.Generator | None = None, n_azimuth: int = 900, max_range: float = 60.0,
              city_size: float = 120.0, viewpoints: np.ndarray | None = None,
              z_range: tuple[float, float] = (8.0, 45.0), tilt: float = 0.0) -> CityScan:
    """Scans of city ``seed`` from ``n_viewpoints`` free positions, yaw drawn per scan; ``tilt`` is
    the sensor's pitch (rad): π/2 mounts a spinning LiDAR vertically, sweeping ground, roofs and walls."""
    from aerotwin.sim.city import generate_city
    from aerotwin.core.frames import rotation_zyx
    from aerotwin.core.lidar import preset, unit_vectors
    from aerotwin.core.noise import profile

    rng = np.random.default_rng(seed) if rng is None else rng
    city = generate_city(seed, size=city_size)
    pattern = preset(lidar, n_azimuth=n_azimuth, range_m=max_range)
    prof = profile(noise)
    if viewpoints is None:
        viewpoints = free_viewpoints(city.vertices, city.triangles, city.bounds, n_viewpoints, rng, z_range)
    scene = _scene(city.vertices, city.triangles)
    az0, el0 = pattern.angles()
    P, O, TP, TN, S = [], [], [], [], []
    for s, x in enumerate(viewpoints):
        rpy = np.array([0.0, float(tilt), rng.uniform(-np.pi, np.pi)])
        R = rotation_zyx(rpy)
        az, el = prof.beam_angles(rng, az0, el0)
        true_dirs = unit_vectors(az, el) @ R.T
        t, n = _cast(scene, x[None], true_dirs)
        hit = np.isfinite(t) & (t <= pattern.range_m) & (t >= pattern.min_range_m)
        d = prof.measure_range(rng, t[hit])
        x_meas = prof.measure_position(rng, x)
        R_meas = rotation_zyx(prof.measure_attitude(rng, rpy))
        nominal = unit_vectors(az0[hit], el0[hit])  # the encoder reports the nominal angles
        P.append(x_meas + (d[:, None] * nominal) @ R_meas.T)
        O.append(np.broadcast_to(x_meas, (hit.sum(), 3)))
        TP.append(x + t[hit, None] * true_dirs[hit])
        nn = n[hit]
        TN.append(nn / np.linalg.norm(nn, axis=1, keepdims=True))
        S.append(np.full(hit.sum(), s))
    return CityScan(np.concatenate(P), np.concatenate(O), np.concatenate(TP), np.concatenate(TN),
                    np.concatenate(S), np.asarray(viewpoints), city.vertices, city.triangles)
