"""The flag tables of the READMEs, generated from the services' ``option()`` declarations.

Each service's config (``services/<name>/config.py``) declares its options once, with a default and a help line
that says why; this module renders them as Markdown and writes each table between two marker lines of a README:

    <!-- flags:sim:begin -->  ...generated...  <!-- flags:sim:end -->

``python -m aerotwin.flagdoc --write`` regenerates every table; ``tests/test_docs.py`` fails when a committed
table differs from what this prints, so a README cannot drift from the code again.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import re
import typing
from pathlib import Path

from aerotwin.common.config import ServiceConfig, _env_name, _flag_name

REPO = Path(__file__).resolve().parent.parent

# table name -> (config class, README that holds it); "bus" is the flags every service shares
TABLES: dict[str, tuple[str, str]] = {
    "bus": ("aerotwin.common.config:ServiceConfig", "README.md"),
    "sim": ("aerotwin.sim.config:SimConfig", "services/sim/README.md"),
    "processor": ("aerotwin.processor.config:ProcessorConfig", "services/processor/README.md"),
    "trainer": ("aerotwin.trainer.config:TrainerConfig", "services/trainer/README.md"),
    "recon": ("aerotwin.recon.config:ReconConfig", "services/recon/README.md"),
    "viewer": ("aerotwin.viewer.config:ViewerConfig", "services/viewer/README.md"),
    "field": ("aerotwin.field.config:FieldConfig", "services/field/README.md"),
}

_BUS_FIELDS = {f.name for f in dataclasses.fields(ServiceConfig)}


def _load(target: str) -> type:
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def _default(value) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None or value == "" or value == []:
        return "—"
    if isinstance(value, (list, tuple)):
        return ", ".join(map(str, value))
    return str(value)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table(name: str) -> str:
    """The Markdown table of one service's own options (the shared bus flags only in the ``bus`` table)."""
    cls = _load(TABLES[name][0])
    hints = typing.get_type_hints(cls)
    # a command line of several programs (the trainer's PROGRAMS: choosing flag -> config) says which takes each
    programs = {flag: {f.name for f in dataclasses.fields(c)} for flag, c in getattr(cls, "PROGRAMS", {}).items()}
    rows = ["| flag | env | default | " + ("with | " if programs else "") + "what and why |",
            "|---|---|---|" + ("---|" if programs else "") + "---|"]
    for f in dataclasses.fields(cls):
        if name != "bus" and f.name in _BUS_FIELDS:
            continue
        if f.metadata.get("positional"):
            flag = f.name.upper()
        elif hints[f.name] is bool and not _flag_name(f).startswith("--no-"):
            flag = f"{_flag_name(f)} / --no-{_flag_name(f)[2:]}"
        else:
            flag = _flag_name(f)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        choices = f.metadata.get("choices")
        why = f.metadata.get("help", "") + (f" (one of {', '.join(map(str, choices))})" if choices else "")
        used = ", ".join(f"`{p}`" for p, names in programs.items() if f.name in names)
        rows.append(f"| `{flag}` | `{_env_name(f)}` | {_cell(_default(default))} | " + (f"{used} | " if programs else "")
                    + f"{_cell(why)} |")
    return "\n".join(rows)


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- flags:{name}:begin -->", f"<!-- flags:{name}:end -->"


def committed(name: str) -> str | None:
    """The table between the markers of ``name`` in its README, or None where the markers are missing."""
    begin, end = _markers(name)
    text = (REPO / TABLES[name][1]).read_text()
    m = re.search(re.escape(begin) + r"\n(.*?)\n" + re.escape(end), text, re.S)
    return m.group(1) if m else None


def write(name: str) -> bool:
    """Regenerate one table in place; True if the README changed."""
    begin, end = _markers(name)
    path = REPO / TABLES[name][1]
    text = path.read_text()
    if committed(name) is None:
        raise SystemExit(f"{path}: no '{begin}' ... '{end}' markers for the {name} table")
    new = re.sub(re.escape(begin) + r"\n.*?\n" + re.escape(end), lambda _: f"{begin}\n{table(name)}\n{end}", text,
                 flags=re.S)
    if new != text:
        path.write_text(new)
    return new != text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m aerotwin.flagdoc", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--write", action="store_true", help="rewrite the tables in the READMEs")
    p.add_argument("names", nargs="*", default=list(TABLES), help="tables (default all)")
    args = p.parse_args(argv)
    for name in args.names:
        if args.write:
            print(f"{TABLES[name][1]}: {'rewritten' if write(name) else 'up to date'} ({name})")
        else:
            print(f"## {name}\n\n{table(name)}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
