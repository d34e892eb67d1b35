"""The sim service's config: which city, which LiDAR and error model, how it steps."""

from __future__ import annotations

from dataclasses import dataclass

from aerotwin.bus_schema.keys import DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, option
from aerotwin.core.scenario import SCENARIO


@dataclass
class SimConfig(ServiceConfig):
    """aerotwin sim: a simulated drone with a LiDAR over a pybullet city, publishing telemetry and
    scans and flying the actions of its cmd topic."""

    SERVICE = "sim"

    fleet: str = option(DEFAULT_FLEET, "fleet (one world, one map); a training sim owns a fleet of its own")
    drone: str = option("d0", "drone name in the keys; several sims side by side need distinct fleet/drone pairs; "
                              "'auto' names the drone after the host (one per container with --scale sim=N)")
    city_seed: int = option(SCENARIO.city_seed, "seed of the procedural city: one seed is one city, the same for every drone of a fleet")
    city_file: str = option("", "fly a real city instead: a mesh (OBJ/PLY/GLB, z up, metres) or GeoJSON footprints")
    city_size: float = option(SCENARIO.city_size, "side of the procedural city (m): 3×3 blocks, crossed in ~60 steps of C_step")
    lidar: str = option(SCENARIO.lidar, "LiDAR preset (the paper's Table 3 by default: the DQN policy is trained with it)",
                        choices=("paper", "vlp16", "rplidar-a2", "os1-64"))
    map_lidar: str = option("", "a second, mapping LiDAR preset (e.g. vlp16) cast at every step beside --lidar; its "
                                "scans and the telemetry go to --map-fleet, so the twin maps with a real mapping "
                                "sensor while the policy keeps the maps it was trained on; '' = none",
                            choices=("", "paper", "vlp16", "rplidar-a2", "os1-64"))
    map_fleet: str = option("", "fleet of the --map-lidar stream (the twin's fleet); needed with --map-lidar")
    start_altitude: list[float] = option([4.0, 25.0], "range of start altitudes, m (a start is drawn in it; with "
                                                      "--altitude-lock the drone keeps it): the policy's training range")
    noise: str = option(SCENARIO.noise, "error model profile (Section 5); 'ideal' so training sees the geometry only",
                        choices=("ideal", "rtk", "sbas", "consumer-gps"))
    run: str = option("lockstep", "lockstep: one step per cmd (training, deployed policies); free: a fixed rate",
                      choices=("lockstep", "free"))
    rate: float = option(2.0, "free-running steps per second (wall clock): one C_step move + one scan each")
    altitude_lock: bool = option(False, "hold the start altitude: ±z actions hover (the paper's five-action option)")
    episode_steps: int = option(0, "start a new episode by itself after this many steps (0: only on a reset cmd)")
    seed: int = option(0, "seed of the start poses and the sensor noise (logged; a reset cmd may carry its own)")
    c_step: float = option(SCENARIO.c_step, "C_step, m per action: a fraction of the paper LiDAR's 10 m range, so scans overlap")
    speed: float = option(4.0, "cruise speed, m/s: a step of C_step lasts C_step/speed s of sim time")
    radius: float = option(SCENARIO.radius, "drone radius for collisions, m: a small quadcopter with its propellers")
    telemetry_hz: float = option(200.0, "telemetry samples per second of sim time (a flight controller's IMU/EKF rate)")
    republish_s: float = option(2.0, "lock-step: re-publish the latest scan after this long without a cmd, so a "
                                     "late-joining trainer gets going")
    geo_zero: list[float] = option(list(SCENARIO.geo_zero), "geographic zero lat,lon,h (deg, deg, m WGS84) of the "
                                                            "world frame")
    ray_threads: int = option(1, "no effect, kept so existing command lines parse: the sim casts its rays on its own "
                                 "grid of the city mesh in one thread (aerotwin.sim.raycast.MeshRayCaster), not pybullet's")
    export_city: str = option("", "write the city's ground-truth mesh to this PLY file (world ENU) and exit, for "
                                  "accuracy scoring; no bus")
    rangers: bool = option(True, "cast the drone's six obstacle rangers (aerotwin.core.rangers) with each scan and send "
                                 "them as Scan.ranges, for the policy's shield; off: a drone with the LiDAR alone")
    eval_truth: bool = option(True, "attach the ground-truth pose to scans/telemetry in the EVALUATION-ONLY fields")
