"""aerotwin recon: ``aerotwin recon --fleet F`` serves a fleet's map; ``aerotwin recon IN OUT`` converts a file."""

from __future__ import annotations

import logging

from aerotwin.common.runtime import setup_logging

from .config import ReconConfig

log = logging.getLogger(__name__)


def convert(cfg: ReconConfig) -> int:
    """File mode: IN (PLY/PCD/LAS/LAZ + sensor origins) → OUT (PLY or GLB), whole or tile by tile."""
    import numpy as np

    from .fileio import read_cloud, sensor_origins, write_mesh
    from .pipeline import DegenerateTile, reconstruct
    from .poisson import Mesh
    from .tiles import TileStore

    pts, cols = read_cloud(cfg.input)
    origins = sensor_origins(pts, cols, cfg.sensor_origin, cfg.trajectory, cfg.origin_columns, cfg.time_column)
    params = cfg.pipeline_params()
    rng = np.random.default_rng(cfg.seed)
    log.info("%s: %d points; seed %d", cfg.input, len(pts), cfg.seed)
    if cfg.whole:
        pieces = [reconstruct(pts, origins, params, rng).mesh]
    else:
        store = TileStore(cfg.tile_size, cfg.tile_margin)
        store.add(pts, origins)
        pieces, skipped = [], 0
        for tile in store.tiles:
            p, o = store.gather(tile)
            try:
                pieces.append(reconstruct(p, o, params, rng, bounds=store.bounds(tile)).mesh)
            except DegenerateTile as e:
                skipped += 1
                log.warning("tile %s skipped (%d points): degenerate: %s", tile, len(p), e)
        if not pieces:
            log.error("no tile could be reconstructed (%d skipped)", skipped)
            return 1
    offsets = np.cumsum([0] + [len(m.vertices) for m in pieces])[:-1]
    mesh = Mesh(np.concatenate([m.vertices for m in pieces]),
                np.concatenate([m.triangles + off for m, off in zip(pieces, offsets)]),
                np.concatenate([m.normals for m in pieces]))
    write_mesh(cfg.output, mesh.vertices, mesh.triangles, mesh.normals)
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
        except (OSError, ValueError) as e:
            log.error("%s", e)
            return 1
    from .node import run

    return run(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
