"""Field SLAM against the sim's ground truth, and the Intel log's sharpness.

Flies a 2D (``rplidar-a2``) and a 3D (``vlp16``) LiDAR preset twice round a block of a sim city
(the in-process simulator, ``aerotwin.sim.simulator.make_simulator``), once with the
``consumer-gps`` profile (GNSS fixes with metre-level white error, the AHRS attitude) and once with
``odometry-drift`` (no fix: dead reckoning whose heading random-walks), and places every scan with

* **raw**: the telemetry pose at the scan;
* **ours**: ``aerotwin.field.slam.FieldSlam`` scan by scan, as live (KISS-ICP odometry, loop
  closure, GTSAM pose graph with the GNSS prior); the trajectory is the estimate at the end;
* **KISS-ICP alone**: its ``KissICP`` pipeline (constant-velocity guess, no graph);
* **today's aligner**: ``bench/_align.py``'s ``align_track`` (Open3D ICP against the last 100 scans).

Score: the relative-pose metric of Kümmerle et al. 2009 — mean |translation| and |rotation| of
δ_est ⊖ δ_true over relations (i, j) — on two sets of relations from the sim's truth: every scan
with the one 1 s later, and revisits (true poses within 2 m, at least 20 m apart along the path).
Speed: scans per second of ``FieldSlam.add_scan`` (the sim's ray casting not counted); the
real-time factor is that over the LiDAR's 10 Hz.

    .venv/bin/python bench/field_slam.py [--laps 2] [--intel-scans 3000] [--skip-peer-aligner] [--jobs 2]
                                         [--sim-sessions rplidar-a2] [--no-mit]

The 2D flights run first and alone (their speed is the claim); the two 3D flights then run side by
side in ``--jobs`` processes (each flight's ours and KISS-ICP in one process, so their speeds compare).
The Intel sharpness uses the log's first ``--intel-scans`` scans (13631: the whole log); the whole MIT CSAIL log
is imported as ``aerotwin import clf --align`` does (its real-time factor and what the SLAM fell back on). The last
line is one JSON object; ``rel_trans_err_m`` / ``rel_rot_err_deg`` are the worst of the four flights,
``scans_per_s`` / ``realtime_factor`` those of the 2D preset (``realtime_factor_3d`` the VLP-16's),
``intel_merge_sharpness_cm`` / ``intel_raw_sharpness_cm`` the two-session merge (``aerotwin.field.sessions``: place
recognition over submaps, one joint graph) against the raw odometry (B's points' mean distance to A's surface where
they overlap; ``intel_prior_map_sharpness_cm`` the merge before it, B's SLAM registered onto A's map from the shared
frame), ``sim_merge_sharpness_cm`` / ``sim_raw_sharpness_cm`` / ``sim_merge_cross_err_m`` the same for two sim flights
over one city (one lap each, opposite ways; the worst of the two noise profiles, and the cross-session relations'
error against the sim's truth), ``fell_back_on`` each flight's fallback counters, ``wall_s`` the whole run.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from aerotwin.core.noise import OdometryDrift, profile  # noqa: E402
from aerotwin.field.slam import (FALLBACKS, FieldSlam, SlamParams, _transform, pose_matrix,  # noqa: E402
                                 relative_pose_error)

DATA = REPO.parent / "shared" / "data" / "b_2d_laser_scans" / "intel.clf.bz2"
LIDAR_HZ = 10.0
SIDE_STEPS = 100  # 40 m a side at 0.4 m a scan: the street round the central block of a 120 m city


def fly(lidar: str, noise: str, laps: int, seed: int, reverse: bool = False):
    """Scans, truth and telemetry priors of ``laps`` laps round the block at 4 m/s, a scan every 0.4 m
    (``reverse``: the other way round)."""
    from aerotwin.sim.simulator import make_simulator

    sim = make_simulator(city_seed=7, lidar=lidar, noise=noise, c_step=0.4, speed=4.0, seed=seed,
                         altitude_lock=True)
    prof = profile(noise)
    rng = np.random.default_rng(seed + 1)
    drift = OdometryDrift(prof, rng) if prof.drift_t or prof.drift_yaw else None
    frames = [sim.reset(seed=seed, start=np.array([-20.0, -20.0, 3.0]))]
    for _ in range(laps):
        for action in ((2, 0, 3, 1) if reverse else (0, 2, 1, 3)):  # +x, +y, -x, -y (reverse: +y, +x, -y, -x)
            for _ in range(SIDE_STEPS):
                frames.append(sim.step(action)[1])
    out = dict(t=[], points=[], truth=[], prior=[], velocity=[], fix=[])
    for f in frames:
        truth = pose_matrix(f.truth_pose[:3], f.truth_pose[3:])
        pos, att = f.measured_position.copy(), f.measured_attitude.copy()
        if f.telemetry is not None:  # roll and pitch: the AHRS samples since the last scan, averaged (as live_align)
            att[:2] = f.telemetry.attitude[:, :2].mean(axis=0)
        if drift is not None:
            pos, att[2] = drift.measure(f.truth_pose[:3], f.truth_pose[5])
        out["t"].append(f.t)
        out["points"].append(f.points)
        out["truth"].append(truth)
        out["prior"].append(pose_matrix(pos, att))
        # the mean of the samples since the last scan: their integral is the dead-reckoned motion
        out["velocity"].append(f.telemetry.velocity.mean(axis=0) if f.telemetry is not None else np.zeros(3))
        out["fix"].append(prof.fix)
    mount = pose_matrix(sim.lidar.mount_offset, sim.lidar.mount_rpy)
    sim.close()
    return out, mount, prof


def relations(truth: np.ndarray, rng: np.random.Generator, step: int = 10, max_revisits: int = 2000) -> dict:
    pos = truth[:, :3, 3]
    n = len(pos)
    seq = np.stack([np.arange(n - step), np.arange(step, n)], 1)
    travel = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    from scipy.spatial import cKDTree

    pairs = np.asarray(sorted(cKDTree(pos).query_pairs(2.0)), int).reshape(-1, 2)
    rev = pairs[np.abs(travel[pairs[:, 1]] - travel[pairs[:, 0]]) >= 20.0] if len(pairs) else pairs
    if len(rev) > max_revisits:
        rev = rev[rng.choice(len(rev), max_revisits, replace=False)]
    return {"sequential": seq, "revisit": rev}


def score(est: np.ndarray, truth: np.ndarray, rel: dict) -> dict:
    out = {}
    for name, pairs in rel.items():
        r = relative_pose_error(est, truth, pairs)
        out[name] = {"trans_m": r["trans_m"], "rot_deg": r["rot_deg"], "relations": r["relations"]}
    both = np.concatenate([rel["sequential"], rel["revisit"]])
    r = relative_pose_error(est, truth, both)
    out["all"] = {"trans_m": r["trans_m"], "rot_deg": r["rot_deg"], "relations": r["relations"]}
    return out


def run_ours(run, mount, prof, params: SlamParams):
    slam = FieldSlam(params)
    t0 = time.perf_counter()
    for t, pts, prior, vel, fix in zip(run["t"], run["points"], run["prior"], run["velocity"], run["fix"]):
        slam.add_scan(t, pts, prior, vel, fix, mount)
    _, poses = slam.trajectory()
    return poses, time.perf_counter() - t0, dict(slam.counters)


def run_kiss(run, mount, voxel: float, max_range: float):
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.mapping.voxel_size = voxel
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = max_range, 0.1, False
    odom = KissICP(cfg)
    poses = []
    t0 = time.perf_counter()
    for pts in run["points"]:
        body = _transform(pts, mount)
        odom.register_frame(body, np.zeros(len(body)))
        poses.append(odom.last_pose.copy())
    return np.stack(poses), time.perf_counter() - t0


def as_track(run, mount):
    """A flight as a recorded :class:`~aerotwin.field.importers.Track` (a telemetry sample at each scan)."""
    from aerotwin.field.importers import Track
    from aerotwin.core.frames import rpy_from_rotation

    P = np.stack(run["prior"])
    t = np.asarray(run["t"])
    att = rpy_from_rotation(P[:, :3, :3])
    att[:, 2] = np.unwrap(att[:, 2])
    return Track((0.0, 0.0, 0.0), t, P[:, :3, 3].copy(), att, np.stack(run["velocity"]),
                 np.asarray(run["fix"]), list(zip(t.tolist(), run["points"])), mount[:3, 3].copy(),
                 rpy_from_rotation(mount[:3, :3]))


def run_today(run, mount):
    from _align import align_track

    tr = as_track(run, mount)
    t0 = time.perf_counter()
    out, _ = align_track(tr)
    dt = time.perf_counter() - t0
    poses = np.stack([pose_matrix(p, a) for p, a in zip(out.position, out.attitude)])
    return poses, dt


def intel(n_scans: int) -> dict:
    from _align import sharpness
    from aerotwin.field.importers import read_clf
    from aerotwin.field.slam import slam_track

    tr = read_clf(DATA, count=n_scans)
    mount = pose_matrix(tr.mount_offset, tr.mount_rpy)
    raw = []
    for ts, p in tr.scans:
        k = int(np.searchsorted(tr.t, ts))
        raw.append(_transform(p, pose_matrix(tr.position[k], tr.attitude[k]) @ mount))
    t0 = time.perf_counter()
    _, rep = slam_track(tr, SlamParams(positions_are_gnss=False))
    t_ours = time.perf_counter() - t0
    ours = [_transform(tr.scans[j][1], T @ mount) for j, T in zip(rep["scan_index"], rep["poses"])]
    run = {"points": [p for _, p in tr.scans]}
    kposes, t_kiss = run_kiss(run, mount, 0.1, 40.0)
    kiss = [_transform(p, T) for (_, p), T in zip(tr.scans, kposes)]
    s = {name: sharpness(w) for name, w in (("raw", raw), ("ours", ours), ("kiss_icp", kiss))}
    return {"scans": len(tr.scans), "seconds_of_log": float(tr.t[-1] - tr.t[0]),
            "sharpness_m": {k: v["mean_m"] for k, v in s.items()}, "counters": rep["counters"],
            "scans_per_s": len(tr.scans) / t_ours, "kiss_icp_scans_per_s": len(tr.scans) / t_kiss,
            "realtime_factor": (len(tr.scans) / t_ours) / (len(tr.scans) / float(tr.t[-1] - tr.t[0]))}


def mit() -> dict:
    """The whole MIT CSAIL log through ``slam_track`` (as ``aerotwin import clf --align``): speed and fallbacks."""
    from aerotwin.field.importers import fallback_summary, read_clf
    from aerotwin.field.slam import slam_track

    tr = read_clf(DATA.parent / "mit-csail.clf.bz2")
    t0 = time.perf_counter()
    _, rep = slam_track(tr, SlamParams(positions_are_gnss=False))
    dt = time.perf_counter() - t0
    span = float(tr.t[-1] - tr.t[0])
    return {"scans": len(tr.scans), "seconds_of_log": span, "scans_per_s": len(tr.scans) / dt,
            "realtime_factor": span / dt, "loops": rep["counters"]["loops_closed"],
            "fell_back_on": fallback_summary(rep["counters"])}


def _world(track, mount=None):
    """Every scan of a track placed by its telemetry at the scan (with ``mount``, sensor → body)."""
    out = []
    for ts, p in track.scans:
        k = int(np.clip(np.searchsorted(track.t, ts), 0, len(track.t) - 1))
        T = pose_matrix(track.position[k], track.attitude[k])
        out.append(_transform(p, T if mount is None else T @ mount))
    return np.concatenate(out)


def sessions(n_scans: int, with_today: bool) -> dict:
    """The Fig. 14 merge on the Intel log: its first ``n_scans`` as two sessions (halves); how well
    B's map agrees with A's where they overlap (mean distance of B's points to A's local surface).
    ``raw``: each half by its own odometry; ``ours``: ``merge_sessions`` (place recognition over submaps, one
    joint graph); ``prior_map``: ``slam_sessions`` (B's SLAM registers onto A's map from the shared frame, the
    merge before place recognition); ``today_aligner``: Open3D ICP onto A's map."""
    from _align import align_sessions, overlap_agreement
    from aerotwin.field.importers import read_clf, split_track
    from aerotwin.field.sessions import merge_sessions
    from aerotwin.field.slam import slam_sessions

    tr = read_clf(DATA, count=n_scans)
    halves = split_track(tr, tr.t[0] + (tr.t[-1] - tr.t[0]) / 2)
    res = {"raw": overlap_agreement(_world(halves[0]), _world(halves[1]))["mean_m"]}
    t0 = time.perf_counter()
    ours, reps = merge_sessions(halves, SlamParams(positions_are_gnss=False), carry_correction=True)
    res["ours_s"] = time.perf_counter() - t0
    res["ours"] = overlap_agreement(_world(ours[0]), _world(ours[1]))["mean_m"]
    res["ours_matches"] = reps[1]["merge"]["matches_kept"]
    prior, _ = slam_sessions(halves, SlamParams(positions_are_gnss=False), carry_correction=True)
    res["prior_map"] = overlap_agreement(_world(prior[0]), _world(prior[1]))["mean_m"]
    if with_today:
        today, _ = align_sessions(halves, carry_correction=True)
        res["today_aligner"] = overlap_agreement(_world(today[0]), _world(today[1]))["mean_m"]
    return res


