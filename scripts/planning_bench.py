"""Push planning on the simulated rig (issue 17): random goals, closed loop over pushes, per planner model.

    .venv/bin/python scripts/planning_bench.py --model out/plan/box-KDEF-GA.npz \\
        --train out/plan/box-train.mcap [--goals 30] [--budget 8] [--candidates 64] [--out out/planning]
        [--symmetric-faces on|off]

The object is the model's (box, cylinder, polyflap, ...).  For each goal it starts upright at the
rig's nominal position with its forward direction (``rig_sim.protocol.FORWARD_DIR``: body +x for
the box, +y for the cylinder, -x for the polyflap) turned by a yaw drawn in +-45 deg; the goal
lies 5-20 cm away within +-60 deg of that forward direction, with a yaw change of up to 60 deg
(the goal's yaw counts only for the yaw tolerance).  Each planner model plans pushes along the
forward direction (+-50 deg, the directions the rig's training pushes cover), on every face the
shape's symmetry maps onto it unless ``--symmetric-faces off``; every chosen push is executed
by PyBullet with the world's true physics of the object (the reality), the pose after it
observed exactly.  Rows: the learned model (``--model``), ``physics`` (tuned on ``--train``),
and ``random`` (a random push of the same family, the floor).  Prints success within
2 cm / 10 deg, mean pushes, mean final error and the median planning time per push; writes
``<out>/planning.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pushpredict_core.errors import ValidationError  # noqa: E402
from pushpredict_core.modelfile import load_model  # noqa: E402
from pushpredict_core.planner import Goal, PlannedPush, PlannerSettings, pose_error, push_to_goal  # noqa: E402
from pushpredict_core.predictors.base import make_predictor  # noqa: E402
from pushpredict_data.bags import read_all  # noqa: E402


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


def mujoco_replay(rig: Any, finger: np.ndarray, pos: np.ndarray, quat: np.ndarray,
                  rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Execute a finger path ``(T+1, 3)`` sampled at ``rate_hz`` in a MuJoCo rig
    (:class:`rig_sim.mujoco_rig.MujocoRig`) from the object pose ``pos`` ``(3,)``, ``quat`` ``(4,)``:
    the finger's target is interpolated linearly per physics step, as the PyBullet replay does;
    returns the object's final pose."""
    rig.place_object(pos, quat)
    rig.set_finger(finger[0])
    per = rate_hz * rig.dt
    n_sub = round(1.0 / per)
    if abs(1.0 / per - n_sub) > 1e-9:
        raise ValueError(f"MuJoCo physics rate {1 / rig.dt:g} Hz is not a multiple of {rate_hz:g} Hz")
    for k in range(finger.shape[0] - 1):
        for j in range(1, n_sub + 1):
            rig.command_finger(finger[k] + (finger[k + 1] - finger[k]) * (j / n_sub))
            rig.step()
    return rig.object_pose()


