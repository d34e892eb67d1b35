"""The house's shape (issue 11): services are leaves over the contract, the runtime and the core; every
default has one home; the wheel installs only ``aerotwin*`` names and its base carries no heavy parts."""

from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PKG = REPO / "services"
SERVICES = ("sim", "processor", "trainer", "recon", "viewer", "field")
SHARED = ("aerotwin.bus_schema", "aerotwin.common", "aerotwin.core", "aerotwin.formats")  # formats: file/wire formats


def _imports(path: Path, package: str) -> list[tuple[int, str]]:
    """Every module a file imports (absolute names; relative imports resolved against ``package``),
    including imports inside functions."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
    return out


def _module_package(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    parts = ["aerotwin", *rel.parts]
    return ".".join(parts[:-1]) if parts[-1] != "__init__" else ".".join(parts[:-1])


def test_no_service_imports_another_service():
    bad = []
    for svc in SERVICES:
        for f in sorted((PKG / svc).rglob("*.py")):
            for line, name in _imports(f, _module_package(f)):
                if not name.startswith("aerotwin"):
                    continue
                if name == "aerotwin" or name.startswith(SHARED) or name.startswith(f"aerotwin.{svc}"):
                    continue
                bad.append(f"{f.relative_to(REPO)}:{line} imports {name}")
    assert not bad, "a service imports another service or the launcher:\n" + "\n".join(bad)


def test_the_core_and_the_contract_import_no_service_and_no_bus():
    bad = []
    for folder, allowed in ((PKG / "core", ("aerotwin.core",)), (REPO / "bus_schema", ("aerotwin.bus_schema",)),
                            (PKG / "formats", ("aerotwin.formats", "aerotwin.bus_schema", "aerotwin.core"))):
        for f in sorted(folder.rglob("*.py")):
            pkg = {"core": "aerotwin.core", "formats": "aerotwin.formats"}.get(folder.name, "aerotwin.bus_schema")
            for line, name in _imports(f, pkg):
                if name.split(".")[0] == "zenoh" or (name.startswith("aerotwin") and not name.startswith(allowed)):
                    bad.append(f"{f.relative_to(REPO)}:{line} imports {name}")
    assert not bad, "\n".join(bad)


def test_no_test_doubles_or_synthetic_scenes_ship_in_the_package():
    names = {f.stem for f in PKG.rglob("*.py")}
    assert not names & {"toy_env", "synthetic", "doubles", "scenes"}
    assert not any("LockstepPeer" in f.read_text() for f in PKG.rglob("*.py"))


# -- one home per default ------------------------------------------------------------------------------

def _fields(cls) -> dict[str, object]:
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            out[f.name] = f.default_factory()  # type: ignore[misc]
    return out


def _core_params():
    """The parameter dataclasses that own defaults: the core's (shared) and the two service-internal ones."""
    from aerotwin.core.exploration_params import ExplorationParams
    from aerotwin.core.scenario import ScenarioParams
    from aerotwin.processor.kalman import KalmanParams
    from aerotwin.trainer.dqn_params import DQNParams

    return {"ExplorationParams": ExplorationParams, "ScenarioParams": ScenarioParams, "DQNParams": DQNParams,
            "KalmanParams": KalmanParams}


def _same(a, b) -> bool:
    return (list(a) == list(b)) if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) else a == b


def _configs():
    from aerotwin.processor.config import ProcessorConfig
    from aerotwin.recon.config import ReconConfig
    from aerotwin.sim.config import SimConfig
    from aerotwin.trainer.config import TrainerConfig
    from aerotwin.viewer.config import ViewerConfig
    from aerotwin.field.config import FieldConfig

    return [SimConfig, ProcessorConfig, TrainerConfig, ReconConfig, ViewerConfig, FieldConfig]


def test_service_configs_take_the_cores_defaults():
    """A config field named like a core parameter has the core's default: the value is written once."""
    core = {name: _fields(cls) for name, cls in _core_params().items()}
    mismatches = []
    for cfg in _configs():
        mine = _fields(cfg)
        for owner, params in core.items():
            for k, v in params.items():
                if k in mine and mine[k] is not None and not _same(mine[k], v):  # None: resolved at run time
                    mismatches.append(f"{cfg.__name__}.{k} = {mine[k]!r} but {owner}.{k} = {v!r}")
    assert not mismatches, "\n".join(mismatches)


def test_the_gym_env_takes_the_cores_defaults():
    import inspect

    from aerotwin.sim.env import DroneLidarEnv
    from aerotwin.trainer.baselines import FrontierExplorer

    core = {}
    for name, cls in _core_params().items():
        if name in ("ExplorationParams", "ScenarioParams"):  # what the env and the baselines are made of
            core.update(_fields(cls))
    sig = dict(inspect.signature(DroneLidarEnv.__init__).parameters)
    sig.update(inspect.signature(FrontierExplorer.__init__).parameters)
    wrong = [f"{k}: env {p.default!r} vs core {core[k]!r}" for k, p in sig.items()
             if k in core and p.default is not inspect.Parameter.empty and not _same(p.default, core[k])]
    assert not wrong, wrong


