"""The twin in Foxglove's well-known schemas: bus messages in, encoded Foxglove messages out (no bus, no I/O).

Foxglove's 3D panel draws the newest message of each topic, so every topic carries what is true *now*:

| topic                              | schema                  | from the bus                                      |
|------------------------------------|-------------------------|---------------------------------------------------|
| /{fleet}/map/tiles/{ix_iy}         | foxglove.PointCloud     | map/points and map/cloud: the tile's whole cloud   |
| /{fleet}/map/mesh                  | foxglove.SceneUpdate    | map/mesh/{tile}: one entity per tile, replaced     |
| /{fleet}/tf                        | foxglove.FrameTransforms| telemetry (map → drone/{d}), scans (→ its LiDAR)   |
| /{fleet}/drone/{d}/trajectory      | foxglove.PosesInFrame   | telemetry, one pose per ``trajectory_step`` metres |
| /{fleet}/drone/{d}/trajectory/corrected | foxglove.PosesInFrame | trajectory (the field SLAM's keyframes) |
| /{fleet}/drone/{d}/scan            | foxglove.PointCloud     | scan, in drone/{d}/lidar                           |
| /health                            | foxglove.Log            | health: a service seen, its rejections and errors  |
| /{fleet}/trainer/metrics           | JSON (aerotwin.TrainerMetrics) | trainer/metrics, numbers Foxglove plots    |

The map is held per tile (:class:`TiledCloud`, the recon tiles' grid): a tile's message is all of its points,
so a tile that changed goes out again whole and one lost message is healed by the next one of that tile. Each
point has x, y, z (float32, frame ``map``), the colour the caller's ``colorize`` gives it (red, green, blue,
alpha uint8: the viewer's height ramp in the bridge) and ``drone`` (uint16, the index of its drone in order of
first appearance in the fleet).

Messages are encoded with ``foxglove-sdk``'s message classes (protobuf, the schemas Foxglove publishes), imported
only when a message is built, so this module imports on a base install.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from aerotwin.bus_schema import (Health, MapPoints, MeshTile, Scan, SchemaError, Telemetry, TrainerMetrics, Trajectory,
                                 decode_any)
from aerotwin.bus_schema import keys
from aerotwin.formats.tiles3d import TilesetParams

from . import frames

log = logging.getLogger(__name__)

POINT_CLOUD = "foxglove.PointCloud"
SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
POSES_IN_FRAME = "foxglove.PosesInFrame"
LOG = "foxglove.Log"
METRICS = "aerotwin.TrainerMetrics"

METRICS_SCHEMA = {
    "title": METRICS, "type": "object",
    "description": "aerotwin trainer metrics (bus_schema TrainerMetrics); values' names with '/' become '_'",
    "properties": {"timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                                   "nsec": {"type": "integer"}}},
                   "global_step": {"type": "integer"}, "episodes": {"type": "integer"},
                   "epsilon": {"type": "number"}, "steps_per_s": {"type": "number"},
                   "episode_reward": {"type": "number"}, "loss": {"type": "number"},
                   "values": {"type": "object", "additionalProperties": {"type": "number"}}},
}

MESH_AS = ("triangles", "model", "both")
"""A mesh tile in a SceneUpdate: a triangle list, the tile's GLB as a model primitive, or both. Foxglove's 3D panel
loads a glTF model turned from glTF's Y-up to its Z-up (rotateX(+90°) in its ModelCache), which takes the GLB's
(east, up, −north) axes (``aerotwin.formats.gltf``) back to the map's ENU."""
GLB_MEDIA_TYPE = "model/gltf-binary"
MESH_COLOR = (0.78, 0.78, 0.74, 1.0)
"""A mesh tile without vertex colours: light grey, opaque (the viewer's meshes are lit grey too)."""
TRAJECTORY_PERIOD_S = 1.0
"""A drone's trajectory goes out at most once per second of its telemetry time: it changes by a pose or two."""
HEALTH_SUMMARY_S = 30.0
"""Besides rejections and errors, a service's counters are logged once every this many seconds of its time."""
SILENT_S = 3.0
"""No heartbeat for this long (three missed 1 Hz beats, the viewer's stale_s) and a service is logged as silent."""
UINT16 = 65535


@dataclass(frozen=True)
class Out:
    """One encoded Foxglove message: its topic, schema name (see :func:`schema`), bytes and time (s)."""

    topic: str
    schema: str
    data: bytes
    t: float


