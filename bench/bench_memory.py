"""Benchmark the neighbour memory of the fast engine (``pushpredict_core.kde.NeighbourMemory``).

On a kernel model trained on rig pushes (rows with tracker-like noise span all input dimensions,
so the global factor is searched with the plain k-d tree, where the memory applies), measured in
one run, one process, with and without the memory: one 150-step rollout, ``--rollouts`` test
pushes rolled out in one batch, and one plan of 64 candidate pushes
(:func:`pushpredict_core.planner.plan_push`, 2 iterations, the planning benchmark's settings,
from the rig's nominal pose).  Prints CPU seconds (medians over ``--repeat``), the ratio of
"without" to "with", the share of queries answered from memory, and the largest difference of
the predictions (the memory is exact: 0 expected).

Run on one core: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_memory.py --model
out/plan/box-KDEF-GA.npz --data out/plan/box-test.mcap [--rollouts 20] [--repeat 3]``
(the model: ``pushpredict simulate --object box --pushes 400 --seed 11 --out out/plan/box-train.mcap``,
then ``pushpredict train --predictor KDEF-GA --param quat --data out/plan/box-train.mcap --out
out/plan/box-KDEF-GA.npz``; test pushes: ``pushpredict simulate --object box --pushes 20 --seed 12``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pushpredict_core import kde  # noqa: E402
from pushpredict_core.modelfile import load_model  # noqa: E402
from pushpredict_core.planner import Goal, PlannerSettings, plan_push  # noqa: E402
from pushpredict_data.bags import read_episodes  # noqa: E402


def _cpu(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(repeat):
        c0 = time.process_time()
        out = fn()
        times.append(time.process_time() - c0)
    return median(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, required=True, help="test pushes (a bag of the model's object)")
    ap.add_argument("--rollouts", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if not (1 <= args.rollouts <= 1000 and 1 <= args.repeat <= 100):
        print("bench_memory: --rollouts in [1, 1000], --repeat in [1, 100]", file=sys.stderr)
        return 2
    model: Any
    model, _meta = load_model(args.model)
    if not hasattr(model, "engine"):
        print(f"bench_memory: {args.model} is a {model.name} model, not a kernel model", file=sys.stderr)
        return 2
    model.engine = "fast"
    test = [e for e in read_episodes(args.data) if e.object_id == model.object_id_][: args.rollouts]
    if not test:
        print(f"bench_memory: {args.data} has no pushes of {model.object_id_}", file=sys.stderr)
        return 2
    n_steps = test[0].n_steps
    test = [e for e in test if e.n_steps == n_steps]
    fp = np.stack([e.finger_pos for e in test])
    fq = np.stack([e.finger_quat for e in test])
    op = np.stack([e.object_pos[0] for e in test])
    oq = np.stack([e.object_quat[0] for e in test])
    from rig_sim.objects import resting_height
    from rig_sim.world import load_world

    x0, y0 = load_world().protocol.object_xy
    p0 = np.array([x0, y0, resting_height(model.shape_)])
    q0 = np.array([0.0, 0.0, np.sin(0.1), np.cos(0.1)])
    goal = Goal(x=x0 + 0.10, y=y0 + 0.03, yaw=0.5, tol_pos=0.02, tol_yaw=np.radians(10.0))
    st = PlannerSettings(candidates=64, iterations=2, cone_deg=100.0, axis_deg=0.0, axis_in_object=True, seed=0)
    print(f"model {args.model} ({model.name} {model.param}, {model.factors_[0].X_.shape[0]} rows); "
          f"{len(test)} test pushes of {n_steps} steps; fast engine; one process, CPU seconds")
    model.rollout(fp[:1, :3], fq[:1, :3], op[:1], oq[:1], rng=0)  # compile / warm up
    tasks: dict[str, Callable[[], Any]] = {
        "one rollout": lambda: model.rollout(fp[:1], fq[:1], op[:1], oq[:1], rng=0),
        f"{len(test)} rollouts batched": lambda: model.rollout(fp, fq, op, oq, rng=0),
        "plan of 64 candidates": lambda: plan_push(model, model.shape_, p0, q0, goal,
                                                    finger_radius=model.finger_radius, settings=st, rng=0),
    }
    memories: list[kde.NeighbourMemory] = []
    scope = model.rollout_scope

    @contextmanager
    def counting() -> Iterator[Any]:
        with scope() as mem:
            if isinstance(mem, kde.NeighbourMemory):
                memories.append(mem)
            yield mem

    print("| task | with memory | without | ratio | answered from memory | largest difference |")
    print("|---|---|---|---|---|---|")
    for label, fn in tasks.items():
        memories.clear()
        model.rollout_scope = counting
        t_with, out_with = _cpu(fn, args.repeat)
        reused = sum(m.reused for m in memories)
        asked = sum(m.asked for m in memories)
        model.rollout_scope = nullcontext
        t_without, out_without = _cpu(fn, args.repeat)
        del model.rollout_scope
        if isinstance(out_with, tuple):
            diff = max(float(np.max(np.abs(a - b))) for a, b in zip(out_with, out_without, strict=True))
        else:
            diff = max(float(np.max(np.abs(out_with.predicted_pos - out_without.predicted_pos))),
                       abs(out_with.cost - out_without.cost))
        share = reused / max(reused + asked, 1)
        print(f"| {label} | {t_with:.3f} s | {t_without:.3f} s | {t_without / t_with:.2f}x | "
              f"{100 * share:.0f} % | {diff:.3g} |", flush=True)
    print("targets: issue 16, one rollout <= 0.1 s; issue 17, a plan of 64 candidates <= 5 s on one core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
