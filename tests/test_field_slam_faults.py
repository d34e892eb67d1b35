"""The field SLAM never crashes (issue 28 item 1): faults injected into a real log — the Intel Research Lab's CARMEN
log — and the SLAM keeps mapping, counts what it fell back on, and keeps the map's error within 2× the clean run's.

The oracle of the map's error is not the SLAM's own output: the sharpness of bench/_align.py (the mean distance
of each scan, placed by the final poses, to the map of the scans before it — code that shares nothing with the
SLAM) against the clean run's; and, for a forced wrong loop, the wrong relative pose itself (the final map must
not obey it). The live alignment (``aerotwin field --align``'s hook) goes through the same faults and keeps
publishing every scan with telemetry in order.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import need_data
from aerotwin.core.frames import inverse_pose as inv
from aerotwin.core.frames import pose_matrix
from aerotwin.core.frames import transform_points as _transform
from aerotwin.field.importers import read_clf
from aerotwin.field.slam import FieldSlam, SlamParams, slam_track

import support.bench_align  # noqa: F401,E402  (bench/_align.py as _align, bench/ kept off sys.path)

from _align import sharpness  # noqa: E402

N_SCANS = 900  # the log's first 3 minutes (≈ 60 m of corridors)
PARAMS = SlamParams(positions_are_gnss=False)


@pytest.fixture(scope="module")
def intel():
    return read_clf(need_data("b_2d_laser_scans", "intel.clf.bz2"), count=N_SCANS)


def _map_error(track, rep) -> float:
    scans = [track.scans[j] for j in rep["scan_index"]]
    mount = pose_matrix(track.mount_offset, track.mount_rpy)
    return sharpness([_transform(p, T @ mount) for (_, p), T in zip(scans, rep["poses"])])["mean_m"]


@pytest.fixture(scope="module")
def clean(intel):
    _, rep = slam_track(intel, PARAMS)
    return _map_error(intel, rep)


def _drive(slam: FieldSlam, track, at=None):
    """slam_track's loop, scan by scan; ``at(j, slam)`` after scan j (to force a fault into the graph)."""
    mount = pose_matrix(track.mount_offset, track.mount_rpy)
    kept = []
    for j, (ts, pts) in enumerate(track.scans):
        k = int(np.argmin(np.abs(track.t - ts)))
        r = slam.add_scan(ts, pts, pose_matrix(track.position[k], track.attitude[k]), None, 1, mount,
                          prior_age=abs(track.t[k] - ts))
        if r.status not in ("stale", "failed"):
            kept.append(j)
        if at is not None:
            at(j, slam)
    _, poses = slam.trajectory()
    return {"poses": poses, "scan_index": np.asarray(kept), "counters": slam.counters}


def test_scans_dropped_for_30_s(intel, clean):
    t0 = intel.t[0]
    gap = [s for s in intel.scans if not (t0 + 60 <= s[0] < t0 + 90)]
    assert len(intel.scans) - len(gap) > 100  # the log's ~5 Hz: 150 scans gone
    tr = replace(intel, scans=gap)
    _, rep = slam_track(tr, PARAMS)
    assert len(rep["t"]) == len(gap)
    err = _map_error(tr, rep)
    assert err <= 2 * clean, (err, clean)


def test_a_long_gap_in_the_odometry(intel, clean):
    """30 s without telemetry while the laser goes on: the scans are guessed by constant velocity (stale telemetry
    is no motion prior) and registered; the gap is counted."""
    t0 = intel.t[0]
    keep = ~((intel.t >= t0 + 60) & (intel.t < t0 + 90))
    tr = replace(intel, t=intel.t[keep], position=intel.position[keep], attitude=intel.attitude[keep],
                 velocity=intel.velocity[keep], fix=intel.fix[keep])
    _, rep = slam_track(tr, PARAMS)
    assert rep["counters"]["telemetry_gaps"] >= 1, rep["counters"]
    err = _map_error(tr, rep)
    assert err <= 2 * clean, (err, clean)