def plot(goals: list[dict[str, Any]], shape: Any, xy0: Any, z0: float, path: Path) -> None:
    """Top view of a few closed-loop sequences: the object's footprint rectangle after each push
    (observed, solid), the model's prediction for that push (dashed), the finger lines and the goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pushpredict_core.features import qrot

    lo, hi = shape.bounds()  # the footprint's bounding rectangle (object frame)
    corners = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0],
                        [lo[0], lo[1], 0]], float)

    def outline(ax: Any, pose: list[float], **kw: Any) -> None:
        p, q = np.array(pose[:3]), np.array(pose[3:])
        c = qrot(np.broadcast_to(q, (5, 4)), corners) + p
        ax.plot(c[:, 0], c[:, 1], **kw)

    fig, axes = plt.subplots(1, len(goals), figsize=(4.2 * len(goals), 4.2), squeeze=False)
    for ax, g in zip(axes[0], goals, strict=False):
        q0 = [0.0, 0.0, np.sin(g["start_yaw"] / 2), np.cos(g["start_yaw"] / 2)]
        outline(ax, [xy0[0], xy0[1], z0, *q0], color="0.5", lw=1.5)
        for k, (obs, pred, (a, b)) in enumerate(zip(g["observed"], g["predicted"], g["pushes_xy"], strict=True)):
            col = plt.cm.viridis(k / max(len(g["observed"]) - 1, 1))
            outline(ax, pred, color=col, lw=1.0, ls="--")
            outline(ax, obs, color=col, lw=1.8)
            ax.annotate("", xy=b, xytext=a, arrowprops={"arrowstyle": "->", "color": col, "lw": 1.0})
        ax.plot(g["goal"][0], g["goal"][1], "r*", ms=12)
        ax.add_patch(plt.Circle(g["goal"][:2], 0.02, color="r", fill=False, lw=0.8))
        ax.set_aspect("equal")
        ax.set_title(f"{'reached' if g['success'] else 'not reached'}: {g['pushes']} pushes, "
                     f"{100 * g['e_pos']:.1f} cm", fontsize=9)
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    fig.suptitle(f"push to goal ({shape.kind}): object after each push (solid: observed, dashed: predicted), "
                 "finger lines, goal (red)", fontsize=9)
    fig.tight_layout()
    tmp = path.with_name(".planning.png.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--train", required=True, help="training bag for the physics baseline's tuning")
    ap.add_argument("--goals", type=int, default=30)
    ap.add_argument("--budget", type=int, default=8)
    ap.add_argument("--candidates", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="rows to run: learned physics random")
    ap.add_argument("--symmetric-faces", choices=("on", "off"), default="on")
    ap.add_argument("--out", default="out/planning")
    ap.add_argument("--yaw-weight", type=float, default=None,
                    help="the planner's cost per radian of yaw error (m/rad; default: PlannerSettings')")
    ap.add_argument("--world-engine", choices=("pybullet", "mujoco"), default="pybullet",
                    help="the engine that executes the chosen pushes (the reality); the physics baseline "
                         "stays PyBullet, so with mujoco it no longer shares the world's engine")
    ap.add_argument("--engine", choices=("file", "numpy", "compiled", "fast"), default="file",
                    help="rollout engine of a kernel model (default: the one saved in the model file; "
                         "all give the same predictions, fast is the fastest)")
    args = ap.parse_args()
    if not (1 <= args.goals <= 1000 and 1 <= args.budget <= 100 and 4 <= args.candidates <= 4096):
        print("planning_bench: --goals in [1, 1000], --budget in [1, 100], --candidates in [4, 4096]", file=sys.stderr)
        return 2
    from rig_sim.objects import resting_height
    from rig_sim.protocol import FORWARD_DIR
    from rig_sim.replay import replay
    from rig_sim.world import load_world

    world = load_world()
    model: Any
    model, _meta = load_model(args.model)
    if args.engine != "file":
        if not hasattr(model, "engine"):
            print(f"planning_bench: --engine applies to kernel models, not {model.name}", file=sys.stderr)
            return 2
        model.engine = args.engine
    shape = model.shape_
    obj = world.object(shape.kind)
    mj_rig: Any = None
    if args.world_engine == "mujoco":
        from rig_sim.mujoco_rig import MujocoRig

        mj_rig = MujocoRig(shape, obj.physics, world=world)
    fwd = FORWARD_DIR.get(shape.kind, (1.0, 0.0, 0.0))
    fwd_deg = float(np.degrees(np.arctan2(fwd[1], fwd[0])))
    radius = float(model.finger_radius)
    rows: dict[str, Any] = {"learned": model}
    if not args.only or "physics" in args.only:
        rows["physics"] = make_predictor("physics").fit(read_all([Path(args.train)]))
    rows["random"] = RandomPlanner(args.seed)
    if args.only:
        rows = {k: v for k, v in rows.items() if k in args.only}
    settings = PlannerSettings(candidates=args.candidates, iterations=2, cone_deg=100.0, axis_deg=fwd_deg,
                               axis_in_object=True, symmetric_faces=args.symmetric_faces == "on", seed=args.seed)
    if args.yaw_weight is not None:
        settings = replace(settings, yaw_weight=args.yaw_weight)
    try:
        settings.check()
    except ValidationError as exc:
        print(f"planning_bench: {exc}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    z0 = resting_height(shape)
    goals = []
    for _ in range(args.goals):
        heading = rng.uniform(-np.pi / 4, np.pi / 4)  # of the forward direction, as the rig's pushes
        yaw0 = heading - np.radians(fwd_deg)  # the object's yaw (the box: the same)
        d, a = rng.uniform(0.05, 0.20), heading + rng.uniform(-np.pi / 3, np.pi / 3)
        x0, y0 = world.protocol.object_xy
        yaw = yaw0 + rng.uniform(-np.pi / 3, np.pi / 3)
        goals.append((yaw0, Goal(x=x0 + d * np.cos(a), y=y0 + d * np.sin(a), yaw=yaw, tol_pos=0.02,
                                 tol_yaw=np.radians(10.0))))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}

    def summary(per: list[dict[str, Any]]) -> dict[str, Any]:
        times = [t for r in per for t in r["plan_s"]]
        cpu = [t for r in per for t in r["plan_cpu_s"]]
        return {
            "goals_done": len(per),
            "success": float(np.mean([r["success"] for r in per])),
            "pushes": float(np.mean([r["pushes"] for r in per])),
            "final_e_pos_m": float(np.median([r["e_pos"] for r in per])),
            "median_plan_s": float(np.median(times)) if times else 0.0,
            "median_plan_cpu_s": float(np.median(cpu)) if cpu else 0.0,
            "per_goal": per,
        }

    def write(complete: bool) -> None:
        """planning.json after every goal (a stopped run keeps the goals it finished)."""
        tmp = out / ".planning.json.tmp"
        tmp.write_text(json.dumps({"object": shape.kind, "world_engine": args.world_engine,
                                   "yaw_weight": settings.yaw_weight,
                                   "goals": args.goals, "budget": args.budget,
                                   "candidates": args.candidates, "symmetric_faces": args.symmetric_faces,
                                   "seed": args.seed, "complete": complete, "results": results}, indent=1))
        tmp.replace(out / "planning.json")

    for name, predictor in rows.items():
        per: list[dict[str, Any]] = []
        for yaw0, goal in tqdm(goals, desc=f"plan {name}", unit="goal"):
            x0, y0 = world.protocol.object_xy
            state = {"p": np.array([x0, y0, z0]), "q": np.array([0.0, 0.0, np.sin(yaw0 / 2), np.cos(yaw0 / 2)])}

            def observe(state: dict[str, np.ndarray] = state) -> tuple[np.ndarray, np.ndarray]:
                return state["p"].copy(), state["q"].copy()

            def execute(plan: PlannedPush, state: dict[str, np.ndarray] = state) -> None:
                if mj_rig is not None:
                    state["p"], state["q"] = mujoco_replay(mj_rig, plan.finger, state["p"], state["q"],
                                                           settings.rate_hz)
                    return
                pos, quat = replay(shape, plan.finger, state["p"], state["q"], obj.physics, world=world, settle=False)
                state["p"], state["q"] = pos[-1], quat[-1]

            ep = push_to_goal(predictor, shape, observe, execute, goal, finger_radius=radius, budget=args.budget,
                              settings=settings, rng=rng)
            e_pos, e_yaw = pose_error(state["p"], state["q"], goal)
            per.append({"success": ep.success, "pushes": ep.pushes, "e_pos": float(e_pos),
                        "e_yaw_deg": float(np.degrees(e_yaw)), "plan_s": [p.seconds for p in ep.plans],
                        "plan_cpu_s": [p.cpu_seconds for p in ep.plans],
                        "reason": ep.reason,
                        "goal": [goal.x, goal.y, goal.yaw], "start_yaw": yaw0,
                        "pushes_xy": [[p.start[:2].tolist(), p.end[:2].tolist()] for p in ep.plans],
                        "predicted": [[*p.predicted_pos[-1].tolist(), *p.predicted_quat[-1].tolist()]
                                      for p in ep.plans],
                        "observed": [[*o[0].tolist(), *o[1].tolist()] for o in ep.observed]})
            results[name] = summary(per)
            write(complete=False)
    write(complete=True)
    if "learned" in results:
        plot(results["learned"]["per_goal"][:3], shape, world.protocol.object_xy, z0, out / "planning.png")
        print(f"picture: {out / 'planning.png'}")
    print("| planner model | success (2 cm, 10 deg) | mean pushes | median final error | median planning s per push "
          "(wall / CPU) |")
    print("|---|---|---|---|---|")
    for name, r in results.items():
        print(f"| {name} | {100 * r['success']:.0f} % ({args.goals} goals) | {r['pushes']:.2f} | "
              f"{100 * r['final_e_pos_m']:.1f} cm | {r['median_plan_s']:.2f} / {r['median_plan_cpu_s']:.2f} s |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
