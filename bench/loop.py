"""The closed training loop at the sim's speed: the real services over the bus against the same trainer
on in-process envs, measured in one run, for N = 1, 2, 4 (8 with --max-sims 8) sims.

Bus arm (exactly what a user runs, each a separate process): a zenoh router (``aerotwin router``), N
``aerotwin sim --run lockstep --altitude-lock`` in fleets loop-N-0..N-1 (city seed i), M
``aerotwin processor --fleet '*' --training --store ''`` (``--shard i/M`` when M > 1), and
``aerotwin trainer --fleets ...`` learning from step ``--learning-starts``. Its environment steps/s
come from the trainer's own ``trainer/metrics`` messages (``global_step`` over time), the processors'
``queue_depth`` from their heartbeats.

Peer (same run, same settings, learning on): the same trainer code, ``aerotwin trainer --envs N``'s
``train_inprocess`` with the same DQN flags on N in-process ``aerotwin/DroneLidar-v0`` envs (city
seeds 0..N-1, the paper LiDAR, altitude lock, 150-step episodes as the processor's
``--episode-steps 150``), in a child process; its steps/s from the run's own ticks.

Both arms warm up until ``--warm`` steps (past ``--learning-starts``, so gradient steps are in the
window), then count steps for ``--window`` seconds. Run it under ``nice`` on a shared machine:

    nice -n 19 .venv/bin/python bench/loop.py [--sims 1,2,4] [--max-sims 8] [--window 40] [--repeats 2] [--processors 1]

``--learner-thread`` runs both arms with the trainer's ``--learner-thread`` (gradient steps on a second thread
while the next steps are collected; ``aerotwin up --train`` runs it so); without it both learn inline.

Each N runs both arms ``--repeats`` times in ABBA order and reports each arm's median run; the CPU time
every process spent per environment step (from /proc) is printed too: unlike steps/s it hardly depends
on what else the machine runs. The processors' queue depth over the window (their 1 Hz heartbeats) is
printed as a series (largest depth per ``--bucket-s``), a least-squares slope per minute and the means
of the window's first and last thirds: a growing backlog shows as a positive slope. The 2-minute run:

    nice -n 19 .venv/bin/python bench/loop.py --sims 2 --window 120 --repeats 1

Last line: one JSON object with real_bus_vs_inprocess_2, bus_steps_per_s_2, inprocess_steps_per_s_2,
processor_queue_depth_max and the per-N figures (bus_steps_per_s_N, inprocess_steps_per_s_N,
real_bus_vs_inprocess_N, processor_queue_depth_max_N, processor_queue_depth_last_N,
processor_queue_depth_series_N, processor_queue_depth_slope_per_min_N, CPU ms per step per process).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable
EPISODE_STEPS = 150  # the in-process env's max_steps default (SCENARIO.max_steps)


def dqn_flags(a) -> list[str]:
    """The trainer flags both arms share."""
    return ["--altitude-lock", "--learning-starts", str(a.learning_starts), "--total-steps", "100000000",
            "--buffer-size", "50000", "--checkpoint-every", "100000000", "--no-progress", "--seed", "0",
            "--no-resume", "--log-level", "WARNING"] + (["--learner-thread"] if a.learner_thread else [])


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def wait_port(endpoint: str, timeout: float) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


class Procs:
    """Child processes with their logs; stopped with SIGTERM, then SIGKILL."""

    def __init__(self, logdir: Path):
        self.logdir, self.procs = logdir, []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.logdir / f"{name}.log", "wb")
        p = subprocess.Popen(argv, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append((name, p, log))
        return p

    def cpu_s(self) -> dict[str, float]:
        """CPU seconds (user + system) each child has used so far, from /proc (Linux)."""
        out, tick = {}, os.sysconf("SC_CLK_TCK")
        for name, p, _ in self.procs:
            try:
                fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
                out[name] = (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                pass
        return out

    def dead(self) -> list[str]:
        return [n for n, p, _ in self.procs if p.poll() is not None]

    def tail(self, name: str, n: int = 20) -> str:
        try:
            return "\n".join((self.logdir / f"{name}.log").read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def stop(self) -> None:
        for _, p, _ in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + 10
        for _, p, log in reversed(self.procs):
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            log.close()


class Watch:
    """The trainer's metrics (global_step over time) and every processor's heartbeat, from the bus."""

    def __init__(self, endpoint: str, fleet0: str):
        import zenoh

        from aerotwin.bus_schema import Health, TrainerMetrics, keys
        from aerotwin.common.bus import zenoh_config

        self.lock, self.marks, self.depths, self.proc_values = threading.Lock(), [], [], {}
        self.trainer_values: dict = {}

        def on_metrics(sample) -> None:
            m = TrainerMetrics.decode(sample.payload.to_bytes())
            with self.lock:
                self.marks.append((time.monotonic(), m.global_step))
                self.trainer_values = dict(m.values)

        def on_health(sample) -> None:
            h = Health.decode(sample.payload.to_bytes())
            with self.lock:
                self.depths.append((time.monotonic(), h.instance, h.queue_depth))
                self.proc_values[h.instance] = (h.received, h.rejected, dict(h.values))

        self.session = zenoh.open(zenoh_config("client", connect=[endpoint], no_multicast_scouting=True))
        self.subs = [self.session.declare_subscriber(keys.trainer_metrics(fleet0), on_metrics),
                     self.session.declare_subscriber(keys.health("processor", "*"), on_health)]

    def step(self) -> int:
        with self.lock:
            return self.marks[-1][1] if self.marks else 0

    def close(self) -> None:
        self.session.close()


def bus_arm(n: int, a, logroot: Path) -> dict:
    ep = free_endpoint()
    logdir = logroot / f"bus-{n}"
    logdir.mkdir(parents=True, exist_ok=True)
    procs = Procs(logdir)
    bus = ["--mode", "client", "--connect", ep, "--no-multicast-scouting"]
    fleets = [f"loop-{n}-{i}" for i in range(n)]
    procs.start("router", [PY, "-m", "aerotwin.common.router", "--listen", ep, "--no-multicast-scouting",
                           "--instance", "bench"])
    if not wait_port(ep, 20):
        procs.stop()
        raise RuntimeError(f"router did not come up:\n{procs.tail('router')}")
    watch = Watch(ep, fleets[0])
    out_dir = tempfile.mkdtemp(prefix="loop-bus-")
    try:
        for i in range(a.processors):
            shard = ["--shard", f"{i}/{a.processors}"] if a.processors > 1 else []
            procs.start(f"processor-{i}", [PY, "-m", "aerotwin.processor", *bus, "--instance", f"p{i}", "--fleet", "*",
                                           "--training", "--store", "", "--episode-steps", str(EPISODE_STEPS),
                                           *shard, "--log-level", "WARNING"])
        for i, f in enumerate(fleets):
            procs.start(f"sim-{i}", [PY, "-m", "aerotwin.sim", *bus, "--instance", f"s{i}", "--fleet", f, "--drone",
                                     "d0", "--run", "lockstep", "--altitude-lock", "--city-seed", str(i),
                                     "--lidar", "paper", "--seed", str(i), "--log-level", "WARNING"])
        procs.start("trainer", [PY, "-m", "aerotwin.trainer", *bus, "--instance", "bench", "--fleets", ",".join(fleets),
                                *dqn_flags(a), "--out", out_dir, "--metrics-period-s", "0.5"])
        rate, t0, t1, s0, s1 = _window(lambda: watch.step(), lambda: watch.marks, a, procs)
        with watch.lock:
            samples = [(t - t0, d) for t, _, d in watch.depths if t0 <= t <= t1]
            depths = [d for _, d in samples]
            last = {}
            for t, inst, d in watch.depths:
                last[inst] = d
            pv = dict(watch.proc_values)
            tv = dict(watch.trainer_values)
        received = sum(v[0] for v in pv.values())
        steps = max(1, s1 - s0)
        cpu = {k.split("-")[0]: 0.0 for k in _window.cpu}
        for k, v in _window.cpu.items():  # CPU ms per environment step, per kind of process
            cpu[k.split("-")[0]] += v * 1e3 / steps
        return {"steps_per_s": rate, "steps": s1 - s0, "seconds": t1 - t0, "cpu_ms_per_step": cpu,
                "queue_depth_max": max(depths) if depths else None, **queue_trend(samples, a.bucket_s),
                "queue_depth_last": sum(last.values()) if last else None,
                "processor_received": received, "processor_rejected": sum(v[1] for v in pv.values()),
                "fleets_served": {k: v[2].get("fleets_served", "") for k, v in pv.items()},
                "trainer_points_held": tv.get("points_held"), "trainer_points_late": tv.get("points_late"),
                "trainer_stalls": tv.get("stalls")}
    finally:
        watch.close()
        procs.stop()


def queue_trend(samples: list[tuple[float, int]], bucket_s: float) -> dict:
    """The processors' ``queue_depth`` over the window: each heartbeat's instantaneous depth (1 Hz per
    processor) at its time since the window opened. ``queue_depth_series``: the largest depth of each
    ``bucket_s`` interval; ``queue_depth_slope_per_min``: the least-squares slope of depth over time
    (a growing backlog has a clearly positive one); ``queue_depth_mean_first_third`` / ``_last_third``."""
    if not samples:
        return {"queue_depth_series": [], "queue_depth_slope_per_min": None, "queue_depth_samples": 0}
    t = np.array([x for x, _ in samples], float)
    d = np.array([y for _, y in samples], float)
    nb = int(np.ceil(max(t.max(), 1e-9) / bucket_s))
    series = [int(d[(t >= i * bucket_s) & (t < (i + 1) * bucket_s)].max(initial=0)) for i in range(nb)]
    slope = float(np.polyfit(t / 60.0, d, 1)[0]) if len(t) >= 3 and np.ptp(t) > 0 else 0.0
    third = max(t.max() / 3.0, 1e-9)
    return {"queue_depth_series": series, "queue_depth_slope_per_min": round(slope, 3), "queue_depth_samples": len(d),
            "queue_depth_mean_first_third": round(float(d[t < third].mean()), 3) if (t < third).any() else None,
            "queue_depth_mean_last_third": round(float(d[t >= 2 * third].mean()), 3) if (t >= 2 * third).any() else None}


def _window(step, marks, a, procs) -> tuple[float, float, float, int, int]:
    """Wait for the warm-up, then count the steps of ``--window`` seconds (from the marks' own times)."""
    deadline = time.monotonic() + a.warm_timeout
    while step() < a.warm:
        if procs is not None and procs.dead():
            name = procs.dead()[0]
            raise RuntimeError(f"{name} died during warm-up:\n{procs.tail(name)}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"warm-up: {step()} of {a.warm} steps after {a.warm_timeout} s"
                               + (f"\ntrainer log:\n{procs.tail('trainer')}" if procs else ""))
        time.sleep(0.2)
    start, cpu0 = marks()[-1], procs.cpu_s() if procs is not None else {}
    time.sleep(a.window)
    end, cpu1 = marks()[-1], procs.cpu_s() if procs is not None else {}
    _window.cpu = {k: cpu1[k] - cpu0[k] for k in cpu1 if k in cpu0}
    if procs is not None and procs.dead():
        name = procs.dead()[0]
        raise RuntimeError(f"{name} died during the window:\n{procs.tail(name)}")
    (t0, s0), (t1, s1) = start, end
    return (s1 - s0) / (t1 - t0), t0, t1, s0, s1


def inprocess_arm(n: int, a, logroot: Path) -> dict:
    logdir = logroot / f"inprocess-{n}"
    logdir.mkdir(parents=True, exist_ok=True)
    argv = [PY, str(Path(__file__).resolve()), "--child-inprocess", str(n), "--warm", str(a.warm), "--window",
            str(a.window), "--learning-starts", str(a.learning_starts), "--warm-timeout", str(a.warm_timeout)]
    if a.learner_thread:
        argv.append("--learner-thread")
    with open(logdir / "trainer.log", "wb") as log:
        p = subprocess.run(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=log, timeout=a.warm_timeout + a.window + 120)
    lines = p.stdout.decode().strip().splitlines()
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"in-process trainer failed ({p.returncode}):\n"
                           + (logdir / "trainer.log").read_text(errors="replace")[-3000:])
    return json.loads(lines[-1])


