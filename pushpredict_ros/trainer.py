"""Node ``trainer``: retrain the configured predictors in the background as episodes arrive.

Collects finished episodes from ``/pushpredict/episodes`` (PushEpisode) and, at start, from the
recorder's dataset folder and any extra bags (parameter ``bags``). When ``retrain_every`` new
episodes have arrived (and at least ``min_episodes`` exist) it fits every predictor named in
``predictors`` in a background thread, writes them as a new model generation
(:mod:`pushpredict_ros.model_store`, atomic) and asks the predictor to load it by name
(``/pushpredict/load_model``, asynchronously: the predictor is never blocked and the trainer
never waits for it). ``/pushpredict/retrain`` (Retrain) trains on demand.

What is modelled: with parameter ``object_id`` that object only; otherwise every object that has
episodes. One object: files ``<predictor>.npz``. Several objects (e.g. a replay of the MIT
sample's four shapes): ``<predictor>@<object>.npz`` for each object with at least
``min_episodes`` episodes, and ``<predictor>@all.npz`` trained on all of them, which the
predictor node uses for shapes that have no model of their own.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pushpredict_interfaces.msg import PushEpisode
from pushpredict_interfaces.srv import LoadModel, Retrain
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from std_msgs.msg import String

from pushpredict_core.episode import Episode
from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.modelfile import episodes_digest
from pushpredict_core.predictors import available_predictors, make_predictor
from pushpredict_core.predictors.base import Predictor
from pushpredict_data.bags import read_episodes
from pushpredict_data.dataset import dataset_files
from pushpredict_ros import common as C
from pushpredict_ros.conversions import episode_from_msg
from pushpredict_ros.model_store import (
    ALL_OBJECTS,
    next_generation_index,
    remove_partial_generations,
    save_generation,
)
from pushpredict_ros.params import NodeConfig, check_count, declare_config, setting, watch_config


def parse_settings(text: str, predictors: list[str]) -> dict[str, dict[str, Any]]:
    """``{"KDEF-GA": {"H": 0.5}, ...}`` from the ``settings`` parameter (JSON object)."""
    try:
        raw = json.loads(text or "{}")
    except json.JSONDecodeError as exc:
        raise ValidationError(f"settings: invalid JSON ({exc.msg})") from exc
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for v in raw.values()):
        raise ValidationError(
            "settings: expected a JSON object {predictor: {setting: value}}"
        )
    unknown = sorted(set(raw) - set(predictors))
    if unknown:
        raise ValidationError(
            f"settings: predictor(s) {unknown} not in predictors {predictors}"
        )
    return {str(k): dict(v) for k, v in raw.items()}


@dataclass(frozen=True)
class TrainerConfig(NodeConfig):
    """The trainer's parameters (``runtime`` ones may change while it runs)."""

    dataset_dir: str = setting("out/ros/dataset", "recorder dataset folder read at start")
    model_dir: str = setting("out/ros/models", "folder of model generations model_NNNN/")
    bags: tuple[str, ...] = setting([""], "extra bags (or dataset folders) to start from")
    predictors: tuple[str, ...] = setting(["KDEF-GA"], "predictors to train (registry names)")
    settings: str = setting("{}", "JSON {predictor: {setting: value}}")
    object_id: str = setting(
        "", "object to model ('' = every object, one model each plus one over all)", runtime=True
    )
    retrain_every: int = setting(5, "new episodes between retrainings", runtime=True)
    min_episodes: int = setting(2, "episodes needed before the first training", runtime=True)
    load_existing: bool = setting(True, "read dataset_dir at start")
    notify_predictor: bool = setting(True, "call the predictor's load_model after training", runtime=True)
    episode_topic: str = setting(C.EPISODES, "input topic, PushEpisode")

    def check(self) -> TrainerConfig:
        names = [n for n in self.predictors if n]
        if not names:
            raise ValidationError("predictors: name at least one predictor")
        known = available_predictors()
        bad = [n for n in names if n not in known]
        if bad:
            raise ValidationError(f"predictors: unknown {bad} (available: {', '.join(known)})")
        settings = self.predictor_settings()
        for name in names:
            make_predictor(name, **settings.get(name, {}))  # unknown settings raise here
        check_count("retrain_every", self.retrain_every, 1, 1_000_000)
        check_count("min_episodes", self.min_episodes, 1, 1_000_000)
        if not self.model_dir:
            raise ValidationError("model_dir: must name a folder")
        return self

    def predictor_settings(self) -> dict[str, dict[str, Any]]:
        """The ``settings`` JSON by predictor (see :func:`parse_settings`)."""
        return parse_settings(self.settings, [n for n in self.predictors if n])


