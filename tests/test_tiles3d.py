"""3D Tiles level of detail (issue 31 item 3): point tiles split by count, parents carrying a subsample.

Oracles: the input points themselves (every one is in exactly one tile, matched one to one), the boxes and
errors the 3D Tiles 1.1 spec requires of a tree (contents inside their box, children's boxes inside their
parent's, a child's geometric error never above its parent's), the budgets stated in ``TilesetParams``, and
loaders.gl (the ecosystem's reader, tests/js) decoding every tile of every airborne file in the shared data,
and selecting tiles by screen-space error as CesiumJS does.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, bus_argv, data_root

JS = REPO / "tests" / "js"


def node_js(script: str, *args: str) -> list[dict]:
    import shutil

    if shutil.which("node") is None or not (JS / "node_modules" / "@loaders.gl" / "3d-tiles").is_dir():
        pytest.skip("node and tests/js/node_modules are needed (make test runs `npm ci --prefix tests/js`)")
    r = subprocess.run(["node", str(JS / script), *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{script} failed:\n{r.stderr[-3000:]}"
    return [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]


def glb_positions(path: Path) -> tuple[np.ndarray, bool, dict]:
    """(positions in the tile's z-up frame, is it POINTS, asset extras) of a GLB, read straight from the
    glTF 2.0 container (spec: 12-byte header, JSON chunk, BIN chunk): node translation + POSITION, then
    glTF's y-up turned z-up as 3D Tiles does, (x, y, z) -> (x, -z, y). An independent reader of the writer."""
    raw = Path(path).read_bytes()
    assert raw[:4] == b"glTF" and int.from_bytes(raw[4:8], "little") == 2
    n = int.from_bytes(raw[12:16], "little")
    doc = json.loads(raw[20:20 + n])
    binary = raw[20 + n + 8:]
    node = doc["nodes"][0]
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    acc = doc["accessors"][prim["attributes"]["POSITION"]]
    view = doc["bufferViews"][acc["bufferView"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    xyz = np.frombuffer(binary, "<f4", acc["count"] * 3, start).reshape(-1, 3).astype(np.float64)
    xyz = xyz + node.get("translation", [0.0, 0.0, 0.0])
    return np.c_[xyz[:, 0], -xyz[:, 2], xyz[:, 1]], prim.get("mode", 4) == 0, doc["asset"].get("extras", {})


def check_tree(tileset: Path, points: np.ndarray, params=None) -> dict:
    """Check a tileset against its input points and the spec's tree rules; returns its shape.

    - every input point is in exactly one point tile (one-to-one, within 1 mm after float32), none else;
    - every content lies inside its tile's box, every child's box inside its parent's, and a child's
      geometric error is never above its parent's; a tile with children says how it refines (ADD);
    - budgets: a point tile without children holds <= leaf_max_points; a parent's content <= lod_points plus
      the sparse quadrants merged into it (< leaf_min_points each); every point tile but the root holds
      >= leaf_min_points."""
    from scipy.spatial import cKDTree

    from aerotwin.formats.tiles3d import TilesetParams

    par = params or TilesetParams()
    doc = json.loads(Path(tileset).read_text())
    folder = Path(tileset).parent
    assert doc["asset"]["version"] == "1.1" and doc["geometricError"] >= doc["root"]["geometricError"]
    assert doc["root"]["refine"] in ("ADD", "REPLACE")
    found, point_tiles, meshes, depth = [], [], [], 0
    stack = [(doc["root"], None, 0)]
    while stack:
        tile, parent, level = stack.pop()
        depth = max(depth, level)
        box = np.asarray(tile["boundingVolume"]["box"], float)
        assert np.allclose(box[3:], [box[3], 0, 0, 0, box[7], 0, 0, 0, box[11]]), "boxes are axis-aligned here"
        lo, hi = box[:3] - box[[3, 7, 11]], box[:3] + box[[3, 7, 11]]
        if parent is not None:
            plo, phi, perr = parent
            assert (lo >= plo - 1e-6).all() and (hi <= phi + 1e-6).all(), "a child's box outside its parent's"
            assert tile["geometricError"] <= perr, "a child's geometric error above its parent's"
        kids = tile.get("children", [])
        if kids:
            assert tile.get("refine", "ADD") == "ADD"
        for k in kids:
            stack.append((k, (lo, hi, tile["geometricError"]), level + 1))
        if "content" not in tile:
            continue
        v, is_points, extras = glb_positions(folder / tile["content"]["uri"])
        assert (v >= lo).all() and (v <= hi).all(), f"{tile['content']['uri']}: content outside its box"
        if is_points:
            found.append(v)
            point_tiles.append({"points": len(v), "children": len(kids), "root": parent is None,
                                "lod": tile["extras"]["lod"]})
        else:
            meshes.append(extras["tile"])
    got = np.concatenate(found) if found else np.zeros((0, 3))
    want = np.asarray(points, float).reshape(-1, 3)
    assert len(got) == len(want), f"{len(got)} points in the tiles, {len(want)} put in"
    if len(want):
        uniq, inverse, mult = np.unique(want, axis=0, return_inverse=True, return_counts=True)
        d, idx = cKDTree(uniq).query(got)
        assert d.max() < 1e-3, f"a tile point {d.max():.4f} m from every input point"
        assert (np.bincount(idx, minlength=len(uniq)) == mult).all(), "an input point in no tile, or in two"
    for t in point_tiles:
        if not t["children"]:
            assert t["points"] <= par.leaf_max_points, t
        if t["lod"] == "subsample":
            assert t["points"] <= par.lod_points + 4 * (par.leaf_min_points - 1), t
        if not t["root"]:
            assert t["points"] >= par.leaf_min_points, t
    leaves = [t["points"] for t in point_tiles if not t["children"]]
    return {"point_tiles": len(point_tiles), "leaves": len(leaves), "leaf_min": min(leaves, default=0),
            "leaf_max": max(leaves, default=0), "depth": depth, "meshes": meshes}


def airborne_files() -> list[Path]:
    """Every LAS / LAZ / PCD under the shared airborne folder (whatever a user's copy holds)."""
    root = data_root() / "d_airborne_lidar"
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in (".las", ".laz", ".pcd"))


def enu_of(path: Path):
    """(points in the scene frame, geo zero or None, offset): as `aerotwin recon IN OUT --format 3dtiles` puts them."""
    from aerotwin.recon.fileio import SceneFrame, read_cloud, read_crs

    pts, _ = read_cloud(path)
    frame = SceneFrame.choose(pts, read_crs(path), enu=True)
    return frame.to_scene(pts), frame.geo_zero, frame.offset


# ---------------------------------------------------------------- the tree, by its own rules

@pytest.mark.slow  # real sizes: seconds, the whole suite, not make test-fast
def test_a_dense_block_splits_deep_and_a_sparse_field_stays_in_few_tiles(tmp_path):
    """Real-size contrast: a 60 m block of 120,000 returns beside 3,000 returns strewn over 2 km². The block
    is cut until its leaves fit; the field never makes a tile below the minimum (its returns stay in parents)."""
    from aerotwin.formats.tiles3d import TilesetParams, map_tiles, write_tileset

    rng = np.random.default_rng(7)
    block = np.c_[rng.random((120_000, 2)) * 60 + [500, 500], rng.random(120_000) * 20]
    field = np.c_[rng.random((3_000, 2)) * [2000, 1000], rng.normal(0, 0.3, 3_000)]
    pts = np.r_[block, field]
    par = TilesetParams(leaf_max_points=8_000, leaf_min_points=200, lod_points=2_000)
    ts = write_tileset(tmp_path, map_tiles(pts, []), geo_zero=(47.0, 8.0, 400.0), params=par)
    shape = check_tree(tmp_path / "tileset.json", pts, par)
    assert shape["depth"] >= 3 and shape["leaves"] >= 120_000 / par.leaf_max_points
    # The sparse field is ~1.5 returns per 1000 m²: no tile is made only of it below the minimum.
    assert shape["leaf_min"] >= par.leaf_min_points
    assert len(ts.point_tiles) <= 2 * len(pts) / par.lod_points
    # A parent's subsample is spatially uniform: the root's points cover the whole map, the field too.
    root, _, _ = glb_positions(tmp_path / "tiles" / "p.glb")
    assert root[:, 0].max() > 1900 and root[:, 1].max() > 900 and (root[:, 0] < 400).sum() > 100


@pytest.mark.slow  # real sizes: seconds, the whole suite, not make test-fast
def test_meshes_hang_at_the_leaves_that_cover_them_and_degenerate_ones_join_the_points(tmp_path):
    """A 6 × 6 grid of recon-like mesh tiles over a point field: each mesh once, under nodes of <= 4 meshes
    each, inside every ancestor's box; a degenerate mesh is one line and its points join the pool."""
    from aerotwin.formats.tiles3d import TileInput, TilesetParams, write_tileset

    rng = np.random.default_rng(3)
    tiles = []
    for i in range(6):
        for j in range(6):
            x, y = 20.0 * i, 20.0 * j
            v = np.array([[x, y, 0], [x + 20, y, 0], [x + 20, y + 20, 1], [x, y + 20, 1]], float)
            tiles.append(TileInput(f"{i}_{j}", v, np.array([[0, 1, 2], [0, 2, 3]]),
                                   points=np.c_[rng.random((300, 2)) * 20 + [x, y], rng.random(300)]))
    under = np.c_[rng.random((500, 2)) * 20 + [200, 0], rng.random(500)]
    tiles.append(TileInput("broken", np.zeros((3, 3)), np.array([[0, 1, 2]]), points=under))
    field = np.c_[rng.random((30_000, 2)) * [300, 120] + [130, 0], rng.random(30_000)]
    tiles.append(TileInput("points", field))
    par = TilesetParams(leaf_max_points=4_000, lod_points=1_000)
    ts = write_tileset(tmp_path, tiles, params=par)
    shape = check_tree(tmp_path / "tileset.json", np.r_[field, under], par)   # the pool: field + broken's
    assert sorted(shape["meshes"]) == sorted(f"{i}_{j}" for i in range(6) for j in range(6))
    assert ts.skipped == [] and "broken" in ts.pool and "broken" not in ts.meshes
    doc = json.loads((tmp_path / "tileset.json").read_text())
    stack = [doc["root"]]
    while stack:
        t = stack.pop()
        kids = t.get("children", [])
        assert sum(1 for k in kids if k.get("extras", {}).get("content") == "mesh") <= par.max_children
        stack += kids


def test_refreshing_a_tileset_drops_point_tiles_that_are_gone(tmp_path):
    """recon --export-dir rewrites the tileset after every tile: a tile that was points and is now a mesh
    leaves no stale point GLB behind, and the tree is checked again."""
    from aerotwin.formats.tiles3d import TileInput, Tileset

    rng = np.random.default_rng(5)
    pts = np.c_[rng.random((2_000, 2)) * 20, rng.random(2_000)]
    ts = Tileset(tmp_path)
    ts.put(TileInput("0_0", pts))
    ts.write()
    assert (tmp_path / "tiles" / "p.glb").exists()
    v = np.array([[0, 0, 0], [20, 0, 0], [20, 20, 1], [0, 20, 1]], float)
    assert ts.put(TileInput("0_0", v, np.array([[0, 1, 2], [0, 2, 3]]), points=pts)) == "mesh"
    ts.write()
    assert sorted(p.name for p in (tmp_path / "tiles").glob("*.glb")) == ["0_0.glb"]
    assert check_tree(tmp_path / "tileset.json", np.zeros((0, 3)))["meshes"] == ["0_0"]


def test_the_leaf_minimum_is_at_least_recons_minimum_points():
    """Recon skips a tile with fewer than its min_points as degenerate; no point tile is sparser."""
    from aerotwin.formats.tiles3d import TilesetParams
    from aerotwin.recon.tile_pipeline import PipelineParams

    assert TilesetParams().leaf_min_points >= PipelineParams().min_points
    with pytest.raises(ValueError):
        TilesetParams(leaf_max_points=100, leaf_min_points=200)


# ---------------------------------------------------------------- every airborne file, read by loaders.gl

@pytest.mark.slow  # reads every shared airborne file and runs node per tileset
@pytest.mark.parametrize("budget", ["default", "small"])
def test_every_airborne_file_gives_a_tileset_loaders_gl_reads_point_for_point(tmp_path, budget):
    """Each LAS / LAZ / PCD in d_airborne_lidar (1,065 to 110,000 returns), written as 3D Tiles with the
    defaults and with a small budget (so even the 1,065-point file is a tree): the oracle checks above, and
    loaders.gl decodes every tile, its points summing to the file's, each inside its box."""
    from aerotwin.formats.tiles3d import TilesetParams, map_tiles, write_tileset

    files = airborne_files()
    if not files:
        pytest.skip(f"no airborne LAS/LAZ/PCD under {data_root() / 'd_airborne_lidar'} (set AEROTWIN_DATA)")
    par = TilesetParams() if budget == "default" else TilesetParams(leaf_max_points=1200, leaf_min_points=200,
                                                                     lod_points=300)
    want = {}
    for src in files:
        pts, geo, offset = enu_of(src)
        out = tmp_path / src.stem
        write_tileset(out, map_tiles(pts, []), geo_zero=geo, offset=offset, params=par)
        shape = check_tree(out / "tileset.json", pts, par)
        assert shape["point_tiles"] <= max(1, len(pts) // par.leaf_min_points), (src.name, shape)
        want[str(out / "tileset.json")] = (src.name, len(pts), shape["point_tiles"])
    for summary in node_js("clients.mjs", "tilesets", *want):
        name, n, tiles = want[summary["file"]]
        assert not summary["errors"], (name, summary["errors"])
        assert summary["contents"] == summary["parsed"] == tiles, (name, summary)
        assert summary["points"] == n and summary["worst_outside_m"] == 0.0, (name, summary)
        del want[summary["file"]]
    assert not want, f"loaders.gl gave no summary for {want}"


@pytest.mark.slow  # a real export through the CLI and node
def test_the_sparse_uav_file_exported_by_aerotwin_export_is_a_few_full_tiles_with_level_of_detail(
        zenoh_router, tmp_path):
    """The sparse-LAS case (issue 31): fullwave.laz (10,750 UAV returns over 51 × 41 m) in a processor store,
    exported by `aerotwin export --format 3dtiles` as a user runs it (recon not running). With the defaults it
    is one tile of every point (a fixed 20 m grid made 9; a fine one thousands of 1-3 points); with a small
    budget every tile but the root holds >= the minimum, loaders.gl reads all of it, and a CesiumJS-style
    selection draws only the root's subsample from 3 km up, more from 50 m, every point from 20 m."""
    from aerotwin.processor.store import MapStore, store_path

    src = data_root() / "d_airborne_lidar" / "fullwave.laz"
    if not src.exists():
        pytest.skip(f"{src} not found (set AEROTWIN_DATA)")
    pts, geo, _ = enu_of(src)
    store = MapStore(store_path(tmp_path / "store", "uav"), fsync=False)
    store.append("d0", 0.0, 0, geo, pts.astype(np.float32), np.zeros_like(pts, np.float32))
    store.close()
    exported = pts.astype(np.float32).astype(np.float64)
    from aerotwin.formats.tiles3d import TilesetParams

    shapes = {}
    for name, flags, par in (("default", [], TilesetParams()),
                             ("small", ["--tile-points", "2000", "--tile-min-points", "200", "--lod-points", "500"],
                              TilesetParams(leaf_max_points=2000, leaf_min_points=200, lod_points=500))):
        out = tmp_path / name
        r = subprocess.run([sys.executable, "-m", "aerotwin.cli", "export", "--fleet", "uav", str(out), "--format",
                            "3dtiles", "--store", str(tmp_path / "store"), "--mesh-timeout-s", "2", *flags,
                            *bus_argv(zenoh_router)], cwd=REPO, capture_output=True, text=True, timeout=180)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "Traceback" not in r.stderr
        shapes[name] = check_tree(out / "tileset.json", exported, par)
        summary = node_js("clients.mjs", "tileset", str(out / "tileset.json"))[-1]
        assert not summary["errors"] and summary["points"] == len(pts) and summary["worst_outside_m"] == 0.0
    assert shapes["default"]["point_tiles"] == 1
    small = shapes["small"]
    assert small["depth"] >= 1 and small["leaf_min"] >= 200 and small["point_tiles"] <= len(pts) // 200
    views = node_js("tileset_lod.mjs", str(tmp_path / "small" / "tileset.json"), "16", "3000", "50", "20")
    far, mid, near, total = views
    assert total["total_points"] == len(pts)
    assert far["tiles"] == 1 and far["points"] <= 500 + 4 * 199      # the root's subsample (+ merged quadrants)
    assert near["points"] == len(pts) and near["tiles"] == small["point_tiles"]
    assert far["points"] < mid["points"] < near["points"]   # more detail as the camera comes down
