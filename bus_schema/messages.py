"""One typed, versioned message class per kind of payload (docs/design.md §3.1–3.3).

Every message is a frozen dataclass. ``msg.encode()`` gives the msgpack bytes;
``Kind.decode(payload)`` validates (version, kind, every field's presence, type, dtype, shape and
finiteness) and raises :class:`SchemaError` naming the field and the reason. Decoded arrays are
read-only views of the payload; copy them before writing.

Messages are immutable values, so each is encoded at most once: ``encode()`` keeps its bytes, and a
decoded message keeps the payload it came from (a relay re-publishes it without re-encoding). Arrays
travel zero-copy into msgpack (a memoryview of the numpy buffer, no ``tobytes()``).

Schema version 2 (this build writes it) made telemetry a block of K samples (arrays over K). Version 1
payloads are still read: single-sample telemetry becomes a block of one, every other kind is unchanged
(:data:`~aerotwin.bus_schema.codec.READABLE_VERSIONS`).

Each field's metadata (type, unit, frame, shape) is the source of ``bus_schema/README.md``'s
tables (``python -m aerotwin.bus_schema.doc`` prints them).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from .codec import READABLE_VERSIONS, SCHEMA_VERSION, SchemaError, decode_array, encode_array, pack, unpack

ACTIONS = ("+x", "-x", "+y", "-y", "+z", "-z", "hover")
"""Discrete actions 0..6 (docs/design.md §4.4): ±x, ±y, ±z by C_step in the world frame, and hover."""

ACTION_RESET = -1
"""``Cmd.action`` of a reset command."""


# ---------------------------------------------------------------- field specs

@dataclass(frozen=True)
class Spec:
    """How one field travels: its wire type, unit, frame and meaning."""

    wire: str  # 'float', 'int', 'bool', 'str', 'array', 'geo', 'map'
    doc: str
    unit: str = ""
    frame: str = ""
    dtype: str = ""  # arrays: wire dtype, e.g. '<f4'
    shape: tuple = ()  # arrays: None for a free dimension, ints fixed; names a shared free dim with a str
    finite: bool = True  # arrays and floats: reject NaN/inf
    posinf: bool = False  # arrays: a distance, +inf for "none": NaN, −inf and negative values rejected
    optional: bool = False


def _f(spec: Spec, default: Any = dataclasses.MISSING, default_factory: Any = dataclasses.MISSING) -> Any:
    if default is dataclasses.MISSING and default_factory is dataclasses.MISSING and spec.optional:
        default = None
    if isinstance(default, (np.ndarray, dict, list)):  # mutable: a fresh copy per instance
        default_factory, default = (lambda d=default: d.copy()), dataclasses.MISSING
    return field(default=default, default_factory=default_factory, metadata={"spec": spec})


def F(doc: str, unit: str = "", **kw: Any) -> Any:
    return _f(Spec("float", doc, unit, **{k: v for k, v in kw.items() if k != "default"}), kw.get("default", dataclasses.MISSING))


def I(doc: str, unit: str = "", **kw: Any) -> Any:  # noqa: E743 - short on purpose: the spec table reads like a schema
    return _f(Spec("int", doc, unit, **{k: v for k, v in kw.items() if k != "default"}), kw.get("default", dataclasses.MISSING))


def B(doc: str, **kw: Any) -> Any:
    return _f(Spec("bool", doc, **{k: v for k, v in kw.items() if k != "default"}), kw.get("default", dataclasses.MISSING))


def S(doc: str, **kw: Any) -> Any:
    return _f(Spec("str", doc, **{k: v for k, v in kw.items() if k != "default"}), kw.get("default", dataclasses.MISSING))


def A(doc: str, dtype: str, shape: tuple, unit: str = "", frame: str = "", **kw: Any) -> Any:
    default = kw.pop("default", dataclasses.MISSING)
    return _f(Spec("array", doc, unit, frame, dtype, shape, **kw), default)


def GEO(doc: str = "geographic zero of the world frame: [lat0 deg, lon0 deg, h0 m] (WGS84)", **kw: Any) -> Any:
    return _f(Spec("geo", doc, "deg, deg, m", "WGS84", **kw))


def M(doc: str, **kw: Any) -> Any:
    factory = kw.pop("default_factory", dataclasses.MISSING)
    return _f(Spec("map", doc, **kw), default_factory=factory)


# ---------------------------------------------------------------- base class

@dataclass(frozen=True, eq=False, kw_only=True)
class Message:
    """Common fields: ``v`` (schema version) and ``kind`` travel implicitly; ``t`` and ``seq`` explicitly."""

    KIND: ClassVar[str] = ""

    t: float = F("capture or publication time (sim time in the sim, UNIX time in the field)", "s")
    seq: int = I("per-publisher message counter, from 0")

    # -- encoding
    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": self.KIND}
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if val is None:
                continue
            spec: Spec = f.metadata["spec"]
            if spec.wire == "array":
                out[f.name] = encode_array(np.asarray(val, dtype=np.dtype(spec.dtype)))
            elif spec.wire == "geo":
                out[f.name] = [float(x) for x in val]
            elif spec.wire == "float":
                out[f.name] = float(val)
            elif spec.wire == "int":
                out[f.name] = int(val)
            elif spec.wire == "bool":
                out[f.name] = bool(val)
            elif spec.wire == "map":
                out[f.name] = {str(k): (v.item() if isinstance(v, np.generic) else v) for k, v in dict(val).items()}
            else:
                out[f.name] = val
        return out

    def encode(self) -> bytes:
        """The msgpack bytes, computed once per message (a decoded message returns its payload)."""
        wire = self.__dict__.get("_payload")
        if wire is None:
            wire = pack(self.to_wire())
            object.__setattr__(self, "_payload", wire)
        return wire

    # -- decoding
    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview) -> "Message":
        payload = payload if isinstance(payload, bytes) else bytes(payload)
        obj = unpack(payload)
        msg = cls.from_wire(obj)
        if obj.get("v") == SCHEMA_VERSION:  # an older version re-encodes as the current one
            object.__setattr__(msg, "_payload", payload)
        return msg

    @classmethod
    def from_wire(cls, obj: dict[str, Any]) -> "Message":
        kind = cls.KIND
        v = obj.get("v")
        if isinstance(v, bool) or v not in READABLE_VERSIONS:
            raise SchemaError(f"{kind}.v: schema version {v!r}, this build reads versions "
                              f"{', '.join(map(str, READABLE_VERSIONS))} (writes {SCHEMA_VERSION})")
        if obj.get("kind") != kind:
            raise SchemaError(f"{kind}.kind: got {obj.get('kind')!r}, expected {kind!r}")
        values: dict[str, Any] = {}
        dims: dict[str, int] = {}
        for f in _fields(cls):
            spec: Spec = f.metadata["spec"]
            name = f"{kind}.{f.name}"
            if f.name not in obj or obj[f.name] is None:
                if spec.optional or f.default is not dataclasses.MISSING:
                    continue
                raise SchemaError(f"{name}: missing")
            values[f.name] = _check(spec, obj[f.name], name, dims)
        return cls(**values)

    # -- comparison that understands arrays (round-trip tests, dedup)
    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if a is None or b is None or not np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True):
                    return False
            elif isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
                continue
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


_FIELDS: dict[type, tuple] = {}


def _fields(cls: type) -> tuple:
    """``dataclasses.fields(cls)``, computed once per class (decode runs per message)."""
    f = _FIELDS.get(cls)
    if f is None:
        f = _FIELDS[cls] = dataclasses.fields(cls)
    return f


def _check(spec: Spec, val: Any, name: str, dims: dict[str, int]) -> Any:
    w = spec.wire
    if w == "float":
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise SchemaError(f"{name}: expected a number, got {type(val).__name__}")
        val = float(val)
        if spec.finite and not math.isfinite(val):
            raise SchemaError(f"{name}: {val} is not finite")
        return val
    if w == "int":
        if isinstance(val, bool) or not isinstance(val, int):
            raise SchemaError(f"{name}: expected an int, got {type(val).__name__}")
        return val
    if w == "bool":
        if not isinstance(val, bool):
            raise SchemaError(f"{name}: expected a bool, got {type(val).__name__}")
        return val
    if w == "str":
        if not isinstance(val, str):
            raise SchemaError(f"{name}: expected a string, got {type(val).__name__}")
        return val
    if w == "map":
        if not isinstance(val, dict) or not all(isinstance(k, str) for k in val):
            raise SchemaError(f"{name}: expected a map with string keys, got {type(val).__name__}")
        return val
    if w == "geo":
        if (not isinstance(val, (list, tuple)) or len(val) != 3
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in val)):
            raise SchemaError(f"{name}: expected [lat0, lon0, h0] as three numbers")
        lat, lon, h = (float(x) for x in val)
        if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(h)) or abs(lat) > 90 or abs(lon) > 180:
            raise SchemaError(f"{name}: [{lat}, {lon}, {h}] is not a valid WGS84 position")
        return (lat, lon, h)
    if w == "array":
        a = decode_array(val, name)
        if a.dtype.str != spec.dtype:
            raise SchemaError(f"{name}: dtype {a.dtype.str}, expected {spec.dtype}")
        if len(a.shape) != len(spec.shape):
            raise SchemaError(f"{name}: shape {list(a.shape)}, expected {_shape_str(spec.shape)}")
        for got, want in zip(a.shape, spec.shape):
            if isinstance(want, int) and got != want:
                raise SchemaError(f"{name}: shape {list(a.shape)}, expected {_shape_str(spec.shape)}")
            if isinstance(want, str):  # a dimension shared between fields, e.g. N points
                if dims.setdefault(want, got) != got:
                    raise SchemaError(f"{name}: dimension {want}={got} disagrees with {dims[want]} in an earlier field")
        # finite iff its min and max are: NaN propagates through both, ±inf shows in one (no bool copy of the array)
        if spec.posinf and a.dtype.kind == "f" and a.size:
            lo = float(a.min())
            if not lo >= 0.0:  # NaN (min propagates it) or a negative distance; +inf is "no return"
                raise SchemaError(f"{name}: contains NaN or negative values")
        elif spec.finite and a.dtype.kind == "f" and a.size and not (math.isfinite(a.min()) and math.isfinite(a.max())):
            raise SchemaError(f"{name}: contains NaN or infinite values")
        return a
    raise AssertionError(w)


def _shape_str(shape: tuple) -> str:
    return "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"


# ---------------------------------------------------------------- the messages

@dataclass(frozen=True, eq=False, kw_only=True)
class Telemetry(Message):
    """A block of K ≥ 1 consecutive telemetry samples of one drone (as measured, noisy) on
    ``aerotwin/{fleet}/drone/{drone}/telemetry``: the fields are arrays over the K samples, ``times``
    strictly increasing and ``t`` = ``times[-1]`` (the newest sample). The sim sends one block per
    step (the samples of its motion), the field adapter one per ``--telemetry-block-s`` (~20 Hz), so
    the bus carries tens of messages per second at a 200 Hz sensor rate.

    A block is validated whole: non-increasing times, arrays of different lengths, NaN or infinite
    values, or another schema version reject the whole block (docs/design.md §3.3). Version 1 payloads (one
    sample: ``position`` [3], no ``times``) are read as a block of one. Constructing with one sample's
    arrays ([3], ``times`` omitted) gives a block of one at ``t``, too."""

    KIND: ClassVar[str] = "telemetry"
    times: np.ndarray = A("sample times, strictly increasing; the last equals t", "<f8", ("K",), "s",
                          default=None)
    position: np.ndarray = A("measured positions (GNSS x/y, barometer z)", "<f8", ("K", 3), "m", "world ENU")
    attitude: np.ndarray = A("measured roll, pitch, yaw (applied Z·Y·X)", "<f8", ("K", 3), "rad", "world ENU")
    velocity: np.ndarray = A("measured velocities", "<f8", ("K", 3), "m/s", "world ENU")
    fix: int = I("GNSS fix quality of the block: 0 none, 1 GPS, 2 DGPS/SBAS, 4 RTK fixed, 5 RTK float (NMEA GGA "
                 "codes)", default=1)
    geo_zero: tuple = GEO()
    eval_truth_position: np.ndarray | None = A("EVALUATION ONLY (sim): ground-truth positions; never used by "
                                               "processing", "<f8", ("K", 3), "m", "world ENU", optional=True)

    def __post_init__(self) -> None:
        if self.times is None:  # one sample at t
            object.__setattr__(self, "times", np.array([self.t], dtype=np.float64))
        for name in ("position", "attitude", "velocity", "eval_truth_position"):
            a = getattr(self, name)
            if a is not None and np.ndim(a) == 1:
                object.__setattr__(self, name, np.asarray(a, dtype=np.float64).reshape(1, -1))

    def __len__(self) -> int:
        return len(self.times)

    @classmethod
    def from_wire(cls, obj: dict[str, Any]) -> "Telemetry":
        if obj.get("v") == 1 and not isinstance(obj.get("v"), bool) and "times" not in obj:
            obj = _telemetry_v1_as_block(obj)
        elif "times" not in obj or obj["times"] is None:
            raise SchemaError("telemetry.times: missing (a version 2 telemetry block carries its sample times)")
        msg = super().from_wire(obj)
        ts = msg.times
        if len(ts) == 0:
            raise SchemaError("telemetry.times: an empty block")
        _strictly_increasing(ts, "telemetry.times", "sample")
        if msg.t != ts[-1]:
            raise SchemaError(f"telemetry.t: {msg.t!r} is not the newest sample time {float(ts[-1])!r}")
        return msg


def _strictly_increasing(ts: np.ndarray, what: str, item: str) -> None:
    if len(ts) > 1 and not bool(np.all(ts[1:] > ts[:-1])):
        k = int(np.argmin(ts[1:] > ts[:-1])) + 1
        raise SchemaError(f"{what}: not strictly increasing ({item} {k}: {float(ts[k])!r} after {float(ts[k - 1])!r})")


def _telemetry_v1_as_block(obj: dict[str, Any]) -> dict[str, Any]:
    """A version 1 single-sample telemetry map as a version 2 block of one (the same bytes, one more dim)."""
    out = dict(obj)
    for name in ("position", "attitude", "velocity", "eval_truth_position"):
        a = out.get(name)
        if isinstance(a, dict) and isinstance(a.get("shape"), list) and len(a["shape"]) == 1:
            out[name] = {**a, "shape": [1, *a["shape"]]}
    t = out.get("t")
    if isinstance(t, (int, float)) and not isinstance(t, bool):
        out["times"] = {"dtype": "<f8", "shape": [1], "data": np.array([t], "<f8").tobytes()}
    out["v"] = SCHEMA_VERSION
    return out


@dataclass(frozen=True, eq=False, kw_only=True)
class Scan(Message):
    """One LiDAR frame on ``aerotwin/{fleet}/drone/{drone}/scan``; ``t`` is its capture time."""

    KIND: ClassVar[str] = "scan"
    points: np.ndarray = A("returns in the sensor frame (misses dropped)", "<f4", ("N", 3), "m", "sensor (x fwd, y left, z up)")
    intensity: np.ndarray | None = A("return intensity, 0..1", "<f4", ("N",), optional=True)
    episode: int = I("episode id (training); 0 for mapping", default=0)
    step: int = I("RL step index within the episode; frame index when free-running", default=0)
    mount_offset: np.ndarray = A("sensor position in the body frame", "<f8", (3,), "m", "body", default=np.zeros(3))
    mount_rpy: np.ndarray = A("sensor rotation in the body frame: roll, pitch, yaw", "<f8", (3,), "rad", "body",
                              default=np.zeros(3))
    reset: bool = B("True on the first scan of a new episode (after a reset cmd)", default=False)
    collision: bool = B("the drone collided during the step that produced this scan (sim)", default=False)
    eval_truth_pose: np.ndarray | None = A("EVALUATION ONLY (sim): ground-truth x, y, z, roll, pitch, yaw at capture",
                                           "<f8", (6,), "m, rad", "world ENU", optional=True)
    ranges: np.ndarray | None = A("obstacle rangers at capture: distance from the drone's centre along each zone of "
                                  "aerotwin.core.rangers (6 sensors on ±x ±y ±z × Z zones); +inf: no return in range",
                                  "<f4", (6, None), "m", "body", optional=True, posinf=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Cmd(Message):
    """A command to one drone on ``aerotwin/{fleet}/drone/{drone}/cmd``."""

    KIND: ClassVar[str] = "cmd"
    action: int = I("discrete action 0..6 (+x, -x, +y, -y, +z, -z, hover); -1 with reset")
    step: int = I("the step this action asks for: answering the scan of step k, send k+1 (a cmd with step k is "
                  "a resend and is ignored)", default=0)
    reset: bool = B("start a new episode (action ignored)", default=False)
    seed: int | None = I("seed for the new episode (reset only)", optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class Step(Message):
    """One RL step on ``aerotwin/{fleet}/drone/{drone}/step`` (processor → trainer)."""

    KIND: ClassVar[str] = "step"
    episode: int = I("episode id")
    step: int = I("RL step index within the episode")
    density: np.ndarray = A("density map M_d in [0, 1] (Eqs. 2–6), n × m, Gall–Peters", "<f4", (None, None))
    closeness: np.ndarray = A("closeness map M_c in [0, 1] (Eq. 7), n × m; 1 for an empty cell", "<f4", (None, None))
    position: np.ndarray = A("filtered drone position", "<f8", (3,), "m", "world ENU")
    collision: bool = B("the drone collided in this step")
    reward: float = F("r_t = Σ R(p) over new points + C_col · collision (Eq. 10)")
    new_points: int = I("number of valid new points |V_t|")
    done: bool = B("the episode ended (terminated or truncated)")
    truncated: bool = B("the episode hit its length limit", default=False)
    ranges: np.ndarray | None = A("the scan's obstacle-ranger reading (Scan.ranges), passed on for the trainer's shield",
                                  "<f4", (6, None), "m", "body", optional=True, posinf=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class MapPoints(Message):
    """Newly accepted world points on ``aerotwin/{fleet}/map/points``; chunks of the whole map as
    replies of the ``aerotwin/{fleet}/map/cloud`` queryable."""

    KIND: ClassVar[str] = "map_points"
    drone: str = S("source drone ('' when the chunk mixes drones: see drone_ids)")
    points: np.ndarray = A("accepted points", "<f4", ("N", 3), "m", "world ENU")
    sensor_origins: np.ndarray = A("sensor position each point was seen from", "<f4", ("N", 3), "m", "world ENU")
    geo_zero: tuple = GEO()
    episode: int = I("episode id of the source drone", default=0)
    drone_ids: np.ndarray | None = A("per-point index into drone_names (map/cloud chunks)", "<u2", ("N",), optional=True)
    drone_names: dict | None = _f(Spec("map", "index → drone name for drone_ids, as {\"0\": name}", optional=True))
    chunk: int = I("chunk index (map/cloud replies)", default=0)
    chunks: int = I("number of chunks in the reply", default=1)
    replace: bool | None = B("true: a trajectory correction re-placed `drone`'s points; this message and the "
                             "other chunks of its `chunks` are all of them now: drop the drone's earlier points "
                             "first (map/points)", optional=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class MeshTile(Message):
    """One tile's surface on ``aerotwin/{fleet}/map/mesh/{tile}``, replacing its previous version."""

    KIND: ClassVar[str] = "mesh_tile"
    tile: str = S("tile id 'ix_iy' (integer tile indices of x and y)")
    vertices: np.ndarray = A("vertex positions", "<f4", ("V", 3), "m", "world ENU")
    triangles: np.ndarray = A("vertex indices, counter-clockwise seen from outside", "<u4", (None, 3))
    normals: np.ndarray | None = A("unit vertex normals", "<f4", ("V", 3), frame="world ENU", optional=True)
    colors: np.ndarray | None = A("vertex colours, RGB", "|u1", ("V", 3), optional=True)
    geo_zero: tuple = GEO()
    bounds: np.ndarray = A("tile bounds [xmin, ymin, xmax, ymax]", "<f8", (4,), "m", "world ENU")
    source_points: int = I("number of map points the mesh was built from", default=0)
    version: int = I("build count of this tile, from 1", default=1)


