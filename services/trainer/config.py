"""The trainer's configs, one per program: bus training (``--fleets``), in-process training (``--envs``) and
deploy (``--deploy``). Each program is handed its own config, and writes that one beside its results.

``TrainerConfig`` is the command line of all three (one ``aerotwin trainer``, one flag table); its
:meth:`~TrainerConfig.program` picks the program and builds its config. The DQN's parameters are
``DQNParams``' fields (dqn_params.py: the paper's Table 2 as defaults, every deviation named with its reason),
taken by both training configs as their own.
"""

from __future__ import annotations

import dataclasses
import logging
import typing
from dataclasses import dataclass
from pathlib import Path

from aerotwin.bus_schema.keys import DEFAULT_FLEET
from aerotwin.common.config import ServiceConfig, _flag_name, option
from aerotwin.core.scenario import SCENARIO
from aerotwin.core.env_id import ENV_ID

from .dqn_params import DQNParams

log = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = str(Path(__file__).resolve().parent / "checkpoints" / "dqn.pt")


@dataclass
class _Program(ServiceConfig):
    """What all three programs take."""

    SERVICE = "trainer"

    seed: int = option(0, "the one seed of the run (logged); torch and numpy are seeded from it once")
    altitude_lock: bool = option(False, "five actions at a fixed altitude instead of seven")


@dataclass
class _Drones(ServiceConfig):
    """What the two programs that fly drones over the bus take."""

    SERVICE = "trainer"

    drone: list[str] = option([], "drones served (repeatable); empty: every drone of the fleet(s)")
    area_bounds: list[float] = option([], "xmin,ymin,zmin,xmax,ymax,zmax to scale Step.position to the env's [-1,1] "
                                          "state; empty: a deployed checkpoint's own, else the sim's city bounds")
    stall_timeout_s: float = option(10.0, "a sim whose step is this late is reported stalled (its cmd is re-sent)")


@dataclass
class TrainingConfig(DQNParams, _Program):
    """What both learners take: the run's files, the observation and its shield, and every DQN parameter
    (``DQNParams``' own fields, inherited: each is written once, in dqn_params.py)."""

    out: str = option("runs/trainer", "run folder: resumable checkpoint, TensorBoard events, metrics CSV, plots, the "
                                      "resolved config.json")
    save_policy: str | None = option(None, "also write a small policy-only checkpoint here at the end (e.g. the "
                                           "committed services/trainer/checkpoints/dqn.pt)")
    resume: bool = option(True, "resume from OUT/state.pt if it exists (network, optimiser, buffer, ε, RNG)")
    checkpoint_every: int = option(10_000, "steps between resumable checkpoints: a crash loses at most this much")
    progress: bool = option(True, "show a progress bar (steps/s, episode reward, ε) on stderr")
    observation: str = option("explorer", "env observation: 'explorer' = the paper's maps + the egocentric top-down "
                                          "coverage view, heading and bound distances (beyond the paper); 'paper' = "
                                          "the paper's state only (the ablation)", choices=("explorer", "paper"))
    mask: bool = option(True, "act and bootstrap only over the actions the closeness-map shield allows "
                              "(aerotwin.core.safety); off = the paper's unmasked DQN")
    descend_known_free: bool = option(False, "the shield also masks descents into space no beam has shown free (the "
                                             "LiDAR never sees straight down: blind descents onto roofs)")
    max_steps: int = option(SCENARIO.max_steps, "episode length: of in-process envs; over the bus, the sims' (the "
                                                "state's step fraction); the sim's default range is 100-200 steps")
    deploy_epsilon: float = option(0.05, "ε of the written policy when deployed/evaluated (Mnih 2015's evaluation "
                                         "ε): breaks the loops of a deterministic greedy policy")
    device: str = option("cpu", "torch device")
    learner_thread: bool = option(False, "gradient steps on a second thread while the next steps are collected (envs "
                                         "stepped, bus steps observed): an action may miss the last round's update; "
                                         "off, every action sees every update due before it (bit-reproducible)")

    def dqn_params(self) -> DQNParams:
        return DQNParams.of(self)


