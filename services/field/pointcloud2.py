"""``sensor_msgs/PointCloud2`` of any field layout → returns with their own capture times.

A PointCloud2 is ``height × width`` points of ``point_step`` bytes each, rows of ``row_step`` bytes
(``row_step ≥ width · point_step``: a row may be padded), every field at its own byte ``offset``
with a ``datatype`` code (``sensor_msgs/PointField``: 1 int8, 2 uint8, 3 int16, 4 uint16, 5 int32,
6 uint32, 7 float32, 8 float64) in the byte order ``is_bigendian`` states. We build one numpy
structured dtype from the message's own fields (only those we read, so padding and fields we do
not know cost nothing) and view the buffer through it: no per-point Python.

What the ROS drivers put in it, and how we read it:

- ``x y z`` float32 or float64, metres in ``header.frame_id``. A no-return is NaN (``is_dense``
  false: Velodyne, Hesai, organised clouds) or ``0 0 0`` (the Ouster driver's organised image);
  both are dropped and counted.
- the per-point time, the first of ``t time timestamp time_stamp offset_time``: integer fields are
  nanoseconds (Ouster ``t``, Livox ``offset_time``: uint32 ns after the stamp), floating fields
  seconds (Velodyne ``time``: float32 s relative to the stamp; Hesai/RoboSense ``timestamp``: float64
  s since the epoch). A value past 10⁸ s (10¹⁵ ns) is absolute, anything smaller is relative to
  ``header.stamp``; a floating relative time larger than 10 s is nanoseconds (no rotation lasts 10 s).
  Without a time field every point has the stamp.
- the laser index, the first of ``ring channel laser_id line``; the intensity, the first of
  ``intensity reflectivity``. Absent: zeros.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# sensor_msgs/PointField datatype codes → numpy kind + size
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
TIME_FIELDS = ("t", "time", "timestamp", "time_stamp", "offset_time")
RING_FIELDS = ("ring", "channel", "laser_id", "line")
INTENSITY_FIELDS = ("intensity", "reflectivity")
ABSOLUTE_S = 1e8  # a time value past this (s) is since the epoch, not an offset from the stamp
ABSOLUTE_NS = 1e15
RELATIVE_MAX_S = 10.0  # a floating relative time above this must be in nanoseconds


class CloudLayoutError(ValueError):
    """A PointCloud2 whose layout cannot be read (no float x/y/z, fields past the point, short data)."""


@dataclass
class Cloud:
    """The returns of one PointCloud2 (no-returns dropped), in its frame."""

    xyz: np.ndarray  # (N, 3) float32 m
    t: np.ndarray  # (N,) float64 s, each point's capture time on the message's clock (stamp + offset)
    intensity: np.ndarray  # (N,) float32, the driver's scale
    ring: np.ndarray  # (N,) uint16
    stamp: float  # header.stamp, s
    frame_id: str
    n_points: int  # height × width, before dropping
    n_nan: int  # points with a NaN/inf coordinate (no return)
    n_zero: int  # points at exactly 0, 0, 0 (no return, Ouster)
    time_field: str | None


def stamp_seconds(stamp) -> float:
    """builtin_interfaces/Time (ROS 2) or ROS 1 ``time`` (both come as sec + nanosec from rosbags)."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def _field(fields_by_name: dict, names) -> object | None:
    for n in names:
        if n in fields_by_name:
            return fields_by_name[n]
    return None


def cloud_dtype(fields, point_step: int, big_endian: bool, names) -> np.dtype:
    """A structured dtype of ``point_step`` bytes holding the named fields at their offsets."""
    order = ">" if big_endian else "<"
    spec = {"names": [], "formats": [], "offsets": [], "itemsize": int(point_step)}
    for f in fields:
        if f.name not in names:
            continue
        code = POINTFIELD_TYPES.get(int(f.datatype))
        if code is None:
            raise CloudLayoutError(f"field {f.name!r} has unknown datatype {f.datatype}")
        size = int(code[1]) * max(int(f.count), 1)
        if int(f.offset) + size > point_step:
            raise CloudLayoutError(f"field {f.name!r} ({code} × {f.count} at byte {f.offset}) "
                                   f"runs past point_step {point_step}")
        spec["names"].append(f.name)
        spec["formats"].append(order + code if int(f.count) <= 1 else (order + code, int(f.count)))
        spec["offsets"].append(int(f.offset))
    return np.dtype(spec)


def decode_pointcloud2(msg) -> Cloud:
    """Read a rosbags ``sensor_msgs/msg/PointCloud2`` (ROS 1 or ROS 2: the same fields). Raises
    :class:`CloudLayoutError` naming what is wrong with the layout."""
    fields = {f.name: f for f in msg.fields}
    for axis in "xyz":
        f = fields.get(axis)
        if f is None:
            raise CloudLayoutError(f"no {axis!r} field (fields: {', '.join(fields) or 'none'})")
        if int(f.datatype) not in (7, 8) or int(f.count) > 1:
            raise CloudLayoutError(f"field {axis!r} is datatype {f.datatype} × {f.count}, not one float32/float64")
    f_t, f_ring, f_int = _field(fields, TIME_FIELDS), _field(fields, RING_FIELDS), _field(fields, INTENSITY_FIELDS)
    wanted = {"x", "y", "z"} | {f.name for f in (f_t, f_ring, f_int) if f is not None}
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if step <= 0 or row < w * step:
        raise CloudLayoutError(f"row_step {row} < width {w} × point_step {step}")
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if data.size < h * row:
        raise CloudLayoutError(f"data is {data.size} bytes, height {h} × row_step {row} needs {h * row}")
    dt = cloud_dtype(msg.fields, step, bool(msg.is_bigendian), wanted)
    rows = data[:h * row].reshape(h, row)[:, :w * step]  # a padded row's tail is not a point
    pts = np.ascontiguousarray(rows).reshape(-1).view(dt)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    finite = np.isfinite(xyz).all(axis=1)
    zero = finite & ~xyz.any(axis=1)
    keep = finite & ~zero
    stamp = stamp_seconds(msg.header.stamp)
    t = np.full(int(keep.sum()), stamp)
    if f_t is not None:
        raw = pts[f_t.name][keep]
        raw = raw[:, 0] if raw.ndim > 1 else raw
        t = _point_times(raw, stamp, integer=POINTFIELD_TYPES[int(f_t.datatype)][0] in "iu")
    def column(f, dtype):
        if f is None:
            return np.zeros(int(keep.sum()), dtype)
        v = pts[f.name][keep]
        return (v[:, 0] if v.ndim > 1 else v).astype(dtype)
    return Cloud(xyz=xyz[keep].astype(np.float32), t=t, intensity=column(f_int, np.float32),
                 ring=column(f_ring, np.uint16), stamp=stamp, frame_id=str(msg.header.frame_id), n_points=h * w,
                 n_nan=int((~finite).sum()), n_zero=int(zero.sum()), time_field=None if f_t is None else f_t.name)


def _point_times(raw: np.ndarray, stamp: float, integer: bool) -> np.ndarray:
    """Per-point times on the stamp's clock, by the rules in the module docstring."""
    v = raw.astype(np.float64)
    if v.size == 0:
        return v
    big = float(np.nanmax(np.abs(v)))
    if integer:
        return v * 1e-9 if big > ABSOLUTE_NS else stamp + v * 1e-9
    if big > ABSOLUTE_NS:
        return v * 1e-9
    if big > ABSOLUTE_S:
        return v
    return stamp + (v * 1e-9 if big > RELATIVE_MAX_S else v)
