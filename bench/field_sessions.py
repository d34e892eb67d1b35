"""One map from separate sessions (the paper's Figure 14) on the real Intel Research Lab log: the
log's two halves go through the processor's pipeline as two drones of one fleet (same geographic
zero, no operator input), against the peer: the same log as one continuous session. Prints map
sizes, how well session B's own map agrees with A's where they overlap, how the two-session map
compares with the continuous one, and writes the figure (points coloured by session) to
artifacts/field_sessions.png.

    .venv/bin/python bench/field_sessions.py [--scans 1200]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from aerotwin.bus_schema import Scan, Telemetry, keys  # noqa: E402
from _align import overlap_agreement, surface_distances  # noqa: E402
from aerotwin.field.importers import read_clf, write_track  # noqa: E402
from aerotwin.field.mcap_io import read_recording, recording_span  # noqa: E402

DATA = REPO.parent / "shared" / "data" / "b_2d_laser_scans" / "intel.clf.bz2"


def pipeline():
    from aerotwin.processor.config import ProcessorConfig
    from aerotwin.processor.pipeline import Pipeline

    cfg = ProcessorConfig.from_args(["--store", "", "--sigma-xy", "0.005", "--sigma-z", "0.005", "--sigma-v", "5",
                                     "--accel-q", "100"], env={})
    return Pipeline(cfg.exploration(), cfg.kalman(), training=False, store_dir=None)


REJECTED: dict[str, int] = {}


def feed(pipe, rec, fleet, drone, from_s=None, to_s=None) -> int:
    """Messages through the pipeline as the processor node does: bad input is counted, not fatal."""
    from aerotwin.processor.pipeline import BadInput

    n = 0
    for key, _, payload in read_recording(rec, from_s, to_s):
        _, _, topic = keys.parse_drone_key(key)
        try:
            if topic == "telemetry":
                pipe.on_telemetry(fleet, drone, Telemetry.decode(payload))
            else:
                pipe.on_scan(fleet, drone, Scan.decode(payload))
                n += 1
        except BadInput as e:
            REJECTED[f"{fleet}/{e.kind}"] = REJECTED.get(f"{fleet}/{e.kind}", 0) + 1
    return n


def cloud(pipe, fleet):
    chunks = list(pipe.cloud(fleet))
    pts = np.concatenate([c.points for c in chunks])
    names = chunks[0].drone_names
    who = np.array([names[str(i)] for i in np.concatenate([c.drone_ids for c in chunks])])
    return pts, who


def aligned_sessions(tr, rec_path):
    """Session A aligned on its own; session B aligned onto A's map (what a second flight does)."""
    from _align import align_sessions
    from aerotwin.field.importers import split_track, write_tracks

    parts, reps = align_sessions(split_track(tr, tr.t[0] + (tr.t[-1] - tr.t[0]) / 2), carry_correction=True)
    write_tracks(parts, rec_path, "intel", "robot", "clf:intel aligned")
    return reps


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=1200)
    ap.add_argument("--align", action="store_true", help="align each session (B onto A's map) before replay")
    args = ap.parse_args()
    tr = read_clf(DATA, count=args.scans)
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "intel.mcap"
        if args.align:
            aligned_sessions(tr, rec)
        else:
            write_track(tr, rec, "intel", "robot", "clf:intel")
        first, last, _ = recording_span(rec)
        mid = (last - first) * 1e-9 / 2
        pipe = pipeline()
        t0 = time.perf_counter()
        n_a = feed(pipe, rec, "two", "a", to_s=mid)
        n_b = feed(pipe, rec, "two", "b", from_s=mid)
        t_two = time.perf_counter() - t0
        feed(pipe, rec, "b_alone", "b", from_s=mid)
        t0 = time.perf_counter()
        feed(pipe, rec, "one", "robot")
        t_one = time.perf_counter() - t0
    two, who = cloud(pipe, "two")
    b_alone, _ = cloud(pipe, "b_alone")
    one, _ = cloud(pipe, "one")
    a = two[who == "a"]
    agree = overlap_agreement(a, b_alone)
    # two-session map against the continuous one: surface distance both ways
    d12 = surface_distances(one, two)
    d21 = surface_distances(two, one)
    print(f"Intel log, {args.scans} scans: session A {n_a} scans, session B {n_b} scans (split at {mid:.0f} s)")
    print(f"  map points: A {len(a)}, B added {int((who == 'b').sum())} (B alone would have {len(b_alone)}), "
          f"two-session map {len(two)}, continuous session (peer) {len(one)}")
    print(f"  overlap: {agree['overlap_fraction'] * 100:.0f}% of B's own map lies within 1 m of A's; there it is "
          f"{agree['median_m'] * 100:.1f} cm (median, p90 {agree['p90_m'] * 100:.1f} cm) from A's surfaces")
    print(f"  two-session map vs continuous: median surface distance {np.nanmedian(d12) * 100:.2f} / "
          f"{np.nanmedian(d21) * 100:.2f} cm")
    out = REPO / "artifacts" / ("field_sessions_aligned.png" if args.align else "field_sessions.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(12, 5.5))
    ax[0].scatter(a[:, 0], a[:, 1], s=0.3, c="C0", label=f"session A ({len(a)} points)")
    bb = two[who == "b"]
    ax[0].scatter(bb[:, 0], bb[:, 1], s=0.3, c="C3", label=f"session B, new points ({len(bb)})")
    ax[0].set(title="one map from two sessions (same geographic zero)", xlabel="east (m)", ylabel="north (m)")
    ax[0].axis("equal")
    ax[0].legend(markerscale=20, loc="best", fontsize=8)
    ax[1].scatter(a[:, 0], a[:, 1], s=0.3, c="C0", label="A")
    ax[1].scatter(b_alone[:, 0], b_alone[:, 1], s=0.3, c="C1", alpha=0.5, label="B's own map")
    ax[1].set(title=f"overlap agrees: median {agree['median_m'] * 100:.1f} cm", xlabel="east (m)")
    ax[1].axis("equal")
    ax[1].legend(markerscale=20, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"  figure: {out}; rejected by the processor: {REJECTED or 'none'}")
    print(json.dumps({"scans": args.scans, "aligned": bool(args.align), "points_a": len(a), "points_b_added": int((who == "b").sum()),
                      "points_b_alone": len(b_alone), "points_two_sessions": len(two), "points_continuous": len(one),
                      "overlap_fraction": agree["overlap_fraction"], "overlap_median_m": agree["median_m"],
                      "overlap_p90_m": agree["p90_m"], "two_vs_continuous_median_m": float(np.nanmedian(d12)),
                      "scans_per_s_two_sessions": (n_a + n_b) / t_two, "scans_per_s_continuous": (n_a + n_b) / t_one,
                      "rejected": sum(REJECTED.values())}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
