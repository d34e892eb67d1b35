"""3D LiDAR packets (issue 26): Velodyne and Ouster decoders, pcap import, NMEA → geographic zero, bad input.

Oracles: Velodyne points against an independent, deliberately simple per-spec decode written here (a loop over
blocks and channels with the manuals' timing tables and spherical → Cartesian formula in Velodyne's own frame)
and against velodyne-decoder; Ouster points against ouster-sdk's own ``XYZLut`` on the same packets. Both
libraries run in a separate environment the test builds (``.venv-oracle/``: ouster-sdk 1.0.1 pins packages this
project cannot share), in a subprocess; the tests that need it skip with the reason when it cannot be built.
Every file of ``f_3d_lidar_recordings`` is decoded.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, need_data

REC = "f_3d_lidar_recordings"
ORACLE_VENV = Path(os.environ.get("AEROTWIN_ORACLE_VENV", REPO / ".venv-oracle"))
ORACLE_PACKAGES = ["ouster-sdk==1.0.1", "velodyne-decoder==3.1.0"]


def rec(name: str) -> Path:
    return need_data(REC, name)


# ---------------------------------------------------------------- the oracle environment

_oracle_state: dict = {}


def oracle_python() -> Path:
    """The oracle venv's python (built once, cached in .venv-oracle/); skip the test when it cannot be built."""
    if "python" in _oracle_state:
        return _oracle_state["python"]
    if "skip" in _oracle_state:
        pytest.skip(_oracle_state["skip"])
    py = ORACLE_VENV / "bin" / "python"
    probe = [str(py), "-c", "import ouster.sdk.core, velodyne_decoder"]
    try:
        if not (py.exists() and subprocess.run(probe, capture_output=True, timeout=120).returncode == 0):
            subprocess.run([sys.executable, "-m", "venv", "--clear", str(ORACLE_VENV)], check=True, capture_output=True,
                           timeout=120)
            r = subprocess.run([str(py), "-m", "pip", "install", "-q", *ORACLE_PACKAGES], capture_output=True,
                               text=True, timeout=600)
            if r.returncode != 0:
                raise RuntimeError(r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "pip failed")
            if subprocess.run(probe, capture_output=True, timeout=120).returncode != 0:
                raise RuntimeError("the installed packages do not import")
    except (OSError, subprocess.SubprocessError, RuntimeError) as e:
        _oracle_state["skip"] = f"oracle venv {ORACLE_VENV} with {' '.join(ORACLE_PACKAGES)} cannot be built: {e}"
        pytest.skip(_oracle_state["skip"])
    _oracle_state["python"] = py
    return py