def _fm():
    try:
        import foxglove.messages as fm
    except ImportError as e:  # pragma: no cover - the extra is checked by the CLI first
        raise ImportError("Foxglove messages need foxglove-sdk: pip install 'aerotwin[viewer]'") from e
    return fm


def schema(name: str) -> tuple[str, str, bytes]:
    """(schema encoding, message encoding, schema data) of a schema name used here: Foxglove's published
    protobuf descriptors for the ``foxglove.*`` ones, a JSON schema for the metrics."""
    if name == METRICS:
        return "jsonschema", "json", json.dumps(METRICS_SCHEMA).encode()
    s = getattr(_fm(), name.split(".", 1)[1]).get_schema()
    return s.encoding, "protobuf", bytes(s.data)


def topic_tile(fleet: str, tile: str) -> str:
    return f"/{fleet}/map/tiles/{tile}"


def topic_mesh(fleet: str) -> str:
    return f"/{fleet}/map/mesh"


def topic_tf(fleet: str) -> str:
    return f"/{fleet}/tf"


def topic_trajectory(fleet: str, drone: str, corrected: bool = False) -> str:
    return f"/{fleet}/drone/{drone}/trajectory" + ("/corrected" if corrected else "")


def topic_scan(fleet: str, drone: str) -> str:
    return f"/{fleet}/drone/{drone}/scan"


def topic_metrics(fleet: str) -> str:
    return f"/{fleet}/trainer/metrics"


TOPIC_HEALTH = "/health"


# ---------------------------------------------------------------- message builders

def _ts(t: float):
    sec, nsec = frames.stamp(t)
    return _fm().Timestamp(sec, nsec)


def _pose(xyz, quat):
    fm = _fm()
    return fm.Pose(position=fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                   orientation=fm.Quaternion(x=float(quat[0]), y=float(quat[1]), z=float(quat[2]), w=float(quat[3])))


def point_layout(colored: bool) -> tuple[np.dtype, list[tuple[str, int, str]]]:
    """The packed point record: numpy dtype and (field, offset, Foxglove numeric type name) rows."""
    names = ["x", "y", "z"] + (["red", "green", "blue", "alpha"] if colored else []) + ["drone"]
    types = ["<f4"] * 3 + (["u1"] * 4 if colored else []) + ["<u2"]
    dt = np.dtype({"names": names, "formats": types})  # packed: offsets are the running sizes
    kinds = {"<f4": "Float32", "u1": "Uint8", "<u2": "Uint16"}
    return dt, [(n, dt.fields[n][1], kinds[t]) for n, t in zip(names, types)]


