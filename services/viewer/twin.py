"""The twin as the page shows it: per fleet, tiled points, mesh tiles, drones with trajectories, trainer metrics;
plus every service's health. Pure state (numpy, bus_schema messages in, scene operations out): no bus, no viser.

Every world position is re-expressed around the fleet's display zero (the first geographic zero seen for that
fleet), so a map made in two sessions over one site lands in one seamless scene even when their zeros differ
(docs/design.md §2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aerotwin.bus_schema import Health, MapPoints, MeshTile, SchemaError, Telemetry, TrainerMetrics

from .colors import drone_color, drone_colors, height_colors
from .geo import reframe
from .point_budget import DropChunk, PutChunk, TileCloud, tile_key


BEHIND_WAIT_S = 5.0
"""A service whose oldest waiting message is older than this is marked behind even when it drops nothing (a FIFO
that pushes back): issue 32's bound on how old the twin may be."""
INBOX_MAX_POINTS = 100_000
"""Updates bigger than this (about three VLP-16 scans) skip the inbox: filing them into tiles at once is cheaper
than sending them twice, and they cannot push the page past its point budget."""


@dataclass
class PutMesh:
    tile: str
    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray | None
    version: int


@dataclass
class MeshRef:
    """What the twin keeps of a mesh tile once the page has it: its version (the page holds the geometry)."""

    tile: str
    version: int


@dataclass
class TileVisibility:
    """Points of ``tile`` shown (``visible``) or replaced by a mesh."""

    tile: str
    visible: bool


class Track:
    """A drone's latest pose and its trajectory: a new vertex each time it has moved ``step`` metres; a jump of
    more than ``jump`` metres between two telemetry messages (a new episode's start, a GNSS glitch) starts a
    new piece instead of drawing a line across the city."""

    def __init__(self, step: float, maxlen: int, jump: float = 10.0):
        self.step, self.maxlen, self.jump = float(step), int(maxlen), float(jump)
        self.vertices = np.zeros((0, 3))
        self.joined = np.zeros(0, dtype=bool)  # vertex i is joined to vertex i-1
        self.position = np.zeros(3)
        self.attitude = np.zeros(3)
        self.seen = 0.0  # monotonic time of the last telemetry
        self.updated = False  # set on change, cleared by whoever renders it

    def update(self, position: np.ndarray, attitude: np.ndarray, now: float) -> None:
        position = np.asarray(position, float)
        jumped = self.seen > 0 and np.linalg.norm(position - self.position) > self.jump
        self.position, self.attitude, self.seen = position, np.asarray(attitude, float), now
        if jumped or len(self.vertices) == 0 or np.linalg.norm(self.vertices[-1] - position) >= self.step:
            self.vertices = np.vstack([self.vertices, position])[-self.maxlen:]
            self.joined = np.r_[self.joined, len(self.joined) > 0 and not jumped][-self.maxlen:]
            if len(self.joined):
                self.joined[0] = False
        self.updated = True

    def segments(self) -> np.ndarray:
        """(K, 2, 3) line segments along the trajectory (its pieces), ending at the current position."""
        v = np.vstack([self.vertices, self.position])
        joined = np.r_[self.joined, True]
        if len(v) < 2:
            return np.zeros((0, 2, 3))
        seg = np.stack([v[:-1], v[1:]], axis=1)
        return seg[joined[1:]]


class Footprint:
    """Coverage of a city's ground footprint: the share of its ``cell`` × ``cell`` columns (x, y) holding at
    least one map point, at any height. Exactly: with the footprint [x0, x1) × [y0, y1) cut into
    nx = ⌈(x1 − x0)/cell⌉ × ny columns, column (i, j) is covered once a point p has
    ⌊(p.x − x0)/cell⌋ = i and ⌊(p.y − y0)/cell⌋ = j; points outside the footprint count for nothing."""

    def __init__(self, bounds: tuple, cell: float = 2.0):
        self.x0, self.y0, x1, y1 = (float(b) for b in bounds)
        if not (x1 > self.x0 and y1 > self.y0 and cell > 0):
            raise ValueError(f"footprint {bounds} must be xmin,ymin,xmax,ymax with max > min, cell > 0")
        self.cell = float(cell)
        self.x1, self.y1 = x1, y1
        self.covered = np.zeros((int(np.ceil((x1 - self.x0) / cell)), int(np.ceil((y1 - self.y0) / cell))), bool)

    def add(self, points: np.ndarray) -> None:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inside = (p[:, 0] >= self.x0) & (p[:, 0] < self.x1) & (p[:, 1] >= self.y0) & (p[:, 1] < self.y1)
        i = np.floor((p[inside, 0] - self.x0) / self.cell).astype(np.intp)
        j = np.floor((p[inside, 1] - self.y0) / self.cell).astype(np.intp)
        nx, ny = self.covered.shape
        ok = (i < nx) & (j < ny)  # a point on the far edge's float round-off stays out
        self.covered[i[ok], j[ok]] = True

    def fraction(self) -> float:
        return float(self.covered.mean())


