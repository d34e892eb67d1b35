"""The sim's geometry against analytic shapes and an independent library (Open3D's ray-casting scene):
ray ranges, misses dropped, chunked batches, collisions with the city and the bounds, free starts."""

from __future__ import annotations

import numpy as np
import pytest

from aerotwin.sim.city import CityMesh, _MeshBuilder, _ground, _rect, generate_city, prism
from aerotwin.sim.drone import ACTION_DIRECTIONS, DroneParams
from aerotwin.core.lidar import LidarPattern, preset
from aerotwin.core.noise import profile
from aerotwin.core.frames import scan_to_world, sensor_origin
from aerotwin.sim.simulator import Simulator

WALL_X = 5.0


def wall_city() -> CityMesh:
    """Ground at z=0 and one thick wall whose near face is the plane x = 5 (y in ±50, z up to 40)."""
    b = _MeshBuilder()
    _ground(b, -200, -200, 200, 200)
    b.add(*prism(_rect(WALL_X, -50, WALL_X + 1, 50), 0.0, 40.0))
    v, t = b.build()
    return CityMesh(v, t, np.array([-30, -30, 0, 30, 30, 45.0]))


def room_city() -> CityMesh:
    """A closed 20 × 20 × 20 m box around the origin: every ray from inside hits something."""
    b = _MeshBuilder()
    b.add(*prism(_rect(-10, -10, 10, 10), 0.0, 20.0, bottom=True))
    v, t = b.build()
    return CityMesh(v, t, np.array([-10, -10, 0, 10, 10, 20.0]))


def o3d_scene(city: CityMesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(city.vertices.astype(np.float32)),
                        o3d.core.Tensor(city.triangles.astype(np.uint32)))
    return scene


def analytic_range(u: np.ndarray, z_sensor: float, max_range: float) -> np.ndarray:
    """First hit along unit directions u from (0, 0, z_sensor) in wall_city(): the plane x = 5 (within
    the wall's face) or the ground z = 0, whichever is nearer; inf for a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        dw = np.where(u[:, 0] > 0, WALL_X / u[:, 0], np.inf)
        hit = u * dw[:, None] + [0, 0, z_sensor]
        dw = np.where((np.abs(hit[:, 1]) <= 50) & (hit[:, 2] >= 0) & (hit[:, 2] <= 40), dw, np.inf)
        dg = np.where(u[:, 2] < 0, z_sensor / -u[:, 2], np.inf)
    d = np.minimum(dw, dg)
    return np.where(d <= max_range, d, np.inf)


def test_wall_ranges_are_analytic_without_noise():
    lid = preset("vlp16")
    sim = Simulator(wall_city(), lid, profile("ideal"), seed=0)
    sim.reset(start=np.array([0.0, 0.0, 10.0]))
    z_sensor = 10.0 + lid.mount_offset[2]
    pts = sim.scan_points().astype(np.float64)
    d = np.linalg.norm(pts, axis=1)
    u = pts / d[:, None]
    assert (u[:, 0] > 0.05).sum() > 5000
    np.testing.assert_allclose(d, analytic_range(u, z_sensor, lid.range_m), rtol=1e-5, atol=1e-4)
    # Misses are dropped: exactly the rays with an analytic hit came back.
    assert len(pts) == int(np.isfinite(analytic_range(lid.directions(), z_sensor, lid.range_m)).sum())
    sim.close()


def test_wall_ranges_within_sigma_d():
    sigma_d = 0.05
    sim = Simulator(wall_city(), preset("vlp16"), profile("ideal", sigma_d=sigma_d), seed=3)
    sim.reset(start=np.array([0.0, 0.0, 10.0]))
    pts = sim.scan_points().astype(np.float64)
    d = np.linalg.norm(pts, axis=1)
    u = pts / d[:, None]
    err = d - analytic_range(u, 10.0 + preset("vlp16").mount_offset[2], np.inf)  # nominal direction, noisy range
    assert abs(err.mean()) < 3 * sigma_d / np.sqrt(len(err))
    assert abs(err.std() / sigma_d - 1) < 0.1
    sim.close()


def test_hits_match_open3d_raycasting_and_world_placement():
    """A procedural city: our ranges equal Open3D's ray casts; a mounted, rotated sensor's points land
    on the mesh once placed with the truth pose."""
    city = generate_city(11)
    lid = LidarPattern(16, -30, 10, 360, 40.0, mount_offset=(0.2, -0.1, 0.3), mount_rpy=(0.1, -0.2, 0.7))
    sim = Simulator(city, lid, profile("ideal"), seed=5)
    frame = sim.reset()
    world, origin = sim.world_points(frame, truth=True)
    scene = o3d_scene(city)
    import open3d as o3d

    dist = scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
    assert len(world) > 100
    assert np.max(dist) < 2e-3
    # Ranges agree with Open3D casting the same nominal rays from the same origin.
    dirs = (world - origin) / np.linalg.norm(world - origin, axis=1)[:, None]
    rays = np.hstack([np.broadcast_to(origin, dirs.shape), dirs]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    err = np.abs(np.linalg.norm(world - origin, axis=1) - t_hit)
    assert np.mean(err < 2e-3) > 0.995  # a ray grazing an edge may pick the other face
    assert err.max() < 0.05
    sim.close()


@pytest.mark.parametrize("name", ["vlp16", "os1-64"])
def test_batches_over_16383_rays_return_every_hit(name):
    """Inside a closed room every ray hits: the count equals the pattern's rays (pybullet returns
    nothing for a numpy batch of exactly 16,384, so chunking must be right)."""
    lid = preset(name, range_m=100.0, min_range_m=0.0)
    assert lid.points_per_scan > 16_384
    sim = Simulator(room_city(), lid, profile("ideal"), seed=0)
    sim.reset(start=np.array([1.0, 2.0, 8.0]))
    assert len(sim.scan_points()) == lid.points_per_scan
    sim.close()


def box_distance(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance from a point to a solid axis-aligned box (0 inside)."""
    return float(np.linalg.norm(np.maximum(0, np.maximum(lo - x, x - hi))))


