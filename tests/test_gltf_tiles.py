"""Game-engine output that the ecosystem's own clients accept (issue 18).

Clients: the Khronos glTF-Validator (npm ``gltf-validator``, the reference implementation), loaders.gl's
3D Tiles reader in node, and three.js + 3d-tiles-renderer in Debian's chromium — all pinned in
``tests/js/package-lock.json`` and installed by ``make test``. Oracles: laspy's coordinates of a real LAS
file, the CRS its PROVENANCE.md documents, pymap3d for ECEF, and the readers' own parse of each tile.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import ARTIFACTS, REPO, bus_argv, client_session, need_data, stop_output

JS = REPO / "tests" / "js"
SENSOR_AUTZEN = "636590,849216,3000"      # feet, Oregon LCC: 900 m above the middle of the scan
SENSOR_FULLWAVE = "194293,8249116,1100"   # metres, UTM 23S: ~100 m above the UAV scan


def clients(*args: str) -> list[dict]:
    """Run tests/js/clients.mjs; one dict per JSON line it prints."""
    if shutil.which("node") is None or not (JS / "node_modules" / "gltf-validator").is_dir():
        pytest.skip("node and tests/js/node_modules are needed (make test runs `npm ci --prefix tests/js`)")
    r = subprocess.run(["node", str(JS / "clients.mjs"), *args], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, f"clients.mjs {args[0]} failed:\n{r.stderr[-3000:]}"
    return [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]


def assert_valid(paths) -> None:
    """Every GLB: 0 errors and 0 warnings in the Khronos validator."""
    paths = [str(p) for p in paths]
    assert paths, "no GLB to validate"
    reports = clients("validate", *paths)
    assert len(reports) == len(paths)
    bad = [r for r in reports if r["errors"] or r["warnings"]]
    assert not bad, "glTF-Validator:\n" + "\n".join(json.dumps(r)[:600] for r in bad)


def recon(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "aerotwin.recon", *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=240)


def read_tileset(path: Path) -> tuple[list[dict], dict]:
    """loaders.gl's reading: (one record per content tile, the summary)."""
    lines = clients("tileset", str(path))
    return lines[:-1], lines[-1]


def ecef_of(transform: list[float], enu: np.ndarray) -> np.ndarray:
    m = np.array(transform, dtype=np.float64).reshape(4, 4).T  # column-major
    return enu @ m[:3, :3].T + m[:3, 3]


# ---------------------------------------------------------------- geo-reference without precision loss

