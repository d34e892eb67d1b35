"""``aerotwin accuracy --model``: the error-propagation model of the paper's Section 5 as a table and a plot, for
a noise profile of the sim and any σ overridden (the model itself: ``aerotwin.core.error_model``)."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, fields

import numpy as np

from aerotwin.core import error_model
from aerotwin.core.error_model import Sigmas, monte_carlo, paper_eqs, propagate


def _sigmas(args) -> Sigmas:
    base = Sigmas.from_profile(args.profile)
    over = {f.name: getattr(args, f"sigma_{f.name}") for f in fields(Sigmas) if getattr(args, f"sigma_{f.name}") is not None}
    for k in ("roll", "pitch", "yaw", "theta"):
        if k in over:
            over[k] = np.radians(over[k])
    return Sigmas(**{**asdict(base), **over})


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="aerotwin accuracy --model", description=error_model.__doc__,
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