def pack_points(points: np.ndarray, drone: np.ndarray | None = None, colors: np.ndarray | None = None) -> bytes:
    """The packed records of :func:`point_layout` (rgba where ``colors`` (N, 3) uint8 is given)."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    dt, _ = point_layout(colors is not None)
    rec = np.empty(len(pts), dt)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = np.asarray(colors, np.uint8).reshape(-1, 3)
        rec["red"], rec["green"], rec["blue"], rec["alpha"] = c[:, 0], c[:, 1], c[:, 2], 255
    rec["drone"] = 0 if drone is None else drone
    return rec.tobytes()


def point_cloud_packed(data: bytes, colored: bool, frame_id: str, t: float) -> bytes:
    """A foxglove.PointCloud (identity pose in ``frame_id``) of records packed by :func:`pack_points`."""
    fm = _fm()
    dt, layout = point_layout(colored)
    fields = [fm.PackedElementField(name=n, offset=int(o), type=getattr(fm.PackedElementFieldNumericType, k))
              for n, o, k in layout]
    msg = fm.PointCloud(timestamp=_ts(t), frame_id=frame_id, pose=_pose((0, 0, 0), (0, 0, 0, 1)),
                        point_stride=dt.itemsize, fields=fields, data=bytes(data))
    return msg.encode()


def point_cloud(points: np.ndarray, frame_id: str, t: float, drone: np.ndarray | None = None,
                colors: np.ndarray | None = None) -> bytes:
    """A foxglove.PointCloud of (N, 3) points in ``frame_id`` (identity pose), with rgba where ``colors``
    (N, 3) uint8 is given and a ``drone`` index field."""
    return point_cloud_packed(pack_points(points, drone, colors), colors is not None, frame_id, t)


def tile_glb(mesh: MeshTile) -> bytes | None:
    """The tile's mesh as GLB (``aerotwin.formats.gltf.glb_bytes``: recon's tiles' own), or None where nothing
    valid is left of it."""
    from aerotwin.formats.gltf import DegenerateMesh, glb_bytes

    try:
        return glb_bytes(mesh.vertices, mesh.triangles, mesh.normals, colors=mesh.colors, name=f"tile {mesh.tile}")
    except DegenerateMesh:
        return None


def scene_update(mesh: MeshTile, t: float | None = None, frame_id: str = frames.MAP, mesh_as: str = "triangles"
                 ) -> bytes:
    """A foxglove.SceneUpdate with the tile's mesh as one triangle list and/or its GLB as a model primitive
    (``mesh_as``, :data:`MESH_AS`; a tile with no valid GLB is a triangle list), entity ``mesh/{tile}`` in ``map``,
    replacing the tile's earlier entity: Foxglove keeps an entity per id until it is replaced or deleted."""
    if mesh_as not in MESH_AS:
        raise ValueError(f"mesh_as must be one of {MESH_AS}, got {mesh_as!r}")
    fm = _fm()
    prims: dict = {}
    if mesh_as != "triangles":
        glb = tile_glb(mesh)
        if glb is not None:
            prims["models"] = [fm.ModelPrimitive(pose=_pose((0, 0, 0), (0, 0, 0, 1)), scale=fm.Vector3(x=1, y=1, z=1),
                                                 override_color=False, media_type=GLB_MEDIA_TYPE, data=glb)]
        else:
            mesh_as = "triangles"
    if mesh_as == "model":
        meta = [fm.KeyValuePair(key="version", value=str(mesh.version)),
                fm.KeyValuePair(key="source_points", value=str(mesh.source_points))]
        ent = fm.SceneEntity(timestamp=_ts(mesh.t if t is None else t), frame_id=frame_id, id=f"mesh/{mesh.tile}",
                             frame_locked=True, metadata=meta, **prims)
        return fm.SceneUpdate(entities=[ent]).encode()
    v = np.asarray(mesh.vertices, np.float64)
    pts = [fm.Point3(x=x, y=y, z=z) for x, y, z in v.tolist()]
    kw = {}
    if mesh.colors is not None:
        kw["colors"] = [fm.Color(r=r / 255, g=g / 255, b=b / 255, a=1.0) for r, g, b in mesh.colors.tolist()]
    else:
        r, g, b, a = MESH_COLOR
        kw["color"] = fm.Color(r=r, g=g, b=b, a=a)
    tri = fm.TriangleListPrimitive(pose=_pose((0, 0, 0), (0, 0, 0, 1)), points=pts,
                                   indices=np.asarray(mesh.triangles, np.int64).ravel().tolist(), **kw)
    meta = [fm.KeyValuePair(key="version", value=str(mesh.version)),
            fm.KeyValuePair(key="source_points", value=str(mesh.source_points))]
    ent = fm.SceneEntity(timestamp=_ts(mesh.t if t is None else t), frame_id=frame_id, id=f"mesh/{mesh.tile}",
                         frame_locked=True, metadata=meta, triangles=[tri], **prims)
    return fm.SceneUpdate(entities=[ent]).encode()


def frame_transforms(rows: list[tuple[float, str, str, np.ndarray, np.ndarray]]) -> bytes:
    """A foxglove.FrameTransforms of (t, parent, child, translation (3,), roll-pitch-yaw (3,)) rows."""
    fm = _fm()
    out = []
    for t, parent, child, xyz, rpy in rows:
        q = frames.quaternion_zyx(rpy)
        out.append(fm.FrameTransform(timestamp=_ts(t), parent_frame_id=parent, child_frame_id=child,
                                     translation=fm.Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                                     rotation=fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                            w=float(q[3]))))
    return fm.FrameTransforms(transforms=out).encode()


def poses_in_frame(t: float, positions: np.ndarray, attitudes: np.ndarray, frame_id: str = frames.MAP) -> bytes:
    """A foxglove.PosesInFrame in ``frame_id`` (``map``): (P, 3) positions with (P, 3) roll-pitch-yaw."""
    fm = _fm()
    q = frames.quaternion_zyx(np.asarray(attitudes, np.float64).reshape(-1, 3))
    poses = [_pose(p, qq) for p, qq in zip(np.asarray(positions, np.float64).reshape(-1, 3).tolist(), q.tolist())]
    return fm.PosesInFrame(timestamp=_ts(t), frame_id=frame_id, poses=poses).encode()


