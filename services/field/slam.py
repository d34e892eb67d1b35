"""Live SLAM for field scans: LiDAR odometry, loop closure and a pose graph with a GNSS prior.

Definitions the code meets (poses are 4 × 4 body → world transforms, Z·Y·X attitude as everywhere):

* **Odometry** (KISS-ICP's registration and voxel hash map, Vizzo et al. 2023): each scan, in the
  body frame (through its mount), is registered point-to-point with KISS-ICP's robust kernel and
  adaptive threshold against the local voxel map, from the guess O_{k-1} · Δ_prior. Δ_prior is the
  telemetry's motion between the two scans — position differences for odometry-grade positions
  (wheels, VIO), velocity × dt for GNSS positions (metre-level white noise: their differences are no
  motion prior) — and its rotation from the telemetry attitudes. The odometry frame O is never
  corrected; the graph carries the correction.
* **Pose graph** (GTSAM's iSAM2, Kaess et al. 2012): one node X_i per keyframe (every
  ``kf_distance`` m, ``kf_angle_deg`` or ``kf_max_scans`` scans), a between-factor O_{i-1}⁻¹ O_i
  per odometry step, the telemetry's own motion as a second between-factor (planar scans, GNSS
  flights, or a step with a scan placed by the prior: ``motion_factor_3d``), a GNSS position factor on X_i with σ from the fix quality (``gnss_sigma``; none
  without a fix), the first node held at its telemetry pose (tight without GNSS, AHRS σ with it).
* **Loop closure**: a new keyframe is compared with older keyframes (at least ``loop_min_travel`` m of
  path before it) whose estimate lies within ``loop_radius``. The candidate's submap (the keyframes
  around it) and the current submap are registered with KISS-ICP's registration, coarse to fine,
  from the graph's relative estimate; the match is accepted when at least
  ``loop_min_inlier_fraction`` of the current submap lies within ``loop_inlier_m`` (0.15 m, or half the
  map voxel) of the candidate's and the registration moved the guess by less than ``loop_radius``; it
  enters the graph behind a Cauchy kernel scaled to ``loop_max_move`` (a wrong match that passes is
  down-weighted, not obeyed).
* **A map from earlier sessions** (the Fig. 14 merge): with ``prior_map`` (world points of the
  fleet's map) each keyframe's submap is registered onto it from the current estimate; an accepted
  match is a pose prior on the keyframe, so a second session lands on the first.
* **Bad input** is counted and placed by the prior, never by a false match: a scan with fewer than
  ``min_points`` returns (``no_returns``), a telemetry motion faster than ``max_speed`` /
  ``max_turn_rate_deg`` (``odometry_jumps``: the guess falls back to constant velocity), an ICP
  update that moves the guess by more than ``max_icp_correction`` m (``icp_refused``: the scan is
  placed by the guess and its edge gets the prior's σ), a fix that is lost (``fix_lost``: no GNSS
  factor until it comes back).

The corrected pose of scan s is X_{kf(s)} · O_{kf(s)}⁻¹ · O_s. Numpy in, numpy out; no bus.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from aerotwin.core.frames import inverse_pose as inv  # noqa: F401 — the SE(3) helpers' home is core.frames
from aerotwin.core.frames import orthonormal_pose as _ortho
from aerotwin.core.frames import (interpolate_pose, pose_matrix, pose_parts, rotation_angle, rotation_zyx,  # noqa: F401
                                  rpy_from_rotation)
from aerotwin.core.frames import transform_points as _transform

log = logging.getLogger(__name__)

_CEP = 1.1774  # CEP / σ of a circular 2D Gaussian (as aerotwin.core.noise)


@dataclass
class SlamParams:
    """Every default of the field SLAM, with its reason."""

    voxel: float | None = None
    """KISS-ICP map voxel, m; None: 0.1 for planar (2D) scans, max_range/100 clipped to [0.25, 1] for 3D
    (KISS-ICP's own rule for 3D; a 2D scan has ~20× fewer points and needs finer cells)."""
    max_range: float = 40.0
    """returns farther than this are dropped (the Intel log's valid ranges; the far field is noise)."""
    min_range: float = 0.1
    max_points_per_voxel: int = 20
    kf_distance: float = 0.5
    """a new keyframe (graph node) after this much motion, m."""
    kf_angle_deg: float = 10.0
    kf_max_scans: int = 20
    odom_sigma_t: float = 0.02
    """σ of an odometry edge's translation per metre travelled (plus ``odom_sigma_floor``), m/m."""
    odom_sigma_r_deg: float = 0.5
    """σ of an odometry edge's rotation per metre travelled (plus a fixed 0.1°), deg/m."""
    odom_sigma_floor: float = 0.005
    motion_sigma_t: float = 0.01
    """σ of the telemetry's own motion between keyframes, a second factor beside ICP's, per metre
    (1 %: VIO/wheel-odometry class; a GNSS velocity of 0.05 m/s at 4 m/s is 1.25 %)."""
    motion_sigma_r_deg: float = 5.0
    """its rotation σ per metre for odometry-grade telemetry (plus 0.2°); with an AHRS its heading
    differences carry the AHRS noise, so 3 · ``ahrs_sigma_deg``. Wheel odometry's heading is its weak part (the
    Intel log's drifts ~2°/m from what the scans say): at 1°/m the chain took a fifth of that drift (the Intel
    halves SLAM'd alone ended 43° apart at their seam; the first 3,000 scans' sharpness 3.23 cm); at 5°/m the
    scans hold the heading (2.73 cm, the halves merge to 5.7 cm instead of 10.7) and the sim's no-fix 2D flight
    is unchanged (0.065 m); its translation stays (a planar scan slides along a corridor)."""
    motion_factor_3d: bool | None = None
    """the telemetry's motion as that second factor for 3D sweeps whose scans all registered, too;
    None: with GNSS positions only. A GNSS flight's motion is the velocity's integral (white 0.05 m/s
    errors): it keeps the metre-level white error of the fixes from bending the chain (3D
    ``consumer-gps`` flight in bench/field_slam.py: 0.077 m with it, 0.154 m without). Dead reckoning
    without a fix drifts (1 %/m, a gyro heading's random walk) where KISS-ICP's scan-to-map chain
    in 3D barely does, and averaging it in bent the no-fix flight (3D ``odometry-drift``: 0.323 m
    with it, 0.067 m for the ICP chain alone). A planar scan slides along a corridor, so 2D keeps
    it, and a 3D keyframe with a refused or empty scan keeps it."""
    prior_sigma_t: float = 0.05
    """σ of an edge that comes from the telemetry motion alone (scan refused or without returns), m
    per scan (0.05 m/s velocity error over 0.1 s, or wheel odometry's per-step error, with margin)."""
    prior_sigma_r_deg: float = 1.0
    gnss_sigma: dict = field(default_factory=lambda: {1: 2.5 / _CEP, 2: 2.0 / _CEP, 4: 0.02, 5: 0.3})
    """horizontal σ (m) of a GNSS fix by its NMEA GGA quality (1 GPS, 2 SBAS, 4 RTK fixed, 5 RTK float;
    the u-blox figures of aerotwin.core.noise); no factor for 0 (no fix) or an unknown code."""
    gnss_vertical_factor: float = 1.0
    """vertical σ = factor × horizontal σ (a barometer is at least as good as the fix)."""
    planar_height_sigma: float = 0.5
    """σ of a planar (2D) scan's height, taken from the telemetry (the barometer class, m)."""
    ahrs_sigma_deg: float = 2.0
    """σ of the first node's attitude when the positions are GNSS (the AHRS heading class)."""
    loop_radius: float = 5.0
    """candidates for a loop lie within this of the new keyframe's estimate, m (drift plus GNSS error)."""
    loop_min_travel: float = 12.0
    """a candidate is at least this far back along the path (closer ones are plain odometry), m."""
    loop_submap_kfs: int = 12
    """keyframes either side that make a submap for loop registration."""
    loop_max_move: float = 2.0
    """a loop registration that moves the graph's guess farther than this is refused (a street or
    corridor lets ICP slide along it), m."""
    loop_inlier_m: float | None = None
    """a point of the current submap matches the candidate's within this, m; None: 0.15, or half the map voxel
    where that is larger (the submaps are voxelised: two samplings of one surface 0.6 m apart lie up to ~0.4 m
    from each other, so at 0.15 m a correct 3D match scored 12–40 % and no VLP-16 loop closed; at half the voxel
    49 of 51 closed and the no-fix flight's error fell from 0.066 to 0.038 m in bench/field_slam.py)."""
    loop_min_inlier_fraction: float = 0.6
    loop_sigma_t: float = 0.05
    loop_sigma_r_deg: float = 1.0
    loop_every_kf: int = 4
    """check for a loop at every n-th keyframe (each check registers two submaps: the costliest step;
    every 2nd gave the same error in bench/field_slam.py at half the speed)."""
    prior_map_every_kf: int = 2
    prior_map_sigma_t: float = 0.05
    min_points: int = 20
    """a scan with fewer returns is placed by the prior (too little to register)."""
    max_speed: float = 20.0
    """telemetry motion faster than this between scans is an odometry jump, m/s."""
    max_turn_rate_deg: float = 360.0
    max_blind_m: float = 2.0
    """after this much motion without a registered scan the local map is dropped: the prior's error
    since is unknown, so re-finding the old map is the loop closure's job (verified, robust), m."""
    max_icp_correction: float = 0.5
    """an ICP update that moves the guess farther than this is refused as a false match, m (the
    telemetry's motion between two scans errs by centimetres: 0.05 m/s velocity, wheel odometry)."""
    max_icp_rotation_deg: float = 5.0
    """an ICP update that turns the guess more than this is refused as a false match."""
    attitude_prior: bool | None = None
    """a factor on each keyframe's attitude from the telemetry (σ ``ahrs_sigma_deg``): an AHRS is
    gravity- and magnetometer-referenced; None: with GNSS positions (odometry's heading drifts)."""
    positions_are_gnss: bool = True
    """the telemetry positions are GNSS fixes (False: wheel/visual odometry, as the CARMEN logs)."""
    max_prior_age: float = 0.5
    """a telemetry pose more than this far (s) from the scan's time is stale (odometry or telemetry gap): the
    scan is guessed by constant velocity and its keyframe gets no telemetry-motion factor."""
    loop_check_chi2: float = 100.0
    """a loop whose closure raises the error of the rest of the graph (½ Σ whitened², the factors that were
    there before it) by more than this is taken out again (``loops_reverted``): the graph could only obey it by
    bending odometry far past its σ, as a false match that passed the inlier test makes it. True loops on the
    Intel / MIT logs and the sim's flights raise it by a few units (see ``tests/test_field_slam_faults.py``)."""
    degenerate_ratio: float = 0.02
    """a scan whose surface normals span one direction only (smallest / largest eigenvalue of Σ n nᵀ over the
    scan plane below this: a straight corridor, one wall) is degenerate: ICP's slide along it is replaced by
    the telemetry's guess (``degenerate_scans``)."""
    gauge_sigma_t: float = 1.0
    """σ of the prior put on a keyframe the solver found under-constrained (``gauge_priors``), at its estimate, m
    (and ``gauge_sigma_r_deg``): it holds the gauge without pulling a constrained graph."""
    gauge_sigma_r_deg: float = 10.0


def interpolate_poses(t_key: np.ndarray, poses: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions (M, 3), roll-pitch-yaw (M, 3)) at times ``t`` on the straight line between the key
    poses around each (position and the unwrapped angles linearly); clamped to the ends."""
    return interpolate_pose(t_key, poses[:, :3, 3], rpy_from_rotation(poses[:, :3, :3]), t)


def relative_pose_error(est: np.ndarray, truth: np.ndarray, pairs: np.ndarray) -> dict:
    """The metric of Kümmerle et al. 2009 ("On measuring the accuracy of SLAM algorithms"): for each
    relation (i, j), ε = δ_est ⊖ δ_true with δ = T_i⁻¹ T_j; the mean |translation of ε| (m) and the
    mean |rotation angle of ε| (deg) over the relations. ``est``/``truth`` (S, 4, 4), ``pairs`` (R, 2)."""
    pairs = np.asarray(pairs, int)
    if len(pairs) == 0:
        return {"trans_m": float("nan"), "rot_deg": float("nan"), "relations": 0}
    tr, rot = [], []
    for i, j in pairs:
        d_est = inv(est[i]) @ est[j]
        d_true = inv(truth[i]) @ truth[j]
        e = inv(d_true) @ d_est
        tr.append(np.linalg.norm(e[:3, 3]))
        rot.append(np.degrees(rotation_angle(e[:3, :3])))
    return {"trans_m": float(np.mean(tr)), "rot_deg": float(np.mean(rot)), "relations": len(pairs)}


def voxel_filter(points: np.ndarray, size: float) -> np.ndarray:
    """One point per cubic cell of side ``size`` (the first in order)."""
    if len(points) == 0:
        return points
    k = np.floor(points / size).astype(np.int64) + (1 << 20)  # cells within ±10^6 · size of the origin
    key = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]  # one int64 per cell: a 1-D unique is far cheaper
    _, idx = np.unique(key, return_index=True)
    return points[np.sort(idx)]


def _tilt(T: np.ndarray) -> np.ndarray:
    """Ry(pitch)·Rx(roll) of a pose (its rotation without the yaw: R = Rz(yaw) · tilt, Z·Y·X)."""
    roll, pitch, _ = rpy_from_rotation(T[:3, :3])
    out = np.eye(4)
    out[:3, :3] = rotation_zyx(np.array([roll, pitch, 0.0]))
    return out


def _planar(T: np.ndarray, z: float) -> np.ndarray:
    """The level pose with T's x, y and yaw at height ``z``."""
    yaw = float(np.arctan2(T[1, 0], T[0, 0]))
    out = np.eye(4)
    out[:3, :3] = rotation_zyx(np.array([0.0, 0.0, yaw]))
    out[:2, 3] = T[:2, 3]
    out[2, 3] = z
    return out


FALLBACKS = {
    "no_returns": "scans without returns placed by the prior",
    "icp_refused": "ICP updates refused",
    "degenerate_scans": "degenerate scans (corridor / one wall) held along their free direction",
    "odometry_jumps": "odometry jumps (constant velocity instead)",
    "telemetry_gaps": "telemetry gaps (constant velocity)",
    "odometry_restarts": "local-map restarts",
    "scans_duplicated": "duplicated scan stamps dropped",
    "scans_out_of_order": "out-of-order scans dropped",
    "loops_rejected": "loop candidates rejected",
    "loops_reverted": "loops taken out by the consistency check",
    "factors_rejected": "factors refused (not finite, or what made the graph indeterminate)",
    "graph_rebuilds": "iSAM2 failures re-solved in batch",
    "graph_failures": "batch solves that failed",
    "gauge_priors": "priors on under-constrained keyframes",
    "graph_resets": "graph resets",
    "scans_failed": "scans that failed inside (placed by the prior)",
    "fix_lost": "GNSS fix losses",
}
"""The counters of :class:`FieldSlam` that say it fell back on something, and what (the import's report)."""


def _finite_factor(f) -> bool:
    """Whether a factor's measurement is finite (a NaN pose from a degenerate match makes the system
    indeterminate)."""
    for name in ("measured", "measurementIn"):
        m = getattr(f, name, None)
        if m is not None:
            v = m()
            return bool(np.isfinite(v.matrix() if hasattr(v, "matrix") else np.asarray(v, float)).all())
    return True


def _weak_direction(pts: np.ndarray, ratio: float, gap: float = 0.3) -> np.ndarray | None:
    """The direction (unit, scan plane) a planar scan cannot fix, or None: the scan's surface normals — from
    each point's neighbours along the sweep within ``gap`` m — span it less than ``ratio`` of the other (smallest
    / largest eigenvalue of Σ n nᵀ): the points of a straight corridor or a single wall."""
    xy = np.asarray(pts, float)[:, :2]
    if len(xy) < 5:
        return None
    tang = xy[2:] - xy[:-2]
    ln = np.linalg.norm(tang, axis=1)
    ok = (ln > 1e-6) & (ln < 2 * gap)
    if ok.sum() < 5:
        return None
    tang = tang[ok] / ln[ok, None]
    n = np.stack([-tang[:, 1], tang[:, 0]], 1)
    w, v = np.linalg.eigh(n.T @ n)
    return v[:, 0].copy() if w[0] < ratio * max(w[1], 1e-12) else None


def _named_keyframe(err, char: str = "x") -> int | None:
    """The keyframe GTSAM's IndeterminateLinearSystemException names ("... near variable N (Symbol: x12)")."""
    import re

    m = re.search(rf"Symbol: {re.escape(char)}(\d+)", str(err or ""))
    return int(m.group(1)) if m else None


@dataclass
class ScanResult:
    """What the SLAM made of one scan: its world pose now, how it was placed and whether a loop closed."""

    pose: np.ndarray
    status: str  # 'icp', 'first', 'no_returns', 'icp_refused'
    keyframe: bool
    loop_closed: bool


class FieldSlam:
    """Scan by scan: :meth:`add_scan` → the scan's world pose; :meth:`trajectory` → every scan's
    current (corrected) pose; :meth:`correction` → the world correction at the latest scan."""

    def __init__(self, params: SlamParams | None = None, prior_map: np.ndarray | None = None, key_char: str = "x"):
        """``key_char``: the GTSAM symbol letter of this session's keyframes (sessions merged into one graph,
        :func:`aerotwin.field.sessions.merge_sessions`, each have their own)."""
        import gtsam

        self.p = params or SlamParams()
        self._gtsam = gtsam
        self.key_char = key_char
        isam_params = gtsam.ISAM2Params()
        isam_params.setRelinearizeThreshold(0.01)
        isam_params.relinearizeSkip = 1
        self._isam_params = isam_params
        self.isam = gtsam.ISAM2(isam_params)
        # every factor so far, [factor, kind, its iSAM2 index, active]: a failed iSAM2 step is redone in batch
        self._fl: list[list] = []
        self.loops: list[tuple[int, int]] = []  # (i, k) of every loop closure that stayed in the graph
        self._last_error: Exception | None = None
        self.counters = dict(scans=0, keyframes=0, no_returns=0, odometry_jumps=0, icp_refused=0, fix_lost=0,
                             gnss_factors=0, odometry_restarts=0, graph_rebuilds=0, loops_closed=0, loops_rejected=0,
                             prior_map_matches=0, loops_reverted=0, factors_rejected=0, graph_failures=0,
                             gauge_priors=0, graph_resets=0, scans_out_of_order=0, scans_duplicated=0,
                             telemetry_gaps=0, degenerate_scans=0, scans_failed=0)
        self._prior_map_points = None if prior_map is None or len(prior_map) == 0 else np.asarray(prior_map, float)
        self._prior_map = None
        self._prior_tree = None
        self._voxel: float | None = self.p.voxel
        self._planar = False
        self._map = None  # KISS-ICP voxel hash map, odometry frame
        self._reg = None
        self._threshold = None
        # per scan
        self.t: list[float] = []
        self.scan_kf: list[int] = []
        self.scan_rel: list[np.ndarray] = []  # O_kf⁻¹ O_s
        self.prior: list[np.ndarray] = []
        self.tilt: list[np.ndarray] = []  # roll and pitch of a planar scan (identity for 3D)
        # per keyframe
        self.kf_odom: list[np.ndarray] = []  # O_kf
        self.kf_points: list[np.ndarray] = []  # voxelised points of its scans, keyframe frame
        self._kf_pending: dict[int, list[np.ndarray]] = {}  # scans not yet voxelised into kf_points
        self.kf_travel: list[float] = []
        self.kf_est: list[np.ndarray] = []  # X_kf, refreshed after each update
        self._last_odom: np.ndarray | None = None
        self._last_delta = np.eye(4)
        self._last_prior: np.ndarray | None = None
        self._last_t: float | None = None
        self._last_fix = 0
        self._edge_sigma_extra = 0.0  # prior-only motion accumulated since the last keyframe
        self._motion, self._motion_ok, self._motion_dist = np.eye(4), True, 0.0  # telemetry motion since the keyframe
        self._travel = 0.0
        self._blind = 0.0  # motion since the last registered scan, m
        self._prior_stale = False
        self._last_world: np.ndarray | None = None

    # ------------------------------------------------------------ set-up on the first scan
    def _setup(self, body_points: np.ndarray) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.registration import Registration
        from kiss_icp.threshold import AdaptiveThreshold

        planar = len(body_points) == 0 or float(np.ptp(body_points[:, 2])) < 1e-3
        self._planar = planar
        if self._voxel is None:
            self._voxel = 0.1 if planar else float(np.clip(self.p.max_range / 100.0, 0.25, 1.0))
        cfg = KISSConfig(data=DataConfig(max_range=self.p.max_range, min_range=self.p.min_range, deskew=False),
                         mapping=MappingConfig(voxel_size=self._voxel, max_points_per_voxel=self.p.max_points_per_voxel),
                         adaptive_threshold=AdaptiveThresholdConfig(initial_threshold=2.0, min_motion_th=0.1))
        self._kiss_cfg = cfg
        self._map = VoxelHashMap(self._voxel, self.p.max_range, self.p.max_points_per_voxel)
        self._reg = Registration(max_num_iterations=500, convergence_criterion=1e-4, max_num_threads=1)
        # submap-to-submap (loops, the prior map): coarse levels only need to get near; cap their work
        self._reg_loop = Registration(max_num_iterations=30, convergence_criterion=1e-3, max_num_threads=1)
        self._threshold = AdaptiveThreshold(cfg)
        if self._prior_map_points is not None:
            from scipy.spatial import cKDTree

            pts = voxel_filter(self._prior_map_points, self._voxel * 0.5)
            self._prior_map = self._pyramid(pts)
            self._prior_tree = cKDTree(pts)

    @property
    def voxel(self) -> float:
        return float(self._voxel or 0.1)

    @property
    def inlier_m(self) -> float:
        """The loop and prior-map match's inlier distance (``SlamParams.loop_inlier_m``)."""
        if self.p.loop_inlier_m is not None:
            return float(self.p.loop_inlier_m)
        return max(0.15, 0.5 * self.voxel)

    # ------------------------------------------------------------ the motion prior
    def _prior_delta(self, t: float, prior: np.ndarray, velocity) -> tuple[np.ndarray, bool]:
        """(Δ_prior in the previous body frame, whether it is an odometry jump). Odometry-grade
        telemetry gives both parts by differences. With GNSS, the translation is the velocity's
        integral turned into the previous scan's frame by our own estimate of its heading, and the
        rotation is none (the heading held): an AHRS heading's sample-to-sample noise (2° for the
        consumer class) is a worse guess; ICP finds the turn and the AHRS checks it."""
        last = self._last_prior
        dt = max(t - self._last_t, 1e-6)
        delta = np.eye(4)
        if self.p.positions_are_gnss and velocity is not None:
            R_prev = self._last_world[:3, :3]
            delta[:3, 3] = R_prev.T @ (np.asarray(velocity, float) * dt)
        else:
            R_prev = last[:3, :3]
            delta[:3, :3] = R_prev.T @ prior[:3, :3]
            delta[:3, 3] = R_prev.T @ (prior[:3, 3] - last[:3, 3])
        dt_j = max(dt, 0.1)  # logged stamps jitter (two Intel lines 0.6 ms apart): judge over 0.1 s at least
        jump = (np.linalg.norm(delta[:3, 3]) > self.p.max_speed * dt_j
                or np.degrees(rotation_angle(delta)) > self.p.max_turn_rate_deg * dt_j)
        return delta, bool(jump)

    def _turn_error(self, odom: np.ndarray, guess: np.ndarray, prior: np.ndarray) -> float:
        """How far (deg) the ICP result turned from the reference: the guess for odometry-grade
        telemetry; with an absolute AHRS, its heading in the world (beyond 4σ of its noise)."""
        if not self._use_attitude:
            return float(np.degrees(rotation_angle(inv(guess) @ odom)))
        world = self._last_world @ inv(self._last_odom) @ odom
        err = float(np.degrees(rotation_angle(world[:3, :3].T @ prior[:3, :3])))
        return err - max(0.0, 4.0 * self.p.ahrs_sigma_deg - self.p.max_icp_rotation_deg)

    @property
    def _use_attitude(self) -> bool:
        return self.p.positions_are_gnss if self.p.attitude_prior is None else bool(self.p.attitude_prior)

    # ------------------------------------------------------------ one scan
    def add_scan(self, t: float, points, prior: np.ndarray, velocity=None, fix: int = 0,
                 mount: np.ndarray | None = None, prior_age: float = 0.0) -> ScanResult:
        """Register one scan. ``points`` (N, 3) sensor frame; ``prior`` the telemetry pose (4, 4) at
        the scan's time; ``velocity`` the mean telemetry velocity since the previous scan (world, m/s: its integral is
        the dead-reckoned motion); ``fix`` its GGA quality;
        ``mount`` the sensor → body transform; ``prior_age`` how far (s) the telemetry pose is from the scan's
        time (past ``max_prior_age`` it is stale: a gap in the telemetry).

        Never raises: a scan not newer than the last (``scans_duplicated``, ``scans_out_of_order``) is not aligned
        (status 'stale', the last pose); a failure inside is logged in one line and counted (``scans_failed``)."""
        t = float(t)
        if self._last_t is not None and not t > self._last_t:
            which = "scans_duplicated" if t == self._last_t else "scans_out_of_order"
            self.counters[which] += 1
            log.warning("scan at t=%.6f not after the last (t=%.6f): %s, not aligned", t, self._last_t,
                        which.split("_")[1].replace("of", "of ").replace("outof", "out of"))
            return ScanResult(self._last_world @ self.tilt[-1] if self.tilt else np.asarray(prior, float),
                              "stale", False, False)
        try:
            return self._add_scan(t, points, prior, velocity, fix, mount, prior_age)
        except Exception as e:  # noqa: BLE001 — the mapping goes on: one line, a counter, the scan placed by the prior
            self.counters["scans_failed"] += 1
            log.error("scan at t=%.3f not aligned (%s: %s)", t, type(e).__name__, str(e).strip().splitlines()[0]
                      if str(e).strip() else "")
            pose = self._last_world @ self.tilt[-1] if self.tilt and self._last_world is not None else prior
            return ScanResult(np.asarray(pose, float), "failed", False, False)

    def _add_scan(self, t, points, prior, velocity, fix, mount, prior_age) -> ScanResult:
        p = self.p
        prior = np.asarray(prior, float)
        stale = not (prior_age <= p.max_prior_age) or not np.isfinite(prior).all()
        if not np.isfinite(prior).all():
            prior = self.prior[-1] if self.prior else np.eye(4)
        if stale and not self._prior_stale:
            self.counters["telemetry_gaps"] += 1
            log.warning("telemetry at t=%.3f is %.1f s from the scan: guessing by constant velocity until it is back",
                        t, prior_age)
        pts = np.asarray(points, float).reshape(-1, 3)
        if mount is not None:
            pts = _transform(pts, mount)
        if len(pts):
            r = np.linalg.norm(pts - (mount[:3, 3] if mount is not None else 0.0), axis=1)
            pts = pts[(r >= p.min_range) & (r <= p.max_range)]
        if self._map is None:
            self._setup(pts)
        if len(pts) > 2000:  # KISS-ICP's first step (its frame_downsample), once, before anything keeps the points
            pts = self._downsample(pts, 0.5)
        prior_full = np.asarray(prior, float)
        # a planar (2D) scan sees x, y and yaw only: it is levelled by the telemetry's roll and pitch
        # (the AHRS, gravity-referenced) and registered as a level pose whose height is the telemetry's
        tilt = _tilt(prior_full) if self._planar else np.eye(4)
        prior = prior_full @ inv(tilt)
        if self._planar and len(pts):
            pts = _transform(pts, tilt)
        self.counters["scans"] += 1
        if self._last_fix > 0 and fix == 0 and p.positions_are_gnss:
            self.counters["fix_lost"] += 1
            log.warning("GNSS fix lost at t=%.3f: odometry only until it returns", t)
        status = "icp"
        if self._last_odom is None:  # the first scan: the odometry frame starts at the telemetry pose
            odom = prior.copy()
            status = "first"
            step = 0.0
        else:
            if stale or self._prior_stale:  # no telemetry motion (or none to difference from): constant velocity
                delta, jump = self._last_delta, False
                self._motion_ok = False
            else:
                delta, jump = self._prior_delta(t, prior, velocity)
            if jump:
                self.counters["odometry_jumps"] += 1
                log.warning("odometry jump at t=%.3f (%.2f m): guessing by constant velocity", t,
                            float(np.linalg.norm(delta[:3, 3])))
                delta = self._last_delta
            guess = self._last_odom @ delta
            self._motion = self._motion @ delta
            self._motion_ok &= not jump
            self._motion_dist += float(np.linalg.norm(delta[:3, 3]))
            if len(pts) < p.min_points:
                self.counters["no_returns"] += 1
                log.warning("scan at t=%.3f has %d returns: placed by the prior", t, len(pts))
                odom, status = guess, "no_returns"
            else:
                odom = self._register(pts, guess)
                if self._planar:
                    odom = _planar(odom, guess[2, 3])
                dev = inv(guess) @ odom
                weak = _weak_direction(pts, p.degenerate_ratio) if self._planar else None
                if weak is not None and np.isfinite(dev).all():
                    # a corridor or one wall: the scan fixes nothing along ``weak``: keep the guess's position there
                    dev[:2, 3] -= float(dev[:2, 3] @ weak) * weak
                    odom = guess @ dev
                    self.counters["degenerate_scans"] += 1
                    self._edge_sigma_extra += 0.5
                if not np.isfinite(dev).all():
                    dev = np.full((4, 4), np.inf)  # a match that is not finite is refused below
                if (np.linalg.norm(dev[:3, 3]) > p.max_icp_correction
                        or self._turn_error(odom, guess, prior) > p.max_icp_rotation_deg):
                    self.counters["icp_refused"] += 1
                    log.warning("ICP at t=%.3f moved the guess by %.2f m: refused, placed by the prior", t,
                                float(np.linalg.norm(dev[:3, 3])))
                    odom, status = guess, "icp_refused"
                else:
                    self._threshold.update_model_deviation(_ortho(dev))
                    self._blind = 0.0
            step = float(np.linalg.norm((inv(self._last_odom) @ odom)[:3, 3]))
            if status != "icp":
                self._edge_sigma_extra += 1.0
                self._blind += step
                if self._blind > p.max_blind_m and not self._map.empty():
                    log.warning("%.1f m without a registered scan: the local map starts afresh", self._blind)
                    self._map.clear()
                    self.counters["odometry_restarts"] += 1
            self._last_delta = inv(self._last_odom) @ odom
        odom = _ortho(odom)
        if len(pts) >= p.min_points and status in ("icp", "first"):
            self._map.update(pts if len(pts) > 2000 else self._downsample(pts, 0.5), _ortho(odom))
        self._travel += step
        self._last_odom, self._last_prior, self._last_t = odom, prior, t
        self._prior_stale = stale
        self._last_fix = int(fix)

        # keyframe?
        loop = False
        is_kf = not self.kf_odom
        if not is_kf:
            d = inv(self.kf_odom[-1]) @ odom
            is_kf = (np.linalg.norm(d[:3, 3]) >= p.kf_distance or np.degrees(rotation_angle(d)) >= p.kf_angle_deg
                     or (len(self.scan_kf) - self._kf_first_scan) >= p.kf_max_scans)
        if is_kf:
            loop = self._add_keyframe(odom, prior, fix)
        kf = len(self.kf_odom) - 1
        rel = inv(self.kf_odom[kf]) @ odom
        self.t.append(float(t))
        self.scan_kf.append(kf)
        self.scan_rel.append(rel)
        self.prior.append(prior_full)
        self.tilt.append(tilt)
        if len(pts) and status in ("icp", "first"):
            self._kf_pending.setdefault(kf, []).append(_transform(pts, rel))
        self._last_world = self.kf_est[kf] @ rel
        return ScanResult(self._last_world @ tilt, status, is_kf, loop)

    def _downsample(self, pts: np.ndarray, factor: float) -> np.ndarray:
        from kiss_icp.voxelization import voxel_down_sample

        return voxel_down_sample(pts, self.voxel * factor)

    def _register(self, pts: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """KISS-ICP's step: the scan (downsampled twice, as KissICP.voxelize) onto the local map."""
        if self._map.empty():
            return guess
        source = self._downsample(self._downsample(pts, 0.5), 1.5)
        sigma = self._threshold.get_threshold()
        return self._reg.align_points_to_map(points=source, voxel_map=self._map, initial_guess=_ortho(guess),
                                             max_correspondance_distance=3.0 * sigma, kernel=sigma)

    # ------------------------------------------------------------ the graph
    def _noise(self, sigma_t: float, sigma_r_deg: float, robust: bool = False, scan_plane_only: bool = False):
        """Diagonal σ in Pose3's tangent order (roll, pitch, yaw, x, y, z in the body frame).
        ``scan_plane_only``: a planar scan's registration says nothing of height, roll or pitch."""
        g = self._gtsam
        s = np.array([np.radians(sigma_r_deg)] * 3 + [sigma_t] * 3)
        if scan_plane_only and self._planar:
            s[[0, 1, 5]] = 1e3
        n = g.noiseModel.Diagonal.Sigmas(s)
        if robust:
            # Cauchy, scaled so a verified match within loop_max_move keeps at least half its weight
            c = self.p.loop_max_move / max(sigma_t, 1e-6)
            n = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Cauchy.Create(c), n)
        return n

    def _add_keyframe(self, odom: np.ndarray, prior: np.ndarray, fix: int) -> bool:
        g, p = self._gtsam, self.p
        X = self._key(len(self.kf_odom))
        graph, values = g.NonlinearFactorGraph(), g.Values()
        k = len(self.kf_odom)
        if k == 0:
            guess = prior
            if self._prior_map_points is not None:  # the earlier sessions' map anchors this one
                noise = self._noise(p.loop_radius, 10.0)
            elif p.positions_are_gnss and self._gnss_sigma(fix) is not None:
                s = self._gnss_sigma(fix)
                noise = self._noise(s, p.ahrs_sigma_deg)
            else:
                noise = self._noise(1e-4, 1e-3)
            graph.add(g.PriorFactorPose3(X, g.Pose3(prior), noise))
        else:
            d = inv(self.kf_odom[-1]) @ odom
            dist = float(np.linalg.norm(d[:3, 3]))
            st = p.odom_sigma_floor + p.odom_sigma_t * dist + p.prior_sigma_t * self._edge_sigma_extra
            sr = 0.1 + p.odom_sigma_r_deg * dist + p.prior_sigma_r_deg * self._edge_sigma_extra
            graph.add(g.BetweenFactorPose3(self._key(k - 1), X, g.Pose3(d), self._noise(st, sr)))
            motion_3d = p.positions_are_gnss if p.motion_factor_3d is None else p.motion_factor_3d
            if self._motion_ok and (self._planar or motion_3d or self._edge_sigma_extra > 0):
                # the telemetry's own motion: a second, independent measurement of the step
                mt = p.odom_sigma_floor / 5 + p.motion_sigma_t * self._motion_dist
                mr = 3.0 * p.ahrs_sigma_deg if p.positions_are_gnss else 0.2 + p.motion_sigma_r_deg * self._motion_dist
                graph.add(g.BetweenFactorPose3(self._key(k - 1), X, g.Pose3(_ortho(self._motion)),
                                               self._noise(mt, mr)))
            guess = self.kf_est[-1] @ d
        self._edge_sigma_extra = 0.0
        self._motion, self._motion_ok, self._motion_dist = np.eye(4), True, 0.0
        if self._planar and k > 0:  # a planar scan's poses stay level at the telemetry's height (nothing else sees it)
            sig = np.array([np.radians(0.1), np.radians(0.1), 1e3, 1e4, 1e4, p.planar_height_sigma])
            # level at the telemetry's height; x, y and yaw (σ 10^4 m, 10^3 rad: not held) are the guess's, so the
            # prior's rotation error stays near zero (wheel odometry's heading can drift half a turn from the
            # estimate over a long log, where the rotation's logarithm is singular)
            graph.add(g.PriorFactorPose3(X, g.Pose3(_planar(guess, prior[2, 3])), g.noiseModel.Diagonal.Sigmas(sig)))
        if self._use_attitude and k > 0:
            sig = np.array([np.radians(p.ahrs_sigma_deg)] * 3 + [1e4] * 3)
            graph.add(g.PriorFactorPose3(X, g.Pose3(prior), g.noiseModel.Diagonal.Sigmas(sig)))
        s = self._gnss_sigma(fix) if p.positions_are_gnss else None
        if s is not None and k > 0:
            sig = np.array([s, s, s * p.gnss_vertical_factor])
            # Huber: a multipath jump of the fix pulls linearly, not quadratically
            noise = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Huber.Create(1.345),
                                               g.noiseModel.Diagonal.Sigmas(sig))
            graph.add(g.GPSFactor(X, g.Point3(prior[:3, 3]), noise))
            self.counters["gnss_factors"] += 1
        values.insert(X, g.Pose3(guess))
        self.kf_odom.append(odom.copy())
        self.kf_points.append(np.empty((0, 3)))
        self.kf_travel.append(self._travel)
        self.kf_est.append(guess.copy())
        self._kf_first_scan = len(self.scan_kf)
        self.counters["keyframes"] += 1
        self._update(graph, values)
        self.kf_est[-1] = self.isam.calculateEstimatePose3(X).matrix()
        loop = False
        # loops and the prior map use the previous keyframe: its scans are all in
        if k >= 1 and (k - 1) % p.loop_every_kf == 0:
            loop = self._try_loop(k - 1)
        if self._prior_map is not None and k >= 1 and (k - 1) % p.prior_map_every_kf == 0:
            loop = self._try_prior_map(k - 1) or loop
        if loop:
            self._refresh()
        return loop

    # ------------------------------------------------------------ the solver, and what it falls back on
    def _key(self, k: int) -> int:
        return self._gtsam.symbol(self.key_char, int(k))

    def _update(self, graph, values, kind: str = "base") -> list[int]:
        """Add ``graph``'s factors (``kind``: 'base' for a keyframe's own factors, 'loop' / 'map' for a closure,
        which the graph can do without) and step iSAM2. A factor whose measurement is not finite is refused
        (``factors_rejected``); should the step throw (an indeterminate or ill-conditioned system:
        ``IndeterminateLinearSystemException``), :meth:`_recover` solves again by batch Levenberg–Marquardt with
        its fallbacks. Never raises. Returns the indices (into ``self._fl``) of the factors added."""
        g = self._gtsam
        add = g.NonlinearFactorGraph()
        ids = []
        for i in range(graph.size()):
            f = graph.at(i)
            if not _finite_factor(f):
                self.counters["factors_rejected"] += 1
                log.error("a %s factor with a non-finite measurement refused (keys %s)", kind,
                          [g.Symbol(k).string() for k in f.keys()])
                continue
            add.add(f)
            ids.append(len(self._fl))
            self._fl.append([f, kind, None, True])
        values = values if values is not None else g.Values()
        try:
            res = self.isam.update(add, values)
            for i, j in zip(ids, res.getNewFactorsIndices()):
                self._fl[i][2] = int(j)
        except RuntimeError as e:
            self._recover(e, ids, values)
        return ids

    def _estimate(self):
        try:
            return self.isam.calculateEstimate()
        except RuntimeError as e:
            self._recover(e, [], None)
            return self.isam.calculateEstimate()

    def _recover(self, err: Exception, new_ids: list[int], new_values) -> None:
        """iSAM2 threw. In order, until one solves: (1) the whole graph in batch (Levenberg–Marquardt, which damps
        what iSAM2's Gauss–Newton step cannot) and iSAM2 restarted from its solution; (2) without the closures
        just added (``factors_rejected``): a loop or map match is what a graph can do without; (3) a prior
        (σ ``gauge_sigma_t``) at its estimate on the keyframe the solver named, then on every keyframe
        (``gauge_priors``): under-constrained variables are held, a constrained graph barely feels it;
        (4) a fresh graph of those priors alone (``graph_resets``): the map keeps its current shape and mapping
        goes on. Each fallback logs one line."""
        self.counters["graph_rebuilds"] += 1
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        near = _named_keyframe(err, self.key_char)
        log.warning("iSAM2 step failed (%s%s): solving the graph in batch", first,
                    f", near keyframe {near}" if near is not None else "")
        if self._solve_batch(new_values):
            return
        optional = [i for i in new_ids if self._fl[i][1] in ("loop", "map") and self._fl[i][3]]
        if optional:
            for i in optional:
                self._fl[i][3] = False
            self.counters["factors_rejected"] += len(optional)
            log.warning("the graph is solvable without the %d closure factor(s) just added: refused", len(optional))
            if self._solve_batch(new_values):
                return
        near = _named_keyframe(self._last_error, self.key_char) if near is None else near
        tried = set()
        for _ in range(3):
            if near is None or near in tried or near >= len(self.kf_est):
                break
            tried.add(near)
            self._gauge_prior(near)
            log.warning("keyframe %d is under-constrained: held by a prior at its estimate", near)
            if self._solve_batch(new_values):
                return
            near = _named_keyframe(self._last_error, self.key_char)
        for k in range(len(self.kf_est)):
            if k not in tried:
                self._gauge_prior(k)
        log.warning("every keyframe held by a prior at its estimate (σ %.1f m)", self.p.gauge_sigma_t)
        if self._solve_batch(new_values):
            return
        self.counters["graph_resets"] += 1
        log.error("the graph does not solve (%s): a fresh graph holds every keyframe where it is",
                  str(self._last_error).strip().splitlines()[0] if self._last_error else "?")
        for item in self._fl:
            item[3] = item[3] and item[1] == "gauge"
        if not self._solve_batch(new_values, batch=False):  # diagonal priors alone: full rank, cannot fail
            raise RuntimeError("field SLAM: a graph of priors alone failed") from self._last_error

    def _gauge_prior(self, k: int) -> None:
        g, p = self._gtsam, self.p
        f = g.PriorFactorPose3(self._key(k), g.Pose3(_ortho(self.kf_est[k])),
                               self._noise(p.gauge_sigma_t, p.gauge_sigma_r_deg))
        self._fl.append([f, "gauge", None, True])
        self.counters["gauge_priors"] += 1

    def _solve_batch(self, new_values, batch: bool = True) -> bool:
        """The active factors solved in batch from the current estimates, then a fresh iSAM2 on the solution.
        False (and ``_last_error``) if either throws."""
        g = self._gtsam
        graph = g.NonlinearFactorGraph()
        active = [i for i, item in enumerate(self._fl) if item[3]]
        for i in active:
            graph.add(self._fl[i][0])
        init = g.Values()
        for i, X in enumerate(self.kf_est):
            if np.isfinite(X).all():
                init.insert(self._key(i), g.Pose3(_ortho(X)))
        if new_values is not None:
            for key in new_values.keys():
                if not init.exists(key):
                    init.insert(key, new_values.atPose3(key))
        try:
            result = g.LevenbergMarquardtOptimizer(graph, init).optimize() if batch else init
            isam = g.ISAM2(self._isam_params)
            res = isam.update(graph, result)
        except RuntimeError as e:
            self._last_error = e
            self.counters["graph_failures"] += 1
            return False
        self.isam = isam
        for i, j in zip(active, res.getNewFactorsIndices()):
            self._fl[i][2] = int(j)
        for i, item in enumerate(self._fl):
            if not item[3]:
                item[2] = None
        return True

    def _remove_factors(self, ids: list[int]) -> None:
        idx = [self._fl[i][2] for i in ids if self._fl[i][3] and self._fl[i][2] is not None]
        for i in ids:
            self._fl[i][3] = False
        if not idx:
            return
        try:
            self.isam.update(self._gtsam.NonlinearFactorGraph(), self._gtsam.Values(), idx)
        except RuntimeError as e:
            self._recover(e, [], None)

    def _gnss_sigma(self, fix: int) -> float | None:
        return self.p.gnss_sigma.get(int(fix))

    def _refresh(self) -> None:
        try:
            for _ in range(3):
                self.isam.update()
        except RuntimeError as e:
            self._recover(e, [], None)
        est = self._estimate()
        for i in range(len(self.kf_est)):
            if est.exists(self._key(i)):
                self.kf_est[i] = est.atPose3(self._key(i)).matrix()

    def _flush_points(self) -> None:
        for kf, parts in self._kf_pending.items():
            self.kf_points[kf] = voxel_filter(np.concatenate([self.kf_points[kf], *parts]), self.voxel)
        self._kf_pending = {}

    def _submap(self, k: int, half: int, up_to: int | None = None) -> np.ndarray:
        """Points of the keyframes around ``k`` (±``half``, not past ``up_to``) in k's frame, by odometry."""
        self._flush_points()
        hi = min(len(self.kf_odom) - 1 if up_to is None else up_to, k + half)
        lo = max(0, k - half)
        Oi = inv(self.kf_odom[k])
        parts = [_transform(self.kf_points[j], Oi @ self.kf_odom[j]) for j in range(lo, hi + 1) if len(self.kf_points[j])]
        return voxel_filter(np.concatenate(parts), self.voxel) if parts else np.empty((0, 3))

    def _pyramid(self, points: np.ndarray) -> list:
        """KISS-ICP voxel maps of ``points`` for coarse-to-fine registration: its neighbour search
        looks in the 27 voxels around a point, so a map reaches about one voxel; the coarse levels
        reach the drift a loop must bridge."""
        from kiss_icp.mapping import VoxelHashMap

        out = []
        for size in self._pyramid_sizes():
            # a voxel keeps its first points only: spread them by sampling at a third of the level first
            m = VoxelHashMap(size, 1e9, 27 if size > self.voxel else self.p.max_points_per_voxel)
            m.add_points(voxel_filter(points, size / 3.0) if size > self.voxel else points)
            out.append((size, m))
        return out

    def _pyramid_sizes(self) -> list[float]:
        sizes, s = [], max(self.voxel, self.p.loop_max_move)
        while s > self.voxel * 1.5:
            sizes.append(s)
            s /= 2.0
        return sizes + [self.voxel]

    def _align_submaps(self, source: np.ndarray, pyramid: list, target_tree, guess: np.ndarray):
        """Coarse-to-fine KISS-ICP registration over a map pyramid; (pose, inlier fraction)."""
        T = guess
        for size, target_map in pyramid:
            src = voxel_filter(source, size / 3.0) if size > self.voxel else source
            T = self._reg_loop.align_points_to_map(points=src, voxel_map=target_map, initial_guess=_ortho(T),
                                              max_correspondance_distance=size, kernel=size / 3.0)
        d, _ = target_tree.query(_transform(source, T), distance_upper_bound=self.inlier_m)
        return T, float(np.isfinite(d).mean()) if len(d) else 0.0

    def _try_loop(self, k: int) -> bool:
        from kiss_icp.mapping import VoxelHashMap
        from scipy.spatial import cKDTree

        p = self.p
        travel = np.asarray(self.kf_travel)
        older = np.nonzero(travel[: k + 1] <= travel[k] - p.loop_min_travel)[0]
        if len(older) == 0:
            return False
        pos = np.asarray([self.kf_est[i][:3, 3] for i in older])
        dist = np.linalg.norm(pos - self.kf_est[k][:3, 3], axis=1)
        near = older[dist <= p.loop_radius]
        if len(near) == 0:
            return False
        i = int(near[np.argmin(dist[dist <= p.loop_radius])])
        # the candidate's submap must not reach into the path that leads up to k
        last_old = int(older[-1])
        target = self._submap(i, p.loop_submap_kfs, up_to=last_old)
        source = self._submap(k, p.loop_submap_kfs, up_to=k)
        if len(target) < 3 * p.min_points or len(source) < 3 * p.min_points:
            return False
        tmap = self._pyramid(target)
        guess = inv(self.kf_est[i]) @ self.kf_est[k]
        T, frac = self._align_submaps(source, tmap, cKDTree(target), guess)
        if self._planar:
            T = _planar(T, guess[2, 3])
        moved = float(np.linalg.norm((inv(guess) @ T)[:3, 3]))
        if frac < p.loop_min_inlier_fraction or moved > p.loop_max_move:
            self.counters["loops_rejected"] += 1
            if log.isEnabledFor(logging.DEBUG):
                d0, _ = cKDTree(target).query(_transform(source, guess), distance_upper_bound=self.inlier_m)
                log.debug("loop %d → %d rejected: %.0f%% inliers (%.0f%% at the guess, %d/%d points, %.1f m apart), "
                          "moved %.2f m", k, i, 100 * frac, 100 * np.isfinite(d0).mean(), len(source), len(target),
                          float(np.linalg.norm(guess[:3, 3])), moved)
            return False
        if not self.add_loop(i, k, T):
            return False
        log.info("loop closed: keyframe %d onto %d (%.0f%% inliers, moved %.2f m)", k, i, 100 * frac, moved)
        return True

    def add_loop(self, i: int, k: int, T: np.ndarray) -> bool:
        """Close a loop: keyframe k seen from keyframe i at ``T`` (X_i⁻¹ X_k), behind a Cauchy kernel. Then the
        consistency check (``loop_check_chi2``): if obeying it raised the error of the rest of the graph by more
        than that, the graph had to bend odometry far past its σ — a false match — and the loop is taken out again
        (``loops_reverted``). True if it stays."""
        g, p = self._gtsam, self.p
        graph = g.NonlinearFactorGraph()
        graph.add(g.BetweenFactorPose3(self._key(i), self._key(k), g.Pose3(_ortho(T)),
                                       self._noise(p.loop_sigma_t, p.loop_sigma_r_deg, robust=True,
                                                   scan_plane_only=True)))
        if not self._closure(graph, "loop", f"loop {k} → {i}"):
            return False
        self.loops.append((int(i), int(k)))
        return True

    def _closure(self, graph, kind: str, what: str) -> bool:
        before = self._rest_error(self._estimate(), [])
        ids = self._update(graph, self._gtsam.Values(), kind)
        if not ids or not all(self._fl[j][3] for j in ids):
            return False
        try:
            for _ in range(2):
                self.isam.update()
        except RuntimeError as e:
            self._recover(e, [], None)
        rise = self._rest_error(self._estimate(), ids) - before
        self.last_closure_rise = rise
        if rise > self.p.loop_check_chi2:
            self.counters["loops_reverted"] += 1
            log.warning("%s taken out again: the rest of the graph's error rose by %.1f (> %.1f)", what, rise,
                        self.p.loop_check_chi2)
            self._remove_factors(ids)
            return False
        self.counters["loops_closed" if kind == "loop" else "prior_map_matches"] += 1
        return True

    def _rest_error(self, est, exclude: list[int]) -> float:
        """½ Σ whitened² of the graph's factors other than ``exclude`` at ``est`` (iSAM2's own copy of the active
        factors, in C++: a Python loop over them cost seconds a minute of log)."""
        total = float(self.isam.getFactorsUnsafe().error(est))
        return total - sum(float(self._fl[j][0].error(est)) for j in exclude if self._fl[j][3])

    def _try_prior_map(self, k: int) -> bool:
        p = self.p
        source = self._submap(k, p.loop_submap_kfs, up_to=k)
        if len(source) < 3 * p.min_points:
            return False
        T, frac = self._align_submaps(source, self._prior_map, self._prior_tree, self.kf_est[k])
        if self._planar:
            T = _planar(T, self.kf_est[k][2, 3])
        moved = float(np.linalg.norm((inv(self.kf_est[k]) @ T)[:3, 3]))
        if frac < p.loop_min_inlier_fraction or moved > p.loop_radius:
            log.debug("keyframe %d not on the prior map: %.0f%% inliers, moved %.2f m", k, 100 * frac, moved)
            return False
        log.debug("keyframe %d on the prior map: %.0f%% inliers, moved %.2f m", k, 100 * frac, moved)
        g = self._gtsam
        graph = g.NonlinearFactorGraph()
        graph.add(g.PriorFactorPose3(self._key(k), g.Pose3(_ortho(T)),
                                     self._noise(p.prior_map_sigma_t, p.loop_sigma_r_deg, robust=True,
                                                 scan_plane_only=True)))
        return self._closure(graph, "map", f"keyframe {k} on the prior map")

    # ------------------------------------------------------------ results
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (S,), poses (S, 4, 4)): every scan's current world pose."""
        if not self.t:
            return np.empty(0), np.empty((0, 4, 4))
        self._refresh()
        return self.scan_poses()

    def scan_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (S,), poses (S, 4, 4)) from the keyframe estimates as they stand (``kf_est``; no solver step: what a
        joint graph of several sessions wrote there stays)."""
        if not self.t:
            return np.empty(0), np.empty((0, 4, 4))
        poses = np.stack([self.kf_est[k] @ r @ w for k, r, w in zip(self.scan_kf, self.scan_rel, self.tilt)])
        return np.asarray(self.t), poses

    def keyframes(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), poses (K, 4, 4)): the keyframes' current world poses (what a correction publishes)."""
        first = {}
        for s, k in enumerate(self.scan_kf):
            first.setdefault(k, s)
        ts = np.asarray([self.t[first[k]] for k in range(len(self.kf_est)) if k in first])
        poses = np.stack([self.kf_est[k] @ self.scan_rel[first[k]] @ self.tilt[first[k]] for k in range(len(self.kf_est)) if k in first])
        return ts, poses

    def correction(self) -> np.ndarray:
        """World correction C = X_s · P_s⁻¹ at the latest scan: applied to a raw telemetry pose it
        gives the corrected one."""
        if not self.t:
            return np.eye(4)
        s = len(self.t) - 1
        return self.kf_est[self.scan_kf[s]] @ self.scan_rel[s] @ self.tilt[s] @ inv(self.prior[s])

    def map_points(self) -> np.ndarray:
        """The map: every keyframe's points at its current pose, world frame."""
        self._flush_points()
        parts = [_transform(pts, X) for pts, X in zip(self.kf_points, self.kf_est) if len(pts)]
        return np.concatenate(parts) if parts else np.empty((0, 3))


