"""The paper's Section 5 (docs/design.md §4.11): how the eight error sources reach a map point.

Georeferencing equation, world point of one return:

    p = x + R(roll, pitch, yaw) · (o + R_m · d · u(θ, φ)),   u = (cos φ cos θ, cos φ sin θ, sin φ)

with x the drone position, R its attitude (Z·Y·X), o and R_m the LiDAR mount, d the range and
(θ, φ) the beam's azimuth and elevation in the sensor frame (φ = 0 for a 2D LiDAR). The eight σ's:
σ_x, σ_y, σ_z (GNSS, barometer), σ_roll, σ_pitch, σ_yaw (attitude), σ_θ (beam pointing, on both
angles as in the sim), σ_d (range).

* :func:`propagate` — first-order per-point propagation Σ_p = J · diag(σ²) · Jᵀ with the analytic
  Jacobian J = ∂p/∂(x, y, z, roll, pitch, yaw, θ, φ, d); σ_tx, σ_ty, σ_tz = √diag Σ_p.
* :func:`monte_carlo` — the check: the sim's own noise model (``aerotwin.core.noise``) draws
  measured poses, beam errors and ranges; the processor's own ``scan_to_world`` places the point;
  the spread of the placed points is measured.
* :func:`paper_eqs` — the paper's Eqs. 13–17, a scalar approximation for a horizontal scan plane,
  read as: σ_t = σ_pos + w·d + (direction term)·σ_d with w_x = sinθ·sinσ_θ + sinθ·sinσ_yaw +
  cosθ·sinσ_pitch, w_y = cosθ·sinσ_θ + cosθ·sinσ_yaw + sinθ·sinσ_roll,
  w_z = √((sinθ·sinσ_roll)² + (cosθ·sinσ_pitch)²), r_z = √((sinθ·sin roll)² + (cosθ·sin pitch)²)
  and the σ_d terms cosθ, sinθ, r_z. It adds the sources linearly (a bound, not a σ), so it
  over-states σ where several sources are alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .frames import rotation_zyx

@dataclass(frozen=True)
class Sigmas:
    """One σ per error source: m for x, y, z and d; rad for the angles (σ_θ on azimuth and elevation)."""

    x: float
    y: float
    z: float
    roll: float
    pitch: float
    yaw: float
    theta: float
    d: float

    def vector(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z, self.roll, self.pitch, self.yaw, self.theta, self.theta, self.d])

    @classmethod
    def from_profile(cls, name: str) -> "Sigmas":
        from aerotwin.core.noise import profile

        p = profile(name)
        return cls(p.sigma_x, p.sigma_y, p.sigma_z, p.sigma_roll, p.sigma_pitch, p.sigma_yaw, p.sigma_theta, p.sigma_d)


def _drot(rpy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """∂R/∂roll, ∂R/∂pitch, ∂R/∂yaw of R = Rz·Ry·Rx."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    dRx = np.array([[0, 0, 0], [0, -sr, -cr], [0, cr, -sr]])
    dRy = np.array([[-sp, 0, cp], [0, 0, 0], [-cp, 0, -sp]])
    dRz = np.array([[-sy, -cy, 0], [cy, -sy, 0], [0, 0, 0]])
    return Rz @ Ry @ dRx, Rz @ dRy @ Rx, dRz @ Ry @ Rx