def test_a_wrong_loop_closure_forced(intel, clean):
    """Three false loop closures, each claiming two keyframes ≥ 10 m apart along the path are 3.6 m and 20° from
    where the graph has them (what a corridor's slide past a passing match makes), pushed in by the path a
    verified match takes (FieldSlam.add_loop). The graph must not obey them, and the map keeps its sharpness."""
    forced = []

    def at(j, slam):
        if j in (N_SCANS // 2, 2 * N_SCANS // 3, 5 * N_SCANS // 6):
            k = len(slam.kf_est) - 1
            trav = np.asarray(slam.kf_travel)
            i = int(np.nonzero(trav <= trav[k] - 10.0)[0][-1])
            wrong = inv(slam.kf_est[i]) @ slam.kf_est[k] @ pose_matrix([3.0, 2.0, 0.0], [0.0, 0.0, np.radians(20)])
            slam.add_loop(i, k, wrong)
            forced.append((i, k, wrong))

    slam = FieldSlam(PARAMS)
    rep = _drive(slam, intel, at)
    assert len(forced) == 3
    slam.trajectory()
    for i, k, wrong in forced:  # the final graph's relative pose is still far from the false claim
        miss = inv(wrong) @ inv(slam.kf_est[i]) @ slam.kf_est[k]
        assert np.linalg.norm(miss[:2, 3]) > 2.0, (i, k, miss[:2, 3])
    assert rep["counters"]["loops_reverted"] >= 1, rep["counters"]
    err = _map_error(intel, rep)
    assert err <= 2 * clean, (err, clean)


def test_an_under_constrained_stretch(intel, clean):
    """20 s where the laser sees one wall only (the beams of its right-hand 30°): each scan fixes nothing along
    that wall; the SLAM holds the odometry's position there (``degenerate_scans``)."""
    t0 = intel.t[0]

    def one_wall(pts):
        a = np.arctan2(pts[:, 1], pts[:, 0])
        return pts[a < np.radians(-60)]

    scans = [(t, one_wall(p) if t0 + 100 <= t < t0 + 120 else p) for t, p in intel.scans]
    tr = replace(intel, scans=scans)
    _, rep = slam_track(tr, PARAMS)
    assert rep["counters"]["degenerate_scans"] + rep["counters"]["no_returns"] + rep["counters"]["icp_refused"] > 0
    err = _map_error(tr, rep)
    assert err <= 2 * clean, (err, clean)


class _Unobservable(FieldSlam):
    """A keyframe about which its factors say nothing in yaw (σ = ∞: zero information, as a stretch the sensors
    cannot observe leaves it): iSAM2 raises GTSAM's IndeterminateLinearSystemException on it."""

    BLIND_KF = 40

    def _noise(self, sigma_t, sigma_r_deg, robust=False, scan_plane_only=False):
        n = super()._noise(sigma_t, sigma_r_deg, robust, scan_plane_only)
        if len(self.kf_odom) == self.BLIND_KF and not robust:
            s = np.array(n.sigmas(), float)
            s[2] = np.inf
            return self._gtsam.noiseModel.Diagonal.Sigmas(s)
        return n

    def _add_keyframe(self, odom, prior, fix):
        if len(self.kf_odom) == self.BLIND_KF:  # its telemetry motion and planar priors say nothing in yaw either
            self._motion_ok = False
        return super()._add_keyframe(odom, prior, fix)


def test_an_indeterminate_graph_falls_back_and_keeps_mapping(intel, clean, caplog):
    slam = _Unobservable(PARAMS)
    with caplog.at_level("WARNING", logger="aerotwin.field.slam"):
        rep = _drive(slam, intel)
    c = rep["counters"]
    assert c["graph_rebuilds"] >= 1 and c["gauge_priors"] >= 1, c
    assert any("Indeterminate" in r.getMessage() and "keyframe 40" in r.getMessage() for r in caplog.records)
    assert len(rep["poses"]) == N_SCANS and np.isfinite(rep["poses"]).all()
    err = _map_error(intel, rep)
    assert err <= 2 * clean, (err, clean)
    # a closure whose measurement is not finite (a match gone wrong) is refused before it reaches the solver
    nan = np.eye(4)
    nan[0, 3] = np.nan
    assert not slam.add_loop(0, len(slam.kf_est) - 1, nan) and slam.counters["factors_rejected"] >= 1


def test_duplicated_and_out_of_order_stamps(intel, clean):
    scans = list(intel.scans)
    dups = list(range(50, len(scans), 40))
    swaps = list(range(75, len(scans) - 1, 60))
    for j in swaps:
        scans[j], scans[j + 1] = scans[j + 1], scans[j]
    for j in reversed(dups):
        scans.insert(j + 1, (scans[j][0], scans[j][1].copy()))
    tr = replace(intel, scans=scans)
    _, rep = slam_track(tr, PARAMS)
    c = rep["counters"]
    assert c["scans_duplicated"] >= len(dups) and c["scans_out_of_order"] >= len(swaps), c
    assert np.all(np.diff(rep["t"]) > 0)
    err = _map_error(tr, rep)
    assert err <= 2 * clean, (err, clean)


def test_live_alignment_keeps_publishing_through_the_faults(intel):
    """``aerotwin field --align``'s hook fed the log as the field node feeds it (telemetry blocks, then the scan),
    with the faults: a 10 s telemetry gap, duplicated and out-of-order scans, a scan of three returns. Every scan
    is passed on; telemetry leaves in time order, finite."""
    from aerotwin.bus_schema import Scan, Telemetry
    from aerotwin.field.live_align import LiveAlignment

    out = []
    live = LiveAlignment(PARAMS, out.append, out.append, out.append)
    scans = intel.scans[:400]
    t0 = intel.t[0]
    fed = 0
    last_tel = -np.inf
    for j, (ts, pts) in enumerate(scans):
        if not (t0 + 30 <= ts < t0 + 40):  # the telemetry gap
            m = (intel.t > last_tel) & (intel.t <= ts)
            if m.any():
                live.telemetry_port.put(Telemetry(t=float(intel.t[m][-1]), seq=j, times=intel.t[m],
                                                  position=intel.position[m], attitude=intel.attitude[m],
                                                  velocity=intel.velocity[m], fix=1, geo_zero=intel.geo_zero).encode())
                last_tel = float(intel.t[m][-1])
        if j == 200:
            pts = pts[:3]  # a scan with three returns
        sends = [ts]
        if j % 50 == 10:
            sends.append(ts)  # duplicated
        if j % 70 == 20 and j > 0:
            sends.append(scans[j - 1][0])  # an older scan, late
        for s in sends:
            live.scan_port.put(Scan(t=float(s), seq=fed, points=pts, step=fed).encode())
            fed += 1
    live.close()
    got = [m for m in out if isinstance(m, Scan)]
    tel = [m for m in out if isinstance(m, Telemetry)]
    assert len(got) == fed
    times = np.concatenate([m.times for m in tel])
    assert np.all(np.diff(times) > 0) and np.isfinite(np.concatenate([m.position for m in tel])).all()
    c = live.slam.counters
    assert c["scans_duplicated"] >= 7 and c["scans_out_of_order"] >= 5 and c["telemetry_gaps"] >= 1, c
    assert live.counters["scans_not_aligned"] == c["scans_duplicated"] + c["scans_out_of_order"]
    # after the gap the telemetry at the scans is the SLAM's again: the samples at scan times are finite poses
    sent = {round(float(t), 6) for m in tel for t in m.times}
    assert sum(round(s[0], 6) in sent for s in scans if s[0] > t0 + 45) > 0.9 * sum(s[0] > t0 + 45 for s in scans)