def test_projected_las_vertices_round_trip_through_glb_within_a_millimetre(tmp_path):
    """fullwave.laz (UTM 23S, y ≈ 8,249,100 m, where float32 steps by 1 m): a mesh of its own points,
    read back by trimesh (an independent reader) and moved by the recorded offset, lands within 1 mm of
    laspy's coordinates; the same points stored as plain float32 would not."""
    import laspy
    import trimesh
    from scipy.spatial import Delaunay, cKDTree

    from aerotwin.formats.gltf import ENU_TO_GLTF
    from aerotwin.recon.fileio import SceneFrame, read_crs, write_mesh

    src = need_data("d_airborne_lidar", "fullwave.laz")
    las = laspy.read(src)
    xyz = np.column_stack([las.x, las.y, las.z]).astype(np.float64)[::4]
    _, first = np.unique(np.round(xyz[:, :2], 3), axis=0, return_index=True)
    xyz = xyz[np.sort(first)]
    tri = Delaunay(xyz[:, :2]).simplices
    frame = SceneFrame.choose(xyz, read_crs(src))
    assert frame.kind == "crs"
    out = write_mesh(tmp_path / "fullwave.glb", frame.glb_vertices(frame.to_scene(xyz)), tri,
                     geo_zero=frame.geo_zero, extras=frame.extras())
    assert_valid([out])

    mesh = trimesh.load(out, process=False).to_mesh()   # node translation applied by the reader
    meta = json.loads(out.read_bytes()[20:20 + int.from_bytes(out.read_bytes()[12:16], "little")])["asset"]["extras"]
    scene = np.asarray(mesh.vertices, dtype=np.float64) @ ENU_TO_GLTF   # glTF (E, U, −N) -> (E, N, U)
    unit = np.array([meta["crs"]["unit_m"], meta["crs"]["unit_m"], meta["crs"]["vertical_unit_m"]])
    back = np.asarray(meta["offset"]) + scene / unit
    err, _ = cKDTree(xyz).query(back)
    assert err.max() < 1e-3, f"worst vertex {err.max() * 1000:.2f} mm from its LAS point"
    assert len(back) == len(np.unique(tri))  # every vertex the triangles use, each one back in place
    naive = np.abs(xyz.astype(np.float32).astype(np.float64) - xyz).max()
    assert naive > 0.01, "the test must be sensitive: raw float32 coordinates would lose centimetres here"


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_las_crs_from_its_vlrs_appears_in_the_extras_of_file_mode_glb(tmp_path):
    """The CRS each PROVENANCE.md names: fullwave.laz EPSG:32723 (WKT VLR); the GLB of `aerotwin recon IN
    OUT.glb` carries it with the offset and the WGS84 zero, validates 0/0, and its vertices, moved by the
    offset, lie over the scan."""
    from aerotwin.formats.gltf import read_glb

    src = need_data("d_airborne_lidar", "fullwave.laz")
    out = tmp_path / "fullwave.glb"
    r = recon(str(src), str(out), "--sensor-origin", SENSOR_FULLWAVE, "--tile-size", "25", "--tile-margin", "2",
              "--wlop-radius", "1.0", "--poisson-depth", "6")
    assert r.returncode == 0, r.stderr[-2000:]
    assert_valid([out])
    v, t, extras = read_glb(out)
    assert extras["crs"]["epsg"] == 32723 and "UTM zone 23S" in extras["crs"]["name"]
    assert extras["crs"]["unit_m"] == 1.0 and extras["scene_frame"] == "crs"
    lat, lon = extras["geo_zero"]["lat_deg"], extras["geo_zero"]["lon_deg"]
    assert -20 < lat < -14 and -48 < lon < -42          # UTM 23S covers 48°W–42°W, south of the equator
    crs_xyz = np.asarray(extras["offset"]) + v
    lo, hi = np.array([194267.4, 8249096.0, 989.9]), np.array([194318.3, 8249137.3, 1003.7])  # PROVENANCE.md
    inside = ((crs_xyz >= lo - 2.0) & (crs_xyz <= hi + 2.0)).all(axis=1)
    assert inside.mean() > 0.99 and len(t) > 100

    src2 = need_data("d_airborne_lidar", "autzen_trim.laz")   # GeoTIFF keys + WKT: Oregon LCC in feet
    from aerotwin.recon.fileio import read_crs

    crs = read_crs(src2)
    assert "Lambert_Conformal_Conic" in crs.name and crs.unit_m == pytest.approx(0.3048)
    # The README's placement of a `crs`-frame model: origin at geo_zero, north turned by grid_convergence_deg
    # clockwise of true north. Against the exact conversion (pyproj to WGS84, pymap3d to ENU) it is off only by
    # the projection's scale factor and the Earth's curvature over the scan: decimetres, not tens of metres.
    from aerotwin.recon.fileio import SceneFrame, read_cloud

    pts, _ = read_cloud(src2)
    frame = SceneFrame.choose(pts, crs)
    extras = frame.extras()
    g = np.radians(extras["grid_convergence_deg"])
    grid = frame.to_scene(pts[::50])
    placed = np.c_[grid[:, 0] * np.cos(g) + grid[:, 1] * np.sin(g), -grid[:, 0] * np.sin(g) + grid[:, 1] * np.cos(g),
                   grid[:, 2]]
    exact = SceneFrame("enu", frame.offset, crs, frame.geo_zero).to_scene(pts[::50])
    assert np.abs(placed - exact)[:, :2].max() < 0.5 < np.abs(grid - exact)[:, :2].max()


# ---------------------------------------------------------------- 3D Tiles from a real map

