"""The ROS path of the hybrid: the trainer takes HYBRID-KDEF-GA by name (the plug-in path) and checks
its settings; the predictor node loads a hybrid model generation and answers with its rollout."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter

from pushpredict_core.episode import Episode, make_episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.predictors import make_predictor
from pushpredict_core.shapes import Box
from pushpredict_ros.clients import SuiteClient
from pushpredict_ros.conversions import STILL_S, StraightPush, planned_finger_path
from pushpredict_ros.model_store import save_generation
from pushpredict_ros.predictor import PredictorNode
from pushpredict_ros.trainer import Trainer
from rig_sim.replay import replay
from rig_sim.world import ObjectPhysics, load_world

BOX = Box(size=(0.1, 0.1, 0.15))
OBJ_P = np.array([0.4, 0.0, 0.075])
OBJ_Q = np.array([0.0, 0.0, 0.0, 1.0])
PUSH = StraightPush(np.array([0.28, 0.0, 0.05]), np.array([0.53, 0.0, 0.05]), 8.0, STILL_S)
SETTINGS = {"grid": "smoke", "lateral_friction": [0.4], "tune_episodes": 1, "bandwidths": "rule-of-thumb",
            "m_max": 20}


def _episode(dy: float) -> Episode:
    """A straight push of the box (finger offset ``dy``), its motion replayed by PyBullet."""
    push = StraightPush(np.array([0.28, dy, 0.05]), np.array([0.53, dy, 0.05]), 8.0, STILL_S)
    f = planned_finger_path(push, 150)
    t = np.arange(151) / 15.0
    q = np.tile(OBJ_Q, (151, 1))
    phys = ObjectPhysics(mass=load_world().object("box").nominal_mass, lateral_friction=0.7)
    pos, quat = replay(BOX, f, OBJ_P, OBJ_Q, phys)
    return make_episode(t, f, q, pos, quat, object_id="box", shape=BOX, kind="forward")


def test_trainer_takes_the_hybrid_by_name_and_checks_its_settings(
    rclpy_context: Context, tmp_path: Path
) -> None:
    base = [Parameter("model_dir", value=str(tmp_path)), Parameter("dataset_dir", value=str(tmp_path)),
            Parameter("load_existing", value=False), Parameter("predictors", value=["HYBRID-KDEF-GA"])]
    node = Trainer(context=rclpy_context, parameter_overrides=[
        *base, Parameter("settings", value='{"HYBRID-KDEF-GA": {"grid": "smoke"}}')])
    assert node.predictors == ["HYBRID-KDEF-GA"]
    node.destroy_node()
    with pytest.raises(ValidationError, match=r"unknown setting\(s\) \['colour'\]"):
        Trainer(context=rclpy_context, parameter_overrides=[
            *base, Parameter("settings", value='{"HYBRID-KDEF-GA": {"colour": 1}}')])


def test_predictor_node_answers_with_a_hybrid_model(rclpy_context: Context, tmp_path: Path) -> None:
    model = make_predictor("HYBRID-KDEF-GA", **SETTINGS).fit([_episode(0.01), _episode(-0.01)])
    models = tmp_path / "models"
    save_generation(models, 0, {"HYBRID-KDEF-GA": model})
    node = PredictorNode(context=rclpy_context, parameter_overrides=[Parameter("model_dir", value=str(models))])
    executor = MultiThreadedExecutor(num_threads=2, context=rclpy_context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = SuiteClient(context=rclpy_context, name="test_hybrid_client")
    try:
        client.wait_for(services=("predict", "load", "list"), timeout=20.0)
        assert client.load_model("model_0000").success
        resp = client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q), object_id="box", timeout=60)
        assert resp.success, resp.message
        assert resp.message.startswith("model model_0000/HYBRID-KDEF-GA")
        pos = np.array([[q.pose.position.x, q.pose.position.y, q.pose.position.z]
                        for q in resp.predicted_path.poses])
        f = planned_finger_path(PUSH, 150)
        ref, _q, _c = model.rollout(f, np.tile(OBJ_Q, (151, 1)), OBJ_P, OBJ_Q, rng=0)
        np.testing.assert_allclose(pos, ref[0], atol=1e-6)
        assert pos[-1, 0] - pos[0, 0] > 0.05  # the box was pushed
    finally:
        client.close()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()
