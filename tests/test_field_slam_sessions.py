"""Sessions that merge (issue 28 item 4): two sessions of the real Intel Research Lab log, the second moved by a rigid
transform no session knows (no shared geographic zero), merged by place recognition and one joint graph
(``aerotwin.field.sessions.merge_sessions``).

The oracle is not the merge's own output: the two halves of the log by the robot's recorded wheel odometry share one
frame, and how well B's map agrees with A's where they overlap (bench/_align.py's ``overlap_agreement``: the distance
of B's points to A's local surface) is what a merge must beat; the transform B was moved by is known, so where the
merge puts B's first pose against the odometry's is checked too.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import need_data
from aerotwin.core.frames import inverse_pose, pose_matrix, pose_parts, rotation_angle, transform_points
from aerotwin.field.importers import read_clf, split_track
from aerotwin.field.sessions import merge_sessions
from aerotwin.field.slam import SlamParams

import support.bench_align  # noqa: F401,E402  (bench/_align.py as _align, bench/ kept off sys.path)
from _align import overlap_agreement  # noqa: E402


def _world(track) -> np.ndarray:
    out = []
    for ts, p in track.scans:
        k = int(np.clip(np.searchsorted(track.t, ts), 0, len(track.t) - 1))
        out.append(transform_points(p, pose_matrix(track.position[k], track.attitude[k])))
    return np.concatenate(out)


def _moved(track, M: np.ndarray):
    poses = [M @ pose_matrix(p, a) for p, a in zip(track.position, track.attitude)]
    parts = [pose_parts(T) for T in poses]
    att = np.stack([a for _, a in parts])
    att[:, 2] = np.unwrap(att[:, 2])
    return replace(track, position=np.stack([p for p, _ in parts]), attitude=att, velocity=track.velocity @ M[:3, :3].T)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # ~25 s of CPU; at load 45 on the 2 shared cores it took 6 min of wall time
def test_intel_halves_merge_without_a_shared_frame():
    path = need_data("b_2d_laser_scans/intel.clf.bz2")
    tr = read_clf(path, count=3000)  # its halves revisit each other (the first 2,000 scans barely do)
    a, b = split_track(tr, tr.t[0] + (tr.t[-1] - tr.t[0]) / 2)
    raw = overlap_agreement(_world(a), _world(b))["mean_m"]
    M = pose_matrix((30.0, -12.0, 0.0), (0.0, 0.0, np.radians(100.0)))  # B's frame: 100° and 32 m off A's
    b_moved = _moved(b, M)
    apart = overlap_agreement(_world(a), _world(b_moved))
    assert apart["overlap_fraction"] < 0.2, apart  # moved: B no longer lies on A (the test means something)
    out, reports = merge_sessions([a, b_moved], SlamParams(positions_are_gnss=False))
    info = reports[1]["merge"]
    assert info["merged"] and info["matches_kept"] >= 3, info
    merged = overlap_agreement(_world(out[0]), _world(out[1]))
    assert merged["mean_m"] < raw, (merged, raw)
    assert merged["overlap_fraction"] > 0.8, merged
    # the transform B was moved by is undone: B's first pose lies next to A's last as the odometry's one step between
    # them says, to what each session's own chain drifts between that seam and the places the sessions share (no
    # loop within either half; 1.0 m / 9° measured at load 37), against the 32 m / 100° it was moved by
    a_end = pose_matrix(out[0].position[-1], out[0].attitude[-1])
    b_start = pose_matrix(out[1].position[0], out[1].attitude[0])
    odo = inverse_pose(pose_matrix(a.position[-1], a.attitude[-1])) @ pose_matrix(b.position[0], b.attitude[0])
    D = inverse_pose(odo) @ (inverse_pose(a_end) @ b_start)
    assert np.linalg.norm(D[:2, 3]) < 2.0 and np.degrees(rotation_angle(D)) < 15.0, D