@pytest.fixture(scope="module")
def autzen_tileset(tmp_path_factory) -> Path:
    src = need_data("d_airborne_lidar", "autzen_trim.laz")
    out = tmp_path_factory.mktemp("autzen") / "tiles"
    r = recon(str(src), str(out), "--format", "3dtiles", "--sensor-origin", SENSOR_AUTZEN, "--tile-size", "100",
              "--tile-margin", "3", "--wlop-radius", "3", "--wlop-iterations", "10", "--wlop-fraction", "0.1",
              "--poisson-depth", "6")   # ~1.7 m cells: a coarse twin, enough for the clients to read and show
    assert r.returncode == 0, r.stderr[-2000:]
    return out / "tileset.json"


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_autzen_tileset_loads_in_loaders_gl_with_every_tile_inside_its_box(autzen_tileset):
    import pymap3d

    records, summary = read_tileset(autzen_tileset)
    doc = json.loads(autzen_tileset.read_text())
    assert doc["asset"]["version"] == "1.1" and not summary["errors"], summary["errors"]
    assert summary["contents"] == summary["parsed"] == len(records) >= 6
    assert summary["worst_outside_m"] == 0.0, "a tile's content lies outside its bounding box"
    assert all(r["type"] == "glTF" and r["mode"] == 4 for r in records) and summary["triangles"] > 10_000
    # Geometric error: each leaf's from its spacing (autzen: ~1.8 returns per m² -> 0.2-2 m), the parents' larger.
    assert all(0.05 < r["geometricError"] < 3.0 for r in records)
    assert_valid(autzen_tileset.parent / "tiles" / f"{r['extras']['tile']}.glb" for r in records)
    # On the globe: the root transform puts the scene origin at the WGS84 zero in the extras (pymap3d's
    # ECEF), and the scan's middle is the Autzen stadium in Eugene, Oregon (44.0582 N, 123.0687 W) within 1 km.
    gz = doc["asset"]["extras"]["geo_zero"]
    assert np.allclose(ecef_of(summary["transform"], np.zeros(3)),
                       pymap3d.geodetic2ecef(gz["lat_deg"], gz["lon_deg"], gz["h_m"]), atol=1e-6)
    up = ecef_of(summary["transform"], np.array([0.0, 0.0, 100.0]))
    assert np.allclose(pymap3d.ecef2geodetic(*up), (gz["lat_deg"], gz["lon_deg"], gz["h_m"] + 100.0), atol=1e-6)
    east, north = pymap3d.geodetic2enu(44.0582, -123.0687, gz["h_m"], gz["lat_deg"], gz["lon_deg"], gz["h_m"])[:2]
    box = doc["root"]["boundingVolume"]["box"]
    assert np.hypot(east - box[0], north - box[1]) < 1000.0, "the scan's middle is not near the Autzen stadium"


def test_browser_shows_the_autzen_tileset_with_3d_tiles_renderer(autzen_tileset):
    from tiles_page import show_tileset

    if not Path("/usr/bin/chromium").exists():
        pytest.skip("Debian's chromium is needed (make test installs it)")
    clients("validate")  # skips when the npm packages are absent
    shot = ARTIFACTS / "tiles3d_autzen.png"
    state = show_tileset(autzen_tileset, shot)
    want = sum(1 for _ in (autzen_tileset.parent / "tiles").glob("*.glb"))
    assert state.get("contents") == want, state
    assert state["loaded"] == want and state["failed"] == 0, f"waited for {want} tiles to load: {state}"
    assert f"tiles loaded {want} / {want}" in state["status"]
    assert state["lit_pixels"] > 20_000, f"the canvas is nearly blank: {state} ({shot})"
    assert not state["errors"], state


# ---------------------------------------------------------------- the recon service's GLBs and the export tool

def _fullwave_enu():
    """fullwave.laz's points in local ENU around the WGS84 position of their centre, with one sensor above."""
    from aerotwin.recon.fileio import SceneFrame, read_cloud, read_crs

    src = need_data("d_airborne_lidar", "fullwave.laz")
    pts, _ = read_cloud(src)
    frame = SceneFrame.choose(pts, read_crs(src), enu=True)
    origin = frame.to_scene(np.array([[float(v) for v in SENSOR_FULLWAVE.split(",")]]))[0]
    return frame.to_scene(pts), origin, frame.geo_zero


@pytest.fixture(scope="module")
def fullwave_built():
    """The live reconstructor (the service's core) fed fullwave's points in ENU, after one rebuild round."""
    from aerotwin.recon.tile_pipeline import PipelineParams
    from aerotwin.recon.reconstructor import Reconstructor

    pts, origin, geo = _fullwave_enu()
    r = Reconstructor(PipelineParams(wlop_radius=1.0, poisson_depth=6), 20.0, 2.0, 200, 99, np.random.default_rng(0))
    r.add(pts, np.broadcast_to(origin, pts.shape), geo)
    built = sorted(r.rebuild_round(), key=lambda b: b.tile)
    assert len(built) >= 4
    return r, built, pts, origin, geo