# ---------------------------------------------------------------- a recorded track

def run_track(track, params: SlamParams | None = None, prior_map: np.ndarray | None = None, key_char: str = "x"):
    """:class:`FieldSlam` over a recorded :class:`~aerotwin.field.importers.Track`, scan by scan as live: (the SLAM,
    the indices into ``track.scans`` of the scans it placed — a stale or duplicated one is not)."""
    slam = FieldSlam(params, prior_map, key_char=key_char)
    mount = pose_matrix(track.mount_offset, track.mount_rpy)
    tp = track.t
    prev = None
    kept = []
    for j, (ts, pts) in enumerate(track.scans):
        k = int(np.clip(np.searchsorted(tp, ts), 0, len(tp) - 1))
        if k > 0 and abs(tp[k - 1] - ts) < abs(tp[k] - ts):
            k -= 1
        lo = k if prev is None else min(prev + 1, k)
        res = slam.add_scan(ts, pts, pose_matrix(track.position[k], track.attitude[k]),
                            track.velocity[lo:k + 1].mean(axis=0), int(track.fix[k]), mount,
                            prior_age=abs(float(tp[k]) - float(ts)))
        if res.status not in ("stale", "failed"):
            kept.append(j)
        prev = k
    slam.trajectory()  # the solver's last steps into kf_est
    return slam, np.asarray(kept, int)