def sim_sessions(lidar: str, noise: str, laps: int, seed: int) -> dict:
    """Two flights over one city (the second the other way round, its own noise draws): B's map against A's
    where they overlap (as :func:`sessions`), raw / ``merge_sessions`` / each session's own SLAM alone, and the
    cross-session relations' error (Kümmerle et al. 2009: pairs of one scan of A and one of B whose true poses lie
    within 2 m) of the same three."""
    logging.basicConfig(level=logging.ERROR)
    from scipy.spatial import cKDTree

    from _align import overlap_agreement
    from aerotwin.field.sessions import merge_sessions
    from aerotwin.field.slam import slam_track

    runs = [fly(lidar, noise, laps, seed, reverse=False), fly(lidar, noise, laps, seed + 100, reverse=True)]
    prof = runs[0][2]
    params = SlamParams(positions_are_gnss=prof.fix > 0, max_range=40.0 if lidar == "rplidar-a2" else 60.0)
    tracks = [as_track(r, m) for r, m, _ in runs]
    mount = runs[0][1]
    truth = [np.stack(r["truth"]) for r, _, _ in runs]
    pa, pb = truth[0][:, :3, 3], truth[1][:, :3, 3]
    pairs = [(i, j) for i, js in enumerate(cKDTree(pb).query_ball_point(pa, 2.0)) for j in js]
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    pairs = pairs[np.random.default_rng(seed).choice(len(pairs), min(len(pairs), 2000), replace=False)]
    both_truth = np.concatenate(truth)
    cross = np.stack([pairs[:, 0], pairs[:, 1] + len(truth[0])], 1)

    def scored(trs):
        poses = [np.stack([pose_matrix(q, a) for q, a in zip(t.position, t.attitude)]) for t in trs]
        err = relative_pose_error(np.concatenate(poses), both_truth, cross)
        return {"overlap_m": overlap_agreement(_world(trs[0], mount), _world(trs[1], mount))["mean_m"],
                "cross_trans_m": err["trans_m"], "cross_rot_deg": err["rot_deg"]}

    res = {"raw": scored(tracks), "relations": int(len(cross))}
    t0 = time.perf_counter()
    merged, reps = merge_sessions(tracks, params)
    res["ours_s"] = time.perf_counter() - t0
    res["ours"] = scored(merged)
    res["ours_matches"] = reps[1]["merge"]["matches_kept"]
    res["alone"] = scored([slam_track(t, params)[0] for t in tracks])
    return res


