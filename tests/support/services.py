"""The project's services started as real processes for a test, and stopped again."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def start_service(module: str, endpoint: str, *flags: str, log_level: str = "WARNING",
                  stdout=subprocess.DEVNULL) -> subprocess.Popen:
    """``python -m aerotwin.<module> FLAGS`` as a client of the router at ``endpoint`` (skips the test where the
    service is not in this tree)."""
    from conftest import bus_argv

    if not (REPO / "services" / module / "__main__.py").exists():
        pytest.skip(f"the {module} service is not in this tree")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", f"aerotwin.{module}", *flags, *bus_argv(endpoint),
                             "--log-level", log_level], cwd=REPO, env=env, stdout=stdout, stderr=subprocess.STDOUT)


def stop_service(proc: subprocess.Popen, grace: float = 10.0) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