def corrected_track(track, slam: FieldSlam, kept: np.ndarray):
    """(the track with the telemetry the SLAM's keyframe estimates (``kf_est``) give, report); see
    :func:`slam_track`."""
    from dataclasses import replace

    st, poses = slam.scan_poses()
    tp = track.t
    if len(st) == 0:
        return track, {"counters": slam.counters, "poses": poses, "t": st, "map": np.empty((0, 3)),
                       "scan_index": np.asarray(kept, int)}
    C = np.stack([X @ inv(P) for X, P in zip(poses, slam.prior)])
    nearest = np.clip(np.searchsorted(st, tp), 0, len(st) - 1)
    lower = np.clip(nearest - 1, 0, len(st) - 1)
    nearest = np.where(np.abs(st[lower] - tp) < np.abs(st[nearest] - tp), lower, nearest)
    pos = np.empty_like(track.position)
    att = np.empty_like(track.attitude)
    vel = np.empty_like(track.velocity)
    for i, j in enumerate(nearest):
        T = C[j] @ pose_matrix(track.position[i], track.attitude[i])
        pos[i], att[i] = pose_parts(T)
        vel[i] = C[j][:3, :3] @ track.velocity[i]
    inside = (tp >= st[0]) & (tp <= st[-1])
    if inside.any():
        pos[inside], att[inside] = interpolate_poses(st, poses, tp[inside])
    att[:, 2] = np.unwrap(att[:, 2])
    report = {"counters": dict(slam.counters), "poses": poses, "t": st, "map": slam.map_points(), "slam": slam,
              "scan_index": np.asarray(kept, int)}
    return replace(track, position=pos, attitude=att, velocity=vel), report


