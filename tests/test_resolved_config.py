"""Every run writes its resolved configuration beside its results, and the file rebuilds the same config."""

from __future__ import annotations

import json

import pytest

from aerotwin.trainer.config import TrainerConfig


def test_the_trainer_writes_its_resolved_config_beside_its_checkpoints(tmp_path):
    from aerotwin.trainer.run import TrainingRun

    cfg = TrainerConfig.from_args(["--out", str(tmp_path / "run"), "--buffer-size", "64", "--learning-rate", "3e-4",
                                   "--seed", "5"], env={"AEROTWIN_GAMMA": "0.95"})
    run = TrainingRun(cfg, (16, 8), 4, 7, {})
    run.committer.join()
    back = TrainerConfig.read_resolved(tmp_path / "run" / "config.json")
    assert back == cfg  # flags, environment and defaults, all as resolved
    assert (back.learning_rate, back.gamma, back.seed, back.buffer_size) == (3e-4, 0.95, 5, 64)


def test_a_resolved_config_of_another_service_is_refused(tmp_path):
    from aerotwin.sim.config import SimConfig

    path = SimConfig.from_args([]).write_resolved(tmp_path)
    assert json.loads(open(path).read())["service"] == "sim"
    with pytest.raises(ValueError, match="'sim' configuration"):
        TrainerConfig.read_resolved(path)
