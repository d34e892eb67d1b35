"""The simulator core: a city, a drone, a LiDAR and an error model, numpy in and out (no bus).

    sim = Simulator(generate_city(7), preset("paper"), profile("ideal"), seed=1)
    first = sim.reset()                 # Frame: the first scan of the episode
    telemetry, frame = sim.step(0)      # +x: the motion's telemetry, then the scan at the new pose

The scan is taken from the true pose; telemetry carries the measured (noisy) pose and, in a
separate evaluation field, the truth. :meth:`Simulator.world_points` places a scan with a given pose (``frames.scan_to_world``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aerotwin.core.frames import rotate, rotation_zyx
from aerotwin.core.lidar import LidarPattern, unit_vectors
from aerotwin.core.noise import NoiseProfile
from aerotwin.core.rangers import RANGERS, RangerParams

from .city import BulletScene, CityMesh
from .drone import Drone, DroneParams
from .raycast import MeshRayCaster

_PHASES = 64  # distinct LiDAR phases / attitudes kept (a step's fixed duration makes a few recur)


@dataclass
class Telemetry:
    """Telemetry samples of one step (K samples at the telemetry rate)."""

    t: np.ndarray  # (K,)
    position: np.ndarray  # (K, 3) measured
    attitude: np.ndarray  # (K, 3) measured
    velocity: np.ndarray  # (K, 3) measured
    truth_position: np.ndarray  # (K, 3)
    truth_attitude: np.ndarray  # (K, 3)


@dataclass
class Frame:
    """One scan: points in the sensor frame (misses dropped) and the step it closes."""

    t: float
    points: np.ndarray  # (N, 3) float32, sensor frame
    truth_pose: np.ndarray  # (6,) x, y, z, roll, pitch, yaw at capture
    measured_position: np.ndarray  # (3,) the telemetry at capture time
    measured_attitude: np.ndarray  # (3,)
    episode: int
    step: int
    collision: bool
    reset: bool
    telemetry: Telemetry | None = None  # the samples that lead up to this scan (one at a reset)
    ranges: np.ndarray | None = None  # (6, Z) float32: the obstacle rangers' reading at capture (+inf: no return)


class LidarScanner:
    """One LiDAR on the simulator's drone: its pattern cast from the drone's true pose, through the sim's error
    model. The sim's own LiDAR is one; a second one (a mapping sensor beside the policy's) is another."""

    def __init__(self, sim: "Simulator", lidar: LidarPattern):
        self.sim, self.lidar = sim, lidar
        self._az0, self._el = lidar.angles()
        self._phase, self._turns = None, {}
        self._turn(0.0)
        self._mount_offset = np.asarray(lidar.mount_offset, float)
        self._r_mount = rotation_zyx(lidar.mount_rpy)

    def _turn(self, phase: float) -> None:
        """The nominal beam directions (sensor frame) of a rotation turned by ``phase`` rad. A step lasts a fixed
        sim time, so a few phases recur: each one's directions are kept (at most ``_PHASES`` of them)."""
        if phase != self._phase:
            got = self._turns.get(phase)
            if got is None:
                if len(self._turns) >= _PHASES:
                    self._turns.clear()
                az = self._az0 + phase
                dirs = unit_vectors(az, self._el)
                got = self._turns[phase] = [az, dirs, dirs.astype(np.float32), b"", None]
            self._phase, self._turn_state = phase, got
            self._az, self._dirs, self._dirs32 = got[0], got[1], got[2]

    def scan(self, rng: np.random.Generator) -> np.ndarray:
        """One rotation from the true pose: returns in the sensor frame, (N, 3) float32, misses dropped (the
        columns turned by the firing phase since the episode's start, :meth:`LidarPattern.azimuth_phase`: a seed
        gives the same episode whenever it starts)."""
        lid, noise, drone = self.lidar, self.sim.noise, self.sim.drone
        self._turn(lid.azimuth_phase(drone.t - self.sim.episode_t0))
        r_wb = self.sim.rotation(drone.attitude)
        r_ws = r_wb @ self._r_mount
        origin = drone.position + r_wb @ self._mount_offset
        if noise.sigma_theta > 0.0:  # each beam leaves at its own perturbed angle
            rays = rotate(unit_vectors(*noise.beam_angles(rng, self._az, self._el)), r_ws * lid.range_m)
        else:  # the rays in the world frame only change with the attitude (and the phase): keep them
            st, key = self._turn_state, r_ws.tobytes()
            if st[3] != key:
                st[3], st[4] = key, rotate(self._dirs, r_ws * lid.range_m)
            rays = st[4]
        frac = self.sim.caster.cast(origin, rays + origin)
        hit = frac < 1.0
        if lid.min_range_m > 0.0:
            hit &= frac >= lid.min_range_m / lid.range_m
        d_meas = noise.measure_range(rng, frac[hit] * lid.range_m).astype(np.float32)
        return self._dirs32[hit] * d_meas[:, None]


