"""Client side of the node suite: predict a push, execute a push, reset the fake rig's object.

:class:`SuiteClient` owns one rclpy node spun in a background thread; every call waits for its
answer with a timeout and raises :class:`~pushpredict_core.errors.PushPredictError` subclasses
on failure. Used by ``pushpredict call ...``, the demo, the tests and the benchmark.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from numpy.typing import ArrayLike
from pushpredict_interfaces.action import ExecutePush
from pushpredict_interfaces.msg import PushEpisode
from pushpredict_interfaces.srv import ListModels, LoadModel, PredictPush, PredictPushes, Retrain
from rclpy.action import ActionClient
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import Trigger

from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.features import DEFAULT_FINGER_RADIUS
from pushpredict_core.push import MOVE_S, PUSH_LENGTH_M, STILL_S, StraightPush
from pushpredict_core.shapes import Shape, shape_from_dict
from pushpredict_ros import common as C
from pushpredict_ros.conversions import (
    path_arrays,
    path_msg,
    pose_arrays,
    pose_stamped,
    push_parameters,
)


class CallError(PushPredictError):
    """A service or action did not answer in time, or is not available."""


def default_push(
    object_pos: ArrayLike,
    shape: Shape,
    *,
    base_xy: Sequence[float] = (0.0, 0.0),
    finger_radius: float = DEFAULT_FINGER_RADIUS,
    approach: float = 0.04,
    length: float = PUSH_LENGTH_M,
    duration: float = MOVE_S,
) -> StraightPush:
    """A horizontal push from the arm base towards the object's centre, at the centre's height
    (at least 2 cm), starting ``approach`` before the object's bounding circle (table frame)."""
    p = np.asarray(object_pos, dtype=float)
    u = p[:2] - np.asarray(base_xy, dtype=float)
    if np.linalg.norm(u) < 1e-6:
        raise ValidationError("default push: the object is at the arm base")
    d = np.array([u[0], u[1], 0.0]) / np.linalg.norm(u)
    reach = float(np.linalg.norm(shape.edges().reshape(-1, 3)[:, :2], axis=1).max())
    start = p - (reach + finger_radius + approach) * d
    start[2] = max(p[2], 0.02)
    return StraightPush(start, start + length * d, duration, STILL_S)


def prediction_json(resp: PredictPush.Response) -> dict[str, Any]:
    """JSON-ready view of a PredictPush response; ``poses`` lists the predicted object poses."""
    arr = path_arrays(resp.predicted_path)
    poses = [
        {
            "t": float(arr.stamps[i]),
            "position": arr.pos[i].tolist(),
            "orientation": arr.quat[i].tolist(),
        }
        for i in range(arr.stamps.shape[0])
    ]
    return {
        "success": bool(resp.success),
        "message": resp.message,
        "compute_time": float(resp.compute_time),
        "frame_id": resp.predicted_path.header.frame_id,
        "steps": max(0, len(poses) - 1),
        "poses": poses,
        "confidence": [float(c) for c in resp.confidence],
    }


def predictions_json(resp: PredictPushes.Response) -> dict[str, Any]:
    """JSON-ready view of a PredictPushes response: per candidate its final pose, final spread,
    minimum confidence and goal error, plus the per-step arrays."""
    n, steps = len(resp.predicted_paths), int(resp.steps)

    def per(a: Any) -> list[list[float]]:
        v = np.asarray(a, dtype=float)
        return v.reshape(n, steps).tolist() if v.size == n * steps and n else []

    conf, pstd, rstd = per(resp.confidence), per(resp.position_std), per(resp.rotation_std)
    cands = []
    for i in range(n):
        p, q = pose_arrays(resp.final_poses[i])
        c: dict[str, Any] = {
            "final_position": p.tolist(),
            "final_orientation": q.tolist(),
            "min_confidence": float(min(conf[i])) if conf else None,
            "final_position_std": pstd[i][-1] if pstd else None,
            "final_rotation_std": rstd[i][-1] if rstd else None,
            "goal_error": float(resp.goal_error[i]) if len(resp.goal_error) == n else None,
        }
        cands.append(c)
    return {
        "success": bool(resp.success),
        "message": resp.message,
        "compute_time": float(resp.compute_time),
        "candidates": cands,
        "steps": max(0, steps - 1),
        "best": int(resp.best),
        "position_std": pstd,
        "rotation_std": rstd,
        "confidence": conf,
    }