def test_every_glb_the_live_reconstructor_exports_validates_and_its_tileset_reads(tmp_path, fullwave_built):
    """The service's export path (node.py calls Reconstructor.export per rebuilt tile): real UAV points in
    ENU, tiles rebuilt, each GLB 0/0 in the validator, tileset.json current and read by loaders.gl."""
    r, built, _, _, _ = fullwave_built
    paths = [r.export(b, tmp_path, "uav") for b in built]
    assert_valid(paths)
    records, summary = read_tileset(tmp_path / "tileset.json")
    assert summary["parsed"] == len(built) and not summary["errors"] and summary["worst_outside_m"] == 0.0
    assert {rec["extras"]["tile"] for rec in records} == {b.tile for b in built}


def test_the_recon_service_keeps_a_valid_tileset_current_as_tiles_are_rebuilt(zenoh_router, tmp_path, fullwave_built):
    """The real service (`aerotwin recon --export-dir`) on a real router: map points of one tile, then of a
    second; tileset.json follows each rebuild, and every GLB the service wrote is 0/0 in the validator."""
    from aerotwin.bus_schema import MapPoints, keys

    from conftest import wait_for

    _, built, pts, origin, geo = fullwave_built
    a, b = built[0].bounds, built[1].bounds
    in_a = (pts[:, 0] >= a[0]) & (pts[:, 0] < a[2]) & (pts[:, 1] >= a[1]) & (pts[:, 1] < a[3])
    in_b = (pts[:, 0] >= b[0]) & (pts[:, 0] < b[2]) & (pts[:, 1] >= b[1]) & (pts[:, 1] < b[3])
    fleet, out = "live", tmp_path / "live"
    cmd = [sys.executable, "-m", "aerotwin.recon", *bus_argv(zenoh_router), "--fleet", fleet, "--instance", "t",
           "--tile-size", "20", "--tile-margin", "2", "--min-new-points", "200", "--rebuild-period-s", "0.5",
           "--wlop-radius", "1.0", "--poisson-depth", "6", "--fill-timeout-s", "1", "--export-dir", str(out)]
    s = client_session(zenoh_router)
    beats = []
    hb = s.declare_subscriber(keys.health("recon", "t"), lambda sample: beats.append(1))
    pub = s.declare_publisher(keys.map_points(fleet))
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def tiles_listed() -> set:
        try:
            doc = json.loads((out / "tileset.json").read_text())
        except (OSError, ValueError):
            return set()
        stack, found = [doc["root"]], set()
        while stack:
            t = stack.pop()
            stack += t.get("children", [])
            if "content" in t:
                found.add(t["extras"]["tile"])
        return found

    def send(mask, seq):
        p = pts[mask].astype(np.float32)
        pub.put(MapPoints(t=0.0, seq=seq, drone="d0", points=p, geo_zero=geo,
                          sensor_origins=np.broadcast_to(origin, p.shape).astype(np.float32)).encode())

    try:
        wait_for(lambda: beats, timeout=60, period=0.2, what="the recon service's first heartbeat (it is wired)")
        send(in_a, 0)
        wait_for(lambda: tiles_listed() == {built[0].tile}, timeout=60, period=0.5,
                 what=f"tileset.json listing tile {built[0].tile}")
        send(in_b, 1)
        wait_for(lambda: tiles_listed() == {built[0].tile, built[1].tile}, timeout=60, period=0.5,
                 what=f"tileset.json listing {built[1].tile} too")
    finally:
        log = stop_output(proc)
        pub.undeclare()
        hb.undeclare()
        s.close()
    assert "Traceback" not in log, log[-3000:]
    glbs = sorted(out.glob("*.glb"))
    assert {p.name for p in glbs} == {f"{fleet}_{built[0].tile}.glb", f"{fleet}_{built[1].tile}.glb"}
    assert_valid(glbs)
    records, summary = read_tileset(out / "tileset.json")
    assert summary["parsed"] == 2 and not summary["errors"] and summary["worst_outside_m"] == 0.0


