"""The processor's state machine, without a bus: telemetry and scans in, Step and MapPoints out.

Per drone: a Kalman :class:`~aerotwin.processor.kalman.PoseTracker`. Per map: an
:class:`~aerotwin.core.exploration.ExplorationCore` — one per drone for a training fleet
(reset with its episode), one shared by all drones of a mapping fleet (persisted in a
:class:`~aerotwin.processor.store.MapStore`, rebuilt from it on start).

Bad input (docs/design.md §3.3) raises :class:`BadInput` (a ``SchemaError``: the node runtime logs one
line and counts it) after counting its kind in :attr:`Pipeline.bad`; nothing accepted is touched.
An empty scan is counted and logged but still makes a step (a trainer waits for every step).

Observation maps: a training fleet's steps always carry them (the trainer learns from them). A mapping
fleet computes them only when asked (``on_scan(observe=True)``: the node asks while someone subscribes to
the drone's steps, a deployed policy); otherwise the scan makes no step at all (``ScanResult.step`` None) and
costs the novelty filter and the store only, about half of a VLP-16 scan's cost. A re-published scan whose
step was not made then gets one, its maps over the map as it is now.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from aerotwin.bus_schema import MapPoints, Scan, SchemaError, Step, Telemetry, Trajectory

from aerotwin.core.exploration import ExplorationCore, ExplorationParams
from aerotwin.core.frames import pose_corrections, rotation_zyx, rpy_from_rotation, scan_to_world, sensor_origin
from .kalman import KalmanParams, PoseTracker
from .store import MapStore, store_path

log = logging.getLogger(__name__)


class BadInput(SchemaError):
    """Input that decodes but cannot be used; ``kind`` names the counter."""

    def __init__(self, kind: str, reason: str):
        super().__init__(f"{kind}: {reason}")
        self.kind = kind


@dataclass
class _Drone:
    name: str
    index: int
    tracker: PoseTracker
    core: ExplorationCore | None = None  # training fleets: the drone's own map
    episode: int | None = None
    last_scan: tuple | None = None  # (t, episode, step) of the last scan processed
    last_step: Step | None = None
    last_parts: dict | None = None  # the last scan's step without its maps (made on demand: see on_scan)
    last_telemetry: tuple | None = None  # (seq, t) of the last telemetry block
    # mapping fleets: the body pose each scan with accepted points was placed with (a trajectory correction
    # re-places those points): capture times, positions, roll-pitch-yaw
    pose_t: list = field(default_factory=list)
    pose_p: list = field(default_factory=list)
    pose_a: list = field(default_factory=list)


@dataclass
class _Fleet:
    name: str
    core: ExplorationCore | None = None  # mapping fleets: the shared map
    store: MapStore | None = None
    geo_zero: tuple | None = None
    drones: dict[str, _Drone] = field(default_factory=dict)
    names: list[str] = field(default_factory=list)  # drone index -> name (also recovered drones)


@dataclass
class ScanResult:
    step: Step | None
    """None for a mapping fleet's scan processed without observation maps (``on_scan(observe=False)``)."""
    map_points: MapPoints | None


