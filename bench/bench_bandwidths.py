"""Benchmark the additions beyond the paper: bandwidth selection time, and the contact constraint's cost.

Data: ``--pushes`` (default 700) synthetic sliding-block pushes of 150 steps
(``tests/pushpredict_core/sliding_block.py``) and 16 test pushes.

Prints, measured in one run on this machine:

- the fit time of KDEF-GA quat with learned bandwidths (the selection's default settings:
  at most 80 one-step evaluations on 600 held-out steps, then the rollout stage on 24
  held-out pushes, time limit 120 s), beside the paper variant's fit (rule of thumb) as the
  baseline, and how the search ended;
- one 150-step rollout of 16 pushes with and without the contact constraint (median of
  ``--repeats``), the ratio being the constraint's cost.

Run on one core: ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_bandwidths.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from statistics import median

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "pushpredict_core"))
from sliding_block import sliding_episodes

from pushpredict_core.predictors import make_predictor


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pushes", type=int, default=700)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    train = sliding_episodes(args.pushes, 1, 150)
    test = sliding_episodes(16, 2, 150)
    arrays = (np.stack([e.finger_pos for e in test]), np.stack([e.finger_quat for e in test]),
              np.stack([e.object_pos[0] for e in test]), np.stack([e.object_quat[0] for e in test]))

    t0 = time.perf_counter()
    make_predictor("KDEF-GA", param="quat", bandwidths="rule-of-thumb", contact_constraint=False).fit(train)
    t_paper = time.perf_counter() - t0
    t0 = time.perf_counter()
    learned = make_predictor("KDEF-GA", param="quat").fit(train)
    t_learned = time.perf_counter() - t0
    sel = learned.selection_
    print(f"data: {args.pushes} sliding-block pushes x 150 steps ({args.pushes * 150} steps)")
    print(f"fit, rule-of-thumb bandwidths (baseline): {t_paper:.2f} s")
    print(f"fit, learned bandwidths: {t_learned:.1f} s  (x{t_learned / t_paper:.0f} the baseline; "
          f"selection {sel['seconds']:.1f} s, {sel['evaluations']} one-step evaluations, "
          f"one-step error {sel['objective_start']:.3f} -> {sel['objective_end']:.3f}, alpha {sel['alpha']:g}, "
          f"stopped by the time limit: {sel['stopped_by_budget']})")

    def timed(model: object) -> float:
        times = []
        for r in range(args.repeats):
            t = time.perf_counter()
            model.rollout(*arrays, rng=r)  # type: ignore[attr-defined]
            times.append(time.perf_counter() - t)
        return median(times)

    off = make_predictor("KDEF-GA", param="quat", bandwidth_scales=learned.learned_scales(),
                         contact_constraint=False).fit(train)
    t_off = timed(off)
    t_on = timed(learned)
    print(f"rollout of 16 pushes x 150 steps, no contact constraint (baseline): {t_off:.2f} s "
          f"(median of {args.repeats})")
    print(f"rollout of 16 pushes x 150 steps, contact constraint: {t_on:.2f} s (x{t_on / t_off:.2f} the baseline)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
