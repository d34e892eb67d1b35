"""CARMEN logs (aerotwin.field.carmen): every laser message form, the odometry inside the messages or from ODOM, the
PARAM laser offsets. Oracle: logs written here from the real Intel log's FLASER lines in the other forms
(ROBOTLASER1 with a laser offset, RAWLASER1 + ODOM + PARAM, a rear RLASER), each beam placed in the world by this
file's own formulas (laser pose ⊕ beam); the importer's telemetry ⊕ mount ⊕ scan must put it in the same place.
Then every ``.clf`` in the shared data and a written ROBOTLASER1 log import with ``--align`` (rc 0)."""

from __future__ import annotations

import bz2
import math

import numpy as np

from conftest import need_data
from aerotwin.field.importers import main as import_main
from aerotwin.field.importers import read_clf
from aerotwin.core.frames import pose_matrix

OFFSET = (0.12, -0.03, 0.05)  # laser on the robot: x forward, y left (m), yaw (rad)
N_SCANS = 200


def _flaser_lines(n: int) -> list[list[str]]:
    out = []
    with bz2.open(need_data("b_2d_laser_scans", "intel.clf.bz2"), "rt") as f:
        for line in f:
            if line.startswith("FLASER"):
                out.append(line.split())
                if len(out) == n:
                    break
    return out


def _compose(a, b):
    x, y, th = a
    c, s = math.cos(th), math.sin(th)
    return (x + c * b[0] - s * b[1], y + s * b[0] + c * b[1], th + b[2])


def _world(laser_pose, ranges, angles, max_range=40.0):
    """Beams → world points by hand: the laser's pose ⊕ (r cos a, r sin a)."""
    r = np.asarray(ranges, float)
    ok = (r > 0.05) & (r < max_range)
    x, y, th = laser_pose
    a = th + np.asarray(angles)[ok]
    return np.stack([x + r[ok] * np.cos(a), y + r[ok] * np.sin(a)], 1)


def _placed(tr) -> dict:
    """The importer's world points of each scan: telemetry at the scan's time ⊕ mount ⊕ points."""
    mount = pose_matrix(tr.mount_offset, tr.mount_rpy)
    out = {}
    for ts, pts in tr.scans:
        k = int(np.argmin(np.abs(tr.t - ts)))
        assert abs(tr.t[k] - ts) < 1e-9, "no telemetry sample at the scan's time"
        T = pose_matrix(tr.position[k], tr.attitude[k]) @ mount
        out[round(ts, 6)] = (np.asarray(pts, float) @ T[:3, :3].T + T[:3, 3])[:, :2]
    return out


def _write_logs(tmp_path):
    """From Intel's FLASER lines: (ROBOTLASER1 log, RAWLASER1 + ODOM + PARAM log, FLASER + RLASER log, oracle)."""
    lines = _flaser_lines(N_SCANS)
    robot, raw, rear = [], ["PARAM robot_frontlaser_offset %.9f nohost 0" % OFFSET[0],
                            "PARAM robot_frontlaser_side_offset %.9f nohost 0" % OFFSET[1],
                            "PARAM robot_frontlaser_angular_offset %.9f nohost 0" % OFFSET[2]], \
        ["PARAM robot_rearlaser_offset -0.2 nohost 0", "PARAM robot_rearlaser_angular_offset 3.14159265 nohost 0"]
    oracle, oracle_rear = {}, {}
    step = math.radians(1.0)
    for i, tok in enumerate(lines):
        n = int(tok[1])
        ranges = tok[2:2 + n]
        odom = tuple(float(v) for v in tok[5 + n:8 + n])
        t = float(tok[8 + n])
        lp = _compose(odom, OFFSET)
        angles = -math.pi / 2 + np.arange(n) * step
        oracle[round(t, 6)] = _world(lp, ranges, angles)
        robot.append(" ".join(["ROBOTLASER1", "0", f"{-math.pi / 2:.12f}", f"{math.pi:.12f}", f"{step:.12f}", "81.9",
                               "0.01", "0", str(n), *ranges, "0", *(f"{v:.9f}" for v in lp),
                               *(f"{v:.6f}" for v in odom), "0.0", "0.0", "0.5", "0.3", "0.0", f"{t:.6f}", "nohost",
                               "0.0"]))
        raw.append(f"ODOM {odom[0]:.6f} {odom[1]:.6f} {odom[2]:.6f} 0 0 0 {t:.6f} nohost 0")
        raw.append(" ".join(["RAWLASER1", "0", f"{-math.pi / 2:.12f}", f"{math.pi:.12f}", f"{step:.12f}", "81.9",
                             "0.01", "0", str(n), *ranges, "0", f"{t:.6f}", "nohost", "0.0"]))
        # the same ranges also as a rear laser 5 ms later (facing backwards, 0.2 m behind the centre)
        rear.append(" ".join(tok))
        rp = _compose(odom, (-0.2, 0.0, math.pi))
        tr_ = t + 0.005
        oracle_rear[round(tr_, 6)] = _world(rp, ranges, angles)
        rear.append(" ".join(["RLASER", str(n), *ranges, *(f"{v:.9f}" for v in rp), *(f"{v:.6f}" for v in odom),
                              f"{tr_:.6f}", "nohost", "0.0"]))
    paths = []
    for name, body in (("robotlaser1.clf", robot), ("rawlaser1.clf", raw), ("front_rear.clf", rear)):
        p = tmp_path / name
        p.write_text("# written from intel.clf.bz2 by tests/test_field_carmen.py\n" + "\n".join(body) + "\n")
        paths.append(p)
    return paths, oracle, oracle_rear


