"""Each noise profile's sample standard deviations are within 10 % of its σ's, drawn through the
simulator's own paths (telemetry and LiDAR), and the 'ideal' profile is the ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from aerotwin.sim.city import CityMesh, _MeshBuilder, _ground, _rect, prism
from aerotwin.core.lidar import preset
from aerotwin.core.noise import PROFILES, profile
from aerotwin.sim.simulator import Simulator


def wall_sim(noise, seed=0) -> Simulator:
    b = _MeshBuilder()
    _ground(b, -200, -200, 200, 200)
    b.add(*prism(_rect(5.0, -50, 6.0, 50), 0.0, 40.0))
    v, t = b.build()
    sim = Simulator(CityMesh(v, t, np.array([-30, -30, 0, 30, 30, 45.0])), preset("vlp16"), noise, seed=seed)
    sim.reset(start=np.array([0.0, 0.0, 10.0]))
    return sim


@pytest.mark.slow  # a real run of seconds: the whole suite, not make test-fast
@pytest.mark.parametrize("name", sorted(set(PROFILES) - {"ideal"}))
def test_telemetry_errors_have_the_profiles_sigmas(name):
    prof = profile(name)
    sim = wall_sim(prof, seed=1)
    pos_err, att_err, vel_err = [], [], []
    for k in range(40):  # hover and back-and-forth: 40 steps × 100 samples
        tel, _ = sim.step(6 if k % 3 == 0 else 2 + (k % 2))
        pos_err.append(tel.position - tel.truth_position)
        att_err.append(tel.attitude - tel.truth_attitude)
        vel_err.append(tel.velocity - np.gradient(tel.truth_position, tel.t, axis=0))
    pos_err, att_err = np.vstack(pos_err), np.vstack(att_err)
    assert len(pos_err) >= 4000
    np.testing.assert_allclose(pos_err.std(0), prof.position_sigma, rtol=0.1)
    np.testing.assert_allclose(att_err.std(0), prof.attitude_sigma, rtol=0.1)
    assert np.all(np.abs(pos_err.mean(0)) <= 4 * prof.position_sigma / np.sqrt(len(pos_err)))  # 0 for a σ of 0
    vel_err = np.vstack([v[2:-2] for v in vel_err])  # the gradient's one-sided ends are not the truth
    np.testing.assert_allclose(vel_err.std(0), prof.sigma_v, rtol=0.1)
    sim.close()


@pytest.mark.parametrize("name", sorted(set(PROFILES) - {"ideal"}))
def test_range_errors_have_the_profiles_sigma_d(name):
    prof = profile(name, sigma_theta=0.0)  # the beam error alone is checked below
    sim = wall_sim(prof, seed=2)
    err = []
    for _ in range(3):
        pts = sim.scan_points().astype(np.float64)
        d = np.linalg.norm(pts, axis=1)
        u = pts / d[:, None]
        toward = u[:, 0] > 0.2  # rays that hit the wall face x = 5 well inside it
        hit = u[toward] * (5.0 / u[toward, 0])[:, None]
        inside = (np.abs(hit[:, 1]) < 45) & (hit[:, 2] + 10.1 < 39)
        err.append((d[toward] - 5.0 / u[toward, 0])[inside])
    err = np.concatenate(err)
    assert abs(err.std() / prof.sigma_d - 1) < 0.1
    sim.close()


@pytest.mark.parametrize("name", sorted(set(PROFILES) - {"ideal"}))
def test_beam_angle_errors_have_the_profiles_sigma_theta(name):
    prof = profile(name)
    rng = np.random.default_rng(4)
    az, el = preset("vlp16").angles()
    az_t, el_t = prof.beam_angles(rng, az, el)
    np.testing.assert_allclose([np.std(az_t - az), np.std(el_t - el)], prof.sigma_theta, rtol=0.1)


def test_beam_angle_error_moves_points_off_the_nominal_ray():
    """With σ_θ only, a wall point's range is the true beam's: 5 / cos(true angle) along x,
    reported along the nominal direction, so its x deviates from the plane by ~5·tan(az)·σ_θ."""
    sigma = np.deg2rad(0.5)
    sim = wall_sim(profile("ideal", sigma_theta=sigma), seed=5)
    pts = sim.scan_points().astype(np.float64)
    d = np.linalg.norm(pts, axis=1)
    u = pts / d[:, None]
    sel = (u[:, 0] > 0.5) & (np.abs(u[:, 2]) < 0.05)
    az = np.arctan2(u[sel, 1], u[sel, 0])
    dx = pts[sel, 0] - 5.0
    # First-order prediction: x = 5·cos(az)/cos(az + e) − 5 ≈ 5·tan(az)·e, so dx/(5·tan az) ~ N(0, σ_θ).
    far = np.abs(np.tan(az)) > 0.3
    ratio = dx[far] / (5.0 * np.tan(az[far]))
    assert abs(ratio.std() / sigma - 1) < 0.1
    sim.close()


def test_ideal_profile_is_the_truth():
    sim = wall_sim(profile("ideal"))
    tel, frame = sim.step(2)
    np.testing.assert_array_equal(tel.position, tel.truth_position)
    np.testing.assert_array_equal(frame.measured_position, frame.truth_pose[:3])
    sim.close()


def test_unknown_profile_names_the_choices():
    with pytest.raises(ValueError, match="consumer-gps"):
        profile("gps-from-space")


def test_same_seed_same_noise_and_trajectory():
    from aerotwin.sim.city import generate_city

    def run(seed):
        sim = Simulator(generate_city(4), preset("paper"), profile("consumer-gps"), seed=seed)
        out = [sim.reset().points]
        for a in (0, 2, 4, 6, 1, 3, 5):
            tel, f = sim.step(a)
            out += [tel.position, tel.attitude, f.points, f.truth_pose]
        sim.close()
        return out

    a, b, c = run(9), run(9), run(10)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert any(x.shape != y.shape or not np.array_equal(x, y) for x, y in zip(a, c))
