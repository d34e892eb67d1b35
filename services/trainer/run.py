"""A training run around the learner, shared by the in-process and the bus paths: resume, periodic
atomic checkpoints, TensorBoard scalars, an episodes CSV, and the end-of-run files (the final state,
a small policy file, Figures 9–10)."""

from __future__ import annotations

import csv
import logging
import threading
import time
from pathlib import Path

from .checkpoint import load_state, save_policy, save_state
from .config import TrainingConfig
from .learner import Episode, Learner, make_learner

log = logging.getLogger(__name__)


class _NullWriter:
    def add_scalar(self, *a, **k) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def _writer(folder: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(str(folder / "tb"))
    except Exception as e:  # tensorboard missing: metrics still go to the CSV and the bus
        log.warning("TensorBoard unavailable (%s); continuing without it", e)
        return _NullWriter()


def available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def commit_replay(buffer) -> threading.Thread:
    """Memory fixed from the start: a buffer larger than the memory available stops the run here, with the
    figures; otherwise all of it is made resident (``ReplayBuffer.commit``) in a thread while training starts
    (12.5 GiB take ~35 s on a busy 2-core VM: too long to hold the first step); on a kernel without
    MADV_POPULATE_WRITE (Linux < 5.14) it grows as it fills, with a warning. Returns the thread."""
    need, avail = len(buffer._block), available_memory()
    if avail is not None and need > avail:
        raise MemoryError(f"the replay buffer needs {need / 2**30:.1f} GiB ({buffer.capacity} transitions × "
                          f"{buffer.bytes_per_transition():.0f} bytes) and {avail / 2**30:.1f} GiB are available: "
                          "lower --buffer-size")

    def run() -> None:
        t = time.monotonic()
        try:
            buffer.commit()
        except OSError as e:
            log.warning("replay buffer: %s; it grows as it fills instead", e)
            return
        except MemoryError as e:
            log.error("%s: the run will fail when the buffer fills; lower --buffer-size", e)
            return
        log.info("replay buffer committed: %.1f GiB resident in %.1f s", need / 2**30, time.monotonic() - t)

    th = threading.Thread(target=run, name="replay-commit", daemon=True)
    th.start()
    return th


class TrainingRun:
    def __init__(self, cfg: TrainingConfig, map_shape: tuple[int, int], state_dim: int, n_actions: int, meta: dict,
                 topdown_shape: tuple | None = None, mask: bool = False):
        self.cfg, self.meta = cfg, dict(meta)
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        cfg.write_resolved(self.out)  # beside the checkpoints: the run can be reproduced from its folder
        self.state_path = self.out / "state.pt"
        params = cfg.dqn_params()
        self.learner: Learner = make_learner(map_shape, state_dim, n_actions, params, cfg.seed, cfg.device,
                                             topdown_shape, mask)
        self.learner.pipelined = bool(cfg.learner_thread)
        log.info("trainer seed %d; replay %d transitions, %.0f bytes each when full", cfg.seed, params.buffer_size,
                 self.learner.buffer.bytes_per_transition())
        if cfg.resume and self.state_path.is_file():
            load_state(self.learner, self.state_path)
            log.info("resumed %s at step %d (%d episodes)", self.state_path, self.learner.global_step,
                     len(self.learner.episodes))
        self.committer = commit_replay(self.learner.buffer)
        self.writer = _writer(self.out)
        self.learner.on_episode.append(self._episode)
        self._last_ckpt = self.learner.global_step
        self._last_scalar = self.learner.global_step
        self._t0, self._s0 = time.monotonic(), self.learner.global_step
        self.steps_per_s = 0.0

    def _episode(self, ep: Episode) -> None:
        self.writer.add_scalar("charts/episodic_return", ep.reward, ep.global_step)
        self.writer.add_scalar("charts/episodic_length", ep.length, ep.global_step)
        self.writer.add_scalar("charts/new_points", ep.new_points, ep.global_step)

    def tick(self, learner: Learner | None = None) -> None:
        """After each batch of steps: scalars every 100 steps, a resumable checkpoint every N."""
        L = self.learner
        dt = time.monotonic() - self._t0
        self.steps_per_s = (L.global_step - self._s0) / dt if dt > 0 else 0.0
        if L.global_step - self._last_scalar >= 100:
            self._last_scalar = L.global_step
            self.writer.add_scalar("charts/epsilon", L.epsilon, L.global_step)
            self.writer.add_scalar("charts/steps_per_s", self.steps_per_s, L.global_step)
            if L.last_loss is not None:
                self.writer.add_scalar("losses/td_loss", L.last_loss, L.global_step)
                self.writer.add_scalar("losses/q_values", L.last_q, L.global_step)
        if L.global_step - getattr(self, "_last_log", 0) >= 2000:
            self._last_log = L.global_step
            log.info("%s; ε %.3f, %.1f steps/s, loss %s", self.summary(), L.epsilon, self.steps_per_s,
                     "-" if L.last_loss is None else f"{L.last_loss:.4f}")
        if L.global_step - self._last_ckpt >= self.cfg.checkpoint_every:
            self._last_ckpt = L.global_step
            self.checkpoint()

    def checkpoint(self) -> None:
        save_state(self.learner, self.state_path, {"meta": self.meta})
        log.info("checkpoint %s at step %d", self.state_path, self.learner.global_step)

    def summary(self) -> str:
        L = self.learner
        r = L.recent_reward(50)
        return (f"{L.global_step} steps, {len(L.episodes)} episodes, last-50 mean episode reward "
                f"{'-' if r is None else f'{r:.1f}'}")

    def finish(self, random_walk: dict | None = None) -> None:
        L = self.learner
        self.checkpoint()
        with open(self.out / "episodes.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["global_step", "stream", "reward", "length", "new_points"])
            for e in L.episodes:
                w.writerow([e.global_step, str(e.stream), f"{e.reward:.4f}", e.length, e.new_points])
        meta = {**self.meta, "summary": self.summary(), "global_step": L.global_step, "seed": self.cfg.seed}
        if self.cfg.save_policy:
            save_policy(L.dqn, self.cfg.save_policy, meta)
            log.info("policy written to %s", self.cfg.save_policy)
        save_policy(L.dqn, self.out / "policy.pt", meta)
        try:
            from .plots import training_figures

            paths = training_figures(L, random_walk, self.out)
            log.info("figures: %s", ", ".join(str(p) for p in paths))
        except Exception:
            log.exception("plotting failed (the run's files are written)")
        self.writer.flush()
        self.writer.close()