@dataclass(frozen=True, eq=False, kw_only=True)
class TrainerMetrics(Message):
    """Learning progress on ``aerotwin/{fleet}/trainer/metrics``."""

    KIND: ClassVar[str] = "trainer_metrics"
    global_step: int = I("environment steps so far, all sims together")
    episodes: int = I("episodes finished so far", default=0)
    epsilon: float = F("current ε of ε-greedy", default=0.0)
    steps_per_s: float = F("environment steps per second", "1/s", default=0.0)
    episode_reward: float | None = F("reward of the last finished episode", optional=True)
    loss: float | None = F("last TD loss (Huber)", optional=True)
    values: dict = M("further namespaced metrics, name → number (e.g. 'charts/episodic_length')", default_factory=dict)


@dataclass(frozen=True, eq=False, kw_only=True)
class Trajectory(Message):
    """A drone's corrected trajectory on ``aerotwin/{fleet}/drone/{drone}/trajectory``: the field SLAM
    (``aerotwin.field.slam``) sends it after a loop closes or the session lands on an earlier map, so
    the points already placed with the telemetry of those times can be placed again. Poses at the
    SLAM's keyframes, times strictly increasing; between two, interpolate. Each message replaces the
    last (``revision`` counts them)."""

    KIND: ClassVar[str] = "trajectory"
    times: np.ndarray = A("keyframe times (the scans' capture times), increasing", "<f8", ("N",), "s")
    position: np.ndarray = A("corrected body positions", "<f8", ("N", 3), "m", "world ENU")
    attitude: np.ndarray = A("corrected roll, pitch, yaw (applied Z·Y·X)", "<f8", ("N", 3), "rad", "world ENU")
    revision: int = I("corrections sent by this session so far, from 1")
    loops: int = I("loop closures (and matches to earlier sessions' map) so far", default=0)
    geo_zero: tuple = GEO()

    @classmethod
    def from_wire(cls, obj: dict[str, Any]) -> "Trajectory":
        msg = super().from_wire(obj)
        ts = msg.times
        if len(ts) == 0:
            raise SchemaError("trajectory.times: no keyframes")
        _strictly_increasing(ts, "trajectory.times", "keyframe")
        return msg


