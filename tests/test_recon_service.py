"""The reconstructor as a program: file mode (PLY/LAS in, PLY/GLB out) and the live service on a real
zenoh router (fill from map/cloud, map points in, MeshTile out, bad input rejected and counted)."""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest

from conftest import REPO, bus_argv, client_session, stop_output, wait_for

from aerotwin.bus_schema import Health, MapPoints, MeshTile, keys
from aerotwin.recon.fileio import origins_from_trajectory, read_cloud, sensor_origins, write_cloud

GEO = (35.0456, -85.3097, 210.0)


def _roof(rng, n, x0, y0, size=16.0, z=5.0):
    return np.c_[rng.random((n, 2)) * size + [x0, y0], np.full(n, z) + 0.01 * rng.standard_normal(n)]


# ---------------------------------------------------------------- file mode

def test_file_mode_ply_to_glb_and_ply(tmp_path):
    from aerotwin.recon.__main__ import main
    from aerotwin.formats.gltf import read_glb

    rng = np.random.default_rng(0)
    pts = np.r_[_roof(rng, 3000, 2, 2), _roof(rng, 3000, 22, 2, z=8.0)]
    org = np.broadcast_to([20.0, 10.0, 40.0], pts.shape)
    src = write_cloud(tmp_path / "in.ply", pts, org)
    common = ["--tile-size", "20", "--tile-margin", "2", "--wlop-radius", "1.0", "--poisson-depth", "6"]
    assert main([str(src), str(tmp_path / "out.glb"), *common]) == 0
    v, t, extras = read_glb(tmp_path / "out.glb")
    assert len(t) > 0 and "frame" in extras
    assert set(np.round(np.median(v[v[:, 0] < 18, 2]), 1).ravel()) == {5.0}
    assert main([str(src), str(tmp_path / "out.ply"), "--sensor-origin", "20,10,40", *common]) == 0
    import open3d as o3d

    assert len(o3d.io.read_triangle_mesh(str(tmp_path / "out.ply")).triangles) > 0
    assert main([str(tmp_path / "missing.ply"), str(tmp_path / "x.ply")]) == 1  # a clear error, no traceback


def test_sensor_origins_from_columns_trajectory_and_las(tmp_path):
    import laspy

    rng = np.random.default_rng(1)
    pts = rng.random((100, 3)) * 10
    times = np.linspace(0, 9, 100)
    traj = tmp_path / "traj.csv"
    traj.write_text("t,x,y,z\n0,0,0,50\n10,100,0,50\n")
    las = laspy.LasData(laspy.LasHeader(point_format=1, version="1.2"))
    las.header.scales = [0.001] * 3
    las.x, las.y, las.z = pts.T
    las.gps_time = times
    las.write(tmp_path / "in.las")
    p, cols = read_cloud(tmp_path / "in.las")
    np.testing.assert_allclose(p, pts, atol=1e-3)
    o = sensor_origins(p, cols, trajectory=str(traj))
    np.testing.assert_allclose(o[:, 0], times * 10, atol=1e-6)  # linear between the samples
    two = np.array([[0, 1, 2, 3], [1, 2, 3, 4.0]])
    np.testing.assert_allclose(origins_from_trajectory(np.array([-5.0, 20.0]), two), [[1, 2, 3], [2, 3, 4]])  # clamped
    with pytest.raises(ValueError, match="no sensor origins"):
        sensor_origins(p, cols)


# ---------------------------------------------------------------- the live service