class Trainer(Node):
    """The trainer node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("trainer", **kwargs)
        self.config = declare_config(self, TrainerConfig)
        cfg = self.config
        self.predictors = [n for n in cfg.predictors if n]
        self.settings = cfg.predictor_settings()
        watch_config(self, lambda: self.config, self._apply)
        self.model_dir = Path(cfg.model_dir)
        self.model_dir.mkdir(parents=True, exist_ok=True)
        for partial in remove_partial_generations(self.model_dir):
            self.get_logger().warning(f"removed {partial.name}: a generation left unfinished by a killed trainer")
        self._episodes: dict[str, Episode] = {}
        self._lock = threading.Lock()
        self._new = 0
        self._training: threading.Thread | None = None
        self._busy = False  # a background training runs (guarded by _lock)
        self._train_lock = threading.Lock()
        self.generations_written = 0
        self.last_model = ""
        if cfg.load_existing:
            self._load_bags([cfg.dataset_dir], missing_ok=True)
        self._load_bags([b for b in cfg.bags if b], missing_ok=False)
        reentrant = ReentrantCallbackGroup()
        self.create_subscription(
            PushEpisode,
            cfg.episode_topic,
            self._on_episode,
            C.EPISODE_QOS,
            callback_group=MutuallyExclusiveCallbackGroup(),
        )
        self.create_service(
            Retrain, C.RETRAIN, self._on_retrain, qos_profile=C.SERVICE_QOS, callback_group=reentrant
        )
        self.pub_update = self.create_publisher(String, C.MODEL_UPDATE, C.LATCHED_QOS)
        self.load_client = self.create_client(LoadModel, C.LOAD_MODEL, callback_group=reentrant)
        self.get_logger().info(
            f"{len(self._episodes)} episodes at start; training {self.predictors} every {self.retrain_every} "
            f"new episodes into {self.model_dir}"
        )
        if len(self._episodes) >= self.min_episodes:
            self._start_training("episodes found at start")

    def _apply(self, cfg: TrainerConfig) -> None:
        """A checked run-time change of the parameters (:func:`watch_config`)."""
        self.config = cfg

    # when to train, and whether to tell the predictor (they may change at run time)
    @property
    def retrain_every(self) -> int:
        return self.config.retrain_every

    @property
    def min_episodes(self) -> int:
        return self.config.min_episodes

    @property
    def object_id(self) -> str:
        return self.config.object_id

    @property
    def notify(self) -> bool:
        return self.config.notify_predictor

    # -- episodes --------------------------------------------------------------------------
    def _load_bags(self, paths: list[str], *, missing_ok: bool) -> None:
        for path in paths:
            p = Path(path)
            if missing_ok and not p.exists():
                continue
            for f in dataset_files(p):
                try:
                    eps = read_episodes(f)
                except PushPredictError as exc:
                    self.get_logger().error(f"{f}: skipped ({exc})")
                    continue
                for i, ep in enumerate(eps):
                    key = str(ep.params.get("push_id") or f"{f}:{i}")
                    self._episodes.setdefault(key, ep)

    def _on_episode(self, msg: PushEpisode) -> None:
        try:
            ep = episode_from_msg(msg)
        except PushPredictError as exc:
            self.get_logger().error(f"episode {msg.episode_id!r} rejected: {exc}")
            return
        with self._lock:
            if msg.episode_id in self._episodes:
                return
            self._episodes[msg.episode_id] = ep
            self._new += 1
            n, new = len(self._episodes), self._new
        if new >= self.retrain_every and n >= self.min_episodes:
            self._start_training(f"{new} new episodes")

    def training_set(self) -> list[Episode]:
        """Episodes of the objects being modelled (``object_id``, else all)."""
        with self._lock:
            eps = list(self._episodes.values())
        if self.object_id:
            return [e for e in eps if e.object_id == self.object_id]
        return eps

    def training_sets(self, eps: list[Episode]) -> dict[str, list[Episode]]:
        """Episodes of each model: ``""`` (one object), else per object and ``"all"``.

        Objects with fewer than ``min_episodes`` episodes get no model of their own (the model
        over all objects answers for them).
        """
        counts = Counter(e.object_id for e in eps)
        if len(counts) <= 1:
            return {"": eps} if eps else {}
        sets = {
            obj: [e for e in eps if e.object_id == obj]
            for obj, n in sorted(counts.items())
            if n >= self.min_episodes
        }
        sets[ALL_OBJECTS] = eps
        return sets

    # -- training --------------------------------------------------------------------------
    def _start_training(self, why: str, names: list[str] | None = None) -> bool:
        """Train in the background unless a training runs (then it trains again when done)."""
        with self._lock:
            if self._busy:
                return False
            self._busy = True
            self._new = 0
        self._training = threading.Thread(
            target=self._train_logged,
            args=(why, names or self.predictors),
            name="trainer",
            daemon=True,
        )
        self._training.start()
        return True

    def _train_logged(self, why: str, names: list[str]) -> None:
        """Train, then again while ``retrain_every`` new episodes arrived meanwhile (e.g. a
        fast replay): the last model always covers the episodes up to the last trigger."""
        try:
            while True:
                try:
                    self.train(names, why=why)
                except PushPredictError as exc:
                    self.get_logger().error(f"training failed: {exc}")
                with self._lock:
                    pending = self._new
                    if pending < self.retrain_every:
                        return
                    self._new = 0
                why, names = f"{pending} new episodes arrived while training", self.predictors
        finally:
            with self._lock:
                self._busy = False

    def train(self, names: list[str], *, why: str = "requested") -> Path:
        """Fit ``names`` on the training set, write a generation, notify the predictor."""
        with self._train_lock:
            eps = self.training_set()
            if len(eps) < self.min_episodes:
                raise ValidationError(
                    f"training: {len(eps)} episodes, at least {self.min_episodes} needed"
                )
            t0 = time.perf_counter()
            fitted: dict[str, Predictor] = {}
            for key, subset in self.training_sets(eps).items():
                for name in names:
                    model = make_predictor(name, **self.settings.get(name, {})).fit(subset)
                    fitted[f"{name}@{key}" if key else name] = model
            index = next_generation_index(self.model_dir)
            path = save_generation(
                self.model_dir,
                index,
                fitted,
                extra={"training": episodes_digest(eps), "trained_at": time.time()},
            )
            dt = time.perf_counter() - t0
            self.generations_written += 1
            self.last_model = str(path)
            objects = dict(sorted(Counter(e.object_id for e in eps).items()))
            self.get_logger().info(
                f"trained {sorted(fitted)} on {len(eps)} episodes of {objects} ({why}) "
                f"in {dt:.2f} s -> {path}"
            )
            self.pub_update.publish(
                String(
                    data=json.dumps(
                        {
                            "path": str(path),
                            "episodes": len(eps),
                            "predictors": names,
                            "models": sorted(fitted),
                            "objects": objects,
                        }
                    )
                )
            )
            if self.notify:
                self._notify(str(path))
            return path

    def _notify(self, path: str) -> None:
        if not self.load_client.service_is_ready():
            self.get_logger().warning(
                "predictor not available: it will load the model when it starts"
            )
            return
        # the predictor loads models by name from its model_dir (the same folder)
        future = self.load_client.call_async(LoadModel.Request(name=Path(path).name))

        def done(f: Any) -> None:
            res = f.result()
            if res is not None and not res.success:
                self.get_logger().error(f"predictor refused {path}: {res.message}")

        future.add_done_callback(done)

    def _on_retrain(self, req: Retrain.Request, resp: Retrain.Response) -> Retrain.Response:
        names = [str(n) for n in req.predictors] or self.predictors
        bad = [n for n in names if n not in self.predictors]
        if bad:
            resp.success, resp.message = (
                False,
                f"predictors {bad} not configured (configured: {self.predictors})",
            )
            return resp
        if req.wait:
            try:
                resp.model_path = str(self.train(names))
                resp.success, resp.message = True, f"trained {names}"
            except PushPredictError as exc:
                resp.success, resp.message = False, str(exc)
            return resp
        if not self._start_training("requested", names):
            resp.success, resp.message = False, "busy: training already running"
            return resp
        resp.success, resp.message = True, "training started"
        return resp


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m pushpredict_ros.trainer [--ros-args ...]``."""
    return C.run_node(Trainer, argv)


if __name__ == "__main__":
    raise SystemExit(main())
