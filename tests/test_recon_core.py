"""The reconstructor's core against oracles: the sim city's ground-truth normals, Eq. 8 by definition,
the numpy WLOP against the numba one, CGAL's WLOP, brute-force tiling, planes with known offsets,
the Stanford bunny's reference surface, and an independent glTF loader (trimesh)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import need_data

from aerotwin.recon import normals as nrm
from aerotwin.recon.accuracy import box_patch, load_bunny, plane_distances, surface_distances, table4
from aerotwin.formats.gltf import ENU_TO_GLTF, read_glb, write_glb
from aerotwin.recon.tile_pipeline import DegenerateTile, PipelineParams, degeneracy, process_points, reconstruct
from aerotwin.recon.tile_grid import TileStore
from aerotwin.recon.wlop import cgal_wlop, wlop, wlop_numpy


# ---------------------------------------------------------------- normals (Eq. 8)

def test_orientation_agrees_with_sim_ground_truth_on_multi_viewpoint_city_scan():
    from support.scenes import city_scan

    scan = city_scan(seed=0, n_viewpoints=8, noise="ideal")
    assert len(np.unique(scan.scan_index)) == 8 and len(scan.points) > 10_000
    n = nrm.estimate_normals(scan.points, k=20)
    ours = nrm.orientation_agreement(nrm.orient_toward_origins(n, scan.points, scan.origins), scan.true_normals)
    one_location = nrm.orientation_agreement(nrm.orient_toward_origins(n, scan.points, scan.viewpoints.mean(axis=0)),
                                             scan.true_normals)
    assert ours >= 0.98, ours
    assert ours > one_location + 0.1  # why per-point origins: one camera location cannot see every side


def test_orient_toward_origins_is_eq8_by_definition():
    rng = np.random.default_rng(3)
    p, o, v = rng.normal(size=(500, 3)), rng.normal(size=(500, 3)) * 10, rng.normal(size=(500, 3))
    out = nrm.orient_toward_origins(v, p, o)
    for i in range(500):  # brute force, point by point
        want = v[i] if np.dot(v[i], o[i] - p[i]) >= 0 else -v[i]
        np.testing.assert_array_equal(out[i], want)
    single = nrm.orient_toward_origins(v, p, o[0])
    assert np.all(np.einsum("ij,ij->i", single, o[0] - p) >= 0)


# ---------------------------------------------------------------- WLOP

def _noisy_plane(n: int, sigma: float, rng: np.random.Generator, size: float = 10.0) -> np.ndarray:
    return np.c_[rng.random((n, 2)) * size, sigma * rng.standard_normal(n)]


@pytest.mark.parametrize("kernel", ["cgal", "huang"])
def test_wlop_numba_pass_equals_plain_numpy(kernel):
    p = _noisy_plane(3000, 0.05, np.random.default_rng(0))
    a = wlop(p, np.random.default_rng(1), 0.2, 0.8, 6, 0.45, kernel=kernel)
    b = wlop_numpy(p, np.random.default_rng(1), 0.2, 0.8, 6, 0.45, kernel=kernel)
    assert a.shape == (600, 3)
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_wlop_from_cgals_initial_subset_returns_cgals_output():
    """The same algorithm as CGAL's, not an approximation: started from the subset CGAL draws (its
    shuffle is the same on every call: 0 iterations return it), ours ends where CGAL ends."""
    rng = np.random.default_rng(3)
    p = _noisy_plane(4000, 0.1, rng)
    p[:, 2] += 0.5 * np.sin(p[:, 0])  # curved, so the attraction and the repulsion both matter
    start = cgal_wlop(p, fraction=0.25, radius=1.0, iterations=0)
    peer = cgal_wlop(p, fraction=0.25, radius=1.0, iterations=12)
    ours = wlop(p, None, radius=1.0, iterations=12, init=start)
    assert ours.shape == peer.shape == (1000, 3)
    assert np.abs(peer - start).max() > 0.05  # it did move
    np.testing.assert_allclose(ours, peer, atol=1e-8)


def test_wlop_denoises_a_plane_as_well_as_cgal():
    p = _noisy_plane(6000, 0.1, np.random.default_rng(0))
    inner = lambda a: a[(a[:, :2] > 1.5).all(axis=1) & (a[:, :2] < 8.5).all(axis=1)]  # noqa: E731 - away from borders
    ours = wlop(p, np.random.default_rng(1), fraction=0.25, radius=1.0, iterations=20)
    peer = cgal_wlop(p, fraction=0.25, radius=1.0, iterations=20)
    raw_err, our_err, cgal_err = (np.abs(inner(a)[:, 2]).mean() for a in (p, ours, peer))
    assert len(ours) == len(peer) == 1500
    assert our_err < 0.3 * raw_err and cgal_err < 0.3 * raw_err
    assert our_err < 2.0 * cgal_err, (our_err, cgal_err)


# ---------------------------------------------------------------- Table 4

def _plane_patches(scan, size=6.0, slab=1.5, min_points=40, purity=0.95):
    """Horizontal patches of the city (ground and roofs) chosen with the ground truth: a box whose
    raw points are, ≥ 95 %, returns from that very plane."""
    tri = scan.vertices[scan.triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    heights = np.unique(np.round(tri[n[:, 2] > 0.99][:, 0, 2], 3))
    lo, hi = scan.points.min(axis=0), scan.points.max(axis=0)
    out = []
    for z in heights:
        for x0 in np.arange(np.floor(lo[0]), hi[0], size):
            for y0 in np.arange(np.floor(lo[1]), hi[1], size):
                patch = box_patch(np.array([x0, y0, z - slab, x0 + size, y0 + size, z + slab]))
                m = patch.select(scan.points)
                if m.sum() < min_points:
                    continue
                on = (scan.true_normals[m, 2] > 0.99) & (np.abs(scan.true_points[m, 2] - z) < 0.01)
                if on.mean() >= purity:
                    out.append(patch)
    return out


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_table4_metric_falls_by_at_least_40_percent_on_consumer_gps_scan():
    from support.scenes import city_scan

    scan = city_scan(seed=2, n_viewpoints=12, noise="consumer-gps", lidar="vlp16", n_azimuth=300, z_range=(10, 20),
                     city_size=60.0, max_range=40.0, tilt=np.pi / 2)
    patches = _plane_patches(scan)
    assert len(patches) >= 20
    x, _, _ = process_points(scan.points, scan.origins, PipelineParams(wlop_radius=2.5), np.random.default_rng(0))
    t4 = table4(scan.points, x, patches)
    assert t4["n_before"] > 1000 and t4["n_after"] > 200
    assert t4["after"] <= 0.6 * t4["before"], t4  # the paper's Table 4: 2.86 → 1.73, −40 %


def test_plane_distance_is_exact_on_known_offsets():
    rng = np.random.default_rng(0)
    uv = rng.random((500, 2)) * 5
    p = np.r_[np.c_[uv, np.full(500, 0.2)], np.c_[uv, np.full(500, -0.2)]]  # mirror pairs about z = 0
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    np.testing.assert_allclose(plane_distances(p @ R.T + [3, -2, 7]), 0.2, atol=1e-9)


def test_chamfer_of_a_surface_to_itself_is_near_zero_and_grows_with_offset():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    t = np.array([[0, 1, 2], [0, 2, 3]])
    rng = np.random.default_rng(0)
    same = surface_distances((v, t), mesh=(v, t), n_samples=20_000, rng=rng)
    assert same["chamfer"] < 1e-6
    shifted = surface_distances((v, t), mesh=(v + [0, 0, 0.1], t), n_samples=20_000, rng=rng)
    assert shifted["chamfer"] == pytest.approx(0.1, abs=1e-4) and shifted["hausdorff"] == pytest.approx(0.1, abs=1e-4)


# ---------------------------------------------------------------- the bunny

@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_bunny_mesh_chamfer_below_raw_scans():
    folder = need_data("e_scan_and_reference_surface", "bun.conf").parent
    from aerotwin.recon.fileio import read_mesh

    reference = read_mesh(folder / "bun_zipper.ply")
    raw_all, _ = load_bunny(folder)  # every point of the five scans, as recorded
    raw, origins = load_bunny(folder, every=3)
    params = PipelineParams(wlop_fraction=0.5, wlop_radius=0.003, wlop_iterations=10, poisson_depth=8)
    res = reconstruct(raw, origins, params, np.random.default_rng(0))
    d_raw = surface_distances(reference, points=raw_all, rng=np.random.default_rng(1))
    d_mesh = surface_distances(reference, mesh=(res.mesh.vertices, res.mesh.triangles), rng=np.random.default_rng(1))
    assert d_raw["to_ref_mean"] < 2e-4  # bun.conf placed the scans onto the reference
    assert d_mesh["chamfer"] < d_raw["chamfer"], (d_mesh, d_raw)


# ---------------------------------------------------------------- degenerate tiles

def test_degenerate_inputs_are_named_and_planar_roofs_are_not():
    rng = np.random.default_rng(0)
    up = np.array([0.0, 0.0, 30.0])
    few = rng.random((50, 3))
    line = np.outer(rng.random(500), [1.0, 2.0, 0.5])
    sweep = np.c_[rng.random((500, 2)) * 10, np.zeros(500)]  # one 2D sweep: sensor in its own plane
    roof = np.c_[rng.random((2000, 2)) * 10, np.full(2000, 5.0)]
    assert "too few" in degeneracy(few, np.broadcast_to(up, few.shape), 200)
    assert "collinear" in degeneracy(line, np.broadcast_to(up, line.shape), 200)
    assert "one plane" in degeneracy(sweep, np.broadcast_to([5.0, 5.0, 0.0], sweep.shape), 200)
    assert degeneracy(roof, np.broadcast_to(up, roof.shape), 200) is None
    for pts, org in ((few, up), (line, up), (sweep, np.array([5.0, 5.0, 0.0]))):
        with pytest.raises(DegenerateTile):
            reconstruct(pts, np.broadcast_to(org, pts.shape), PipelineParams(), rng)
    res = reconstruct(roof, np.broadcast_to(up, roof.shape), PipelineParams(wlop_radius=1.0, poisson_depth=6), rng,
                      bounds=np.array([0.0, 0.0, 10.0, 10.0]))
    assert len(res.mesh.triangles) > 0
    assert np.abs(res.mesh.vertices[:, 2] - 5.0).max() < 0.2
    assert (res.mesh.normals[:, 2] > 0).mean() > 0.95  # faces the sensor above


def test_reconstructor_skips_and_counts_degenerate_tiles():
    from aerotwin.recon.reconstructor import Reconstructor

    rng = np.random.default_rng(0)
    r = Reconstructor(PipelineParams(wlop_radius=1.0, poisson_depth=6), tile_size=20.0, tile_margin=0.0,
                      min_new_points=10, max_tiles_per_round=10, rng=rng)
    line = np.outer(rng.random(300), [10.0, 0.0, 0.0]) + [1, 1, 0]                 # tile 0_0
    roof = np.c_[rng.random((3000, 2)) * 18 + [21, 1], np.full(3000, 5.0)]           # tile 1_0
    r.add(line, np.broadcast_to([5, 5, 30.0], line.shape), (35.0, -85.0, 200.0))
    r.add(roof, np.broadcast_to([30, 10, 30.0], roof.shape), (35.0, -85.0, 200.0))
    built = r.rebuild_round()
    assert [b.tile for b in built] == ["1_0"] and r.degenerate == 1 and r.built == 1
    assert r.rebuild_round() == []  # nothing new since
    c = built[0].vertices[built[0].triangles].mean(axis=1)
    assert (c[:, 0] >= 20).all() and (c[:, 0] < 40).all()  # cropped to its tile


# ---------------------------------------------------------------- tiles

def test_tile_store_matches_brute_force_assignment_and_margin():
    rng = np.random.default_rng(5)
    p = rng.uniform(-50, 50, size=(5000, 3))
    st = TileStore(size=20.0, margin=3.0)
    st.add(p[:2000], p[:2000])
    st.add(p[2000:], p[2000:])
    assert len(st) == 5000
    for tile in st.tiles:
        ix, iy = map(int, tile.split("_"))
        own = (np.floor(p[:, 0] / 20) == ix) & (np.floor(p[:, 1] / 20) == iy)
        assert st.count(tile) == own.sum()
        b = st.bounds(tile)
        want = (p[:, 0] >= b[0] - 3) & (p[:, 0] < b[2] + 3) & (p[:, 1] >= b[1] - 3) & (p[:, 1] < b[3] + 3)
        got, org = st.gather(tile)
        assert len(got) == want.sum()
        np.testing.assert_array_equal(np.sort(got[:, 0]), np.sort(p[want, 0].astype(np.float32)))
        np.testing.assert_array_equal(got, org)  # origins travel with their points
    busiest = st.due(1)[0]
    assert st.count(busiest) == max(st.count(t) for t in st.tiles)
    st.mark_built(busiest)
    assert busiest not in st.due(1)


# ---------------------------------------------------------------- glTF

def test_glb_loads_in_an_independent_reader_with_geo_zero_in_extras(tmp_path):
    import trimesh

    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    v = rng.normal(size=(30, 3)) * 10
    t = Delaunay(v[:, :2]).simplices  # every vertex used, no degenerate triangle: the GLB keeps them all
    path = write_glb(tmp_path / "tile.glb", v, t, geo_zero=(35.0456, -85.3097, 210.0), extras={"tile": "0_0"})
    scene = trimesh.load(path, process=False)
    geom = scene.to_mesh()  # node translation applied: positions are stored around the node's origin
    np.testing.assert_allclose(geom.vertices, v @ ENU_TO_GLTF.T, atol=1e-4)  # y up: (east, up, −north)
    np.testing.assert_array_equal(geom.faces, t)
    v2, t2, extras = read_glb(path)
    np.testing.assert_allclose(v2, v, atol=1e-4)
    assert extras["geo_zero"] == {"lat_deg": 35.0456, "lon_deg": -85.3097, "h_m": 210.0} and extras["tile"] == "0_0"
    assert np.isclose(np.linalg.det(ENU_TO_GLTF), 1.0)  # a rotation: windings stay counter-clockwise


def test_oversized_tile_is_thinned_before_wlop():
    rng = np.random.default_rng(0)
    p = np.c_[rng.random((5000, 2)) * 20, 0.05 * rng.standard_normal(5000)]
    x, _, n_in = process_points(p, np.broadcast_to([10.0, 10.0, 30.0], p.shape), PipelineParams(max_points=2000), rng)
    assert n_in <= 2000 and len(x) == round(0.25 * n_in)
