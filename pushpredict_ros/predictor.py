"""Node ``predictor``: serve PredictPush with the loaded model, swap models without dropping calls.

``/pushpredict/predict_push`` (PredictPush) rolls the active model out along the planned finger
trajectory (``finger_path``, a nav_msgs/Path in ``table``, resampled at ``rate`` Hz, or a
straight ``push`` given by its parameters, with the arm driver's 1 s rest at both ends) for
``horizon`` steps (0: the whole push, 150 for the protocol's 10 s). The answer's path holds
``horizon + 1`` object poses, pose 0 being the initial one; it is also published as
``/pushpredict/predicted_path`` (nav_msgs/Path), ``/pushpredict/prediction`` (Prediction) and
``/pushpredict/prediction_markers`` (MarkerArray of object outlines along the trajectory).

Bad requests get ``success=false`` and the reason: empty or non-monotonic trajectory, NaN,
unknown frame or object, horizon < 0 or above ``max_horizon`` (a finger path or push whose
duration needs more steps than ``max_horizon`` too, unless ``horizon`` bounds it), a position
farther than ``workspace_radius`` from the table origin, a push longer than that or lasting
more than ``max_push_duration``, a path of more than ``max_path_poses`` poses. Before any model
is trained the ``fallback`` baseline (``attached``) answers and the message says so. No request
can stop the node: an unexpected error is answered as a refusal (``internal error: ...``).

``initial_object_pose`` is "not given" (the object pose seen last on ``object_pose_topic`` is
used, and the message says so) when its ``header.frame_id`` is empty and the pose is the
default one (what a default-built request holds: position 0, quaternion w = 1), or when its
quaternion is all zero. A given pose must name the frame ``table``.

``/pushpredict/predict_pushes`` (PredictPushes) predicts N candidate pushes (finger paths or push
parameters) from one initial pose in one batched rollout, with the per-step spread of ``samples``
sampled rollouts per candidate (KDEF/KDE predictors; others answer without a spread and say so)
and, given a goal, each candidate's final distance to it; ``/pushpredict/candidate_markers``
(MarkerArray) shows the candidates' predicted paths coloured from green (nearest the goal) to red.
N is at most ``max_candidates`` (64) and the samples at most ``max_samples`` (16); N = 0, NaN,
candidates of different objects and the single-push refusals above (per candidate) are refused
with the reason.

``/pushpredict/load_model`` (LoadModel) loads a model by its *name* in ``model_dir`` (a
generation folder ``model_NNNN`` or a ``.npz`` file there; paths are refused), within the
model file limits of :mod:`pushpredict_core.modelfile`; ``/pushpredict/list_models``
(ListModels). A model is loaded outside the lock and swapped in under it; services run in a
reentrant callback group on a multi-threaded executor with a deep request queue
(:data:`~pushpredict_ros.common.SERVICE_QOS`), so predictions continue while a model loads and
a burst of concurrent calls is answered rather than dropped.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMsg
from pushpredict_interfaces.msg import Prediction
from pushpredict_interfaces.srv import ListModels, LoadModel, PredictPush, PredictPushes
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from std_msgs.msg import Header, String
from visualization_msgs.msg import MarkerArray

from pushpredict_core.episode import interpolate_poses
from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.predictors import make_predictor
from pushpredict_core.predictors.base import Predictor, get_predictor_class
from pushpredict_core.push import RECORD_HZ, STILL_S, planned_finger_path
from pushpredict_core.rollout import sampled_rollouts, spread
from pushpredict_core.shapes import Shape, default_shape, shape_from_dict
from pushpredict_ros import common as C
from pushpredict_ros.conversions import (
    candidate_markers,
    outline_markers,
    path_arrays,
    path_msg,
    pose_arrays,
    pose_msg,
    push_from_parameters,
    sec_to_stamp,
    stamp_to_sec,
)
from pushpredict_ros.model_store import (
    ALL_OBJECTS,
    generations,
    latest_generation,
    load_generation,
)
from pushpredict_ros.params import (
    NodeConfig,
    check_count,
    check_number,
    check_text,
    declare_config,
    setting,
    watch_config,
)

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
#: Most model files a generation folder may hold.
MAX_MODELS_PER_GENERATION = 64


#: Largest seed: ``seed + 1`` seeds the sampled rollouts and must stay an int64.
MAX_SEED = 2**63 - 2


@dataclass(frozen=True)
class PredictorConfig(NodeConfig):
    """The predictor's parameters (``runtime`` ones may change while it serves).

    Limits, the default object, the fallback baseline, the seed and the drawing of markers
    apply from the next request on; which model answers is changed with ``load_model``, and
    the step rate is the models' own (both read at start-up).
    """

    model_dir: str = setting(
        "out/ros/models", "folder of model generations model_NNNN/",
        fixed="load_model loads models by name from this folder",
    )
    model: str = setting(
        "", "model to load at start ('' = newest in model_dir)",
        fixed="load another model with the load_model service",
    )
    predictor: str = setting(
        "", "which predictor of a generation answers ('' = its first)",
        fixed="applies when a model loads; a request's model_name picks a predictor per call",
    )
    fallback: str = setting("attached", "baseline before any model: 'attached' or 'static'", runtime=True)
    object_id: str = setting("box", "object of requests that name none", runtime=True)
    max_horizon: int = setting(3000, "largest accepted horizon (steps)", runtime=True)
    workspace_radius: float = setting(
        2.0, "m: positions farther from the table origin are refused", runtime=True
    )
    max_push_duration: float = setting(600.0, "s: longest push (motion time) accepted", runtime=True)
    max_path_poses: int = setting(10000, "most poses of a request's finger_path", runtime=True)
    rate: float = setting(RECORD_HZ, "Hz: prediction step rate", fixed="the step rate the models were trained at")
    still_time: float = setting(
        STILL_S, "s the finger rests at both ends of a push given by parameters", runtime=True
    )
    seed: int = setting(0, "seed of the predictors' sampling", runtime=True)
    marker_every: int = setting(15, "steps between drawn object outlines", runtime=True)
    max_candidates: int = setting(64, "most candidate pushes of one PredictPushes request", runtime=True)
    max_samples: int = setting(
        16, "most sampled rollouts per candidate of a PredictPushes request", runtime=True
    )
    object_pose_topic: str = setting(
        C.OBJECT_POSE, "input topic, object PoseStamped (used when a request has no initial pose)"
    )

    def check(self) -> PredictorConfig:
        check_text("model_dir", self.model_dir)
        if self.fallback not in ("static", "attached"):
            raise ValidationError(f"fallback: '{self.fallback}' must be 'static' or 'attached'")
        check_text("object_id", self.object_id, max_len=200)
        check_count("max_horizon", self.max_horizon, 1, 1_000_000)
        check_number("workspace_radius", self.workspace_radius, 0.0, 100.0, lo_open=True)
        check_number("max_push_duration", self.max_push_duration, 0.0, 86400.0, lo_open=True)
        check_count("max_path_poses", self.max_path_poses, 2, 1_000_000)
        check_number("rate", self.rate, 0.0, 1000.0, lo_open=True)
        check_number("still_time", self.still_time, 0.0, 60.0)
        check_count("seed", self.seed, 0, MAX_SEED)
        check_count("marker_every", self.marker_every, 1, 1_000_000)
        check_count("max_candidates", self.max_candidates, 1, 4096)
        check_count("max_samples", self.max_samples, 0, 256)
        check_text("object_pose_topic", self.object_pose_topic)
        return self


@dataclass(frozen=True)
class ActiveModel:
    """A loaded generation: its name, predictors by name and the one that answers."""

    name: str
    models: dict[str, Predictor]
    default: str
    baseline: bool = False


@dataclass(frozen=True)
class Query:
    """A validated request: finger poses ``(T+1, 3/4)``, initial object pose, stamps, object."""

    finger_pos: np.ndarray
    finger_quat: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    t0: float
    object_id: str
    #: The initial pose is the object pose seen last (the request gave none).
    seen: bool = False


@dataclass(frozen=True)
class BatchQuery:
    """A validated PredictPushes request: finger poses ``(N, T+1, 3/4)`` of the candidates, the
    initial object pose, stamp, object, sampled rollouts per candidate and the goal position."""

    finger_pos: np.ndarray
    finger_quat: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    t0: float
    object_id: str
    seen: bool
    samples: int
    goal: np.ndarray | None


def _kind(model: str) -> str:
    """The predictor of a model name: ``KDEF-GA@rect1`` -> ``KDEF-GA``."""
    return model.split("@", 1)[0]


def _baseline(name: str, object_id: str, shape: Shape) -> Predictor:
    """A data-free baseline (``static``/``attached``) for ``object_id``, without training."""
    cls = get_predictor_class(name)
    meta = {
        "predictor": name,
        "settings": make_predictor(name).get_settings(),
        "object_id": object_id,
        "shape": shape.to_dict(),
        "state": {},
    }
    return cls.from_state({}, meta)


class PredictorNode(Node):
    """The predictor node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("predictor", **kwargs)
        self.config = declare_config(self, PredictorConfig)
        cfg = self.config
        watch_config(self, lambda: self.config, self._apply)
        self.model_dir = Path(cfg.model_dir)
        self._lock = threading.Lock()
        self._active: ActiveModel | None = None
        self._shapes: dict[str, Shape] = {}
        self._object_pose: tuple[np.ndarray, np.ndarray, float] | None = None
        self.served = 0
        group = ReentrantCallbackGroup()
        for srv, name, cb in (
            (PredictPush, C.PREDICT_PUSH, self._on_predict),
            (PredictPushes, C.PREDICT_PUSHES, self._on_predict_many),
            (LoadModel, C.LOAD_MODEL, self._on_load),
            (ListModels, C.LIST_MODELS, self._on_list),
        ):
            self.create_service(srv, name, cb, qos_profile=C.SERVICE_QOS, callback_group=group)
        state = MutuallyExclusiveCallbackGroup()
        self.create_subscription(
            PoseStamped,
            cfg.object_pose_topic,
            self._on_object_pose,
            C.STATE_QOS,
            callback_group=state,
        )
        self.create_subscription(
            String, C.OBJECT_INFO, self._on_object_info, C.LATCHED_QOS, callback_group=state
        )
        self.pub_path = self.create_publisher(PathMsg, C.PREDICTED_PATH, C.PREDICTION_QOS)
        self.pub_pred = self.create_publisher(Prediction, C.PREDICTION, C.PREDICTION_QOS)
        self.pub_markers = self.create_publisher(
            MarkerArray, C.PREDICTION_MARKERS, C.PREDICTION_QOS
        )
        self.pub_candidates = self.create_publisher(
            MarkerArray, C.CANDIDATE_MARKERS, C.PREDICTION_QOS
        )
        start = cfg.model or latest_generation(self.model_dir)
        if start:
            try:
                self.load(str(start), allow_path=True)
            except PushPredictError as exc:
                self.get_logger().error(
                    f"model {start}: not loaded ({exc}); using the {self.config.fallback} baseline"
                )
        with self._lock:
            active = self._active
        self.get_logger().info(
            f"serving {C.PREDICT_PUSH} with "
            + (f"model {active.name}" if active else f"the {self.config.fallback} baseline")
        )

    def _apply(self, cfg: PredictorConfig) -> None:
        """A checked run-time change of the parameters (:func:`watch_config`): requests read the
        new values from then on (each check reads its limit once)."""
        self.config = cfg

    # -- inputs ----------------------------------------------------------------------------
    def _on_object_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id in ("", C.TABLE_FRAME):
            p, q = pose_arrays(msg.pose)
            n = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else 0.0
            if not (np.all(np.isfinite(p)) and abs(n - 1.0) <= 1e-3):
                return  # not a pose (NaN, non-unit quaternion): keep the last good one
            if float(np.linalg.norm(p)) > self.config.workspace_radius:
                return
            self._object_pose = (p, q / n, stamp_to_sec(msg.header.stamp))

    def _on_object_info(self, msg: String) -> None:
        try:
            info = json.loads(msg.data)
            self._shapes[str(info["object_id"])] = shape_from_dict(info["shape"])
        except (ValueError, KeyError, TypeError, PushPredictError) as exc:
            self.get_logger().warning(f"object info ignored: {exc}")

    # -- models ----------------------------------------------------------------------------
    def resolve(self, name: str, *, allow_path: bool = False) -> Path:
        """A model name (generation folder or ``.npz`` in ``model_dir``) -> the path to load.

        Requests give names only; ``allow_path`` (the ``model`` parameter, set by whoever starts
        the node) also accepts a path.
        """
        if allow_path and Path(name).exists():
            return Path(name)
        if (
            not name
            or len(name) > 255
            or name != Path(name).name
            or "\\" in name
            or name.startswith(".")
        ):
            raise ValidationError(
                f"model '{name}': give the name of a model in model_dir (e.g. model_0003), not a path"
            )
        q = self.model_dir / name
        if not q.exists():
            raise ValidationError(f"model '{name}': no model of that name in {self.model_dir}")
        try:
            q.resolve().relative_to(self.model_dir.resolve())
        except ValueError as exc:
            raise ValidationError(f"model '{name}': links outside {self.model_dir}") from exc
        if q.is_dir() and len(list(q.glob("*.npz"))) > MAX_MODELS_PER_GENERATION:
            raise ValidationError(
                f"model '{name}': more than {MAX_MODELS_PER_GENERATION} model files"
            )
        return q

    def load(self, name: str, *, allow_path: bool = False) -> ActiveModel:
        """Load a generation and make it active (loading outside the lock, swap under it)."""
        path = self.resolve(name, allow_path=allow_path)
        models = load_generation(path)
        prefer = self.config.predictor
        kinds = [n for n in models if _kind(n) == prefer]
        default = prefer if prefer in models else (kinds or list(models))[0]
        active = ActiveModel(path.name, models, default)
        with self._lock:
            self._active = active
        self.get_logger().info(f"model {path} active ({default}; predictors {sorted(models)})")
        return active

    def _on_load(self, req: LoadModel.Request, resp: LoadModel.Response) -> LoadModel.Response:
        try:
            active = self.load(req.name)
            resp.success, resp.message = True, f"model {active.name} active ({active.default})"
        except PushPredictError as exc:
            resp.success, resp.message = False, str(exc)
        except Exception as exc:  # a request never stops the node
            self.get_logger().error(f"load_model '{req.name[:100]}': {type(exc).__name__}: {exc}")
            resp.success, resp.message = False, f"internal error: {type(exc).__name__}: {exc}"
        return resp

    def _on_list(self, _req: ListModels.Request, resp: ListModels.Response) -> ListModels.Response:
        with self._lock:
            active = self._active
        names, kinds = [], []
        for gen in generations(self.model_dir):
            names.append(gen.name)
            kinds.append(",".join(sorted(p.stem for p in gen.glob("*.npz"))))
        if active is not None and active.name not in names:
            names.append(active.name)
            kinds.append(",".join(sorted(active.models)))
        resp.names, resp.predictors = names, kinds
        resp.active = active.name if active is not None else ""
        resp.success = True
        resp.message = f"{len(names)} model(s)" + (
            "" if active else f"; none active: {self.config.fallback} baseline"
        )
        return resp

    def _choose(self, model_name: str, object_id: str) -> tuple[Predictor, str]:
        """The predictor that answers and a description for the response message.

        A generation may hold one model per object (``KDEF-GA@rect1``) and one over all objects
        (``KDEF-GA@all``): the object's own model answers, else the one over all objects (for
        the object's shape), else the ``fallback`` baseline.
        """
        with self._lock:
            active = self._active
        if model_name:
            if active is not None and model_name in active.models:
                return active.models[model_name], f"model {active.name}/{model_name}"
            if active is not None and model_name == active.name:
                picked = self._pick(active, _kind(active.default), object_id)
                return picked or (
                    active.models[active.default], f"model {active.name}/{active.default}"
                )
            if active is not None:
                picked = self._pick(active, model_name, object_id)
                if picked is not None:
                    return picked
            if model_name in ("static", "attached"):
                return _baseline(
                    model_name, object_id, self._shape(object_id)
                ), f"baseline '{model_name}'"
            raise ValidationError(f"model_name: unknown model '{model_name[:100]}'")
        if active is not None:
            picked = self._pick(active, _kind(active.default), object_id)
            if picked is not None:
                return picked
        fallback = self.config.fallback
        return (
            _baseline(fallback, object_id, self._shape(object_id)),
            f"no trained model for '{object_id}' yet: baseline '{fallback}'",
        )

    def _pick(
        self, active: ActiveModel, kind: str, object_id: str
    ) -> tuple[Predictor, str] | None:
        """The model of predictor ``kind`` for ``object_id`` in ``active``, or None."""
        for name, m in active.models.items():
            if _kind(name) == kind and m.object_id_ == object_id:
                return m, f"model {active.name}/{name}"
        mixed = f"{kind}@{ALL_OBJECTS}"
        if mixed in active.models:
            m = active.models[mixed]
            own = object_id in m.trained_objects()
            return m.for_shape(object_id, self._shape(object_id)), (
                f"model {active.name}/{mixed}"
                + ("" if own else f" (over all objects; no model of '{object_id}' itself)")
            )
        return None

    def _shape(self, object_id: str) -> Shape:
        with self._lock:
            active = self._active
        if active is not None:
            for m in active.models.values():
                if m.object_id_ == object_id:
                    return m.shape_
        if object_id in self._shapes:
            return self._shapes[object_id]
        try:
            return default_shape(object_id)
        except ValidationError as exc:
            raise ValidationError(f"object_id: unknown object '{object_id}'") from exc

    # -- requests --------------------------------------------------------------------------
    def _check_position(self, p: np.ndarray, what: str) -> None:
        a = np.atleast_2d(p)
        big = float(np.max(np.abs(a)))  # first, so that the norm cannot overflow
        radius = self.config.workspace_radius
        r = big if big > radius else float(np.max(np.linalg.norm(a, axis=-1)))
        if r > radius:
            raise ValidationError(
                f"{what}: {r:.4g} m from the table origin, beyond workspace_radius {radius:g} m"
            )

    def _initial_pose(self, ip: PoseStamped) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """Initial object pose, its stamp and whether it is the pose seen last."""
        op, oq = pose_arrays(ip.pose)
        if not (np.all(np.isfinite(op)) and np.all(np.isfinite(oq))):
            raise ValidationError("initial_object_pose: contains NaN or inf")
        frame = ip.header.frame_id
        default = not np.any(op) and (not np.any(oq) or np.array_equal(oq, IDENTITY))
        if np.linalg.norm(oq) < 1e-9 or (frame == "" and default):  # not given
            seen = self._object_pose
            if seen is None:
                raise ValidationError(
                    "initial_object_pose: not given and no object pose received yet"
                )
            return seen[0], seen[1], seen[2], True
        if frame == "":
            raise ValidationError(
                "initial_object_pose: a pose with an empty frame_id; set frame_id 'table' "
                "(empty frame and default pose: the object pose seen last)"
            )
        if frame != C.TABLE_FRAME:
            raise ValidationError(
                f"initial_object_pose: unknown frame '{frame[:100]}' (expected 'table')"
            )
        if abs(np.linalg.norm(oq) - 1.0) > 1e-3:
            raise ValidationError(
                f"initial_object_pose: orientation is not a unit quaternion "
                f"(norm {np.linalg.norm(oq):.4g})"
            )
        self._check_position(op, "initial_object_pose")
        return op, oq / np.linalg.norm(oq), stamp_to_sec(ip.header.stamp), False

    def parse(self, req: PredictPush.Request) -> Query:
        """Validate a request into a :class:`Query`; raises ValidationError with the reason."""
        if req.horizon < 0:
            raise ValidationError(f"horizon: must be >= 0 (0 = default), got {req.horizon}")
        max_horizon = self.config.max_horizon
        if req.horizon > max_horizon:
            raise ValidationError(f"horizon: {req.horizon} steps is above max_horizon {max_horizon}")
        if len(req.object_id) > 200 or len(req.model_name) > 255:
            raise ValidationError("object_id / model_name: too long")
        object_id = req.object_id or self.config.object_id
        self._shape(object_id)
        op, oq, t0, seen = self._initial_pose(req.initial_object_pose)
        if req.finger_path.poses:
            fp, fq = self._finger_from_path(req.finger_path, req.horizon)
        elif req.push.length != 0 or req.push.duration != 0:
            fp, fq = self._finger_from_push(req.push, req.horizon)
        else:
            raise ValidationError("finger_path: empty trajectory and no push parameters given")
        return Query(fp, fq, op, oq, t0, object_id, seen)

    def _finger_from_push(self, msg: Any, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        push = push_from_parameters(msg, still=cfg.still_time)
        if push.duration > cfg.max_push_duration:
            raise ValidationError(
                f"push.duration: {push.duration:.4g} s is above max_push_duration "
                f"{cfg.max_push_duration:g} s"
            )
        self._check_position(push.start, "push.start")
        self._check_position(push.end, "push: end point (start + length * direction)")
        h = horizon or self._steps(push.total, "push (1 + duration + 1 s)")
        fp = planned_finger_path(push, h, cfg.rate)
        return fp, np.tile(IDENTITY, (h + 1, 1))

    def parse_many(self, req: PredictPushes.Request) -> BatchQuery:
        """Validate a PredictPushes request; raises ValidationError with the reason."""
        paths, pushes = list(req.finger_paths), list(req.pushes)
        if paths and pushes:
            raise ValidationError("candidates: give finger_paths or pushes, not both")
        n = len(paths) or len(pushes)
        if n == 0:
            raise ValidationError("candidates: none given (N = 0); give finger_paths or pushes")
        cfg = self.config
        if n > cfg.max_candidates:
            raise ValidationError(f"candidates: {n} given, above max_candidates {cfg.max_candidates}")
        if not 0 <= req.samples <= cfg.max_samples:
            raise ValidationError(
                f"samples: must be in [0, max_samples {cfg.max_samples}], got {req.samples}"
            )
        if req.horizon < 0 or req.horizon > cfg.max_horizon:
            raise ValidationError(
                f"horizon: must be in [0, max_horizon {cfg.max_horizon}] (0 = the longest "
                f"candidate), got {req.horizon}"
            )
        if len(req.object_id) > 200 or len(req.model_name) > 255:
            raise ValidationError("object_id / model_name: too long")
        object_id = req.object_id or cfg.object_id
        ids = list(req.candidate_object_ids)
        if ids:
            if len(ids) != n:
                raise ValidationError(
                    f"candidate_object_ids: {len(ids)} given for {n} candidates"
                )
            names = sorted({i[:100] for i in ids})
            if len(names) > 1 or (req.object_id and names[0] != req.object_id):
                raise ValidationError(
                    f"candidate_object_ids: mixed objects {names[:5]}"
                    + (f" (object_id '{req.object_id[:100]}')" if req.object_id else "")
                    + "; one call predicts pushes of one object"
                )
            object_id = req.object_id or ids[0]
        self._shape(object_id)
        op, oq, t0, seen = self._initial_pose(req.initial_object_pose)
        goal = self._goal(req.goal)

        def one(i: int, h: int) -> tuple[np.ndarray, np.ndarray]:
            try:
                if paths:
                    return self._finger_from_path(paths[i], h)
                return self._finger_from_push(pushes[i], h)
            except ValidationError as exc:
                raise ValidationError(f"candidate {i}: {exc}") from exc

        first = [one(i, req.horizon) for i in range(n)]
        h = req.horizon or max(f[0].shape[0] - 1 for f in first)
        fingers = first if req.horizon else [one(i, h) for i in range(n)]
        fp = np.stack([f[0] for f in fingers])
        fq = np.stack([f[1] for f in fingers])
        return BatchQuery(fp, fq, op, oq, t0, object_id, seen, int(req.samples), goal)

    def _goal(self, goal: PoseStamped) -> np.ndarray | None:
        if goal.header.frame_id == "":
            return None
        if goal.header.frame_id != C.TABLE_FRAME:
            raise ValidationError(
                f"goal: unknown frame '{goal.header.frame_id[:100]}' (expected 'table'; "
                "empty: no goal)"
            )
        p, q = pose_arrays(goal.pose)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValidationError("goal: contains NaN or inf")
        self._check_position(p, "goal")
        return p

    def _steps(self, duration: float, what: str) -> int:
        """Steps covering ``duration`` s at ``rate`` (at least 1), within ``max_horizon``."""
        cfg = self.config
        steps = duration * cfg.rate
        if not steps <= cfg.max_horizon + 1e-9:
            raise ValidationError(
                f"{what}: {duration:.4g} s is {steps:.4g} steps at {cfg.rate:g} Hz, above "
                f"max_horizon {cfg.max_horizon} (give a horizon to predict its start)"
            )
        return max(1, int(np.floor(steps + 1e-9)))

    def _finger_from_path(self, path: PathMsg, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        limit = self.config.max_path_poses
        if len(path.poses) > limit:
            raise ValidationError(f"finger_path: {len(path.poses)} poses, above max_path_poses {limit}")
        arr = path_arrays(path)
        bad = sorted({f[:100] for f in arr.frames if f not in ("", C.TABLE_FRAME)})
        if bad:
            raise ValidationError(f"finger_path: unknown frame(s) {bad[:5]} (expected 'table')")
        if not (
            np.all(np.isfinite(arr.pos))
            and np.all(np.isfinite(arr.quat))
            and np.all(np.isfinite(arr.stamps))
        ):
            raise ValidationError("finger_path: contains NaN or inf")
        if arr.stamps.size < 2:
            raise ValidationError(f"finger_path: {arr.stamps.size} pose(s), at least 2 needed")
        d = np.diff(arr.stamps)
        if np.any(d <= 0):
            i = int(np.flatnonzero(d <= 0)[0]) + 1
            raise ValidationError(
                f"finger_path: stamps not strictly increasing at pose {i} (non-monotonic)"
            )
        n = np.linalg.norm(arr.quat, axis=1)
        if np.any(np.abs(n - 1.0) > 1e-3):
            raise ValidationError(
                f"finger_path: pose {int(np.argmax(np.abs(n - 1.0)))} orientation is not a "
                "unit quaternion"
            )
        self._check_position(arr.pos, "finger_path")
        duration = float(arr.stamps[-1] - arr.stamps[0])
        h = horizon or self._steps(duration, "finger_path")
        grid = np.minimum(
            arr.stamps[0] + np.arange(h + 1) / self.config.rate, arr.stamps[-1]
        )  # then hold the last pose
        return interpolate_poses(arr.stamps, arr.pos, arr.quat / n[:, None], grid)

    def _on_predict(
        self, req: PredictPush.Request, resp: PredictPush.Response
    ) -> PredictPush.Response:
        t_start = time.perf_counter()
        try:
            seed = self.config.seed
            q = self.parse(req)
            model, what = self._choose(req.model_name, q.object_id)
            pos, quat, conf = model.rollout(
                q.finger_pos,
                q.finger_quat,
                q.object_pos,
                q.object_quat,
                rng=np.random.default_rng(seed),
            )
        except Exception as exc:  # a request never stops the node
            return self._refused(resp, exc, "predict_push", t_start)
        pos, quat, conf = pos[0], quat[0], conf[0]
        stamps = q.t0 + np.arange(pos.shape[0]) / self.config.rate
        resp.predicted_path = path_msg(pos, quat, stamps)
        resp.confidence = [float(c) for c in conf]
        resp.success = True
        resp.compute_time = time.perf_counter() - t_start
        resp.message = f"{what}: {pos.shape[0] - 1} steps" + (
            "; initial pose: the object pose seen last" if q.seen else ""
        )
        self.served += 1
        try:
            self._publish(resp, model, q, pos, quat, what)
        except Exception as exc:  # the answer stands even if publishing fails
            self.get_logger().error(f"publishing the prediction: {type(exc).__name__}: {exc}")
        return resp

    def _refused(self, resp: Any, exc: Exception, what: str, t_start: float) -> Any:
        """``resp`` as a refusal: a bad request's reason, or ``internal error: ...`` (logged)."""
        if isinstance(exc, PushPredictError):
            resp.message = str(exc)
        else:
            self.get_logger().error(f"{what}: {type(exc).__name__}: {exc}")
            resp.message = f"internal error: {type(exc).__name__}: {str(exc)[:200]}"
        resp.success = False
        resp.compute_time = time.perf_counter() - t_start
        return resp

    def _on_predict_many(
        self, req: PredictPushes.Request, resp: PredictPushes.Response
    ) -> PredictPushes.Response:
        t_start = time.perf_counter()
        resp.best = -1
        note = ""
        try:
            seed = self.config.seed
            q = self.parse_many(req)
            model, what = self._choose(req.model_name, q.object_id)
            n = q.finger_pos.shape[0]
            op = np.tile(q.object_pos, (n, 1))
            oq = np.tile(q.object_quat, (n, 1))
            pos, quat, conf = model.rollout(
                q.finger_pos, q.finger_quat, op, oq, rng=np.random.default_rng(seed)
            )
            pstd = rstd = None
            if q.samples > 0:
                if getattr(model, "samples", False):
                    sp, sq, _sc = sampled_rollouts(
                        model, q.finger_pos, q.finger_quat, op, oq, q.samples,
                        rng=np.random.default_rng(seed + 1),
                    )
                    pstd, rstd = spread(sp, sq)
                else:
                    note = f"; {model.name} has no conditional density: no spread"
        except Exception as exc:  # a request never stops the node
            return self._refused(resp, exc, "predict_pushes", t_start)
        steps = pos.shape[1]
        stamps = q.t0 + np.arange(steps) / self.config.rate
        resp.predicted_paths = [path_msg(pos[i], quat[i], stamps) for i in range(n)]
        resp.steps = int(steps)
        resp.confidence = conf.ravel().tolist()
        if pstd is not None and rstd is not None:
            resp.position_std = pstd.ravel().tolist()
            resp.rotation_std = rstd.ravel().tolist()
        resp.final_poses = [pose_msg(pos[i, -1], quat[i, -1]) for i in range(n)]
        err = None
        if q.goal is not None:
            err = np.linalg.norm(pos[:, -1] - q.goal, axis=1)
            resp.goal_error = err.tolist()
            resp.best = int(np.argmin(err))
        resp.success = True
        resp.compute_time = time.perf_counter() - t_start
        resp.message = (
            f"{what}: {n} candidate(s), {steps - 1} steps, {q.samples} sampled rollout(s) each"
            + note
            + ("; initial pose: the object pose seen last" if q.seen else "")
            + (f"; best candidate {resp.best} ({err[resp.best]:.3f} m from the goal)"
               if err is not None else "")
        )
        self.served += 1
        try:
            self.pub_candidates.publish(
                candidate_markers(pos, err, stamp=sec_to_stamp(q.t0))
            )
        except Exception as exc:  # the answer stands even if publishing fails
            self.get_logger().error(f"publishing the candidates: {type(exc).__name__}: {exc}")
        return resp

    def _publish(
        self,
        resp: PredictPush.Response,
        model: Predictor,
        q: Query,
        pos: np.ndarray,
        quat: np.ndarray,
        what: str,
    ) -> None:
        self.pub_path.publish(resp.predicted_path)
        msg = Prediction(
            header=Header(stamp=sec_to_stamp(q.t0), frame_id=C.TABLE_FRAME),
            model_name=what,
            predictor=model.name,
            object_id=q.object_id,
            path=resp.predicted_path,
        )
        msg.confidence = list(resp.confidence)
        self.pub_pred.publish(msg)
        self.pub_markers.publish(
            outline_markers(
                model.shape_, pos, quat, stamp=sec_to_stamp(q.t0), every=self.config.marker_every
            )
        )


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m pushpredict_ros.predictor [--ros-args ...]``."""
    return C.run_node(PredictorNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
