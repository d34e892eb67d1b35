"""bench/_align.py (the map measures and the Open3D peer aligner, kept out of the wheel) as the module ``_align``.

Loaded by its path rather than by putting ``bench/`` on ``sys.path``: that folder also holds ``foxglove.py`` and
``bus.py``, which would then shadow the ``foxglove`` package (foxglove-sdk) and others for every later test in the
same process. Import this module, then ``from _align import ...``."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

if "_align" not in sys.modules:
    _path = Path(__file__).resolve().parents[2] / "bench" / "_align.py"
    _spec = importlib.util.spec_from_file_location("_align", _path)
    _module = importlib.util.module_from_spec(_spec)
    sys.modules["_align"] = _module
    _spec.loader.exec_module(_module)
