"""The reconstructor's configuration: defaults in code, ``AEROTWIN_*`` variables, then flags."""

from __future__ import annotations

from dataclasses import dataclass

from aerotwin.bus_schema.keys import DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, option

from .tile_pipeline import PipelineParams


@dataclass
class ReconConfig(ServiceConfig):
    """aerotwin recon: oriented normals, WLOP and screened Poisson per tile, at a slow rate.

    Service:   aerotwin recon --fleet city
    File mode: aerotwin recon IN OUT [--sensor-origin x,y,z | --trajectory FILE | --origin-columns a,b,c]
               aerotwin recon IN OUT_DIR --format 3dtiles
    """

    SERVICE = "recon"

    # -- file mode (both positionals given)
    input: str | None = option(None, "file mode: input cloud (PLY, PCD, LAS, LAZ)", positional=True,
                               env="AEROTWIN_RECON_IN")
    output: str | None = option(None, "file mode: output mesh (.ply or .glb), or a folder with --format 3dtiles",
                                positional=True,
                                env="AEROTWIN_RECON_OUT")
    sensor_origin: str | None = option(None, "file mode: one sensor origin 'x,y,z' for every point (a static scanner)")
    trajectory: str | None = option(None, "file mode: CSV/whitespace file 't x y z' of sensor positions; each point's "
                                          "origin is interpolated at its time column")
    origin_columns: str = option("origin_x,origin_y,origin_z",
                                 "file mode: per-point origin columns (what `aerotwin export` writes)")
    time_column: str = option("gps_time", "file mode: per-point time column used with --trajectory (LAS's own name)")
    whole: bool = option(False, "file mode: reconstruct the file as one piece instead of tiles (small objects)")
    format: str = option("auto", "file mode: output format; auto: by OUT's extension (.ply, .glb); 3dtiles: OUT is a "
                                 "folder that gets tileset.json and one GLB per tile", choices=("auto", "3dtiles"))
    geo_zero: str | None = option(None, "file mode: 'lat,lon,h' (WGS84) when IN is in local ENU metres around it "
                                        "(what `aerotwin export` writes to PLY); a LAS/LAZ CRS is read from its VLRs")

    # -- service
    fleet: str = option(DEFAULT_FLEET, "the mapping fleet whose map is reconstructed (the launcher's default fleet)")
    tile_size: float = option(20.0, "tile edge in metres: the viewer's point-tile grid (its --tile-size), so a mesh "
                                    "tile hides exactly its own points; one Poisson solve stays ≲1 s")
    tile_margin: float = option(4.0, "points this far outside a tile join its solve, so cropped tiles meet "
                                     "without seams")
    min_new_points: int = option(1000, "a tile is rebuilt only after this many new points: fewer barely change "
                                       "a 20 m tile's surface")
    rebuild_period_s: float = option(5.0, "how often tiles are checked for a rebuild: the slow rate of the "
                                          "paper's 3.4.2")
    max_tiles_per_round: int = option(4, "tiles rebuilt per round at most, so one busy round stays a few seconds")
    export_dir: str | None = option(None, "also write every rebuilt tile as DIR/<fleet>_<tile>.glb for game engines")
    resident_points: int = option(1_000_000, "map points kept in memory at most (24 B each: 24 MB); past it the tiles "
                                             "used least recently go to --spill-dir and are read back when rebuilt, "
                                             "so memory stays flat as the map grows (0: all in memory)")
    spill_dir: str = option("", "folder for the tiles beyond --resident-points and each tile's newest mesh (what "
                                "late joiners are answered with); '': a temporary folder, removed at exit")
    fill_timeout_s: float = option(10.0, "how long the start-up map/cloud query may take before serving anyway")

    # -- the per-tile pipeline (PipelineParams)
    outlier_k: int = option(20, "ω: neighbours for statistical outlier removal (PCL/Open3D mean_k)")
    outlier_std: float = option(2.0, "k of Ω = mean + k·std: 2 keeps real edges, drops isolated returns")
    normal_k: int = option(20, "neighbours for the Open3D normal fit: enough to average noise, few enough for "
                               "edges")
    wlop_fraction: float = option(0.25, "fraction of points WLOP keeps: the paper's Table 4 kept ~11 per cent, "
                                        "a live map wants more")
    wlop_radius: float = option(1.0, "WLOP support radius h in metres: a few times the point spacing and the noise; "
                                     "≤0: 8 × the mean spacing (CGAL's default), for objects of any scale")
    wlop_iterations: int = option(20, "WLOP iterations: Huang et al. converge in 10–30")
    wlop_mu: float = option(0.45, "WLOP repulsion μ in [0, 0.5): Huang et al.'s value")
    wlop_kernel: str = option("cgal", "WLOP kernel: cgal (L2 mean, measured to denoise) or huang (the paper's L1; "
                                      "see wlop.py)", choices=("cgal", "huang"))
    poisson_depth: int = option(8, "screened Poisson octree depth: a 28 m solve box (tile + margins) / 2^8 ≈ "
                                   "0.11 m cells, finer than the novelty filter's spacing")
    density_quantile: float = option(0.0, "also trim Poisson vertices below this density quantile (0: the gap "
                                          "trim suffices)")
    trim_distance: float = option(-1.0, "m: drop surface farther than this from every return (invented by Poisson); "
                                        "<0: the WLOP radius, the scale the surface was smoothed at")
    min_points: int = option(200, "a tile with fewer points is degenerate and skipped")
    max_points: int = option(150_000, "a tile with more points is randomly thinned to this many first: WLOP's "
                                      "neighbour lists stay within a few hundred MB")
    seed: int = option(0, "seed of the WLOP initial subset (the only random draw)")

    def pipeline_params(self) -> PipelineParams:
        return PipelineParams(
            outlier_k=self.outlier_k, outlier_std=self.outlier_std, normal_k=self.normal_k,
            wlop_fraction=self.wlop_fraction, wlop_radius=self.wlop_radius, wlop_iterations=self.wlop_iterations,
            wlop_mu=self.wlop_mu, wlop_kernel=self.wlop_kernel, poisson_depth=self.poisson_depth,
            density_quantile=self.density_quantile,
            trim_distance=None if self.trim_distance < 0 else self.trim_distance,
            min_points=self.min_points, max_points=self.max_points, crop_margin=0.0)