def run_oracle(script: str, out: Path, *args) -> dict:
    py = oracle_python()
    src = out.with_name(f"oracle_{out.stem}.py")  # not named as a package it imports
    src.write_text(textwrap.dedent(script))
    r = subprocess.run([str(py), str(src), str(out), *map(str, args)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return dict(np.load(out, allow_pickle=False))


OUSTER_ORACLE = """
    import sys, numpy as np
    from ouster.sdk import core, pcap
    out, pcap_path, meta = sys.argv[1:4]
    res = {}
    src = pcap.PcapFrameSetSource(pcap_path, meta=[meta])
    lut = core.XYZLut(src.sensor_info[0])
    k = 0
    for fs in src:
        sc = fs[0]
        if sc is None:
            continue
        for ret, field in enumerate(("RANGE", "RANGE2")):
            if not sc.has_field(field):
                continue
            r = sc.field(field)
            xyz = lut(r)
            beam, col = np.nonzero(r > 0)
            res[f"f{k}_{ret}_frame"] = np.array([sc.frame_id])
            res[f"f{k}_{ret}_beam"], res[f"f{k}_{ret}_col"] = beam, col
            res[f"f{k}_{ret}_xyz"] = xyz[beam, col]
            res[f"f{k}_{ret}_ts"] = sc.timestamp[col].astype(np.int64)
        k += 1
    imu = []
    for _, p in pcap.PcapPacketSource(pcap_path, meta=[meta]):
        if isinstance(p, core.ImuPacket):
            imu.append(np.concatenate([np.asarray(p.accel()).reshape(-1), np.asarray(p.gyro()).reshape(-1)]))
    res["imu"] = np.asarray(imu)
    np.savez(out, **res)
"""

VELODYNE_ORACLE = """
    import sys, numpy as np, velodyne_decoder as vd
    out, model, calib, packets = sys.argv[1:5]
    cfg = vd.Config(model=getattr(vd.Model, model))
    if calib != "-":
        cfg.calibration = vd.Calibration.read(calib)
    data = np.load(packets)
    dec = vd.StreamDecoder(cfg)
    clouds = []
    for t, p in zip(data["t"], data["payload"]):
        r = dec.decode(float(t), p.tobytes())
        if r is not None:
            clouds.append(r[1])
    r = dec.finish()
    if r is not None:
        clouds.append(r[1])
    np.savez(out, xyz=np.concatenate(clouds)[:, :3], n=np.array([len(c) for c in clouds]))
"""


# ---------------------------------------------------------------- the packets of each recording

def pcap_packets(name: str, port: int):
    from aerotwin.field.pcap import read_datagrams

    return [(g.t, g.payload) for g in read_datagrams(rec(name)) if g.dport == port]


def vlp32_packets():
    """The VLP-32C's raw packets from the rosbag2 (velodyne_msgs/VelodyneScan; the bag has no definitions)."""
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("builtin_interfaces/Time stamp\nuint8[1206] data",
                                   "velodyne_msgs/msg/VelodynePacket"))
    ts.register(get_types_from_msg("std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets",
                                   "velodyne_msgs/msg/VelodyneScan"))
    out = []
    with Reader(rec("vlp32_velodynescan_rosbag2")) as r:
        for conn, _t, raw in r.messages():
            for p in ts.deserialize_cdr(raw, conn.msgtype).packets:
                out.append((p.stamp.sec + p.stamp.nanosec * 1e-9, bytes(p.data)))
    return out


# ---------------------------------------------------------------- the independent Velodyne decode

# from the manuals: laser vertical angles (deg); VLP-32C from the calibration file the test reads itself
VLP16_ELEVATION = [-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15]
VLP16_VERTICAL_MM = [11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2]


def vlp32_calibration():
    import yaml

    doc = yaml.safe_load(rec("vlp32_nebula_calibration.yaml").read_text())
    lasers = sorted(doc["lasers"], key=lambda r: r["laser_id"])
    return ([math.degrees(r["vert_correction"]) for r in lasers], [-math.degrees(r["rot_correction"]) for r in lasers],
            float(doc["distance_resolution"]))


def spec_decode(packets, elevation, az_offset, unit_m, product, vertical_m=None):
    """Loop over blocks and channels, as the manuals describe the packet. Returns per return
    (packet index, laser, time offset µs from the packet stamp, azimuth deg, x, y, z in x-forward/y-left)."""
    rows = []
    for k, (_t, p) in enumerate(packets):
        assert len(p) == 1206 and p[1205] == product
        dual = p[1204] == 0x39
        az = [struct.unpack_from("<H", p, 100 * b + 2)[0] / 100.0 for b in range(12)]
        firing_steps = [(az[(f + 1) * (2 if dual else 1)] - az[f * (2 if dual else 1)]) % 360.0
                        for f in range((12 if not dual else 6) - 1)]
        firing_steps.append(firing_steps[-1])
        med = float(np.median(firing_steps))
        for b in range(12):
            assert p[100 * b] == 0xFF and p[100 * b + 1] == 0xEE
            fb = b // 2 if dual else b  # the firing this block belongs to
            nxt = (fb + 1) * (2 if dual else 1)  # the next firing's block
            prv = (fb - 1) * (2 if dual else 1)
            gap = (az[nxt] - az[b]) % 360.0 if nxt < 12 else (az[b] - az[prv]) % 360.0
            if gap > 4.0 * med + 1e-4 * 180 / math.pi:  # a stale block: not how far the head turned
                gap = med
            for c in range(32):
                d = struct.unpack_from("<H", p, 100 * b + 4 + 3 * c)[0]
                if d == 0:
                    continue
                if dual and b % 2 == 1 and d == struct.unpack_from("<H", p, 100 * (b - 1) + 4 + 3 * c)[0]:
                    continue  # the same return as last and strongest
                if product == 0x22:  # VLP-16: 2 sequences of 16 lasers per block, 55.296 µs each, 2.304 µs apart
                    seq, laser = divmod(c, 16)
                    t_off = 55.296 * (2 * fb + seq) + 2.304 * laser
                    in_block = (55.296 * seq + 2.304 * laser) / 110.592
                elif product == 0x21:  # HDL-32E: one 46.08 µs sequence of 32 lasers 1.152 µs apart
                    laser = c
                    t_off = 46.08 * fb + 1.152 * c
                    in_block = 1.152 * c / 46.08
                else:  # VLP-32C: one 55.296 µs sequence of 32 lasers firing in pairs 2.304 µs apart
                    laser = c
                    t_off = 55.296 * fb + 2.304 * (c // 2)
                    in_block = 2.304 * (c // 2) / 55.296
                azimuth = az[b] + gap * in_block
                R = d * unit_m
                w, a = math.radians(elevation[laser]), math.radians(azimuth + az_offset[laser])
                vc = vertical_m[laser] if vertical_m else 0.0  # the laser origin's height above the sensor's
                horiz = R * math.cos(w) - vc * math.sin(w)
                X, Y, Z = horiz * math.sin(a), horiz * math.cos(a), R * math.sin(w) + vc * math.cos(w)
                rows.append((k, laser, t_off, azimuth % 360.0, Y, -X, Z))  # Velodyne's Y is forward, X right
    return np.asarray(rows)


def stale_block(p: bytes) -> bool:
    az = np.asarray([struct.unpack_from("<H", p, 100 * b + 2)[0] for b in range(12)], float)
    step = np.mod(np.diff(az), 36000.0)
    return bool(step.max() > 4 * np.median(step) + 1)


def spec_rotation_counts(rows) -> list[int]:
    """Returns per rotation: a rotation ends where the firing azimuth falls back past 0."""
    counts, n, last = [], 0, None
    for az in rows[:, 3]:
        if last is not None and az < last - 180.0:
            counts.append(n)
            n = 0
        n += 1
        last = az
    return counts + [n]


VELODYNE_CASES = {
    "vlp16_gps_almeria.pcap": dict(product=0x22, name="VLP-16"),
    "vlp16_example.pcap": dict(product=0x22, name="VLP-16"),
    "vlp32_velodynescan_rosbag2": dict(product=0x28, name="VLP-32C"),
}


def velodyne_case(name):
    from aerotwin.field.velodyne import VelodyneDecoder

    if name.endswith(".pcap"):
        packets = pcap_packets(name, 2368)
        return packets, VelodyneDecoder(), (VLP16_ELEVATION, [0.0] * 16, 0.002, [v * 1e-3 for v in VLP16_VERTICAL_MM])
    cal = vlp32_calibration()
    return vlp32_packets(), VelodyneDecoder(rec("vlp32_nebula_calibration.yaml")), cal + (None,)


@pytest.mark.parametrize("name", sorted(VELODYNE_CASES))
def test_velodyne_against_a_per_spec_decode(name):
    from aerotwin.field.sweeps import SweepAssembler

    case = VELODYNE_CASES[name]
    packets, dec, (elev, az_off, unit, vertical) = velodyne_case(name)
    assert len(packets) > 50
    oracle = spec_decode(packets, elev, az_off, unit, case["product"], vertical)
    # our decode, in batches of a size that does not divide the packet count (results must not depend on it)
    parts = [dec.decode_batch([p for _, p in packets[i:i + 37]], [t for t, _ in packets[i:i + 37]])
             for i in range(0, len(packets), 37)]
    assert dec.product == case["name"]
    from aerotwin.field.sweeps import PacketPoints

    ours = PacketPoints.concat(parts)
    # point for point, in firing order
    assert len(ours) == len(oracle)
    np.testing.assert_array_equal(ours.ring, oracle[:, 1].astype(int))
    np.testing.assert_allclose(ours.xyz, oracle[:, 4:7], atol=1e-3)  # float32 math, mm
    stamps = np.asarray([struct.unpack_from("<I", p, 1200)[0] for _, p in packets], float)
    t_spec = stamps[oracle[:, 0].astype(int)] * 1e-6 + oracle[:, 2] * 1e-6
    np.testing.assert_allclose(ours.t - ours.t[0], t_spec - t_spec[0], atol=1e-6)  # float64 epoch s: 0.24 µs ulp
    # per rotation return counts
    asm = SweepAssembler(dec.product)
    sweeps = asm.add(ours) + asm.flush()
    assert [len(s.t) for s in sweeps] == spec_rotation_counts(oracle)
    # a known laser's elevation (the manual's table, not the code's): VLP-16 laser 0 at −15°, 15 at +15°;
    # VLP-32C laser 0 at −25°, laser 29 at +15°
    known = {0: -15.0, 15: 15.0} if case["product"] == 0x22 else {0: -25.0, 29: 15.0}
    for laser, deg in known.items():
        p = ours.xyz[ours.ring == laser].astype(float)
        assert len(p) > 100
        w, vc = math.radians(deg), (vertical[laser] if vertical else 0.0)  # seen from the laser's own origin
        el = np.degrees(np.arctan2(p[:, 2] - vc * math.cos(w), np.hypot(p[:, 0], p[:, 1]) + vc * math.sin(w)))
        assert np.abs(el - deg).max() < 0.01, (laser, el.min(), el.max())
    # azimuth order: within a rotation each laser's returns turn clockwise (seen from above), never back: the
    # forward steps between them (which may skip a cropped field of view) add up to less than one turn
    for s in sweeps:
        for laser in np.unique(s.ring):
            q = s.xyz[s.ring == laser].astype(float)
            if len(q) > 2:
                step = np.mod(np.diff(np.arctan2(-q[:, 1], q[:, 0])), 2 * np.pi)
                assert (step > 0).all() and step.sum() < 2 * np.pi, (laser, step.min(), step.sum())


def test_vlp32c_defaults_agree_with_the_calibration_file():
    """The VLP-32C's default angles (its manual's table, typed in the decoder) against nebula's calibration."""
    from aerotwin.field.velodyne import PRODUCTS, load_calibration

    elev, az_off, unit = vlp32_calibration()
    p = PRODUCTS[0x28]
    np.testing.assert_allclose(p.elevation_deg, elev, atol=0.01)
    np.testing.assert_allclose(p.azimuth_offset_deg, az_off, atol=0.01)
    assert unit == p.resolution
    cal = load_calibration(rec("velodyne_default_calib_VLP-16.xml"))  # db.xml, degrees
    np.testing.assert_allclose(np.degrees(cal.lasers(16, "VLP-16").vert), VLP16_ELEVATION, atol=1e-6)
    assert cal.resolution == pytest.approx(0.002)


@pytest.mark.parametrize("name", sorted(VELODYNE_CASES))
def test_velodyne_against_velodyne_decoder(name, tmp_path):
    """The same packets through velodyne-decoder (its own VLP-16 / VLP-32C calibration): the same returns."""
    from scipy.spatial import cKDTree

    packets, dec, _ = velodyne_case(name)
    # packets with a stale block (a step far beyond the others': the VLP-32C bag's last packet of each message)
    # are decoded differently by design (we take the median step, velodyne-decoder interpolates over the jump)
    clean = [(t, p) for t, p in packets if not stale_block(p)]
    assert len(clean) >= 0.98 * len(packets)
    packets = clean
    np.savez(tmp_path / "packets.npz", t=np.asarray([t for t, _ in packets]),
             payload=np.frombuffer(b"".join(p for _, p in packets), np.uint8).reshape(len(packets), 1206))
    model = "VLP16" if name.endswith(".pcap") else "VLP32C"
    calib = "-" if model == "VLP16" else rec("vlp32_nebula_calibration.yaml")
    ref = run_oracle(VELODYNE_ORACLE, tmp_path / "vd.npz", model, calib, tmp_path / "packets.npz")
    ours = dec.decode_batch([p for _, p in packets], [t for t, _ in packets])
    # velodyne-decoder drops returns closer than its min_range (and its scans cut at its own angle): compare
    # the returns both keep, nearest neighbour, both ways
    r_ref = np.linalg.norm(ref["xyz"], axis=1)
    mine = ours.xyz[np.linalg.norm(ours.xyz, axis=1) >= max(r_ref.min(), 0.0) - 1e-3]
    assert abs(len(mine) - len(ref["xyz"])) <= 0.001 * len(mine), (len(mine), len(ref["xyz"]))
    d, _ = cKDTree(ref["xyz"]).query(mine)
    assert np.quantile(d, 0.999) < 0.01 and np.median(d) < 0.002, (np.median(d), d.max())


# ---------------------------------------------------------------- Ouster against ouster-sdk

OUSTER_CASES = {
    "OS-1-128_v2.3.0_1024x10_lb_n3.pcap": "OS-1-128_v2.3.0_1024x10.json",
    "OS-0-32-U1_v2.2.0_1024x10.pcap": "OS-0-32-U1_v2.2.0_1024x10.json",
}


_ouster_refs: dict = {}


@pytest.mark.parametrize("backend", ["numba", "numpy"])
@pytest.mark.parametrize("name", sorted(OUSTER_CASES))
def test_ouster_against_ouster_sdk_xyzlut(name, backend, tmp_path, monkeypatch):
    """Both pixel passes (numba where the field extra installed it, the numpy one of a bare install)."""
    import aerotwin.field.ouster as ouster_mod
    from aerotwin.field.ouster import OusterDecoder
    from aerotwin.field.sweeps import PacketPoints

    if backend == "numpy":
        monkeypatch.setattr(ouster_mod, "_KERNEL", [None])
    elif ouster_mod._pixels_kernel() is None:
        pytest.skip("numba is not installed (the field extra)")
    meta = rec(OUSTER_CASES[name])
    if name not in _ouster_refs:
        _ouster_refs[name] = run_oracle(OUSTER_ORACLE, tmp_path / "ouster.npz", rec(name), meta)
    ref = _ouster_refs[name]
    dec = OusterDecoder(meta)
    W = dec.info.columns_per_frame
    packets = pcap_packets(name, 7502)
    ours = PacketPoints.concat([dec.decode_lidar_batch([p for _, p in packets[i:i + 10]],
                                                       [t for t, _ in packets[i:i + 10]])
                                for i in range(0, len(packets), 10)])
    col = np.rint(ours.azimuth * W / (2 * np.pi)).astype(int) % W
    frames = sorted({int(k.split("_")[0][1:]) for k in ref if k.startswith("f")})
    assert frames
    compared = 0
    for k in frames:
        fid = int(ref[f"f{k}_0_frame"][0])
        sel = ours.frame_id == fid
        rets = [r for r in (0, 1) if f"f{k}_{r}_xyz" in ref]
        beam = np.concatenate([ref[f"f{k}_{r}_beam"] for r in rets])
        rcol = np.concatenate([ref[f"f{k}_{r}_col"] for r in rets])
        rxyz = np.concatenate([ref[f"f{k}_{r}_xyz"] for r in rets])
        assert sel.sum() == len(rxyz), (fid, sel.sum(), len(rxyz))
        a = np.lexsort((rxyz[:, 0], rcol, beam))
        b = np.lexsort((ours.xyz[sel, 0], col[sel], ours.ring[sel]))
        np.testing.assert_array_equal(ours.ring[sel][b], beam[a])
        np.testing.assert_array_equal(col[sel][b], rcol[a])
        np.testing.assert_allclose(ours.xyz[sel][b], rxyz[a], atol=5e-4)  # 0.5 mm: float32 against float64
        # each point keeps its column's timestamp
        ts = np.concatenate([ref[f"f{k}_{r}_ts"] for r in rets])[a] * 1e-9
        np.testing.assert_allclose(ours.t[sel][b] - ours.t[sel][b].min(), ts - ts.min(), atol=1e-6)
        compared += len(rxyz)
    assert compared > 20000
    imu = [dec.decode_imu(p) for _, p in pcap_packets(name, 7503)]
    assert len(imu) == len(ref["imu"]) > 5
    np.testing.assert_allclose([s.accel for s in imu], ref["imu"][:, :3], rtol=1e-6, atol=1e-6)  # m/s²
    np.testing.assert_allclose([s.gyro for s in imu], ref["imu"][:, 3:], rtol=1e-6, atol=1e-7)  # rad/s


def test_ouster_frames_are_rotations():
    """One sweep per frame id; each complete one holds its frame's columns over one turn (0.1 s at 1024x10)."""
    from aerotwin.field.pcap_import import read_pcap

    name = "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
    s = read_pcap(rec(name), rec(OUSTER_CASES[name]))
    assert s.sensor == "OS-1-128" and len(s.sweeps) == 3 and len(s.imu) == 30
    for sw in s.sweeps:
        assert 0.099 <= sw.t.max() - sw.t.min() <= 0.1
        assert set(np.unique(sw.ring)) == set(range(128))


# ---------------------------------------------------------------- deskew

def test_deskew_against_per_point_placement():
    """A sensor turning and moving during its rotation: each point, placed in the world with the pose at its own
    time and seen back from the pose at the sweep's end (aerotwin.core.frames, one point at a time), is where
    deskew puts it."""
    from aerotwin.core.frames import interpolate_pose, rotation_zyx, scan_to_world
    from aerotwin.field.sweeps import Sweep, deskew

    rng = np.random.default_rng(5)
    n = 400
    t = np.sort(rng.uniform(10.0, 10.1, n))
    xyz = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
    sw = Sweep(t, xyz, np.zeros(n, np.float32), np.zeros(n, np.uint16))
    kt = np.array([9.9, 10.0, 10.05, 10.2])
    kp = np.array([[0, 0, 10], [1.0, 0.2, 10.1], [1.6, 0.5, 10.1], [3.0, 1.0, 10.3]])
    ka = np.array([[0, 0, 0], [0.02, -0.01, 0.1], [0.03, 0.0, 0.25], [0.05, 0.02, 0.6]])
    mo, mr = (0.1, 0.0, -0.2), (0.0, 0.3, 0.1)
    got = deskew(sw, kt, kp, ka, mo, mr)
    pe, ae = interpolate_pose(kt, kp, ka, [t.max()])
    Rm, Re = rotation_zyx(mr), rotation_zyx(ae[0])
    for i in range(0, n, 7):
        p, a = interpolate_pose(kt, kp, ka, [t[i]])
        w = scan_to_world(xyz[i:i + 1], p[0], a[0], mo, mr)[0].astype(float)
        back = Rm.T @ (Re.T @ (w - pe[0]) - np.asarray(mo))
        np.testing.assert_allclose(got[i], back, atol=2e-5)
    assert np.abs(got - xyz).max() > 0.5  # the motion was not nothing
    # standing still: the points as they are
    still = deskew(sw, kt, np.zeros((4, 3)), np.zeros((4, 3)), mo, mr)
    np.testing.assert_array_equal(still, xyz)


# ---------------------------------------------------------------- import pcap: the GNSS zero

def nmea_fixes_in(path: Path) -> list[tuple[float, float]]:
    """The $GPRMC positions in the raw bytes of a capture (the test's own reading of the sentence)."""
    out = []
    for m in re.finditer(rb"\$GPRMC,([^*]*)\*", path.read_bytes()):
        f = m.group(1).decode().split(",")
        if f[1] == "A":
            lat = int(f[2][:2]) + float(f[2][2:]) / 60.0
            lon = int(f[4][:3]) + float(f[4][3:]) / 60.0
            out.append((-lat if f[3] == "S" else lat, -lon if f[5] == "W" else lon))
    return out


def read_mcap(path):
    from aerotwin.bus_schema import Scan, Telemetry
    from aerotwin.field.mcap_io import read_recording

    tel, scans = [], []
    for k, _, p in read_recording(path):
        (scans.append(Scan.decode(p)) if k.endswith("/scan") else tel.append(Telemetry.decode(p)))
    return tel, scans


def test_vlp16_capture_geographic_zero_is_its_gprmc_fix(tmp_path):
    from aerotwin.field.pcap_import import main

    pcap = rec("vlp16_gps_almeria.pcap")
    out = tmp_path / "almeria.mcap"
    assert main([str(pcap), str(out)]) == 0
    tel, scans = read_mcap(out)
    fixes = nmea_fixes_in(pcap)
    assert len(fixes) == 57
    lat, lon = fixes[0]
    zero = tel[0].geo_zero
    assert all(t.geo_zero == zero for t in tel)
    # haversine distance of the zero from the fix
    R = 6371008.8
    p1, p2 = math.radians(lat), math.radians(zero[0])
    dl = math.radians(zero[1] - lon)
    d = 2 * R * math.asin(math.sqrt(math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2))
    assert d < 10.0, d
    # every scan is placed: a telemetry sample at (or before) its time, at the fix
    times = np.concatenate([t.times for t in tel])
    assert len(scans) == 5 and all(times.min() <= s.t <= times.max() for s in scans)
    assert np.abs(np.concatenate([t.position for t in tel])).max() < 1e-6


# ---------------------------------------------------------------- into the twin: every capture through the processor

PCAP_FLEETS = {  # fleet: (capture, metadata)
    "pcapalmeria": ("vlp16_gps_almeria.pcap", None),
    "pcapexample": ("vlp16_example.pcap", None),
    "pcapos1": ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "OS-1-128_v2.3.0_1024x10.json"),
    "pcapos0": ("OS-0-32-U1_v2.2.0_1024x10.pcap", "OS-0-32-U1_v2.2.0_1024x10.json"),
}
DELTA_OB, C_RANGE = 0.2, 120.0


def test_every_capture_replayed_through_the_processor_is_on_the_map(zenoh_router, tmp_path, proc_guard):
    """Each shared capture imported, replayed onto a real bus into the processor (a subprocess): every map point is
    a recorded return placed where its telemetry puts it, every return is on the map or within δ_ob of it (the
    novelty filter, Algorithm 1). The GPS capture's 3D Tiles export stands on the globe at its $GPRMC fix."""
    from scipy.spatial import cKDTree

    from aerotwin.bus_schema import keys
    from aerotwin.core.frames import scan_to_world
    from aerotwin.field.pcap_import import main
    from test_field_replay import _cloud, _replay, _try_cloud, _viewer_points

    from support.services import start_service

    # the processor's own overload limits: a --speed 0 replay paces itself on it, so every scan gets its step
    proc_guard.append(start_service("processor", zenoh_router, "--fleet", ",".join(PCAP_FLEETS), "--store", "",
                                    "--delta-ob", str(DELTA_OB), "--c-range", str(C_RANGE)))
    recs = {}
    for fleet, (name, meta) in PCAP_FLEETS.items():
        out = tmp_path / f"{fleet}.mcap"
        argv = [str(rec(name)), str(out), "--fleet", fleet, "--drone", "d0"]
        assert main(argv + (["--metadata", str(rec(meta))] if meta else [])) == 0
        recs[fleet] = read_mcap(out) + (out,)
    from conftest import client_session, wait_for

    steps = {f: 0 for f in PCAP_FLEETS}
    with client_session(zenoh_router) as s:
        subs = [s.declare_subscriber(keys.step(f, "d0"), lambda x, f=f: steps.__setitem__(f, steps[f] + 1))
                for f in PCAP_FLEETS]
        wait_for(lambda: all(_try_cloud(s, f) for f in PCAP_FLEETS), timeout=120,
                 what="the processor's map/cloud queryables")
        for fleet, (_, _, out) in recs.items():
            _replay(zenoh_router, out)
        wait_for(lambda: all(steps[f] >= len(recs[f][1]) for f in PCAP_FLEETS), timeout=60,
                 progress=lambda: sum(steps.values()), what=lambda: f"a step for every scan: {steps}")
        clouds = {f: _cloud(s, f)[0] for f in PCAP_FLEETS}
        for sub in subs:
            sub.undeclare()
        # the viewer shows one: it fetches every map point of the OS-1-128's fleet (its heartbeat counts them)
        _viewer_points(zenoh_router, s, "pcapos1", len(clouds["pcapos1"]))
        # the GPS capture's map as 3D Tiles, from the running processor
        tiles = tmp_path / "almeria_tiles"
        p = subprocess.run([sys.executable, "-m", "aerotwin.cli", "export", "--fleet", "pcapalmeria", str(tiles),
                            "--format", "3dtiles", "--store", "", "--mesh-timeout-s", "1", *bus_argv_of(zenoh_router)],
                           cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
                           timeout=180)
        assert p.returncode == 0, p.stdout + p.stderr
    for fleet, (tel, scans, _) in recs.items():
        times = np.concatenate([t.times for t in tel])
        pos = np.concatenate([t.position for t in tel])
        att = np.concatenate([t.attitude for t in tel])
        direct = []
        for sc in scans:
            k = int(np.argmin(np.abs(times - sc.t)))
            w = scan_to_world(sc.points, pos[k], att[k], sc.mount_offset, sc.mount_rpy)
            direct.append(w[np.linalg.norm(sc.points, axis=1) <= C_RANGE])
        direct = np.concatenate(direct)
        pts = clouds[fleet]
        assert len(pts) > 100, fleet  # δ_ob thins: the almeria returns all lie within 3 m
        d_map, _ = cKDTree(direct).query(pts)
        assert np.percentile(d_map, 99) < 0.05, (fleet, np.percentile(d_map, 99))
        d_cover, _ = cKDTree(pts).query(direct)
        assert np.percentile(d_cover, 99.9) < DELTA_OB + 0.05, (fleet, d_cover.max())
    # the tileset's root transform: the ENU frame of the zero, in ECEF — at the capture's $GPRMC fix (h 0)
    import pymap3d

    ts = json.loads((tiles / "tileset.json").read_text())
    m = np.asarray(ts["root"]["transform"], float).reshape(4, 4).T  # glTF / 3D Tiles: column-major
    lat, lon = nmea_fixes_in(rec("vlp16_gps_almeria.pcap"))[0]
    fix_ecef = np.asarray(pymap3d.geodetic2ecef(lat, lon, 0.0))
    assert np.linalg.norm(m[:3, 3] - fix_ecef) < 10.0


def bus_argv_of(endpoint):
    from conftest import bus_argv

    return bus_argv(endpoint)


# ---------------------------------------------------------------- the pcap reader against the test's own writer

def _frame(dport: int, payload: bytes, ident: int = 1, offset: int = 0, more: bool = False, udp: bool = True):
    body = (struct.pack(">HHHH", 40000, dport, 8 + len(payload), 0) + payload) if udp else payload
    ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(body), ident, (0x2000 if more else 0) | (offset // 8), 64,
                     17, 0, bytes([192, 168, 1, 201]), bytes([192, 168, 1, 77]))
    return b"\xff" * 6 + b"\x02" * 6 + b"\x08\x00" + ip + body


def write_pcap(path: Path, frames, nano: bool = False) -> Path:
    """Classic libpcap, Ethernet: frames = [(t, ethernet bytes)]."""
    with open(path, "wb") as f:
        f.write(struct.pack("<IHHiIII", 0xA1B23C4D if nano else 0xA1B2C3D4, 2, 4, 0, 0, 262144, 1))
        for t, fr in frames:
            sec = int(t)
            sub = int(round((t - sec) * (1e9 if nano else 1e6)))
            f.write(struct.pack("<IIII", sec, sub, len(fr), len(fr)) + fr)
    return path


def write_pcapng(path: Path, frames) -> Path:
    """pcapng: a section header, one interface (Ethernet, if_tsresol 9: ns), enhanced packet blocks."""
    def block(btype, body):
        body += b"\x00" * (-len(body) % 4)
        return struct.pack("<II", btype, len(body) + 12) + body + struct.pack("<I", len(body) + 12)

    with open(path, "wb") as f:
        f.write(block(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1)))
        f.write(block(1, struct.pack("<HHI", 1, 0, 262144) + struct.pack("<HHB3x", 9, 1, 9) + struct.pack("<HH", 0, 0)))
        for t, fr in frames:
            ns = int(round(t * 1e9))
            f.write(block(6, struct.pack("<IIIII", 0, ns >> 32, ns & 0xFFFFFFFF, len(fr), len(fr)) + fr))
    return path


def test_pcap_reader_against_its_own_writer(tmp_path):
    """pcap (µs and ns) and pcapng give back the datagrams written, an IPv4 datagram sent as fragments (out of
    order) comes back whole, other protocols are counted."""
    from aerotwin.field.pcap import PcapStats, read_datagrams

    rng = np.random.default_rng(2)
    grams = [(1.6e9 + 0.001 * k + 1e-7 * k, 2368 + k % 2, rng.bytes(int(rng.integers(1, 1400)))) for k in range(40)]
    frames = [(t, _frame(p, pl, ident=k)) for k, (t, p, pl) in enumerate(grams)]
    big = rng.bytes(12608)  # an Ouster legacy packet: eight fragments
    udp = struct.pack(">HHHH", 40000, 7502, 8 + len(big), 0) + big
    frags = [(2e9, _frame(7502, udp[o:o + 1480], ident=999, offset=o, more=o + 1480 < len(udp), udp=False))
             for o in range(0, len(udp), 1480)]
    frames += [frags[0]] + frags[:0:-1]  # the last fragments first
    frames.append((2e9, b"\xff" * 12 + b"\x08\x06" + b"\x00" * 28))  # ARP
    for kind, path in (("pcap", write_pcap(tmp_path / "a.pcap", frames)),
                       ("pcap-ns", write_pcap(tmp_path / "b.pcap", frames, nano=True)),
                       ("pcapng", write_pcapng(tmp_path / "c.pcapng", frames))):
        st = PcapStats()
        got = list(read_datagrams(path, st))
        assert [(g.dport, g.payload) for g in got] == [(p, pl) for _, p, pl in grams] + [(7502, big)], kind
        tol = 1e-6 if kind == "pcap" else 5e-7  # float64 epoch seconds: a 0.24 µs ulp
        np.testing.assert_allclose([g.t for g in got[:40]], [t for t, _, _ in grams], atol=tol, rtol=0)
        assert st.not_udp == 1 + len(frags) - 1 and not st.errors, (kind, st)


# ---------------------------------------------------------------- bad input: one line, the rest imported

def run_import(*args):
    r = subprocess.run([sys.executable, "-m", "aerotwin.cli", "import", "pcap", *map(str, args)], cwd=REPO,
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    return r.returncode, [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]


def rewrite(src: Path, dst: Path, change) -> Path:
    """The capture's datagrams, each through ``change(k, dport, payload)`` (None drops it), re-written."""
    from aerotwin.field.pcap import read_datagrams

    frames = []
    for k, g in enumerate(read_datagrams(src)):
        p = change(k, g.dport, g.payload)
        if p is not None:
            frames.append((g.t, _frame(g.dport, p, ident=k & 0xFFFF)))
    return write_pcap(dst, frames)


def test_truncated_capture_imports_what_it_holds(tmp_path):
    src = rec("vlp16_gps_almeria.pcap")
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(src.read_bytes()[:250_000])  # mid-record
    rc, lines = run_import(cut, tmp_path / "cut.mcap")
    assert rc == 0
    bad = [ln for ln in lines if "truncated record" in ln]
    assert len(bad) == 1 and str(cut) in bad[0], lines
    _, scans = read_mcap(tmp_path / "cut.mcap")
    # the oracle: the complete records before the cut, decoded on their own
    from aerotwin.field.velodyne import VelodyneDecoder

    whole = pcap_packets("vlp16_gps_almeria.pcap", 2368)
    k = int(re.search(r"\((\d+) VLP-16 packets decoded", [ln for ln in lines if "decoded" in ln][0]).group(1))
    assert 100 < k < len(whole)
    ref = VelodyneDecoder().decode_batch([p for _, p in whole[:k]], [t for t, _ in whole[:k]])
    assert sum(len(s.points) for s in scans) == len(ref)


def test_unknown_product_and_foreign_packets_are_one_line_each(tmp_path):
    src = rec("vlp16_gps_almeria.pcap")

    def change(k, dport, p):
        if dport == 2368 and k % 10 == 3:
            return p[:1205] + b"\x99"  # an unknown product id
        if dport == 2368 and k % 10 == 7:
            return p[:1000]  # cut short: the block flag is there, the rest is not
        return p

    bad = rewrite(src, tmp_path / "bad.pcap", change)
    rc, lines = run_import(bad, tmp_path / "bad.mcap")
    assert rc == 0, lines
    unknown = [ln for ln in lines if "unknown Velodyne product id 0x99" in ln]
    short = [ln for ln in lines if "1000 bytes" in ln]
    assert len(unknown) == 1 and len(short) == 1 and all(str(bad) in ln for ln in unknown + short), lines
    # the rest imported: every good packet's returns (the oracle: the good packets decoded alone)
    from aerotwin.field.pcap import read_datagrams
    from aerotwin.field.velodyne import VelodyneDecoder

    good = [(g.t, g.payload) for k, g in enumerate(read_datagrams(src)) if g.dport == 2368 and k % 10 not in (3, 7)]
    n_bad = sum(1 for k, g in enumerate(read_datagrams(src)) if g.dport == 2368 and k % 10 == 3)
    assert f"({n_bad} packets)" in unknown[0]
    ref = VelodyneDecoder().decode_batch([p for _, p in good], [t for t, _ in good])
    _, scans = read_mcap(tmp_path / "bad.mcap")
    assert sum(len(s.points) for s in scans) == len(ref)


def test_metadata_not_matching_the_packets(tmp_path):
    pcap = rec("OS-1-128_v2.3.0_1024x10_lb_n3.pcap")
    other = rec("OS-0-32-U1_v2.2.0_1024x10.json")  # another sensor: same packet size, another init id
    rc, lines = run_import(pcap, tmp_path / "x.mcap", "--metadata", other)
    assert rc == 2
    err = [ln for ln in lines if "initialization id" in ln]
    assert len(err) == 1 and str(pcap) in err[0] and str(other) in err[0], lines
    rc, lines = run_import(pcap, tmp_path / "y.mcap")  # Ouster packets, no metadata at all
    assert rc == 2 and len([ln for ln in lines if "--metadata" in ln]) == 1, lines
    # some packets of the right sensor cut short: one line, the others imported
    meta = rec("OS-1-128_v2.3.0_1024x10.json")
    cut = rewrite(pcap, tmp_path / "cut.pcap", lambda k, d, p: p[:8000] if d == 7502 and k % 9 == 4 else p)
    rc, lines = run_import(cut, tmp_path / "z.mcap", "--metadata", meta)
    assert rc == 0
    err = [ln for ln in lines if "8000 bytes" in ln]
    assert len(err) == 1 and "does not match" in err[0], lines
    _, scans = read_mcap(tmp_path / "z.mcap")
    assert len(scans) == 3
    from aerotwin.field.ouster import OusterDecoder
    from aerotwin.field.pcap import read_datagrams

    good = [g.payload for k, g in enumerate(read_datagrams(pcap)) if g.dport == 7502 and k % 9 != 4]
    assert sum(len(s.points) for s in scans) == len(OusterDecoder(meta).decode_lidar_batch(good))


def test_not_a_capture_is_one_line(tmp_path):
    junk = tmp_path / "junk.pcap"
    junk.write_bytes(b"hello, this is not a capture" * 10)
    rc, lines = run_import(junk, tmp_path / "j.mcap")
    assert rc == 2 and len(lines) == 1 and str(junk) in lines[0] and "neither pcap nor pcapng" in lines[0]


# ---------------------------------------------------------------- products and modes no shared file has

HDL32E_ELEVATION = [-30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33, -25.33, -4.00, -24.00, -2.67, -22.67,
                    -1.33, -21.33, 0.00, -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00, 5.33, -14.67, 6.67, -13.33,
                    8.00, -12.00, 9.33, -10.67, 10.67]  # the HDL-32E manual's laser table


def synthetic_packets(product: int, mode: int, n: int, rng, step_cdeg: int):
    """Packets as the manuals lay them out: random distances (some 0: no return), intensities, azimuths turning
    ``step_cdeg`` hundredths of a degree per firing; in dual mode the pair's second block repeats some returns."""
    out, az = [], 35000  # crossing 360° within the run
    t_us = 1_000_000
    for _ in range(n):
        body = bytearray()
        firings = 6 if mode == 0x39 else 12
        for f in range(firings):
            d = rng.integers(0, 40000, 32) * (rng.random(32) > 0.2)
            i = rng.integers(0, 256, 32)
            blocks = [d]
            if mode == 0x39:
                d2 = np.where(rng.random(32) < 0.5, d, rng.integers(0, 40000, 32))
                blocks.append(d2)
            for dd in blocks:
                body += b"\xff\xee" + struct.pack("<H", az % 36000)
                for c in range(32):
                    body += struct.pack("<HB", int(dd[c]), int(i[c]))
            az += step_cdeg
        body += struct.pack("<IBB", t_us, mode, product)
        t_us += 1331
        out.append((t_us * 1e-6, bytes(body)))
    return out


@pytest.mark.parametrize("product,mode", [(0x21, 0x37), (0x22, 0x39), (0x22, 0x38), (0x28, 0x39)])
def test_velodyne_products_and_return_modes_against_the_per_spec_decode(product, mode):
    """HDL-32E, and dual / last return: packets laid out by the test, decoded by ours and by the loop oracle."""
    from aerotwin.field.velodyne import VelodyneDecoder

    rng = np.random.default_rng(product * 7 + mode)
    packets = synthetic_packets(product, mode, 60, rng, 20 if product != 0x21 else 16)
    if product == 0x21:
        elev, az_off, unit, vert = HDL32E_ELEVATION, [0.0] * 32, 0.002, None
        dec = VelodyneDecoder()
    elif product == 0x22:
        elev, az_off, unit, vert = VLP16_ELEVATION, [0.0] * 16, 0.002, [v * 1e-3 for v in VLP16_VERTICAL_MM]
        dec = VelodyneDecoder()
    else:
        elev, az_off, unit = vlp32_calibration()
        vert, dec = None, VelodyneDecoder(rec("vlp32_nebula_calibration.yaml"))
    oracle = spec_decode(packets, elev, az_off, unit, product, vert)
    ours = dec.decode_batch([p for _, p in packets], [t for t, _ in packets])
    assert dec.return_mode == {0x37: "strongest", 0x38: "last", 0x39: "dual"}[mode]
    assert len(ours) == len(oracle) > 1000
    np.testing.assert_array_equal(ours.ring, oracle[:, 1].astype(int))
    np.testing.assert_allclose(ours.xyz, oracle[:, 4:7], atol=1e-3)
    stamps = np.asarray([struct.unpack_from("<I", p, 1200)[0] for _, p in packets], float)
    t_spec = stamps[oracle[:, 0].astype(int)] * 1e-6 + oracle[:, 2] * 1e-6
    np.testing.assert_allclose(ours.t - ours.t[0], t_spec - t_spec[0], atol=1e-6)


def test_ouster_legacy_packets_against_ouster_sdk(tmp_path):
    """The LEGACY lidar format (FW < 2.2, or a sensor set to it): the OS-1-128's real returns re-laid out as legacy
    columns by the test (16-byte column header, 12-byte pixels, the status word), a metadata JSON saying LEGACY;
    ouster-sdk's XYZLut on that capture is the oracle."""
    from aerotwin.field.ouster import OusterDecoder
    from aerotwin.field.pcap import read_datagrams

    name = "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
    meta = json.loads(rec(OUSTER_CASES[name]).read_text())
    H, C = meta["data_format"]["pixels_per_column"], meta["data_format"]["columns_per_packet"]
    frames = []
    for k, g in enumerate(read_datagrams(rec(name))):
        p = g.payload
        if g.dport != 7502:
            frames.append((g.t, _frame(g.dport, p, ident=k)))
            continue
        fid = struct.unpack_from("<H", p, 2)[0]
        out = bytearray()
        for c in range(C):
            o = 32 + c * (12 + 4 * H)
            ts, mid, status = struct.unpack_from("<QHH", p, o)
            out += struct.pack("<QHHI", ts, mid, fid, mid * 88)  # 90112 encoder ticks a turn
            for b in range(H):
                word = struct.unpack_from("<I", p, o + 12 + 4 * b)[0]
                rng_mm, refl, nir = (word & 0x7FFF) * 8, (word >> 16) & 0xFF, (word >> 24) * 16
                out += struct.pack("<IHHHH", rng_mm, refl, 0, nir, 0)
            out += struct.pack("<I", 0xFFFFFFFF if status & 1 else 0)
        frames.append((g.t, _frame(7502, bytes(out), ident=k)))
    pcap = write_pcap(tmp_path / "legacy.pcap", frames)
    meta["data_format"]["udp_profile_lidar"] = "LEGACY"
    (tmp_path / "legacy.json").write_text(json.dumps(meta))
    ref = run_oracle(OUSTER_ORACLE, tmp_path / "legacy.npz", pcap, tmp_path / "legacy.json")
    dec = OusterDecoder(tmp_path / "legacy.json")
    assert dec.info.packet_bytes == C * (16 + 12 * H + 4)
    packets = [g.payload for g in read_datagrams(pcap) if g.dport == 7502]
    ours = dec.decode_lidar_batch(packets)
    W = dec.info.columns_per_frame
    col = np.rint(ours.azimuth * W / (2 * np.pi)).astype(int) % W
    n = 0
    for k in sorted({int(key.split("_")[0][1:]) for key in ref if key.startswith("f")}):
        sel = ours.frame_id == int(ref[f"f{k}_0_frame"][0])
        rx, rb, rc = ref[f"f{k}_0_xyz"], ref[f"f{k}_0_beam"], ref[f"f{k}_0_col"]
        assert sel.sum() == len(rx)
        a, b = np.lexsort((rc, rb)), np.lexsort((col[sel], ours.ring[sel]))
        np.testing.assert_allclose(ours.xyz[sel][b], rx[a], atol=5e-4)
        n += len(rx)
    assert n > 300000


def test_nmea_sentences():
    """$GPGGA / $GPRMC as the NMEA 0183 examples give them (checksums computed here), in a position packet."""
    from datetime import datetime, timezone

    from aerotwin.field.velodyne import parse_nmea, parse_position_packet

    def sentence(body: str) -> str:
        c = 0
        for ch in body.encode():
            c ^= ch
        return f"${body}*{c:02X}"

    gga = sentence("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
    assert gga.endswith("*47")  # the NMEA reference's own example checksum
    f = parse_nmea(gga, datetime(1994, 3, 23, tzinfo=timezone.utc))
    assert f.lat == pytest.approx(48 + 7.038 / 60) and f.lon == pytest.approx(11 + 31.0 / 60)
    assert f.height == pytest.approx(545.4 + 46.9) and f.quality == 1 and f.valid
    assert f.t == datetime(1994, 3, 23, 12, 35, 19, tzinfo=timezone.utc).timestamp()
    rmc = sentence("GPRMC,225446,A,4916.45,N,12311.12,W,000.5,054.7,191194,020.3,E")
    r = parse_nmea(rmc)
    assert r.lat == pytest.approx(49 + 16.45 / 60) and r.lon == pytest.approx(-(123 + 11.12 / 60))
    assert r.t == datetime(1994, 11, 19, 22, 54, 46, tzinfo=timezone.utc).timestamp() and r.valid
    assert r.speed == pytest.approx(0.5 * 1852 / 3600, rel=1e-4)
    assert parse_nmea(rmc[:-2] + "00") is None  # a bad checksum
    void = sentence("GPRMC,225446,V,4916.45,N,12311.12,W,000.5,054.7,191194,020.3,E")
    assert parse_nmea(void).valid is False
    packet = bytes(206) + rmc.encode() + b"\r\n"
    assert parse_position_packet(packet + bytes(512 - len(packet))).lat == r.lat
    assert parse_position_packet(bytes(512)) is None  # no GPS connected
