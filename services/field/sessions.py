"""Sessions that merge: place recognition over submaps and one pose graph of every session (the paper's Fig. 14).

Each session is first mapped on its own (:func:`aerotwin.field.slam.run_track`, its own GTSAM symbol letter). Then:

* **Submaps**: every ``submap_every_kf``-th keyframe, the points of the keyframes around it (±``submap_half_kfs``,
  as a loop's submap) in the keyframe's *level* frame (its x, y, yaw; a 3D scan's roll and pitch are the AHRS's,
  gravity-referenced, so two sessions' level frames differ by x, y, z and yaw alone).
* **Descriptor** (Scan Context, Kim & Kim 2018): a polar grid of ``rings`` × ``sectors`` cells out to ``radius``
  around the keyframe; a cell holds 1 where a planar scan has a point (occupancy) and the height of its highest
  point above the submap's lowest for 3D. Its *ring key* (each ring's mean over the sectors) does not change with
  the heading: candidates are the ``candidates`` nearest ring keys of the other session (a k-d tree), ranked by
  the Scan Context distance (mean cosine distance of the non-empty columns) at the best column shift, which is
  also the yaw between the two frames. No position is used: two sessions need not share a geographic zero.
* **Verification**: the two submaps are registered (KISS-ICP, coarse to fine on a map pyramid, as a loop) from
  that yaw with the frames' origins together; a match is kept when at least ``min_inlier_fraction`` of the
  smaller submap lies within the SLAM's inlier distance of the other and the registration moved the origins
  less than ``max_offset_m`` apart (a revisit within that of a keyframe centre).
* **Consensus**: each verified match (a, b, T) says where session B's frame lies in A's: H = X_a · T · X_b⁻¹.
  The largest set of matches whose H agree within ``consensus_t`` / ``consensus_r_deg`` (a session's own drift
  is decimetres) is kept; the rest are counted (``matches_inconsistent``). Without ``min_matches`` in it, B is
  left where its own SLAM put it (``merged`` False).
* **Joint graph**: every session's own factors (the first session's anchor; a later session's anchor replaced by
  a loose prior at H · X_0 unless its positions are GNSS, whose fixes already place it in the shared frame; its
  priors moved by H), the kept matches as between-factors X_a⁻¹ X_b = T behind a Cauchy kernel (σ
  ``sigma_t`` / ``sigma_r_deg``), solved in batch by Levenberg–Marquardt; a match whose factor is still past
  ``max_match_error`` (½ whitened², Cauchy-weighted) after it is taken out and the graph solved again. Then the
  verified matches outside the consensus that the solved graph agrees with (``grow_t`` / ``grow_r_deg``) join it and
  it is solved again (``grow_rounds``): a long session bends more than one rigid transform allows.

Numpy in, numpy out; no bus.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from aerotwin.core.frames import inverse_pose as inv
from aerotwin.core.frames import orthonormal_pose as _ortho
from aerotwin.core.frames import pose_matrix, rotation_angle, rpy_from_rotation
from aerotwin.core.frames import transform_points as _transform

from .slam import FieldSlam, SlamParams, _planar, corrected_track, run_track, voxel_filter

log = logging.getLogger(__name__)

KEY_CHARS = "xyzuvwabcdefghijklmnopqrst"
"""The GTSAM symbol letter of session i's keyframes."""