def log_message(t: float, level: str, name: str, text: str) -> bytes:
    """A foxglove.Log; ``level`` one of Debug, Info, Warning, Error, Fatal."""
    fm = _fm()
    return fm.Log(timestamp=_ts(t), level=getattr(fm.LogLevel, level), message=text, name=name).encode()


def metrics_json(msg: TrainerMetrics) -> bytes:
    sec, nsec = frames.stamp(msg.t)
    out = {"timestamp": {"sec": sec, "nsec": nsec}, "global_step": msg.global_step, "episodes": msg.episodes,
           "epsilon": msg.epsilon, "steps_per_s": msg.steps_per_s,
           "values": {str(k).replace("/", "_"): v for k, v in msg.values.items()
                      if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}}
    if msg.episode_reward is not None:
        out["episode_reward"] = msg.episode_reward
    if msg.loss is not None:
        out["loss"] = msg.loss
    return json.dumps(out).encode()


# ---------------------------------------------------------------- the map, per tile

def tile_key(ix: int, iy: int) -> str:
    """'ix_iy', the recon tiles' (and the mesh keys') id of integer tile indices."""
    return f"{int(ix)}_{int(iy)}"


class _Tile:
    __slots__ = ("points", "drones", "n", "t", "packed", "packed_n")

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.drones: list[np.ndarray] = []
        self.n, self.t = 0, 0.0
        self.packed: bytearray | None = None  # the first packed_n points as PointCloud records (the caller's)
        self.packed_n = 0

    def tail(self, start: int) -> tuple[np.ndarray, np.ndarray]:
        """Points ``start:`` (and their drones) without compacting the chunks before them."""
        ps, ds, at = [], [], 0
        for p, d in zip(self.points, self.drones):
            if at + len(p) > start:
                lo = max(0, start - at)
                ps.append(p[lo:])
                ds.append(d[lo:])
            at += len(p)
        if not ps:
            return np.zeros((0, 3), np.float32), np.zeros(0, np.uint16)
        return (ps[0], ds[0]) if len(ps) == 1 else (np.concatenate(ps), np.concatenate(ds))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.points) != 1:  # compacted on read: appends stay cheap, a read costs one copy
            self.points = [np.concatenate(self.points) if self.points else np.zeros((0, 3), np.float32)]
            self.drones = [np.concatenate(self.drones) if self.drones else np.zeros(0, np.uint16)]
        return self.points[0], self.drones[0]