def test_service_fills_from_cloud_meshes_tiles_and_survives_bad_input(zenoh_router, tmp_path):
    fleet = "rt"
    rng = np.random.default_rng(2)
    cloud = _roof(rng, 3000, 2, 2)          # tile 0_0, served by a stand-in processor's map/cloud
    live = _roof(rng, 3000, 22, 2, z=8.0)   # tile 1_0, published as map points
    sensor = np.array([20.0, 10.0, 40.0], np.float32)

    s = client_session(zenoh_router)
    meshes: dict[str, MeshTile] = {}
    health: list[Health] = []
    lock = threading.Lock()

    def on_mesh(sample):
        m = MeshTile.decode(sample.payload.to_bytes())
        with lock:
            meshes[m.tile] = m

    def on_health(sample):
        with lock:
            health.append(Health.decode(sample.payload.to_bytes()))

    def on_cloud(query):
        half = len(cloud) // 2
        for k, part in enumerate((cloud[:half], cloud[half:])):
            msg = MapPoints(t=0.0, seq=k, drone="", points=part.astype(np.float32),
                            sensor_origins=np.broadcast_to(sensor, part.shape).astype(np.float32), geo_zero=GEO,
                            chunk=k, chunks=2)
            query.reply(keys.map_cloud(fleet), msg.encode())

    subs = [s.declare_subscriber(keys.map_mesh(fleet, "*"), on_mesh),
            s.declare_subscriber(keys.health("recon", "*"), on_health)]
    qbl = s.declare_queryable(keys.map_cloud(fleet), on_cloud)
    pub = s.declare_publisher(keys.map_points(fleet))
    export = tmp_path / "glb"
    cmd = [sys.executable, "-m", "aerotwin.recon", *bus_argv(zenoh_router), "--fleet", fleet, "--instance", "t",
           "--tile-size", "20", "--tile-margin", "2", "--min-new-points", "500", "--rebuild-period-s", "0.5",
           "--wlop-radius", "1.0", "--poisson-depth", "6", "--fill-timeout-s", "5", "--export-dir", str(export),
           # fewer points in memory than one tile holds: every tile goes to disk and back (its mesh stays the same)
           "--resident-points", "2000", "--spill-dir", str(tmp_path / "spill")]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: "0_0" in meshes, timeout=40, what="the tile filled from map/cloud")
        pub.put(b"\x00not msgpack")                                   # bad payload
        bad = MapPoints(t=0.0, seq=0, drone="d0", points=live[:10].astype(np.float32),
                        sensor_origins=np.broadcast_to(sensor, (10, 3)).astype(np.float32), geo_zero=(10.0, 10.0, 0.0))
        pub.put(bad.encode())                                         # another map's geographic zero
        line = np.outer(np.linspace(0, 10, 600), [1.0, 0.0, 0.0]) + [41.0, 1.0, 0.0]   # tile 2_0: collinear
        for k, part in enumerate(np.array_split(live, 3) + [line]):
            msg = MapPoints(t=0.0, seq=k, drone="d0", points=part.astype(np.float32),
                            sensor_origins=np.broadcast_to(sensor, part.shape).astype(np.float32), geo_zero=GEO)
            pub.put(msg.encode())
        wait_for(lambda: "1_0" in meshes, timeout=30, what="the tile built from live map points")
        wait_for(lambda: any(h.values.get("tiles_degenerate", 0) >= 1 and h.rejected >= 2 for h in health),
                 timeout=15, what="the degenerate tile and two rejections in the heartbeat")
        wait_for(lambda: any(h.values.get("tiles_spilled", 0) >= 1 and h.values.get("tiles_loaded", 0) >= 1
                             and h.values.get("points_resident", 1e9) <= 2000 + 3000 for h in health), timeout=15,
                 what="tiles written to the spill folder and read back, at most the budget and one tile in memory")
        assert list((tmp_path / "spill" / "meshes").glob("*.mesh"))  # each tile's newest mesh is on disk
        with lock:
            m0, m1 = meshes["0_0"], meshes["1_0"]
        assert "2_0" not in meshes
        for m, z, x0 in ((m0, 5.0, 0.0), (m1, 8.0, 20.0)):
            assert m.geo_zero == GEO and m.version >= 1 and len(m.triangles) > 0
            c = m.vertices[m.triangles].mean(axis=1)
            assert (c[:, 0] >= x0).all() and (c[:, 0] < x0 + 20).all()   # cropped to the tile
            assert abs(np.median(m.vertices[:, 2]) - z) < 0.1
            assert (m.normals[:, 2] > 0).mean() > 0.9                      # outward: toward the sensor above
        assert (export / f"{fleet}_0_0.glb").exists() and (export / f"{fleet}_1_0.glb").exists()
        from aerotwin.recon.config import ReconConfig  # beside the export: the configuration that made it

        made = ReconConfig.read_resolved(export / "config.json")
        assert made.fleet == fleet and (made.tile_size, made.min_new_points, made.poisson_depth) == (20, 500, 6)
        # A late joiner asks map/mesh/* and gets every tile's newest mesh, exactly as it was published.
        import zenoh

        late = {}
        for reply in s.get(keys.map_mesh(fleet, "*"), consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0):
            m = MeshTile.decode(reply.ok.payload.to_bytes())
            assert str(reply.ok.key_expr) == keys.map_mesh(fleet, m.tile)
            late[m.tile] = m
        with lock:
            assert late == {"0_0": meshes["0_0"], "1_0": meshes["1_0"]}
        one = [MeshTile.decode(r.ok.payload.to_bytes()).tile for r in s.get(keys.map_mesh(fleet, "1_0"), timeout=10.0)]
        assert one == ["1_0"]
        assert proc.poll() is None  # still serving
    finally:
        out = stop_output(proc)
        for x in subs:
            x.undeclare()
        qbl.undeclare()
        pub.undeclare()
        s.close()
    assert "Traceback" not in out, out[-3000:]
    assert "degenerate" in out and "rejected" in out