@dataclass
class MergeParams:
    """Every default of the session merge, with its reason."""

    submap_every_kf: int = 2
    """a submap (and descriptor) at every n-th keyframe: keyframes lie 0.5 m apart, so some centre of the other
    session lies within ~0.5 m of a revisit."""
    submap_half_kfs: int = 12
    """keyframes either side that make a submap (the loop closure's ``loop_submap_kfs``)."""
    radius: float | None = None
    """the descriptor's reach, m; None: 12 m for planar scans (rooms and corridors), 0.75 × max_range for 3D."""
    rings: int = 20
    sectors: int = 60
    """6° per sector: the yaw guess is within 3° of the truth, inside what the registration corrects."""
    candidates: int = 8
    """nearest ring keys looked at per submap of the later session."""
    verify_per_submap: int = 2
    """of those, the best by Scan Context distance are registered."""
    max_descriptor_distance: float = 0.5
    """candidates farther than this in Scan Context distance (0 same, 1 unrelated) are not registered."""
    min_inlier_fraction: float = 0.5
    """of the smaller submap within the inlier distance of the other (the larger submap may reach into rooms the
    other session never saw)."""
    max_offset_m: float = 3.0
    consensus_t: float = 1.5
    consensus_r_deg: float = 8.0
    min_matches: int = 3
    grow_t: float = 1.0
    grow_r_deg: float = 5.0
    """a verified match outside the consensus joins once the joint graph, solved, agrees with it within these (the
    consensus holds a session rigid; a long session bends by more than ``consensus_t`` from end to end)."""
    grow_rounds: int = 2
    sigma_t: float = 0.05
    sigma_r_deg: float = 1.0
    anchor_sigma_t: float = 100.0
    """σ of a later session's loose anchor (the matches place it), m; 30° of yaw."""
    max_match_error: float = 25.0


@dataclass
class Submap:
    session: int
    kf: int
    points: np.ndarray  # in the keyframe's level frame
    level: np.ndarray  # the level frame (world) at the time it was built
    desc: np.ndarray  # (rings, sectors)
    key: np.ndarray  # (rings,)


def _level(slam: FieldSlam, k: int) -> np.ndarray:
    X = slam.kf_est[k]
    return X if slam._planar else _planar(X, X[2, 3])


def submaps(slam: FieldSlam, session: int, p: MergeParams) -> list[Submap]:
    """A session's submaps with their descriptors (module doc)."""
    slam._flush_points()
    radius = p.radius if p.radius is not None else (12.0 if slam._planar else 0.75 * slam.p.max_range)
    n = len(slam.kf_est)
    out = []
    for c in range(0, n, max(1, p.submap_every_kf)):
        L = _level(slam, c)
        Li = inv(L)
        parts = [_transform(slam.kf_points[j], Li @ slam.kf_est[j])
                 for j in range(max(0, c - p.submap_half_kfs), min(n, c + p.submap_half_kfs + 1))
                 if len(slam.kf_points[j])]
        if not parts:
            continue
        pts = voxel_filter(np.concatenate(parts), slam.voxel)
        if len(pts) < 3 * slam.p.min_points:
            continue
        desc = scan_context(pts, radius, p.rings, p.sectors, planar=slam._planar)
        out.append(Submap(session, c, pts, L, desc, desc.mean(axis=1)))
    return out


def scan_context(points: np.ndarray, radius: float, rings: int, sectors: int, planar: bool) -> np.ndarray:
    """(rings, sectors): occupancy (planar) or the highest point's height above the lowest (3D) per polar cell."""
    r = np.hypot(points[:, 0], points[:, 1])
    ok = r < radius
    pts, r = points[ok], r[ok]
    ring = np.minimum((r / radius * rings).astype(int), rings - 1)
    th = np.arctan2(pts[:, 1], pts[:, 0])
    sec = np.minimum(((th + np.pi) / (2 * np.pi) * sectors).astype(int), sectors - 1)
    d = np.zeros((rings, sectors))
    if planar:
        d[ring, sec] = 1.0
    elif len(pts):
        np.maximum.at(d, (ring, sec), pts[:, 2] - pts[:, 2].min() + 1e-3)
    return d


