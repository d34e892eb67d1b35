"""Simulator speed: scans/s of each LiDAR preset against raw pybullet ``rayTestBatch`` over the same
mesh with the same rays (the peer: the ray cast alone, no pattern, pose, noise or point building; the sim
casts on its own grid of the mesh, ``aerotwin.sim.raycast.MeshRayCaster``, so ``overhead_vs_raw`` < 1 is
its speed-up over pybullet's cast), and gymnasium environment steps/s with the processor's core in the loop:
today's default observation (``env_steps_per_s_paper``: the paper LiDAR, the explorer observation) against
the same env with the paper's observation (``env_steps_per_s_paper_observation``), in alternating bursts.

    .venv/bin/python bench/sim.py [--repeats 20]

Last line: one JSON object of figures.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402


def raw_cast(p, client, origins, ends) -> None:
    """The peer: chunked rayTestBatch calls and nothing else (≤ 16,383 rays per batch, as the sim
    must), with the cyclic GC off as the sim has it during a cast, so the ratio is the sim's own work."""
    gc.disable()
    try:
        for s in range(0, len(ends), 16_383):
            p.rayTestBatch(origins[s:s + 16_383], ends[s:s + 16_383], physicsClientId=client)
    finally:
        gc.enable()


def raw_cast_gc_on(p, client, origins, ends) -> None:
    """The same calls as a plain script makes them (GC on): what the sim's GC pause saves."""
    for s in range(0, len(ends), 16_383):
        p.rayTestBatch(origins[s:s + 16_383], ends[s:s + 16_383], physicsClientId=client)


def busy_start(city) -> np.ndarray:
    """The collision-free start (of 40 seeds) where the paper's short-range LiDAR sees the most."""
    from aerotwin.core.lidar import preset
    from aerotwin.core.noise import profile
    from aerotwin.sim.simulator import Simulator

    sim = Simulator(city, preset("paper"), profile("ideal"), seed=0)
    best = max((sim.reset(seed=s) for s in range(40)), key=lambda f: len(f.points))
    sim.close()
    return best.truth_pose[:3]


def bench_preset(name: str, repeats: int, city, start: np.ndarray) -> dict:
    import pybullet as p

    from aerotwin.core.frames import rotation_zyx
    from aerotwin.core.lidar import preset
    from aerotwin.core.noise import profile
    from aerotwin.sim.simulator import Simulator

    sim = Simulator(city, preset(name), profile("ideal"), seed=1)
    sim.reset(start=start)
    lid = sim.lidar
    r = rotation_zyx(sim.drone.attitude) @ rotation_zyx(lid.mount_rpy)
    origin = sim.drone.position + rotation_zyx(sim.drone.attitude) @ np.asarray(lid.mount_offset)
    ends = origin + (lid.directions() @ r.T) * lid.range_m
    origins = np.broadcast_to(origin, ends.shape)
    t_sim, t_raw, t_raw_gc = [], [], []
    sim.scan_points(), raw_cast(p, sim.scene.client, origins, ends)  # warm up
    for _ in range(repeats):  # interleaved, so a busy neighbour slows all alike
        t0 = time.perf_counter()
        pts = sim.scan_points()
        t1 = time.perf_counter()
        raw_cast(p, sim.scene.client, origins, ends)
        t2 = time.perf_counter()
        raw_cast_gc_on(p, sim.scene.client, origins, ends)
        t3 = time.perf_counter()
        t_sim.append(t1 - t0)
        t_raw.append(t2 - t1)
        t_raw_gc.append(t3 - t2)
    sim.close()
    ts, tr, tg = float(np.median(t_sim)), float(np.median(t_raw)), float(np.median(t_raw_gc))
    # Ratios are medians of the paired (back-to-back) ratios: a neighbour's load hits both of a pair alike.
    t_sim, t_raw, t_raw_gc = np.array(t_sim), np.array(t_raw), np.array(t_raw_gc)
    return {"rays": lid.points_per_scan, "hits": int(len(pts)), "scan_ms": ts * 1e3, "raw_ms": tr * 1e3,
            "raw_gc_ms": tg * 1e3, "scans_per_s": 1.0 / ts, "overhead_vs_raw": float(np.median(t_sim / t_raw)),
            "vs_raw_gc_on": float(np.median(t_sim / t_raw_gc))}


