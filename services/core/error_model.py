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

import argparse
import json
from dataclasses import asdict, dataclass, fields

import numpy as np

from .frames import rotation_zyx

SOURCES = ("x", "y", "z", "roll", "pitch", "yaw", "theta", "phi", "d")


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


def contributions(sig: Sigmas, d: float, theta: float, phi: float = 0.0, **geometry) -> dict[str, np.ndarray]:
    """Each source's share of σ_t (m per axis): the σ that source alone would cause."""
    J = jacobian(d, theta, phi, **geometry)
    v = sig.vector()
    return {name: np.abs(J[:, k]) * v[k] for k, name in enumerate(SOURCES)}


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


# ---------------------------------------------------------------- CLI: aerotwin accuracy --model

def _sigmas(args) -> Sigmas:
    base = Sigmas.from_profile(args.profile)
    over = {f.name: getattr(args, f"sigma_{f.name}") for f in fields(Sigmas) if getattr(args, f"sigma_{f.name}") is not None}
    for k in ("roll", "pitch", "yaw", "theta"):
        if k in over:
            over[k] = np.radians(over[k])
    return Sigmas(**{**asdict(base), **over})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="aerotwin accuracy --model", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", default="consumer-gps", help="the sim's noise profile for the eight σ's "
                   "(consumer-gps = the paper's M100 + RPLIDAR A2 + GPS; sbas; rtk)")
    for f in fields(Sigmas):
        unit = "deg" if f.name in ("roll", "pitch", "yaw", "theta") else "m"
        p.add_argument(f"--sigma-{f.name}", type=float, default=None, help=f"override σ_{f.name} ({unit})")
    p.add_argument("--ranges", default="1,2,5,10,20,30,50", help="ranges d to tabulate, m")
    p.add_argument("--theta", type=float, default=30.0, help="beam azimuth θ in the sensor frame, deg")
    p.add_argument("--phi", type=float, default=0.0, help="beam elevation φ, deg (0 for a 2D LiDAR)")
    p.add_argument("--attitude", default="0,0,0", help="drone roll,pitch,yaw, deg")
    p.add_argument("--mount-rpy", default="0,0,0", help="LiDAR mount roll,pitch,yaw in the body, deg "
                   "(0: horizontal scan plane, the geometry of the paper's Eqs. 13–17)")
    p.add_argument("--mc", type=int, default=0, help="also run a Monte Carlo check with this many draws per range "
                   "(needs the sim and processor packages)")
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed")
    p.add_argument("--plot", default="", help="write σ against range and against beam angle to this PNG")
    p.add_argument("--json", action="store_true", help="print the table as one JSON object too")
    args = p.parse_args(argv)
    sig = _sigmas(args)
    ranges = [float(v) for v in args.ranges.split(",")]
    th, ph = np.radians(args.theta), np.radians(args.phi)
    att = np.radians([float(v) for v in args.attitude.split(",")])
    mrpy = np.radians([float(v) for v in args.mount_rpy.split(",")])
    geo = dict(attitude=att, mount_rpy=mrpy)
    rng = np.random.default_rng(args.seed)
    print(f"profile {args.profile}: " + ", ".join(
        f"σ_{k}={np.degrees(v):.3f}°" if k in ("roll", "pitch", "yaw", "theta") else f"σ_{k}={v:.3f} m"
        for k, v in asdict(sig).items()))
    print(f"θ={args.theta}°, φ={args.phi}°, attitude={args.attitude}°, mount={args.mount_rpy}°")
    head = f"{'d (m)':>7} | {'σ_tx':>8} {'σ_ty':>8} {'σ_tz':>8}  propagated"
    if args.mc:
        head += f" | {'σ_tx':>8} {'σ_ty':>8} {'σ_tz':>8}  Monte Carlo ({args.mc})"
    head += f" | {'σ_tx':>8} {'σ_ty':>8} {'σ_tz':>8}  paper Eqs. 13–17"
    print(head)
    rows = []
    for d in ranges:
        pr = propagate(sig, d, th, ph, **geo)
        line = f"{d:7.1f} | {pr[0]:8.4f} {pr[1]:8.4f} {pr[2]:8.4f}            "
        row = {"d": d, "propagated": pr.tolist()}
        if args.mc:
            mc = monte_carlo(args.profile, d, th, ph, n=args.mc, rng=rng, attitude=att, mount_rpy=mrpy,
                             **{f"sigma_{k}": v for k, v in asdict(sig).items()})
            line += f" | {mc[0]:8.4f} {mc[1]:8.4f} {mc[2]:8.4f}                   "
            row["monte_carlo"] = mc.tolist()
        pe = paper_eqs(sig, d, th, att)
        line += f" | {pe[0]:8.4f} {pe[1]:8.4f} {pe[2]:8.4f}"
        row["paper"] = pe.tolist()
        rows.append(row)
        print(line)
    if args.plot:
        plot(sig, args.plot, th, ph, geo, att, args.theta)
        print(f"plot: {args.plot}")
    if args.json:
        print(json.dumps({"profile": args.profile, "theta_deg": args.theta, "rows": rows}))
    return 0


def plot(sig: Sigmas, path: str, theta: float, phi: float, geo: dict, att, theta_deg: float, d_fixed: float = 20.0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = np.linspace(1, 50, 99)
    ths = np.radians(np.linspace(-180, 180, 181))
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    P = np.array([propagate(sig, d, theta, phi, **geo) for d in ds])
    E = np.array([paper_eqs(sig, d, theta, att) for d in ds])
    for k, (name, c) in enumerate(zip(("σ_tx", "σ_ty", "σ_tz"), ("C0", "C1", "C2"))):
        ax[0].plot(ds, P[:, k], c, label=f"{name} propagated")
        ax[0].plot(ds, E[:, k], c + "--", label=f"{name} paper Eqs. 13–17")
    ax[0].set(xlabel="range d (m)", ylabel="σ (m)", title=f"against range (θ = {theta_deg:g}°)")
    ax[0].legend(fontsize=7)
    P = np.array([propagate(sig, d_fixed, t, phi, **geo) for t in ths])
    E = np.array([paper_eqs(sig, d_fixed, t, att) for t in ths])
    for k, (name, c) in enumerate(zip(("σ_tx", "σ_ty", "σ_tz"), ("C0", "C1", "C2"))):
        ax[1].plot(np.degrees(ths), P[:, k], c, label=f"{name} propagated")
        ax[1].plot(np.degrees(ths), E[:, k], c + "--", label=f"{name} paper")
    ax[1].set(xlabel="beam angle θ (deg)", ylabel="σ (m)", title=f"against beam angle (d = {d_fixed:g} m)")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
