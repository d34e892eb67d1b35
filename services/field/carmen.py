"""CARMEN logs (the Radish / Freiburg SLAM-benchmark ``.clf`` files): every laser message, the odometry, the laser
offsets, read for :func:`aerotwin.field.importers.read_clf` (which makes the Track).

One message a line, ``NAME fields… ipc_timestamp ipc_hostname logger_timestamp`` (the time used is the IPC one,
the absolute clock); ``#`` lines are comments. Messages read (CARMEN's logger formats):

* ``PARAM name value``: ``robot_frontlaser_offset`` / ``_side_offset`` / ``_angular_offset`` (m, m, rad: the
  front laser's pose on the robot) and the same for ``robot_rearlaser_*`` (CARMEN's rear laser defaults to
  facing backwards, an angular offset of π);
* ``ODOM x y θ tv rv accel``: the robot's odometry pose;
* ``FLASER`` / ``RLASER n r_1..r_n x y θ odom_x odom_y odom_θ``: front / rear laser; (x, y, θ) the laser's pose,
  (odom_*) the robot's odometry pose at the scan; the n beams span 180° from −90°: 181 or 361 readings reach +90°
  (a step of 180°/(n−1), the SICK's inclusive sweep), other counts step 180°/n;
* ``ROBOTLASER1`` / ``ROBOTLASER2 laser_type start_angle fov angular_resolution maximum_range accuracy
  remission_mode n r_1..r_n m e_1..e_m laser_x laser_y laser_θ robot_x robot_y robot_θ tv rv
  forward_safety_dist side_safety_dist turn_axis``: the beams from ``start_angle`` by ``angular_resolution``, the
  laser and the robot's odometry pose inside the message (their difference is the laser's offset);
* ``RAWLASER1``–``RAWLASER4 laser_type start_angle fov angular_resolution maximum_range accuracy remission_mode n
  r_1..r_n m e_1..e_m``: no pose; the robot's is interpolated from ``ODOM``, the offset from ``PARAM``.

Where a log carries one laser in several forms (``ROBOTLASER1`` beside ``FLASER`` beside ``RAWLASER1``), one is
read, in that order of preference. The telemetry is the robot's odometry pose (raw wheel odometry); a scan's points
are given in the laser's frame with its offset as the mount — or, for a log with more than one laser, in the
robot's frame (the mount is the identity). A line that does not parse is skipped, counted and named in one log line.
"""

from __future__ import annotations

import bz2
import gzip
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

# laser id → message families, most preferred first (each names the same physical laser)
FAMILIES = {1: ("ROBOTLASER1", "FLASER", "RAWLASER1"), 2: ("ROBOTLASER2", "RLASER", "RAWLASER2"),
            3: ("RAWLASER3",), 4: ("RAWLASER4",)}
_FAMILY_LASER = {name: k for k, names in FAMILIES.items() for name in names}
_PARAM_PREFIX = {1: "robot_frontlaser", 2: "robot_rearlaser"}
_DEFAULT_ANGULAR = {1: 0.0, 2: math.pi}


@dataclass
class CarmenLog:
    """What a CARMEN log holds, parsed: per message family the scans (t, ranges, beam angles, max range, laser
    pose or None, robot pose or None), the odometry (t, x, y, θ) and the parameters."""

    scans: dict = field(default_factory=dict)
    odom: list = field(default_factory=list)
    params: dict = field(default_factory=dict)
    bad_lines: int = 0
    other: dict = field(default_factory=dict)  # message names not read, with their counts


def _open(path):
    s = str(path)
    if s.endswith(".bz2"):
        return bz2.open(path, "rt", errors="replace")
    if s.endswith(".gz"):
        return gzip.open(path, "rt", errors="replace")
    return open(path, "rt", errors="replace")


def flaser_angles(n: int) -> np.ndarray:
    """Beam angles (rad, laser frame) of an ``FLASER``/``RLASER`` message of n readings (see the module doc)."""
    step = math.pi / (n - 1) if n in (181, 361) else math.pi / max(n, 1)
    return -math.pi / 2 + np.arange(n) * step


