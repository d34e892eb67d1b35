"""The georeferencing error model (paper Section 5) against Monte Carlo through the sim's noise model
and the processor's own scan placement — the Must-show 'predicted σ within 15 % of Monte Carlo
across ranges 1–50 m' — and the CLI's table and plot."""

from __future__ import annotations

import numpy as np
import pytest

from aerotwin.core.error_model import Sigmas, jacobian, monte_carlo, paper_eqs, propagate
from aerotwin.recon.error_model_cli import main
from aerotwin.core.frames import rotation_zyx

RANGES = (1.0, 2.0, 5.0, 10.0, 20.0, 35.0, 50.0)


@pytest.mark.parametrize("profile,theta,phi,attitude,mount", [
    ("consumer-gps", 30.0, 0.0, (0, 0, 0), (0, 0, 0)),           # the paper's platform, horizontal scan
    ("rtk", 75.0, 0.0, (3.0, -4.0, 120.0), (90.0, 0, 0)),        # attitude-dominated, push-broom mount, tilted
    ("sbas", -140.0, 10.0, (0, 5.0, -30.0), (0, 0, 0)),          # a 3D beam (elevation 10°)
])
def test_propagation_within_15_percent_of_monte_carlo(profile, theta, phi, attitude, mount):
    sig = Sigmas.from_profile(profile)
    rng = np.random.default_rng(7)
    geo = dict(attitude=np.radians(attitude), mount_rpy=np.radians(mount))
    worst = 0.0
    for d in RANGES:
        pred = propagate(sig, d, np.radians(theta), np.radians(phi), **geo)
        mc = monte_carlo(profile, d, np.radians(theta), np.radians(phi), n=2000, rng=rng, **geo)
        worst = max(worst, float(np.max(np.abs(pred - mc) / mc)))
    assert worst < 0.15, f"worst relative error {worst:.3f}"


def test_jacobian_matches_finite_differences():
    # oracle: central differences of the georeferencing equation itself
    def p_of(q, o=np.array([0.1, 0.0, -0.2]), mr=np.radians([90, 0, 10])):
        x, att, th, ph, d = q[0:3], q[3:6], q[6], q[7], q[8]
        u = np.array([np.cos(ph) * np.cos(th), np.cos(ph) * np.sin(th), np.sin(ph)])
        return x + rotation_zyx(att) @ (o + rotation_zyx(mr) @ (d * u))

    q0 = np.array([1.0, 2.0, 30.0, 0.05, -0.1, 1.2, 0.7, 0.2, 17.0])
    J = jacobian(q0[8], q0[6], q0[7], attitude=q0[3:6], mount_offset=[0.1, 0.0, -0.2], mount_rpy=np.radians([90, 0, 10]))
    h = 1e-6
    num = np.stack([(p_of(q0 + h * e) - p_of(q0 - h * e)) / (2 * h) for e in np.eye(9)], axis=1)
    np.testing.assert_allclose(J, num, atol=1e-6)


def test_paper_eqs_reduce_to_the_obvious_limits():
    # no angular error: σ_t is the position σ plus the range σ along the beam (θ = 0: all on x)
    s = Sigmas(0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 0.05)
    np.testing.assert_allclose(paper_eqs(s, 10.0, 0.0), [0.15, 0.2, 0.3])
    # yaw error only, beam along x: the lateral error is d·sin σ_yaw on y, as the propagation says
    s = Sigmas(0, 0, 0, 0, 0, 0.01, 0, 0)
    assert paper_eqs(s, 20.0, 0.0)[1] == pytest.approx(20 * np.sin(0.01))
    assert propagate(s, 20.0, 0.0)[1] == pytest.approx(20 * 0.01)


def test_cli_prints_table_and_writes_plot(tmp_path, capsys):
    out = tmp_path / "sigma.png"
    assert main(["--profile", "rtk", "--ranges", "1,50", "--mc", "500", "--plot", str(out), "--json"]) == 0
    text = capsys.readouterr().out
    assert "propagated" in text and "Monte Carlo" in text and "paper Eqs. 13–17" in text
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import json

    rows = json.loads(text.strip().splitlines()[-1])["rows"]
    assert [r["d"] for r in rows] == [1.0, 50.0]
