"""The scenario every part shares: the default city, sensor, flight step and episode, and the world's
geographic zero. The sim service, the gym environment, the trainer's in-process envs and baselines, the
evaluation and the field adapters all read these defaults from here, so training over the bus and
in-process cannot silently diverge."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ScenarioParams:
    """Defaults of the shared scenario, each with its reason."""

    city_seed: int = 7
    """seed of the procedural city: one seed is one city, the same for every drone of a fleet."""
    city_size: float = 120.0
    """side of the procedural city, m: 3×3 blocks of 30 m with 10 m streets, crossed in ~60 steps of C_step."""
    ceiling: float = 50.0
    """top of the flyable volume, m: above the tallest building (40 m) with room to climb."""
    lidar: str = "paper"
    """LiDAR preset: the paper's Table 3 sensor, which the DQN is trained with (cheap to cast)."""
    noise: str = "ideal"
    """error profile: noise-free, so training sees the geometry only (noise is an evaluation concern)."""
    c_step: float = 2.0
    """C_step, m per action: a fraction of the paper LiDAR's 10 m range, so consecutive scans overlap."""
    radius: float = 0.5
    """drone radius for collisions, m: a small quadcopter with its propellers."""
    max_steps: int = 150
    """episode length, steps: the paper's episodes are 100–200 steps."""
    geo_zero: tuple = (35.0456, -85.3097, 210.0)
    """geographic zero (lat, lon deg, h m WGS84) of the world frame: Chattanooga, TN, the paper's site; the sim
    and the field adapters share it so their maps share a frame."""

    @property
    def bounds(self) -> tuple[float, float, float, float, float, float]:
        """The default procedural city's flyable box (xmin, ymin, zmin, xmax, ymax, zmax), m."""
        h = self.city_size / 2
        return (-h, -h, 0.0, h, h, self.ceiling)


SCENARIO = ScenarioParams()