def _parse_line(tok: list[str]):
    """(family, t, ranges, angles, max_range or None, laser pose, robot pose) of a laser line, raises on a bad one."""
    name = tok[0]
    if name in ("FLASER", "RLASER"):
        n = int(tok[1])
        r = np.asarray(tok[2:2 + n], float)
        v = [float(x) for x in tok[2 + n:8 + n]]
        if len(r) != n or len(v) != 6:
            raise ValueError("short line")
        return name, float(tok[8 + n]), r, flaser_angles(n), None, tuple(v[:3]), tuple(v[3:6])
    # ROBOTLASERk / RAWLASERk
    start, _fov, res, max_r = (float(x) for x in tok[2:6])
    n = int(tok[8])
    r = np.asarray(tok[9:9 + n], float)
    m = int(tok[9 + n])
    rest = tok[10 + n + m:]
    if len(r) != n:
        raise ValueError("short line")
    ang = start + np.arange(n) * res
    if name.startswith("ROBOTLASER"):
        v = [float(x) for x in rest[:6]]
        if len(v) != 6:
            raise ValueError("short line")
        return name, float(rest[11]), r, ang, max_r, tuple(v[:3]), tuple(v[3:6])
    return name, float(rest[0]), r, ang, max_r, None, None


def parse_carmen(path: str | Path) -> CarmenLog:
    out = CarmenLog()
    first_bad = None
    with _open(path) as f:
        for ln, line in enumerate(f, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            name = tok[0]
            try:
                if name == "PARAM" and len(tok) >= 3:
                    out.params[tok[1]] = tok[2]
                elif name == "ODOM":
                    x, y, th = (float(v) for v in tok[1:4])
                    out.odom.append((float(tok[7]), x, y, th))
                elif name in _FAMILY_LASER:
                    rec = _parse_line(tok)
                    if not (math.isfinite(rec[1]) and np.isfinite(rec[2]).all()):
                        raise ValueError("not finite")
                    out.scans.setdefault(name, []).append(rec[1:])
                else:
                    out.other[name] = out.other.get(name, 0) + 1
            except (ValueError, IndexError) as e:
                out.bad_lines += 1
                if first_bad is None:
                    first_bad = (ln, name, e)
    if first_bad is not None:
        log.error("%s: %d line(s) did not parse and were skipped (the first: line %d, %s: %s)", path, out.bad_lines,
                  *first_bad)
    return out


def _pose(x, y, th) -> np.ndarray:
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _param_offset(params: dict, laser: int) -> np.ndarray | None:
    pre = _PARAM_PREFIX.get(laser)
    if pre is None:
        return None
    keys = (f"{pre}_offset", f"{pre}_side_offset", f"{pre}_angular_offset")
    if not any(k in params for k in keys):
        return None
    try:
        x, y = float(params.get(keys[0], 0.0)), float(params.get(keys[1], 0.0))
        a = float(params.get(keys[2], _DEFAULT_ANGULAR[laser]))
    except ValueError:
        log.error("PARAM %s…: not a number; the laser is taken at the robot's centre", pre)
        return None
    return _pose(x, y, a)


@dataclass
class CarmenTrack:
    """What :func:`read_carmen` reads: the robot's odometry poses (strictly increasing times) and the scans."""

    t: np.ndarray  # (K,) s
    position: np.ndarray  # (K, 3) m
    attitude: np.ndarray  # (K, 3) roll, pitch, yaw (unwrapped) rad
    scans: list  # (t, (N, 3) float32 points in the laser's frame, or the robot's for several lasers)
    mount_offset: np.ndarray
    mount_rpy: np.ndarray
    kinds: str  # the message families read, e.g. "FLASER" or "ROBOTLASER1+RLASER"


def read_carmen(path: str | Path, max_range: float = 40.0, height: float = 0.0, first: int = 0,
                count: int | None = None) -> CarmenTrack:
    """A CARMEN log's odometry and scans (see the module doc). Ranges ≥ ``max_range`` (or the message's own
    maximum range) are no-returns; ``first``/``count`` select scans by index (in time order) and the poses within
    their time span; the world z is ``height``."""
    lg = parse_carmen(path)
    chosen = {}
    for laser, names in FAMILIES.items():
        for name in names:
            if lg.scans.get(name):
                chosen[laser] = name
                break
    if not chosen:
        raise ValueError(f"{path}: no laser messages (FLASER, RLASER, ROBOTLASER1/2, RAWLASER1-4) in it")
    if lg.other:
        log.info("%s: messages not read: %s", path, ", ".join(f"{k} ×{v}" for k, v in sorted(lg.other.items())))
    # each laser's mount on the robot (2D, laser → robot)
    mounts = {}
    for laser, name in chosen.items():
        recs = lg.scans[name]
        offs = [np.linalg.inv(_pose(*rp)) @ _pose(*lp) for *_, lp, rp in recs if lp is not None and rp is not None]
        if name.startswith("ROBOTLASER") and offs:
            # the laser's pose inside each message is the robot's plus the offset: the median of the differences
            xs = np.asarray([[o[0, 2], o[1, 2], math.atan2(o[1, 0], o[0, 0])] for o in offs])
            med = np.median(xs, axis=0)
            spread = np.abs(xs[:, :2] - med[:2]).max() if len(xs) else 0.0
            if spread > 0.05:
                log.warning("%s: the laser's offset on the robot varies by %.2f m across messages: the median used",
                            name, spread)
            mounts[laser] = _pose(*med)
        else:
            mounts[laser] = _param_offset(lg.params, laser)
            if mounts[laser] is None:
                mounts[laser] = _pose(0.0, 0.0, _DEFAULT_ANGULAR.get(laser, 0.0))
    # every scan: (t, laser, ranges, angles, max range, robot pose or None)
    allscans = []
    for laser, name in chosen.items():
        for t, r, ang, mr, lp, rp in lg.scans[name]:
            allscans.append((t, laser, r, ang, mr, rp))
    allscans.sort(key=lambda s: s[0])
    sel = allscans[first:None if count is None else first + count]
    if not sel:
        raise ValueError(f"{path}: no laser scans selected (first {first}, count {count}; the log has "
                         f"{len(allscans)})")
    several = len(chosen) > 1
    poses = [(t, *rp) for t, _, _, _, _, rp in sel if rp is not None] + list(lg.odom)
    if not poses:
        raise ValueError(f"{path}: no odometry (no ODOM lines and no pose inside the laser messages)")
    lo, hi = sel[0][0], sel[-1][0]
    P = np.asarray([p for p in poses if lo - 0.5 <= p[0] <= hi + 0.5] or poses, float)
    P = P[np.argsort(P[:, 0], kind="stable")]
    P = P[np.r_[True, np.diff(P[:, 0]) > 0]]  # strictly increasing: the first of equal times
    t = P[:, 0]
    yaw = np.unwrap(P[:, 3])
    scans = []
    seen = set()
    for ts, laser, r, ang, mr, rp in sel:
        if ts in seen:  # a duplicated stamp (two lasers, or a logger glitch): the first is kept
            continue
        seen.add(ts)
        limit = min(max_range, mr) if mr else max_range
        ok = (r > 0.05) & (r < limit)
        pts = np.stack([r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok]), np.ones(ok.sum())], 1)
        if several:
            pts = pts @ mounts[laser].T
        pts[:, 2] = 0.0
        scans.append((float(ts), pts.astype(np.float32)))
    pos = np.stack([P[:, 1], P[:, 2], np.full(len(P), height)], 1)
    att = np.stack([np.zeros(len(P)), np.zeros(len(P)), yaw], 1)
    M = np.eye(3) if several else mounts[next(iter(chosen))]
    mount_offset = np.array([M[0, 2], M[1, 2], 0.0])
    mount_rpy = np.array([0.0, 0.0, math.atan2(M[1, 0], M[0, 0])])
    kinds = "+".join(chosen[k] for k in sorted(chosen))
    return CarmenTrack(t, pos, att, scans, mount_offset, mount_rpy, kinds)
