"""``aerotwin eval``: policies on city seeds (unseen in training), the same episodes for each.

Per policy: the mean episode reward with its 95 % interval (Student t over episodes), the mean
number of new points per episode, and the coverage of the ground truth — the fraction of the city
mesh's area (inside the flyable area) within 0.5 m of a map point, estimated from area-uniform
samples of the mesh (4 per m², the same samples for every policy). With ``--json`` the last line
of stdout is ``{policy: {"mean_reward", "ci95", "new_points", "coverage", ...}}``. With
``--collisions FILE`` each collision is one JSON line there (:func:`collision_record`: what the drone knew
before the move, and what the sim says it hit).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time

import numpy as np

from aerotwin.core.env_id import ENV_ID

log = logging.getLogger(__name__)

POLICIES = ("dqn", "random", "frontier", "sb3")


def mesh_samples(vertices: np.ndarray, triangles: np.ndarray, bounds, per_m2: float, rng: np.random.Generator,
                 most: int = 4_000_000) -> np.ndarray:
    """Area-uniform points on the mesh, kept where x, y lie inside the flyable area."""
    v = np.asarray(vertices, float)
    t = np.asarray(triangles, np.int64)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = int(min(most, max(1000, area.sum() * per_m2)))
    tri = rng.choice(len(t), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    p = (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
    bb = np.asarray(bounds, float).reshape(6)
    keep = (p[:, 0] >= bb[0]) & (p[:, 0] <= bb[3]) & (p[:, 1] >= bb[1]) & (p[:, 1] <= bb[4])
    return p[keep]


def coverage(samples: np.ndarray, map_points: np.ndarray, radius: float = 0.5) -> float:
    """Fraction of ``samples`` (the mesh's area) within ``radius`` of a map point."""
    if len(map_points) == 0 or len(samples) == 0:
        return 0.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(map_points, float)).query(samples, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(d)))


def ci95(x) -> tuple[float, float]:
    x = np.asarray(x, float)
    if len(x) < 2:
        return (float("nan"), float("nan"))
    from scipy import stats

    h = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return (float(x.mean() - h), float(x.mean() + h))


def _before_move(u, action: int, info: dict, obs: dict) -> dict:
    """What the drone knew just before flying ``action`` (the env's own shield, closeness map and
    coverage map; truth position for the record)."""
    from aerotwin.core.safety import DIRECTIONS

    sh, cov = u._shield, u.coverage
    x = np.asarray(u.sim.last_frame.measured_position, float)
    aid = int(u.actions[int(action)])
    rec = {"action": aid, "position": [round(float(v), 2) for v in u.sim.drone.position],
           "mask": np.asarray(info.get("action_mask", []), bool).astype(int).tolist(),
           "points_so_far": int(len(u.map_points()))}
    if aid < 6:
        c = np.asarray(obs["closeness"], float).reshape(sh.n, sh.m)
        r = np.where(c < 1.0, c * sh.params.c_range, np.inf)
        gap = r - sh._reach[aid]  # > 0 everywhere: no point of M_c inside the move's capsule
        rec["closeness_gap_m"] = None if not np.isfinite(gap).any() else round(float(gap[np.isfinite(gap)].min()), 2)
    ranges = u.sim.last_frame.ranges
    if ranges is not None and aid < 6:
        r = np.asarray(ranges[aid], float)
        rec["ranger_nearest_m"] = None if not np.isfinite(r).any() else round(float(r[np.isfinite(r)].min()), 2)
    if cov is not None:
        rho, end = sh.rho, x + DIRECTIONS[aid] * sh.params.c_step
        lo, hi = np.minimum(x, end) - rho, np.maximum(x, end) + rho
        a, b = cov.cell_of(lo), cov.cell_of(hi)
        top = cov.top[a[0]:b[0] + 1, a[1]:b[1] + 1]
        rec["swept_columns"] = int(top.size)
        rec["swept_columns_unseen"] = int((~np.isfinite(top)).sum())
        rec["swept_top_seen"] = None if not np.isfinite(top).any() else round(float(top[np.isfinite(top)].max()), 2)
        rec["swept_points"] = int(cov.voxels[a[0]:b[0] + 1, a[1]:b[1] + 1, a[2]:b[2] + 1].sum())
        rec["swept_known_free"] = bool(cov.known_free(lo, hi))
        rec["roof_rule_allows"] = bool(sh.roof_clear(cov, x)) if aid == 5 and sh.params.roof_radius > 0 else None
    return rec


