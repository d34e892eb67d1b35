"""The aerotwin images' dependency layers, drawn from pyproject.toml.

  requirements.py PYPROJECT [EXTRA]      the requirements of the base install, or of an extra (comma-separated
                                         extras: their union) less the base's, one a line
  requirements.py PYPROJECT --layers DIR one file per dependency layer of the Dockerfile (LAYERS), DIR/NAME.txt

The Dockerfile installs each layer in a stage of its own, before the source arrives (a code change rebuilds only the
last layer), and the layers form a tree so that images share what they have in common: every image shares the base
install's layer, five share scipy/numba's, the processor and recon share open3d's, the trainer sits on the sim's.
A layer installs what all the extras it names need, less what the layers below it installed already."""

import re
import sys
import tomllib
from pathlib import Path

# layer: (the layer below it, the extras it serves). "base" is the base install's layer; a service's image is its
# extra's layer (the Dockerfile's stage deps-EXTRA) and everything below it.
LAYERS: dict[str, tuple[str, tuple[str, ...]]] = {
    "science": ("base", ("sim", "processor", "recon", "field")),  # scipy, numba: everything but the viewer's
    "sim": ("science", ("sim",)),
    "trainer": ("sim", ("trainer",)),
    "open3d": ("science", ("processor", "recon")),
    "processor": ("open3d", ("processor",)),
    "recon": ("open3d", ("recon",)),
    "field": ("science", ("field",)),
    "viewer": ("base", ("viewer",)),
    "all": ("trainer", ("all",)),
}


def requirements(project: dict, names: str) -> list[str]:
    """The requirements of the extras `names` (comma-separated; '' = the base install), extras expanded, in order."""
    base = list(project["dependencies"])
    if not names:
        return base
    extras, todo, out = project["optional-dependencies"], names.split(","), []
    seen: set[str] = set()
    while todo:
        e = todo.pop(0)
        if e in seen:
            continue
        seen.add(e)
        for req in extras[e]:
            m = re.fullmatch(r"aerotwin\[([\w,]+)\]", req.replace(" ", ""))
            if m:
                todo += m.group(1).split(",")
            elif req not in out and req not in base:
                out.append(req)
    return out


def layers(project: dict) -> dict[str, list[str]]:
    """Each layer's own requirements: what every extra it serves needs, less its ancestors' layers."""
    out = {"base": requirements(project, "")}

    def below(name: str) -> set[str]:
        have = set()
        while name != "base":
            name = LAYERS[name][0]
            have |= set(out[name])
        return have

    for name, (_, extras) in LAYERS.items():  # declared parent-first
        lists = [requirements(project, e) for e in extras]
        have = below(name)
        out[name] = [r for r in lists[0] if all(r in x for x in lists[1:]) and r not in have]
    return out


def main(argv: list[str]) -> None:
    project = tomllib.load(open(argv[0], "rb"))["project"]
    if len(argv) >= 3 and argv[1] == "--layers":
        folder = Path(argv[2])
        folder.mkdir(parents=True, exist_ok=True)
        for name, reqs in layers(project).items():
            (folder / f"{name}.txt").write_text("".join(r + "\n" for r in reqs))
        return
    print("\n".join(requirements(project, argv[1] if len(argv) > 1 else "")))


if __name__ == "__main__":
    main(sys.argv[1:])
