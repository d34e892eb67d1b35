"""The alignment hook where a field drone's scans enter the world frame: Telemetry and Scan
messages in, corrected Telemetry, the Scan and, after a loop closes, the corrected Trajectory out.

``aerotwin field --align`` and ``aerotwin replay --align`` put their telemetry and scans through
:class:`LiveAlignment` instead of straight onto the bus. Telemetry is held until the next scan (one
LiDAR period, 0.1 s at 10 Hz, at most ``hold_s``): then the scan's pose is known and the samples up
to it leave corrected, in time order, as one block: the samples between two scans on the straight
interpolation of the two SLAM poses, a sample exactly at the scan's time equal to its SLAM pose. So a
consumer that places a scan with the telemetry at its time (the processor) places it with the SLAM
pose, and nothing downstream changes. After a loop closure (or a match onto an earlier session's
map) the whole corrected trajectory of the session goes out on ``keys.trajectory``.

The SLAM is :class:`aerotwin.field.slam.FieldSlam`; ``aerotwin import --align`` runs the same class.
Thread-safe: the field node feeds telemetry and scans from two device threads.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from aerotwin.bus_schema import Scan, SchemaError, Telemetry, Trajectory, keys
from aerotwin.core.frames import pose_matrix, pose_parts

from .slam import FieldSlam, SlamParams, interpolate_poses

log = logging.getLogger(__name__)


class _Port:
    """A publisher-like entry (``put(msg or payload)``) into the alignment."""

    def __init__(self, fn):
        self._fn = fn

    def put(self, msg) -> None:
        self._fn(msg)


class LiveAlignment:
    """``put_telemetry`` / ``put_scan`` / ``put_trajectory``: where the corrected messages go (a
    publisher's ``put``); :attr:`telemetry_port` and :attr:`scan_port` take the raw ones."""

    def __init__(self, params: SlamParams | None, put_telemetry, put_scan, put_trajectory=None,
                 hold_s: float = 0.5, prior_map: np.ndarray | None = None):
        self.slam = FieldSlam(params, prior_map)
        self.put_telemetry, self.put_scan, self.put_trajectory = put_telemetry, put_scan, put_trajectory
        self.hold_s = float(hold_s)
        self._lock = threading.Lock()
        self._raw: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, int]] = []  # held samples
        self._last_raw = None  # the newest sample already released
        self._geo_zero = None
        self._scan_t: float | None = None
        self._scan_pose: np.ndarray | None = None
        self._since_scan: list[np.ndarray] = []  # velocities since the last scan
        self.seq = {"telemetry": 0, "trajectory": 0}
        self.counters = {"scans_aligned": 0, "scans_without_telemetry": 0, "scans_not_aligned": 0, "bad_messages": 0,
                         "trajectories": 0}
        self.telemetry_port = _Port(self.on_telemetry)
        self.scan_port = _Port(self.on_scan)

    # ------------------------------------------------------------ inputs
    def _decoded(self, cls, msg, what: str):
        """``msg`` as a ``cls`` message (decoded from bytes if need be), or None: counted and logged in one line."""
        try:
            return msg if isinstance(msg, cls) else cls.decode(msg)
        except SchemaError as e:
            self.counters["bad_messages"] += 1
            log.error("%s not aligned: %s", what, e)
            return None

    def on_telemetry(self, msg) -> None:
        msg = self._decoded(Telemetry, msg, "telemetry")
        if msg is None:
            return
        with self._lock:
            self._geo_zero = msg.geo_zero
            for i, t in enumerate(np.asarray(msg.times, float)):
                if self._raw and t <= self._raw[-1][0] or (not self._raw and self._last_raw and t <= self._last_raw[0]):
                    continue  # not newer than what we hold: the block would be out of order
                self._raw.append((float(t), np.array(msg.position[i], float), np.array(msg.attitude[i], float),
                                  np.array(msg.velocity[i], float), int(msg.fix)))
                self._since_scan.append(np.array(msg.velocity[i], float))
            if self._raw and self._raw[-1][0] - (self._scan_t if self._scan_t is not None else self._raw[0][0]) > self.hold_s:
                self._release(self._raw[-1][0])  # no scan for a while (LiDAR down): do not hold telemetry back

    def on_scan(self, msg) -> None:
        msg = self._decoded(Scan, msg, "scan")
        if msg is None:
            return
        with self._lock:
            prior = self._prior_at(msg.t)
            if prior is None:  # nothing to place it by: pass it on as it is (the processor holds it)
                self.counters["scans_without_telemetry"] += 1
                self.put_scan(msg)
                return
            T_prior, fix = prior
            vel = np.mean(self._since_scan, axis=0) if self._since_scan else None
            tilts = [s[2][:2] for s in self._raw if self._scan_t is None or s[0] > self._scan_t]
            if len(tilts) > 1:  # roll and pitch: the AHRS samples since the last scan, averaged (white noise)
                pos_, att_ = pose_parts(T_prior)
                att_[:2] = np.mean(tilts, axis=0)
                T_prior = pose_matrix(pos_, att_)
            mount = pose_matrix(msg.mount_offset, msg.mount_rpy)
            res = self.slam.add_scan(msg.t, msg.points, T_prior, vel, fix, mount, prior_age=self._age_at(msg.t))
            if res.status == "stale":  # not after the last scan (the SLAM counted it): passed on as it came
                self.counters["scans_not_aligned"] += 1
                self.put_scan(msg)
                return
            self._since_scan = []
            self._release(msg.t, scan_pose=res.pose)
            self.counters["scans_aligned"] += 1
            self.put_scan(msg)
            if res.loop_closed and self.put_trajectory is not None:
                self._send_trajectory(msg.t)

    def close(self) -> None:
        """Release what is held (the end of a replay)."""
        with self._lock:
            if self._raw:
                self._release(self._raw[-1][0])

    # ------------------------------------------------------------ the corrected stream
    def _age_at(self, t: float) -> float:
        """How far (s) ``t`` is from the nearest telemetry sample held or last released (a telemetry gap)."""
        ts = [s[0] for s in (([self._last_raw] if self._last_raw is not None else []) + self._raw)]
        return float(min(abs(x - t) for x in ts)) if ts else float("inf")

    def _prior_at(self, t: float):
        """The raw telemetry pose at ``t`` (interpolated between the samples around it) and its fix."""
        samples = ([self._last_raw] if self._last_raw is not None else []) + self._raw
        if not samples:
            return None
        ts = np.array([s[0] for s in samples])
        k = int(np.searchsorted(ts, t))
        if k == 0 or k == len(ts):
            s = samples[0] if k == 0 else samples[-1]
            pos = s[1] + s[3] * (t - s[0])  # a little outside: dead-reckon by its velocity
            return pose_matrix(pos, s[2]), s[4]
        a, b = samples[k - 1], samples[k]
        f = (t - a[0]) / (b[0] - a[0])
        att = a[2] + f * (np.angle(np.exp(1j * (b[2] - a[2]))))
        return pose_matrix(a[1] + f * (b[1] - a[1]), att), b[4]

    def _release(self, t_until: float, scan_pose: np.ndarray | None = None) -> None:
        """Send the held samples up to ``t_until`` corrected; with ``scan_pose``, ``t_until`` is a scan's
        time and a sample at it carries the scan's pose."""
        out = [s for s in self._raw if s[0] <= t_until]
        self._raw = [s for s in self._raw if s[0] > t_until]
        times = [s[0] for s in out]
        released = self._last_raw[0] if self._last_raw is not None else -np.inf
        if scan_pose is not None and (not times or times[-1] < t_until) and t_until > released:
            prior = self._prior_at(t_until)
            s_vel = out[-1][3] if out else (self._raw[0][3] if self._raw else np.zeros(3))
            out.append((t_until, prior[0][:3, 3], pose_parts(prior[0])[1], s_vel, prior[1]))
            times.append(t_until)
        if not out:
            if scan_pose is not None:  # its time was released already (held too long): later samples use it
                self._scan_t, self._scan_pose = float(t_until), scan_pose.copy()
            return
        C = self.slam.correction()
        t = np.asarray(times)
        pos = np.empty((len(out), 3))
        att = np.empty((len(out), 3))
        vel = np.empty((len(out), 3))
        for i, s in enumerate(out):
            T = C @ pose_matrix(s[1], s[2])
            pos[i], att[i] = pose_parts(T)
            vel[i] = C[:3, :3] @ s[3]
        if scan_pose is not None:
            if self._scan_pose is not None:  # between two scans: on the line between their SLAM poses
                between = t > self._scan_t
                if between.any():
                    p, a = interpolate_poses(np.array([self._scan_t, t_until]), np.stack([self._scan_pose, scan_pose]),
                                             t[between])
                    pos[between], att[between] = p, a
            pos[-1], att[-1] = pose_parts(scan_pose)
            self._scan_t, self._scan_pose = float(t_until), scan_pose.copy()
        elif self._scan_pose is not None and self.slam.p.positions_are_gnss:
            # after the last scan, GNSS positions carry metres of white noise: dead-reckon from its pose
            p0 = self._scan_pose[:3, 3]
            pos = p0 + np.cumsum(np.r_[[np.zeros(3)], vel[1:] * np.diff(t)[:, None]], axis=0) + vel[0] * (t[0] - self._scan_t)
        att[:, 2] = np.unwrap(att[:, 2])
        self._last_raw = out[-1]
        self.put_telemetry(Telemetry(t=float(t[-1]), seq=self.seq["telemetry"], times=t, position=pos, attitude=att,
                                     velocity=vel, fix=int(out[-1][4]), geo_zero=self._geo_zero or (0.0, 0.0, 0.0)))
        self.seq["telemetry"] += 1

    def _send_trajectory(self, t: float) -> None:
        kt, poses = self.slam.keyframes()
        keep = np.r_[True, np.diff(kt) > 0]
        kt, poses = kt[keep], poses[keep]
        parts = [pose_parts(T) for T in poses]
        att = np.stack([a for _, a in parts])
        att[:, 2] = np.unwrap(att[:, 2])
        c = self.slam.counters
        self.put_trajectory(Trajectory(t=float(t), seq=self.seq["trajectory"], times=kt,
                                       position=np.stack([p for p, _ in parts]), attitude=att,
                                       revision=self.seq["trajectory"] + 1,
                                       loops=c["loops_closed"] + c["prior_map_matches"],
                                       geo_zero=self._geo_zero or (0.0, 0.0, 0.0)))
        self.seq["trajectory"] += 1
        self.counters["trajectories"] += 1

    def figures(self) -> dict:
        return {**{f"slam/{k}": v for k, v in self.slam.counters.items()},
                **{f"align/{k}": v for k, v in self.counters.items()}}


