"""Figures 9 and 10 of the paper as PNG: reward per episode and immediate reward per learning step,
DQN against the random walk."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def moving_average(x, k: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if len(x) == 0:
        return x
    k = max(1, min(int(k), len(x)))
    c = np.cumsum(np.insert(x, 0, 0.0))
    head = c[1:k] / np.arange(1, k)  # a growing window at the start, so the curve begins at step 1
    return np.concatenate([head, (c[k:] - c[:-k]) / k])


def training_figures(learner, random_walk: dict | None, out: str | Path) -> list[Path]:
    """``random_walk``: {"episode_rewards": [...], "step_rewards": [...]} from the same environments."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    rw = random_walk or {}
    ep = [e.reward for e in learner.episodes]
    paths = []

    fig, ax = plt.subplots(figsize=(7, 4))
    if ep:
        ax.plot(np.arange(1, len(ep) + 1), ep, color="tab:blue", alpha=0.25, lw=0.8)
        ax.plot(np.arange(1, len(ep) + 1), moving_average(ep, 20), color="tab:blue", label="DQN (20-episode mean)")
    if rw.get("episode_rewards"):
        r = np.asarray(rw["episode_rewards"])
        ax.axhline(r.mean(), color="tab:orange", ls="--", label=f"random walk (mean of {len(r)} episodes)")
        ax.axhspan(r.mean() - r.std(), r.mean() + r.std(), color="tab:orange", alpha=0.12)
    ax.set_xlabel("learning episode")
    ax.set_ylabel("episode reward")
    ax.set_title("Figure 9: reward per episode, DQN vs random walk")
    ax.legend(loc="best")
    fig.tight_layout()
    paths.append(out / "fig9_reward_per_episode.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    sr = learner.step_rewards
    k = 500
    if sr:
        ax.plot(np.arange(1, len(sr) + 1), moving_average(sr, k), color="tab:blue", label=f"DQN ({k}-step mean)")
    if rw.get("step_rewards"):
        r = np.asarray(rw["step_rewards"])
        ax.axhline(r.mean(), color="tab:orange", ls="--", label=f"random walk (mean of {len(r)} steps)")
    ax.set_xlabel("learning step")
    ax.set_ylabel("immediate reward")
    ax.set_title("Figure 10: immediate reward per step, DQN vs random walk")
    ax.legend(loc="best")
    fig.tight_layout()
    paths.append(out / "fig10_reward_per_step.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
