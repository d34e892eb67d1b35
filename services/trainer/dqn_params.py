"""DQN hyper-parameters as plain values, each written once: its default and its reason (no torch import:
``--help`` stays fast).

Table 2 (paper, Section 6.1): learning rate 1e-4, batch 64, training frequency "5 episodes", buffer 10^6,
Polyak update 1 (a hard target copy), discount 0.99. The one deviation by default is ``train_freq``: see its
help. The training programs' configs (``config.py``) take these fields as their own, so every field here is
also the flag ``--field-name`` and the variable ``AEROTWIN_FIELD_NAME``, with this default and this help.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from aerotwin.common.config import option


@dataclass
class DQNParams:
    """Defaults are the paper's Table 2 where it gives a value; every other one names its source."""

    learning_rate: float = option(1e-4, "Table 2; the committed checkpoint was trained with 5e-4 (a named deviation: "
                                        "it learns within the ~30 CPU-minutes budget)")
    batch_size: int = option(64, "Table 2")
    buffer_size: int = option(1_000_000, "Table 2; maps are stored as uint8 and each observation once (~1.1 kB/step)")
    gamma: float = option(0.99, "Table 2 discount factor")
    tau: float = option(1.0, "Table 2 'Polyak update 1': a hard copy of the online network")
    target_update_interval: int = option(1_000, "steps between hard target copies (Table 2 gives none; "
                                                "SB3/CleanRL-scale value for short runs)")
    train_freq: int = option(4, "DEVIATION from Table 2's '5 episodes': one gradient step every 4 env steps "
                                "(Mnih 2015) learns within a CPU-minutes budget; 5 episodes = ~750 steps per update")
    gradient_steps: int = option(1, "gradient steps per update")
    learning_starts: int = option(1_000, "random steps that fill the buffer before learning (Table 2 gives none)")
    eps_start: float = option(1.0, "ε at the start of the linear schedule")
    eps_end: float = option(0.05, "final ε (Mnih 2015 uses 0.1; 0.05 keeps a deployed policy's exploration small)")
    eps_fraction: float = option(0.3, "fraction of total_steps over which ε decays linearly")
    total_steps: int = option(60_000, "environment steps of a training run (all sims together): ~30 min on 2 CPU "
                                      "cores")
    huber_delta: float = option(1.0, "Huber loss δ (Mnih 2015's error clipping to [-1, 1])")
    max_grad_norm: float = option(10.0, "gradient norm clip (SB3's DQN default)")
    double_dqn: bool = option(False, "double DQN targets (van Hasselt 2016); off keeps the paper's DQN (the "
                                     "committed checkpoint used it: less over-estimation in short runs)")
    dueling: bool = option(False, "dueling head Q = V + A − mean A (Wang 2016)")
    n_step: int = option(1, "n-step returns (1 = the paper's one-step target)")
    reward_scale: float = option(0.1, "rewards are multiplied by this before learning: O(1-100) rewards to "
                                      "O(0.1-10) where the Huber loss is quadratic")
    channels: tuple[int, ...] = option((16, 32, 32), "CNN channels (3×3, stride 2 each) over the two maps: ~52k "
                                                     "parameters, 11 ms per batch-64 update on one CPU core")
    hidden: int = option(128, "width of the MLP head")

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)  # a flag or a JSON file gives a list

    def epsilon(self, step: int) -> float:
        """Linear ε schedule: eps_start → eps_end over eps_fraction · total_steps, then flat."""
        span = max(1.0, self.eps_fraction * self.total_steps)
        frac = min(1.0, max(0.0, step / span))
        return self.eps_start + frac * (self.eps_end - self.eps_start)

    @classmethod
    def of(cls, holder) -> DQNParams:
        """The DQN's parameters out of a config that holds them as its own fields (``config.TrainingConfig``)."""
        return cls(**{f.name: getattr(holder, f.name) for f in fields(cls)})
