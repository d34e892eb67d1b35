"""The reconstructor on the bus: map points in, one MeshTile per rebuilt tile out; a queryable on
``map/mesh/*`` answers every tile's newest mesh to late joiners.

Overload policy (issue 32): map points are never dropped (each holds only the points new since the last); the
handler only files them into tiles, so it keeps up with any processor. The expensive part coalesces: a rebuild
round takes the due (dirty) tiles with ALL the points filed into them since their last build, however many map
points messages brought them, so falling behind makes rebuilds rarer and larger, never a growing queue. The
heartbeat counts it: ``coalesced``, the map points messages filed beyond one per tile rebuilt (each rebuild takes
every message that reached its tile).

Memory is bounded by options (``config.py``): ``--resident-points`` points in memory, the rest of the map and every
tile's newest mesh on disk (``--spill-dir``; see ``reconstructor.py``); the heartbeat says how many tiles went to
disk (``tiles_spilled``) and came back (``tiles_loaded``)."""

from __future__ import annotations

import logging
import time

import numpy as np
import zenoh

from aerotwin.bus_schema import MapPoints, MeshTile, SchemaError, keys
from aerotwin.common.runtime import FIFO, Node

from .config import ReconConfig
from .reconstructor import BadPoints, MeshShelf, Reconstructor

log = logging.getLogger(__name__)


def build(cfg: ReconConfig) -> Reconstructor:
    rng = np.random.default_rng(cfg.seed)
    log.info("recon seed %d", cfg.seed)
    return Reconstructor(cfg.pipeline_params(), cfg.tile_size, cfg.tile_margin, cfg.min_new_points,
                         cfg.max_tiles_per_round, rng, cfg.resident_points, cfg.spill_dir or None)


def fill(node: Node, recon: Reconstructor, fleet: str, timeout: float) -> bool:
    """File the processor's whole map (``map/cloud``); False when no processor answered."""
    chunks = node.query(keys.map_cloud(fleet), MapPoints, timeout=timeout)
    for chunk in chunks:
        try:
            recon.add(chunk.points, chunk.sensor_origins, chunk.geo_zero)
        except BadPoints as e:
            node.reject(keys.map_cloud(fleet), "map/cloud reply", str(e))
    if chunks:
        log.info("filled from %s: %d chunks, %d points in the map", keys.map_cloud(fleet), len(chunks),
                 len(recon.store))
    return bool(chunks)


def run(cfg: ReconConfig, session=None, install_signals: bool = True) -> int:
    return ReconNode(cfg).run(session, install_signals)


class ReconNode:
    """Map points filed into tiles as they come; a timer rebuilds the due tiles and publishes their meshes."""

    def __init__(self, cfg: ReconConfig):
        self.cfg = cfg
        self.recon = build(cfg)
        self.filled = False  # the processor's whole map (map/cloud) is filed
        self.filed = 0  # map points messages filed since the last rebuild round
        self.coalesced = 0
        self.pubs: dict = {}
        self.latest = MeshShelf(f"{cfg.spill_dir}/meshes" if cfg.spill_dir else None)  # each tile's newest, on disk

    def run(self, session=None, install_signals: bool = True) -> int:
        cfg = self.cfg
        if cfg.export_dir:  # beside the exported tiles: how they were made
            cfg.write_resolved(cfg.export_dir)
        with Node(ReconConfig.SERVICE, cfg, session=session, install_signals=install_signals) as node:
            self.node = node
            node.on_close(self.recon.close)
            node.on_close(self.latest.close)
            # FIFO, not LATEST: each MapPoints holds only the points new since the last one, so keeping
            # the latest would lose the rest for good. The handler only files points into tiles (no
            # geometry), so the queue stays short and never pushes back on the processor's Block
            # publisher; the slow work runs on the rebuild timer, which always takes each tile's latest
            # points and coalesces any number of updates into one rebuild ("keep the latest" per tile).
            node.subscribe(keys.map_points(cfg.fleet), MapPoints, self.on_points, policy=FIFO, maxsize=1024,
                           name="map_points")
            # Start-up fill from the processor's whole map (after subscribing, so nothing falls in
            # between; a point in both is removed as a duplicate at rebuild). A processor that is not up
            # yet answers nothing: ask again each rebuild round until one does.
            self.filled = fill(node, self.recon, cfg.fleet, cfg.fill_timeout_s)
            # A lost router (or link) that comes back: points published meanwhile never arrive, so the next round
            # fills again from map/cloud (a point filed twice is removed as a duplicate at rebuild).
            node.on_reconnect(self.refill)
            node.queryable(keys.map_mesh(cfg.fleet, "*"), self.meshes)
            node.every(cfg.rebuild_period_s, self.rebuild, name="rebuild")
            node.spin()
        return 0

    def on_points(self, msg: MapPoints, key: str) -> None:
        if msg.replace:  # a trajectory correction moved a drone's points: file the corrected map again, whole
            if msg.chunk == 0:
                self.recon.clear()
                self.filled = False  # the next round fills from map/cloud (the processor's map is corrected)
            return
        try:
            self.recon.add(msg.points, msg.sensor_origins, msg.geo_zero)
        except BadPoints as e:
            raise SchemaError(str(e)) from None
        self.filed += 1

    def refill(self) -> None:
        self.filled = False

    def meshes(self, query_key: str, _params: dict):
        """Every tile's newest mesh, for a viewer that starts after the tiles were built."""
        asked = zenoh.KeyExpr(query_key)
        return [(k, self.latest.get(k)) for k in self.latest.keys() if asked.intersects(zenoh.KeyExpr(k))]

    def rebuild(self) -> None:
        cfg, recon = self.cfg, self.recon
        if not self.filled:
            self.filled = fill(self.node, recon, cfg.fleet, min(2.0, cfg.fill_timeout_s))
        built = recon.rebuild_round()
        n, self.filed = self.filed, 0
        self.coalesced += max(0, n - len(built))  # messages whose points went into one rebuild with others'
        for b in built:
            key = keys.map_mesh(cfg.fleet, b.tile)
            if key not in self.pubs:  # a mesh tile is replaced by the next one: dropping one is harmless
                self.pubs[key] = self.node.publisher(key, block=False)
            payload = MeshTile(
                t=time.time(), seq=b.version - 1, tile=b.tile, vertices=b.vertices, triangles=b.triangles,
                normals=b.normals, geo_zero=recon.geo_zero, bounds=b.bounds, source_points=b.source_points,
                version=b.version).encode()
            self.latest.put(key, payload)
            self.pubs[key].put(payload)
            if cfg.export_dir:
                recon.export(b, cfg.export_dir, cfg.fleet)
        self.node.values.update(recon.figures(), coalesced=self.coalesced)