def flight(lidar: str, noise: str, laps: int, seed: int, with_today: bool) -> dict:
    """One flight: fly, then place its scans by raw, ours, KISS-ICP alone (and today's aligner)."""
    logging.basicConfig(level=logging.ERROR)
    run, mount, prof = fly(lidar, noise, laps, seed)
    truth = np.stack(run["truth"])
    rel = relations(truth, np.random.default_rng([seed, len(noise), len(lidar)]))
    params = SlamParams(positions_are_gnss=prof.fix > 0, max_range=40.0 if lidar == "rplidar-a2" else 60.0)
    ours, t_ours, counters = run_ours(run, mount, prof, params)
    voxel = 0.1 if lidar == "rplidar-a2" else 0.6
    kiss, t_kiss = run_kiss(run, mount, voxel, params.max_range)
    res = {"scans": len(truth), "points_per_scan": float(np.mean([len(p) for p in run["points"]])),
           "raw": score(np.stack(run["prior"]), truth, rel), "ours": score(ours, truth, rel),
           "kiss_icp": score(kiss, truth, rel), "counters": counters,
           "scans_per_s": len(truth) / t_ours, "kiss_icp_scans_per_s": len(truth) / t_kiss}
    if with_today and lidar == "rplidar-a2":  # Open3D ICP on 3D sweeps: minutes per run
        today, t_today = run_today(run, mount)
        res["today_aligner"] = score(today, truth, rel)
        res["today_aligner_scans_per_s"] = len(truth) / t_today
    return res


