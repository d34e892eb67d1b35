"""Geodetic ↔ local ENU around a geographic zero, UTM, attitude frames and altitude zeroing.

Numpy in, numpy out; no bus. The world frame of aerotwin is local ENU in metres around the fleet's
geographic zero (lat0 deg, lon0 deg, h0 m, WGS84 ellipsoidal height), docs/design.md §2. pymap3d does
the geodetic ↔ ENU conversion; UTM (used by the Argoverse 2 and Boreas logs) is Krüger's series
(Karney 2011, "Transverse Mercator with an accuracy of a few nanometers", to third order in n:
sub-millimetre inside a zone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aerotwin.core.frames import rotation_zyx, rpy_from_rotation

# WGS84
_A = 6378137.0
_F = 1 / 298.257223563
_K0 = 0.9996  # UTM central scale factor
_E0 = 500000.0  # UTM false easting
_N0_SOUTH = 10000000.0


def geodetic_to_enu(lat, lon, h, geo_zero) -> np.ndarray:
    """WGS84 lat/lon (deg), ellipsoidal height (m) → (..., 3) local ENU metres around geo_zero."""
    import pymap3d

    lat0, lon0, h0 = (float(v) for v in geo_zero)
    e, n, u = pymap3d.geodetic2enu(np.asarray(lat, float), np.asarray(lon, float), np.asarray(h, float), lat0, lon0, h0)
    return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)


def enu_to_geodetic(enu, geo_zero) -> np.ndarray:
    """(..., 3) local ENU metres → (..., 3) lat deg, lon deg, ellipsoidal height m."""
    import pymap3d

    enu = np.asarray(enu, float)
    lat0, lon0, h0 = (float(v) for v in geo_zero)
    lat, lon, h = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], enu[..., 2], lat0, lon0, h0)
    return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(h)], axis=-1)


# ---------------------------------------------------------------- UTM (Krüger series)

def _kruger():
    n = _F / (2 - _F)
    a_hat = _A / (1 + n) * (1 + n**2 / 4 + n**4 / 64)
    alpha = (n / 2 - 2 * n**2 / 3 + 5 * n**3 / 16, 13 * n**2 / 48 - 3 * n**3 / 5, 61 * n**3 / 240)
    beta = (n / 2 - 2 * n**2 / 3 + 37 * n**3 / 96, n**2 / 48 + n**3 / 15, 17 * n**3 / 480)
    delta = (2 * n - 2 * n**2 / 3 - 2 * n**3, 7 * n**2 / 3 - 8 * n**3 / 5, 56 * n**3 / 15)
    return n, a_hat, alpha, beta, delta


def utm_zone_meridian(zone: int) -> float:
    return float(zone) * 6.0 - 183.0


def geodetic_to_utm(lat, lon, zone: int, north: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 lat/lon (deg) → UTM easting, northing (m) in the given zone."""
    n, a_hat, alpha, _, _ = _kruger()
    phi = np.radians(np.asarray(lat, float))
    lam = np.radians(np.asarray(lon, float) - utm_zone_meridian(zone))
    e = math.sqrt(_F * (2 - _F))
    t = np.sinh(np.arctanh(np.sin(phi)) - e * np.arctanh(e * np.sin(phi)))
    xi_p = np.arctan2(t, np.cos(lam))
    eta_p = np.arctanh(np.sin(lam) / np.sqrt(1 + t**2))
    xi, eta = xi_p.copy(), eta_p.copy()
    for j, a in enumerate(alpha, start=1):
        xi = xi + a * np.sin(2 * j * xi_p) * np.cosh(2 * j * eta_p)
        eta = eta + a * np.cos(2 * j * xi_p) * np.sinh(2 * j * eta_p)
    easting = _E0 + _K0 * a_hat * eta
    northing = _K0 * a_hat * xi + (0.0 if north else _N0_SOUTH)
    return easting, northing


def utm_to_geodetic(easting, northing, zone: int, north: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """UTM easting, northing (m) in a zone → WGS84 lat, lon (deg)."""
    n, a_hat, _, beta, delta = _kruger()
    xi = (np.asarray(northing, float) - (0.0 if north else _N0_SOUTH)) / (_K0 * a_hat)
    eta = (np.asarray(easting, float) - _E0) / (_K0 * a_hat)
    xi_p, eta_p = xi.copy(), eta.copy()
    for j, b in enumerate(beta, start=1):
        xi_p = xi_p - b * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        eta_p = eta_p - b * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
    chi = np.arcsin(np.sin(xi_p) / np.cosh(eta_p))
    phi = chi.copy()
    for j, d in enumerate(delta, start=1):
        phi = phi + d * np.sin(2 * j * chi)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    return np.degrees(phi), np.degrees(lam) + utm_zone_meridian(zone)


def utm_zone_of(lon: float) -> int:
    return int((float(lon) + 180.0) // 6.0) + 1


# ---------------------------------------------------------------- attitude

# A vector in NED is T·(vector in ENU) and vice versa; FRD body ↔ FLU body flips y and z.
_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def ned_to_enu(v) -> np.ndarray:
    """(..., 3) north, east, down → east, north, up (also for velocities)."""
    return np.asarray(v, float) @ _NED_ENU.T


def attitude_ned_to_enu(rpy_ned) -> np.ndarray:
    """Aerospace attitude (body FRD in local NED: MAVLink ATTITUDE) → ours (body FLU in local ENU), both Z·Y·X."""
    R_ned_frd = rotation_zyx(rpy_ned)
    R_enu_flu = _NED_ENU @ R_ned_frd @ _FRD_FLU
    return rpy_from_rotation(R_enu_flu)


def quaternion_to_rotation(q_wxyz) -> np.ndarray:
    """(..., 4) unit quaternions w, x, y, z → (..., 3, 3) rotation matrices."""
    q = np.asarray(q_wxyz, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def utm_grid_rotation(easting, northing, zone: int, geo_zero, north: bool = True) -> np.ndarray:
    """Angle (rad, counter-clockwise about up) from the UTM grid's east axis to the local ENU east
    axis at each point, found numerically from two nearby grid points (so no sign convention of the
    meridian convergence can go wrong): a heading against the grid plus this is against ENU."""
    e = np.asarray(easting, float)
    n = np.asarray(northing, float)
    lat0, lon0 = utm_to_geodetic(e, n, zone, north)
    lat1, lon1 = utm_to_geodetic(e + 1.0, n, zone, north)
    a = geodetic_to_enu(lat0, lon0, np.zeros_like(e), geo_zero)
    b = geodetic_to_enu(lat1, lon1, np.zeros_like(e), geo_zero)
    d = b - a
    return np.arctan2(d[..., 1], d[..., 0])


# ---------------------------------------------------------------- altitude zeroing

@dataclass
class AltitudeZero:
    """The operator's one-time altitude zeroing: with the drone on its take-off spot, whose true
    height is ``ground_height`` (m, WGS84), the measured altitude there defines the offset added to
    every later measurement. Barometers and consumer GNSS heights are biased by metres; a bias
    that stays constant over a flight is removed this way."""

    ground_height: float
    offset: float | None = None

    @property
    def zeroed(self) -> bool:
        return self.offset is not None

    def zero(self, measured_height: float) -> float:
        self.offset = float(self.ground_height) - float(measured_height)
        return self.offset

    def apply(self, measured_height):
        if self.offset is None:
            raise RuntimeError("altitude not zeroed yet")
        return np.asarray(measured_height, float) + self.offset