class Simulator:
    def __init__(self, city: CityMesh, lidar: LidarPattern, noise: NoiseProfile, drone: DroneParams = DroneParams(),
                 seed: int = 0, altitude_lock: bool = False, ray_threads: int = 1,
                 rangers: RangerParams | None = RANGERS):
        self.city, self.lidar, self.noise = city, lidar, noise
        self.rangers = rangers
        self._ranger_rays = None if rangers is None else rangers.rays.reshape(-1, 3)
        self.scene = BulletScene(city)
        self.drone = Drone(self.scene, city.bounds, drone, altitude_lock)
        # the city's own grid, not pybullet's rayTestBatch: the same first hits at ~1/20 of the time (raycast.py)
        self.caster = MeshRayCaster(city.vertices, city.triangles)
        self.rng = np.random.default_rng(seed)
        self.scanner = LidarScanner(self, lidar)
        self._mount_offset = np.asarray(lidar.mount_offset, float)
        self._r_mount = rotation_zyx(lidar.mount_rpy)
        self._rotations: dict[bytes, np.ndarray] = {}
        self._ranger_world: tuple[bytes, np.ndarray] | None = None
        self.episode = 0
        self.step_index = 0
        self.episode_t0 = 0.0  # sim time of the episode's start: the LiDAR's firing phase counts from it
        self.last_frame: Frame | None = None

    def rotation(self, rpy: np.ndarray) -> np.ndarray:
        """``rotation_zyx(rpy)``, kept per attitude (the drone flies level and never yaws: a handful recur)."""
        key = np.asarray(rpy, np.float64).tobytes()
        r = self._rotations.get(key)
        if r is None:
            if len(self._rotations) >= _PHASES:
                self._rotations.clear()
            r = self._rotations[key] = rotation_zyx(rpy)
        return r

    # -- episodes
    def reset(self, seed: int | None = None, start: np.ndarray | None = None) -> Frame:
        """A new episode from a collision-free start; returns its first scan (``reset=True``, step 0)."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.drone.reset(self.rng, start)
        self.episode += 1
        self.step_index = 0
        self.episode_t0 = self.drone.t
        return self._capture(collision=False, reset=True)

    def step(self, action: int) -> tuple[Telemetry, Frame]:
        """Fly one action, then scan. Raises ValueError for an action outside ``bus_schema.ACTIONS``."""
        motion = self.drone.step(action)
        k = len(motion.t)
        truth_att = np.repeat(self.drone.attitude[None], k, axis=0)
        tel = Telemetry(motion.t, self.noise.measure_position(self.rng, motion.position),
                        self.noise.measure_attitude(self.rng, truth_att),
                        self.noise.measure_velocity(self.rng, motion.velocity), motion.position, truth_att)
        self.step_index += 1
        frame = self._capture(collision=motion.collision, reset=False, tel=tel)
        return tel, frame

    def telemetry_now(self) -> Telemetry:
        """One telemetry sample at the current pose (for a node that has nothing else to say)."""
        x, a = self.drone.position[None], self.drone.attitude[None]
        return Telemetry(np.array([self.drone.t]), self.noise.measure_position(self.rng, x),
                         self.noise.measure_attitude(self.rng, a), self.noise.measure_velocity(self.rng, np.zeros((1, 3))),
                         x.copy(), a.copy())

    # -- the LiDAR
    def scan_points(self) -> np.ndarray:
        """One rotation from the true pose: returns in the sensor frame, (N, 3) float32, misses dropped."""
        return self.scanner.scan(self.rng)

    def range_obstacles(self) -> np.ndarray | None:
        """The obstacle rangers' reading from the true pose (:mod:`aerotwin.core.rangers`): (6, Z) float32 distances
        from the drone's centre, +inf where nothing lies within range; None without rangers."""
        if self.rangers is None:
            return None
        key = self.drone.attitude.tobytes()
        if self._ranger_world is None or self._ranger_world[0] != key:
            self._ranger_world = key, self._ranger_rays @ self.rotation(self.drone.attitude).T * self.rangers.range_m
        rays = self._ranger_world[1]
        x = self.drone.position
        frac = self.caster.cast(x, x + rays)
        out = np.where(frac < 1.0, frac * self.rangers.range_m, np.inf).astype(np.float32)
        return out.reshape(6, -1)

    def _capture(self, collision: bool, reset: bool, tel: Telemetry | None = None) -> Frame:
        pts = self.scan_points()
        if tel is None:
            tel = self.telemetry_now()
        frame = Frame(self.drone.t, pts, np.concatenate([self.drone.position, self.drone.attitude]),
                      tel.position[-1].copy(), tel.attitude[-1].copy(), self.episode, self.step_index, collision,
                      reset, tel, self.range_obstacles())
        self.last_frame = frame
        return frame

    def world_points(self, frame: Frame, truth: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The frame's points in the world, placed with the measured pose (or the truth)."""
        pos, att = (frame.truth_pose[:3], frame.truth_pose[3:]) if truth else (frame.measured_position,
                                                                               frame.measured_attitude)
        # frames.scan_to_world and sensor_origin, with this sim's rotations kept (the same arithmetic)
        rb = self.rotation(att)
        origin = np.asarray(pos, np.float64).reshape(3) + rb @ self._mount_offset
        pts = rotate(np.asarray(frame.points, np.float64).reshape(-1, 3), rb @ self._r_mount) + origin
        return pts.astype(np.float32), origin

    def close(self) -> None:
        self.scene.close()


def make_simulator(city_seed: int = 7, city_file: str = "", city_size: float = 120.0, lidar: str = "paper",
                   noise: str = "ideal", c_step: float = 2.0, speed: float = 4.0, radius: float = 0.5,
                   telemetry_hz: float = 200.0, seed: int = 0, altitude_lock: bool = False,
                   ray_threads: int = 1, geo_zero: tuple | None = None,
                   start_altitude: tuple = DroneParams.start_altitude, rangers: bool = True) -> Simulator:
    """The one factory from plain values (the node passes its config's fields, the env its kwargs).
    ``geo_zero`` places GeoJSON footprints (lon/lat) in the fleet's local frame; ``rangers`` off: a drone
    without the obstacle rangers (frames carry no ``ranges``)."""
    from pathlib import Path

    from aerotwin.core.lidar import preset
    from aerotwin.core.noise import profile

    from .city import generate_city, load_city

    if city_file:
        geo = Path(city_file).suffix.lower() in (".geojson", ".json")
        city = load_city(city_file, **({"geo_zero": tuple(geo_zero)} if geo and geo_zero is not None else {}))
    else:
        city = generate_city(city_seed, size=city_size)
    params = DroneParams(c_step=c_step, radius=radius, speed=speed, telemetry_hz=telemetry_hz,
                         start_altitude=tuple(start_altitude))
    return Simulator(city, preset(lidar), profile(noise), params, seed=seed, altitude_lock=altitude_lock,
                     ray_threads=ray_threads, rangers=RANGERS if rangers else None)