def test_collision_stops_before_the_wall():
    r = 0.5
    sim = Simulator(wall_city(), preset("paper"), profile("ideal"), DroneParams(c_step=2.0, radius=r), seed=0)
    sim.reset(start=np.array([0.0, 0.0, 10.0]))
    _, f1 = sim.step(0)  # to x = 2: free
    assert not f1.collision and np.allclose(sim.drone.position, [2, 0, 10])
    _, f2 = sim.step(0)  # to x = 4: the sphere ends 0.5 from the wall: free
    assert not f2.collision and np.allclose(sim.drone.position, [4, 0, 10])
    _, f3 = sim.step(0)  # toward x = 6: through the wall at x = 5
    assert f3.collision
    x = sim.drone.position[0]
    spacing = r / 2
    assert WALL_X - r - spacing - 1e-9 <= x <= WALL_X - r + 1e-9
    _, f4 = sim.step(1)  # back off: free again
    assert not f4.collision
    sim.close()


def test_bounds_are_collisions_and_never_crossed():
    sim = Simulator(wall_city(), preset("paper"), profile("ideal"), DroneParams(c_step=2.0, radius=0.5), seed=0)
    sim.reset(start=np.array([-28.0, 0.0, 10.0]))  # bounds x >= -30: the sphere may reach -29.5
    _, f = sim.step(1)
    assert f.collision
    assert sim.drone.position[0] - 0.5 >= -30.0
    _, f = sim.step(6)
    assert not f.collision
    sim.reset(start=np.array([0.0, 0.0, 1.0]))
    _, f = sim.step(5)  # down into the ground
    assert f.collision and sim.drone.position[2] >= 0.5 - 1e-9
    sim.close()


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_random_walk_never_enters_a_building():
    """Around an analytic box, thousands of random moves: the drone's sphere never overlaps it, and
    every step that ended short of its C_step move reported a collision."""
    b = _MeshBuilder()
    _ground(b, -100, -100, 100, 100)
    lo, hi = np.array([-3.0, -4.0, 0.0]), np.array([3.0, 4.0, 12.0])
    b.add(*prism(_rect(lo[0], lo[1], hi[0], hi[1]), lo[2], hi[2]))
    v, t = b.build()
    city = CityMesh(v, t, np.array([-15, -15, 0, 15, 15, 20.0]))
    r = 0.5
    sim = Simulator(city, preset("paper"), profile("ideal"), DroneParams(c_step=1.5, radius=r), seed=0)
    rng = np.random.default_rng(1)
    sim.reset(start=np.array([-8.0, 0.0, 6.0]))
    for _ in range(1500):
        before = sim.drone.position.copy()
        a = int(rng.integers(7))
        _, f = sim.step(a)
        x = sim.drone.position
        assert box_distance(x, lo, hi) >= r - 1e-6
        moved = np.linalg.norm(x - before)
        if not f.collision:
            assert np.allclose(x - before, ACTION_DIRECTIONS[a] * 1.5)
        else:
            assert moved < 1.5 - 1e-9
    sim.close()