def sc_distance(q: np.ndarray, c: np.ndarray) -> tuple[float, int]:
    """(Scan Context distance, shift s): ``np.roll(q, s, axis=1)`` matches ``c`` best; the yaw of q's frame in c's
    is s · 2π / sectors."""
    S = q.shape[1]
    rolled = np.stack([np.roll(q, s, axis=1) for s in range(S)])  # (S, rings, sectors)
    dot = np.einsum("srk,rk->sk", rolled, c)
    nq = np.linalg.norm(rolled, axis=1)
    nc = np.linalg.norm(c, axis=0)
    both = (nq > 0) & (nc > 0)
    sim = np.where(both, dot / np.maximum(nq * nc, 1e-12), 0.0).sum(axis=1) / np.maximum(both.sum(axis=1), 1)
    s = int(np.argmax(sim))
    return float(1.0 - sim[s]), s


@dataclass
class Match:
    a: int  # session index
    ka: int
    b: int
    kb: int
    T: np.ndarray  # X_ka⁻¹ X_kb (level frames: X is the keyframe's estimate)
    inliers: float
    descriptor_distance: float


def find_matches(slam_a: FieldSlam, maps_a: list[Submap], slam_b: FieldSlam, maps_b: list[Submap],
                 p: MergeParams, stats: dict) -> list[Match]:
    """Verified submap matches of session B onto session A (module doc)."""
    from scipy.spatial import cKDTree

    if not maps_a or not maps_b:
        return []
    tree = cKDTree(np.stack([m.key for m in maps_a]))
    pyramids: dict[int, tuple] = {}
    out = []
    k = min(p.candidates, len(maps_a))
    for mb in maps_b:
        _, idx = tree.query(mb.key, k=k)
        idx = np.atleast_1d(idx)
        ranked = sorted((sc_distance(mb.desc, maps_a[i].desc) + (int(i),) for i in idx), key=lambda x: x[0])
        for dist, shift, i in ranked[: p.verify_per_submap]:
            if dist > p.max_descriptor_distance:
                break
            stats["verified"] += 1
            ma = maps_a[i]
            if i not in pyramids:
                pyramids[i] = (slam_a._pyramid(ma.points), cKDTree(ma.points))
            pyr, tgt_tree = pyramids[i]
            yaw = shift * 2 * np.pi / mb.desc.shape[1]
            guess = pose_matrix((0.0, 0.0, 0.0), (0.0, 0.0, yaw))
            try:
                T, frac_b = slam_a._align_submaps(mb.points, pyr, tgt_tree, guess)
            except Exception as e:  # noqa: BLE001 — a failed registration is a rejected candidate
                log.debug("submap registration failed: %s", e)
                stats["rejected"] += 1
                continue
            if slam_a._planar:
                T = _planar(T, 0.0)
            d, _ = cKDTree(_transform(mb.points, T)).query(ma.points, distance_upper_bound=slam_a.inlier_m)
            frac_a = float(np.isfinite(d).mean())
            frac = frac_b if len(mb.points) <= len(ma.points) else frac_a
            if frac < p.min_inlier_fraction or np.linalg.norm(T[:3, 3]) > p.max_offset_m:
                stats["rejected"] += 1
                continue
            # T maps b's level frame into a's; as between the keyframe estimates X_ka⁻¹ X_kb
            Tk = inv(inv(ma.level) @ slam_a.kf_est[ma.kf]) @ T @ (inv(mb.level) @ slam_b.kf_est[mb.kf])
            out.append(Match(ma.session, ma.kf, mb.session, mb.kf, Tk, frac, dist))
            break
    return out


def consensus(matches: list[Match], slam_a: FieldSlam, slam_b: FieldSlam, p: MergeParams):
    """(H: session B's frame in A's, the matches that agree on it)."""
    if not matches:
        return None, []
    H = [slam_a.kf_est[m.ka] @ m.T @ inv(slam_b.kf_est[m.kb]) for m in matches]
    best, best_set = None, []
    for i, Hi in enumerate(H):
        agree = []
        for j, Hj in enumerate(H):
            # compare where the two hypotheses put B's keyframe of match j
            Pi, Pj = Hi @ slam_b.kf_est[matches[j].kb], Hj @ slam_b.kf_est[matches[j].kb]
            D = inv(Pi) @ Pj
            if np.linalg.norm(D[:3, 3]) <= p.consensus_t and np.degrees(rotation_angle(D)) <= p.consensus_r_deg:
                agree.append(j)
        if len(agree) > len(best_set):
            best, best_set = i, agree
    return H[best], [matches[j] for j in best_set]


