"""Several objects in the suite (issue 18): the trainer models every object it has episodes of
(one model each, and one over all of them), the predictor serves each object with its own model
and says which answered; the ``physics`` predictor is registered for the nodes too."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from pushpredict_core.episode import make_episode
from pushpredict_core.push import STILL_S, StraightPush
from pushpredict_core.shapes import Box
from pushpredict_ros.clients import SuiteClient
from pushpredict_ros.model_store import load_generation
from pushpredict_ros.predictor import PredictorNode
from pushpredict_ros.trainer import Trainer

REPO = Path(__file__).resolve().parents[2]
MIT_SAMPLE = REPO / "bags" / "mit-abs-sample.mcap"
OBJ_Q = np.array([0.0, 0.0, 0.0, 1.0])


@pytest.fixture
def spin(rclpy_context: Context) -> Iterator[Any]:
    executors: list[MultiThreadedExecutor] = []
    nodes: list[Node] = []

    def start(*new: Node) -> None:
        ex = MultiThreadedExecutor(num_threads=4, context=rclpy_context)
        for n in new:
            ex.add_node(n)
            nodes.append(n)
        threading.Thread(target=ex.spin, daemon=True).start()
        executors.append(ex)

    yield start
    for ex in executors:
        ex.shutdown(timeout_sec=2.0)
    for n in nodes:
        n.destroy_node()


def _trainer(context: Context, tmp_path: Path, **params: Any) -> Trainer:
    values = {
        "dataset_dir": str(tmp_path / "dataset"),
        "model_dir": str(tmp_path / "models"),
        "notify_predictor": False,
        "load_existing": False,
        **params,
    }
    return Trainer(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])


def _wait(cond: Any, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_replayed_mit_sample_gives_a_model_per_object_and_the_predictor_serves_each(
    rclpy_context: Context, tmp_path: Path, spin: Any
) -> None:
    trainer = _trainer(rclpy_context, tmp_path, bags=[str(MIT_SAMPLE)], predictors=["static"])
    spin(trainer)
    _wait(lambda: trainer.generations_written >= 1)
    gen = tmp_path / "models" / "model_0000"
    assert sorted(p.name for p in gen.iterdir()) == [
        "static@all.npz",
        "static@ellip1.npz",
        "static@ellip3.npz",
        "static@hex.npz",
        "static@rect1.npz",
    ]
    models = load_generation(gen)
    assert models["static@rect1"].object_id_ == "rect1"
    assert models["static@all"].trained_objects() == ["ellip1", "ellip3", "hex", "rect1"]
    predictor = PredictorNode(
        context=rclpy_context,
        parameter_overrides=[Parameter("model_dir", value=str(tmp_path / "models"))],
    )
    spin(predictor)
    client = SuiteClient(context=rclpy_context, name="test_multi_object_client")
    try:
        client.wait_for(services=("predict",), timeout=20.0)
        push = StraightPush(np.array([-0.1, 0.0, 0.01]), np.array([0.0, 0.0, 0.01]), 2.0, STILL_S)
        pose = (np.array([0.05, 0.0, 0.01]), OBJ_Q)
        for obj in ("rect1", "hex", "ellip1", "ellip3"):
            resp = client.predict(push=push, initial_pose=pose, object_id=obj)
            assert resp.success and resp.message.startswith(f"model model_0000/static@{obj}:"), resp.message
        resp = client.predict(push=push, initial_pose=pose, object_id="cylinder")  # a shape not seen
        assert resp.success, resp.message
        assert resp.message.startswith(
            "model model_0000/static@all (over all objects; no model of 'cylinder' itself)"
        )
        resp = client.predict(push=push, initial_pose=pose, object_id="rect1", model_name="static@hex")
        assert resp.success and resp.message.startswith("model model_0000/static@hex")
    finally:
        client.close()


def _box_episode(i: int) -> Any:
    n = 20
    t = np.arange(n) / 15.0
    f = np.column_stack([0.3 + 0.01 * np.arange(n), np.zeros(n), np.full(n, 0.075)])
    o = np.column_stack([0.4 + 0.002 * (i + 1) * np.arange(n), np.zeros(n), np.full(n, 0.075)])
    q = np.tile(OBJ_Q, (n, 1))
    return make_episode(
        t, f, q, o, q, object_id="box", shape=Box(size=(0.1, 0.1, 0.15)), kind="forward",
        params={"push_id": f"b{i}"},
    )


def test_trainer_trains_the_physics_predictor(rclpy_context: Context, tmp_path: Path, spin: Any) -> None:
    from pushpredict_data.bags import write_episodes

    (tmp_path / "dataset").mkdir()
    for i in range(2):
        write_episodes(tmp_path / "dataset" / f"episode_{i:06d}.mcap", [_box_episode(i)])
    one = {"lateral_friction": [0.5], "spinning_friction": [0.005], "rolling_friction": [0.0003],
           "restitution": [0.1], "tune_episodes": 1}
    trainer = _trainer(
        rclpy_context, tmp_path, predictors=["physics"], load_existing=True,
        settings=json.dumps({"physics": one}),
    )
    spin(trainer)
    _wait(lambda: trainer.generations_written >= 1, timeout=60.0)
    gen = tmp_path / "models" / "model_0000"
    assert [p.name for p in gen.iterdir()] == ["physics.npz"]
    predictor = PredictorNode(
        context=rclpy_context,
        parameter_overrides=[Parameter("model_dir", value=str(tmp_path / "models"))],
    )
    spin(predictor)
    client = SuiteClient(context=rclpy_context, name="test_physics_client")
    try:
        client.wait_for(services=("predict",), timeout=20.0)
        push = StraightPush(np.array([0.28, 0.0, 0.075]), np.array([0.4, 0.0, 0.075]), 2.0, STILL_S)
        resp = client.predict(push=push, initial_pose=(np.array([0.4, 0.0, 0.075]), OBJ_Q), timeout=60.0)
        assert resp.success and resp.message.startswith("model model_0000/physics:"), resp.message
        final = resp.predicted_path.poses[-1].pose.position
        assert final.x > 0.41  # the simulated box was pushed along +x
    finally:
        client.close()


def test_episodes_that_arrive_while_training_are_trained_on_when_it_ends(
    rclpy_context: Context, tmp_path: Path, spin: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pushpredict_interfaces.msg import PushEpisode

    from pushpredict_core.modelfile import read_model
    from pushpredict_core.predictors import base
    from pushpredict_core.predictors.baselines import StaticPredictor
    from pushpredict_ros import common as C
    from pushpredict_ros.conversions import episode_msg

    class SlowStatic(StaticPredictor):
        name = "slow-static"

        def _fit(self, episodes: list[Any]) -> None:
            time.sleep(1.0)  # a training long enough for the other episodes to arrive meanwhile

    monkeypatch.setitem(base._REGISTRY, "slow-static", SlowStatic)
    trainer = _trainer(rclpy_context, tmp_path, predictors=["slow-static"], retrain_every=2, min_episodes=2)
    sender = Node("test_episode_sender", context=rclpy_context)
    spin(trainer, sender)
    pub = sender.create_publisher(PushEpisode, C.EPISODES, C.EPISODE_QOS)
    for i in range(7):
        pub.publish(episode_msg(_box_episode(i), episode_id=f"e{i}"))
    _wait(lambda: len(trainer._episodes) == 7)
    _wait(lambda: trainer.generations_written >= 2 and not trainer._busy)
    gens = sorted((tmp_path / "models").iterdir())
    last = read_model(gens[-1] / "slow-static.npz")[1]["training"]["episodes"]
    assert last == 7, [read_model(g / "slow-static.npz")[1]["training"]["episodes"] for g in gens]
