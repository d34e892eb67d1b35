"""Print the requirements of the aerotwin base install, or of extras (comma-separated) less the base, from
pyproject.toml, one a line: the Dockerfile installs them as layers of their own before the source arrives, so a
code change rebuilds only the last layer and every image shares the base's dependency layer."""

import re
import sys
import tomllib

project = tomllib.load(open(sys.argv[1], "rb"))["project"]
base = list(project["dependencies"])
if len(sys.argv) < 3 or not sys.argv[2]:
    print("\n".join(base))
    raise SystemExit(0)
extras, todo, out = project["optional-dependencies"], sys.argv[2].split(","), []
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
print("\n".join(out))
