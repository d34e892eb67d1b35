"""Point colours: by height on a fixed ramp, or by source drone from a fixed palette (numpy in, uint8 out)."""

from __future__ import annotations

import numpy as np

# A perceptually ordered ramp (dark blue → cyan → green → yellow → red), anchors of the "turbo" family.
_RAMP = np.array([[48, 18, 59], [70, 107, 227], [40, 188, 235], [50, 241, 151], [164, 252, 60],
                  [237, 208, 58], [251, 128, 34], [208, 47, 5], [122, 4, 3]], dtype=np.float64)

# Ten well-separated colours (matplotlib's tab10), one per drone in order of first appearance, then repeating.
PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]], dtype=np.uint8)


def height_colors(z: np.ndarray, z_min: float, z_max: float) -> np.ndarray:
    """(N,3) uint8: z clipped to [z_min, z_max] and interpolated linearly along the ramp."""
    span = max(float(z_max) - float(z_min), 1e-9)
    s = np.clip((np.asarray(z, dtype=np.float64) - z_min) / span, 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(s.astype(np.int64), len(_RAMP) - 2)
    f = (s - i)[:, None]
    return np.rint(_RAMP[i] * (1.0 - f) + _RAMP[i + 1] * f).astype(np.uint8)


def drone_colors(drone_index: np.ndarray) -> np.ndarray:
    return PALETTE[np.asarray(drone_index, dtype=np.int64) % len(PALETTE)]


def drone_color(index: int) -> tuple[int, int, int]:
    return tuple(int(c) for c in PALETTE[index % len(PALETTE)])  # type: ignore[return-value]