class TiledCloud:
    """A fleet's map points held per square tile of ``tile_size`` metres, with each point's drone index.

    ``add`` files a MapPoints message (a live increment, a map/cloud chunk, or a drone's re-placed points with
    ``replace``) and marks the tiles it touched dirty; ``take_dirty`` hands them out once each."""

    def __init__(self, tile_size: float = TilesetParams.point_tile_size):
        if not tile_size > 0:
            raise ValueError(f"tile_size must be positive, got {tile_size}")
        self.tile_size = float(tile_size)
        self.tiles: dict[tuple[str, str], _Tile] = {}
        self.drones: dict[str, dict[str, int]] = {}
        self.dirty: set[tuple[str, str]] = set()
        self.points = 0

    def drone_index(self, fleet: str, drone: str) -> int:
        names = self.drones.setdefault(fleet, {})
        if drone not in names:
            names[drone] = min(len(names), UINT16)
        return names[drone]

    def add(self, fleet: str, msg: MapPoints, skip: Callable[[tuple[str, str], np.ndarray], np.ndarray] | None = None
            ) -> int:
        """File ``msg``'s points; ``skip(tile, points) -> bool mask`` leaves out points already held (an overlap
        of a map/cloud answer with live points). Returns the points filed."""
        pts = np.asarray(msg.points, np.float32)
        if msg.drone_ids is not None and msg.drone_names:
            lut = np.zeros(max(int(k) for k in msg.drone_names) + 1, np.uint16)
            for k, name in msg.drone_names.items():
                lut[int(k)] = self.drone_index(fleet, str(name))
            ids = np.asarray(msg.drone_ids)
            if len(ids) and int(ids.max()) >= len(lut):
                raise SchemaError(f"map_points.drone_ids: index {int(ids.max())} has no name in drone_names")
            dr = lut[ids]
        else:
            dr = np.full(len(pts), self.drone_index(fleet, msg.drone), np.uint16)
        if msg.replace and msg.chunk == 0:
            self.drop_drone(fleet, msg.drone)
        if not len(pts):
            return 0
        ij = np.floor(pts[:, :2] / self.tile_size).astype(np.int64)
        order = np.lexsort((ij[:, 1], ij[:, 0]))
        ij, pts, dr = ij[order], pts[order], dr[order]
        cut = np.flatnonzero(np.any(ij[1:] != ij[:-1], axis=1)) + 1
        filed = 0
        for lo, hi in zip(np.r_[0, cut], np.r_[cut, len(pts)]):
            key = (fleet, tile_key(*ij[lo]))
            p, d = pts[lo:hi], dr[lo:hi]
            if skip is not None and key in self.tiles:
                keep = ~skip(key, p)
                p, d = p[keep], d[keep]
                if not len(p):
                    continue
            tile = self.tiles.get(key)
            if tile is None:
                tile = self.tiles[key] = _Tile()
            tile.points.append(p)
            tile.drones.append(d)
            tile.n += len(p)
            tile.t = max(tile.t, float(msg.t))
            self.dirty.add(key)
            filed += len(p)
        self.points += filed
        return filed

    def drop_drone(self, fleet: str, drone: str) -> None:
        idx = self.drones.get(fleet, {}).get(drone)
        if idx is None:
            return
        for key, tile in self.tiles.items():
            if key[0] != fleet or not tile.n:
                continue
            p, d = tile.arrays()
            keep = d != idx
            if not keep.all():
                tile.points, tile.drones = [p[keep]], [d[keep]]
                tile.packed, tile.packed_n = None, 0  # records of points that left: packed again from scratch
                self.points -= tile.n - int(keep.sum())
                tile.n = int(keep.sum())
                self.dirty.add(key)

    def take_dirty(self) -> list[tuple[str, str]]:
        out, self.dirty = sorted(self.dirty), set()
        return out


# ---------------------------------------------------------------- the whole translation

@dataclass
class _Drone:
    positions: list = field(default_factory=list)
    attitudes: list = field(default_factory=list)
    last_out: float = -math.inf
    mount: tuple | None = None