def bench_mesh_vs_bodies(city, start: np.ndarray, repeats: int) -> dict:
    """The design choice: the city as one static mesh against one static body per object (building,
    tree, pole; the ground its own body), same triangles, same vlp16 rays, same hits."""
    import pybullet as p

    from aerotwin.core.lidar import preset

    lid = preset("vlp16")
    origin = start + np.asarray(lid.mount_offset)
    ends = origin + lid.directions() * lid.range_m
    origins = np.broadcast_to(origin, ends.shape)
    clients = []
    for split in (False, True):
        cid = p.connect(p.DIRECT)
        parts = [np.arange(len(city.triangles))] if not split else [
            np.flatnonzero(city.groups == g) for g in np.unique(city.groups)]
        for tri in parts:
            t = city.triangles[tri]
            used, inv = np.unique(t, return_inverse=True)
            sh = p.createCollisionShape(p.GEOM_MESH, vertices=city.vertices[used].tolist(),
                                        indices=inv.ravel().tolist(), flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
                                        physicsClientId=cid)
            p.createMultiBody(0, sh, physicsClientId=cid)
        clients.append((cid, len(parts)))
    times: dict[int, list[float]] = {c: [] for c, _ in clients}
    fracs = {}
    for _ in range(repeats):
        for cid, _ in clients:
            t0 = time.perf_counter()
            raw_cast(p, cid, origins, ends)
            times[cid].append(time.perf_counter() - t0)
    for cid, _ in clients:
        res = [r for s in range(0, len(ends), 16_383)
               for r in p.rayTestBatch(origins[s:s + 16_383], ends[s:s + 16_383], physicsClientId=cid)]
        fracs[cid] = np.array([r[2] for r in res])
    (one, _), (many, n_bodies) = clients
    same = float(np.mean(np.abs(fracs[one] - fracs[many]) < 1e-6))
    out = {"bodies": n_bodies, "one_mesh_ms": float(np.median(times[one])) * 1e3,
           "bodies_ms": float(np.median(times[many])) * 1e3, "same_hits": same}
    for cid, _ in clients:
        p.disconnect(physicsClientId=cid)
    return out


