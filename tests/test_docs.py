"""The documentation against the tree: every relative link resolves inside the repository, nothing cites the
design card outside it, and every flag table equals what the options' declarations generate."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from aerotwin import flagdoc

REPO = Path(__file__).resolve().parent.parent
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), *sorted(REPO.glob("services/*/README.md")),
        REPO / "bus_schema" / "README.md"]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _anchors(path: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return out


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves_inside_the_repository(doc):
    broken = []
    for target in LINK.findall(doc.read_text()):
        if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = (doc.parent / file).resolve() if file else doc
        if REPO not in dest.parents and dest != REPO:
            broken.append(f"{target} (outside the repository)")
        elif not dest.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target} (no such heading)")
    assert not broken, f"{doc.relative_to(REPO)}: {broken}"


def test_nothing_cites_the_design_card_outside_the_repository():
    hits = []
    for path in [*REPO.glob("**/*.py"), *REPO.glob("**/*.md")]:
        if any(part in (".venv", "node_modules", ".git") for part in path.parts) or path == Path(__file__).resolve():
            continue
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if "shared/DESIGN.md" in line or re.search(r"(?<![\w/])DESIGN\.md", line):
                hits.append(f"{path.relative_to(REPO)}:{n}")
    assert not hits, f"cite docs/design.md instead: {hits}"


@pytest.mark.parametrize("name", sorted(flagdoc.TABLES))
def test_flag_tables_are_generated_from_the_option_declarations(name):
    committed = flagdoc.committed(name)
    assert committed is not None, f"{flagdoc.TABLES[name][1]} has no generated {name} table: add the markers"
    assert committed == flagdoc.table(name), (
        f"{flagdoc.TABLES[name][1]}'s {name} flag table is stale: python -m aerotwin.flagdoc --write {name}")


def test_the_generator_renders_every_option_once():
    """Oracle: the parser argparse builds from the same config (its option strings), not the generator's loop."""
    from aerotwin.sim.config import SimConfig

    text = flagdoc.table("sim")
    flags = [a.option_strings[0] for a in SimConfig.parser()._actions if a.option_strings and a.dest != "help"]
    own = [f for f in flags if f not in {a.option_strings[0] for a in flagdoc.ServiceConfig.parser()._actions
                                         if a.option_strings}]
    for f in own:
        assert text.count(f"`{f}") == 1, f
