"""aerotwin recon: ``aerotwin recon --fleet F`` serves a fleet's map; ``aerotwin recon IN OUT`` converts a file."""

from __future__ import annotations

import logging

from aerotwin.common.runtime import setup_logging

from .config import ReconConfig

log = logging.getLogger(__name__)


def convert(cfg: ReconConfig) -> int:
    """File mode: IN (PLY/PCD/LAS/LAZ + sensor origins) → OUT (PLY or GLB, whole or tile by tile; or a 3D
    Tiles folder: one GLB per tile, a degenerate tile as its points)."""
    import numpy as np

    from aerotwin.formats.tiles3d import TileInput, write_tileset

    from .fileio import CrsError, SceneFrame, read_cloud, read_crs, sensor_origins, write_mesh
    from .poisson import Mesh
    from .reconstructor import build_tile
    from .tile_grid import TileStore
    from .tile_pipeline import DegenerateTile, reconstruct

    tiles3d = cfg.format == "3dtiles"
    if not tiles3d and cfg.output.lower().endswith("/"):
        raise ValueError(f"{cfg.output}: a folder; add --format 3dtiles for a tileset")
    pts, cols = read_cloud(cfg.input)
    crs, crs_failed = None, False
    try:
        crs = read_crs(cfg.input)
    except CrsError as e:
        crs_failed = True
        log.warning("%s; coordinates used as given, without a CRS%s", e,
                    " (the tileset is not placed on the globe)" if tiles3d and not cfg.geo_zero else "")
    geo = None
    if cfg.geo_zero:
        geo = tuple(float(v) for v in str(cfg.geo_zero).split(","))
        if len(geo) != 3 or not np.isfinite(geo).all():
            raise ValueError(f"--geo-zero {cfg.geo_zero!r}: expected lat,lon,h")
    origins = sensor_origins(pts, cols, cfg.sensor_origin, cfg.trajectory, cfg.origin_columns, cfg.time_column)
    try:
        frame = SceneFrame.choose(pts, crs, geo, enu=tiles3d)
    except CrsError as e:  # a CRS that parses but does not transform to WGS84 here
        log.warning("%s: %s; coordinates used as given, without a CRS", cfg.input, e)
        frame, crs, crs_failed = SceneFrame.choose(pts, None, geo, enu=tiles3d), None, True
    if tiles3d and frame.geo_zero is None and not crs_failed:
        log.warning("%s: no CRS and no --geo-zero: the tileset is in the file's own coordinates, not on the globe",
                    cfg.input)
    pts, origins = frame.to_scene(pts), frame.to_scene(origins)
    params = cfg.pipeline_params()
    rng = np.random.default_rng(cfg.seed)
    log.info("%s: %d points; scene frame %s%s; seed %d", cfg.input, len(pts), frame.kind,
             f" ({crs.name})" if crs else "", cfg.seed)
    results = []  # (tile id, its own points, Mesh or None)
    if cfg.whole:
        try:
            results.append(("whole", pts, reconstruct(pts, origins, params, rng).mesh))
        except DegenerateTile as e:
            if not tiles3d:
                raise ValueError(f"{cfg.input}: degenerate: {e}") from None
            log.warning("%s: degenerate (%s): written as points", cfg.input, e)
            results.append(("whole", pts, None))
    else:
        store = TileStore(cfg.tile_size, cfg.tile_margin)
        store.add(pts, origins)
        for tile in store.tiles:
            b = build_tile(store, tile, params, rng)
            if b.mesh is None:
                log.warning("tile %s (%d points): degenerate: %s: %s", tile, b.n_points, b.why,
                            "written as points" if tiles3d else "skipped")
            results.append((tile, b.own, b.mesh))
    built = [(t, m) for t, _, m in results if m is not None]
    extras = frame.extras()
    if tiles3d:
        ts = write_tileset(cfg.output, [
            TileInput(t, m.vertices if m is not None else own, m.triangles if m is not None else None,
                      m.normals if m is not None else None, points=own)
            for t, own, m in results], geo_zero=frame.geo_zero, extras=extras, offset=frame.offset)
        kinds = [v["extras"]["content"] for v in ts.leaves.values()]
        log.info("%s/tileset.json: %d tiles (%d meshes, %d as points, %d left out)", cfg.output, len(kinds),
                 kinds.count("mesh"), kinds.count("points"), len(ts.skipped))
        return 0
    if not built:
        log.error("no tile could be reconstructed (%d skipped)", len(results))
        return 1
    pieces = [m for _, m in built]
    offsets = np.cumsum([0] + [len(m.vertices) for m in pieces])[:-1]
    mesh = Mesh(np.concatenate([m.vertices for m in pieces]),
                np.concatenate([m.triangles + off for m, off in zip(pieces, offsets)]),
                np.concatenate([m.normals for m in pieces]))
    if cfg.output.lower().endswith(".glb"):
        write_mesh(cfg.output, frame.glb_vertices(mesh.vertices), mesh.triangles, mesh.normals, frame.geo_zero,
                   extras)
    else:  # PLY: the input's own coordinates (float64 in Open3D's PLY), normals unchanged by a scale
        write_mesh(cfg.output, frame.from_scene(mesh.vertices), mesh.triangles, mesh.normals)
    log.info("%s: %d vertices, %d triangles", cfg.output, len(mesh.vertices), len(mesh.triangles))
    return 0


def main(argv: list[str] | None = None) -> int:
    cfg = ReconConfig.from_args(argv)
    setup_logging(cfg.log_level)
    inp, out = getattr(cfg, "input", None), getattr(cfg, "output", None)
    if inp or out:
        if not (inp and out):
            log.error("file mode needs both IN and OUT")
            return 2
        try:
            return convert(cfg)
        except (OSError, ValueError) as e:  # CrsError, DegenerateMesh are ValueErrors: one line, no traceback
            log.error("%s", e)
            return 1
    from .node import run

    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