def test_export_tool_writes_the_twin_as_3d_tiles_from_the_bus(zenoh_router, tmp_path, fullwave_built):
    """`aerotwin export --format 3dtiles` against a real router: a stand-in processor serves map/cloud
    (fullwave's points), a stand-in recon serves map/mesh/* (real meshes of some tiles, one degenerate).
    Meshed tiles become mesh content, the rest points; the degenerate mesh is one line and its points."""
    from aerotwin.bus_schema import MapPoints, MeshTile, keys

    fleet = "tiles"
    _, built, pts, origin, geo = fullwave_built
    served = built[:2]                       # meshed; the rest of the map is "not yet meshed"
    broken = built[2]                        # a mesh whose triangles have no area: degenerate
    meshes = [MeshTile(t=0.0, seq=0, tile=b.tile, vertices=b.vertices.astype(np.float32),
                       triangles=b.triangles.astype(np.uint32), normals=b.normals.astype(np.float32), geo_zero=geo,
                       bounds=b.bounds, source_points=b.source_points, version=b.version) for b in served]
    meshes.append(MeshTile(t=0.0, seq=0, tile=broken.tile, vertices=broken.vertices[:3].astype(np.float32),
                           triangles=np.array([[0, 0, 1], [1, 2, 2]], np.uint32), geo_zero=geo,
                           bounds=broken.bounds, version=1))
    half = len(pts) // 2
    chunks = [MapPoints(t=0.0, seq=k, drone="", points=p.astype(np.float32),
                        sensor_origins=np.broadcast_to(origin, p.shape).astype(np.float32), geo_zero=geo,
                        chunk=k, chunks=2) for k, p in enumerate((pts[:half], pts[half:]))]

    s = client_session(zenoh_router)
    lock = threading.Lock()
    asked = []

    def on_cloud(query):
        for c in chunks:
            query.reply(keys.map_cloud(fleet), c.encode())

    def on_mesh(query):
        with lock:
            asked.append(str(query.selector))
        for m in meshes:
            query.reply(keys.map_mesh(fleet, m.tile), m.encode())

    qs = [s.declare_queryable(keys.map_cloud(fleet), on_cloud), s.declare_queryable(keys.map_mesh(fleet, "*"), on_mesh)]
    out = tmp_path / "twin"
    try:
        p = subprocess.run([sys.executable, "-m", "aerotwin.cli", "export", "--fleet", fleet, str(out), "--format",
                            "3dtiles", "--store", "", *bus_argv(zenoh_router)],
                           cwd=REPO, capture_output=True, text=True, timeout=120)
    finally:
        for q in qs:
            q.undeclare()
        s.close()
    assert p.returncode == 0, p.stdout + p.stderr
    assert asked, "the export tool never asked map/mesh/*"
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if broken.tile in ln and "degenerate" in ln]
    assert len(lines) == 1, p.stdout + p.stderr

    records, summary = read_tileset(out / "tileset.json")
    assert not summary["errors"] and summary["worst_outside_m"] == 0.0
    meshed = {rec["extras"]["tile"] for rec in records if rec["mode"] == 4}
    assert meshed == {b.tile for b in served}                         # the degenerate one is not a mesh
    # Every map point is either under a served mesh or in exactly one point tile (the degenerate tile's
    # points among them): nothing lost, nothing twice.
    covered = np.zeros(len(pts), bool)
    for b in served:
        covered |= (pts[:, 0] >= b.bounds[0]) & (pts[:, 0] < b.bounds[2]) & (pts[:, 1] >= b.bounds[1]) & (
            pts[:, 1] < b.bounds[3])
    assert summary["points"] == int((~covered).sum())
    from test_tiles3d import check_tree

    check_tree(out / "tileset.json", pts[~covered].astype(np.float32).astype(np.float64))
    assert_valid((out / "tiles").glob("*.glb"))
    # The root transform is the ENU frame of the map's geo zero (pymap3d as the oracle, vertex by vertex).
    import pymap3d

    from aerotwin.formats.gltf import read_glb

    v, _, _ = read_glb(out / "tiles" / f"{served[0].tile}.glb")
    want = np.column_stack(pymap3d.enu2ecef(v[:, 0], v[:, 1], v[:, 2], *geo))
    assert np.abs(ecef_of(summary["transform"], v) - want).max() < 1e-3


# ---------------------------------------------------------------- bad input

