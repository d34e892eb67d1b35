"""The trainer's config: the paper's Table 2 as defaults, every deviation named with its reason.

Table 2 (paper, Section 6.1): learning rate 1e-4, batch 64, training frequency "5 episodes",
buffer 10^6, Polyak update 1 (a hard target copy), discount 0.99. The one deviation by default is
``train_freq``: see its help.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from aerotwin.bus_schema.keys import DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, option
from aerotwin.core.scenario import SCENARIO
from aerotwin.core.env_id import ENV_ID

from .dqn_params import DQNParams

DEFAULT_CHECKPOINT = str(Path(__file__).resolve().parent / "checkpoints" / "dqn.pt")


@dataclass
class TrainerConfig(ServiceConfig):
    """aerotwin trainer: DQN over the bus (--fleets), in-process (--envs), or --deploy a checkpoint."""

    SERVICE = "trainer"

    # -- what to do
    fleets: list[str] = option([], "training fleets served over the bus, one lock-step sim each (comma-separated)")
    envs: int = option(0, "train on this many in-process gymnasium environments instead of the bus (0: off)")
    deploy: str | None = option(None, "serve actions from this checkpoint (no learning) to --fleet/--drone")
    fleet: str = option(DEFAULT_FLEET, "the fleet a deployed policy flies")
    drone: list[str] = option([], "drones a deployed policy flies (repeatable); empty: every drone of --fleet")
    shared_map: bool = option(False, "deploy, explorer observation: each drone's coverage view holds every point of the "
                                     "fleet and keeps it across episodes (a processor without --training); off: its own "
                                     "points of its episode (a --training processor, as the policy was trained)")
    # -- run length and files
    total_steps: int = option(DQNParams.total_steps, "environment steps of a training run (all sims together): ~30 min on 2 CPU cores")
    out: str = option("runs/trainer", "run folder: resumable checkpoint, TensorBoard events, metrics CSV, plots")
    save_policy: str | None = option(None, "also write a small policy-only checkpoint here at the end (e.g. the "
                                           "committed services/trainer/checkpoints/dqn.pt)")
    resume: bool = option(True, "resume from OUT/state.pt if it exists (network, optimiser, buffer, ε, RNG)")
    checkpoint_every: int = option(10_000, "steps between resumable checkpoints: a crash loses at most this much")
    seed: int = option(0, "the one seed of the run (logged); torch and numpy are seeded from it once")
    progress: bool = option(True, "show a progress bar (steps/s, episode reward, ε) on stderr")
    # -- environment (in-process and the obs scaling of bus steps)
    env: str = option(ENV_ID, "gymnasium id of in-process envs (any registered env with the same spaces)")
    city_seeds: str = option("0-199", "training city seeds A-B (evaluation uses seeds training never saw: 1000+)")
    lidar: str = option(SCENARIO.lidar, "LiDAR preset of in-process envs: the paper's Table 3 sensor, cheap to cast")
    noise: str = option(SCENARIO.noise, "noise profile of in-process envs: noise-free training, noise is an eval concern")
    altitude_lock: bool = option(False, "five actions at a fixed altitude instead of seven")
    observation: str = option("explorer", "env observation: 'explorer' = the paper's maps + the egocentric top-down "
                                          "coverage view, heading and bound distances (beyond the paper); 'paper' = "
                                          "the paper's state only (the ablation)", choices=("explorer", "paper"))
    mask: bool = option(True, "act and bootstrap only over the actions the closeness-map shield allows "
                              "(aerotwin.core.safety); off = the paper's unmasked DQN")
    descend_known_free: bool = option(False, "the shield also masks descents into space no beam has shown free (the "
                                             "LiDAR never sees straight down: blind descents onto roofs)")
    max_steps: int = option(SCENARIO.max_steps, "episode length of in-process envs (the sim's default range is 100-200 steps)")
    area_bounds: list[float] = option([], "bus mode: xmin,ymin,zmin,xmax,ymax,zmax to scale Step.position to the "
                                          "env's [-1,1] state; empty: the sim's default city bounds")
    guide: str = option("", "in-process only: 'frontier' = guided exploration, some exploratory actions come from "
                            "the frontier explorer (off-policy data, better than uniform; '' = plain ε-greedy)",
                        choices=("", "frontier"))
    guide_fraction: float = option(0.5, "share of exploratory actions taken from the guide when --guide is set")
    deploy_epsilon: float = option(0.05, "ε of the written policy when deployed/evaluated (Mnih 2015's evaluation "
                                         "ε): breaks the loops of a deterministic greedy policy")
    # -- DQN (Table 2 and the rest)
    learning_rate: float = option(DQNParams.learning_rate, "Table 2; the committed checkpoint was trained with 5e-4 (a named "
                                        "deviation: it learns within the ~30 CPU-minutes budget)")
    batch_size: int = option(DQNParams.batch_size, "Table 2")
    buffer_size: int = option(DQNParams.buffer_size, "Table 2; maps are stored as uint8 and each observation once (~1.1 kB/step)")
    gamma: float = option(DQNParams.gamma, "Table 2 discount factor")
    tau: float = option(DQNParams.tau, "Table 2 'Polyak update 1': a hard copy of the online network")
    target_update_interval: int = option(DQNParams.target_update_interval, "steps between hard target copies (Table 2 gives none; SB3/CleanRL-"
                                                "scale value for short runs)")
    train_freq: int = option(DQNParams.train_freq, "DEVIATION from Table 2's '5 episodes': one gradient step every 4 env steps "
                                "(Mnih 2015) learns within a CPU-minutes budget; 5 episodes = ~750 steps per update")
    gradient_steps: int = option(DQNParams.gradient_steps, "gradient steps per update")
    learning_starts: int = option(DQNParams.learning_starts, "random steps that fill the buffer before learning (Table 2 gives none)")
    eps_start: float = option(DQNParams.eps_start, "ε at the start of the linear schedule")
    eps_end: float = option(DQNParams.eps_end, "final ε (Mnih 2015 uses 0.1; 0.05 keeps a deployed policy's exploration small)")
    eps_fraction: float = option(DQNParams.eps_fraction, "fraction of total_steps over which ε decays linearly")
    huber_delta: float = option(DQNParams.huber_delta, "Huber loss δ (Mnih 2015's error clipping to [-1, 1])")
    max_grad_norm: float = option(DQNParams.max_grad_norm, "gradient norm clip (SB3's DQN default)")
    double_dqn: bool = option(DQNParams.double_dqn, "double DQN targets (van Hasselt 2016); off keeps the paper's DQN (the committed "
                                     "checkpoint used it: less over-estimation in short runs)")
    dueling: bool = option(DQNParams.dueling, "dueling head Q = V + A − mean A (Wang 2016)")
    n_step: int = option(DQNParams.n_step, "n-step returns (1 = the paper's one-step target)")
    reward_scale: float = option(DQNParams.reward_scale, "rewards are multiplied by this before learning: O(1-100) rewards to O(0.1-10)"
                                      " where the Huber loss is quadratic")
    channels: list[int] = option(list(DQNParams.channels), "CNN channels (3×3, stride 2 each) over the two maps: ~52k parameters, 11 ms per batch-64 update on one CPU core")
    hidden: int = option(DQNParams.hidden, "width of the MLP head")
    device: str = option("cpu", "torch device")
    learner_thread: bool = option(False, "gradient steps on a second thread while the next steps are collected (envs "
                                         "stepped, bus steps observed): an action may miss the last round's update; "
                                         "off, every action sees every update due before it (bit-reproducible)")
    # -- bus
    queue_size: int = option(1024, "bounded transition queue between the bus and the learner; full = back-pressure, "
                                   "never a drop")
    stall_timeout_s: float = option(10.0, "a sim whose step is this late is reported stalled (its cmd is re-sent)")
    metrics_period_s: float = option(1.0, "period of trainer/metrics messages (~1 Hz per docs/design.md §3.1)")

    def dqn_params(self) -> DQNParams:
        return DQNParams(learning_rate=self.learning_rate, batch_size=self.batch_size, buffer_size=self.buffer_size,
                         gamma=self.gamma, tau=self.tau, target_update_interval=self.target_update_interval,
                         train_freq=self.train_freq, gradient_steps=self.gradient_steps,
                         learning_starts=self.learning_starts, eps_start=self.eps_start, eps_end=self.eps_end,
                         eps_fraction=self.eps_fraction, total_steps=self.total_steps, huber_delta=self.huber_delta,
                         max_grad_norm=self.max_grad_norm, double_dqn=self.double_dqn, dueling=self.dueling,
                         n_step=self.n_step,
                         reward_scale=self.reward_scale, channels=tuple(self.channels), hidden=self.hidden)


def parse_seed_range(text: str) -> list[int]:
    """'0-199' -> [0..199]; '3' -> [3]; '1,5,9' -> [1, 5, 9]."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part[1:]:
            a, b = part.split("-", 1) if not part.startswith("-") else (part, part)
            lo, hi = int(a), int(b)
            if hi < lo:
                raise ValueError(f"seed range {part!r} is empty")
            out.extend(range(lo, hi + 1))
        else:
            out.append(int(part))
    if not out:
        raise ValueError(f"no seeds in {text!r}")
    return out
