"""What a resumable checkpoint costs the trainer: peak RSS and seconds of ``checkpoint.save_state`` on a full
replay buffer (the ``aerotwin up --train`` size by default: 150,000 transitions of the explorer observation), against
the named peer ``torch.save`` of the same state with the buffer as numpy copies (how the state was saved before:
each array copied, then pickled into a bytes copy of its own).

Each way runs in its own process (a fresh peak each), fills and commits the buffer, then saves ``--saves`` times to
a temporary folder beside ``--dir``; it reports its RSS before the first save, its peak (``ru_maxrss``) and the
seconds per save. The issue-16 soak (``bench/soak.py``) is the system-level figure; this isolates the save.

    .venv/bin/python bench/checkpoint.py [--buffer-size 150000] [--saves 3] [--dir /tmp]

Last line: one JSON object with ``peak_rss_mb``, ``rss_before_mb``, ``save_s`` for ours and the peer, and
``peak_over_buffer`` (peak RSS ÷ RSS with the buffer resident) of each.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def child(way: str, buffer_size: int, saves: int, folder: str) -> None:
    import numpy as np
    import psutil
    import torch

    from aerotwin.trainer.checkpoint import atomic_torch_save, save_state
    from aerotwin.trainer.dqn import DQNParams
    from aerotwin.trainer.learner import make_learner

    # the explorer observation's shapes (Gall–Peters maps 32×64, 12 state values, 3×64×64 top-down, 5 actions + mask)
    learner = make_learner((32, 64), 12, 5, DQNParams(buffer_size=buffer_size), 0, "cpu", (3, 64, 64), True)
    buf = learner.buffer
    buf.commit()
    rng = np.random.default_rng(0)
    for start in range(0, buf.obs_capacity, 4096):  # every slot written, as a full buffer's are
        n = min(4096, buf.obs_capacity - start)
        buf.maps[start:start + n] = rng.integers(0, 256, (n, *buf.maps.shape[1:]), dtype=np.uint8)
        buf.topdown[start:start + n] = rng.integers(0, 256, (n, *buf.topdown.shape[1:]), dtype=np.uint8)
    buf.obs_written, buf.written = buf.obs_capacity, buf.capacity
    rss_before = psutil.Process().memory_info().rss / 2**20
    times = []
    with tempfile.TemporaryDirectory(dir=folder) as d:
        for _ in range(saves):
            t = time.perf_counter()
            if way == "ours":
                save_state(learner, Path(d) / "state.pt")
            else:  # the peer: the state with the buffer as numpy copies, pickled by torch.save
                sd = learner.state_dict()
                sd["buffer"] = {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in sd["buffer"].items()}
                atomic_torch_save(sd, Path(d) / "state.pt")
                del sd
            times.append(time.perf_counter() - t)
        size = (Path(d) / "state.pt").stat().st_size
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"rss_before_mb": round(rss_before, 1), "peak_rss_mb": round(peak, 1),
                      "save_s": [round(x, 2) for x in times], "file_mb": round(size / 2**20, 1),
                      "buffer_mb": round(len(buf._block) / 2**20, 1), "torch": torch.__version__}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--buffer-size", type=int, default=150_000)
    p.add_argument("--saves", type=int, default=3)
    p.add_argument("--dir", default=tempfile.gettempdir(), help="where the checkpoints are written (a real disk)")
    p.add_argument("--child", choices=("ours", "numpy-copies"), help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        child(a.child, a.buffer_size, a.saves, a.dir)
        return
    out = {"buffer_size": a.buffer_size, "saves": a.saves}
    for way in ("ours", "numpy-copies"):
        r = subprocess.run([sys.executable, __file__, "--child", way, "--buffer-size", str(a.buffer_size),
                            "--saves", str(a.saves), "--dir", a.dir], capture_output=True, text=True, cwd=REPO)
        if r.returncode != 0:
            raise SystemExit(f"{way}: exit {r.returncode}\n{r.stderr[-2000:]}")
        fig = json.loads(r.stdout.strip().splitlines()[-1])
        fig["peak_over_buffer"] = round(fig["peak_rss_mb"] / fig["rss_before_mb"], 2)
        out[way] = fig
        print(f"{way:13s} buffer {fig['buffer_mb']:.0f} MB, RSS {fig['rss_before_mb']:.0f} MB before, peak "
              f"{fig['peak_rss_mb']:.0f} MB ({fig['peak_over_buffer']}x), saves {fig['save_s']} s", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
