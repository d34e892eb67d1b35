"""aerotwin's wire contract: key expressions, typed messages, the msgpack codec, validation."""

from . import keys
from .codec import READABLE_VERSIONS, SCHEMA_VERSION, SchemaError, decode_array, encode_array, pack, unpack
from .messages import (ACTION_RESET, ACTIONS, MESSAGE_TYPES, Cmd, Health, MapPoints, MeshTile, Message, Scan, Step,
                       Telemetry, TrainerMetrics, Trajectory, decode_any)

__all__ = [
    "keys", "SCHEMA_VERSION", "READABLE_VERSIONS", "SchemaError", "encode_array", "decode_array", "pack", "unpack",
    "ACTIONS", "ACTION_RESET", "MESSAGE_TYPES", "Message", "Telemetry", "Scan", "Cmd", "Step", "MapPoints",
    "MeshTile", "TrainerMetrics", "Trajectory", "Health", "decode_any",
]
