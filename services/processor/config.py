"""The processor's config: bus flags (ServiceConfig) plus the paper's open constants (docs/design.md §4.12)."""

from __future__ import annotations

from dataclasses import dataclass

from aerotwin.bus_schema.keys import ANY_FLEET, DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, option
from aerotwin.core.exploration_params import ExplorationParams

from .kalman import KalmanParams  # noqa: E402

EXPLORATION = ExplorationParams()
KALMAN = KalmanParams()


@dataclass
class ProcessorConfig(ServiceConfig):
    """aerotwin processor: Kalman smoothing, the novelty filter, reward and maps, the map store."""

    SERVICE = "processor"

    fleet: list[str] = option([ANY_FLEET], "fleets to serve (repeatable, comma-separated); '*' serves every fleet on the bus")
    shard: str = option("", "I/M: of the fleets seen, serve only those with crc32(fleet) mod M = I (M processors, "
                            "I = 0..M-1, split the fleets; '' = all). A fleet another live processor claimed first "
                            "is never served twice either way")
    training: bool = option(False, "the fleets are training fleets: one map per drone, reset every episode, not "
                                   "persisted (otherwise one shared, persisted map per mapping fleet)")
    store: str = option("var/store", "map store directory of mapping fleets ({store}/{fleet}/points.log); '' = none")
    fsync: bool = option(True, "fsync the store's records (survives power loss, not just kill -9; see --fsync-window-s)")
    fsync_window_s: float = option(0.2, "group commit: records are written before their points are published "
                                        "(kill -9 loses nothing published) and fsynced together at most this long "
                                        "after (a power loss can lose the last window's points); 0 = fsync before "
                                        "publishing (one fsync per group of queued scans, on a publishing thread)")
    delta_ob: float = option(EXPLORATION.delta_ob, "δ_ob, m: minimum spacing of map points (about a consumer LiDAR's range noise)")
    c_range: float = option(EXPLORATION.c_range, "C_range, m: useful range, farther points dropped; the paper LiDAR's 10 m, which the "
                                  "DQN is trained with (a deployed policy needs the maps it learned on)")
    n: int = option(EXPLORATION.n, "azimuth bins of the observation maps (11.25° each)")
    m: int = option(EXPLORATION.m, "Gall–Peters height bins (equal-area cells)")
    a: float = option(EXPLORATION.a, "Eq. 1's reward per point a (the reward's scale)")
    xi: float = option(EXPLORATION.xi, "Eq. 1's regression factor ξ (the paper's example)")
    delta_td: float = option(EXPLORATION.delta_td, "Eq. 1's threshold distance δ_td, m (the paper's example)")
    c_col: float = option(EXPLORATION.c_col, "collision penalty C_col (< 0): ~200 new points at 10 m, more than one scan brings")
    episode_steps: int = option(0, "a step with index ≥ this is truncated (set it to the sims' --episode-steps); "
                                   "0 = never (the sims' default: episodes end on collision or a reset cmd)")
    done_on_collision: bool = option(True, "a collision ends the episode (docs/design.md §4.4)")
    sigma_xy: float = option(KALMAN.sigma_xy, "telemetry horizontal σ per axis, m (consumer GPS 2.5 m CEP)")
    sigma_z: float = option(KALMAN.sigma_z, "telemetry vertical σ, m (barometer)")
    sigma_v: float = option(KALMAN.sigma_v, "telemetry velocity σ, m/s (GNSS Doppler)")
    accel_q: float = option(KALMAN.accel_q, "Kalman white-acceleration density, m²/s³ (a small drone's manoeuvres)")
    jump_m: float = option(KALMAN.jump_m, "telemetry farther than this from the filtered track is a glitch, m (≈12σ GPS)")
    cloud_chunk: int = option(200_000, "points per map/cloud reply chunk (~4.8 MB messages)")
    # Overload (docs/design.md §3.3: input faster than we serve meets a stated policy). A mapping fleet's map is
    # kept current: when scans arrive faster than they are placed, a drone's oldest waiting scans go first and its
    # newest is always placed. A training fleet drops nothing: its lock-step sims wait for each step.
    max_scans_per_drone: int = option(32, "mapping fleets: scans of one drone waiting at most; one more drops that "
                                          "drone's oldest waiting scan (counted; 2 s of a 10 Hz LiDAR with margin)")
    max_scan_age_s: float = option(2.0, "mapping fleets: a scan that waited longer than this is not placed, unless "
                                        "it is its drone's newest waiting scan (counted)")
    max_queue: int = option(4096, "messages waiting per fleet subscription at most; telemetry (never dropped: a "
                                  "scan is placed with the pose before it) and a training fleet's scans past it "
                                  "make the bus wait (back-pressure)")

    def exploration(self):
        return ExplorationParams(delta_ob=self.delta_ob, c_range=self.c_range, n=self.n, m=self.m, a=self.a,
                                 xi=self.xi, delta_td=self.delta_td, c_col=self.c_col)

    def kalman(self):
        return KalmanParams(sigma_xy=self.sigma_xy, sigma_z=self.sigma_z, sigma_v=self.sigma_v, accel_q=self.accel_q,
                            jump_m=self.jump_m)
