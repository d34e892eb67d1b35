"""Point colours: by height on a fixed ramp, or by source drone from a fixed palette (numpy in, uint8 out)."""

from __future__ import annotations

import numpy as np

# A perceptually ordered ramp (dark blue → cyan → green → yellow → red), anchors of the "turbo" family.
_RAMP = np.array([[48, 18, 59], [70, 107, 227], [40, 188, 235], [50, 241, 151], [164, 252, 60],
                  [237, 208, 58], [251, 128, 34], [208, 47, 5], [122, 4, 3]], dtype=np.float64)

# Ten well-separated colours (matplotlib's tab10), one per drone in order of first appearance, then repeating.
PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]], dtype=np.uint8)


LUT_SIZE = 1024
"""Height steps of the ramp lookup table: 1/1024 of the height range (4 cm over 40 m), invisible on screen."""


def _ramp_lut(n: int = LUT_SIZE) -> np.ndarray:
    s = np.linspace(0.0, len(_RAMP) - 1, n)
    i = np.minimum(s.astype(np.int64), len(_RAMP) - 2)
    f = (s - i)[:, None]
    return np.rint(_RAMP[i] * (1.0 - f) + _RAMP[i + 1] * f).astype(np.uint8)


_LUT = _ramp_lut()


def height_colors(z: np.ndarray, z_min: float, z_max: float) -> np.ndarray:
    """(N,3) uint8: z clipped to [z_min, z_max] and interpolated linearly along the ramp (via a lookup table)."""
    span = max(float(z_max) - float(z_min), 1e-9)
    scale = (LUT_SIZE - 1) / span
    idx = np.clip((np.asarray(z, dtype=np.float32) - np.float32(z_min)) * np.float32(scale) + 0.5, 0, LUT_SIZE - 1)
    return _LUT[idx.astype(np.intp)]


def drone_colors(drone_index: np.ndarray) -> np.ndarray:
    return PALETTE[np.asarray(drone_index, dtype=np.int64) % len(PALETTE)]


def drone_color(index: int) -> tuple[int, int, int]:
    return tuple(int(c) for c in PALETTE[index % len(PALETTE)])  # type: ignore[return-value]