class Rate:
    """Events and points per second over the last ``window_s`` seconds (a drone's map-point rate)."""

    def __init__(self, window_s: float = 10.0):
        self.window_s = float(window_s)
        self.marks: list[tuple[float, int]] = []  # (time, points) of each update

    def add(self, now: float, points: int) -> None:
        self.marks.append((now, int(points)))
        self.trim(now)

    def trim(self, now: float) -> None:
        cut = now - self.window_s
        while self.marks and self.marks[0][0] < cut:
            self.marks.pop(0)

    def per_s(self, now: float) -> tuple[float, float]:
        """(updates/s, points/s) over the window (or since the first update, when that is more recent)."""
        self.trim(now)
        if not self.marks:
            return 0.0, 0.0
        span = max(1.0, min(self.window_s, now - self.marks[0][0]))
        return len(self.marks) / span, sum(n for _, n in self.marks) / span


@dataclass
class Fleet:
    name: str
    cloud: TileCloud
    zero: tuple | None = None
    drone_index: dict[str, int] = field(default_factory=dict)
    meshes: dict[str, MeshRef] = field(default_factory=dict)
    mesh_covers: dict[str, set[str]] = field(default_factory=dict)  # mesh tile -> point tiles it replaces
    tracks: dict[str, Track] = field(default_factory=dict)
    metrics: TrainerMetrics | None = None
    metrics_seen: float = 0.0
    inbox_since: float = 0.0  # when the oldest inbox node went out
    footprint: Footprint | None = None
    rates: dict[int, Rate] = field(default_factory=dict)  # fleet drone index -> its map points per second
    episodes: dict[int, int] = field(default_factory=dict)  # fleet drone index -> episode of its points shown

    def drone(self, name: str) -> int:
        return self.drone_index.setdefault(name, len(self.drone_index))

    def covered(self) -> set[str]:
        return set().union(*self.mesh_covers.values()) if self.mesh_covers else set()