class FoxgloveTwin:
    """Bus messages → Foxglove messages. ``on_message`` answers each message with what goes out at once (poses,
    scans, meshes, logs, metrics); map points are filed per tile and go out through :meth:`tile_messages`
    (the caller chooses when: the bridge a few times a second, a recording once per tile and second)."""

    def __init__(self, tile_size: float = TilesetParams.point_tile_size,
                 colorize: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 trajectory_step: float = 0.5, trajectory_len: int = 4000, fleet_frames: bool = False,
                 mesh_as: str = "triangles"):
        if mesh_as not in MESH_AS:
            raise ValueError(f"mesh_as must be one of {MESH_AS}, got {mesh_as!r}")
        self.mesh_as = mesh_as
        self.cloud = TiledCloud(tile_size)
        self.fleet_frames = fleet_frames  # several fleets: each its own tree, '{fleet}/map' (frames.in_fleet)
        self.colorize = colorize
        self.trajectory_step, self.trajectory_len = float(trajectory_step), int(trajectory_len)
        self._drones: dict[tuple[str, str], _Drone] = {}
        self._health: dict[tuple[str, str], tuple[int, int, float]] = {}
        self._beat: dict[tuple[str, str], float] = {}  # each instance's newest heartbeat time
        self._silent: set[tuple[str, str]] = set()  # instances logged as silent and not heard since

    # -- dispatch
    def on_message(self, key: str, msg) -> list[Out]:
        if isinstance(msg, MapPoints):
            self.cloud.add(keys.parse_fleet_key(key)[0], msg)
            return []
        if isinstance(msg, Telemetry):
            return self.on_telemetry(*keys.parse_drone_key(key)[:2], msg)
        if isinstance(msg, Scan):
            return self.on_scan(*keys.parse_drone_key(key)[:2], msg)
        if isinstance(msg, MeshTile):
            fleet, _tile = keys.parse_mesh_key(key)
            return [Out(topic_mesh(fleet), SCENE_UPDATE, scene_update(msg, frame_id=self.frame(fleet, frames.MAP),
                                                                      mesh_as=self.mesh_as), msg.t)]
        if isinstance(msg, Trajectory):
            fleet, drone, _ = keys.parse_drone_key(key)
            return [Out(topic_trajectory(fleet, drone, corrected=True), POSES_IN_FRAME,
                        poses_in_frame(msg.t, msg.position, msg.attitude, self.frame(fleet, frames.MAP)), msg.t)]
        if isinstance(msg, TrainerMetrics):
            return [Out(topic_metrics(keys.parse_fleet_key(key)[0]), METRICS, metrics_json(msg), msg.t)]
        if isinstance(msg, Health):
            return self.on_health(msg)
        return []

    def frame(self, fleet: str, frame: str) -> str:
        """A frame's name in the tree served: ``frame``, or ``{fleet}/{frame}`` with several fleets."""
        return frames.in_fleet(fleet if self.fleet_frames else None, frame)

    def trajectory(self, fleet: str, drone: str) -> tuple[np.ndarray, np.ndarray]:
        """A drone's sampled path so far: (P, 3) positions and (P, 3) roll-pitch-yaw (P may be 0)."""
        st = self._drones.get((fleet, drone))
        if st is None or not st.positions:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.array(st.positions), np.array(st.attitudes)

    def on_telemetry(self, fleet: str, drone: str, msg: Telemetry) -> list[Out]:
        st = self._drones.setdefault((fleet, drone), _Drone())
        t = float(msg.times[-1])
        rows = [(t, self.frame(fleet, frames.MAP), self.frame(fleet, frames.drone_frame(drone)), msg.position[-1],
                 msg.attitude[-1])]
        out = [Out(topic_tf(fleet), FRAME_TRANSFORMS, frame_transforms(rows), t)]
        for p, a in zip(msg.position, msg.attitude):  # every sample of the block: the path between blocks too
            if not st.positions or np.linalg.norm(p - st.positions[-1]) >= self.trajectory_step:
                st.positions.append(np.array(p, np.float64))
                st.attitudes.append(np.array(a, np.float64))
        if len(st.positions) > self.trajectory_len:
            del st.positions[:-self.trajectory_len], st.attitudes[:-self.trajectory_len]
        if t - st.last_out >= TRAJECTORY_PERIOD_S:
            st.last_out = t
            out.append(Out(topic_trajectory(fleet, drone), POSES_IN_FRAME,
                           poses_in_frame(t, np.array(st.positions), np.array(st.attitudes),
                                          self.frame(fleet, frames.MAP)), t))
        return out

    def on_scan(self, fleet: str, drone: str, msg: Scan) -> list[Out]:
        lidar = self.frame(fleet, frames.lidar_frame(drone))
        rows = [(msg.t, self.frame(fleet, frames.drone_frame(drone)), lidar, msg.mount_offset, msg.mount_rpy)]
        return [Out(topic_tf(fleet), FRAME_TRANSFORMS, frame_transforms(rows), msg.t),
                Out(topic_scan(fleet, drone), POINT_CLOUD, point_cloud(msg.points, lidar, msg.t), msg.t)]

    def on_health(self, msg: Health) -> list[Out]:
        """A Log when a service is first seen, when its rejections or errors grew, and every HEALTH_SUMMARY_S."""
        who = (msg.service, msg.instance)
        v = msg.values.get("errors", 0)
        errors = int(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else 0
        prev = self._health.get(who)
        name = f"{msg.service}/{msg.instance}"
        summary = (f"received {msg.received}, published {msg.published}, rejected {msg.rejected}, "
                   f"queue {msg.queue_depth}, up {msg.uptime_s:.0f} s")
        out = []
        self._beat[who] = max(self._beat.get(who, msg.t), msg.t)
        if who in self._silent:
            self._silent.discard(who)
            out.append(("Info", f"{name} heartbeats again: {summary}"))
        if prev is None:
            out.append(("Info", f"{name} up: {summary}"))
        else:
            if msg.rejected > prev[0]:
                out.append(("Warning", f"{name} rejected {msg.rejected - prev[0]} message(s): {msg.last_error}"))
            if errors > prev[1]:
                out.append(("Error", f"{name}: {errors - prev[1]} handler error(s), {errors} in all"))
            if not out and msg.t - prev[2] >= HEALTH_SUMMARY_S:
                out.append(("Info", f"{name}: {summary}"))
        last = msg.t if (prev is None or out) else prev[2]
        self._health[who] = (msg.rejected, errors, last)
        return [Out(TOPIC_HEALTH, LOG, log_message(msg.t, lv, name, text), msg.t) for lv, text in out]

    def silent(self, now: float, after_s: float = SILENT_S) -> list[Out]:
        """A Warning for each instance whose newest heartbeat (its own clock, UNIX time) is over ``after_s`` old at
        ``now``, once until it beats again."""
        out = []
        for who, t in sorted(self._beat.items()):
            if who not in self._silent and now - t > after_s:
                self._silent.add(who)
                name = f"{who[0]}/{who[1]}"
                out.append(Out(TOPIC_HEALTH, LOG, log_message(now, "Warning", name, f"{name}: no heartbeat for "
                                                                                       f"{now - t:.1f} s"), now))
        return out

    # -- the map
    def tile_message(self, fleet: str, tile: str) -> Out | None:
        """The tile's whole cloud; only the points added since its last message are packed (coloured) now."""
        t = self.cloud.tiles.get((fleet, tile))
        if t is None:
            return None
        if t.packed is None:
            t.packed, t.packed_n = bytearray(), 0
        if t.packed_n < t.n:
            pts, dr = t.tail(t.packed_n)
            t.packed += pack_points(pts, dr, self.colorize(pts, dr) if self.colorize is not None else None)
            t.packed_n = t.n
        data = point_cloud_packed(t.packed, self.colorize is not None, self.frame(fleet, frames.MAP), t.t)
        return Out(topic_tile(fleet, tile), POINT_CLOUD, data, t.t)

    def tile_messages(self) -> list[Out]:
        """The tiles that changed since the last call, each as its whole cloud."""
        return [m for key in self.cloud.take_dirty() if (m := self.tile_message(*key)) is not None]


# ---------------------------------------------------------------- recordings

TILE_PERIOD_S = 1.0
"""A changed map tile is written again at most once per second of recording time (each time whole): the file
grows by the map once per second of mapping, not once per scan; the last version of each is written at the end."""


class FoxgloveTap:
    """Beside a recording writer (``aerotwin.field.mcap_io.McapRecorder``: ``add(key, payload, t_ns)`` for the bus's
    msgpack channels, ``add_typed(topic, schema, payload, t_ns)`` for others): each bus payload goes to its msgpack
    channel as before and, decoded, to the Foxglove channels. Thread-safe (the recorder's subscriptions call it
    from several threads). A payload that does not decode is recorded as it came, counted, and named in one log
    line; it gets no Foxglove message."""

    def __init__(self, rec, tile_period_s: float = TILE_PERIOD_S):
        self.rec, self.tile_period_ns = rec, int(tile_period_s * 1e9)
        self.twin = FoxgloveTwin()
        self._written: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, tuple[str, str, str, bytes]] = {}
        self._lock = threading.Lock()
        self._last_ns = 0
        self.rejected = 0

    def _schema(self, name: str) -> tuple[str, str, str, bytes]:
        s = self._schemas.get(name)
        if s is None:
            enc, msg_enc, data = schema(name)
            s = self._schemas[name] = (name, enc, msg_enc, data)
        return s

    def add(self, key: str, payload: bytes, log_time_ns: int) -> None:
        self.rec.add(key, payload, log_time_ns)
        try:
            msg = decode_any(payload)
        except SchemaError as e:
            self.rejected += 1
            log.warning("recorded %s as it came, no Foxglove message: %s", key, e)
            return
        with self._lock:
            self._last_ns = max(self._last_ns, int(log_time_ns))
            try:
                outs = self.twin.on_message(key, msg)
            except (SchemaError, keys.KeyError_) as e:
                self.rejected += 1
                log.warning("recorded %s as it came, no Foxglove message: %s", key, e)
                return
            for o in outs:
                self.rec.add_typed(o.topic, self._schema(o.schema), o.data, log_time_ns)
            self._write_tiles(int(log_time_ns), due_only=True)

    def _write_tiles(self, now_ns: int, due_only: bool) -> None:
        cloud = self.twin.cloud
        for key in sorted(cloud.dirty):
            if due_only and now_ns - self._written.get(key, -self.tile_period_ns) < self.tile_period_ns:
                continue
            cloud.dirty.discard(key)
            o = self.twin.tile_message(*key)
            if o is not None:
                self.rec.add_typed(o.topic, self._schema(o.schema), o.data, now_ns)
                self._written[key] = now_ns

    def close(self) -> None:
        """Every tile changed since it was last written, at the last message's time."""
        with self._lock:
            self._write_tiles(self._last_ns, due_only=False)