def _las_with(path: Path, pts: np.ndarray, wkt: str | None) -> Path:
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = [0.001] * 3
    header.offsets = np.floor(pts.min(axis=0))
    if wkt is not None:
        header.global_encoding.wkt = True
        header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts.T
    las.write(str(path))
    return path


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
def test_unreadable_crs_and_a_degenerate_tile_give_one_line_each_and_the_rest_is_written(tmp_path):
    rng = np.random.default_rng(3)
    base = np.array([500_000.0, 4_100_000.0, 0.0])
    roof = lambda x0, z: np.c_[rng.random((1500, 2)) * 18 + [x0 + 1, 1], z + 0.01 * rng.standard_normal(1500)]
    line = np.outer(np.linspace(0, 10, 400), [1.0, 0.0, 0.0]) + [65.0, 5.0, 3.0]      # tile 3_0: collinear
    pts = np.r_[roof(0, 5.0), roof(20, 8.0), line] + base
    src = _las_with(tmp_path / "bad_crs.las", pts, 'PROJCS["broken",GEOGCS[')
    sensor = ",".join(str(v) for v in base + [20, 10, 40])
    out = tmp_path / "tiles"
    r = recon(str(src), str(out), "--format", "3dtiles", "--sensor-origin", sensor, "--tile-size", "20",
              "--tile-margin", "2", "--wlop-radius", "1.0", "--poisson-depth", "6")
    assert r.returncode == 0, r.stderr[-2000:]
    log = r.stderr.splitlines()
    crs_lines = [ln for ln in log if "CRS" in ln and "unreadable" in ln]
    degenerate = [ln for ln in log if "degenerate" in ln]
    assert len(crs_lines) == 1 and len(degenerate) == 1 and len([ln for ln in log if "WARNING" in ln]) == 2, r.stderr
    assert "Traceback" not in r.stderr
    records, summary = read_tileset(out / "tileset.json")
    meshes = [rec for rec in records if rec["mode"] == 4]
    points = [rec for rec in records if rec["mode"] == 0]
    assert len(points) == 1 and len(meshes) >= 2 and not summary["errors"] and summary["worst_outside_m"] == 0.0
    from aerotwin.formats.gltf import read_glb

    v, _, _ = read_glb(out / "tiles" / f"{points[0]['extras']['tile']}.glb")   # the collinear tile, as points
    assert len(v) > 100 and np.ptp(v[:, 1]) < 1e-3 and np.ptp(v[:, 2]) < 1e-3
    # Not on the globe, but in the file's own coordinates: the root transform is the offset.
    v = np.array([[0.0, 0.0, 0.0]])
    assert np.allclose(ecef_of(summary["transform"], v)[0], base)   # the data's minimum in whole kilometres
    assert_valid((out / "tiles").glob("*.glb"))


def test_a_mesh_that_degenerates_in_the_tileset_writer_is_one_line_and_its_points(tmp_path, caplog):
    from aerotwin.formats.tiles3d import TileInput, write_tileset

    rng = np.random.default_rng(4)
    p = rng.random((50, 3)) * 10
    flat = np.zeros((3, 3))
    tiles = [TileInput("good", p, None), TileInput("flat", flat, np.array([[0, 1, 2]]), points=p + [20, 0, 0]),
             TileInput("empty", np.full((4, 3), np.nan), None), TileInput("bare", flat, np.array([[0, 1, 2]]))]
    with caplog.at_level(logging.WARNING, logger="aerotwin.formats.tiles3d"):
        ts = write_tileset(tmp_path, tiles, geo_zero=(35.0, -85.0, 200.0))
    lines = [rec.getMessage() for rec in caplog.records]
    assert all(len([ln for ln in lines if name in ln]) == 1 for name in ("flat", "empty", "bare")), lines
    # good's and flat's points pooled (100 <= a leaf's budget): one point tile of both, no mesh
    assert sorted(ts.pool) == ["flat", "good"] and not ts.meshes
    assert {k: v["extras"]["content"] for k, v in ts.leaves.items()} == {"p": "points"}
    records, summary = read_tileset(tmp_path / "tileset.json")
    assert summary["parsed"] == 1 and summary["points"] == 100 and summary["worst_outside_m"] == 0.0
    assert_valid((tmp_path / "tiles").glob("*.glb"))