def child_inprocess(n: int, a) -> None:
    """``aerotwin trainer --envs N`` (train_inprocess, unchanged), timed from its own ticks; exits after the window."""
    import logging

    from aerotwin.trainer import run as run_mod
    from aerotwin.trainer.config import InProcessTrainingConfig
    from aerotwin.trainer.train import train_inprocess

    logging.basicConfig(level=logging.WARNING)
    out = tempfile.mkdtemp(prefix="loop-inproc-")
    cfg = InProcessTrainingConfig.from_args(["--envs", str(n), "--city-seeds", f"0-{n - 1}", "--lidar", "paper",
                                             "--max-steps", str(EPISODE_STEPS), *dqn_flags(a), "--out", out], env={})
    marks: list[tuple[float, int]] = []
    state = {"t_end": None}
    tick = run_mod.TrainingRun.tick

    def timed_tick(self, learner=None):
        tick(self, learner)
        now, g = time.monotonic(), self.learner.global_step
        if g >= a.warm:
            marks.append((now, g))
            if state["t_end"] is None:
                state["t_end"], state["cpu0"] = now + a.window, time.process_time()
            elif now >= state["t_end"]:
                (t0, s0), (t1, s1) = marks[0], marks[-1]
                cpu = (time.process_time() - state["cpu0"]) * 1e3 / max(1, s1 - s0)
                print(json.dumps({"steps_per_s": (s1 - s0) / (t1 - t0), "steps": s1 - s0, "seconds": t1 - t0,
                                  "cpu_ms_per_step": {"inprocess": cpu}}), flush=True)
                os._exit(0)

    run_mod.TrainingRun.tick = timed_tick
    train_inprocess(cfg)
    raise SystemExit("the in-process run ended before its window")