def _assert_same_points(placed: dict, oracle: dict, tol=1e-4):
    assert set(oracle) <= set(placed), f"{len(set(oracle) - set(placed))} scans missing"
    worst = max(float(np.abs(placed[t] - oracle[t]).max()) for t in oracle if len(oracle[t]))
    assert worst < tol, worst


def test_robotlaser1_rawlaser1_and_rear_laser_place_every_beam_where_the_laser_saw_it(tmp_path):
    (robot, raw, rear), oracle, oracle_rear = _write_logs(tmp_path)
    tr = read_clf(robot)
    assert len(tr.scans) == N_SCANS and "ROBOTLASER1" in tr.truth
    # the offset inside the messages (laser pose − robot pose) is the mount; the telemetry is the robot's pose
    assert np.allclose(tr.mount_offset[:2], OFFSET[:2], atol=1e-5) and abs(tr.mount_rpy[2] - OFFSET[2]) < 1e-5
    _assert_same_points(_placed(tr), oracle)

    tr = read_clf(raw)  # no pose in the message: ODOM for the robot, PARAM for the offset
    assert len(tr.scans) == N_SCANS and "RAWLASER1" in tr.truth
    assert np.allclose(tr.mount_offset[:2], OFFSET[:2]) and abs(tr.mount_rpy[2] - OFFSET[2]) < 1e-9
    _assert_same_points(_placed(tr), oracle)

    tr = read_clf(rear)  # two lasers: points in the robot's frame, each by its own offset
    assert len(tr.scans) == 2 * N_SCANS and np.allclose(tr.mount_offset, 0) and np.allclose(tr.mount_rpy, 0)
    placed = _placed(tr)
    front = {}  # the front laser is Intel's own FLASER line: at the robot's centre, 180 beams of 1°
    for tok in _flaser_lines(N_SCANS):
        n = int(tok[1])
        lp = tuple(float(v) for v in tok[2 + n:5 + n])
        front[round(float(tok[8 + n]), 6)] = _world(lp, tok[2:2 + n], -math.pi / 2 + np.arange(n) * math.pi / n)
    _assert_same_points(placed, front)
    _assert_same_points(placed, oracle_rear)


def test_a_line_that_does_not_parse_is_skipped_and_counted(tmp_path, caplog):
    (robot, _, _), oracle, _ = _write_logs(tmp_path)
    lines = robot.read_text().splitlines()
    lines[10] = lines[10][: len(lines[10]) // 2]  # cut mid-line (a log truncated while written)
    tok = lines[20].split()
    tok[2] = "a-bad-angle"  # a field that is not a number
    lines[20] = " ".join(tok)
    robot.write_text("\n".join(lines) + "\n")
    with caplog.at_level("ERROR", logger="aerotwin.field.carmen"):
        tr = read_clf(robot)
    assert len(tr.scans) == N_SCANS - 2
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "2 line(s)" in msgs[0] and "robotlaser1.clf" in msgs[0], msgs
    _assert_same_points(_placed(tr), {t: v for t, v in oracle.items() if t in _placed(tr)})


def test_every_shared_clf_and_a_written_robotlaser1_log_import_with_align(tmp_path, capsys):
    logs = sorted(need_data("b_2d_laser_scans").glob("*.clf*"))
    assert len(logs) >= 2, logs
    (robot, _, _), _, _ = _write_logs(tmp_path)
    for log in [*logs, robot]:
        out = tmp_path / (log.name + ".mcap")
        assert import_main(["clf", str(log), str(out), "--count", "400", "--align"]) == 0, log
        assert out.stat().st_size > 0
    text = capsys.readouterr().out
    assert text.count("alignment:") == len(logs) + 1 and "fell back" in text
