"""The simulator: a pybullet city, a drone, a LiDAR with the paper's error sources, telemetry, and the
gymnasium environment ``aerotwin/DroneLidar-v0`` (its id and registration are the core's:
``aerotwin.core.env_id``; importing this package imports no pybullet or torch)."""

from aerotwin.core.env_id import ENV_ID, register

register()

__all__ = ["ENV_ID"]
