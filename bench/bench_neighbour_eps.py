"""Benchmark the approximate neighbour search of the kernel predictors (``neighbour_eps``, issue 16).

A model of the rig's own data (tracker noise, 400 pushes) is where the k-d tree is slow: its rows
span every dimension of the 21-D global factor, so an exact query visits most of the tree
(docs/results.md, "On a model of the rig's own data"). ``neighbour_eps`` > 0 lets scipy's
``cKDTree.query`` stop once the k-th answer is within ``1 + eps`` of the true k-th distance.

For each ``eps`` the script measures, on the same fitted model, one process:
- the open-loop rollouts of the test pushes, all in one batched call (the planner's use), CPU s;
- one rollout alone, CPU s (median of ``--repeat``);
- E_av^norm on the test pushes, scored on the exact poses, and the change against ``eps = 0``
  (the issue's bound for an approximate search: within 1 %);
- the ratio of each time to ``eps = 0`` (the baseline, exact search, measured in the same run).

Data (made once; the model is the one the planning benchmark uses, docs/planning.md):
    pushpredict simulate --object box --pushes 400 --seed 11 --out out/plan/box-train.mcap
    pushpredict train --predictor KDEF-GA --param quat --data out/plan/box-train.mcap \\
        --out out/plan/box-KDEF-GA.npz
    pushpredict simulate --object box --pushes 20 --seed 12 --out out/plan/box-test.mcap
Run (one core):
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_neighbour_eps.py \\
        --model out/plan/box-KDEF-GA.npz --data out/plan/box-test.mcap [--eps 0 0.5 1 2 4]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np

from pushpredict.evaluation import push_scores, rollout_episodes
from pushpredict_core.metrics import summarise
from pushpredict_core.modelfile import load_model
from pushpredict_core.predictors.kdef import MAX_NEIGHBOUR_EPS
from pushpredict_data.bags import read_episodes


def _cpu(fn: Any) -> tuple[float, Any]:
    c0 = time.process_time()
    out = fn()
    return time.process_time() - c0, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="a fitted kernel model (.npz)")
    ap.add_argument("--data", type=Path, required=True, help="test pushes with exact poses (bag)")
    ap.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0, 4.0])
    ap.add_argument("--repeat", type=int, default=3, help="runs of the single rollout (median)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for e in args.eps:
        if not 0.0 <= e <= MAX_NEIGHBOUR_EPS:
            print(f"bench_neighbour_eps: --eps {e:g} outside [0, {MAX_NEIGHBOUR_EPS:g}]", file=sys.stderr)
            return 2
    if not (1 <= args.repeat <= 100):
        print(f"bench_neighbour_eps: --repeat {args.repeat} outside [1, 100]", file=sys.stderr)
        return 2
    eps_list = sorted(set(args.eps) | {0.0})
    model: Any
    model, _meta = load_model(args.model)
    if not hasattr(model, "neighbour_eps"):
        print(f"bench_neighbour_eps: {args.model} is a {model.name} model, not a kernel model", file=sys.stderr)
        return 2
    test = read_episodes(args.data)
    truth = "exact" if all(e.has_exact for e in test) else "observed"
    print(f"model {args.model} ({model.name} {getattr(model, 'param', '')}, engine {model.engine}); "
          f"{len(test)} test pushes of {args.data}, scored on {truth} poses; one process")
    model.rollout(test[0].finger_pos[None, :3], test[0].finger_quat[None, :3],
                  test[0].object_pos[None, 0], test[0].object_quat[None, 0], rng=0)  # compile / warm up
    rows = []
    for eps in eps_list:
        model.neighbour_eps = eps
        t_all, preds = _cpu(lambda: rollout_episodes(model, test, args.seed))
        s = summarise(push_scores(test, preds, truth=truth))
        one = []
        for _ in range(args.repeat):
            e0 = test[0]
            t1, _ = _cpu(lambda e0=e0: model.rollout(e0.finger_pos[None], e0.finger_quat[None],
                                                     e0.object_pos[None, 0], e0.object_quat[None, 0], rng=0))
            one.append(t1)
        rows.append((eps, t_all, median(one), s.E_av_norm, s.E_av_norm_se, preds))
        print(f"eps {eps:g}: {len(test)} rollouts batched {t_all:.2f} s CPU, one rollout {median(one):.3f} s CPU, "
              f"E_av^norm {s.E_av_norm:.4f} ± {s.E_av_norm_se:.4f}", flush=True)
    base = rows[0]
    print()
    print(f"| neighbour_eps | {len(test)} rollouts batched, CPU s | ratio to exact | one rollout, CPU s | "
          "ratio to exact | E_av^norm | change against exact | largest position difference, mm |")
    print("|---|---|---|---|---|---|---|---|")
    for eps, t_all, t1, ev, se, preds in rows:
        dp = max(float(np.max(np.abs(p[0] - b[0]))) for p, b in zip(preds, base[5], strict=True))
        print(f"| {eps:g}{' (exact)' if eps == 0 else ''} | {t_all:.2f} | {base[1] / t_all:.2f}x | {t1:.3f} | "
              f"{base[2] / t1:.2f}x | {ev:.4f} ± {se:.4f} | {100 * (ev - base[3]) / base[3]:+.1f} % | {1e3 * dp:.1f} |")
    print("bound (issue 16): an approximate search keeps E_av^norm within 1 % of the exact one")
    return 0


if __name__ == "__main__":
    sys.exit(main())
