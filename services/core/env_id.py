"""The gymnasium environment's id, written once, and its registration by entry-point string.

Registering by string means the caller imports no sim code: ``gymnasium.make(ENV_ID)`` loads
``aerotwin.sim.env`` itself (the ``sim`` extra), so the trainer stays a leaf that only knows the id.
"""

from __future__ import annotations

ENV_ID = "aerotwin/DroneLidar-v0"
ENTRY_POINT = "aerotwin.sim.env:DroneLidarEnv"


def register() -> None:
    """Register ``aerotwin/DroneLidar-v0`` with gymnasium (idempotent; a no-op without gymnasium)."""
    try:
        import gymnasium
    except ImportError:  # the bus services run without gymnasium
        return
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)