@dataclass
class BusTrainingConfig(TrainingConfig, _Drones):
    """aerotwin trainer --fleets F1,F2: DQN learning from lock-step sims over the bus."""

    fleets: list[str] = option([], "training fleets served over the bus, one lock-step sim each (comma-separated)")
    queue_size: int = option(1024, "bounded transition queue between the bus and the learner; full = back-pressure, "
                                   "never a drop")
    metrics_period_s: float = option(1.0, "period of trainer/metrics messages (~1 Hz per docs/design.md §3.1)")


@dataclass
class InProcessTrainingConfig(TrainingConfig):
    """aerotwin trainer --envs N: DQN on N in-process gymnasium environments (no bus)."""

    envs: int = option(0, "train on this many in-process gymnasium environments instead of the bus (0: off)")
    env: str = option(ENV_ID, "gymnasium id of in-process envs (any registered env with the same spaces)")
    city_seeds: str = option("0-199", "training city seeds A-B (evaluation uses seeds training never saw: 1000+)")
    lidar: str = option(SCENARIO.lidar, "LiDAR preset of in-process envs: the paper's Table 3 sensor, cheap to cast")
    noise: str = option(SCENARIO.noise, "noise profile of in-process envs: noise-free training, noise is an eval concern")
    guide: str = option("", "'frontier' = guided exploration, some exploratory actions come from the frontier "
                            "explorer (off-policy data, better than uniform; '' = plain ε-greedy)",
                        choices=("", "frontier"))
    guide_fraction: float = option(0.5, "share of exploratory actions taken from the guide when --guide is set")


@dataclass
class DeployConfig(_Program, _Drones):
    """aerotwin trainer --deploy CKPT: a checkpoint serving actions to the drones of a fleet (no learning)."""

    deploy: str | None = option(None, "serve actions from this checkpoint (no learning) to --fleet/--drone")
    fleet: str = option(DEFAULT_FLEET, "the fleet a deployed policy flies")
    shared_map: bool = option(False, "explorer observation: each drone's coverage view holds every point of the "
                                     "fleet and keeps it across episodes (a processor without --training); off: its own "
                                     "points of its episode (a --training processor, as the policy was trained)")


Program = BusTrainingConfig | InProcessTrainingConfig | DeployConfig


@dataclass
class TrainerConfig(BusTrainingConfig, InProcessTrainingConfig, DeployConfig):
    """aerotwin trainer: DQN over the bus (--fleets), in-process (--envs), or --deploy a checkpoint.

    The command line of three programs; :meth:`program` hands the one chosen its own config."""

    # the flag that chooses each program, and its config (flagdoc's table says which program takes which option)
    PROGRAMS: typing.ClassVar[dict[str, type]] = {"--fleets": BusTrainingConfig, "--envs": InProcessTrainingConfig,
                                                  "--deploy": DeployConfig}

    def program(self) -> Program:
        """The config of the program the flags chose; ValueError unless exactly one was. Options of another
        program are ignored, each with a warning line."""
        chosen = [flag for flag, on in (("--fleets", bool(self.fleets)), ("--envs", self.envs > 0),
                                        ("--deploy", self.deploy is not None)) if on]
        if len(chosen) != 1:
            raise ValueError("give one of --fleets F1,F2 (bus training), --envs N (in-process) or --deploy CKPT"
                             + (f", not {' and '.join(chosen)}" if chosen else ": nothing to do"))
        cls = self.PROGRAMS[chosen[0]]
        mine = {f.name for f in dataclasses.fields(cls)}
        defaults = TrainerConfig()
        for f in dataclasses.fields(self):
            if f.name not in mine and getattr(self, f.name) != getattr(defaults, f.name):
                log.warning("%s is no option of %s: ignored", _flag_name(f), chosen[0])
        return cls(**{name: getattr(self, name) for name in mine})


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