def slam_track(track, params: SlamParams | None = None, prior_map: np.ndarray | None = None):
    """Run :class:`FieldSlam` over a recorded :class:`~aerotwin.field.importers.Track` (scan by scan,
    as live) and return (the track with corrected telemetry, report). Telemetry at a scan's time
    becomes the scan's final corrected pose; between the first and the last scan the other samples
    lie on the line between the poses of the scans around them (GNSS positions between scans carry
    metres of white noise); outside that span, and for the velocity, a sample gets the correction of
    the nearest scan. The report holds the counters, the scans' world poses and the map."""
    slam, kept = run_track(track, params, prior_map)
    out, report = corrected_track(track, slam, kept)
    c = slam.counters
    log.info("field SLAM: %d scans, %d keyframes, %d loops closed, %d refused, %d without returns, %d jumps",
             c["scans"], c["keyframes"], c["loops_closed"], c["icp_refused"], c["no_returns"], c["odometry_jumps"])
    return out, report


def slam_sessions(tracks, params: SlamParams | None = None, carry_correction: bool = False):
    """Separate sessions over one site, in flight order (the paper's Fig. 14 merge): each runs the
    SLAM with the map of those before it as its prior map, so it lands on them. ``carry_correction``:
    a session's telemetry is first moved by the previous session's final correction — right for
    parts of one recording, whose poses share one drifting odometry frame; independent GNSS flights
    leave it off. Returns (corrected tracks, reports)."""
    from dataclasses import replace

    out, reports, prior, C = [], [], None, np.eye(4)
    for tr in tracks:
        if carry_correction and not np.allclose(C, np.eye(4)):
            moved = [C @ pose_matrix(p, a) for p, a in zip(tr.position, tr.attitude)]
            pos = np.stack([T[:3, 3] for T in moved])
            att = rpy_from_rotation(np.stack([T[:3, :3] for T in moved]))
            att[:, 2] = np.unwrap(att[:, 2])
            tr = replace(tr, position=pos, attitude=att, velocity=tr.velocity @ C[:3, :3].T)
        a, rep = slam_track(tr, params, prior_map=prior)
        out.append(a)
        reports.append(rep)
        if len(rep["t"]):
            C = rep["slam"].correction() @ C
        prior = rep["map"] if prior is None else np.concatenate([prior, rep["map"]])
    return out, reports