def _median_run(runs: list[dict]) -> dict:
    """The run with the median steps/s (the lower middle one of an even count), its queue maximum over all runs."""
    ranked = sorted(runs, key=lambda r: r["steps_per_s"])
    out = dict(ranked[(len(ranked) - 1) // 2])
    depths = [r.get("queue_depth_max") for r in runs if r.get("queue_depth_max") is not None]
    if depths:
        out["queue_depth_max"] = max(depths)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sims", default="1,2,4", help="the N to measure")
    ap.add_argument("--max-sims", type=int, default=4, help="8: also N = 8")
    ap.add_argument("--processors", type=int, default=1, help="M processors sharing the fleets (--shard i/M)")
    ap.add_argument("--window", type=float, default=40.0, help="seconds counted per arm, after the warm-up")
    ap.add_argument("--warm", type=int, default=400, help="steps before the window (past --learning-starts)")
    ap.add_argument("--learning-starts", type=int, default=200, help="random steps before learning (both arms)")
    ap.add_argument("--warm-timeout", type=float, default=300.0, help="give up on an arm after this warm-up time")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each arm per N, in ABBA order (median)")
    ap.add_argument("--bucket-s", type=float, default=10.0, help="interval of the printed queue-depth series")
    ap.add_argument("--learner-thread", action="store_true",
                    help="both arms with the trainer's --learner-thread (gradient steps on a second thread)")
    ap.add_argument("--logs", default="", help="keep the child logs here (default: a temporary folder)")
    ap.add_argument("--child-inprocess", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child_inprocess:
        child_inprocess(a.child_inprocess, a)
        return 0
    ns = [int(x) for x in a.sims.split(",") if x.strip()]
    if a.max_sims >= 8 and 8 not in ns:
        ns.append(8)
    logroot = Path(a.logs or tempfile.mkdtemp(prefix="loop-logs-"))
    logroot.mkdir(parents=True, exist_ok=True)
    rows, fig = [], {}
    for n in ns:
        # ABBA order over --repeats rounds (in-process, bus, bus, in-process, ...): a load that drifts during the
        # run weighs on both arms alike; each arm's figure is the median of its runs
        ips, buses = [], []
        for r in range(a.repeats):
            for arm in (("ip", "bus") if r % 2 == 0 else ("bus", "ip")):
                if arm == "ip":
                    ips.append(inprocess_arm(n, a, logroot))
                else:
                    buses.append(bus_arm(n, a, logroot))
        ip, bus = _median_run(ips), _median_run(buses)
        ratio = bus["steps_per_s"] / ip["steps_per_s"]
        bus_cpu = sum(bus["cpu_ms_per_step"].values())
        fig[f"cpu_ms_per_step_bus_total_{n}"] = round(bus_cpu, 2)
        fig[f"inprocess_vs_bus_cpu_per_step_{n}"] = round(ip["cpu_ms_per_step"]["inprocess"] / bus_cpu, 3)
        fig[f"bus_steps_per_s_runs_{n}"] = [round(b["steps_per_s"], 1) for b in buses]
        fig[f"inprocess_steps_per_s_runs_{n}"] = [round(i["steps_per_s"], 1) for i in ips]
        rows.append((n, bus, ip, ratio))
        fig.update({f"bus_steps_per_s_{n}": round(bus["steps_per_s"], 2),
                    f"inprocess_steps_per_s_{n}": round(ip["steps_per_s"], 2),
                    f"real_bus_vs_inprocess_{n}": round(ratio, 3),
                    f"processor_queue_depth_max_{n}": bus["queue_depth_max"],
                    f"processor_queue_depth_last_{n}": bus["queue_depth_last"],
                    f"processor_rejected_{n}": bus["processor_rejected"],
                    f"trainer_points_held_{n}": bus["trainer_points_held"],
                    f"trainer_points_late_{n}": bus["trainer_points_late"],
                    f"processor_queue_depth_series_{n}": bus["queue_depth_series"],
                    f"processor_queue_depth_slope_per_min_{n}": bus["queue_depth_slope_per_min"],
                    f"processor_queue_depth_mean_first_third_{n}": bus.get("queue_depth_mean_first_third"),
                    f"processor_queue_depth_mean_last_third_{n}": bus.get("queue_depth_mean_last_third")})
        fig.update({f"cpu_ms_per_step_{k}_{n}": round(v, 2) for k, v in bus["cpu_ms_per_step"].items()})
        fig[f"cpu_ms_per_step_inprocess_{n}"] = round(ip["cpu_ms_per_step"]["inprocess"], 2)
        cpu = ", ".join(f"{k} {v:.1f}" for k, v in bus["cpu_ms_per_step"].items())
        print(f"N={n}: CPU ms per step: bus {cpu}; in-process {ip['cpu_ms_per_step']['inprocess']:.1f}")
        print(f"N={n}: bus {bus['steps_per_s']:.1f} steps/s ({bus['steps']} steps in {bus['seconds']:.0f} s, "
              f"processor queue max {bus['queue_depth_max']}, last {bus['queue_depth_last']}, served "
              f"{bus['fleets_served']}); in-process {ip['steps_per_s']:.1f} steps/s; ratio {ratio:.3f}", flush=True)
        print(f"N={n}: processor queue depth over the {bus['seconds']:.0f} s window ({bus['queue_depth_samples']} heartbeats), "
              f"max per {a.bucket_s:.0f} s: {bus['queue_depth_series']}; slope {bus['queue_depth_slope_per_min']} per min, "
              f"mean first/last third {bus.get('queue_depth_mean_first_third')}/{bus.get('queue_depth_mean_last_third')}",
              flush=True)
    load = os.getloadavg()
    print(f"\ncores {os.cpu_count()}, load {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; window {a.window:.0f} s after "
          f"{a.warm} steps; M = {a.processors} processor(s); logs {logroot}")
    print("| N sims | bus steps/s | in-process steps/s | bus / in-process | processor queue max (last) |")
    print("|---|---|---|---|---|")
    for n, bus, ip, ratio in rows:
        print(f"| {n} | {bus['steps_per_s']:.1f} | {ip['steps_per_s']:.1f} | {ratio:.3f} | "
              f"{bus['queue_depth_max']} ({bus['queue_depth_last']}) |")
    depth_all = [b["queue_depth_max"] for _, b, _, _ in rows if b["queue_depth_max"] is not None]
    out = {"real_bus_vs_inprocess_2": fig.get("real_bus_vs_inprocess_2"),
           "bus_steps_per_s_2": fig.get("bus_steps_per_s_2"), "inprocess_steps_per_s_2": fig.get("inprocess_steps_per_s_2"),
           "processor_queue_depth_max": max(depth_all) if depth_all else None, "processors": a.processors,
           "window_s": a.window, "warm_steps": a.warm, "cores": os.cpu_count(), "load_1min": round(load[0], 2), **fig}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
