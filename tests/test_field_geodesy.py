"""Geodesy (pymap3d ENU, UTM, attitude frames, altitude zeroing), MCAP record/replay and the importers
on the real recorded data (skipped where the data folder is absent)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import need_data
from aerotwin.core.frames import rotation_zyx
from aerotwin.field import geodesy as g

ZERO = (35.0456, -85.3097, 210.0)


def test_enu_roundtrip_and_distances():
    rng = np.random.default_rng(1)
    enu = rng.uniform(-2000, 2000, (50, 3))
    back = g.geodetic_to_enu(*g.enu_to_geodetic(enu, ZERO).T, ZERO)
    np.testing.assert_allclose(back, enu, atol=1e-6)
    # 1 arc-second of latitude at the zero is (meridian radius of curvature + h) × 1″ (pymap3d.rcurve)
    from pymap3d.rcurve import meridian

    d = g.geodetic_to_enu(ZERO[0] + 1 / 3600, ZERO[1], ZERO[2], ZERO)
    assert d[1] == pytest.approx((meridian(ZERO[0] + 0.5 / 3600) + ZERO[2]) * np.radians(1 / 3600), rel=1e-6)


def test_utm_on_the_central_meridian_is_k0_times_the_meridian_arc():
    # oracle: on the central meridian, northing = k0 · meridian arc length (pymap3d.lox.meridian_dist)
    from pymap3d.lox import meridian_dist

    for lat in (0.0, 20.0, 43.78, 60.0):
        e, n = g.geodetic_to_utm(lat, g.utm_zone_meridian(17), 17)
        assert e == pytest.approx(500000.0, abs=1e-6)
        assert n == pytest.approx(0.9996 * meridian_dist(lat), abs=1e-3)


def test_utm_roundtrip_and_local_scale():
    lat, lon = np.array([43.78216, 40.46303, 44.9]), np.array([-79.46614, -79.95162, -83.9])
    e, n = g.geodetic_to_utm(lat, lon, 17)
    la, lo = g.utm_to_geodetic(e, n, 17)
    np.testing.assert_allclose(la, lat, atol=1e-9)
    np.testing.assert_allclose(lo, lon, atol=1e-9)
    # a 100 m grid step is 100 / k m on the ground (k ≈ 0.9996–1.0004 inside the zone)
    la2, lo2 = g.utm_to_geodetic(e[0] + 100.0, n[0], 17)
    step = g.geodetic_to_enu(la2, lo2, 0.0, (lat[0], lon[0], 0.0))
    assert np.hypot(step[0], step[1]) == pytest.approx(100.0, rel=1e-3)


def test_attitude_ned_to_enu():
    # heading north in NED (yaw 0) is yaw +90° in ENU; the body's x axis points north either way
    rpy = g.attitude_ned_to_enu(np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(rpy, [0, 0, np.pi / 2], atol=1e-12)
    # nose up 10° (NED pitch +10°) is pitch −10° in ours (a positive rotation about y-left dips the nose)
    rpy = g.attitude_ned_to_enu(np.radians([0.0, 10.0, 90.0]))  # heading east, nose up
    fwd = rotation_zyx(rpy)[:, 0]
    np.testing.assert_allclose(fwd, [np.cos(np.radians(10)), 0, np.sin(np.radians(10))], atol=1e-12)
    # right wing down (NED roll +) : our left side up → body y (left) points up-ish
    rpy = g.attitude_ned_to_enu(np.radians([20.0, 0.0, 0.0]))
    assert rotation_zyx(rpy)[2, 1] == pytest.approx(np.sin(np.radians(20)))


def test_altitude_zeroing():
    z = g.AltitudeZero(ground_height=210.0)
    with pytest.raises(RuntimeError):
        z.apply(213.0)
    z.zero(213.4)  # a barometer 3.4 m high on the take-off spot
    assert float(z.apply(243.4)) == pytest.approx(240.0)


def test_mcap_roundtrip_and_remap(tmp_path):
    from aerotwin.bus_schema import Scan, Telemetry, keys
    from aerotwin.field.mcap_io import McapRecorder, read_recording, recording_span, remap_key

    path = tmp_path / "r.mcap"
    msgs = []
    with McapRecorder(path) as rec:
        for i in range(20):
            t = 100.0 + 0.05 * i
            tel = Telemetry(t=t, seq=i, position=np.array([i, 0, 1.0]), attitude=np.zeros(3), velocity=np.zeros(3),
                            geo_zero=ZERO)
            rec.add(keys.telemetry("f", "d"), tel.encode(), int(t * 1e9))
            msgs.append(("tel", i))
            if i % 5 == 0:
                sc = Scan(t=t, seq=i // 5, points=np.ones((4, 3), np.float32))
                rec.add(keys.scan("f", "d"), sc.encode(), int(t * 1e9) + 1000)
    first, last, n = recording_span(path)
    assert n == 24 and first == int(100.0 * 1e9)
    got = list(read_recording(path))
    assert [k for k, _, _ in got].count(keys.scan("f", "d")) == 4
    assert all(a[1] <= b[1] for a, b in zip(got, got[1:]))
    assert Telemetry.decode(got[-1][2]).position[-1, 0] == 19
    half = list(read_recording(path, from_s=0.5))
    assert min(Telemetry.decode(p).t for k, _, p in half if k.endswith("telemetry")) >= 100.5 - 1e-9
    # mcap's own reader sees our channels with message encoding msgpack
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        chans = make_reader(f).get_summary().channels
    assert {c.message_encoding for c in chans.values()} == {"msgpack"}
    assert remap_key(keys.scan("f", "d"), drone="e") == keys.scan("f", "e")
    assert remap_key(keys.telemetry("f", "d"), fleet="g") == keys.telemetry("g", "d")


def test_import_intel_clf(tmp_path):
    from aerotwin.bus_schema import Scan, Telemetry
    from aerotwin.field.importers import read_clf, write_track
    from aerotwin.field.mcap_io import read_recording

    src = need_data("b_2d_laser_scans", "intel.clf.bz2")
    tr = read_clf(src, first=0, count=200)
    assert len(tr.scans) == 200 and np.all(np.diff(tr.t) > 0)
    # every beam is a 180° front fan: x ≥ 0 up to rounding, ranges below the no-return value
    pts = np.concatenate([p for _, p in tr.scans])
    assert pts[:, 0].min() > -0.05 and np.linalg.norm(pts, axis=1).max() < 40.0
    out = tmp_path / "intel.mcap"
    n_tel, n_scan = write_track(tr, out, "f", "d")
    assert n_scan == 200
    last_pose_t = None
    for key, ns, payload in read_recording(out):
        if key.endswith("telemetry"):
            last_pose_t = Telemetry.decode(payload).t
        else:
            s = Scan.decode(payload)
            assert last_pose_t == s.t  # a pose exactly at each scan, written before it


def test_import_boreas_attitude_follows_the_motion():
    from aerotwin.core.frames import rotation_zyx
    from aerotwin.field.importers import read_boreas

    tr = read_boreas(need_data("a_lidar_gnss_sequence", "boreas-2021-08-05-13-34"))
    assert len(tr.t) == 10790
    moving = np.linalg.norm(tr.velocity[:, :2], axis=1) > 3.0
    # oracle 1: the recorded velocity is the time derivative of the recorded positions
    dp = np.gradient(tr.position, tr.t, axis=0)[moving]
    v = tr.velocity[moving]
    ang = np.degrees(np.arctan2(dp[:, 1], dp[:, 0]) - np.arctan2(v[:, 1], v[:, 0]))
    assert abs(np.median((ang + 180) % 360 - 180)) < 0.5
    # oracle 2: a car drives along its forward axis (x of our body frame)
    fwd = rotation_zyx(tr.attitude[moving])[:, :, 0]
    ang = np.degrees(np.arctan2(fwd[:, 1], fwd[:, 0]) - np.arctan2(v[:, 1], v[:, 0]))
    assert abs(np.median((ang + 180) % 360 - 180)) < 1.5
    assert np.percentile(np.abs((ang + 180) % 360 - 180), 90) < 3.0


def test_import_kitti_oxts_packet():
    from aerotwin.field.importers import read_kitti_oxts

    tr = read_kitti_oxts(need_data("a_lidar_gnss_sequence", "kitti_2011_09_26_drive_0001_oxts_calib"))
    assert len(tr.t) == 1 and tr.geo_zero[0] == pytest.approx(49.015003823272)
    np.testing.assert_allclose(tr.position[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(tr.attitude[0], [0.035752, 0.00903, -2.6087069803847], atol=1e-6)
    # yaw −2.61 rad (pointing west-south-west) and the velocity (ve −11.28, vn −6.81) agree in direction
    assert np.degrees(np.arctan2(tr.velocity[0, 1], tr.velocity[0, 0]) - tr.attitude[0, 2]) % 360 == pytest.approx(0, abs=5) or \
        abs(np.degrees(np.arctan2(tr.velocity[0, 1], tr.velocity[0, 0]) - tr.attitude[0, 2])) < 5
    assert tr.fix[0] == 4 or tr.fix[0] == 1


def test_import_av2_georeferenced_and_following_the_motion(tmp_path):
    pytest.importorskip("pyarrow", reason="the av2 importer reads Feather with pyarrow (optional dependency)")
    from aerotwin.core.frames import rotation_zyx
    from aerotwin.field.importers import read_av2, write_track

    tr = read_av2(need_data("a_lidar_gnss_sequence", "av2_log_7fab2350"))
    # PROVENANCE.md (from av2's utm.py): the first pose of this log is ≈ 40.46303 N, 79.95162 W
    assert tr.geo_zero[0] == pytest.approx(40.46303, abs=2e-5) and tr.geo_zero[1] == pytest.approx(-79.95162, abs=2e-5)
    assert len(tr.scans) == 2 and all(len(p) > 90_000 for _, p in tr.scans)
    moving = np.linalg.norm(tr.velocity[:, :2], axis=1) > 1.0
    fwd = rotation_zyx(tr.attitude[moving])[:, :, 0]
    v = tr.velocity[moving]
    ang = np.degrees(np.arctan2(fwd[:, 1], fwd[:, 0]) - np.arctan2(v[:, 1], v[:, 0]))
    assert np.percentile(np.abs((ang + 180) % 360 - 180), 90) < 2.0  # the car drives along its x axis
    n_tel, n_scan = write_track(tr, tmp_path / "av2.mcap", "f", "d")
    assert n_scan == 2


def test_import_and_replay_info_cli(tmp_path, capsys):
    from aerotwin.field.importers import main as import_main
    from aerotwin.field.mcap_io import replay_main

    out = tmp_path / "i.mcap"
    src = need_data("b_2d_laser_scans", "intel.clf.bz2")
    assert import_main(["clf", str(src), str(out), "--count", "50", "--fleet", "lab", "--drone", "r1"]) == 0
    assert replay_main([str(out), "--info"]) == 0
    text = capsys.readouterr().out
    assert "aerotwin/lab/drone/r1/scan  (msgpack): 50" in text
    assert "aerotwin/lab/drone/r1/telemetry" in text