def _report(lidar: str, noise: str, res: dict) -> None:
    line = "  ".join(f"{k} {res[k]['all']['trans_m']:.3f} m {res[k]['all']['rot_deg']:.2f}°"
                     for k in ("raw", "ours", "kiss_icp", "today_aligner") if k in res)
    print(f"{lidar:11s} {noise:15s} {res['scans']} scans: {line}; ours {res['scans_per_s']:.1f} scans/s, "
          f"KISS-ICP {res['kiss_icp_scans_per_s']:.1f} (loops {res['counters']['loops_closed']})", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--intel-scans", type=int, default=3000,
                    help="the Intel log's first N scans for the sharpness (13631: the whole log); 0: skip")
    ap.add_argument("--skip-peer-aligner", action="store_true", help="leave out today's Open3D aligner (slow)")
    ap.add_argument("--presets", default="rplidar-a2,vlp16")
    ap.add_argument("--session-scans", type=int, default=3000, help="Intel scans split into two sessions; 0: skip")
    ap.add_argument("--sessions-peer", action="store_true",
                    help="also merge the two Intel sessions with today's Open3D aligner (~4 min for 3000 scans)")
    ap.add_argument("--sim-sessions", default="rplidar-a2",
                    help="two sim flights (one lap each, opposite ways) of this preset merged, per noise profile; "
                         "empty: skip")
    ap.add_argument("--no-mit", dest="mit", action="store_false", help="skip the whole MIT CSAIL log's import")
    ap.add_argument("--jobs", type=int, default=2,
                    help="3D flights run side by side in this many processes (the 2D flights, whose speed is "
                         "the claim, run alone first)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    wall0 = time.perf_counter()
    todo = [(lidar, noise) for lidar in args.presets.split(",") if lidar for noise in ("consumer-gps", "odometry-drift")]
    runs = {}
    for lidar, noise in [x for x in todo if x[0] == "rplidar-a2"]:
        runs[f"{lidar}/{noise}"] = res = flight(lidar, noise, args.laps, args.seed, not args.skip_peer_aligner)
        _report(lidar, noise, res)
    rest = [x for x in todo if x[0] != "rplidar-a2"]
    if rest:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing as mp

        with ProcessPoolExecutor(max(1, args.jobs), mp_context=mp.get_context("spawn")) as pool:
            futs = {x: pool.submit(flight, *x, args.laps, args.seed, False) for x in rest}
            for (lidar, noise), fut in futs.items():
                runs[f"{lidar}/{noise}"] = res = fut.result()
                _report(lidar, noise, res)
    out = {"runs": runs}
    if args.intel_scans:
        out["intel"] = intel(args.intel_scans)
        s = out["intel"]["sharpness_m"]
        print(f"Intel log, first {out['intel']['scans']} scans: sharpness raw {s['raw'] * 100:.2f} cm, ours "
              f"{s['ours'] * 100:.2f} cm, KISS-ICP {s['kiss_icp'] * 100:.2f} cm; ours "
              f"{out['intel']['scans_per_s']:.0f} scans/s", flush=True)
    if args.mit:
        out["mit"] = mit()
        print(f"MIT CSAIL log, {out['mit']['scans']} scans: {out['mit']['realtime_factor']:.1f}x real time, "
              f"{out['mit']['loops']} loops; fell back on: {out['mit']['fell_back_on']}", flush=True)
    if args.session_scans:
        out["sessions"] = sessions(args.session_scans, args.sessions_peer)
        print("Intel log as two sessions, B onto A, overlap disagreement: " +
              ", ".join(f"{k} {v * 100:.2f} cm" for k, v in out["sessions"].items() if k in
                        ("raw", "ours", "prior_map", "today_aligner")) +
              f" ({out['sessions']['ours_matches']} place matches, {out['sessions']['ours_s']:.1f} s)", flush=True)
    if args.sim_sessions:
        out["sim_sessions"] = {}
        for noise in ("consumer-gps", "odometry-drift"):
            out["sim_sessions"][noise] = r = sim_sessions(args.sim_sessions, noise, 1, args.seed)
            print(f"{args.sim_sessions} {noise}: two flights, B onto A, overlap disagreement raw "
                  f"{r['raw']['overlap_m'] * 100:.2f} cm, alone {r['alone']['overlap_m'] * 100:.2f} cm, ours "
                  f"{r['ours']['overlap_m'] * 100:.2f} cm ({r['ours_matches']} place matches); cross-session error "
                  f"raw {r['raw']['cross_trans_m']:.3f} m, alone {r['alone']['cross_trans_m']:.3f} m, ours "
                  f"{r['ours']['cross_trans_m']:.3f} m", flush=True)
    two_d = [r for k, r in runs.items() if k.startswith("rplidar")]
    sps = min(r["scans_per_s"] for r in two_d) if two_d else float("nan")
    summary = {
        "rel_trans_err_m": max((r["ours"]["all"]["trans_m"] for r in runs.values()), default=None),
        "rel_rot_err_deg": max((r["ours"]["all"]["rot_deg"] for r in runs.values()), default=None),
        "raw_rel_trans_err_m": max((r["raw"]["all"]["trans_m"] for r in runs.values()), default=None),
        "kiss_icp_rel_trans_err_m": max((r["kiss_icp"]["all"]["trans_m"] for r in runs.values()), default=None),
        "today_aligner_rel_trans_err_m": max((r["today_aligner"]["all"]["trans_m"] for r in runs.values()
                                              if "today_aligner" in r), default=None),
        "scans_per_s": sps, "realtime_factor": sps / LIDAR_HZ,
        "per_run": {k: {"ours_m": r["ours"]["all"]["trans_m"], "ours_deg": r["ours"]["all"]["rot_deg"],
                        "raw_m": r["raw"]["all"]["trans_m"], "kiss_icp_m": r["kiss_icp"]["all"]["trans_m"],
                        "today_aligner_m": r.get("today_aligner", {}).get("all", {}).get("trans_m"),
                        "ours_revisit_m": r["ours"]["revisit"]["trans_m"],
                        "kiss_icp_revisit_m": r["kiss_icp"]["revisit"]["trans_m"],
                        "scans_per_s": r["scans_per_s"], "loops": r["counters"]["loops_closed"]}
                    for k, r in runs.items()},
    }
    three_d = [r for k, r in runs.items() if not k.startswith("rplidar")]
    if three_d:
        summary["realtime_factor_3d"] = min(r["scans_per_s"] for r in three_d) / LIDAR_HZ
    summary["fell_back_on"] = {k: {c: v for c, v in r["counters"].items() if c in FALLBACKS and v}
                               for k, r in runs.items()}
    if "mit" in out:
        summary["mit_realtime_factor"] = out["mit"]["realtime_factor"]
        summary["mit_fell_back_on"] = out["mit"]["fell_back_on"]
    if "sessions" in out:
        summary["sessions_overlap_m"] = out["sessions"]
        # the Fig. 14 merge on the Intel halves: B's points' mean distance to A's surface where they overlap
        summary["intel_raw_sharpness_cm"] = out["sessions"]["raw"] * 100
        summary["intel_merge_sharpness_cm"] = out["sessions"]["ours"] * 100
        summary["intel_prior_map_sharpness_cm"] = out["sessions"]["prior_map"] * 100
    if "sim_sessions" in out:
        ss = out["sim_sessions"].values()
        summary["sim_merge_sharpness_cm"] = max(r["ours"]["overlap_m"] for r in ss) * 100
        summary["sim_raw_sharpness_cm"] = min(r["raw"]["overlap_m"] for r in ss) * 100
        summary["sim_merge_cross_err_m"] = max(r["ours"]["cross_trans_m"] for r in ss)
        summary["sim_sessions"] = {k: {"raw_cm": r["raw"]["overlap_m"] * 100, "alone_cm": r["alone"]["overlap_m"] * 100,
                                       "ours_cm": r["ours"]["overlap_m"] * 100,
                                       "raw_cross_m": r["raw"]["cross_trans_m"],
                                       "alone_cross_m": r["alone"]["cross_trans_m"],
                                       "ours_cross_m": r["ours"]["cross_trans_m"], "matches": r["ours_matches"]}
                                   for k, r in out["sim_sessions"].items()}
    if "intel" in out:
        summary["intel_scans"] = out["intel"]["scans"]
        summary["intel_sharpness_m"] = out["intel"]["sharpness_m"]
        summary["intel_scans_per_s"] = out["intel"]["scans_per_s"]
        summary["intel_realtime_factor"] = out["intel"]["realtime_factor"]
    summary["jobs_3d"] = args.jobs
    summary["wall_s"] = time.perf_counter() - wall0
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
