"""The simulator: a pybullet city, a drone, a LiDAR with the paper's error sources, telemetry, and the
gymnasium environment ``aerotwin/DroneLidar-v0`` (registered here by entry-point string, so importing
this package does not import pybullet, torch or the processor)."""

ENV_ID = "aerotwin/DroneLidar-v0"


def _register() -> None:
    try:
        import gymnasium
    except ImportError:  # the bus service runs without gymnasium
        return
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="aerotwin.sim.env:DroneLidarEnv")


_register()
