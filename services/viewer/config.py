"""The viewer's configuration: every field is a flag ``--field-name`` and a variable ``AEROTWIN_FIELD_NAME``."""

from __future__ import annotations

from dataclasses import dataclass

from aerotwin.bus_schema.keys import ANY_FLEET, DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, option
from aerotwin.core.scenario import SCENARIO


@dataclass
class ViewerConfig(ServiceConfig):
    """aerotwin viewer: the live twin (points, mesh tiles, drones, health) in a browser page."""

    SERVICE = "viewer"

    fleet: list[str] = option([ANY_FLEET], "fleets to show (repeatable or comma-separated); '*' shows every fleet on "
                                     "the bus, selectable in the page")
    port: int = option(8080, "HTTP port of the page: 8080 is viser's own default and what `aerotwin up` opens")
    host: str = option("0.0.0.0", "interface the page listens on: all, so a laptop on the drone's network can watch")
    point_budget: int = option(2_000_000, "points sent to a browser at most, all tiles together: a software-rendered "
                                          "WebGL page still orbits smoothly at ~2 M points")
    held_points: int = option(2_000_000, "points the viewer holds per fleet at most (16 B each: 32 MB), a level-of-"
                                         "detail subset per tile past it (the full map is the processor's map/cloud); "
                                         "as many as a page is shown, so what is shown is always held (0: all)")
    tile_size: float = option(20.0, "edge of the square point tiles, m: the same grid as the recon tiles so a mesh "
                                    "tile hides exactly its own points; ~20 m keeps float16 offsets below 1 cm")
    chunks_per_tile: int = option(16, "point-cloud nodes a tile may hold before they are merged into one: bounds the "
                                      "browser's node count while new points still go out as small increments")
    height_range: list[float] = option([0.0, 40.0], "heights (m, world z) mapped to the ends of the colour ramp: "
                                                     "street level to a tall city block")
    color_by: str = option("height", "initial point colouring", choices=("height", "drone"))
    point_size: float = option(0.25, "rendered point size, m: about the novelty filter's spacing, so surfaces close up")
    trajectory_step: float = option(0.5, "a drone's trajectory gets a new vertex once it moved this far, m: smooth at "
                                         "city scale without one vertex per 200 Hz telemetry sample")
    trajectory_len: int = option(4000, "trajectory vertices kept per drone (oldest dropped): 2 km of flight at 0.5 m")
    stale_s: float = option(3.0, "no heartbeat from any other service for this long means the bus is unreachable: "
                                 "three missed 1 Hz heartbeats")
    query_cloud: bool = option(True, "on start, fetch each fleet's whole map (the processor's map/cloud) and its "
                                     "newest mesh tiles (recon's map/mesh/*), so a viewer started late shows what "
                                     "was mapped before it")
    per_episode: bool = option(False, "show each drone's map of its current episode only (training fleets, whose "
                                      "processor resets a drone's map every episode: `aerotwin up --train`); "
                                      "off: the map grows, as a mapping fleet's does")
    seed: int = option(0, "seed of the decimation ranks (the only randomness): one seed, one reproducible view")
    footprint: list[float] = option([SCENARIO.bounds[0], SCENARIO.bounds[1], SCENARIO.bounds[3], SCENARIO.bounds[4]],
                                    "the city's ground footprint xmin,ymin,xmax,ymax (m, the fleet's display frame): "
                                    "the camera frames it on load and the panel's coverage is of it; the default "
                                    "procedural city's")
    coverage_cell: float = option(2.0, "side of the footprint's coverage columns, m: a street is five of them, so "
                                       "the figure says which streets and blocks were seen, not which points")
    render_hz: float = option(10.0, "how often drones, trajectories and the panel are refreshed in the page")
