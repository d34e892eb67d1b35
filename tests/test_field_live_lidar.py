"""The live 3D LiDAR path (issue 26): ``aerotwin field --lidar velodyne://… / ouster://… --emulate-pcap`` — the
capture's packets over real UDP on 127.0.0.1 into the field service (a subprocess on a real zenoh router) — gives
the Scans that ``aerotwin import pcap`` of the same file writes (the oracle: the recorded path, read back from its
MCAP): as many, point for point, with the same relative times."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO, bus_argv, client_session, free_port, need_data, stop_output, wait_for

REC = "f_3d_lidar_recordings"


def imported_scans(pcap, tmp_path, metadata=None):
    from aerotwin.bus_schema import Scan
    from aerotwin.field.mcap_io import read_recording
    from aerotwin.field.pcap_import import main

    out = tmp_path / "imported.mcap"
    assert main([str(pcap), str(out)] + (["--metadata", str(metadata)] if metadata else [])) == 0
    return [Scan.decode(p) for k, _, p in read_recording(out) if k.endswith("/scan")]


CASES = {
    "velodyne": ("vlp16_gps_almeria.pcap", None, "velodyne://127.0.0.1:{p}?position={q}"),
    "ouster": ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "OS-1-128_v2.3.0_1024x10.json", "ouster://127.0.0.1:{p}?imu={q}"),
}


@pytest.mark.parametrize("kind", sorted(CASES))
def test_emulated_capture_through_the_live_path_gives_the_imported_scans(kind, zenoh_router, tmp_path, proc_guard):
    from aerotwin.bus_schema import Health, Scan, keys

    name, meta, url = CASES[kind]
    pcap = need_data(REC, name)
    metadata = need_data(REC, meta) if meta else None
    want = imported_scans(pcap, tmp_path, metadata)
    assert len(want) >= 3
    got, beats = [], []
    fleet, drone = "live3d", kind
    with client_session(zenoh_router) as s:
        sub = s.declare_subscriber(keys.scan(fleet, drone), lambda x: got.append(Scan.decode(x.payload.to_bytes())))
        hsub = s.declare_subscriber(keys.health("field", "*"),
                                    lambda x: beats.append(Health.decode(x.payload.to_bytes())))
        argv = [sys.executable, "-m", "aerotwin.field", "--lidar", url.format(p=free_port(), q=free_port()),
                "--emulate-pcap", str(pcap), "--fleet", fleet, "--drone", drone, "--mount-offset", "0,0,0",
                "--mount-rpy", "0,0,0", *bus_argv(zenoh_router), "--log-level", "INFO"]
        if metadata:
            argv += ["--metadata", str(metadata)]
        proc = subprocess.Popen(argv, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        proc_guard.append(proc)
        # the capture lasts < 0.4 s; the service's start-up and a busy machine set the deadline (by progress)
        wait_for(lambda: len(got) >= len(want) or proc.poll() is not None, timeout=60, progress=lambda: len(got),
                 what=lambda: f"{len(want)} scans from the live path, got {len(got)}")
        wait_for(lambda: beats and beats[-1].values.get("lidar_packets", 0) > 0, timeout=10,
                 what="the field heartbeat's lidar figures")
        out = stop_output(proc)
        sub.undeclare()
        hsub.undeclare()
    assert len(got) == len(want), out[-3000:]
    v = beats[-1].values
    assert v["lidar_bad_packets"] == 0 and v["lidar_dropped"] == 0
    if kind == "velodyne":
        assert v["gnss_fixes"] == 1  # the capture's $GPRMC (one second's sentence, repeated)
    t0_got, t0_want = got[0].t, want[0].t
    for g, w in zip(got, want):
        assert g.seq == w.seq
        np.testing.assert_array_equal(g.points, w.points)
        assert g.t - t0_got == pytest.approx(w.t - t0_want, abs=1e-6)
        assert g.intensity is not None and len(g.intensity) == len(g.points)
        np.testing.assert_array_equal(g.intensity, w.intensity)  # the import keeps each point's intensity too


def test_a_bad_lidar_address_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "aerotwin.field", "--lidar", "ouster://127.0.0.1:7502",
                        "--no-multicast-scouting"], cwd=REPO, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if "--metadata" in ln]
    assert len(lines) == 1, r.stdout + r.stderr
