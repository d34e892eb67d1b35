"""Recordings other tools open as they are: Foxglove channels beside the msgpack ones, and ROS 2 bags.

    aerotwin record OUT.mcap --foxglove [--keys ...]   (aerotwin.field.mcap_io, with formats.foxglove.FoxgloveTap)
    aerotwin convert IN.mcap OUT.mcap --foxglove       the recording again, with the Foxglove channels added
    aerotwin convert IN.mcap OUT_BAG --rosbag2         a rosbag2 (MCAP storage, CDR) of the same messages

The Foxglove channels are those of the live bridge (``aerotwin.formats.foxglove``'s topic table), so Foxglove's
3D panel plays the file with nothing to set up: map tiles (each tile's whole cloud, at most once per
``TILE_PERIOD_S`` of recording time and once more at the end), mesh tiles, the TF tree, trajectories, scans
in their sensor frames, health as logs, trainer metrics. The msgpack channels stay as recorded: ``aerotwin
replay`` reads only those. A payload that does not decode is recorded as it came on its msgpack channel,
counted, and named in one log line; it gets no Foxglove message.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from aerotwin.bus_schema import MapPoints, Scan, SchemaError, Telemetry, Trajectory, decode_any, keys
from aerotwin.formats import foxglove as fx
from aerotwin.formats import frames
from aerotwin.formats.foxglove import FoxgloveTap

from .mcap_io import McapRecorder, read_recording

log = logging.getLogger(__name__)

class RosbagTap:
    """A recording's messages as a rosbag2 (``aerotwin.formats.rosbag2``): map increments and, at the end, the
    whole map; each telemetry block's newest pose on /tf and the LiDAR mount on /tf_static; scans in their sensor
    frame; each drone's path (sampled as the live view samples it) at the end, and each trajectory correction."""

    def __init__(self, path: str | Path, trajectory_step: float = 0.5):
        from aerotwin.formats.rosbag2 import Rosbag2Twin

        self.bag = Rosbag2Twin(path)
        self.twin = fx.FoxgloveTwin(trajectory_step=trajectory_step)  # its cloud and path sampling, nothing encoded
        self.paths: dict[tuple[str, str], list] = {}
        self.step = float(trajectory_step)
        self.t_last = 0.0
        self.rejected = 0

    def add(self, key: str, payload: bytes, log_time_ns: int) -> None:
        try:
            msg = decode_any(payload)
            self._add(key, msg)
        except (SchemaError, keys.KeyError_) as e:
            self.rejected += 1
            log.warning("%s left out of the bag: %s", key, e)

    def _add(self, key: str, msg) -> None:
        self.t_last = max(self.t_last, float(msg.t))
        if isinstance(msg, MapPoints):
            fleet = keys.parse_fleet_key(key)[0]
            self.twin.cloud.add(fleet, msg)
            idx = self.twin.cloud.drone_index(fleet, msg.drone)
            self.bag.map_cloud(msg.t, fleet, msg.points, np.full(len(msg.points), idx, np.uint16), increment=True)
        elif isinstance(msg, Telemetry):
            fleet, drone, _ = keys.parse_drone_key(key)
            self.bag.transform(float(msg.times[-1]), frames.MAP, frames.drone_frame(drone), msg.position[-1],
                               msg.attitude[-1])
            path = self.paths.setdefault((fleet, drone), [])
            for t, p, a in zip(msg.times, msg.position, msg.attitude):
                if not path or np.linalg.norm(p - path[-1][1]) >= self.step:
                    path.append((float(t), np.array(p), np.array(a)))
        elif isinstance(msg, Scan):
            fleet, drone, _ = keys.parse_drone_key(key)
            self.bag.transform(msg.t, frames.drone_frame(drone), frames.lidar_frame(drone), msg.mount_offset,
                               msg.mount_rpy, static=True)
            self.bag.scan(msg.t, fleet, drone, msg.points)
        elif isinstance(msg, Trajectory):
            fleet, drone, _ = keys.parse_drone_key(key)
            self.bag.path(msg.t, fleet, f"{drone}/corrected", msg.position, msg.attitude, times=msg.times)

    def close(self) -> None:
        cloud = self.twin.cloud
        for fleet in sorted({f for f, _ in cloud.tiles}):
            parts = [cloud.tiles[k].arrays() for k in sorted(cloud.tiles) if k[0] == fleet]
            self.bag.map_cloud(self.t_last, fleet, np.concatenate([p for p, _ in parts]),
                               np.concatenate([d for _, d in parts]))
        for (fleet, drone), path in sorted(self.paths.items()):
            self.bag.path(path[-1][0], fleet, drone, np.array([p for _, p, _ in path]),
                          np.array([a for _, _, a in path]), times=np.array([t for t, _, _ in path]))
        self.bag.close()


def convert(src: str | Path, dst: str | Path, to: str) -> tuple[int, int]:
    """``src`` (an aerotwin recording) → ``dst``: ``to`` 'foxglove' (MCAP with both kinds of channels) or 'rosbag2'.
    Returns (messages read, payloads that did not decode)."""
    if to == "foxglove":
        rec = McapRecorder(dst, metadata=_metadata(src))
        tap: FoxgloveTap | RosbagTap = FoxgloveTap(rec)
    else:
        tap = RosbagTap(dst)
    n = 0
    try:
        for key, t_ns, payload in read_recording(src):
            tap.add(key, payload, t_ns)
            n += 1
    finally:
        tap.close()
        if to == "foxglove":
            rec.close()
    return n, tap.rejected


def _metadata(path: str | Path) -> dict[str, str] | None:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "aerotwin":
                return dict(m.metadata)
    return None


def convert_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="aerotwin convert", description="Convert an aerotwin recording: IN.mcap to "
                                "OUT.mcap with Foxglove's well-known schemas beside the msgpack channels "
                                "(--foxglove), or to a ROS 2 bag directory (--rosbag2: MCAP storage, CDR).")
    p.add_argument("input", help="an aerotwin recording (aerotwin record / import)")
    p.add_argument("output", help="OUT.mcap (--foxglove) or a bag directory that does not exist yet (--rosbag2)")
    to = p.add_mutually_exclusive_group(required=True)
    to.add_argument("--foxglove", action="store_const", const="foxglove", dest="to")
    to.add_argument("--rosbag2", action="store_const", const="rosbag2", dest="to")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if Path(a.output).resolve() == Path(a.input).resolve():
        print(f"aerotwin convert: {a.output}: the output would overwrite the input", file=sys.stderr)
        return 2
    if a.to == "rosbag2" and Path(a.output).exists():
        print(f"aerotwin convert: {a.output}: exists (a rosbag2 is a new directory)", file=sys.stderr)
        return 2
    try:
        n, bad = convert(a.input, a.output, a.to)
    except (OSError, ValueError) as e:  # unreadable input, a file that is no MCAP (the mcap reader's errors)
        print(f"aerotwin convert: {a.input}: {e}", file=sys.stderr)
        return 1
    print(f"{a.input}: {n} messages -> {a.output} ({a.to})" + (f", {bad} payloads did not decode" if bad else ""))
    return 0
