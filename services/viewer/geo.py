"""One scene from many sessions: world points of one geographic zero re-expressed around another."""

from __future__ import annotations

import numpy as np


def same_zero(a: tuple, b: tuple, tol_m: float = 1e-3) -> bool:
    """True when two zeros [lat, lon, h] are the same place to within ~tol_m (1e-8 deg is ~1 mm)."""
    return (abs(a[0] - b[0]) < tol_m * 1e-5 and abs(a[1] - b[1]) < tol_m * 1e-5 and abs(a[2] - b[2]) < tol_m)


def reframe(points: np.ndarray, from_zero: tuple, to_zero: tuple) -> np.ndarray:
    """ENU points around ``from_zero`` as ENU points around ``to_zero`` (WGS84, exact through ECEF).
    Returns the input unchanged when the two zeros are the same."""
    if same_zero(from_zero, to_zero):
        return points
    import pymap3d  # lazy: only needed when two sessions used different zeros

    p = np.asarray(points, dtype=np.float64)
    x, y, z = pymap3d.enu2ecef(p[:, 0], p[:, 1], p[:, 2], *from_zero)
    e, n, u = pymap3d.ecef2enu(x, y, z, *to_zero)
    return np.stack([e, n, u], axis=1).astype(points.dtype if points.dtype.kind == "f" else np.float64)
