"""DQN hyper-parameters as plain values (no torch import: ``--help`` stays fast)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DQNParams:
    """Defaults are the paper's Table 2 where it gives a value; TrainerConfig documents the rest."""

    learning_rate: float = 1e-4
    batch_size: int = 64
    buffer_size: int = 1_000_000
    gamma: float = 0.99
    tau: float = 1.0  # Polyak 1: hard copy
    target_update_interval: int = 1_000
    train_freq: int = 4
    gradient_steps: int = 1
    learning_starts: int = 1_000
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.3
    total_steps: int = 60_000
    huber_delta: float = 1.0
    max_grad_norm: float = 10.0
    double_dqn: bool = False
    dueling: bool = False
    n_step: int = 1
    reward_scale: float = 0.1
    channels: tuple = (16, 32, 32)
    hidden: int = 128

    def epsilon(self, step: int) -> float:
        """Linear ε schedule: eps_start → eps_end over eps_fraction · total_steps, then flat."""
        span = max(1.0, self.eps_fraction * self.total_steps)
        frac = min(1.0, max(0.0, step / span))
        return self.eps_start + frac * (self.eps_end - self.eps_start)
