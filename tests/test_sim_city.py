"""The city: seeded and varied, one mesh, real cities from mesh files and GeoJSON, PLY export read
back by an independent reader (trimesh), and the roof triangulation against the shoelace area."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aerotwin.sim.city import (BulletScene, generate_city, load_city, load_geojson, load_mesh, prism,
                               triangulate_polygon)


def tri_area_xy(poly, tris):
    a, b, c = poly[tris[:, 0]], poly[tris[:, 1]], poly[tris[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def shoelace(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


@pytest.mark.parametrize("poly", [
    [[0, 0], [4, 0], [4, 1], [1, 1], [1, 3], [0, 3]],  # L
    [[0, 0], [5, 0], [5, 5], [3, 5], [3, 2], [2, 2], [2, 5], [0, 5]],  # U
    [[0, 0], [0, 3], [3, 3], [3, 0]],  # clockwise square
])
def test_triangulation_covers_the_polygon_once(poly):
    poly = np.array(poly, float)
    tris = triangulate_polygon(poly)
    areas = tri_area_xy(poly, tris)
    assert len(tris) == len(poly) - 2
    assert np.all(areas > 0)  # counter-clockwise seen from +z: roofs face up
    assert areas.sum() == pytest.approx(shoelace(poly))


def test_prism_is_closed_and_faces_out():
    import trimesh

    v, t = prism(np.array([[0, 0], [4, 0], [4, 1], [1, 1], [1, 3], [0, 3]], float), 0.0, 5.0, bottom=True)
    m = trimesh.Trimesh(v, t, process=True)
    assert m.is_watertight
    assert m.volume == pytest.approx(6.0 * 5.0)  # positive volume: normals point outward


def test_same_seed_same_city_other_seed_other_city():
    a, b, c = generate_city(5), generate_city(5), generate_city(6)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_city_is_varied():
    heights, kinds = [], set()
    for seed in range(5):
        city = generate_city(seed, size=160)
        v = city.vertices
        assert city.n_buildings >= 8
        heights.append(v[:, 2].max())
        kinds.add(len(city.triangles))
        # every triangle index is valid, nothing degenerate
        assert city.triangles.min() >= 0 and city.triangles.max() < len(v)
        e1 = v[city.triangles[:, 1]] - v[city.triangles[:, 0]]
        e2 = v[city.triangles[:, 2]] - v[city.triangles[:, 0]]
        assert np.all(np.linalg.norm(np.cross(e1, e2), axis=1) > 1e-9)
    assert max(heights) - min(heights) > 1.0 and len(kinds) > 1


def test_ply_export_reads_back_with_trimesh(tmp_path):
    import trimesh

    city = generate_city(2)
    path = city.export_ply(tmp_path / "city.ply")
    m = trimesh.load(path, process=False)
    np.testing.assert_allclose(m.vertices, city.vertices.astype(np.float32), atol=1e-5)
    np.testing.assert_array_equal(m.faces, city.triangles)


def ray_down(city, x, y):
    scene = BulletScene(city)
    try:
        f = scene.segment_hit(np.array([x, y, 500.0]), np.array([x, y, -1.0]))
        return 500.0 - f * 501.0
    finally:
        scene.close()


def test_mesh_file_city(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(4, 6, 10))
    box.apply_translation((10, 0, 5))  # z up, a 10 m tall block at x = 10
    y_up = box.copy()
    y_up.vertices = np.column_stack([box.vertices[:, 0], box.vertices[:, 2], -box.vertices[:, 1]])
    for ext, mesh in (("obj", box), ("ply", box), ("glb", y_up)):  # glTF is +y up by its specification
        path = tmp_path / f"box.{ext}"
        mesh.export(path)
        city = load_city(path)
        assert ray_down(city, 10, 0) == pytest.approx(10.0, abs=1e-4)  # the roof
        assert ray_down(city, 0, 0) == pytest.approx(0.0, abs=1e-4)  # the added ground
        assert city.bounds[5] > 10.0


def test_geojson_footprints_in_lonlat(tmp_path):
    import pymap3d

    lat0, lon0 = 35.0456, -85.3097
    d = 1e-4  # ~9–11 m
    ring = [[lon0, lat0], [lon0 + d, lat0], [lon0 + d, lat0 + d], [lon0, lat0 + d], [lon0, lat0]]
    gj = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"height": 12.5}, "geometry": {"type": "Polygon", "coordinates": [ring]}},
        {"type": "Feature", "properties": {"building:levels": "4"},
         "geometry": {"type": "MultiPolygon", "coordinates": [[[[x + 3 * d, y] for x, y in ring]]]}},
    ]}
    path = tmp_path / "b.geojson"
    path.write_text(json.dumps(gj))
    city = load_geojson(path, geo_zero=(lat0, lon0, 0.0))
    e, n, _ = pymap3d.geodetic2enu(lat0 + d / 2, lon0 + d / 2, 0.0, lat0, lon0, 0.0)
    assert ray_down(city, e, n) == pytest.approx(12.5, abs=1e-3)
    e2, n2, _ = pymap3d.geodetic2enu(lat0 + d / 2, lon0 + 3.5 * d, 0.0, lat0, lon0, 0.0)
    assert ray_down(city, e2, n2) == pytest.approx(12.0, abs=1e-3)  # 4 levels × 3 m
    assert ray_down(city, e + 0.5 * (e2 - e), n) == pytest.approx(0.0, abs=1e-3)  # the street between


def test_bad_city_files_say_why(tmp_path):
    p = tmp_path / "empty.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    with pytest.raises(ValueError, match="no Polygon"):
        load_geojson(p)
    with pytest.raises(Exception):
        load_mesh(tmp_path / "missing.obj")


def test_cli_exports_the_city_mesh(tmp_path):
    import trimesh

    from aerotwin.sim.__main__ import main

    out = tmp_path / "c.ply"
    assert main(["--city-seed", "4", "--export-city", str(out)]) == 0
    m = trimesh.load(out, process=False)
    np.testing.assert_array_equal(m.faces, generate_city(4).triangles)


def test_geojson_city_is_placed_around_the_fleets_geo_zero(tmp_path):
    """The service's --city-file with --geo-zero: footprints land where pymap3d puts them in that frame."""
    import pymap3d

    from aerotwin.sim.simulator import make_simulator

    lat0, lon0, h0 = 35.0456, -85.3097, 210.0
    lat, lon, d = lat0 + 3e-4, lon0 - 2e-4, 1e-4
    ring = [[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]
    path = tmp_path / "one.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"height": 20}, "geometry": {"type": "Polygon", "coordinates": [ring]}}]}))
    sim = make_simulator(city_file=str(path), geo_zero=(lat0, lon0, h0))
    e, n, _ = pymap3d.geodetic2enu(lat + d / 2, lon + d / 2, h0, lat0, lon0, h0)
    f = sim.scene.segment_hit(np.array([e, n, 100.0]), np.array([e, n, -1.0]))
    assert 100.0 - f * 101.0 == pytest.approx(20.0, abs=1e-3)
    sim.close()
