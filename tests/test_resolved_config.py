"""Every run writes its resolved configuration beside its results, and the file rebuilds the same config."""

from __future__ import annotations

import json

import pytest

from aerotwin.trainer.config import BusTrainingConfig, InProcessTrainingConfig, TrainerConfig


@pytest.mark.parametrize("program", [["--fleets", "a,b"], ["--envs", "2", "--city-seeds", "3-4"]])
def test_the_trainer_writes_its_programs_resolved_config_beside_its_checkpoints(tmp_path, program):
    from aerotwin.trainer.run import TrainingRun

    cfg = TrainerConfig.from_args([*program, "--out", str(tmp_path / "run"), "--buffer-size", "64", "--learning-rate",
                                   "3e-4", "--seed", "5", "--channels", "8,16"], env={"AEROTWIN_GAMMA": "0.95"})
    prog = cfg.program()
    assert type(prog) is (BusTrainingConfig if "--fleets" in program else InProcessTrainingConfig)
    run = TrainingRun(prog, (16, 8), 4, 7, {})
    run.committer.join()
    assert json.loads((tmp_path / "run" / "config.json").read_text())["service"] == "trainer"
    back = type(prog).read_resolved(tmp_path / "run" / "config.json")
    assert back == prog  # flags, environment and defaults, all as resolved
    assert (back.learning_rate, back.gamma, back.seed, back.buffer_size, back.channels) == (3e-4, 0.95, 5, 64, (8, 16))
    assert back.dqn_params() == run.learner.params  # the learner was made with exactly these


def test_each_trainer_program_gets_only_its_own_options(caplog):
    """``aerotwin trainer``'s flags choose one program; its config holds its options and no other program's, and an
    option of another program given by mistake is one warning line, not a silent default."""
    import dataclasses

    from aerotwin.trainer.config import DeployConfig
    from aerotwin.trainer.dqn_params import DQNParams

    names = {c: {f.name for f in dataclasses.fields(c)} for c in (BusTrainingConfig, InProcessTrainingConfig,
                                                                  DeployConfig)}
    dqn = {f.name for f in dataclasses.fields(DQNParams)}
    assert dqn <= names[BusTrainingConfig] and dqn <= names[InProcessTrainingConfig]
    assert not dqn & names[DeployConfig] and "fleets" not in names[InProcessTrainingConfig]
    assert "envs" not in names[BusTrainingConfig] and "deploy" not in names[BusTrainingConfig]
    assert set().union(*names.values()) == {f.name for f in dataclasses.fields(TrainerConfig)}  # no flag left out
    assert {c.SERVICE for c in names} == {"trainer"}  # its name on the bus, its certificate, its resolved file
    with caplog.at_level("WARNING"):
        prog = TrainerConfig.from_args(["--deploy", "p.pt", "--drone", "d1", "--learning-rate", "0.01"],
                                       env={}).program()
    assert type(prog) is DeployConfig and prog.drone == ["d1"]
    assert [r.getMessage() for r in caplog.records] == ["--learning-rate is no option of --deploy: ignored"]
    for argv in ([], ["--fleets", "a", "--envs", "2"]):
        with pytest.raises(ValueError, match="give one of --fleets"):
            TrainerConfig.from_args(argv, env={}).program()


def test_a_resolved_config_of_another_service_is_refused(tmp_path):
    from aerotwin.sim.config import SimConfig

    path = SimConfig.from_args([]).write_resolved(tmp_path)
    assert json.loads(open(path).read())["service"] == "sim"
    with pytest.raises(ValueError, match="'sim' configuration"):
        TrainerConfig.read_resolved(path)


def test_the_processor_writes_its_resolved_config_beside_its_store(zenoh_router, tmp_path, proc_guard, monkeypatch):
    """A real processor started with flags and an environment variable: STORE/config.json is there by the time it
    serves, and rebuilds the config those flags and that environment give."""
    from conftest import bus_argv, wait_for
    from support.services import start_service
    from aerotwin.processor.config import ProcessorConfig

    store = tmp_path / "store"
    flags = ["--fleet", "rc", "--store", str(store), "--c-range", "25", "--max-scans-per-drone", "7",
             "--instance", "rc-test"]
    monkeypatch.setenv("AEROTWIN_FSYNC_WINDOW_S", "0.5")  # the child inherits it
    proc_guard.append(start_service("processor", zenoh_router, *flags))
    want = ProcessorConfig.from_args([*flags, *bus_argv(zenoh_router), "--log-level", "WARNING"])
    path = store / "config.json"
    # written before the processor opens its session: seconds after the start, minutes on a machine at load 30
    wait_for(lambda: path.is_file() or proc_guard[0].poll() is not None, timeout=180, what="STORE/config.json")
    assert proc_guard[0].poll() is None, "the processor exited"
    back = ProcessorConfig.read_resolved(path)
    assert back == want
    assert (back.c_range, back.max_scans_per_drone, back.fsync_window_s) == (25.0, 7, 0.5)


@pytest.mark.parametrize("argv", [["--drones", "3", "--map-range", "30", "--altitude", "5,9", "--duration", "60"],
                                  ["--train", "--drones", "2", "--train-steps", "500", "--no-capacity-check"],
                                  ["--secure", "--map-lidar", "", "--crash-loop", "3/20", "--foxglove"]])
def test_aerotwin_up_writes_its_resolved_flags_and_they_rebuild_its_plan(tmp_path, argv):
    """STATE_DIR/config.json of ``aerotwin up``: read back, the same flags, stack options and children's argv."""
    from aerotwin.launcher import options, parse_args, plan, read_resolved, write_resolved

    a = parse_args([*argv, "--state-dir", str(tmp_path)])
    path = write_resolved(a)
    assert path == str(tmp_path / "config.json")
    back = read_resolved(path)
    assert back == a and options(back) == options(a)
    assert plan(back) == plan(a)
    assert json.loads(open(path).read())["children"] == [[name, argv_] for name, argv_ in plan(a)]
