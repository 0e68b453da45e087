"""ROS 2 commands: ``launch``, ``call predict|push|reset|models|retrain``, ``replay``.

Every command runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the ROS_DOMAIN_ID of
the environment (else a per-run value); pass ``--domain-id`` to meet a suite started with
another one. See docs/ros.md.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from pushpredict_core.errors import ValidationError
from pushpredict_core.features import DEFAULT_FINGER_RADIUS
from pushpredict_core.push import MOVE_S


def _point(values: list[float] | None, name: str) -> Any:
    import numpy as np

    if values is None:
        return None
    a = np.asarray(values, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValidationError(f"{name}: expected 3 finite numbers X Y Z, got {values}")
    return a


def register(sub: Any) -> None:
    launch = sub.add_parser(
        "launch",
        help="run the ROS 2 node suite of a launch YAML file",
        description="Run the ROS 2 node suite (separate processes, restarted on exit).",
    )
    launch.add_argument("config", help="launch YAML (e.g. pushpredict_ros/config/fake_rig.yaml)")
    launch.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    launch.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID override")
    launch.set_defaults(func=run_launch)

    call = sub.add_parser(
        "call",
        help="call the running node suite (predict, push, ...)",
        description="Command-line clients of the running node suite.",
    )
    csub = call.add_subparsers(dest="call_command", metavar="WHAT", parser_class=type(call))
    csub.required = True

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID of the suite")
        p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for answers")
        p.add_argument("--json", action="store_true", help="print one JSON object")

    def push_args(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--start", type=float, nargs=3, metavar=("X", "Y", "Z"), help="finger start (table, m)"
        )
        p.add_argument(
            "--end", type=float, nargs=3, metavar=("X", "Y", "Z"), help="finger end (table, m)"
        )
        p.add_argument("--duration", type=float, default=MOVE_S, help=f"motion duration, s (default {MOVE_S:g})")

    pred = csub.add_parser(
        "predict", help="predict a push (default: a push on the object the rig reports now)"
    )
    push_args(pred)
    pred.add_argument("--object", default="", help="object id (default: the rig's / predictor's)")
    pred.add_argument(
        "--horizon", type=int, default=0, help="steps to predict (0: the whole push, 150)"
    )
    pred.add_argument(
        "--model", default="", help="model or predictor name (default: the active model)"
    )
    common(pred)
    pred.set_defaults(func=run_predict)

    many = csub.add_parser(
        "predict-many",
        help="predict several candidate pushes at once (PredictPushes), with their spread",
        description="A fan of --pushes straight pushes through the object the rig reports "
        "(directions within +-30 deg of the default push), predicted in one call.",
    )
    many.add_argument("--pushes", type=int, default=8, help="number of candidates (default 8)")
    many.add_argument(
        "--samples", type=int, default=0, help="sampled rollouts per candidate (default 0)"
    )
    many.add_argument(
        "--goal", type=float, nargs=3, metavar=("X", "Y", "Z"), help="goal position (table, m)"
    )
    many.add_argument("--duration", type=float, default=8.0, help="motion duration, s (default 8)")
    many.add_argument("--object", default="", help="object id (default: the rig's / predictor's)")
    many.add_argument("--horizon", type=int, default=0, help="steps to predict (0: whole push)")
    many.add_argument("--model", default="", help="model or predictor name (default: active)")
    common(many)
    many.set_defaults(func=run_predict_many)

    push = csub.add_parser("push", help="execute a straight push through the ExecutePush action")
    push_args(push)
    push.add_argument("--reset", action="store_true", help="fake rig: place the object anew first")
    common(push)
    push.set_defaults(func=run_push)

    reset = csub.add_parser("reset", help="fake rig: place the object anew")
    common(reset)
    reset.set_defaults(func=run_reset)

    models = csub.add_parser("models", help="list the predictor's models")
    common(models)
    models.set_defaults(func=run_models)

    retrain = csub.add_parser("retrain", help="ask the trainer to retrain now")
    retrain.add_argument(
        "--predictors", nargs="*", default=[], help="predictors (default: configured)"
    )
    retrain.add_argument("--no-wait", action="store_true", help="return once training started")
    common(retrain)
    retrain.set_defaults(func=run_retrain)

    goal = csub.add_parser("push-to-goal", help="bring the object to a goal pose (planner node, PushToGoal)")
    goal.add_argument("--x", type=float, required=True, help="goal x (table, m)")
    goal.add_argument("--y", type=float, required=True, help="goal y (table, m)")
    goal.add_argument("--yaw", type=float, default=None, help="goal yaw (deg; default: any)")
    goal.add_argument("--tol-pos", type=float, default=0.02, help="position tolerance (m, default 0.02)")
    goal.add_argument("--tol-yaw", type=float, default=10.0, help="yaw tolerance (deg, default 10)")
    goal.add_argument("--budget", type=int, default=8, help="most pushes (default 8)")
    common(goal)
    goal.set_defaults(func=run_push_to_goal, timeout=900.0)

    rep = sub.add_parser(
        "replay",
        help="publish a bag's topics and episodes for offline runs",
        description="Publish a bag (or recorder dataset folder) so trainer and predictor "
        "run on recorded data.",
    )
    rep.add_argument(
        "bag", help="bag (.mcap / rosbag2 folder) or a dataset folder of episode_*.mcap"
    )
    rep.add_argument(
        "--rate", type=float, default=1.0, help="speed factor (0: as fast as possible)"
    )
    rep.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID of the suite")
    rep.set_defaults(func=run_replay)


def run_launch(args: argparse.Namespace) -> int:
    from pushpredict_ros import launcher

    argv = [args.config] + (["--dry-run"] if args.dry_run else [])
    if args.domain_id is not None:
        argv += ["--domain-id", str(args.domain_id)]
    return launcher.main(argv)


@contextmanager
def _client(args: argparse.Namespace) -> Iterator[Any]:
    import rclpy
    from rclpy.context import Context

    from pushpredict_ros.clients import SuiteClient
    from pushpredict_ros.ros_env import ensure_local_discovery

    ensure_local_discovery(args.domain_id)
    context = Context()
    rclpy.init(context=context)
    client = None
    try:
        client = SuiteClient(context=context)
        yield client
    finally:
        if client is not None:
            client.close()
        context.try_shutdown()


def _check_push_args(args: argparse.Namespace) -> None:
    """Validate --start/--end/--duration before anything connects."""
    start, end = _point(args.start, "--start"), _point(args.end, "--end")
    if (start is None) != (end is None):
        raise ValidationError("--start and --end: give both or neither")
    if not args.duration > 0:
        raise ValidationError(f"--duration: must be > 0 s, got {args.duration}")


def _push_from_args(args: argparse.Namespace, client: Any, pose: Any = None) -> Any:
    from pushpredict_core.push import STILL_S, StraightPush
    from pushpredict_ros.clients import default_push

    start, end = _point(args.start, "--start"), _point(args.end, "--end")
    if start is not None:
        return StraightPush(start, end, float(args.duration), STILL_S), None
    _, shape = client.object_shape(timeout=args.timeout)
    pos, quat = pose if pose is not None else client.object_pose(timeout=args.timeout)
    info = client.object_info or {}
    push = default_push(
        pos,
        shape,
        base_xy=info.get("arm_base_xy", (0.0, 0.0)),
        finger_radius=float(info.get("finger_radius", DEFAULT_FINGER_RADIUS)),
        duration=float(args.duration),
    )
    return push, (pos, quat)


def run_predict(args: argparse.Namespace) -> int:
    from pushpredict_ros.clients import prediction_json

    if args.horizon < 0:
        raise ValidationError(f"--horizon: must be >= 0, got {args.horizon}")
    _check_push_args(args)
    with _client(args) as client:
        client.wait_for(services=("predict",), timeout=args.timeout)
        push, initial = _push_from_args(args, client)
        resp = client.predict(
            push=push,
            initial_pose=initial,
            object_id=args.object,
            horizon=args.horizon,
            model_name=args.model,
            timeout=args.timeout,
        )
    out = prediction_json(resp)
    out["push"] = {
        "start": push.start.tolist(),
        "end": push.end.tolist(),
        "duration": push.duration,
        "still": push.still,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{'ok' if out['success'] else 'refused'}: {out['message']} "
            f"(compute {1e3 * out['compute_time']:.1f} ms)"
        )
        if out["poses"]:
            first, last = out["poses"][0], out["poses"][-1]
            print(
                f"object from {[round(v, 4) for v in first['position']]} "
                f"to {[round(v, 4) for v in last['position']]} in {out['steps']} steps"
            )
    return 0 if out["success"] else 1


def fan_of_pushes(push: Any, centre: Any, n: int, spread_deg: float = 30.0) -> list[Any]:
    """``n`` straight pushes like ``push`` with their directions turned about ``centre`` (vertical
    axis) evenly within +-``spread_deg`` (one push: ``push`` itself)."""
    from pushpredict_ros.conversions import StraightPush

    angles = np.radians(np.linspace(-spread_deg, spread_deg, n)) if n > 1 else np.zeros(1)
    c = np.asarray(centre, dtype=float)
    out = []
    for a in angles:
        rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        s = c + rot @ (push.start - c)
        s[2] = push.start[2]
        e = s + rot @ (push.end - push.start)
        out.append(StraightPush(s, e, push.duration, push.still))
    return out


def run_predict_many(args: argparse.Namespace) -> int:
    from pushpredict_ros.clients import predictions_json

    if args.pushes < 1:
        raise ValidationError(f"--pushes: must be >= 1, got {args.pushes}")
    if args.samples < 0 or args.horizon < 0:
        raise ValidationError("--samples and --horizon: must be >= 0")
    if not args.duration > 0:
        raise ValidationError(f"--duration: must be > 0 s, got {args.duration}")
    goal = _point(args.goal, "--goal")
    args.start = args.end = None
    with _client(args) as client:
        client.wait_for(services=("predict_many",), timeout=args.timeout)
        push, initial = _push_from_args(args, client)
        pushes = fan_of_pushes(push, initial[0], args.pushes)
        resp = client.predict_many(
            pushes=pushes,
            initial_pose=initial,
            samples=args.samples,
            goal=goal,
            object_id=args.object,
            horizon=args.horizon,
            model_name=args.model,
            timeout=args.timeout,
        )
    out = predictions_json(resp)
    out["pushes"] = [{"start": p.start.tolist(), "end": p.end.tolist(), "duration": p.duration}
                     for p in pushes]
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{'ok' if out['success'] else 'refused'}: {out['message']} "
            f"(compute {out['compute_time']:.2f} s)"
        )
        for i, c in enumerate(out["candidates"]):
            extra = "" if c["final_position_std"] is None else f" +- {c['final_position_std']:.3f} m"
            goal_s = "" if c["goal_error"] is None else f", {c['goal_error']:.3f} m from the goal"
            print(f"  {i}: final {[round(v, 3) for v in c['final_position']]}{extra}{goal_s}")
    return 0 if out["success"] else 1


def run_push(args: argparse.Namespace) -> int:
    _check_push_args(args)
    with _client(args) as client:
        client.wait_for(services=("push",), timeout=args.timeout)
        pose = client.reset_object(timeout=args.timeout) if args.reset else None
        push, _ = _push_from_args(args, client, pose)
        res = client.push(push.start, push.end, push.duration, timeout=args.timeout + push.total)
    out = {
        "success": bool(res.success),
        "message": res.message,
        "episode_index": int(res.episode_index),
        "start": push.start.tolist(),
        "end": push.end.tolist(),
        "duration": push.duration,
    }
    print(json.dumps(out) if args.json else f"{'ok' if res.success else 'failed'}: {res.message}")
    return 0 if res.success else 1


def run_push_to_goal(args: argparse.Namespace) -> int:
    import math

    vals = [args.x, args.y, args.tol_pos, args.tol_yaw] + ([] if args.yaw is None else [args.yaw])
    if not all(math.isfinite(v) for v in vals):
        raise ValidationError("push-to-goal: --x, --y, --yaw and the tolerances must be finite")
    if not 0 < args.tol_pos <= 0.5:
        raise ValidationError(f"--tol-pos: must be in (0, 0.5] m, got {args.tol_pos}")
    if not 0 < args.tol_yaw <= 180:
        raise ValidationError(f"--tol-yaw: must be in (0, 180] deg, got {args.tol_yaw}")
    if not 1 <= args.budget <= 100:
        raise ValidationError(f"--budget: must be in [1, 100], got {args.budget}")
    with _client(args) as client:
        res, feedback = client.push_to_goal(
            args.x, args.y, yaw=None if args.yaw is None else math.radians(args.yaw), tol_pos=args.tol_pos,
            tol_yaw=math.radians(args.tol_yaw), budget=args.budget, timeout=args.timeout)
    out = {
        "success": bool(res.success),
        "message": res.message,
        "pushes": int(res.pushes),
        "final_error_pos": float(res.final_error_pos),
        "final_error_yaw_deg": math.degrees(float(res.final_error_yaw)),
        "final_position": [res.final_pose.position.x, res.final_pose.position.y, res.final_pose.position.z],
        "feedback": [{"push": int(f.push_index), "start": [f.start.x, f.start.y, f.start.z],
                      "end": [f.end.x, f.end.y, f.end.z], "error_pos": float(f.error_pos),
                      "planning_seconds": float(f.planning_seconds)} for f in feedback],
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{'reached' if res.success else 'not reached'}: {res.message} after {out['pushes']} pushes, "
              f"final error {100 * out['final_error_pos']:.1f} cm / {out['final_error_yaw_deg']:.1f} deg")
    return 0 if res.success else 1


def run_reset(args: argparse.Namespace) -> int:
    with _client(args) as client:
        pos, quat = client.reset_object(timeout=args.timeout)
    out = {"position": pos.tolist(), "orientation": quat.tolist()}
    print(json.dumps(out) if args.json else f"object at {[round(v, 4) for v in out['position']]}")
    return 0


def run_models(args: argparse.Namespace) -> int:
    with _client(args) as client:
        res = client.list_models(timeout=args.timeout)
    out = {
        "names": list(res.names),
        "predictors": list(res.predictors),
        "active": res.active,
        "message": res.message,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for name, kinds in zip(out["names"], out["predictors"], strict=True):
            print(f"{'*' if name == out['active'] else ' '} {name}  {kinds}")
        print(out["message"])
    return 0


def run_retrain(args: argparse.Namespace) -> int:
    with _client(args) as client:
        res = client.retrain(
            wait=not args.no_wait, predictors=args.predictors, timeout=args.timeout
        )
    out = {"success": bool(res.success), "message": res.message, "model_path": res.model_path}
    print(
        json.dumps(out)
        if args.json
        else f"{'ok' if res.success else 'failed'}: {res.message} {res.model_path}"
    )
    return 0 if res.success else 1


def run_replay(args: argparse.Namespace) -> int:
    from pushpredict_ros.replay import run
    from pushpredict_ros.ros_env import ensure_local_discovery

    if not args.rate >= 0:
        raise ValidationError(f"--rate: must be >= 0 (0 = as fast as possible), got {args.rate}")
    from pathlib import Path

    from pushpredict_core.errors import BagError

    if not Path(args.bag).exists():
        raise BagError(f"{args.bag}: no such file or folder")
    ensure_local_discovery(args.domain_id)
    return run(args.bag, args.rate)