def test_tile_store_under_a_memory_budget_gathers_what_an_unbounded_one_does(tmp_path):
    """The oracle is the same store without a budget: every gather (a tile with its margins) holds the same points
    and origins, in any order, while at most the budget plus the tile just used stays in memory; clear() and
    close() leave nothing on disk."""
    from aerotwin.recon.tile_grid import TileStore

    rng = np.random.default_rng(5)
    ref, small = TileStore(10.0, 2.0), TileStore(10.0, 2.0, resident_points=1500, spill_dir=tmp_path / "t")
    for _ in range(40):  # scans wandering over a 60 m square: old tiles are touched again later
        c = rng.random(2) * 50
        pts = np.c_[c + rng.random((400, 2)) * 12, rng.random(400)].astype(np.float32)
        org = np.broadcast_to(np.r_[c, 30.0], pts.shape).astype(np.float32)
        ref.add(pts, org)
        small.add(pts, org)
        assert small.resident <= 1500 + 400
    assert small.spilled > 0 and list((tmp_path / "t").glob("*.npy"))
    assert ref.tiles == small.tiles and len(ref) == len(small)

    def rows(a, b):
        return np.unique(np.hstack([a, b]), axis=0)

    for tile in ref.tiles:
        assert np.array_equal(rows(*ref.gather(tile)), rows(*small.gather(tile))), tile
        assert small.count(tile) == ref.count(tile)
        biggest = max(small.count(t) for t in small.tiles)
        assert small.resident <= 1500 + 9 * biggest  # the budget, or the tile and its neighbours just gathered
    assert small.loaded > 0
    small.clear()
    assert len(small) == 0 and not list((tmp_path / "t").glob("*.npy"))
    own = TileStore(10.0, resident_points=10)
    own.add(np.zeros((20, 3), np.float32) + [[1, 1, 0]], np.zeros((20, 3), np.float32))
    own.add(np.zeros((20, 3), np.float32) + [[15, 1, 0]], np.zeros((20, 3), np.float32))
    folder = own._dir
    assert folder is not None and folder.exists()
    own.close()
    assert not folder.exists()


# ---------------------------------------------------------------- aerotwin accuracy

def test_accuracy_cli_reports_table4_before_and_after(tmp_path, capsys):
    import json

    from aerotwin.recon.accuracy import main

    rng = np.random.default_rng(4)
    clean = _roof(rng, 6000, 0, 0, size=20.0, z=5.0)
    noisy = clean + np.c_[np.zeros((6000, 2)), 0.15 * rng.standard_normal(6000)]
    src = write_cloud(tmp_path / "roof.ply", noisy, np.broadcast_to([10.0, 10.0, 40.0], noisy.shape))
    assert main([str(src), "--patch", "4,4,3,16,16,7", "--wlop-radius", "1.5"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["table4"]
    inside = (noisy[:, :2] >= 4).all(axis=1) & (noisy[:, :2] <= 16).all(axis=1)
    assert out["n_before"] == inside.sum()
    assert out["before"] == pytest.approx(np.abs(noisy[inside, 2] - noisy[inside, 2].mean()).mean(), rel=0.05)
    assert out["after"] < 0.5 * out["before"] and 0 < out["n_after"] < out["n_before"]


def test_help_of_both_entry_points():
    for mod in ("aerotwin.recon", "aerotwin.recon.accuracy"):
        r = subprocess.run([sys.executable, "-m", mod, "--help"], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage" in r.stdout


def test_file_mode_whole_object_with_automatic_radius(tmp_path):
    from aerotwin.recon.__main__ import main
    from aerotwin.recon.fileio import read_mesh

    rng = np.random.default_rng(6)
    d = rng.normal(size=(8000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = 0.1 * d + 0.0005 * rng.standard_normal((8000, 3))  # a 10 cm ball, 0.5 mm noise
    src = write_cloud(tmp_path / "ball.ply", pts, 2.0 * d)    # each point seen from outside, radially
    assert main([str(src), str(tmp_path / "ball.ply.out.ply"), "--whole", "--wlop-radius", "-1",
                 "--poisson-depth", "6", "--min-points", "100"]) == 0
    v, t = read_mesh(tmp_path / "ball.ply.out.ply")
    r = np.linalg.norm(v, axis=1)
    assert len(t) > 500 and np.abs(r - 0.1).max() < 0.01