class Twin:
    """All fleets' state. Not thread-safe: the node calls it under one lock."""

    def __init__(self, *, tile_size: float, point_budget: int, chunks_per_tile: int, height_range: tuple,
                 color_by: str, trajectory_step: float, trajectory_len: int, rng: np.random.Generator,
                 footprint: tuple | None = None, coverage_cell: float = 2.0, per_episode: bool = False,
                 held_points: int = 0):
        self.tile_size, self.point_budget, self.chunks_per_tile = tile_size, point_budget, chunks_per_tile
        self.held_points = held_points  # per fleet, server side (0: all); see point_budget.py
        self.height_range = (float(height_range[0]), float(height_range[1]))
        self.color_by = color_by
        self.trajectory_step, self.trajectory_len = trajectory_step, trajectory_len
        self.rng = rng
        self.fleets: dict[str, Fleet] = {}
        self.health: dict[tuple[str, str], tuple[Health, float]] = {}
        self.meshes_replace_points = True
        self.footprint, self.coverage_cell = footprint, coverage_cell
        self.dedupe_until = 0.0  # monotonic time until which incoming points are checked against those held
        self.per_episode = per_episode  # a drone's points of an earlier episode go when its next episode's come

    # ---------------------------------------------------------------- fleets
    def fleet(self, name: str) -> Fleet:
        f = self.fleets.get(name)
        if f is None:
            # Each fleet gets its own budget: the page shows one fleet at a time (or all of a few small ones).
            cloud = TileCloud(self.tile_size, self.point_budget, self.chunks_per_tile, self.rng, self._colorize,
                              held_budget=self.held_points)
            f = self.fleets[name] = Fleet(name, cloud)
            if self.footprint is not None:
                f.footprint = Footprint(self.footprint, self.coverage_cell)
        return f

    def _colorize(self, points: np.ndarray, drones: np.ndarray) -> np.ndarray:
        if self.color_by == "drone":
            return drone_colors(drones)
        return height_colors(points[:, 2], *self.height_range)

    def _to_display(self, f: Fleet, points: np.ndarray, zero: tuple) -> np.ndarray:
        if f.zero is None:
            f.zero = tuple(zero)
        return reframe(points, tuple(zero), f.zero)

    # ---------------------------------------------------------------- inputs
    def add_points(self, fleet: str, msg: MapPoints) -> list:
        """New map points (or a map/cloud chunk), filed straight into their tiles: the scene operations."""
        pts, drones = self.prepare_points(fleet, msg)
        self._count(self.fleet(fleet), pts, drones, None)
        ops = self.fleet(fleet).cloud.add(pts, drones)
        covered = self.fleet(fleet).covered() if self.meshes_replace_points else set()
        return ops + [TileVisibility(op.tile, False) for op in ops
                      if isinstance(op, PutChunk) and op.tile in covered]

    def replace_points(self, fleet: str, msg: MapPoints) -> list:
        """A drone's points re-placed by a trajectory correction (``msg.replace``): its first chunk drops every
        point the page holds of that drone, then each chunk is filed as a bulk load (not counted as new points
        in the drone's rate). The scene operations."""
        if not msg.drone:
            raise SchemaError("map_points.replace: a replacement names its drone")
        f = self.fleet(fleet)
        ops = f.cloud.drop_drone(f.drone(msg.drone)) if msg.chunk == 0 else []
        return ops + self.add_points(fleet, msg)

    def episode_change(self, fleet: str, msg: MapPoints) -> list:
        """With ``per_episode``: when ``msg`` is the first map update of a new episode of its drone, the scene
        operations that remove the drone's points of the earlier one (its processor reset that map); [] otherwise.
        Merged updates of several drones (``drone_ids``) belong to mapping fleets and change nothing."""
        if not self.per_episode or msg.drone_ids is not None or not msg.drone:
            return []
        f = self.fleet(fleet)
        index = f.drone(msg.drone)
        last = f.episodes.get(index)
        f.episodes[index] = msg.episode
        if last is None or last == msg.episode:
            return []
        return f.cloud.drop_drone(index)

    def prepare_points(self, fleet: str, msg: MapPoints) -> tuple[np.ndarray, np.ndarray]:
        """Validate one message and return its points in the display frame with their fleet drone indices.
        Raises SchemaError for a message that decodes but makes no sense (drone ids without names)."""
        names: dict[int, str] = {}
        if msg.drone_ids is not None and msg.drone_names:
            try:
                names = {int(k): str(v) for k, v in msg.drone_names.items()}
            except ValueError:
                raise SchemaError("map_points.drone_names: keys must be indices ('0', '1', ...)") from None
            ids = np.unique(msg.drone_ids)
            missing = [int(i) for i in ids if int(i) not in names]
            if missing:
                raise SchemaError(f"map_points.drone_ids: indices {missing[:5]} have no name in drone_names")
        f = self.fleet(fleet)
        pts = self._to_display(f, np.asarray(msg.points, dtype=np.float32), msg.geo_zero)
        if names:
            lut = np.zeros(max(names) + 1, dtype=np.uint16)
            for i, name in names.items():
                lut[i] = f.drone(name)
            return pts, lut[msg.drone_ids]
        return pts, np.full(len(pts), f.drone(msg.drone or "?"), dtype=np.uint16)

    def add_prepared(self, fleet: str, batch: list[tuple[np.ndarray, np.ndarray]], now: float = 0.0) -> list:
        """Several prepared messages of one fleet as ONE update: one inbox node now (filed into the tiles at the
        next :meth:`commit_due`)."""
        f = self.fleet(fleet)
        if not batch:
            return []
        pts = np.concatenate([p for p, _ in batch]) if len(batch) > 1 else batch[0][0]
        drones = np.concatenate([d for _, d in batch]) if len(batch) > 1 else batch[0][1]
        if now < self.dedupe_until:  # a map/cloud (re-)fetch overlaps what arrived live: keep the new points only
            keep = f.cloud.novel(pts)
            if not keep.all():
                pts, drones = pts[keep], drones[keep]
                batch = [(pts, drones)]
                if len(pts) == 0:
                    return []
        for p, d in batch:
            self._count(f, p, d, now)
        covered = f.covered() if self.meshes_replace_points else set()
        if len(pts) > INBOX_MAX_POINTS or f.cloud.shown + len(pts) > f.cloud.budget:
            # a bulk load (a map/cloud reply, a backlog) or a full budget: straight into the tiles, budget kept
            ops = f.cloud.add(pts, drones)
            return ops + [TileVisibility(op.tile, False) for op in ops
                          if isinstance(op, PutChunk) and op.tile in covered]
        if not f.cloud.inbox:
            f.inbox_since = now
        return f.cloud.add(pts, drones, fresh=True, hidden=covered)

    def _count(self, f: Fleet, pts: np.ndarray, drones: np.ndarray, now: float | None) -> None:
        """Coverage from every point; the per-drone rate from live updates (``now``), not bulk loads."""
        if f.footprint is not None:
            f.footprint.add(pts)
        if now is None or len(drones) == 0:
            return
        for index, n in zip(*np.unique(drones, return_counts=True)):
            f.rates.setdefault(int(index), Rate()).add(now, int(n))

    def drone_rates(self, fleet: str, now: float) -> dict[str, tuple[float, float]]:
        """Each drone of a fleet: (map-point updates/s, new points/s) over the last 10 s."""
        f = self.fleet(fleet)
        names = {i: n for n, i in f.drone_index.items()}
        return {names.get(i, str(i)): r.per_s(now) for i, r in sorted(f.rates.items())}

    def coverage(self) -> float | None:
        """Covered share of the ground footprint, all fleets' maps together (None without a footprint)."""
        fps = [f.footprint for f in self.fleets.values() if f.footprint is not None and f.cloud.received]
        if not fps:
            return None
        return float(np.logical_or.reduce([fp.covered for fp in fps]).mean())

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) corners of everything in the display frame: points received and drone positions."""
        los, his = [], []
        for f in self.fleets.values():
            b = f.cloud.bounds()
            if b is not None:
                los.append(b[0])
                his.append(b[1])
            for tr in f.tracks.values():
                los.append(tr.position)
                his.append(tr.position)
        if not los:
            return None
        return np.min(los, axis=0), np.max(his, axis=0)

    def commit(self, fleet: str) -> list:
        """File a fleet's inbox into its tiles (tiles seen for the first time under a mesh start hidden)."""
        f = self.fleet(fleet)
        ops = f.cloud.commit()
        covered = f.covered() if self.meshes_replace_points else set()
        return ops + [TileVisibility(op.tile, False) for op in ops
                      if isinstance(op, PutChunk) and op.tile in covered]

    def expect_overlap(self, until: float) -> None:
        """Until monotonic time ``until``, points already held are dropped from every update (see
        :meth:`add_prepared`): a map/cloud answer holds what also arrives live around it (the live map points of
        the last moments before it, and everything a viewer got before it reconnected)."""
        self.dedupe_until = max(self.dedupe_until, float(until))

    def inbox_nodes(self) -> int:
        """Inbox nodes of every fleet that are not yet filed into their tiles."""
        return sum(len(f.cloud.inbox) for f in self.fleets.values())

    def commit_due(self, now: float, max_nodes: int = 10, max_age_s: float = 2.0) -> list[tuple[str, object]]:
        """Commit every fleet whose inbox holds ``max_nodes`` nodes or is ``max_age_s`` old."""
        out: list[tuple[str, object]] = []
        for name, f in self.fleets.items():
            if f.cloud.inbox and (len(f.cloud.inbox) >= max_nodes or now - f.inbox_since >= max_age_s):
                out += [(name, op) for op in self.commit(name)]
        return out

    def add_mesh(self, fleet: str, tile: str, msg: MeshTile) -> list:
        if msg.tile != tile:
            raise SchemaError(f"mesh_tile.tile: {msg.tile!r} published on the key of tile {tile!r}")
        if len(msg.triangles) and int(msg.triangles.max()) >= len(msg.vertices):
            raise SchemaError(f"mesh_tile.triangles: index {int(msg.triangles.max())} >= {len(msg.vertices)} vertices")
        f = self.fleet(fleet)
        old = f.meshes.get(tile)
        if old is not None and msg.version < old.version:
            return []  # an older build that arrived late: the newer one stays
        ops: list = self.commit(fleet)  # inbox points under this mesh must go into their tile, to be hidden
        verts = self._to_display(f, np.asarray(msg.vertices, dtype=np.float32), msg.geo_zero)
        mesh = PutMesh(tile, verts.astype(np.float32), np.asarray(msg.triangles, dtype=np.uint32),
                       None if msg.colors is None else np.asarray(msg.colors), msg.version)
        f.meshes[tile] = MeshRef(tile, msg.version)  # the geometry goes to the page only
        before = f.covered()
        f.mesh_covers[tile] = self.tiles_within(msg.bounds, f.zero, msg.geo_zero)
        ops.append(mesh)
        if self.meshes_replace_points:
            ops += [TileVisibility(t, False) for t in sorted(f.covered() - before)]
        return ops

    def tiles_within(self, bounds: np.ndarray, display_zero: tuple, zero: tuple) -> set[str]:
        """Point tiles whose centre lies inside a mesh tile's bounds [xmin, ymin, xmax, ymax] (the same tile when
        recon and viewer share a grid; still right, tile by tile, when they do not)."""
        corners = reframe(np.array([[bounds[0], bounds[1], 0.0], [bounds[2], bounds[3], 0.0]]), zero, display_zero)
        (x0, y0), (x1, y1) = corners[0, :2], corners[1, :2]
        ts = self.tile_size
        out = set()
        for ix in range(int(np.floor(x0 / ts)), int(np.floor(x1 / ts)) + 1):
            for iy in range(int(np.floor(y0 / ts)), int(np.floor(y1 / ts)) + 1):
                cx, cy = (ix + 0.5) * ts, (iy + 0.5) * ts
                if x0 <= cx <= x1 and y0 <= cy <= y1:
                    out.add(tile_key(ix, iy))
        return out

    def add_telemetry(self, fleet: str, drone: str, msg: Telemetry, now: float) -> None:
        f = self.fleet(fleet)
        f.drone(drone)
        # a block of K samples (schema v2): the newest is the drone's pose now
        pos = self._to_display(f, np.asarray(msg.position, dtype=np.float64).reshape(-1, 3)[-1:], msg.geo_zero)[0]
        track = f.tracks.get(drone)
        if track is None:
            track = f.tracks[drone] = Track(self.trajectory_step, self.trajectory_len)
        track.update(pos, np.asarray(msg.attitude, dtype=np.float64).reshape(-1, 3)[-1], now)

    def add_metrics(self, fleet: str, msg: TrainerMetrics, now: float) -> None:
        f = self.fleet(fleet)
        f.metrics, f.metrics_seen = msg, now

    def add_health(self, msg: Health, now: float) -> None:
        self.health[(msg.service, msg.instance)] = (msg, now)

    @staticmethod
    def behind(msg: Health) -> str:
        """Why a service is behind, for the health panel ('' while it keeps up): the overload policy it applied
        within the last minute and the amount (its heartbeat's ``behind``), or a queue whose oldest message waited
        longer than BEHIND_WAIT_S."""
        if msg.behind:
            return msg.behind
        if msg.oldest_wait_s > BEHIND_WAIT_S:
            return f"oldest waiting message {msg.oldest_wait_s:.0f} s old"
        return ""

    # ---------------------------------------------------------------- controls
    def set_color_by(self, mode: str) -> list:
        if mode not in ("height", "drone"):
            raise ValueError(f"colour mode {mode!r}")
        if mode == self.color_by:
            return []
        ops = [(name, op) for name in self.fleets for op in self.commit(name)]
        self.color_by = mode
        return ops + [(name, op) for name, f in self.fleets.items() for op in f.cloud.recolor()]

    def set_meshes_replace_points(self, on: bool) -> list[tuple[str, object]]:
        ops = [(name, op) for name in self.fleets for op in self.commit(name)]
        self.meshes_replace_points = bool(on)
        return ops + [(name, TileVisibility(t, not on)) for name, f in self.fleets.items() for t in sorted(f.covered())]

    def drone_color(self, fleet: str, drone: str) -> tuple[int, int, int]:
        return drone_color(self.fleet(fleet).drone(drone))

    # ---------------------------------------------------------------- status
    def bus_status(self, now: float, link_up: bool, stale_s: float, me: tuple[str, str]) -> tuple[bool, str]:
        """(reachable, why): the bus is reachable when the session has a link and some OTHER service's heartbeat
        arrived within ``stale_s`` (the viewer's own heartbeat proves nothing: zenoh delivers it locally)."""
        if not link_up:
            return False, "no zenoh router or peer connected"
        fresh = [k for k, (_, seen) in self.health.items() if k != me and now - seen <= stale_s]
        if not fresh:
            heard = [now - seen for k, (_, seen) in self.health.items() if k != me]
            if heard:
                return False, f"no heartbeat from any service for {min(heard):.0f} s"
            return False, "no heartbeat from any service yet"
        return True, f"{len(fresh)} services heard"

    def stats(self) -> dict[str, int]:
        out = {"points_received": 0, "points_shown": 0, "points_held": 0, "points_evicted": 0, "tiles": 0, "chunks": 0,
               "mesh_tiles": 0, "drones": 0, "max_level": 0}
        for f in self.fleets.values():
            for k, v in f.cloud.stats().items():
                if k == "max_level":
                    out[k] = max(out[k], v)
                elif k in out:
                    out[k] += v
            out["mesh_tiles"] += len(f.meshes)
            out["drones"] += len(f.tracks)
        cov = self.coverage()
        if cov is not None:
            out["coverage_permille"] = int(round(1000 * cov))
        return out


__all__ = ["Twin", "Fleet", "Track", "PutMesh", "MeshRef", "TileVisibility", "PutChunk", "DropChunk"]
