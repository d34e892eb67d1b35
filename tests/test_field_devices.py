"""Live adapters against emulated devices on pseudo-terminals: RPLIDAR A2 (standard and express scan,
bad check bits and bad checksums) and a MAVLink flight controller (foreign system id, fix loss),
and the field node end to end on a real zenoh router."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from conftest import bus_argv, client_session, wait_for
from aerotwin.field import rplidar as rp
from aerotwin.field.emulators import MavlinkEmulator, RPLidarEmulator, circle_trajectory, room_ranges
from aerotwin.core.frames import rotation_zyx
from aerotwin.field.geodesy import AltitudeZero, geodetic_to_enu
from aerotwin.field.mavlink import TelemetryTracker, connect, iter_telemetry

ROOM = dict(width=6.0, depth=4.0, cx=0.5, cy=-0.3)
GEO_ZERO = (35.0456, -85.3097, 210.0)


def wall_distance(points: np.ndarray) -> np.ndarray:
    """Distance of each (sensor-frame) point to the nearest wall of the emulated room: the oracle."""
    x, y = points[:, 0], points[:, 1]
    xs = (ROOM["cx"] - ROOM["width"] / 2, ROOM["cx"] + ROOM["width"] / 2)
    ys = (ROOM["cy"] - ROOM["depth"] / 2, ROOM["cy"] + ROOM["depth"] / 2)
    return np.min(np.abs(np.stack([x - xs[0], x - xs[1], y - ys[0], y - ys[1]])), axis=0)


def test_request_checksum_matches_protocol_document():
    # The protocol document's example: EXPRESS_SCAN with a zero payload has checksum 0xA5^0x82^0x05 = 0x22.
    assert rp.request(rp.CMD_EXPRESS_SCAN, bytes(5)) == bytes([0xA5, 0x82, 0x05, 0, 0, 0, 0, 0, 0x22])
    assert rp.request(rp.CMD_SCAN) == bytes([0xA5, 0x20])


def test_scan_sample_and_capsule_roundtrip_and_rejection():
    s = rp.encode_scan_sample(True, 15, 123.4375, 2500.25)
    assert rp.decode_scan_sample(s) == (True, 15, 123.4375, 2500.25)
    bad = bytearray(s)
    bad[0] ^= 0b10  # S == ¬S
    with pytest.raises(rp.FrameError):
        rp.decode_scan_sample(bytes(bad))
    d = np.arange(32) * 100.0 + 50
    o = np.linspace(-3.875, 3.875, 32)
    cap = rp.decode_capsule(rp.encode_capsule(10.0, True, d, o))
    assert cap.start and cap.start_angle == 10.0
    np.testing.assert_array_equal(cap.distances, d)
    np.testing.assert_allclose(cap.offsets, np.round(o * 8) / 8)
    broken = bytearray(rp.encode_capsule(10.0, False, d, o))
    broken[20] ^= 1
    with pytest.raises(rp.ChecksumError):
        rp.decode_capsule(bytes(broken))


@pytest.mark.parametrize("express", [True, False], ids=["express", "standard"])
def test_rplidar_against_emulated_device_with_bad_frames(express):
    # frame 13 (a capsule, or a sample) of the first revolutions is corrupted
    emu = RPLidarEmulator(room_ranges(**ROOM), samples_per_rev=384, rev_hz=20.0, corrupt={13, 40})
    emu.start()
    lidar = rp.RPLidar(emu.path, timeout=1.0)
    try:
        info = lidar.get_info()
        assert info["serial"] == bytes(range(16)).hex().upper()
        assert lidar.get_health() == ("good", 0)
        lidar.start_motor(600)
        stop = threading.Event()
        revs = []
        for t, angles, dists in lidar.iter_revolutions(express=express, stop_event=stop):
            revs.append((angles, dists))
            if len(revs) == 6:
                stop.set()
        lidar.stop()
    finally:
        lidar.close()
        emu.close()
    assert emu.pwm == 600
    if express:
        assert lidar.stats.bad_checksums == 2 and lidar.stats.bad_frames == 0
    else:
        assert lidar.stats.bad_frames >= 2 and lidar.stats.bad_checksums == 0
    # the flight goes on: a bad frame costs only its own samples (32 per capsule), every point lies on a wall
    lens = [len(a) for a, _ in revs[1:]]
    if express:
        assert sorted(lens) == [352, 352, 384, 384, 384]  # capsules 13 and 40 lie in revolutions 1 and 3
    for angles, dists in revs[1:]:
        assert len(angles) >= 352
        pts = rp.revolution_points(angles, dists, max_range_m=30.0)
        assert wall_distance(pts).max() < 0.01  # mm quantisation of range, 1/64° of angle


def _tracker_run(emu: MavlinkEmulator, tracker: TelemetryTracker):
    emu.start()
    conn = connect(emu.path, 57600)
    stop = threading.Event()
    # stop reading half a second after the device sent its last message (or after 30 s at most)
    threading.Thread(target=lambda: (emu.done.wait(30), stop.wait(0.5), stop.set()), daemon=True).start()
    out = []
    try:
        for s in iter_telemetry(conn, tracker, stop, timeout=0.1):
            out.append(s)
    finally:
        conn.close()
        emu.close()
    return out


def test_mavlink_foreign_sysid_and_fix_loss():
    rate, count = 100.0, 300
    traj = circle_trajectory(GEO_ZERO, radius=20.0, height=30.0, rate=rate, period=20.0, baro_bias=3.0)
    lost = range(150, 180)
    emu = MavlinkEmulator(traj, count=count, rate=rate, sysid=1, fix_lost=lost, foreign={10, 50, 200})
    tracker = TelemetryTracker(GEO_ZERO, sysid=1, altitude=AltitudeZero(GEO_ZERO[2]))
    samples = _tracker_run(emu, tracker)
    st = tracker.stats
    assert st.foreign_sysid == 3 and st.foreign_ids == {42}
    assert st.fix_lost == 1
    assert st.held_no_fix == len(lost)
    assert len(samples) == count - len(lost)  # every position with a fix, none without
    # Positions against the trajectory (oracle: pymap3d of the emulated lat/lon, minus the zeroed bias).
    expected = []
    for k in range(count):
        if k in lost:
            continue
        lat, lon, h, rpy, _ = traj(k)
        expected.append(geodetic_to_enu(round(lat * 1e7) * 1e-7, round(lon * 1e7) * 1e-7, h - 3.0, GEO_ZERO))
    got = np.array([s.position for s in samples])
    np.testing.assert_allclose(got, np.array(expected), atol=0.02)  # 1e-7 deg ≈ 1 cm
    # none of the foreign system's positions (0.5° north ≈ 55 km) got in
    assert np.abs(got[:, 1]).max() < 100
    # attitude: NED yaw → ENU yaw; the body x axis must point along the flight direction
    for s in samples[200:210]:
        fwd = rotation_zyx(s.attitude)[:, 0]
        radial = s.position[:2] / np.linalg.norm(s.position[:2])
        tangent = np.array([-radial[1], radial[0]])
        assert np.dot(fwd[:2], tangent) > 0.999


def test_field_node_publishes_like_the_sim(zenoh_router):
    """The node on the bus with both emulated devices, which inject bad input (bad LiDAR checksums,
    a foreign MAVLink system, a GPS fix loss): telemetry and scans keep arriving, decodable, with the
    scans' mount and geographic zero; each fault is counted in the heartbeat."""
    from aerotwin.bus_schema import Health, Scan, Telemetry, keys
    from aerotwin.field.config import FieldConfig
    from aerotwin.field.node import run

    cfg = FieldConfig.from_args(bus_argv(zenoh_router) + ["--emulate", "--emulate-faults", "--fleet", "ft", "--drone", "d1"])
    got = {"tel": [], "scan": [], "health": []}
    with client_session(zenoh_router) as s:
        subs = [s.declare_subscriber(keys.telemetry("ft", "d1"), lambda x: got["tel"].append(Telemetry.decode(x.payload.to_bytes()))),
                s.declare_subscriber(keys.scan("ft", "d1"), lambda x: got["scan"].append(Scan.decode(x.payload.to_bytes()))),
                s.declare_subscriber(keys.health("field", "*"), lambda x: got["health"].append(Health.decode(x.payload.to_bytes())))]
        stop = threading.Event()
        th = threading.Thread(target=run, args=(cfg,), kwargs={"stop": stop}, daemon=True)
        th.start()
        try:
            # the fix is lost from message 100 to 150 (2–3 s at 50 Hz): wait until well after it
            wait_for(lambda: len(got["tel"]) >= 200 and len(got["scan"]) >= 10, timeout=30, what="scans and telemetry")
            wait_for(lambda: got["health"] and got["health"][-1].values.get("fix_lost") == 1
                     and got["health"][-1].values.get("scans", 0) > 0, timeout=5, what="a heartbeat after the fix loss")
        finally:
            stop.set()
            th.join(timeout=10)
        for sub in subs:
            sub.undeclare()
    hb = got["health"][-1].values
    assert hb["lidar_bad_checksums"] >= 1 and hb["foreign_sysid"] >= 2 and hb["fix_lost"] == 1
    assert hb["positions_held"] == 50 and hb["scans_held"] >= 1
    assert got["health"][-1].rejected >= hb["foreign_sysid"] + hb["lidar_bad_checksums"]
    # nothing published while the fix was lost: telemetry has a 1 s gap (50 messages at 50 Hz)
    ts = np.array([m.t for m in got["tel"]])
    assert np.diff(ts).max() > 0.8
    seqs = [m.seq for m in got["tel"]]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # and none lost around it
    tel = got["tel"][-1]
    assert tel.geo_zero == GEO_ZERO and tel.fix == 1
    assert abs(np.linalg.norm(tel.position[-1, :2]) - 20.0) < 0.05  # on the emulated circle
    sc = got["scan"][-1]
    assert sc.points.shape[1] == 3 and len(sc.points) > 300
    np.testing.assert_allclose(sc.mount_rpy, cfg.mount_rpy)
    assert wall_distance(np.asarray(sc.points)).max() < 0.01