class Pipeline:
    def __init__(self, params: ExplorationParams, kalman: KalmanParams, training: bool,
                 store_dir: str | Path | None = None, fsync: bool = True, episode_steps: int = 0,
                 done_on_collision: bool = True, group_commit: bool = False):
        self.params, self.kalman, self.training = params, kalman, training
        self.store_dir = Path(store_dir) if store_dir else None
        self.fsync, self.episode_steps, self.done_on_collision = fsync, episode_steps, done_on_collision
        self.group_commit = group_commit  # store records are only written here; the caller's sync() fsyncs them
        self.fleets: dict[str, _Fleet] = {}
        self.bad: Counter = Counter()
        self.seq: Counter = Counter()

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the per-scan kernels now, on a throwaway map and track: the
        first real scan would otherwise wait ~1.5 s for them, and every scan queued behind it too."""
        g = np.stack(np.meshgrid(np.arange(-5.0, 5.0), np.arange(-5.0, 5.0)), -1).reshape(-1, 2)
        pts = np.column_stack([g, np.full(len(g), -5.0)]).astype(np.float32)
        tracker = PoseTracker(self.kalman)
        times = np.linspace(0.005, 0.1, 20)
        zero = np.zeros((20, 3))
        tracker.update_block(times, zero, zero, zero)
        pose = tracker.pose_at(0.1)
        position, attitude = pose if not isinstance(pose, str) else (np.zeros(3), np.zeros(3))
        world = scan_to_world(pts, position, attitude, np.zeros(3), np.zeros(3))
        ExplorationCore(self.params).step(world, position, False, sensor_origin=position)

    # ------------------------------------------------------------------ state
    def fleet(self, name: str) -> _Fleet:
        f = self.fleets.get(name)
        if f is None:
            f = self.fleets[name] = _Fleet(name)
            if not self.training:
                f.core = ExplorationCore(self.params)
                if self.store_dir is not None:
                    self._recover(f)
        return f

    def _recover(self, f: _Fleet) -> None:
        f.store = MapStore(store_path(self.store_dir, f.name), fsync=self.fsync)
        n = 0
        for rec in f.store:
            if rec.correction is not None:  # re-place what came before it, as when it came
                self._correct(f, self.drone(f.name, rec.drone), *rec.correction)
                continue
            f.core.map.add(rec.points, rec.origins, drone=self._index(f, rec.drone), t=rec.t)
            if rec.pose is not None:
                self._log_pose(self.drone(f.name, rec.drone), rec.t, *rec.pose)
            f.geo_zero = f.geo_zero or rec.geo_zero
            n += len(rec.points)
        f.store.recovered = []
        if f.store.records:
            log.info("fleet %s: recovered %d points from %d records of %s", f.name, n, f.store.records, f.store.path)

    def _index(self, f: _Fleet, drone: str) -> int:
        if drone not in f.names:
            f.names.append(drone)
        return f.names.index(drone)

    def drone(self, fleet: str, drone: str) -> _Drone:
        f = self.fleet(fleet)
        d = f.drones.get(drone)
        if d is None:
            d = f.drones[drone] = _Drone(drone, self._index(f, drone), PoseTracker(self.kalman))
            if self.training:
                d.core = ExplorationCore(self.params)
        return d

    def _bad(self, kind: str, reason: str) -> BadInput:
        self.bad[kind] += 1
        return BadInput(kind, reason)

    def _next_seq(self, key: str) -> int:
        s = self.seq[key]
        self.seq[key] += 1
        return s

    # ------------------------------------------------------------------ input
    def on_telemetry(self, fleet: str, drone: str, msg: Telemetry) -> None:
        """One telemetry block (K samples, validated whole by ``Telemetry.decode``): all K samples through
        the drone's Kalman filter in one call."""
        f = self.fleet(fleet)
        d = self.drone(fleet, drone)
        if f.geo_zero is None:
            f.geo_zero = tuple(msg.geo_zero)
        if d.last_telemetry == (msg.seq, msg.t):  # a lock-step sim re-publishing its last block for late joiners
            self.bad["telemetry_repeated"] += 1
            return
        d.last_telemetry = (msg.seq, msg.t)
        status = d.tracker.update_block(msg.times, msg.position, msg.attitude, msg.velocity)
        if status == "relocated":
            self.bad["telemetry_restarted"] += 1
            log.info("%s/%s: telemetry restarted at t=%.3f, %s; Kalman track restarted there", fleet, drone, msg.t,
                     np.round(d.tracker.position, 2).tolist())
        self._raise_strays(fleet, drone, d)

    def _raise_strays(self, fleet: str, drone: str, d: _Drone) -> None:
        strays = d.tracker.take_strays()
        if not strays:
            return
        for _, kind, _ in strays:
            self.bad[f"telemetry_{kind}"] += 1
        what = "; ".join(
            f"t={t:.4f} is not newer than the track" if kind == "out_of_order" else
            f"t={t:.4f} position {np.round(p, 2).tolist()} jumps more than {self.kalman.jump_m} m from the track"
            for t, kind, p in strays)
        raise BadInput("telemetry_" + "+".join(sorted({k for _, k, _ in strays})),
                       f"{fleet}/{drone} telemetry {what}; ignored")

    def on_scan(self, fleet: str, drone: str, msg: Scan, observe: bool = True) -> ScanResult:
        """One scan: its accepted points (a mapping fleet's are in its store on return) and its step. ``observe``
        only matters for a mapping fleet (see the module docstring); a training fleet always observes."""
        f = self.fleet(fleet)
        d = self.drone(fleet, drone)
        observe = observe or self.training
        ident = (msg.t, msg.episode, msg.step)
        if d.last_scan == ident and (d.last_step is not None or d.last_parts is not None):
            self.bad["scan_repeated"] += 1  # a lock-step sim re-publishing its last scan
            if d.last_step is None and observe:  # its step was not made (nobody listened then): make it now
                core = d.core if self.training else f.core
                density, closeness = core.observe(d.last_parts["position"])
                d.last_step = Step(density=density, closeness=closeness, **d.last_parts)
            return ScanResult(d.last_step, None)
        if d.last_scan is not None and not msg.reset and msg.episode == d.last_scan[1] and msg.t < d.last_scan[0]:
            raise self._bad("scan_out_of_order", f"{fleet}/{drone} scan t={msg.t:.4f} is older than the previous "
                                                 f"scan t={d.last_scan[0]:.4f}; ignored")
        if (msg.reset or msg.episode != d.episode) and d.tracker.held:
            d.tracker.restart_from_held(until=msg.t)  # a new episode: its clock and start are new
            log.info("%s/%s: episode %d starts; Kalman track restarted at t=%.3f", fleet, drone, msg.episode,
                     d.tracker.last_t)
            for t, kind, p in d.tracker.take_strays():
                self.bad[f"telemetry_{kind}"] += 1
                log.warning("%s/%s telemetry t=%.4f at %s was %s before the episode restart; ignored", fleet, drone,
                            t, np.round(p, 2).tolist(), kind.replace("_", " "))
        pose = d.tracker.pose_at(msg.t)
        if isinstance(pose, str):
            kind = "scan_before_telemetry" if d.tracker.last_t is None else "scan_without_pose"
            raise self._bad(kind, f"{fleet}/{drone} scan t={msg.t:.4f}: {pose}; ignored")
        position, attitude = pose
        if len(msg.points) == 0:
            self.bad["scan_empty"] += 1
            log.warning("%s/%s scan t=%.4f step %d has no points: a step with no new points", fleet, drone,
                        msg.t, msg.step)
        if self.training:
            core = d.core
            if msg.reset or d.episode != msg.episode:
                core.reset()
        else:
            core = f.core
        d.episode = msg.episode
        world = scan_to_world(msg.points, position, attitude, msg.mount_offset, msg.mount_rpy)
        origin = sensor_origin(position, attitude, msg.mount_offset)
        res = core.step(world, position, msg.collision, sensor_origin=origin, drone=d.index, t=msg.t,
                        observe=observe)
        mp = None
        if res.new_points:
            new = world[res.accepted]
            origins = np.broadcast_to(origin.astype(np.float32), new.shape)
            if not self.training:
                self._log_pose(d, msg.t, position, attitude)
            if f.store is not None:  # written before anyone hears of it (fsynced here, or by the caller's sync())
                f.store.append(drone, msg.t, msg.episode, f.geo_zero, new, origins, sync=not self.group_commit,
                               pose=(position, attitude))
            mp = MapPoints(t=msg.t, seq=self._next_seq(f"{fleet}/points"), drone=drone, points=new,
                           sensor_origins=np.ascontiguousarray(origins), geo_zero=f.geo_zero, episode=msg.episode)
        truncated = self.episode_steps > 0 and msg.step >= self.episode_steps
        done = truncated or (self.done_on_collision and bool(msg.collision))
        parts = dict(t=msg.t, seq=self._next_seq(f"{fleet}/{drone}/step"), episode=msg.episode, step=msg.step,
                     position=position, collision=bool(msg.collision), reward=res.reward, new_points=res.new_points,
                     done=done, truncated=truncated, ranges=msg.ranges)
        step = Step(density=res.density, closeness=res.closeness, **parts) if observe else None
        d.last_scan, d.last_step, d.last_parts = ident, step, parts
        return ScanResult(step, mp)

    def on_trajectory(self, fleet: str, drone: str, msg: Trajectory, chunk_points: int = 200_000) -> list[MapPoints]:
        """A corrected trajectory of a mapping fleet's drone (the field SLAM's, after a loop closes): every point
        the drone's scans placed so far moves with its scan's pose correction (:func:`pose_corrections`), the
        map's index is rebuilt, a mapping fleet's store records the correction, and the drone's points go out
        again whole (``MapPoints.replace``), for the viewer and the reconstructor to redraw. Nothing to move
        (no scan of the drone yet): no output."""
        f = self.fleet(fleet)
        if self.training:
            raise self._bad("trajectory_training", f"{fleet}/{drone} trajectory: a training fleet's map is the "
                                                   f"episode's own; ignored")
        if f.geo_zero is not None and not np.allclose(msg.geo_zero, f.geo_zero, rtol=0, atol=1e-9):
            raise self._bad("trajectory_geo_zero", f"{fleet}/{drone} trajectory revision {msg.revision}: geographic "
                                                   f"zero {tuple(msg.geo_zero)} is not the fleet's {f.geo_zero}; "
                                                   f"ignored")
        d = self.drone(fleet, drone)
        if len(d.pose_t) == 0:
            self.bad["trajectory_early"] += 1
            log.info("%s/%s: trajectory revision %d before any placed scan; nothing to re-place", fleet, drone,
                     msg.revision)
            return []
        mine, moved = self._correct(f, d, msg.times, msg.position, msg.attitude)
        if f.store is not None:
            f.store.append_correction(drone, msg.t, msg.times, msg.position, msg.attitude,
                                      sync=not self.group_commit)
        self.seq["trajectories"] += 1
        log.info("%s/%s: trajectory revision %d (%d keyframes, %d loops) re-placed %d points of %d scans", fleet,
                 drone, msg.revision, len(msg.times), msg.loops, moved, len(d.pose_t))
        pts, org = f.core.map.points[mine], f.core.map.origins[mine]  # fancy indexing: copies, safe to send later
        return [MapPoints(t=msg.t, seq=self._next_seq(f"{fleet}/points"), drone=drone, points=pts[s],
                          sensor_origins=org[s], geo_zero=f.geo_zero or (0.0, 0.0, 0.0), episode=d.episode or 0,
                          chunk=c, chunks=chunks, replace=True)
                for c, chunks, s in _chunks(len(mine), chunk_points)]

    @staticmethod
    def _log_pose(d: _Drone, t: float, position, attitude) -> None:
        d.pose_t.append(float(t))
        d.pose_p.append(np.asarray(position, np.float64).reshape(3))
        d.pose_a.append(np.asarray(attitude, np.float64).reshape(3))

    def _correct(self, f: _Fleet, d: _Drone, times, position, attitude) -> tuple[np.ndarray, int]:
        """Move the drone's points by the correction from the poses they were placed with to the trajectory
        (``times``, ``position``, ``attitude``); the pose log becomes the corrected poses. Returns the map indices
        of all the drone's points and how many of them moved."""
        if not d.pose_t:
            return np.flatnonzero(f.core.map.drones == d.index), 0
        t, P, A = np.asarray(d.pose_t), np.stack(d.pose_p), np.stack(d.pose_a)
        order = np.argsort(t, kind="stable")  # increasing capture times (a drone's scans come in order)
        t, P, A = t[order], P[order], A[order]
        R, dv = pose_corrections(t, P, A, times, position, attitude)
        m = f.core.map
        mine = np.flatnonzero(m.drones == d.index)
        pt = m.times[mine]
        k = np.clip(np.searchsorted(t, pt), 0, len(t) - 1)
        known = t[k] == pt  # points recovered from a log without poses stay where they are
        if not known.all():
            self.bad["trajectory_unplaced_points"] += int((~known).sum())
        idx, k = mine[known], k[known]
        Rk = R[k]
        pts = np.einsum("mij,mj->mi", Rk, m.points[idx].astype(np.float64)) + dv[k]
        org = np.einsum("mij,mj->mi", Rk, m.origins[idx].astype(np.float64)) + dv[k]
        m.move(idx, pts, org)
        d.pose_t = list(t)
        d.pose_p = list(np.einsum("mij,mj->mi", R, P) + dv)
        d.pose_a = list(rpy_from_rotation(R @ rotation_zyx(A)))
        return mine, len(idx)

    def sync(self, fleet: str) -> bool:
        """Group commit: every store record of ``fleet`` written so far onto the disk (one fsync); True when none
        waits in memory. Safe beside ``on_scan`` on another thread (the store locks itself)."""
        f = self.fleets.get(fleet)
        return f is None or f.store is None or f.store.sync()

    def stored(self, fleet: str) -> bool:
        """Does this fleet keep a store (a mapping fleet with a store directory)?"""
        f = self.fleets.get(fleet)
        return f is not None and f.store is not None

    # ------------------------------------------------------------------ output
    def map_size(self) -> int:
        n = 0
        for f in self.fleets.values():
            n += len(f.core.map) if f.core is not None else sum(len(d.core.map) for d in f.drones.values())
        return n

    def cloud(self, fleet: str, chunk_points: int = 200_000) -> Iterator[MapPoints]:
        """The whole current map of a fleet, as chunks of MapPoints (copied: safe to send later)."""
        f = self.fleets.get(fleet)
        if f is None:
            raise SchemaError(f"map/cloud: unknown fleet {fleet!r}")
        maps = [f.core.map] if f.core is not None else [d.core.map for d in f.drones.values()]
        pts = np.concatenate([m.points for m in maps] or [np.zeros((0, 3), np.float32)])
        org = np.concatenate([m.origins for m in maps] or [np.zeros((0, 3), np.float32)])
        ids = np.concatenate([m.drones for m in maps] or [np.zeros(0, np.int32)]).astype(np.uint16)
        names = {str(i): n for i, n in enumerate(f.names)}
        geo = f.geo_zero or (0.0, 0.0, 0.0)
        for c, chunks, s in _chunks(len(pts), chunk_points):
            yield MapPoints(t=0.0, seq=c, drone="", points=pts[s], sensor_origins=org[s], geo_zero=geo,
                            drone_ids=ids[s], drone_names=names, chunk=c, chunks=chunks)

    def close(self) -> None:
        for f in self.fleets.values():
            if f.store is not None:
                f.store.close()


def _chunks(n: int, size: int) -> Iterator[tuple[int, int, slice]]:
    """(chunk index, chunk count, slice) over n items in chunks of ``size``: one chunk, empty, when n is 0."""
    count = max(1, -(-n // size))
    for c in range(count):
        yield c, count, slice(c * size, (c + 1) * size)
