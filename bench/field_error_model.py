"""The georeferencing error model (paper Section 5): first-order propagation against its peer, Monte
Carlo through the sim's noise model and the processor's scan placement, in one run — accuracy (worst
relative σ error over ranges 1–50 m, three platforms) and cost per point.

    .venv/bin/python bench/field_error_model.py [--draws 20000]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from aerotwin.core.error_model import Sigmas, monte_carlo, paper_eqs, propagate  # noqa: E402

CASES = [  # profile, θ deg, φ deg, attitude deg, mount deg
    ("consumer-gps", 30.0, 0.0, (0, 0, 0), (0, 0, 0)),
    ("rtk", 75.0, 0.0, (3, -4, 120), (90, 0, 0)),
    ("sbas", -140.0, 10.0, (0, 5, -30), (0, 0, 0)),
]
RANGES = (1.0, 2.0, 5.0, 10.0, 20.0, 35.0, 50.0)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--draws", type=int, default=20000)
    args = ap.parse_args()
    rng = np.random.default_rng(11)
    out = {}
    t_prop = t_mc = 0.0
    n_eval = 0
    for prof, th, ph, att, mnt in CASES:
        sig = Sigmas.from_profile(prof)
        geo = dict(attitude=np.radians(att), mount_rpy=np.radians(mnt))
        worst = worst_paper = 0.0
        for d in RANGES:
            t0 = time.perf_counter()
            pr = propagate(sig, d, np.radians(th), np.radians(ph), **geo)
            t_prop += time.perf_counter() - t0
            t0 = time.perf_counter()
            mc = monte_carlo(prof, d, np.radians(th), np.radians(ph), n=args.draws, rng=rng, **geo)
            t_mc += time.perf_counter() - t0
            n_eval += 1
            worst = max(worst, float(np.max(np.abs(pr - mc) / mc)))
            if ph == 0.0 and mnt == (0, 0, 0):  # the paper's geometry (horizontal scan plane)
                pe = paper_eqs(sig, d, np.radians(th), np.radians(att))
                worst_paper = max(worst_paper, float(np.max(np.abs(pe - mc) / mc)))
        out[prof] = {"worst_rel_err_propagation": worst, "worst_rel_err_paper_eqs": worst_paper or None}
        print(f"{prof:13s} θ={th:6.1f}° φ={ph:4.1f}°: propagation within {worst * 100:.1f} % of Monte Carlo"
              + (f"; paper Eqs. 13–17 within {worst_paper * 100:.0f} %" if worst_paper else ""))
    print(f"cost per point: propagation {t_prop / n_eval * 1e6:.0f} µs, Monte Carlo ({args.draws} draws) "
          f"{t_mc / n_eval * 1e3:.0f} ms")
    print(json.dumps({"cases": out, "draws": args.draws, "us_per_point_propagation": t_prop / n_eval * 1e6,
                      "ms_per_point_monte_carlo": t_mc / n_eval * 1e3, "speedup_over_monte_carlo": t_mc / t_prop}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