def collision_record(u, before: dict) -> dict:
    """``before`` plus the sim's ground truth of the collision: where the drone stopped, the highest
    surface straight below its start, the object it touched (height, footprint) and the accepted
    points within 1 m of where it touched."""
    rec = dict(before)
    x0 = np.asarray(before["position"], float)
    stop = np.asarray(u.sim.drone.position, float)
    rec["stop"] = [round(float(v), 2) for v in stop]
    f = u.sim.scene.segment_hit(x0, x0 - [0.0, 0.0, 100.0])
    rec["surface_below"] = None if f is None else round(float(x0[2] - 100.0 * f), 2)
    city = u.sim.city
    v, t = city.vertices, city.triangles
    centre = v[t].mean(axis=1)
    k = int(np.argmin(np.linalg.norm(centre - stop, axis=1)))
    g = city.groups[k] if city.groups is not None else -1
    if g >= 0:
        vv = v[t[city.groups == g]].reshape(-1, 3)
        span = vv.max(axis=0) - vv.min(axis=0)
        rec["hit"] = {"object": int(g), "top": round(float(vv[:, 2].max()), 2),
                      "footprint_m": [round(float(span[0]), 1), round(float(span[1]), 1)]}
    pts = u.map_points()
    rec["points_within_1m_of_contact"] = 0 if len(pts) == 0 else int(
        (np.linalg.norm(np.asarray(pts, float) - v[t[k]].mean(axis=0), axis=1) < 1.0).sum())
    return rec


def make_policy(spec: str, n_actions: int, seed: int):
    from . import baselines
    from .config import DEFAULT_CHECKPOINT

    rng = np.random.default_rng(seed)
    if spec == "random":
        return baselines.RandomWalk(n_actions, rng)
    if spec == "random-shield":  # the random walk behind the shield: what the mask alone is worth
        walk = baselines.RandomWalk(n_actions, rng)
        walk.env_kwargs = {"shield": True}
        return walk
    if spec == "frontier":
        return baselines.FrontierExplorer(rng)
    if spec == "frontier-shield":  # the frontier explorer planning behind the DQN's shield (first moves it allows)
        frontier = baselines.FrontierExplorer(rng, use_mask=True)
        frontier.env_kwargs = {"shield": True}
        return frontier
    if spec == "sb3":
        return baselines.SB3Policy()
    if spec.startswith("sb3:"):
        return baselines.SB3Policy(spec[4:])
    if spec == "sb3-ppo":
        return baselines.SB3Policy(baselines.SB3_PPO_CHECKPOINT, "ppo")
    if spec.startswith("sb3-ppo:"):
        return baselines.SB3Policy(spec[8:], "ppo")
    path, _, eps = spec.partition("@")  # CKPT@0.1: override the checkpoint's deploy ε
    return baselines.DQNEvalPolicy(DEFAULT_CHECKPOINT if path == "dqn" else path, float(eps) if eps else None, rng)


def evaluate(policy_specs: list[str], city_seeds: list[int], episodes: int, env_id: str, env_kw: dict,
             seed: int = 0, radius: float = 0.5, progress: bool = False, collisions: list | None = None) -> dict:
    from .env_factory import make_env

    results = {}
    sample_cache: dict[int, np.ndarray] = {}
    for spec in policy_specs:
        t0 = time.monotonic()
        rewards, new_points, covs, lengths, n_coll = [], [], [], [], 0
        policy = make_policy(spec, 5 if env_kw.get("altitude_lock") else 7, seed)
        kw = dict(env_kw)
        if env_id == ENV_ID:  # the env the policy was trained for (a checkpoint's observation and actions)
            own = dict(getattr(policy, "env_kwargs", {}) or {})
            if env_kw.get("altitude_lock") and own.get("altitude_lock") is False:
                raise SystemExit(f"aerotwin eval: policy {spec} has {policy.n_actions} actions; --altitude-lock gives 5")
            kw.update(own)
        for k in range(episodes):
            city = city_seeds[k % len(city_seeds)]
            env = make_env(env_id, city, **kw)
            want = getattr(policy, "n_actions", None)
            if want is not None and want != int(env.action_space.n):
                raise SystemExit(f"aerotwin eval: policy {spec} has {want} actions, the env {env.action_space.n}"
                                 " (--altitude-lock gives 5)")
            obs, info = env.reset(seed=seed * 100_003 + k)  # episode k: same city and start for every policy
            policy.reset(env)
            total, pts, n = 0.0, 0, 0
            while True:
                a = policy.act(obs, env, info)
                before = _before_move(env.unwrapped, a, info, obs) if collisions is not None and env_id == ENV_ID else None
                obs, r, term, trunc, info = env.step(a)
                total += float(r)
                pts += int(info.get("new_points", 0))
                n += 1
                if term or trunc:
                    hit = bool(info.get("collision", term))
                    n_coll += int(hit)
                    if hit and before is not None:
                        collisions.append(dict(policy=spec, episode=k, city=city, step=n,
                                               **collision_record(env.unwrapped, before)))
                    break
            u = env.unwrapped
            if env_id == ENV_ID:  # coverage needs the sim's city mesh
                if city not in sample_cache:
                    v, t = u.city_mesh()
                    sample_cache[city] = mesh_samples(v, t, u.sim.city.bounds, 4.0, np.random.default_rng(city))
                covs.append(coverage(sample_cache[city], u.map_points(), radius))
            env.close()
            rewards.append(total)
            new_points.append(pts)
            lengths.append(n)
            if progress:
                print(f"  {spec} episode {k + 1}/{episodes}: city {city}, reward {total:.1f}, {n} steps",
                      file=sys.stderr)
        lo, hi = ci95(rewards)
        results[spec] = {"mean_reward": float(np.mean(rewards)), "ci95": [lo, hi],
                         "new_points": float(np.mean(new_points)),
                         "coverage": float(np.mean(covs)) if covs else None, "episodes": episodes,
                         "mean_steps": float(np.mean(lengths)), "env_steps": int(np.sum(lengths)),
                         "collision_rate": n_coll / episodes, "seconds": round(time.monotonic() - t0, 1)}
        log.info("%s: %s", spec, results[spec])
    return results


