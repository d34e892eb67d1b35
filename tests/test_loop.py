"""The closed loop at the sim's speed (issue 12): the batched Kalman filter against filterpy, a mixed fleet of a
sim and the field emulator on processors that split the fleets between them, whole-block rejection of bad
telemetry, and ``aerotwin up --train`` seen in the viewer's trainer panel.

The processes are the real ones (``aerotwin processor``, ``aerotwin sim``, ``aerotwin field --emulate``,
``aerotwin up``) on a real zenoh router on a free port.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from aerotwin.bus_schema import Cmd, Health, MapPoints, Scan, Step, Telemetry, keys
from aerotwin.common.bus import query_all, zenoh_config
from aerotwin.processor.kalman import KalmanParams, PoseTracker
from conftest import bus_argv, free_port, wait_for

REPO = Path(__file__).resolve().parent.parent
GEO = (35.0456, -85.3097, 210.0)


# ---------------------------------------------------------------- the batched Kalman filter

def filterpy_track(t, z, v, p: KalmanParams) -> np.ndarray:
    """The oracle: filterpy's KalmanFilter, one predict(F, Q) + update(z) per sample, the 6-state model as
    docs/design.md §4.6 states it. Rows: filtered [x, y, z, vx, vy, vz] after each sample."""
    from filterpy.kalman import KalmanFilter

    nz = 6 if p.use_velocity else 3
    kf = KalmanFilter(dim_x=6, dim_z=nz)
    kf.x = np.concatenate([z[0], v[0] if p.use_velocity else np.zeros(3)]).reshape(6, 1)
    kf.H = np.eye(nz, 6)
    kf.R = np.diag([p.sigma_xy ** 2] * 2 + [p.sigma_z ** 2] + ([p.sigma_v ** 2] * 3 if p.use_velocity else []))
    kf.P = np.diag([p.sigma_xy ** 2] * 2 + [p.sigma_z ** 2] + [p.sigma_v ** 2 if p.use_velocity else 25.0] * 3)
    out = [kf.x[:, 0].copy()]
    for k in range(1, len(t)):
        dt = t[k] - t[k - 1]
        F = np.eye(6)
        F[0:3, 3:6] = np.eye(3) * dt
        q = p.accel_q
        Q = np.zeros((6, 6))
        Q[0:3, 0:3] = np.eye(3) * q * dt ** 3 / 3
        Q[0:3, 3:6] = Q[3:6, 0:3] = np.eye(3) * q * dt ** 2 / 2
        Q[3:6, 3:6] = np.eye(3) * q * dt
        kf.predict(F=F, Q=Q)
        kf.update((np.concatenate([z[k], v[k]]) if p.use_velocity else z[k]).reshape(-1, 1))
        out.append(kf.x[:, 0].copy())
    return np.array(out)


@pytest.mark.parametrize("use_velocity", [True, False])
def test_batched_kalman_equals_filterpy_sample_for_sample(use_velocity):
    rng = np.random.default_rng(3)
    n = 2000
    t = 5.0 + np.cumsum(rng.uniform(0.001, 0.03, n))  # irregular sample times
    truth = np.column_stack([3 * np.sin(0.5 * t) + t, 2 * np.cos(0.3 * t), 20 + np.sin(t)])
    z = truth + rng.normal(0, [2.1, 2.1, 0.5], (n, 3))
    v = np.gradient(truth, t, axis=0) + rng.normal(0, 0.1, (n, 3))
    p = KalmanParams(use_velocity=use_velocity, history_s=1e9)
    tr = PoseTracker(p)
    cuts = np.unique(np.concatenate([[0, 1, 2], rng.integers(3, n, 40), [n]]))  # blocks of 1 .. hundreds of samples
    for a, b in zip(cuts[:-1], cuts[1:]):
        assert tr.update_block(t[a:b], z[a:b], np.zeros((b - a, 3)), v[a:b]) in ("ok", "init")
    ours = tr._buf[: tr._n]
    assert len(ours) == n
    np.testing.assert_array_equal(ours[:, 0], t)
    np.testing.assert_allclose(ours[:, 1:7], filterpy_track(t, z, v, p), rtol=0, atol=1e-9)


# ---------------------------------------------------------------- a mixed fleet on two processors

class Bus:
    """What the test hears: scans, steps, raw telemetry samples per drone, and processor heartbeats."""

    def __init__(self, session: zenoh.Session, fleet: str):
        self.lock = threading.Lock()
        self.scans: dict[str, list[Scan]] = {}
        self.steps: dict[str, list[Step]] = {}
        self.tel: dict[str, list[Telemetry]] = {}
        self.health: dict[str, Health] = {}

        def add(store, decode):
            def on(sample):
                _, drone, _ = keys.parse_drone_key(str(sample.key_expr))
                msg = decode(sample.payload.to_bytes())
                with self.lock:
                    store.setdefault(drone, []).append(msg)
            return on

        def on_health(sample):
            h = Health.decode(sample.payload.to_bytes())
            with self.lock:
                self.health[h.instance] = h

        self.subs = [session.declare_subscriber(keys.scan(fleet, "*"), add(self.scans, Scan.decode)),
                     session.declare_subscriber(keys.step(fleet, "*"), add(self.steps, Step.decode)),
                     session.declare_subscriber(keys.telemetry(fleet, "*"), add(self.tel, Telemetry.decode)),
                     session.declare_subscriber(keys.health("processor", "*"), on_health)]

    def n(self, what: str, drone: str) -> int:
        with self.lock:
            return len(getattr(self, what).get(drone, []))


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """A router; two processors that both offer to serve every fleet ('*'); a free-running sim (s0) and the field
    adapter against its emulated RPLIDAR and MAVLink devices (f0) mapping one fleet, 'mix'."""
    tmp = tmp_path_factory.mktemp("loop")
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[ep], no_multicast_scouting=True))
    session = zenoh.open(zenoh_config("client", connect=[ep], no_multicast_scouting=True))
    bus = Bus(session, "mix")
    procs, logs = [], {}

    def start(name, *argv):
        logs[name] = tmp / f"{name}.log"
        procs.append(subprocess.Popen([sys.executable, "-m", *argv], cwd=REPO, stdout=open(logs[name], "wb"),
                                      stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"}))

    geo = ",".join(map(str, GEO))
    for i in range(2):
        start(f"p{i}", "aerotwin.processor", *bus_argv(ep), "--instance", f"p{i}", "--fleet", "*", "--store", "")
    wait_for(lambda: len(bus.health) == 2, 60, 0.2, what="both processors' heartbeats")
    start("sim", "aerotwin.sim", *bus_argv(ep), "--instance", "s0", "--fleet", "mix", "--drone", "s0", "--run", "free",
          "--rate", "4", "--altitude-lock", "--geo-zero", geo)
    start("field", "aerotwin.field", *bus_argv(ep), "--instance", "f0", "--fleet", "mix", "--drone", "f0", "--emulate",
          "--geo-zero", geo)
    # the free-running sim flies the latest cmd's action: +x, -x, +x, ... so that its scans are taken in motion
    cmd_pub = session.declare_publisher(keys.cmd("mix", "s0"))
    stop = threading.Event()

    def fly():
        k = 0
        while not stop.wait(0.25):
            cmd_pub.put(Cmd(t=0.0, seq=k, action=k % 2).encode())
            k += 1

    threading.Thread(target=fly, daemon=True).start()
    try:
        # ~10 s of both drones: 4 sim steps/s, ~10 RPLIDAR revolutions/s
        wait_for(lambda: bus.n("steps", "s0") >= 12 and bus.n("steps", "f0") >= 30, 120, 0.2,
                 what="steps of the sim (12) and of the field drone (30) from the processors")
        yield ep, session, bus, logs
    finally:
        stop.set()
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        session.close()
        router.close()


def test_two_processors_never_both_answer_one_fleet(mixed):
    ep, session, bus, logs = mixed
    wait_for(lambda: all("fleets_served" in h.values or "fleets_refused" in h.values for h in bus.health.values()), 10,
             what="both processors reporting their fleets")
    with bus.lock:
        served = {inst: h.values.get("fleets_served", "") for inst, h in bus.health.items()}
        refused = {inst: h.values.get("fleets_refused", 0) for inst, h in bus.health.items()}
    owners = [inst for inst, f in served.items() if "mix" in f.split(",")]
    assert len(owners) == 1, served
    other = next(i for i in served if i != owners[0])
    assert refused[other] >= 1, (served, refused)
    # every scan answered once: one step per (drone, capture time), never two
    with bus.lock:
        for drone, steps in bus.steps.items():
            ts = [s.t for s in steps]
            assert len(ts) == len(set(ts)), f"{drone}: a scan answered twice"
    # and one map/cloud answer: the chunks of one processor's map
    chunks = [MapPoints.decode(p) for p in query_all(session, keys.map_cloud("mix"), timeout=10.0)]
    assert chunks and sorted(c.chunk for c in chunks) == list(range(chunks[0].chunks))


def test_a_mixed_fleet_places_every_scan_with_the_pose_at_its_capture_time(mixed):
    _, _, bus, _ = mixed
    with bus.lock:
        scans = {d: {s.t: s for s in v} for d, v in bus.scans.items()}
        steps = {d: list(v) for d, v in bus.steps.items()}
        tel = {d: list(v) for d, v in bus.tel.items()}
    # the sim: the pose the processor used is the sim's ground truth at capture (telemetry is noise-free here)
    sim_err = [np.linalg.norm(st.position - scans["s0"][st.t].eval_truth_pose[:3]) for st in steps["s0"]
               if st.t in scans["s0"]]
    assert len(sim_err) >= 10 and max(sim_err) < 0.05, sim_err
    # the field drone (UNIX clock, MAVLink at 50 Hz in ~20 Hz blocks): the oracle is the raw telemetry samples,
    # linearly interpolated at the scan's capture time. Horizontally: the emulator climbs at 5 m/s while reporting
    # no vertical velocity, which the filter (σ_v 0.1 m/s) believes. On its 20 m circle at ~2 m/s with exact fixes
    # the filtered pose follows the fixes to centimetres, but every sample and scan is stamped on arrival
    # (time.time() in the reader threads), and on a busy 2-core machine a reader runs ~0.1 s late: 0.2 m at
    # 2 m/s, so 0.5 m bounds a pose taken at the wrong time (one 50 Hz sample off is 4 cm; a second off, 2 m)
    times = np.concatenate([m.times for m in tel["f0"]])
    pos = np.concatenate([m.position for m in tel["f0"]])
    assert np.all(np.diff(times) > 0)
    placed = [st for st in steps["f0"] if st.t in scans["f0"] and times[0] <= st.t <= times[-1]]
    assert len(placed) >= 20
    oracle = np.column_stack([np.interp([st.t for st in placed], times, pos[:, k]) for k in range(3)])
    err = np.linalg.norm(np.array([st.position for st in placed])[:, :2] - oracle[:, :2], axis=1)
    assert err.max() < 0.5 and np.median(err) < 0.1, err
    # every placeable scan of both drones got its step. Placeable: some telemetry sample at most
    # max_extrapolation_s before its capture (the adapter sends the samples up to a capture before the scan).
    # On a loaded machine the MAVLink reader thread can stall for most of a second while revolutions go on:
    # those scans have no pose at capture and are rightly rejected, so they are not counted here.
    reach = KalmanParams().max_extrapolation_s
    for d in ("s0", "f0"):
        answered = {st.t for st in steps[d]}
        ts = np.concatenate([m.times for m in tel[d]])
        before = {t: ts[np.searchsorted(ts, t, side="right") - 1] if t >= ts[0] else -np.inf for t in scans[d]}
        late = [t for t in scans[d] if t not in answered and t - before[t] <= reach and t < max(answered)]
        assert not late, f"{d}: scans without a step: {late[:5]}"


def test_a_bad_block_is_rejected_whole_and_the_good_ones_around_it_kept(mixed):
    ep, session, bus, logs = mixed
    fleet, drone = "badf", "x"
    tel_pub = session.declare_publisher(keys.telemetry(fleet, drone), congestion_control=zenoh.CongestionControl.BLOCK)
    scan_pub = session.declare_publisher(keys.scan(fleet, drone), congestion_control=zenoh.CongestionControl.BLOCK)
    got: list[Step] = []
    sub = session.declare_subscriber(keys.step(fleet, drone), lambda s: got.append(Step.decode(s.payload.to_bytes())))

    def block(t0, k=20, vel=(1.0, 0.0, 0.0), **over):
        t = t0 + np.arange(k) * 0.005
        pos = np.column_stack([vel[0] * t, vel[1] * t, np.full(k, 30.0)])
        wire = Telemetry(t=float(t[-1]), seq=int(t0 * 1000), times=t, position=pos, attitude=np.zeros((k, 3)),
                         velocity=np.tile(vel, (k, 1)), geo_zero=GEO).to_wire()
        wire.update(over)
        return msgpack.packb(wire, use_bin_type=True)

    def f8(a):
        a = np.asarray(a, "<f8")
        return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}

    wait_for(lambda: len(bus.health) == 2, 10, what="processor heartbeats")
    tel_pub.put(block(0.0))  # good: 0 .. 0.095 s; a new fleet's first message: the processors settle who serves it
    wait_for(lambda: any(fleet in h.values.get("fleets_served", "").split(",") for h in bus.health.values()), 10,
             what=f"a processor serving {fleet}")
    with bus.lock:
        owner = next(i for i, h in bus.health.items() if fleet in h.values.get("fleets_served", "").split(","))
        before = bus.health[owner].rejected
    bad = [  # each at a plausible time, each wrong in one way: the whole block must go
        (block(0.1, times=f8([0.1, 0.105, 0.104] + [0.11 + 0.005 * i for i in range(17)])), "not strictly increasing"),
        (block(0.1, position=f8(np.zeros((19, 3)))), "dimension K=19"),
        (block(0.1, velocity=f8([[1.0, 0, 0]] * 19 + [[np.nan, 0, 0]])), "contains NaN"),
        (block(0.1, v=3), "schema version 3"),
    ]
    for payload, _ in bad:
        tel_pub.put(payload)
    tel_pub.put(block(0.1))  # good again: 0.1 .. 0.195 s
    scan_pub.put(Scan(t=0.15, seq=0, points=np.array([[5.0, 0, 0]], np.float32)).encode())
    wait_for(lambda: got, 15, what="the step of the scan placed on the good blocks")
    # the pose at 0.15 s comes from the good blocks (x = t at 1 m/s), untouched by the bad ones
    assert got[0].position == pytest.approx([0.15, 0.0, 30.0], abs=1e-3)
    wait_for(lambda: bus.health[owner].rejected >= before + len(bad), 10, what="the four rejections counted")
    seen = bus.health[owner].seq
    wait_for(lambda: bus.health[owner].seq > seen, 10, what="the next heartbeat")
    assert bus.health[owner].rejected == before + len(bad)
    key = keys.telemetry(fleet, drone)
    lines = [ln for ln in logs[owner].read_text(errors="replace").splitlines() if "rejected" in ln and key in ln]
    assert len(lines) == len(bad), lines
    for (_, reason), line in zip(bad, lines):  # one line each: the key, the publisher (its zenoh id), the reason
        assert reason in line and re.search(rf"rejected {key} from [0-9a-f]{{8,}}: ", line), line
    sub.undeclare()


# ---------------------------------------------------------------- aerotwin up --train, in the browser

def test_up_train_leaves_a_checkpoint_whose_steps_the_trainer_panel_shows(tmp_path, artifacts_dir):
    """``aerotwin up --train --drones 2 --duration 60`` (AEROTWIN_TEST_TRAIN_S=120 for the issue's two minutes;
    60 s keeps CI short): the viewer's trainer panel in chromium shows the training steps, and the checkpoint
    it leaves in the state dir has at least the steps the panel showed last."""
    pytest.importorskip("playwright")
    if not Path("/usr/bin/chromium").exists():
        pytest.skip("Debian's chromium is not installed (make test installs it)")
    from viewer_page import open_page

    duration = float(os.environ.get("AEROTWIN_TEST_TRAIN_S", "60"))
    http, router = free_port(), f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "aerotwin", "up", "--train", "--drones", "2", "--duration",
                             str(duration), "--no-browser", "--port", str(http), "--router", router,
                             "--state-dir", str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    shown = 0
    try:
        wait_for(lambda: any("live twin" in ln for ln in lines), 60, 0.2, what="aerotwin up's viewer URL")
        from aerotwin.launcher import wait_port

        assert wait_port("127.0.0.1", http, 90), f"the viewer never listened on {http}:\n{''.join(lines[-20:])}"
        with open_page(f"http://127.0.0.1:{http}/") as page:
            end = time.monotonic() + duration - 5
            while time.monotonic() < end and proc.poll() is None:
                try:
                    text = page.inner_text("body", timeout=5000)
                except Exception:
                    text = ""
                steps = [int(s.replace(",", "")) for s in re.findall(r"city-train\d+\W+step ([\d,]+)", text)]
                if steps:
                    shown = max(shown, max(steps))
                if shown >= 200:  # learning under way; the run goes on to its --duration
                    page.screenshot(path=str(artifacts_dir / "up_train_panel.png"))
                    break
                time.sleep(1.0)
        assert shown > 0, f"the trainer panel never showed steps; aerotwin up said:\n{''.join(lines[-20:])}"
        proc.wait(duration + 60)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(30)
    assert proc.returncode == 0, "".join(lines[-30:])
    import torch

    policy = torch.load(tmp_path / "train" / "policy.pt", weights_only=True)
    assert (tmp_path / "train" / "state.pt").is_file() and list((tmp_path / "train" / "tb").iterdir())
    assert policy["meta"]["global_step"] >= shown > 0