def jacobian(d: float, theta: float, phi: float = 0.0, attitude=(0.0, 0.0, 0.0), mount_offset=(0.0, 0.0, 0.0),
             mount_rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(3, 9) ∂p/∂(x, y, z, roll, pitch, yaw, θ, φ, d) at one return."""
    att = np.asarray(attitude, float)
    R = rotation_zyx(att)
    Rm = rotation_zyx(np.asarray(mount_rpy, float))
    o = np.asarray(mount_offset, float)
    ct, st, cf, sf = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    u = np.array([cf * ct, cf * st, sf])
    du_dt = np.array([-cf * st, cf * ct, 0.0])
    du_df = np.array([-sf * ct, -sf * st, cf])
    s_body = o + Rm @ (d * u)
    J = np.zeros((3, 9))
    J[:, 0:3] = np.eye(3)
    for k, dR in enumerate(_drot(att)):
        J[:, 3 + k] = dR @ s_body
    J[:, 6] = R @ Rm @ (d * du_dt)
    J[:, 7] = R @ Rm @ (d * du_df)
    J[:, 8] = R @ Rm @ u
    return J


def propagate(sig: Sigmas, d: float, theta: float, phi: float = 0.0, **geometry) -> np.ndarray:
    """Predicted (σ_tx, σ_ty, σ_tz), m, of one return."""
    J = jacobian(d, theta, phi, **geometry)
    cov = J @ np.diag(sig.vector() ** 2) @ J.T
    return np.sqrt(np.diag(cov))


def paper_eqs(sig: Sigmas, d: float, theta: float, attitude=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The paper's Eqs. 13–17 as read in the module docstring: (σ_tx, σ_ty, σ_tz)."""
    roll, pitch, _ = attitude
    st, ct = abs(np.sin(theta)), abs(np.cos(theta))  # magnitudes: each term is a size, not a signed error
    w_x = st * np.sin(sig.theta) + st * np.sin(sig.yaw) + ct * np.sin(sig.pitch)
    w_y = ct * np.sin(sig.theta) + ct * np.sin(sig.yaw) + st * np.sin(sig.roll)
    w_z = np.hypot(st * np.sin(sig.roll), ct * np.sin(sig.pitch))
    r_z = np.hypot(st * np.sin(roll), ct * np.sin(pitch))
    return np.array([sig.x + w_x * d + ct * sig.d, sig.y + w_y * d + st * sig.d, sig.z + w_z * d + r_z * sig.d])


def monte_carlo(profile_name: str, d: float, theta: float, phi: float = 0.0, n: int = 20000,
                rng: np.random.Generator | None = None, attitude=(0.0, 0.0, 0.0), position=(0.0, 0.0, 30.0),
                mount_offset=(0.0, 0.0, 0.0), mount_rpy=(0.0, 0.0, 0.0), **overrides) -> np.ndarray:
    """Measured (σ_tx, σ_ty, σ_tz) of ``n`` placements of one true return, in the sim's terms: the sim's
    noise profile draws the measured pose, the beam's pointing error and the measured range; the
    LiDAR reports the range along the nominal beam; the processor's ``scan_to_world`` places it
    with the measured pose. Independent of :func:`propagate` (no Jacobian, no shared code path)."""
    from aerotwin.core.frames import scan_to_world
    from aerotwin.core.noise import profile

    rng = rng if rng is not None else np.random.default_rng(0)
    prof = profile(profile_name, **overrides)
    x_true = np.asarray(position, float)
    att_true = np.asarray(attitude, float)
    mo, mr = np.asarray(mount_offset, float), np.asarray(mount_rpy, float)
    # the true return: the beam actually left at (θ + δθ, φ + δφ) and hit the surface at distance d
    az, el = prof.beam_angles(rng, np.full(n, theta), np.full(n, phi))
    out = np.empty((n, 3))
    Rb, Rm = rotation_zyx(att_true), rotation_zyx(mr)
    d_meas = prof.measure_range(rng, np.full(n, float(d)))
    x_meas = prof.measure_position(rng, np.broadcast_to(x_true, (n, 3)).copy())
    a_meas = prof.measure_attitude(rng, np.broadcast_to(att_true, (n, 3)).copy())
    u_nom = np.array([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)])
    for i in range(n):
        u_true = np.array([np.cos(el[i]) * np.cos(az[i]), np.cos(el[i]) * np.sin(az[i]), np.sin(el[i])])
        p_true = x_true + Rb @ (mo + Rm @ (d * u_true))
        reported = (d_meas[i] * u_nom).reshape(1, 3)  # the encoder's nominal direction, the measured range
        out[i] = scan_to_world(reported, x_meas[i], a_meas[i], mo, mr)[0] - p_true
    return out.std(axis=0, ddof=1)