def merge_sessions(tracks, params: SlamParams | None = None, merge: MergeParams | None = None,
                   carry_correction: bool = False):
    """Separate sessions over one site (the paper's Fig. 14): each mapped on its own, then matched to the
    sessions before it by place recognition and all solved as one pose graph (module doc). ``carry_correction``:
    a session's telemetry is first moved by the previous session's final correction (parts of one recording,
    whose poses share one drifting odometry frame: a better start, not needed for the match). Returns
    (corrected tracks, reports); each report as :func:`~aerotwin.field.slam.slam_track`'s plus ``merge``
    (matches found, kept, and whether the session joined the graph)."""
    import gtsam

    p = merge or MergeParams()
    prm = params or SlamParams()
    slams, kepts, shifted, maps = [], [], [], []
    C = np.eye(4)
    for s, tr in enumerate(tracks):
        if carry_correction and s > 0 and not np.allclose(C, np.eye(4)):
            moved = [C @ pose_matrix(q, a) for q, a in zip(tr.position, tr.attitude)]
            att = rpy_from_rotation(np.stack([T[:3, :3] for T in moved]))
            att[:, 2] = np.unwrap(att[:, 2])
            tr = replace(tr, position=np.stack([T[:3, 3] for T in moved]), attitude=att,
                         velocity=tr.velocity @ C[:3, :3].T)
        slam, kept = run_track(tr, prm, key_char=KEY_CHARS[s % len(KEY_CHARS)])
        if slam.t:
            C = slam.correction() @ C
        slams.append(slam)
        kepts.append(kept)
        shifted.append(tr)
        maps.append(submaps(slam, s, p) if slam.kf_est else [])
    infos = [{"matches_found": 0, "matches_kept": 0, "matches_inconsistent": 0, "matches_removed": 0,
              "verified": 0, "rejected": 0, "merged": s == 0} for s in range(len(tracks))]
    kept_matches: list[Match] = []
    others: list[Match] = []
    for b in range(1, len(tracks)):
        found, H, every = [], None, []
        for a in range(b):
            if not infos[a]["merged"]:
                continue
            ms = find_matches(slams[a], maps[a], slams[b], maps[b], p, infos[b])
            Hab, agree = consensus(ms, slams[a], slams[b], p)
            if len(agree) > len(found):
                found, H = agree, Hab
            every += ms
            infos[b]["matches_found"] += len(ms)
        if len(found) < p.min_matches:
            log.warning("session %d: %d consistent place matches (< %d): left where its own SLAM put it", b,
                        len(found), p.min_matches)
            continue
        gnss = prm.positions_are_gnss and slams[b].counters["gnss_factors"] > 0
        if not gnss:  # its frame moves onto the earlier sessions'
            for k in range(len(slams[b].kf_est)):
                slams[b].kf_est[k] = _ortho(H @ slams[b].kf_est[k])
        infos[b]["merged"] = True
        infos[b]["moved_by"] = None if gnss else H
        kept_matches += found
        others += [m for m in every if not any(m is f for f in found)]
    for rnd in range(p.grow_rounds + 1):
        if not kept_matches:
            break
        for i in infos:
            i["matches_kept"] = i["matches_removed"] = 0
        _solve_joint(slams, [i["merged"] for i in infos], [i.get("moved_by") for i in infos], kept_matches, p,
                     infos, gtsam)
        # a match outside the consensus (one rigid transform per session; a long session bends) joins when the
        # solved graph agrees with it
        grow = [m for m in others if _agrees(m, slams, p)]
        if not grow or rnd == p.grow_rounds:
            break
        kept_matches += grow
        others = [m for m in others if not any(m is g for g in grow)]
    for b in range(1, len(tracks)):
        infos[b]["matches_inconsistent"] = infos[b]["matches_found"] - infos[b]["matches_kept"] - infos[b]["matches_removed"]
    out, reports = [], []
    for s, tr in enumerate(shifted):
        o, rep = corrected_track(tr, slams[s], kepts[s])
        rep["merge"] = infos[s]
        out.append(o)
        reports.append(rep)
        log.info("session %d: %d place matches found, %d kept%s", s, infos[s]["matches_found"],
                 infos[s]["matches_kept"], "" if infos[s]["merged"] else " (not merged)")
    return out, reports


