"""Push planning on the simulated rig (issue 17): random goals, closed loop over pushes, per planner model.

    .venv/bin/python scripts/planning_bench.py --model out/accuracy/models/default-LBC.npz \\
        --train out/accuracy/default-train.mcap [--goals 30] [--budget 8] [--candidates 64] [--out out/planning]

For each goal the box starts at the rig's nominal pose (yaw drawn in +-45 deg), the goal lies
5-20 cm away in a random direction in front of the object's pushed face (a cone of +-60 deg
around its body +x axis) with a yaw change of up to 60 deg (the goal's yaw counts only for
the yaw tolerance).  Each planner model plans pushes along body +x (+-50 deg, the directions
the rig's training pushes cover); every chosen push is executed by PyBullet with the world's
true box physics (the reality), the pose after it observed exactly.  Rows: the learned model
(``--model``), ``physics`` (tuned on ``--train``), and ``random`` (a random push of the same
family, the floor).  Prints success within 2 cm / 10 deg, mean pushes, mean final error and the
median planning time per push; writes ``<out>/planning.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pushpredict_core.modelfile import load_model  # noqa: E402
from pushpredict_core.planner import Goal, PlannedPush, PlannerSettings, pose_error, push_to_goal  # noqa: E402
from pushpredict_core.predictors.base import make_predictor  # noqa: E402
from pushpredict_data.bags import read_all  # noqa: E402
from pushpredict_data.plugins import load_plugins  # noqa: E402


class RandomPlanner:
    """The floor: a rollout that predicts a random final pose, so the 'best' candidate is random."""

    name = "random"

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def rollout(self, fp, fq, op, oq, *, rng=None):  # type: ignore[no-untyped-def]
        n, t1, _ = fp.shape
        pos = np.repeat(op[:, None, :], t1, axis=1).copy()
        pos[:, -1, :2] += self.rng.normal(0, 1.0, (n, 2))
        return pos, np.repeat(oq[:, None, :], t1, axis=1).copy(), np.ones((n, t1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--train", required=True, help="training bag for the physics baseline's tuning")
    ap.add_argument("--goals", type=int, default=30)
    ap.add_argument("--budget", type=int, default=8)
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="rows to run: learned physics random")
    ap.add_argument("--out", default="out/planning")
    args = ap.parse_args()
    if not (1 <= args.goals <= 1000 and 1 <= args.budget <= 100 and 4 <= args.candidates <= 4096):
        print("planning_bench: --goals in [1, 1000], --budget in [1, 100], --candidates in [4, 4096]", file=sys.stderr)
        return 2
    load_plugins()
    from rig_sim.replay import replay
    from rig_sim.world import load_world

    world = load_world()
    box = world.object("box")
    model, _meta = load_model(args.model)
    shape = model.shape_
    radius = float(model.finger_radius)
    rows: dict[str, Any] = {"learned": model}
    if not args.only or "physics" in args.only:
        rows["physics"] = make_predictor("physics").fit(read_all([Path(args.train)]))
    rows["random"] = RandomPlanner(args.seed)
    if args.only:
        rows = {k: v for k, v in rows.items() if k in args.only}
    settings = PlannerSettings(candidates=args.candidates, iterations=2, cone_deg=100.0, axis_deg=0.0,
                               axis_in_object=True, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    z0 = 0.5 * float(shape.size[2]) if hasattr(shape, "size") else 0.075
    goals = []
    for _ in range(args.goals):
        yaw0 = rng.uniform(-np.pi / 4, np.pi / 4)
        d, a = rng.uniform(0.05, 0.20), yaw0 + rng.uniform(-np.pi / 3, np.pi / 3)
        x0, y0 = world.protocol.object_xy
        yaw = yaw0 + rng.uniform(-np.pi / 3, np.pi / 3)
        goals.append((yaw0, Goal(x=x0 + d * np.cos(a), y=y0 + d * np.sin(a), yaw=yaw, tol_pos=0.02,
                                 tol_yaw=np.radians(10.0))))
    results: dict[str, Any] = {}
    for name, predictor in rows.items():
        per = []
        for yaw0, goal in tqdm(goals, desc=f"plan {name}", unit="goal"):
            x0, y0 = world.protocol.object_xy
            state = {"p": np.array([x0, y0, z0]), "q": np.array([0.0, 0.0, np.sin(yaw0 / 2), np.cos(yaw0 / 2)])}

            def observe(state: dict[str, np.ndarray] = state) -> tuple[np.ndarray, np.ndarray]:
                return state["p"].copy(), state["q"].copy()

            def execute(plan: PlannedPush, state: dict[str, np.ndarray] = state) -> None:
                pos, quat = replay(shape, plan.finger, state["p"], state["q"], box.physics, world=world, settle=False)
                state["p"], state["q"] = pos[-1], quat[-1]

            ep = push_to_goal(predictor, shape, observe, execute, goal, finger_radius=radius, budget=args.budget,
                              settings=settings, rng=rng)
            e_pos, e_yaw = pose_error(state["p"], state["q"], goal)
            per.append({"success": ep.success, "pushes": ep.pushes, "e_pos": float(e_pos),
                        "e_yaw_deg": float(np.degrees(e_yaw)), "plan_s": [p.seconds for p in ep.plans]})
        times = [t for r in per for t in r["plan_s"]]
        results[name] = {
            "success": float(np.mean([r["success"] for r in per])),
            "pushes": float(np.mean([r["pushes"] for r in per])),
            "final_e_pos_m": float(np.median([r["e_pos"] for r in per])),
            "median_plan_s": float(np.median(times)) if times else 0.0,
            "per_goal": per,
        }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".planning.json.tmp"
    tmp.write_text(json.dumps({"goals": args.goals, "budget": args.budget, "candidates": args.candidates,
                               "seed": args.seed, "results": results}, indent=1))
    tmp.replace(out / "planning.json")
    print("| planner model | success (2 cm, 10 deg) | mean pushes | median final error | median planning s per push |")
    print("|---|---|---|---|---|")
    for name, r in results.items():
        print(f"| {name} | {100 * r['success']:.0f} % ({args.goals} goals) | {r['pushes']:.2f} | "
              f"{100 * r['final_e_pos_m']:.1f} cm | {r['median_plan_s']:.2f} s |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