def bench_env(seconds: float, rounds: int = 10) -> dict:
    """Steps/s of the env with today's default observation (``explorer``) against the same env with the paper's
    observation (its peer: the maps and the position only, no coverage view), both with the paper LiDAR and the
    rangers, random actions; stepped in alternating bursts so a busy neighbour slows both alike."""
    import gymnasium as gym

    import aerotwin.sim  # noqa: F401

    envs = {o: gym.make("aerotwin/DroneLidar-v0", lidar="paper", observation=o) for o in ("explorer", "paper")}
    rng = np.random.default_rng(0)
    steps = {o: 0 for o in envs}
    episodes = {o: 0 for o in envs}
    spent = {o: 0.0 for o in envs}
    cpu = {o: 0.0 for o in envs}

    def run(o: str, n: int | None, burst: float = 0.0) -> None:
        env, k = envs[o], 0
        t0, c0 = time.perf_counter(), time.process_time()
        while (k < n) if n is not None else (time.perf_counter() - t0 < burst):
            _, _, term, trunc, _ = env.step(int(rng.integers(7)))
            k += 1
            if term or trunc:
                env.reset()
                if n is None:
                    episodes[o] += 1
        if n is None:
            steps[o] += k
            spent[o] += time.perf_counter() - t0
            cpu[o] += time.process_time() - c0

    for o, env in envs.items():
        env.reset(seed=0)
        run(o, 50)  # warm up (numba compiles the kernels)
    for _ in range(rounds):
        for o in envs:
            run(o, None, seconds / rounds)
    for env in envs.values():
        env.close()
    return {o: {"steps": steps[o], "episodes": episodes[o], "steps_per_s": steps[o] / spent[o],
                "cpu_steps_per_s": steps[o] / max(cpu[o], 1e-9)} for o in envs}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--env-seconds", type=float, default=10.0)
    a = ap.parse_args()
    from aerotwin.sim.city import generate_city

    city = generate_city(7)
    figures: dict[str, float] = {}
    print(f"city seed 7: {len(city.triangles)} triangles, {city.n_buildings} buildings (one static mesh)")
    start = busy_start(city)
    print(f"pose {np.round(start, 2).tolist()}; raw = rayTestBatch alone (GC off, as in the sim); "
          "raw/gc = the same calls with the GC on")
    print(f"{'preset':<11} {'rays':>6} {'hits':>6} {'scan ms':>8} {'raw ms':>8} {'raw/gc ms':>9} {'scans/s':>8} "
          f"{'vs raw':>7} {'vs raw/gc':>9}")
    for name in ("paper", "vlp16", "rplidar-a2", "os1-64"):
        r = bench_preset(name, a.repeats, city, start)
        print(f"{name:<11} {r['rays']:>6} {r['hits']:>6} {r['scan_ms']:>8.2f} {r['raw_ms']:>8.2f} {r['raw_gc_ms']:>9.2f} "
              f"{r['scans_per_s']:>8.1f} {r['overhead_vs_raw']:>7.3f} {r['vs_raw_gc_on']:>9.3f}")
        key = name.replace("-", "_")
        figures[f"scans_per_s_{key}"] = round(r["scans_per_s"], 2)
        figures[f"overhead_vs_raw_{key}"] = round(r["overhead_vs_raw"], 4)
        figures[f"vs_raw_gc_on_{key}"] = round(r["vs_raw_gc_on"], 4)
    big = generate_city(7, size=400.0)  # a district: ~10× the default city's objects
    mb = bench_mesh_vs_bodies(big, np.array([0.0, 0.0, 12.0]), a.repeats)
    speedup = mb["bodies_ms"] / mb["one_mesh_ms"]
    print(f"400 m city, one static mesh vs {mb['bodies']} bodies (vlp16 rays from its centre): {mb['one_mesh_ms']:.2f} ms vs "
          f"{mb['bodies_ms']:.2f} ms = {speedup:.2f}x faster, same hit fractions for {mb['same_hits']:.2%} of rays")
    figures["one_mesh_speedup_vs_bodies"] = round(speedup, 3)
    figures["one_mesh_same_hits"] = round(mb["same_hits"], 5)
    e = bench_env(a.env_seconds)
    ex, pa = e["explorer"], e["paper"]
    print(f"env aerotwin/DroneLidar-v0 (paper preset, random actions), default observation 'explorer': "
          f"{ex['steps_per_s']:.0f} steps/s ({ex['cpu_steps_per_s']:.0f} per CPU second; {ex['steps']} steps, "
          f"{ex['episodes']} episodes); observation 'paper' (peer): {pa['steps_per_s']:.0f} steps/s "
          f"({pa['cpu_steps_per_s']:.0f} per CPU second) = {ex['steps_per_s'] / pa['steps_per_s']:.3f}x")
    figures["env_steps_per_s_paper"] = round(ex["steps_per_s"], 1)
    figures["env_cpu_steps_per_s_paper"] = round(ex["cpu_steps_per_s"], 1)
    figures["env_steps_per_s_paper_observation"] = round(pa["steps_per_s"], 1)
    figures["env_explorer_vs_paper_observation"] = round(ex["steps_per_s"] / pa["steps_per_s"], 4)
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
