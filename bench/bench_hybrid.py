"""Benchmark of the hybrid predictor HYBRID-KDEF-GA: one 150-step rollout beside physics and KDEF-GA.

Data: seeded forward box pushes simulated by the MuJoCo world (``--engine``;
the reality the hybrid is meant for: its engine stays PyBullet).  The three
predictors are fitted on the same training pushes with the `quick` profile's
settings (kernel: m_max 50, population 16, generations 10, learned bandwidths
within ``--budget`` s; physics: the `quick` grid on 4 tuning pushes), then
each rolls out the same held-out push (150 steps) ``--repeat`` times; the
median wall and CPU time of one rollout are printed with the ratios (of CPU
time: the machine may be shared) to ``physics`` and to ``KDEF-GA`` measured in
the same run, and each predictor's E_av^norm on
the held-out pushes.  ``HYBRID-KDEF-GA mode`` is the hybrid with the
optimiser's mode instead of the kernel-weighted mean residual.

Run on one core: ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_hybrid.py
[--pushes 24] [--test 4] [--repeat 5] [--engine mujoco]``.
"""

from __future__ import annotations

import argparse
import copy
import time
from statistics import median
from typing import Any

import numpy as np

from pushpredict_core.metrics import push_errors, step_errors
from pushpredict_core.predictors.base import make_predictor
from rig_sim.dataset import simulate_pushes

QUICK = {"m_max": 50, "population": 16, "generations": 10}
PHYSICS = {"grid": "quick", "tune_episodes": 4}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pushes", type=int, default=24, help="pushes simulated (default 24)")
    ap.add_argument("--test", type=int, default=4, help="of them held out (default 4)")
    ap.add_argument("--repeat", type=int, default=5, help="timed rollouts per predictor (default 5)")
    ap.add_argument("--engine", default="mujoco", help="world engine of the data (default mujoco)")
    ap.add_argument("--budget", type=float, default=30.0, help="bandwidth selection budget, s (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not (2 <= args.test + 1 <= args.pushes and args.repeat >= 1):
        raise SystemExit("bench_hybrid: need 1 <= --test < --pushes and --repeat >= 1")
    t0 = time.perf_counter()
    eps = simulate_pushes("box", "forward", args.pushes, args.seed, engine=args.engine)
    print(f"data: {args.pushes} box pushes, {args.engine} world, seed {args.seed} ({time.perf_counter() - t0:.0f} s)")
    train, test = eps[: -args.test], eps[-args.test:]
    kernel = {**QUICK, "selection_budget": args.budget}
    models: dict[str, Any] = {}
    specs = {
        "physics": ("physics", PHYSICS),
        "KDEF-GA": ("KDEF-GA", {"param": "quat", **kernel}),
        "HYBRID-KDEF-GA": ("HYBRID-KDEF-GA", {"param": "quat", **kernel, **PHYSICS}),
    }
    for label, (name, settings) in specs.items():
        t = time.perf_counter()
        models[label] = make_predictor(name, **settings).fit(train)
        print(f"fit {label}: {time.perf_counter() - t:.1f} s")
    mode = copy.copy(models["HYBRID-KDEF-GA"])
    mode.estimator = "mode"
    models["HYBRID-KDEF-GA mode"] = mode
    ep = test[0]
    times: dict[str, float] = {}
    cpu: dict[str, float] = {}
    for label, m in models.items():
        ts, cs = [], []
        for r in range(args.repeat):
            t, c = time.perf_counter(), time.process_time()
            m.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0], rng=r)
            ts.append(time.perf_counter() - t)
            cs.append(time.process_time() - c)
        times[label], cpu[label] = median(ts), median(cs)
    pts = ep.shape.sample_points(100, rng=np.random.default_rng(0))
    print(f"\none {ep.n_steps}-step rollout, median of {args.repeat} (wall and CPU s; ratios of CPU time), "
          f"and E_av^norm on {len(test)} held-out pushes")
    print(f"{'predictor':24s} {'wall s':>8s} {'CPU s':>8s} {'/ physics':>10s} {'/ KDEF-GA':>10s} {'E_av^norm':>10s}")
    for label, m in models.items():
        errs = []
        for e in test:
            p, q, _c = m.rollout(e.finger_pos, e.finger_quat, e.object_pos[0], e.object_quat[0], rng=0)
            et, rt = step_errors(e.truth_pos, e.truth_quat, p[0], q[0], pts)
            errs.append(push_errors(et, rt).e_av_norm)
        print(f"{label:24s} {times[label]:8.3f} {cpu[label]:8.3f} {cpu[label] / cpu['physics']:10.2f} "
              f"{cpu[label] / cpu['KDEF-GA']:10.2f} {np.mean(errs):10.3f}")


if __name__ == "__main__":
    main()