@dataclass(frozen=True, eq=False, kw_only=True)
class Health(Message):
    """A service's heartbeat, 1 Hz, on ``aerotwin/health/{service}/{instance}``."""

    KIND: ClassVar[str] = "health"
    service: str = S("service name (sim, processor, trainer, recon, viewer, field, ...)")
    instance: str = S("instance name, unique per service")
    received: int = I("messages received")
    published: int = I("messages published")
    rejected: int = I("messages rejected as bad input (docs/design.md §3.3)")
    queue_depth: int = I("messages waiting in the service's queues")
    uptime_s: float = F("seconds since the service started", "s")
    last_error: str = S("the last rejection's reason ('' if none)", default="")
    values: dict = M("service-specific figures, name → number or string", default_factory=dict)
    dropped: int = I("messages its overload policies dropped, decimated or coalesced so far (all subscriptions; "
                     "per subscription and reason in ``values`` as dropped/{subscription}/{reason})", default=0)
    oldest_wait_s: float = F("age of the oldest message waiting in its queues (0 when none waits)", "s", default=0.0)
    behind: str = S("the overload policy it applied in the last minute and how much ('' when it kept up)", default="")


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.KIND: c for c in (Telemetry, Scan, Cmd, Step, MapPoints, MeshTile, TrainerMetrics, Trajectory, Health)
}


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any kind (by its ``kind`` field)."""
    obj = unpack(payload)
    cls = MESSAGE_TYPES.get(obj.get("kind"))  # type: ignore[arg-type]
    if cls is None:
        raise SchemaError(f"payload.kind: unknown kind {obj.get('kind')!r}")
    return cls.from_wire(obj)