def main(argv: list[str] | None = None) -> int:
    from .config import parse_seed_range

    p = argparse.ArgumentParser(prog="aerotwin eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", action="append", default=[],
                   help="CKPT path | dqn (the committed checkpoint) | random | random-shield (behind the shield) | "
                        "frontier | frontier-shield | sb3 | sb3:PATH | sb3-ppo | sb3-ppo:PATH; repeatable; "
                        "CKPT@EPS or dqn@EPS sets the DQN's ε (default: the checkpoint's deploy ε)")
    p.add_argument("--city-seeds", default="1000-1019", help="city seeds A-B (training used 0-199)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per policy (spread over the city seeds)")
    p.add_argument("--env", default=ENV_ID, help="gymnasium id (any env with the same spaces)")
    p.add_argument("--lidar", default="paper")
    p.add_argument("--noise", default="ideal")
    p.add_argument("--max-steps", type=int, default=150, help="episode length (the training episodes' length)")
    p.add_argument("--altitude-lock", action="store_true")
    p.add_argument("--descend-known-free", action="store_true",
                   help="the shield also masks descents into space no beam has shown free (aerotwin.core.safety)")
    p.add_argument("--roof-radius", type=float, default=None, metavar="M",
                   help="the shield's roof rule radius, m (0 = off; default: aerotwin.core.safety.SafetyParams)")
    p.add_argument("--blind-descent", action=argparse.BooleanOptionalAction, default=None,
                   help="with the roof rule: allow a descent where nothing has been seen within the radius")
    p.add_argument("--rangers", action=argparse.BooleanOptionalAction, default=None,
                   help="the drone's obstacle rangers in the shield (aerotwin.core.rangers; default on); "
                        "--no-rangers: the LiDAR alone, with the roof rule standing in for the downward ranger")
    p.add_argument("--seed", type=int, default=0, help="seeds the episodes' starts and the random policies")
    p.add_argument("--radius", type=float, default=0.5, help="coverage radius, m")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.add_argument("--collisions", default="", metavar="FILE",
                   help="write one JSON line per collision: what the drone knew before the move, what it hit")
    p.add_argument("--progress", action="store_true", help="one line per episode on stderr")
    p.add_argument("--log-level", default="WARNING")
    a = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, a.log_level.upper(), logging.WARNING),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import torch

    torch.set_num_threads(1)
    specs = a.policy or ["dqn", "random"]
    env_kw = {} if a.env != ENV_ID else {"lidar": a.lidar, "noise": a.noise, "max_steps": a.max_steps,
                                        "altitude_lock": a.altitude_lock}
    if a.descend_known_free and a.env == ENV_ID:
        env_kw["descend_known_free"] = True
    if a.env == ENV_ID and a.roof_radius is not None:
        env_kw["roof_radius"] = a.roof_radius
    if a.env == ENV_ID and a.blind_descent is not None:
        env_kw["blind_descent"] = a.blind_descent
    if a.env == ENV_ID and a.rangers is not None:
        env_kw["rangers"] = a.rangers
    log_rows = [] if a.collisions else None
    try:
        res = evaluate(specs, parse_seed_range(a.city_seeds), a.episodes, a.env, env_kw, a.seed, a.radius,
                       a.progress, log_rows)
    except FileNotFoundError as e:  # a policy's checkpoint is not there: one line, not a traceback
        print(f"aerotwin eval: error: {e}", file=sys.stderr)
        return 2
    if a.collisions:
        with open(a.collisions, "w") as f:
            for row in log_rows:
                f.write(json.dumps(row) + "\n")
    width = max(len(s) for s in res)
    print(f"{'policy':<{width}}  {'mean reward':>12}  {'95% CI':>20}  {'new points':>10}  {'coverage':>8}  "
          f"{'steps':>6}  {'collisions':>10}")
    for s, r in res.items():
        cov = "-" if r["coverage"] is None else f"{r['coverage']:.4f}"
        print(f"{s:<{width}}  {r['mean_reward']:12.1f}  [{r['ci95'][0]:8.1f}, {r['ci95'][1]:8.1f}]  "
              f"{r['new_points']:10.0f}  {cov:>8}  {r['mean_steps']:6.1f}  {r['collision_rate']:10.0%}")
    if a.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