def recording_metadata(path) -> dict:
    """The ``aerotwin`` metadata record of an MCAP recording ({} if none)."""
    if path is None:
        return {}
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "aerotwin":
                return dict(m.metadata)
    return {}


class ReplayAlignment:
    """``aerotwin replay --align``: one :class:`LiveAlignment` per replayed drone, on the node's
    publishers. :meth:`put` takes a replayed (key, payload) and says whether it took it."""

    def __init__(self, node, params: SlamParams | None = None, positions: str = "auto", recording=None):
        if params is None:
            if positions not in ("auto", "gnss", "odometry"):
                raise ValueError(f"--align-positions {positions!r}: choose auto, gnss or odometry")
            if positions == "auto":
                positions = "odometry" if "odometry" in recording_metadata(recording).get("poses", "") else "gnss"
            params = SlamParams(positions_are_gnss=positions == "gnss")
            log.info("aligning with %s positions", positions)
        self.node, self.params = node, params
        self.drones: dict[tuple[str, str], LiveAlignment] = {}

    def put(self, key: str, payload: bytes) -> bool:
        try:
            fleet, drone, topic = keys.parse_drone_key(key)
        except keys.KeyError_:
            return False
        if topic not in ("telemetry", "scan"):
            return False
        live = self.drones.get((fleet, drone))
        if live is None:
            node = self.node
            live = self.drones[(fleet, drone)] = LiveAlignment(
                self.params, node.publisher(keys.telemetry(fleet, drone), block=True).put,
                node.publisher(keys.scan(fleet, drone), block=True).put,
                node.publisher(keys.trajectory(fleet, drone), block=True).put)
        (live.on_telemetry if topic == "telemetry" else live.on_scan)(payload)
        return True

    def close(self) -> None:
        for live in self.drones.values():
            live.close()
        figures = {}
        for (f, d), live in self.drones.items():
            figures.update({f"{d}/{k}": v for k, v in live.figures().items()})
        self.node.values.update(figures)
        for (f, d), live in self.drones.items():
            c = live.slam.counters
            log.info("%s/%s aligned: %d scans, %d loops closed, %d ICP refused, %d without returns", f, d,
                     c["scans"], c["loops_closed"], c["icp_refused"], c["no_returns"])
