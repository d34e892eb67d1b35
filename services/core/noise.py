"""The error model of the paper's Section 5 (docs/design.md §4.11) as named, cited profiles.

Every σ is one standard deviation of a zero-mean Gaussian, drawn independently per sample (white):

* GNSS σ_x, σ_y and barometer (or RTK) σ_z perturb the measured position in telemetry;
* σ_roll, σ_pitch, σ_yaw perturb the measured attitude in telemetry;
* σ_v perturbs the measured velocity;
* σ_θ is the beam-pointing error: the beam leaves at (azimuth, elevation) + N(0, σ_θ) each while the
  encoder reports the nominal angles, so the point is reported along the nominal direction;
* σ_d is the range error, added along the beam.

The scan itself is always measured from the *true* pose (that is what a LiDAR does); the processor
places it with the *measured* pose, so the pose errors reach the map exactly as in the
georeferencing equation p = x + R(roll, pitch, yaw) · d · u(θ).

Datasheet figures are converted to a per-axis 1σ: a horizontal CEP (50 % circle) of a circular
Gaussian is 1.1774 σ; a horizontal 2D RMS is √2 σ; an angular resolution step q gives the
quantisation σ = q / √12.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

_CEP = 1.1774  # CEP / σ of a circular 2D Gaussian (√(2 ln 2))


@dataclass(frozen=True)
class NoiseProfile:
    """1σ of every error source (metres, radians, m/s) and the NMEA GGA fix code telemetry reports."""

    sigma_x: float = 0.0
    sigma_y: float = 0.0
    sigma_z: float = 0.0
    sigma_roll: float = 0.0
    sigma_pitch: float = 0.0
    sigma_yaw: float = 0.0
    sigma_theta: float = 0.0
    sigma_d: float = 0.0
    sigma_v: float = 0.0
    drift_t: float = 0.0  # odometry: σ of the position error added per metre travelled (fraction), see OdometryDrift
    drift_yaw: float = 0.0  # odometry: heading random walk, rad per √m travelled
    fix: int = 4
    name: str = "custom"

    @property
    def position_sigma(self) -> np.ndarray:
        return np.array([self.sigma_x, self.sigma_y, self.sigma_z])

    @property
    def attitude_sigma(self) -> np.ndarray:
        return np.array([self.sigma_roll, self.sigma_pitch, self.sigma_yaw])

    # -- sampling (all draws from the caller's generator)
    def measure_position(self, rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
        truth = np.asarray(truth, float)
        return truth + rng.normal(size=truth.shape) * self.position_sigma

    def measure_attitude(self, rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
        truth = np.asarray(truth, float)
        return truth + rng.normal(size=truth.shape) * self.attitude_sigma

    def measure_velocity(self, rng: np.random.Generator, truth: np.ndarray) -> np.ndarray:
        truth = np.asarray(truth, float)
        return truth + rng.normal(size=truth.shape) * self.sigma_v

    def beam_angles(self, rng: np.random.Generator, az: np.ndarray, el: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The angles the beams really leave at (nominal + pointing error)."""
        if self.sigma_theta == 0.0:
            return az, el
        return az + rng.normal(0.0, self.sigma_theta, az.shape), el + rng.normal(0.0, self.sigma_theta, el.shape)

    def measure_range(self, rng: np.random.Generator, d: np.ndarray) -> np.ndarray:
        if self.sigma_d == 0.0:
            return d
        return d + rng.normal(0.0, self.sigma_d, d.shape)


_deg = np.deg2rad

