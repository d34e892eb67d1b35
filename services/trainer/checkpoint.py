"""Checkpoints, written atomically (a temporary file in the same folder, fsync, then rename: a
crash leaves the old file or the new one, never half of one).

- The resumable state (``Learner.state_dict``: networks, optimiser, replay buffer, schedule
  position, numpy and torch RNG states) — :func:`save_state` / :func:`load_state`.
- A small policy file for deployment and evaluation (the online network's weights, its shape and
  the observation conventions) — :func:`save_policy` / :func:`load_policy`. The committed
  ``checkpoints/dqn.pt`` is one of these; it loads with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o644)  # a checkpoint is shared, not secret
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def save_state(learner, path: str | os.PathLike, extra: dict | None = None) -> Path:
    """The replay buffer's arrays go in as tensors over the buffer's own memory (``torch.from_numpy``: no copy),
    which ``torch.save`` writes as raw storages; numpy arrays would be pickled, a bytes copy of each. Call it
    from the thread that writes the buffer (the training loop does), so the arrays do not change under it."""
    sd = learner.state_dict()
    sd["buffer"] = {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in sd["buffer"].items()}
    sd["extra"] = dict(extra or {})
    return atomic_torch_save(sd, path)


def load_state(learner, path: str | os.PathLike) -> dict:
    """Restore ``learner`` exactly; returns the ``extra`` dict saved with it. Our own file, so a
    full unpickle (numpy arrays, RNG states) is fine."""
    # on the CPU: the buffer's tensors stay host memory; the networks' and optimiser's states are copied onto
    # their parameters' device by load_state_dict
    sd = torch.load(path, map_location="cpu", weights_only=False)
    learner.load_state_dict(sd)
    return sd.get("extra", {})


def policy_meta(cfg, *, source: str, map_shape, n_actions: int, observation: str, area_bounds=None,
                **extra) -> dict:
    """What a checkpoint says of how it was trained, built once for bus and in-process training: the shapes, the
    observation, the shield's settings and every DQN parameter (``params``), so a policy can be deployed and its
    training repeated from the file alone. ``extra``: what only one path knows (its fleets, env, city seeds)."""
    meta = {"map_shape": list(map_shape), "n_actions": int(n_actions), "source": source, "observation": observation,
            "mask": bool(cfg.mask), "max_steps": cfg.max_steps, "altitude_lock": cfg.altitude_lock,
            "descend_known_free": bool(cfg.descend_known_free), "deploy_epsilon": cfg.deploy_epsilon,
            "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cfg.dqn_params()).items()}}
    if area_bounds is not None:
        meta["area_bounds"] = [float(b) for b in np.asarray(area_bounds, dtype=float).ravel()]
    meta.update(extra)
    return meta


def save_policy(dqn, path: str | os.PathLike, meta: dict | None = None) -> Path:
    """Weights + network spec + ``meta`` (plain numbers/strings: area bounds, training summary)."""
    obj = {"format": "aerotwin-dqn-policy-1", "net_spec": dqn.q.spec(),
           "state_dict": {k: v.detach().cpu() for k, v in dqn.q.state_dict().items()}, "meta": dict(meta or {})}
    return atomic_torch_save(obj, path)


def load_policy(path: str | os.PathLike, device: str = "cpu"):
    """→ (QNetwork in eval mode, meta). Accepts a policy file or a resumable state file."""
    from .dqn import QNetwork

    try:
        obj = torch.load(path, map_location=device, weights_only=True)
    except Exception:  # a resumable state (numpy inside): our own format
        obj = torch.load(path, map_location=device, weights_only=False)
    if obj.get("format") == "aerotwin-dqn-policy-1":
        net = QNetwork.from_spec(obj["net_spec"])
        net.load_state_dict(obj["state_dict"])
        meta = obj.get("meta", {})
    else:
        net = QNetwork.from_spec(obj["net_spec"])
        net.load_state_dict(obj["q"])
        meta = obj.get("extra", {})
    return net.to(device).eval(), meta


def export_policy(state_path: str | os.PathLike, out: str | os.PathLike, meta: dict | None = None) -> Path:
    """A resumable state (any snapshot of a run) → a small policy file, its meta merged with ``meta``."""
    sd = torch.load(state_path, map_location="cpu", weights_only=False)
    m = dict(sd.get("extra", {}).get("meta", {}))
    m.update(global_step=int(sd["global_step"]), episodes=len(sd["episodes"]),
             params={k: (list(v) if isinstance(v, tuple) else v) for k, v in sd["params"].items()})
    m.update(meta or {})
    obj = {"format": "aerotwin-dqn-policy-1", "net_spec": sd["net_spec"],
           "state_dict": {k: v.detach().cpu() for k, v in sd["q"].items()}, "meta": m}
    return atomic_torch_save(obj, out)


def main(argv: list[str] | None = None) -> int:
    """``python -m aerotwin.trainer.checkpoint STATE.pt OUT.pt [key=value ...]``: export a policy file."""
    import json
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) < 2:
        print(main.__doc__)
        return 2
    extra = {}
    for kv in args[2:]:
        k, _, v = kv.partition("=")
        try:
            extra[k] = json.loads(v)
        except json.JSONDecodeError:
            extra[k] = v
    p = export_policy(args[0], args[1], extra)
    print(f"{p}: {p.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
