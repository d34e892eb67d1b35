"""The stack's one wiring declaration (services/stack.py, issue 25 item 1): `aerotwin compose` prints exactly the
committed compose.yaml; the launcher's processes and the compose file's containers are the same plan, read back
through each service's own config parser (flags on one side, environment variables on the other); the plan
takes its defaults from the shared core and flies the committed policy as it was trained; bad environment
variables stop a service in one line naming them (item 5)."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import importlib.metadata
import inspect
import json
import subprocess
import sys

import pytest
import yaml

from conftest import REPO
from aerotwin import stack
from aerotwin.common.config import ServiceConfig
from aerotwin.core.scenario import SCENARIO


def config_class(command: str) -> type[ServiceConfig]:
    mod = importlib.import_module(stack.MODULES[command] + (".config" if command != "router" else ""))
    found = [c for _, c in inspect.getmembers(mod, inspect.isclass)
             if issubclass(c, ServiceConfig) and c is not ServiceConfig and c.__module__ == mod.__name__]
    assert found, mod.__name__
    # the command line's class: the one no other derives from (the trainer's three programs' configs share parts)
    (cli,) = [c for c in found if not any(o is not c and issubclass(o, c) for o in found)]
    return cli


def test_aerotwin_compose_prints_the_committed_compose_yaml():
    r = subprocess.run([sys.executable, "-m", "aerotwin", "compose"], capture_output=True, text=True, timeout=120,
                       cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    committed = (REPO / "compose.yaml").read_text()
    assert r.stdout == committed, "compose.yaml differs from `aerotwin compose`: run `aerotwin compose > compose.yaml`"


def test_compose_yaml_validates_against_the_compose_specification():
    import jsonschema

    spec_file = REPO.parent / "shared" / "reference" / "compose-spec.json"
    if not spec_file.exists():
        pytest.skip(f"the Compose specification {spec_file} is not here")
    doc = yaml.safe_load((REPO / "compose.yaml").read_text())
    jsonschema.Draft7Validator(json.loads(spec_file.read_text())).validate(doc)
    assert doc == json.loads(json.dumps(stack.compose()))  # the hand-written YAML writer says what the data says


def _parsed(cls: type[ServiceConfig], argv: list[str], env: dict[str, str]) -> dict:
    d = cls.from_args(argv, env=env).to_dict()
    return {k: v for k, v in d.items() if k not in ("connect", "instance", "certs", "identity")}


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_launcher_and_compose_run_the_same_plan(secure):
    """Each compose service's environment and the matching `aerotwin up` child's flags, parsed by the service's own
    config class, give the same config, but for what is where-specific (store path, checkpoint path, the drones
    a deployed policy serves, a sim's name: 'auto' per container)."""
    from aerotwin.launcher import parse_args, plan

    a = parse_args(["--no-browser", *(["--secure"] if secure else [])])
    children = dict(plan(a))
    doc = stack.compose()
    site = {"store", "deploy"}
    checked = 0
    for name, argv in children.items():
        module = argv[argv.index("-m") + 1]
        command = next(c for c, m in stack.MODULES.items() if m == module)
        if command == "router":
            continue
        if secure:
            svc = doc["services"][f"{name}-secure"]
        else:
            svc = doc["services"]["sim" if name.startswith("sim-") else name]
        assert svc["command"] == [command], name
        cls = config_class(command)
        env = {**svc["environment"], "AEROTWIN_MODE": "client", "AEROTWIN_NO_MULTICAST_SCOUTING": "true"}
        if secure:  # the identities agree; the files are each side's own (checked by tests/test_secure.py)
            assert env["AEROTWIN_IDENTITY"] == argv[argv.index("--identity") + 1], name
            env.pop("AEROTWIN_CERTS")
            flags = argv[argv.index(module) + 1:argv.index("--certs")]
        else:
            flags = argv[argv.index(module) + 1:]
        local, container = _parsed(cls, flags, {}), _parsed(cls, [], env)
        for k in site:
            local.pop(k, None), container.pop(k, None)
        if command == "sim" and not secure:
            assert container.pop("drone") == "auto" and local.pop("drone") == name[len("sim-"):]
        if command == "trainer":
            assert container.pop("drone") == [] and local.pop("drone") == [f"d{i}" for i in range(a.drones)]
        assert local == container, name
        checked += 1
    assert checked == len(children) - 1


def test_the_trainer_serves_the_launchers_drones_and_compose_every_drone():
    from aerotwin.launcher import parse_args, plan
    from aerotwin.trainer.config import TrainerConfig

    a = parse_args(["--no-browser", "--drones", "3"])
    argv = dict(plan(a))["trainer"]
    cfg = TrainerConfig.from_args(argv[argv.index("aerotwin.trainer") + 1:], env={})
    assert cfg.drone == ["d0", "d1", "d2"]
    env = yaml.safe_load((REPO / "compose.yaml").read_text())["services"]["trainer"]["environment"]
    assert TrainerConfig.from_args([], env=env).drone == []  # every drone of the fleet: --scale sim=N


def test_the_plan_flies_the_committed_policy_as_it_was_trained():
    """The drift issue 25 names: the sims fly the LiDAR, the altitude lock and the episode length the committed
    dqn.pt was trained with (its own metadata), its output layer has one unit per action the sim then takes
    (seven: bus_schema.ACTIONS; five under the lock), and the twin maps with a mapping LiDAR beside it."""
    torch = pytest.importorskip("torch")
    from aerotwin.bus_schema.messages import ACTIONS

    ckpt = torch.load(stack.DEFAULT_CHECKPOINT, map_location="cpu", weights_only=False)
    meta, weights = ckpt["meta"], ckpt["state_dict"]
    sim = yaml.safe_load((REPO / "compose.yaml").read_text())["services"]["sim"]["environment"]
    from aerotwin.sim.config import SimConfig

    cfg = SimConfig.from_args([], env=sim)
    assert cfg.lidar == meta["lidar"] and cfg.altitude_lock == bool(meta["altitude_lock"])
    assert cfg.episode_steps == meta["max_steps"]
    out = weights["advantage.weight"].shape[0] if "advantage.weight" in weights else list(weights.values())[-1].shape[0]
    assert out == (len(ACTIONS) - 2 if cfg.altitude_lock else len(ACTIONS))
    assert cfg.map_lidar and cfg.map_lidar != cfg.lidar and cfg.map_fleet == "city"


def test_the_plan_takes_its_defaults_from_the_core():
    o = stack.StackOptions()
    assert (o.city_seed, o.lidar, o.episode_steps) == (SCENARIO.city_seed, SCENARIO.lidar, SCENARIO.max_steps)
    # no literal city seed, LiDAR or episode length in the launcher's or the stack's source
    for path in (REPO / "services" / "launcher.py", REPO / "services" / "stack.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument" and node.args:
                flag = getattr(node.args[0], "value", "")
                for kw in node.keywords:
                    if kw.arg == "default" and flag in ("--city-seed", "--lidar", "--episode-steps"):
                        assert not isinstance(kw.value, ast.Constant), f"{path.name}: {flag} default is a literal"
            if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") in ("city_seed", "lidar",
                                                                                        "episode_steps"):
                assert not isinstance(node.value, ast.Constant), f"{path.name}: {node.target.id} is a literal"


def test_every_option_is_a_field_of_its_service_and_survives_both_renderings():
    """Every option of the plan (both modes) is a field of the service's config class, and its flag and its
    environment variable parse back to the declared value."""
    for o in (stack.StackOptions(), stack.StackOptions(train=True, train_steps=1000)):
        for s in stack.plan(o).services:
            cls = config_class(s.command)
            fields = {f.name for f in dataclasses.fields(cls)}
            for k, v in s.options.items():
                assert k in fields, f"{s.name}: {k} is no field of {cls.__name__}"
                for value in ((v.local, v.container) if isinstance(v, stack.Site) else (v,)):
                    want = list(value) if isinstance(value, tuple) else value
                    by_flag = getattr(cls.from_args(stack.flag(k, value), env={}), k)
                    by_env = getattr(cls.from_args([], env={"AEROTWIN_" + k.upper(): stack.env_value(value)}), k)
                    if isinstance(want, list) and want and isinstance(want[0], float):
                        by_flag, by_env = [float(x) for x in by_flag], [float(x) for x in by_env]
                    assert by_flag == want and by_env == want, (s.name, k, value, by_flag, by_env)


def test_images_build_args_and_versions_agree():
    dockerfile = (REPO / "Dockerfile").read_text()
    assert f"ARG BASE={stack.BASE_IMAGE}" in dockerfile.splitlines()
    assert f"WORKDIR {stack.APP}" in dockerfile.splitlines()
    assert stack.VERSION == importlib.metadata.version("aerotwin")
    assert stack.ZENOH == importlib.metadata.version("eclipse-zenoh")
    doc = yaml.safe_load((REPO / "compose.yaml").read_text())
    assert doc["services"]["router"]["image"] == f"${{AEROTWIN_ROUTER_IMAGE:-eclipse/zenoh:{stack.ZENOH}}}"
    built = {s["image"]: s["build"] for s in doc["services"].values() if "build" in s}
    extras = set(importlib.metadata.metadata("aerotwin").get_all("Provides-Extra"))
    for image, b in built.items():
        assert b["args"]["BASE"] == f"${{AEROTWIN_BASE:-{stack.BASE_IMAGE}}}"
        assert b.get("target") == "router" or b["args"]["EXTRA"] in extras, image
    for svc in doc["services"].values():  # every image used is one the file builds (or the router's variable)
        assert svc["image"] in built or svc["image"].startswith("${AEROTWIN_ROUTER_IMAGE"), svc["image"]


def _requirements(extra: str) -> set[str]:
    r = subprocess.run([sys.executable, str(REPO / ".ci" / "compose" / "requirements.py"), str(REPO / "pyproject.toml"),
                        extra], capture_output=True, text=True, check=True)
    return {ln.split("==")[0].lower() for ln in r.stdout.split()}


def test_the_images_dependency_layers_are_the_wheels_own_requirements(tmp_path):
    """The Dockerfile's dependency layers (.ci/compose/requirements.py) against the wheel's metadata as setuptools
    writes it (an independent decode: Requires-Dist with extra markers, evaluated by packaging); the drone image's
    list has none of torch, open3d, pybullet or cgal."""
    from email.parser import Parser

    from packaging.requirements import Requirement

    r = subprocess.run([sys.executable, "-c", "import sys, setuptools.build_meta as b; "
                        "print(b.prepare_metadata_for_build_wheel(sys.argv[1]))", str(tmp_path)], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    meta = Parser().parsestr((tmp_path / r.stdout.split()[-1] / "METADATA").read_text())
    reqs = [Requirement(x) for x in meta.get_all("Requires-Dist")]
    base = {r.name.lower() for r in reqs if r.marker is None}
    assert _requirements("") == base

    def closure(extra: str, seen=()) -> set[str]:
        out = set()
        for r in reqs:
            if r.marker is not None and r.marker.evaluate({"extra": extra}):
                if r.name.lower() == "aerotwin":
                    for e in r.extras - set(seen):
                        out |= closure(e, (*seen, extra))
                else:
                    out.add(r.name.lower())
        return out

    for extra in ("sim", "processor", "trainer", "recon", "viewer", "field", "all"):
        assert _requirements(extra) == closure(extra) - base, extra
    assert not _requirements("field") & {"torch", "open3d", "pybullet", "cgal"}


# --------------------------------------------------------------------------------------------- bad input (item 5)
def _fails(capsys, cls, env: dict[str, str]) -> str:
    with pytest.raises(SystemExit) as e:
        cls.from_args([], env=env)
    assert e.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


def test_a_mistyped_variable_stops_the_service_in_one_line_naming_it(capsys):
    from aerotwin.sim.config import SimConfig

    strict = {"AEROTWIN_STRICT_ENV": "true"}
    line = _fails(capsys, SimConfig, {**strict, "AEROTWIN_CITY_SEEDS": "7"})
    assert "AEROTWIN_CITY_SEEDS" in line and "did you mean AEROTWIN_CITY_SEED?" in line
    line = _fails(capsys, SimConfig, {"AEROTWIN_CITY_SEED": "seven"})  # a wrong type fails strict or not
    assert "AEROTWIN_CITY_SEED='seven'" in line
    line = _fails(capsys, SimConfig, {"AEROTWIN_LIDAR": "vlp17"})
    assert "AEROTWIN_LIDAR='vlp17'" in line and "vlp16" in line
    # another service's variable is no option of this one: in a container it is a mistake
    line = _fails(capsys, SimConfig, {**strict, "AEROTWIN_STORE": "/data/store"})
    assert "AEROTWIN_STORE" in line
    # off by default (a developer's shell), and the health check beside a service reads the service's variables
    assert SimConfig.from_args([], env={"AEROTWIN_CITY_SEEDS": "7"}).city_seed == SCENARIO.city_seed
    from aerotwin.common.healthcheck import HealthcheckConfig

    assert HealthcheckConfig.from_args([], env={**strict, "AEROTWIN_CITY_SEED": "3"}).max_age_s > 0


def test_every_variable_compose_sets_passes_the_strict_check():
    doc = yaml.safe_load((REPO / "compose.yaml").read_text())
    for name, svc in doc["services"].items():
        if "environment" not in svc or name == "router":
            continue
        command = "router" if svc["image"].startswith("aerotwin-router") else svc["command"][0]
        env = {**svc["environment"], "AEROTWIN_STRICT_ENV": "true", "AEROTWIN_MODE": "client",
               "AEROTWIN_NO_MULTICAST_SCOUTING": "true"}
        env.pop("AEROTWIN_CERTS", None)  # no certificates here (tests/test_secure.py checks the profile's)
        config_class(command).from_args([], env=env)


def test_a_missing_secret_names_the_file(capsys, tmp_path):
    from aerotwin.processor.config import ProcessorConfig

    line = _fails(capsys, ProcessorConfig, {"AEROTWIN_CERTS": str(tmp_path), "AEROTWIN_IDENTITY": "processor",
                                            "AEROTWIN_CONNECT": "tls/router-secure:7447"})
    assert str(tmp_path / "processor.pem") in line or str(tmp_path / "ca.pem") in line, line


def test_health_checks_survive_the_compatibility_api():
    """podman's Docker-compatible API joins a CMD health check and splits it on spaces again
    (../shared/reference/containers.md): no argument may hold a space. Every service's container checks its own
    heartbeat, and the deployed checkpoint's path is where the Dockerfile copies the source."""
    doc = yaml.safe_load((REPO / "compose.yaml").read_text())
    for name, svc in doc["services"].items():
        if "healthcheck" in svc:
            test = svc["healthcheck"]["test"]
            assert test[:3] == ["CMD", "aerotwin", "healthcheck"] and not any(" " in t for t in test), name
    plain = {n for n, s in doc["services"].items() if not s.get("profiles") and n != "router"}
    assert plain == {n for n, s in doc["services"].items() if "healthcheck" in s}
    deploy = doc["services"]["trainer"]["environment"]["AEROTWIN_DEPLOY"]
    assert "COPY services ./services" in (REPO / "Dockerfile").read_text()
    assert deploy.startswith(stack.APP + "/") and (REPO / deploy[len(stack.APP) + 1:]).is_file()


def _layer_files(tmp_path) -> dict[str, set[str]]:
    out = tmp_path / "layers"
    subprocess.run([sys.executable, str(REPO / ".ci" / "compose" / "requirements.py"), str(REPO / "pyproject.toml"),
                    "--layers", str(out)], check=True, timeout=60)
    return {p.stem: {ln.split("==")[0].lower() for ln in p.read_text().split()} for p in out.glob("*.txt")}


def _stages() -> dict[str, tuple[str, list[str]]]:
    """The Dockerfile's stages: name -> (the stage or image it is FROM, its lines)."""
    stages: dict[str, tuple[str, list[str]]] = {}
    name = None
    for line in (REPO / "Dockerfile").read_text().splitlines():
        if line.startswith("FROM "):
            parts = line.split()
            name = parts[-1]
            stages[name] = (parts[1], [])
        elif name:
            stages[name][1].append(line)
    return stages


def test_each_image_is_its_extras_layers_and_no_layer_repeats_one_below_it(tmp_path):
    """The dependency layers (.ci/compose/requirements.py LAYERS) are the Dockerfile's deps-* stages, each FROM the
    layer the tree puts under it and installing its own list; along each service's chain the layers add up to
    exactly its extra's requirements (checked against the wheel's metadata above), none installs what a layer
    below it did, and the drone's chain has none of torch, open3d, pybullet or cgal."""
    sys.path.insert(0, str(REPO / ".ci" / "compose"))
    import requirements

    files, stages = _layer_files(tmp_path), _stages()
    assert set(files) == set(requirements.LAYERS) | {"base"}
    stage_of = {"base": "deps", **{n: f"deps-{n}" for n in requirements.LAYERS}}
    for name, (parent, _) in requirements.LAYERS.items():
        frm, lines = stages[stage_of[name]]
        assert frm == stage_of[parent], (name, frm)
        assert f"RUN pip-layer /tmp/requirements/{name}.txt" in lines, name
    assert "RUN pip-layer /tmp/requirements/base.txt \"setuptools>=68\"" in stages["deps"][1]
    assert stages["service"][0] == "deps-${EXTRA}"
    for extra in ("sim", "processor", "trainer", "recon", "viewer", "field", "all"):
        chain, name = [], extra
        while name != "base":
            chain.append(files[name])
            name = requirements.LAYERS[name][0]
        union = set().union(*chain)
        assert union == _requirements(extra), extra
        assert sum(len(c) for c in chain) == len(union), f"{extra}: a layer repeats a requirement below it"
    field = set().union(*(files[n] for n in ("field", "science")))
    assert not field & {"torch", "open3d", "pybullet", "cgal"}


def test_the_torch_layers_take_torch_from_the_cpu_index_without_a_wheel_folder(tmp_path):
    """A build argument is scoped to its stage: the stage whose layer has torch must declare TORCH_INDEX (PyTorch's
    CPU wheels) or pip, without a wheel folder at /wheels, gets PyPI's default torch with several GB of CUDA."""
    files, stages = _layer_files(tmp_path), _stages()
    with_torch = {n for n, reqs in files.items() if "torch" in reqs}
    assert with_torch == {"trainer"}
    for n in with_torch:
        assert "ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu" in stages[f"deps-{n}"][1]
    script = (REPO / ".ci" / "compose" / "pip_layer.sh").read_text()
    assert "--no-index --find-links /wheels" in script and '--extra-index-url "$TORCH_INDEX"' in script