def _agrees(m: Match, slams, p: MergeParams) -> bool:
    D = inv(m.T) @ inv(slams[m.a].kf_est[m.ka]) @ slams[m.b].kf_est[m.kb]
    return bool(np.linalg.norm(D[:3, 3]) <= p.grow_t and np.degrees(rotation_angle(D)) <= p.grow_r_deg)


def _solve_joint(slams, merged, moved_by, matches, p: MergeParams, infos, g) -> None:
    graph = g.NonlinearFactorGraph()
    values = g.Values()
    for s, slam in enumerate(slams):
        if not merged[s]:
            continue
        H = moved_by[s]
        for i, (f, kind, _, active) in enumerate(slam._fl):
            if not active:
                continue
            if H is not None and isinstance(f, g.PriorFactorPose3):
                if i == 0:  # the session's own anchor: loose, at where the matches put it
                    f = g.PriorFactorPose3(f.keys()[0], g.Pose3(_ortho(slam.kf_est[0])), g.noiseModel.Diagonal.Sigmas(
                        np.array([np.radians(30.0)] * 3 + [p.anchor_sigma_t] * 3)))
                else:
                    f = g.PriorFactorPose3(f.keys()[0], g.Pose3(_ortho(H @ f.prior().matrix())), f.noiseModel())
            graph.add(f)
        for k, X in enumerate(slam.kf_est):
            values.insert(slam._key(k), g.Pose3(_ortho(X)))
    base = graph.size()
    sig = np.array([np.radians(p.sigma_r_deg)] * 3 + [p.sigma_t] * 3)
    planar = slams[0]._planar
    if planar:
        sig[[0, 1, 5]] = 1e3
    c = max(slams[0].p.loop_max_move, 1e-3) / p.sigma_t
    noise = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Cauchy.Create(c), g.noiseModel.Diagonal.Sigmas(sig))
    for m in matches:
        graph.add(g.BetweenFactorPose3(slams[m.a]._key(m.ka), slams[m.b]._key(m.kb), g.Pose3(_ortho(m.T)), noise))

    def solve(gr):
        try:
            return g.LevenbergMarquardtOptimizer(gr, values).optimize()
        except RuntimeError as e:
            log.warning("the joint graph of %d sessions did not solve (%s): each session keeps its own map",
                        sum(merged), str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__)
            return None

    result = solve(graph)
    if result is None:
        return
    bad = [i for i in range(base, graph.size()) if graph.at(i).error(result) > p.max_match_error]
    if bad:
        g2 = g.NonlinearFactorGraph()
        for i in range(graph.size()):
            if i not in set(bad):
                g2.add(graph.at(i))
        r2 = solve(g2)
        if r2 is not None:
            result = r2
            for i in bad:
                infos[matches[i - base].b]["matches_removed"] += 1
    gone = {i - base for i in bad}
    for j, m in enumerate(matches):
        if j not in gone:
            infos[m.b]["matches_kept"] += 1
    for s, slam in enumerate(slams):
        if merged[s]:
            for k in range(len(slam.kf_est)):
                slam.kf_est[k] = result.atPose3(slam._key(k)).matrix()