PROFILES: dict[str, NoiseProfile] = {
    # No error at all: the ground truth, for tests and for training where noise only slows learning.
    "ideal": NoiseProfile(fix=4, name="ideal"),
    # Survey platform (DJI M300 RTK class with a Zenmuse L1 / Livox Avia):
    #  - DJI D-RTK 2 datasheet: positioning accuracy 1 cm + 1 ppm horizontal, 2 cm + 1 ppm vertical (RMS)
    #    → σ_x = σ_y = 0.01 / √2, σ_z = 0.02 m;
    #  - DJI Zenmuse L1 datasheet, IMU attitude accuracy (real-time): yaw 0.3°, pitch/roll 0.05°;
    #  - Livox Avia datasheet: range precision 2 cm (1σ @ 20 m), angular precision < 0.05° (1σ);
    #  - u-blox ZED-F9P datasheet: velocity accuracy 0.05 m/s.
    "rtk": NoiseProfile(sigma_x=0.01 / np.sqrt(2), sigma_y=0.01 / np.sqrt(2), sigma_z=0.02,
                        sigma_roll=_deg(0.05), sigma_pitch=_deg(0.05), sigma_yaw=_deg(0.3),
                        sigma_theta=_deg(0.05), sigma_d=0.02, sigma_v=0.05, fix=4, name="rtk"),
    # GNSS with SBAS (WAAS/EGNOS) and a barometer, a mid-grade AHRS and a VLP-16:
    #  - u-blox NEO-M8N datasheet: horizontal accuracy SBAS 2.0 m CEP → σ = 2.0 / 1.1774 m per axis;
    #  - barometer: Bosch BMP388 datasheet relative accuracy ±0.08 hPa ≈ ±0.66 m, taken as ±2σ → σ_z 0.33 m;
    #  - Xsens MTi-630 AHRS datasheet: roll/pitch 0.2°, heading 1° (RMS);
    #  - Velodyne VLP-16 datasheet: range accuracy ±3 cm typical (σ_d 0.03 m); 0.2° azimuth steps
    #    at 10 Hz → σ_θ = 0.2° / √12; u-blox M8 velocity accuracy 0.05 m/s.
    "sbas": NoiseProfile(sigma_x=2.0 / _CEP, sigma_y=2.0 / _CEP, sigma_z=0.33,
                         sigma_roll=_deg(0.2), sigma_pitch=_deg(0.2), sigma_yaw=_deg(1.0),
                         sigma_theta=_deg(0.2) / np.sqrt(12), sigma_d=0.03, sigma_v=0.05, fix=2, name="sbas"),
    # The paper's field platform (DJI M100 + RPLIDAR A2 + plain GPS):
    #  - u-blox NEO-M8N datasheet: horizontal accuracy GPS 2.5 m CEP → σ = 2.5 / 1.1774 m per axis;
    #  - DJI Matrice 100 spec: hovering accuracy (GPS mode) vertical 0.5 m (barometer) → σ_z 0.5 m;
    #  - Xsens MTi-3 AHRS datasheet: roll/pitch 0.5° (dynamic), yaw 2°;
    #  - Slamtec RPLIDAR A2M8 datasheet: accuracy 1 % of range up to 3 m (≈ 3 cm at 3 m; σ_d 0.05 m
    #    over its working range), angular resolution 0.45° → σ_θ = 0.45° / √12; velocity 0.05 m/s.
    "consumer-gps": NoiseProfile(sigma_x=2.5 / _CEP, sigma_y=2.5 / _CEP, sigma_z=0.5,
                                 sigma_roll=_deg(0.5), sigma_pitch=_deg(0.5), sigma_yaw=_deg(2.0),
                                 sigma_theta=_deg(0.45) / np.sqrt(12), sigma_d=0.05, sigma_v=0.05, fix=1,
                                 name="consumer-gps"),
    # Dead reckoning without a GNSS fix (fix 0): positions and heading integrate the motion with errors
    # that grow with the distance travelled — the "odometry drift" of wheel or visual-inertial odometry.
    #  - VIO class: ~1 % of the distance travelled (the drift figures of the EuRoC/TUM-VI evaluations,
    #    Delmerico & Scaramuzza, ICRA 2018), as drift_t 0.01 per metre;
    #  - heading random walk 0.3° per √m (a gyro-integrated heading without a magnetometer);
    #  - the LiDAR and the AHRS roll/pitch as consumer-gps (RPLIDAR A2 class, Xsens MTi-3).
    "odometry-drift": NoiseProfile(sigma_roll=_deg(0.5), sigma_pitch=_deg(0.5),
                                   sigma_theta=_deg(0.45) / np.sqrt(12), sigma_d=0.05, sigma_v=0.05,
                                   drift_t=0.01, drift_yaw=_deg(0.3), fix=0, name="odometry-drift"),
}


class OdometryDrift:
    """The drift part of a profile, as dead reckoning measures it: each step's true motion (in the
    previous true body frame) is measured with a translation error of σ = ``drift_t`` · |step| per
    axis and a heading error of σ = ``drift_yaw`` · √|step|, and integrated. ``measure(truth)``
    takes true poses in order and returns the measured ones (position, attitude); the first equals
    the truth. State lives in the object; draws come from the caller's generator."""

    def __init__(self, noise: NoiseProfile, rng: np.random.Generator):
        self.noise, self.rng = noise, rng
        self._truth: tuple[np.ndarray, float] | None = None
        self._meas: tuple[np.ndarray, float] | None = None

    def measure(self, position: np.ndarray, yaw: float) -> tuple[np.ndarray, float]:
        position = np.asarray(position, float)
        if self._truth is None:
            self._truth, self._meas = (position.copy(), float(yaw)), (position.copy(), float(yaw))
            return position.copy(), float(yaw)
        (p0, y0), (m0, my0) = self._truth, self._meas
        step = position - p0
        c, s = np.cos(y0), np.sin(y0)
        local = np.array([c * step[0] + s * step[1], -s * step[0] + c * step[1], step[2]])  # previous true body axes
        d = float(np.linalg.norm(step))
        local = local + self.rng.normal(size=3) * self.noise.drift_t * d
        dyaw = float(yaw - y0) + self.rng.normal() * self.noise.drift_yaw * np.sqrt(d)
        c, s = np.cos(my0), np.sin(my0)
        m = m0 + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])
        self._truth, self._meas = (position.copy(), float(yaw)), (m, my0 + dyaw)
        return m.copy(), my0 + dyaw


def profile(name: str, **overrides) -> NoiseProfile:
    """A profile by name, with optional σ overrides (``profile('rtk', sigma_d=0.0)``)."""
    try:
        base = PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown noise profile {name!r}; choose from {sorted(PROFILES)}") from None
    return replace(base, **overrides) if overrides else base
