"""Shared fixtures: the recorded data folder, and a real zenoh router on a free loopback port."""

from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent  # the checkout (tests import the installed aerotwin package)

ARTIFACTS = Path(os.environ.get("AEROTWIN_ARTIFACTS", REPO / "artifacts"))


def data_root() -> Path:
    return Path(os.environ.get("AEROTWIN_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """``$AEROTWIN_DATA`` (default ``../shared/data``); the test skips where it is absent."""
    root = data_root()
    if not root.is_dir():
        pytest.skip(f"recorded data not found at {root} (set AEROTWIN_DATA)")
    return root


def need_data(*parts: str) -> Path:
    """A file or folder under the data root, or skip the calling test with the reason."""
    p = data_root().joinpath(*parts)
    if not p.exists():
        pytest.skip(f"recorded data {p} not found (set AEROTWIN_DATA)")
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zenoh_router():
    """A zenoh router (Python session in router mode) on tcp/127.0.0.1:<free port>, multicast off.
    Yields its endpoint; connect clients with ``client_session(endpoint)``."""
    from aerotwin.common.bus import zenoh_config
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[endpoint], no_multicast_scouting=True))
    try:
        yield endpoint
    finally:
        router.close()


def client_session(endpoint: str):
    from aerotwin.common.bus import zenoh_config
    import zenoh

    return zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))


def bus_argv(endpoint: str) -> list[str]:
    """The flags that put a service on the test router."""
    return ["--mode", "client", "--connect", endpoint, "--no-multicast-scouting"]


def wait_for(pred, timeout: float = 10.0, period: float = 0.05, what="condition", progress=None):
    """Poll ``pred()`` until truthy; fail the test with ``what`` (a string, or a callable giving one at the failure,
    so it can say how far things got) after ``timeout`` seconds. With ``progress`` (a callable returning a count)
    the deadline is ``timeout`` seconds without progress instead: a slow machine gets the time its rate needs, a
    stalled one fails as soon."""
    end = time.monotonic() + timeout
    last = progress() if progress else None
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(period)
        if progress:
            now = progress()
            if now != last:
                last, end = now, time.monotonic() + timeout
    stalled = " without progress" if progress else ""
    pytest.fail(f"timed out after {timeout}s{stalled} waiting for {what() if callable(what) else what}")


@pytest.fixture
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


def interrupt(proc, grace: float = 30.0, sig=None) -> None:
    """Stop ``aerotwin up`` (or any child) as Ctrl-C would: SIGINT (or ``sig``), then SIGKILL after ``grace`` s."""
    import signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT if sig is None else sig)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()


def stop_output(proc, grace: float = 15.0) -> str:
    """Stop a service child (SIGTERM, then SIGKILL after ``grace`` seconds) and return what it printed."""
    import subprocess

    proc.terminate()
    try:
        return proc.communicate(timeout=grace)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[0]


@pytest.fixture
def proc_guard():
    """Service processes a test started (append them): SIGTERM at the end, SIGKILL after 10 s."""
    import signal

    procs: list = []
    yield procs
    for p in procs:
        interrupt(p, 10.0, signal.SIGTERM)


def assert_same_weights(a, b) -> None:
    """Two DQNs bit-identical: online and target weights, and the optimiser's first moments."""
    import torch

    for net in ("q", "q_target"):
        for x, y in zip(getattr(a, net).state_dict().values(), getattr(b, net).state_dict().values()):
            assert torch.equal(x, y), net
    sa, sb = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k]["exp_avg"], sb[k]["exp_avg"]) for k in sa)


def sweep_collides(sim, x, d, c_step: float, radius: float) -> bool:
    """Ground truth: the drone's own sphere at samples along one move (as ``Drone.step`` takes them); leaving
    the area's bounds counts as a collision."""
    import numpy as np

    n = max(1, int(np.ceil(c_step / (0.5 * radius))))
    path = np.asarray(x, float) + np.outer(np.arange(1, n + 1) / n, np.asarray(d, float) * c_step)
    b = sim.drone.bounds
    if ((path < b[:3] + radius) | (path > b[3:] - radius)).any():
        return True
    return any(sim.scene.sphere_hits(p, radius) for p in path)


# ---------------------------------------------------------------- lanes
# `make test-fast` runs the pure-code tests (`-m "not process and not browser"`); `make test` runs everything. A
# test is in the `process` lane when its body, or a fixture it uses, starts a process or opens a zenoh session or
# router, and in the `browser` lane when it drives chromium. Read from the source, so a new test needs no marker;
# an explicit `pytest.mark.process` / `pytest.mark.browser` adds one where the source does not show it.
_PROCESS_WORDS = ("subprocess", "Popen", "proc_guard", "sys.executable", "zenoh_router", "client_session",
                  "zenoh.open", "run_cli", "spawn", "start_service")
_BROWSER_WORDS = ("playwright", "chromium", "viewer_page", "tiles_page")


def _source_words(fn) -> str:
    import inspect

    try:
        return inspect.getsource(fn)
    except (OSError, TypeError):
        return ""


def pytest_collection_modifyitems(config, items):
    cache: dict = {}
    for item in items:
        fn = getattr(item, "function", None)
        texts = [_source_words(fn)] if fn is not None else []
        info = getattr(item, "_fixtureinfo", None)
        for defs in (info.name2fixturedefs.values() if info is not None else ()):
            for d in defs:
                if d.func not in cache:
                    cache[d.func] = _source_words(d.func) + " " + d.argname
                texts.append(cache[d.func])
        text = " ".join(texts)
        if any(w in text for w in _PROCESS_WORDS):
            item.add_marker(pytest.mark.process)
        if any(w in text for w in _BROWSER_WORDS):
            item.add_marker(pytest.mark.browser)