#: attempts of an action goal request (ExecutePush, PushToGoal) without an answer, and the wait for each (s)
GOAL_ATTEMPTS = 3
GOAL_WAIT_S = 10.0


class SuiteClient:
    """Calls into a running node suite (same ROS domain, local discovery).

    Parameters
    ----------
    context : rclpy context to use (initialised by the caller), or None for the default one.
    name : node name.
    """

    def __init__(self, *, context: Context | None = None, name: str = "pushpredict_client") -> None:
        self.node = Node(name, context=context)
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self.node)
        self.push_client = ActionClient(self.node, ExecutePush, C.EXECUTE_PUSH)
        q = C.SERVICE_QOS  # deep queues: concurrent calls from several threads all get answers
        self.predict_client = self.node.create_client(PredictPush, C.PREDICT_PUSH, qos_profile=q)
        self.predict_many_client = self.node.create_client(
            PredictPushes, C.PREDICT_PUSHES, qos_profile=q
        )
        self.reset_client = self.node.create_client(Trigger, C.RESET_OBJECT, qos_profile=q)
        self.stop_client = self.node.create_client(Trigger, C.STOP, qos_profile=q)
        self.load_client = self.node.create_client(LoadModel, C.LOAD_MODEL, qos_profile=q)
        self.list_client = self.node.create_client(ListModels, C.LIST_MODELS, qos_profile=q)
        self.retrain_client = self.node.create_client(Retrain, C.RETRAIN, qos_profile=q)
        self._object: tuple[np.ndarray, np.ndarray, float] | None = None
        self.object_info: dict[str, Any] | None = None
        self.episodes: list[PushEpisode] = []
        self.model_updates: list[dict[str, Any]] = []
        self.node.create_subscription(PoseStamped, C.OBJECT_POSE, self._on_object, C.STATE_QOS)
        self.node.create_subscription(String, C.OBJECT_INFO, self._on_info, C.LATCHED_QOS)
        self.node.create_subscription(PushEpisode, C.EPISODES, self.episodes.append, C.EPISODE_QOS)
        self.node.create_subscription(String, C.MODEL_UPDATE, self._on_model, C.LATCHED_QOS)
        self._thread = threading.Thread(target=self._spin, name="suite-client", daemon=True)
        self._running = True
        self._thread.start()

    def _spin(self) -> None:
        while self._running:
            try:
                self._executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self._running:
                    raise
                return

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=2.0)
        self._executor.remove_node(self.node)
        self.node.destroy_node()

    def __enter__(self) -> SuiteClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state -----------------------------------------------------------------------------
    def _on_object(self, msg: PoseStamped) -> None:
        p, q = pose_arrays(msg.pose)
        self._object = (p, q, time.monotonic())

    def _on_model(self, msg: String) -> None:
        self.model_updates.append(json.loads(msg.data))

    def _on_info(self, msg: String) -> None:
        self.object_info = json.loads(msg.data)

    def object_pose(
        self, *, timeout: float = 5.0, newer_than: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The latest object pose the rig reported (received after ``newer_than`` monotonic s)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            seen = self._object
            if seen is not None and (newer_than is None or seen[2] > newer_than):
                return seen[0], seen[1]
            time.sleep(0.02)
        raise CallError(
            f"no object pose on {C.OBJECT_POSE} within {timeout:g} s (is the arm driver running?)"
        )

    def object_shape(self, *, timeout: float = 5.0) -> tuple[str, Shape]:
        deadline = time.monotonic() + timeout
        while self.object_info is None and time.monotonic() < deadline:
            time.sleep(0.02)
        if self.object_info is None:
            raise CallError(f"no object info on {C.OBJECT_INFO} within {timeout:g} s")
        return str(self.object_info["object_id"]), shape_from_dict(self.object_info["shape"])

    # -- calls -----------------------------------------------------------------------------
    def wait_for(
        self, *, services: Sequence[str] = ("predict", "push"), timeout: float = 30.0
    ) -> None:
        """Wait until the named endpoints (predict, push, reset, load, list, retrain) exist."""
        clients: dict[str, Any] = {
            "predict": self.predict_client,
            "predict_many": self.predict_many_client,
            "reset": self.reset_client,
            "load": self.load_client,
            "list": self.list_client,
            "retrain": self.retrain_client,
            "stop": self.stop_client,
        }
        deadline = time.monotonic() + timeout
        for name in services:
            left = max(0.0, deadline - time.monotonic())
            ok = (
                self.push_client.wait_for_server(timeout_sec=left)
                if name == "push"
                else clients[name].wait_for_service(timeout_sec=left)
            )
            if not ok:
                raise CallError(f"'{name}' not available within {timeout:g} s")

    @staticmethod
    def _wait(future: Any, timeout: float, what: str) -> Any:
        done = threading.Event()
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(timeout):
            future.cancel()
            raise CallError(f"{what}: no answer within {timeout:g} s")
        return future.result()

    def _in_executor(self, make_future: Any, timeout: float, what: str) -> Any:
        """Send from the executor's thread and wait here: rclpy's clients register a request
        after sending it, so a reply handled by the spinning thread in between would be lost."""

        async def send() -> Any:
            return await make_future()

        return self._wait(self._executor.create_task(send), timeout, what)

    def _send_goal(self, client: Any, goal: Any, what: str, **kwargs: Any) -> Any:
        """Send an action goal; returns its goal handle.  A request without an answer within
        ``GOAL_WAIT_S`` is sent again as a new goal, up to ``GOAL_ATTEMPTS`` times: rmw_fastrtps gives
        up sending a response after 100 ms when the server has not yet matched this (new) client's
        response reader, and rclpy's action server then drops the goal without executing it
        (``ActionServer._execute_goal_request``).  A goal whose answer was only late (its server
        stalled) does execute, and both servers refuse a second goal as busy while one runs."""
        return self._attempts(lambda: client.send_goal_async(goal, **kwargs), GOAL_WAIT_S, what, GOAL_ATTEMPTS)

    def _attempts(self, make_future: Any, wait: float, what: str, attempts: int) -> Any:
        """``make_future`` sent from the executor's thread and waited for ``wait`` s, up to ``attempts``
        times while there is no answer; the last attempt's CallError is raised."""
        for k in range(attempts):
            try:
                return self._in_executor(make_future, wait, what)
            except CallError:
                if k == attempts - 1:
                    raise
        raise CallError(f"{what}: no attempts made")

    def _call(self, client: Any, request: Any, timeout: float, what: str, attempts: int = 1) -> Any:
        """Call a service; with ``attempts > 1`` an unanswered request is sent again (for
        idempotent calls: a server that just restarted may not have matched us yet, and a
        request sent before that is lost)."""
        if not client.wait_for_service(timeout_sec=min(timeout, 10.0)):
            raise CallError(f"{what}: service {client.srv_name} not available")
        return self._attempts(lambda: client.call_async(request), timeout / attempts, what, attempts)

    def predict(
        self,
        *,
        push: StraightPush | None = None,
        finger_path: tuple[Any, Any, Any] | None = None,
        initial_pose: tuple[ArrayLike, ArrayLike] | None = None,
        object_id: str = "",
        horizon: int = 0,
        model_name: str = "",
        timeout: float = 30.0,
        attempts: int = 1,
    ) -> PredictPush.Response:
        """Ask the predictor. ``finger_path`` is (stamps, pos, quat); ``initial_pose`` None: the
        predictor uses the object pose it saw last."""
        req = PredictPush.Request(object_id=object_id, model_name=model_name, horizon=int(horizon))
        if initial_pose is not None:
            req.initial_object_pose = pose_stamped(initial_pose[0], initial_pose[1], time.time())
        if push is not None:
            req.push = push_parameters(push.start, push.end, push.duration)
        if finger_path is not None:
            t, p, q = finger_path
            req.finger_path = path_msg(p, q, t)
        return self._call(self.predict_client, req, timeout, "predict", attempts)

    def predict_many(
        self,
        *,
        pushes: Sequence[StraightPush] = (),
        finger_paths: Sequence[tuple[Any, Any, Any]] = (),
        initial_pose: tuple[ArrayLike, ArrayLike] | None = None,
        samples: int = 0,
        goal: ArrayLike | None = None,
        object_id: str = "",
        candidate_object_ids: Sequence[str] = (),
        horizon: int = 0,
        model_name: str = "",
        timeout: float = 60.0,
    ) -> PredictPushes.Response:
        """Ask the predictor about several candidate pushes at once (PredictPushes); ``goal`` is a
        position (table frame) to rank them by."""
        req = PredictPushes.Request(
            object_id=object_id,
            model_name=model_name,
            horizon=int(horizon),
            samples=int(samples),
            candidate_object_ids=list(candidate_object_ids),
        )
        if initial_pose is not None:
            req.initial_object_pose = pose_stamped(initial_pose[0], initial_pose[1], time.time())
        req.pushes = [push_parameters(p.start, p.end, p.duration) for p in pushes]
        req.finger_paths = [path_msg(p, q, t) for t, p, q in finger_paths]
        if goal is not None:
            req.goal = pose_stamped(goal, (0.0, 0.0, 0.0, 1.0), time.time())
        return self._call(self.predict_many_client, req, timeout, "predict_many")

    def push(
        self,
        start: ArrayLike,
        end: ArrayLike,
        duration: float,
        *,
        frame_id: str = C.TABLE_FRAME,
        timeout: float = 120.0,
    ) -> ExecutePush.Result:
        """Execute a straight push through the action; returns its result."""
        s, e = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        goal = ExecutePush.Goal(duration=float(duration), frame_id=frame_id)
        goal.start = Point(x=float(s[0]), y=float(s[1]), z=float(s[2]))
        goal.end = Point(x=float(e[0]), y=float(e[1]), z=float(e[2]))
        if not self.push_client.wait_for_server(timeout_sec=10.0):
            raise CallError(f"push: action {C.EXECUTE_PUSH} not available")
        handle = self._send_goal(self.push_client, goal, "push (goal)")
        if not handle.accepted:
            raise CallError("push: goal rejected by the arm driver")
        return self._in_executor(handle.get_result_async, timeout, "push").result

    def reset_object(self, *, timeout: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
        """Fake rig only: place the object anew; returns its settled pose."""
        res = self._call(self.reset_client, Trigger.Request(), timeout, "reset_object")
        if not res.success:
            raise CallError(f"reset_object: {res.message}")
        d = json.loads(res.message)
        return np.asarray(d["position"]), np.asarray(d["orientation"])

    def stop(self, *, timeout: float = 5.0) -> str:
        return str(self._call(self.stop_client, Trigger.Request(), timeout, "stop").message)

    def load_model(self, name: str, *, timeout: float = 30.0) -> LoadModel.Response:
        return self._call(self.load_client, LoadModel.Request(name=name), timeout, "load_model")

    def list_models(self, *, timeout: float = 10.0) -> ListModels.Response:
        return self._call(self.list_client, ListModels.Request(), timeout, "list_models")

    def retrain(
        self, *, wait: bool = True, predictors: Sequence[str] = (), timeout: float = 120.0
    ) -> Retrain.Response:
        return self._call(
            self.retrain_client,
            Retrain.Request(predictors=list(predictors), wait=wait),
            timeout,
            "retrain",
        )

    def push_to_goal(
        self,
        x: float,
        y: float,
        *,
        yaw: float | None = None,
        tol_pos: float = 0.0,
        tol_yaw: float = 0.0,
        budget: int = 0,
        timeout: float = 600.0,
        cancel: threading.Event | None = None,
    ) -> tuple[Any, list[Any]]:
        """Send a PushToGoal goal to the planner node; returns its result and the feedback messages
        received (one per push; feedback may not all arrive before the result).  Setting
        ``cancel`` cancels the goal (the planner stops the arm and answers ``cancelled``)."""
        from pushpredict_interfaces.action import PushToGoal

        if getattr(self, "_goal_client", None) is None:
            self._goal_client = ActionClient(self.node, PushToGoal, C.PUSH_TO_GOAL)
        client = self._goal_client
        if not client.wait_for_server(timeout_sec=min(timeout, 10.0)):
            raise CallError(f"push_to_goal: action {C.PUSH_TO_GOAL} not available (is the planner running?)")
        goal = PushToGoal.Goal(x=float(x), y=float(y), yaw=float(yaw or 0.0), use_yaw=yaw is not None,
                               tol_pos=float(tol_pos), tol_yaw=float(tol_yaw), budget=int(budget))
        feedback: list[Any] = []
        handle = self._send_goal(client, goal, "push_to_goal (goal)",
                                 feedback_callback=lambda m: feedback.append(m.feedback))
        if not handle.accepted:
            raise CallError("push_to_goal: goal rejected by the planner")
        finished = threading.Event()
        if cancel is not None:
            def watch() -> None:  # send the cancel request once ``cancel`` is set, unless the goal ended
                while not finished.is_set():
                    if cancel.wait(0.05):
                        self._in_executor(handle.cancel_goal_async, 10.0, "push_to_goal (cancel)")
                        return

            threading.Thread(target=watch, name="push-to-goal-cancel", daemon=True).start()
        try:
            return self._in_executor(handle.get_result_async, timeout, "push_to_goal").result, feedback
        finally:
            finished.set()