def test_one_fleet_default():
    from aerotwin.bus_schema.keys import ANY_FLEET, DEFAULT_FLEET

    for cfg in _configs():
        for f in dataclasses.fields(cfg):
            if f.name == "fleet":
                want = [ANY_FLEET] if "list" in str(f.type) else DEFAULT_FLEET
                got = f.default_factory() if f.default is dataclasses.MISSING else f.default
                assert got == want, f"{cfg.__name__}.fleet defaults to {got!r}"
            if f.name == "fleets":
                assert "list" in str(f.type), f"{cfg.__name__}.fleets should be list[str]"


# -- nodes are classes ------------------------------------------------------------------------------

NODE_FUNCTION_LINES = 60  # the bound: a longer function in a node is wiring hiding a core or a class


def test_every_node_is_a_class_of_short_methods():
    """Each ``services/*/node.py`` defines its node as a class (state in attributes, one method per subscription,
    as ``sim/node.py``'s ``SimNode``), and no function or method there is longer than 60 lines."""
    bad = []
    nodes = sorted(PKG.glob("*/node.py"))
    assert {f.parent.name for f in nodes} >= set(SERVICES)
    for f in nodes:
        tree = ast.parse(f.read_text(), str(f))
        classes = [n.name for n in tree.body if isinstance(n, ast.ClassDef) and n.name.endswith("Node")]
        if not classes:
            bad.append(f"{f.relative_to(REPO)}: no node class (a class named ...Node)")
        for n in ast.walk(tree):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = n.end_lineno - n.lineno + 1
                if length > NODE_FUNCTION_LINES:
                    bad.append(f"{f.relative_to(REPO)}:{n.lineno} {n.name} is {length} lines")
    assert not bad, "\n".join(bad)


# -- installable parts ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel of this tree's sources, built from a clean copy as a fresh clone would be: setuptools' build/ folder
    in a working tree keeps every file an earlier build copied (renamed modules, moved checkpoints) and would put
    them into the wheel."""
    import shutil

    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("services", "bus_schema"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = out.glob("aerotwin-*.whl")
    return whl


def test_every_top_level_name_in_the_wheel_starts_with_aerotwin(wheel):
    with zipfile.ZipFile(wheel) as z:
        tops = {n.split("/")[0] for n in z.namelist() if not n.split("/")[0].endswith((".dist-info", ".data"))}
        meta = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        metadata = z.read(meta).decode()
    assert tops == {"aerotwin"}, tops
    base = [ln for ln in metadata.splitlines() if ln.startswith("Requires-Dist:") and "extra ==" not in ln]
    heavy = ("torch", "open3d", "pybullet", "cgal", "tensorboard", "viser", "stable-baselines3")
    assert not [ln for ln in base if ln.split()[1].lower().startswith(heavy)], base
    field = [ln for ln in metadata.splitlines() if "extra == \"field\"" in ln]
    assert not [ln for ln in field if ln.split()[1].lower().startswith(heavy)], field
    for extra in ("sim", "processor", "trainer", "recon", "viewer", "field", "all"):
        assert f"Provides-Extra: {extra}" in metadata


def test_the_wheel_carries_the_committed_checkpoint_and_not_the_benchmarks_peers(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    assert "aerotwin/trainer/checkpoints/dqn.pt" in names
    assert not [n for n in names if n.endswith(".zip")], "the SB3 peers (bench/checkpoints) ship to every drone"


def test_a_field_install_carries_no_heavy_parts_and_runs_from_anywhere(wheel, tmp_path):
    """``pip install "<wheel>[field]"`` in a fresh venv: no torch, open3d, pybullet or cgal; the drone's commands
    answer --help from any directory, and a service command says in one line which extra it needs."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", f"{wheel}[field]"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format=freeze"], capture_output=True, text=True,
                            check=True).stdout.lower()
    names = {ln.split("==")[0] for ln in listed.splitlines()}
    assert not names & {"torch", "open3d", "pybullet", "cgal", "tensorboard", "viser"}, sorted(names)
    exe = venv / "bin" / "aerotwin"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    for cmd in (["field", "--help"], ["router", "--help"], ["record", "--help"]):
        r = subprocess.run([str(exe), *cmd], cwd=elsewhere, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "usage" in r.stdout.lower(), (cmd, r.stdout[-500:], r.stderr[-1500:])
    r = subprocess.run([str(exe), "trainer", "--help"], cwd=elsewhere, capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "pip install 'aerotwin[trainer]'" in lines[0], r.stderr


def test_no_import_cycles_between_modules_of_a_service():
    """Module-level or lazy, an import that leads back to the importer is a cycle (trainer baselines <-> envs was one)."""
    graph: dict[str, set[str]] = {}
    for f in PKG.rglob("*.py"):
        mod = _module_package(f) + ("" if f.stem == "__init__" else "." + f.stem)
        graph[mod] = {n for _, n in _imports(f, _module_package(f)) if n.startswith("aerotwin.")}
    cycles = []
    for start in graph:
        stack, seen = [(start, [start])], set()
        while stack:
            node, path = stack.pop()
            for nxt in graph.get(node, ()):
                if nxt == start and len(path) > 1:
                    cycles.append(" -> ".join(path + [start]))
                elif nxt not in seen and nxt in graph:
                    seen.add(nxt)
                    stack.append((nxt, path + [nxt]))
    assert not cycles, "\n".join(sorted(set(cycles)))