def test_starts_are_collision_free_against_open3d():
    import open3d as o3d

    city = generate_city(3)
    sim = Simulator(city, preset("paper"), profile("ideal"), seed=0)
    starts = np.array([sim.reset(seed=s).truth_pose[:3] for s in range(60)])
    scene = o3d_scene(city)
    dist = scene.compute_distance(o3d.core.Tensor(starts.astype(np.float32))).numpy()
    p = sim.drone.params
    assert dist.min() >= p.radius + p.start_clearance - 1e-3
    # Nothing overhead: not inside a building, not under a canopy (a ray straight up hits nothing).
    up = np.hstack([starts, np.tile([0, 0, 1.0], (len(starts), 1))]).astype(np.float32)
    assert np.isinf(scene.cast_rays(o3d.core.Tensor(up))["t_hit"].numpy()).all()
    b = city.bounds
    assert (starts >= b[:3] + p.radius).all() and (starts <= b[3:] - p.radius).all()
    sim.close()


def test_telemetry_samples_the_motion_at_200_hz():
    sim = Simulator(wall_city(), preset("paper"), profile("ideal"), DroneParams(c_step=2.0, speed=4.0), seed=0)
    sim.reset(start=np.array([-10.0, 0.0, 10.0]))
    tel, frame = sim.step(2)  # +y
    assert len(tel.t) == round(2.0 / 4.0 * 200)
    np.testing.assert_allclose(np.diff(tel.t), 1 / 200)
    assert tel.t[-1] == pytest.approx(frame.t)
    np.testing.assert_allclose(tel.truth_position[-1], [-10, 2, 10])
    # Velocity is the derivative of the sampled position (central differences of the smooth profile).
    dv = np.gradient(tel.truth_position[:, 1], tel.t)
    np.testing.assert_allclose(tel.velocity[2:-2, 1], dv[2:-2], atol=0.02)
    sim.close()


def test_scan_to_world_follows_zyx_convention():
    # Yaw 90°: sensor x points world +y. A point 1 m ahead lands 1 m north of the sensor.
    w = scan_to_world(np.array([[1.0, 0, 0]]), np.zeros(3), np.array([0, 0, np.pi / 2]), np.array([0, 0, 1.0]),
                      np.zeros(3))
    np.testing.assert_allclose(sensor_origin(np.zeros(3), np.array([0, 0, np.pi / 2]), [0, 0, 1.0]), [0, 0, 1])
    np.testing.assert_allclose(w[0], [0, 1, 1], atol=1e-6)
    # Pitch +90° about y (nose down in a z-up frame with R = Rz·Ry·Rx): x fwd → -z.
    w = scan_to_world(np.array([[1.0, 0, 0]]), np.zeros(3), np.array([0, np.pi / 2, 0]), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(w[0], [0, 0, -1], atol=1e-6)


@pytest.mark.parametrize("seed", [7, 11])
def test_mesh_caster_finds_pybullets_first_hits(seed):
    """The sim's grid caster against pybullet's rayTestBatch (the oracle) on random segments through a
    procedural city, from inside and outside buildings, 1-60 m long: the same hits and the same fractions (both
    count a crossing within 1e-4 of a triangle's edge; Bullet's box culling may skip such a grazing hit just
    outside a triangle's bounding box, so a ray nearly parallel to a surface may differ: at most 1 in 10^4)."""
    from aerotwin.sim.city import BulletScene
    from aerotwin.sim.raycast import MeshRayCaster, RayCaster

    city = generate_city(seed)
    scene = BulletScene(city)
    rng = np.random.default_rng(seed)
    n = 20_000
    o = rng.uniform(city.bounds[:3] + [-5, -5, 0.1], city.bounds[3:] + 5, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    length = rng.uniform(1.0, 60.0, n)
    ends = o + d * length[:, None]
    want = RayCaster(scene.client).cast(o, ends)
    got = MeshRayCaster(city.vertices, city.triangles).cast(o, ends)
    assert 0.1 < np.mean(want < 1.0) < 0.9  # both hits and misses are tested
    np.testing.assert_array_equal(got < 1.0, want < 1.0)
    assert np.mean(np.abs(got - want) * length < 1e-6) >= 0.9999  # metres along the ray
    # one origin for every ray (the LiDAR's and the rangers' casts) gives the same as the origin repeated
    one = MeshRayCaster(city.vertices, city.triangles).cast(o[0], ends[:500])
    np.testing.assert_array_equal(one, MeshRayCaster(city.vertices, city.triangles).cast(
        np.broadcast_to(o[0], (500, 3)), ends[:500]))
    scene.close()
