"""Node ``planner``: the PushToGoal action, pushes planned with the learned model and executed by the arm.

``/pushpredict/push_to_goal`` (PushToGoal) brings the object to a goal pose (position, optionally
yaw, in ``table``) by a closed loop over pushes (:func:`pushpredict_core.planner.push_to_goal`):
read the object pose from ``/pushpredict/object_pose``, stop if within tolerance, plan the push
whose predicted final pose is nearest the goal (cross-entropy search over straight pushes, the
candidates rolled out in one batched call of the model), execute it through the arm driver's
``/pushpredict/execute_push`` action, and publish one feedback message per push (the chosen
push, the predicted and the observed pose).  A pose older than ``pose_timeout`` s is not acted
on.  The model is the newest generation in ``model_dir`` (or ``model``), the ``prefer``
predictor in it, loaded in this process: the candidates of a plan are rolled out together
without a service round trip per candidate.

Bad goals (NaN, outside the ``workspace_radius``, a budget outside ``[1, max_budget]``, bad
tolerances) end at once with ``success=false`` and ``refused: <reason>``; a cancelled goal stops
the arm (``/pushpredict/stop``) and ends ``cancelled``; no fresh object pose at the start or
after a push within ``pose_timeout`` s ends ``lost the object pose``.  No goal can stop the node.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import Point
from pushpredict_interfaces.action import PushToGoal
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.planner import Goal, PlannedPush, PlannerSettings, plan_push, pose_error, reached
from pushpredict_core.predictors.base import Predictor
from pushpredict_core.push import RECORD_HZ
from pushpredict_ros import common as C
from pushpredict_ros.clients import CallError, SuiteClient
from pushpredict_ros.conversions import pose_msg
from pushpredict_ros.model_store import latest_generation, load_generation
from pushpredict_ros.params import (
    NodeConfig,
    check_choice,
    check_count,
    check_number,
    check_text,
    declare_config,
    setting,
    watch_config,
)

DEFAULT_BUDGET = 8


@dataclass(frozen=True)
class PlannerConfig(NodeConfig):
    """The planner's parameters (``runtime`` ones may change while it runs; a goal in progress
    keeps the values it started with, the next goal uses the new ones)."""

    model_dir: str = setting(
        "out/ros/models", "folder of model generations model_NNNN/",
        fixed="chosen by whoever starts the node; its newest generation is loaded at every goal",
    )
    model: str = setting(
        "", "model generation folder or file to plan with ('' = newest in model_dir)",
        fixed="a path chosen by whoever starts the node, never by a peer at run time",
    )
    prefer: str = setting("KDEF-GA", "predictor of the generation to plan with (else the first)", runtime=True)
    candidates: int = setting(64, "rollouts per planned push", runtime=True)
    iterations: int = setting(2, "cross-entropy iterations per planned push", runtime=True)
    max_budget: int = setting(20, "largest push budget a goal may ask for", runtime=True)
    workspace_radius: float = setting(
        2.0, "goals farther than this from the table origin are refused (m)", runtime=True
    )
    pose_timeout: float = setting(10.0, "s to wait for the object pose after a push", runtime=True)
    cone_deg: float = setting(360.0, "full angle of allowed push directions around axis_deg", runtime=True)
    axis_deg: float = setting(0.0, "centre of the allowed push directions (deg, in axis_frame)", runtime=True)
    axis_frame: str = setting(
        "table", "frame of axis_deg: 'table' or 'object' (from the object's body x axis)", runtime=True
    )
    symmetric_faces: bool = setting(
        True, "with axis_frame 'object', also push the faces the shape's symmetry maps onto that axis",
        runtime=True,
    )

    def check(self) -> PlannerConfig:
        check_text("model_dir", self.model_dir)
        if not isinstance(self.prefer, str) or len(self.prefer) > 200:
            raise ValidationError(f"prefer: must be a predictor name of at most 200 characters, got {self.prefer!r}")
        check_count("candidates", self.candidates, 4, 4096)
        check_count("iterations", self.iterations, 1, 20)
        if self.candidates // self.iterations < 4:
            raise ValidationError(
                f"candidates: {self.candidates} over {self.iterations} iterations, fewer than 4 per iteration"
            )
        check_count("max_budget", self.max_budget, 1, 100)
        check_number("workspace_radius", self.workspace_radius, 0.0, 10.0, lo_open=True)
        check_number("pose_timeout", self.pose_timeout, 0.1, 600.0)
        check_number("cone_deg", self.cone_deg, 0.0, 360.0, lo_open=True)
        check_number("axis_deg", self.axis_deg, -360.0, 360.0)
        check_choice("axis_frame", self.axis_frame, ("table", "object"))
        self.settings()
        return self

    def settings(self) -> PlannerSettings:
        """The planner settings of :func:`pushpredict_core.planner.plan_push` (checked)."""
        return PlannerSettings(
            candidates=self.candidates, iterations=self.iterations, cone_deg=self.cone_deg,
            axis_deg=self.axis_deg, axis_in_object=self.axis_frame == "object",
            symmetric_faces=self.symmetric_faces, rate_hz=RECORD_HZ,
        ).check()


class PlannerNode(Node):
    """Serves PushToGoal (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("planner", **kwargs)
        self.config = declare_config(self, PlannerConfig)
        watch_config(self, lambda: self.config, self._apply)
        self.model_dir = Path(self.config.model_dir)
        self._busy = threading.Lock()
        self.client = SuiteClient(context=kwargs.get("context"), name="planner_client")
        ActionServer(self, PushToGoal, C.PUSH_TO_GOAL, execute_callback=self._execute,
                     goal_callback=lambda _g: GoalResponse.ACCEPT, cancel_callback=lambda _h: CancelResponse.ACCEPT,
                     callback_group=ReentrantCallbackGroup())
        self.get_logger().info(f"serving {C.PUSH_TO_GOAL}")

    def _apply(self, cfg: PlannerConfig) -> None:
        """A checked run-time change of the parameters (:func:`watch_config`): the next goal uses it."""
        self.config = cfg

    def close(self) -> None:
        self.client.close()

    # -- model -----------------------------------------------------------------------------
    def _model(self, object_id: str, shape: Any, cfg: PlannerConfig) -> tuple[Predictor, float]:
        path = Path(cfg.model) if cfg.model else latest_generation(self.model_dir)
        if path is None or not Path(path).exists():
            raise ValidationError(f"no model to plan with in {self.model_dir} (train one first)")
        models = load_generation(path)
        names = [n for n in models if n.split("@", 1)[0] == cfg.prefer] or list(models)
        model = models[names[0]]
        if hasattr(model, "for_shape"):
            model = model.for_shape(object_id, shape)
        return model, float(getattr(model, "finger_radius", 0.015))

    # -- the action ------------------------------------------------------------------------
    def _goal(self, req: Any, cfg: PlannerConfig) -> tuple[Goal, int]:
        vals = [req.x, req.y, req.yaw, req.tol_pos, req.tol_yaw]
        if not all(np.isfinite(v) for v in vals):
            raise ValidationError("goal values must be finite (NaN or infinity given)")
        workspace = cfg.workspace_radius
        if float(np.hypot(req.x, req.y)) > workspace:
            raise ValidationError(f"goal ({req.x:.3f}, {req.y:.3f}) lies outside the {workspace} m workspace")
        budget = int(req.budget) or DEFAULT_BUDGET
        if not (1 <= budget <= cfg.max_budget):
            given = f"{req.budget}" + (f" (0 = the default {DEFAULT_BUDGET})" if req.budget == 0 else "")
            raise ValidationError(f"budget must be in [1, {cfg.max_budget}], got {given}")
        goal = Goal(x=float(req.x), y=float(req.y), yaw=float(req.yaw) if req.use_yaw else None,
                    tol_pos=float(req.tol_pos) or 0.02, tol_yaw=float(req.tol_yaw) or float(np.radians(10.0)))
        return goal.check(workspace), budget

    def _execute(self, handle: Any) -> PushToGoal.Result:
        result = PushToGoal.Result(success=False, message="", pushes=0)
        if not self._busy.acquire(blocking=False):
            result.message = "refused: another goal is running"
            handle.abort()
            return result
        try:
            return self._run(handle, result)
        except PushPredictError as exc:
            result.message = f"refused: {exc}" if result.pushes == 0 else f"failed: {exc}"
        except Exception as exc:  # a goal never stops the node
            self.get_logger().error(f"push_to_goal: {type(exc).__name__}: {exc}")
            result.message = f"internal error: {type(exc).__name__}: {exc}"
        finally:
            self._busy.release()
        handle.abort()
        return result

    def _run(self, handle: Any, result: PushToGoal.Result) -> PushToGoal.Result:
        cfg = self.config  # the whole goal runs with the parameters it started with
        settings = cfg.settings()
        goal, budget = self._goal(handle.request, cfg)
        object_id, shape = self.client.object_shape(timeout=cfg.pose_timeout)
        model, radius = self._model(object_id, shape, cfg)
        rng = np.random.default_rng(settings.seed)
        try:  # a pose older than pose_timeout is not acted on (the tracker may have lost the object)
            pose = self.client.object_pose(timeout=cfg.pose_timeout, newer_than=time.monotonic() - cfg.pose_timeout)
        except CallError:
            result.message = "lost the object pose"
            handle.abort()
            return result
        for i in range(budget):
            if reached(pose[0], pose[1], goal):
                break
            if handle.is_cancel_requested:
                return self._cancelled(handle, result, pose, goal)
            plan = plan_push(model, shape, pose[0], pose[1], goal, finger_radius=radius, settings=settings,
                             rng=rng)
            if not self._push(handle, plan, settings.speed):
                return self._cancelled(handle, result, pose, goal)
            t_done = time.monotonic()
            try:
                pose = self.client.object_pose(timeout=cfg.pose_timeout, newer_than=t_done)
            except CallError:
                result.pushes = i + 1
                result.message = "lost the object pose"
                handle.abort()
                return result
            result.pushes = i + 1
            e_pos, _ = pose_error(pose[0], pose[1], goal)
            fb = PushToGoal.Feedback(push_index=i, planning_seconds=plan.seconds, error_pos=float(e_pos))
            fb.start = Point(x=float(plan.start[0]), y=float(plan.start[1]), z=float(plan.start[2]))
            fb.end = Point(x=float(plan.end[0]), y=float(plan.end[1]), z=float(plan.end[2]))
            fb.predicted = pose_msg(plan.predicted_pos[-1], plan.predicted_quat[-1])
            fb.observed = pose_msg(pose[0], pose[1])
            handle.publish_feedback(fb)
        self._final(result, pose, goal)
        result.success = reached(pose[0], pose[1], goal)
        result.message = "reached" if result.success else "budget spent"
        if result.success:
            handle.succeed()
        else:
            handle.abort()
        return result

    def _push(self, handle: Any, plan: PlannedPush, speed: float) -> bool:
        """Execute ``plan`` at ``speed`` m/s on the arm; stop the arm and return False if the goal is
        cancelled meanwhile."""
        duration = float(np.linalg.norm(plan.end - plan.start)) / speed
        box: dict[str, Any] = {}

        def run() -> None:
            try:
                box["result"] = self.client.push(plan.start, plan.end, duration)
            except PushPredictError as exc:
                box["error"] = exc

        worker = threading.Thread(target=run, daemon=True)
        worker.start()
        while worker.is_alive():
            worker.join(timeout=0.1)
            if handle.is_cancel_requested:
                self.client.stop()
                worker.join(timeout=30.0)
                return False
        if "error" in box:
            raise box["error"]
        res = box["result"]
        if not res.success:
            raise ValidationError(f"push failed: {res.message}")
        return True

    def _final(self, result: PushToGoal.Result, pose: tuple[np.ndarray, np.ndarray], goal: Goal) -> None:
        e_pos, e_yaw = pose_error(pose[0], pose[1], goal)
        result.final_error_pos, result.final_error_yaw = float(e_pos), float(e_yaw)
        result.final_pose = pose_msg(pose[0], pose[1])

    def _cancelled(self, handle: Any, result: PushToGoal.Result, pose: tuple[np.ndarray, np.ndarray],
                   goal: Goal) -> PushToGoal.Result:
        self._final(result, pose, goal)
        result.message = "cancelled"
        handle.canceled()
        return result


def main(argv: list[str] | None = None) -> int:
    return C.run_node(PlannerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
