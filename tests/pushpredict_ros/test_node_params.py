"""Node parameters: one frozen config per node, run-time changes checked, typos refused."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import FrozenInstanceError
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import STILL_S, StraightPush
from pushpredict_ros.arm_driver import ArmDriverConfig
from pushpredict_ros.backends.base import ArmBackend, Trajectory
from pushpredict_ros.params import check_count, check_number, unknown_overrides, unknown_parameters_message
from pushpredict_ros.planner import PlannerConfig
from pushpredict_ros.predictor import PredictorConfig
from pushpredict_ros.recorder import Recorder, RecorderConfig
from pushpredict_ros.trainer import Trainer, TrainerConfig

if TYPE_CHECKING:
    from rclpy.context import Context
    from rclpy.node import Node

    from pushpredict_ros.clients import SuiteClient


def test_config_is_frozen_and_refuses_unknown_keys() -> None:
    cfg = RecorderConfig().check()
    with pytest.raises(FrozenInstanceError):
        cfg.rate = 30.0  # type: ignore[misc]
    with pytest.raises(ValidationError, match=r"unknown parameter\(s\) \['sttle_timeout'\]"):
        RecorderConfig.from_values({"sttle_timeout": 3.0})
    assert RecorderConfig.runtime() == {"object_id", "kind", "source", "settle_timeout"}
    assert TrainerConfig.runtime() == {"object_id", "retrain_every", "min_episodes", "notify_predictor"}
    assert TrainerConfig.from_values({"predictors": ["static", ""], "bags": []}).predictors == ("static", "")


@pytest.mark.parametrize(("values", "match"), [
    ({"rate": 0.0}, r"rate: must be a number in \(0, 1000\], got 0.0"),
    ({"rate": float("nan")}, r"rate: must be a number in \(0, 1000\]"),
    ({"settle_timeout": 1e308}, r"settle_timeout: must be a number in \(0, 600\]"),
    ({"buffer_seconds": -1.0}, r"buffer_seconds: must be a number in \(0, 3600\]"),
    ({"kind": "sideways"}, "kind: 'sideways' unknown"),
    ({"dataset_dir": ""}, "dataset_dir: must name a folder"),
])
def test_recorder_config_checks(values: dict[str, object], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        RecorderConfig.from_values(values)


def test_number_checks() -> None:
    assert check_number("x", 2, 0.0, 5.0) == 2.0
    assert check_count("n", 3, 1, 3) == 3
    for bad in (True, "1", 6.0, -0.1):
        with pytest.raises(ValidationError, match="x: must be a number in"):
            check_number("x", bad, 0.0, 5.0)
    for bad in (0, 1.5, False, 4):
        with pytest.raises(ValidationError, match=r"n: must be a whole number in \[1, 3\]"):
            check_count("n", bad, 1, 3)


def _set(node: object, name: str, value: object) -> tuple[bool, str]:
    from rclpy.parameter import Parameter

    res = node.set_parameters([Parameter(name, value=value)])[0]  # type: ignore[attr-defined]
    return bool(res.successful), str(res.reason)


def test_recorder_run_time_changes(rclpy_context: Context, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    rec = Recorder(parameter_overrides=[Parameter("dataset_dir", value=str(tmp_path))], context=rclpy_context)
    try:
        assert rec.config.dataset_dir == str(tmp_path) and rec.settle_timeout == 5.0
        ok, _ = _set(rec, "settle_timeout", 2.0)
        assert ok and rec.settle_timeout == 2.0 and rec.config.settle_timeout == 2.0
        ok, _ = _set(rec, "kind", "forward")
        assert ok and rec.kind == "forward"
        ok, why = _set(rec, "kind", "sideways")
        assert not ok and "parameter kind: 'sideways' unknown" in why and rec.kind == "forward"
        ok, why = _set(rec, "settle_timeout", -1.0)
        assert not ok and "settle_timeout: must be a number" in why and rec.settle_timeout == 2.0
        # read at start-up: refused, not silently ignored
        ok, why = _set(rec, "dataset_dir", str(tmp_path / "other"))
        assert not ok and "read-only" in why and rec.config.dataset_dir == str(tmp_path)
        ok, why = _set(rec, "rate", 30.0)
        assert not ok and "read-only" in why and rec.rate == 15.0
    finally:
        rec.destroy_node()


def test_trainer_run_time_changes(rclpy_context: Context, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    tr = Trainer(
        parameter_overrides=[
            Parameter("model_dir", value=str(tmp_path / "models")),
            Parameter("dataset_dir", value=str(tmp_path / "dataset")),
            Parameter("predictors", value=["static"]),
            Parameter("notify_predictor", value=False),
        ],
        context=rclpy_context,
    )
    try:
        assert tr.predictors == ["static"] and tr.retrain_every == 5 and not tr.notify
        ok, _ = _set(tr, "retrain_every", 3)
        assert ok and tr.retrain_every == 3
        ok, why = _set(tr, "min_episodes", 0)
        assert not ok and "parameter min_episodes: must be a whole number in [1, " in why and tr.min_episodes == 2
        ok, why = _set(tr, "predictors", ["KDEF-GA"])
        assert not ok and "read-only" in why and tr.predictors == ["static"]
    finally:
        tr.destroy_node()


def test_unknown_parameter_is_found(rclpy_context: Context, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    rec = Recorder(
        parameter_overrides=[Parameter("dataset_dir", value=str(tmp_path)), Parameter("sttle_timeout", value=3.0)],
        context=rclpy_context,
    )
    try:
        assert unknown_overrides(rec) == ["sttle_timeout"]
        assert "'sttle_timeout' (did you mean 'settle_timeout'?)" in unknown_parameters_message(rec, ["sttle_timeout"])
    finally:
        rec.destroy_node()


def test_node_with_a_misspelt_parameter_exits_2(python_exe: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    """A typo in a launch file's parameters stops the node with one line, not silently."""
    proc = subprocess.run(
        [python_exe, "-m", "pushpredict_ros.recorder", "--ros-args",
         "-p", f"dataset_dir:={tmp_path}", "-p", "sttle_timeout:=3.0"],
        env=ros_env, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "node recorder: unknown parameter(s) 'sttle_timeout'" in errors[0]
    assert "did you mean 'settle_timeout'" in errors[0]
    assert "Traceback" not in proc.stderr


def test_trainer_start_removes_generations_a_killed_trainer_left_unfinished(
    rclpy_context: Context, tmp_path: Path
) -> None:
    from rclpy.parameter import Parameter

    models = tmp_path / "models"
    (models / "model_0000").mkdir(parents=True)
    (models / "model_0000" / "static.npz").write_bytes(b"complete")
    partial = models / ".model_0001.k3j2h1"  # save_generation's temporary folder
    partial.mkdir()
    (partial / "static.npz").write_bytes(b"half")
    tr = Trainer(
        parameter_overrides=[
            Parameter("model_dir", value=str(models)),
            Parameter("dataset_dir", value=str(tmp_path / "dataset")),
            Parameter("predictors", value=["static"]),
        ],
        context=rclpy_context,
    )
    try:
        assert not partial.exists()
        assert (models / "model_0000" / "static.npz").read_bytes() == b"complete"
    finally:
        tr.destroy_node()


# ---------------------------------------------------------------- configs of the other nodes
def test_node_configs_runtime_fields() -> None:
    """Which parameters each node accepts while it runs (docs/ros.md lists the same)."""
    assert PredictorConfig.runtime() == {
        "fallback", "object_id", "max_horizon", "workspace_radius", "max_push_duration", "max_path_poses",
        "still_time", "seed", "marker_every", "max_candidates", "max_samples",
    }
    assert PlannerConfig.runtime() == {
        "prefer", "candidates", "iterations", "max_budget", "workspace_radius", "pose_timeout", "cone_deg",
        "axis_deg", "axis_frame", "symmetric_faces",
    }
    assert ArmDriverConfig.runtime() == {"speed", "still_time", "watchdog_timeout", "episode_wait",
                                         "publish_object_pose"}
    for cls in (PredictorConfig, PlannerConfig, ArmDriverConfig):
        cls().check()  # the defaults are valid
    cfg = ArmDriverConfig.from_values({"workspace_min": [0.1, -0.3, 0.02], "katana_base_xyz": [0.0, 0.1, 0.0]})
    assert cfg.limits().workspace_min == (0.1, -0.3, 0.02)
    assert cfg.katana_settings() == {"base_xyz": [0.0, 0.1, 0.0]}


@pytest.mark.parametrize(("cls", "values", "match"), [
    (PredictorConfig, {"fallback": "physics"}, "fallback: 'physics' must be 'static' or 'attached'"),
    (PredictorConfig, {"max_horizon": 0}, r"max_horizon: must be a whole number in \[1, 1000000\], got 0"),
    (PredictorConfig, {"workspace_radius": float("inf")}, r"workspace_radius: must be a number in \(0, 100\]"),
    (PredictorConfig, {"max_push_duration": 0.0}, r"max_push_duration: must be a number in \(0, 86400\]"),
    (PredictorConfig, {"max_path_poses": 1}, r"max_path_poses: must be a whole number in \[2, 1000000\]"),
    (PredictorConfig, {"rate": 2000.0}, r"rate: must be a number in \(0, 1000\]"),
    (PredictorConfig, {"still_time": -1.0}, r"still_time: must be a number in \[0, 60\]"),
    (PredictorConfig, {"seed": -1}, r"seed: must be a whole number in \[0, "),
    (PredictorConfig, {"marker_every": 0}, r"marker_every: must be a whole number in \[1, "),
    (PredictorConfig, {"max_candidates": 5000}, r"max_candidates: must be a whole number in \[1, 4096\]"),
    (PredictorConfig, {"max_samples": -1}, r"max_samples: must be a whole number in \[0, 256\]"),
    (PredictorConfig, {"object_id": ""}, "object_id: must be a non-empty text"),
    (PredictorConfig, {"model_dir": ""}, "model_dir: must be a non-empty text"),
    (PlannerConfig, {"candidates": 2}, r"candidates: must be a whole number in \[4, 4096\], got 2"),
    (PlannerConfig, {"iterations": 0}, r"iterations: must be a whole number in \[1, 20\]"),
    (PlannerConfig, {"candidates": 8, "iterations": 3}, "candidates: 8 over 3 iterations, fewer than 4"),
    (PlannerConfig, {"max_budget": 101}, r"max_budget: must be a whole number in \[1, 100\], got 101"),
    (PlannerConfig, {"workspace_radius": 0.0}, r"workspace_radius: must be a number in \(0, 10\]"),
    (PlannerConfig, {"pose_timeout": 0.01}, r"pose_timeout: must be a number in \[0.1, 600\]"),
    (PlannerConfig, {"cone_deg": 0.0}, r"cone_deg: must be a number in \(0, 360\]"),
    (PlannerConfig, {"axis_deg": float("nan")}, r"axis_deg: must be a number in \[-360, 360\]"),
    (PlannerConfig, {"axis_frame": "world"}, "axis_frame: 'world' unknown"),
    (ArmDriverConfig, {"state_rate": 0.0}, r"state_rate: must be a number in \(0, 1000\], got 0.0"),
    (ArmDriverConfig, {"speed": -2.0}, r"speed: must be a number in \[0, 1000\]"),
    (ArmDriverConfig, {"mode": "hand"}, "mode: 'hand' unknown"),
    (ArmDriverConfig, {"tip_orientation": "world"}, "tip_orientation: 'world' unknown"),
    (ArmDriverConfig, {"watchdog_timeout": 0.0}, r"watchdog_timeout: must be a number in \(0, 600\]"),
    (ArmDriverConfig, {"episode_wait": -1.0}, r"episode_wait: must be a number in \[0, 600\]"),
    (ArmDriverConfig, {"katana_pitch": float("inf")}, "katana_pitch: must be a number in"),
    (ArmDriverConfig, {"katana_base_xyz": [1.0, 2.0]}, "katana_base_xyz: expected 3 finite numbers"),
    (ArmDriverConfig, {"katana_reply_timeout": -1.0}, r"katana_reply_timeout: must be a number in \[0, 60\]"),
    (ArmDriverConfig, {"max_speed": 0.0}, r"max_speed: must be a number in \(0, 10\]"),
    (ArmDriverConfig, {"workspace_min": [0.9, 0.0, 0.0]}, "workspace_min .* must be below workspace_max"),
    (ArmDriverConfig, {"workspace_max": [1.0, 1.0]}, "workspace_max: expected 3 finite numbers"),
    (ArmDriverConfig, {"frame_id": ""}, "frame_id: must be a non-empty text"),
])
def test_node_config_checks(cls: Any, values: dict[str, object], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        cls.from_values(values)


def _spin(context: Context, *nodes: Node) -> tuple[Any, threading.Thread]:
    from rclpy.executors import MultiThreadedExecutor

    ex = MultiThreadedExecutor(num_threads=4, context=context)
    for n in nodes:
        ex.add_node(n)
    thread = threading.Thread(target=ex.spin, daemon=True)
    thread.start()
    return ex, thread


OBJ_P = np.array([0.4, 0.0, 0.075])
OBJ_Q = np.array([0.0, 0.0, 0.0, 1.0])
PUSH = StraightPush(np.array([0.28, 0.0, 0.075]), np.array([0.53, 0.0, 0.075]), 8.0, STILL_S)
MISS = StraightPush(np.array([0.28, 0.3, 0.075]), np.array([0.53, 0.3, 0.075]), 8.0, STILL_S)


@pytest.fixture
def predictor(rclpy_context: Context, tmp_path: Path) -> Iterator[tuple[Any, SuiteClient]]:
    from rclpy.parameter import Parameter

    from pushpredict_ros.clients import SuiteClient
    from pushpredict_ros.predictor import PredictorNode

    node = PredictorNode(context=rclpy_context, parameter_overrides=[Parameter("model_dir", value=str(tmp_path))])
    ex, _ = _spin(rclpy_context, node)
    client = SuiteClient(context=rclpy_context, name="test_params_predictor_client")
    try:
        client.wait_for(services=("predict", "predict_many"), timeout=20.0)
        yield node, client
    finally:
        client.close()
        ex.shutdown(timeout_sec=2.0)
        node.destroy_node()


def test_predictor_run_time_changes_apply_to_the_next_request(predictor: Any, tmp_path: Path) -> None:
    node, client = predictor

    def predict(**kw: Any) -> Any:
        return client.predict(**({"push": PUSH, "initial_pose": (OBJ_P, OBJ_Q)} | kw))

    r = predict(horizon=20)
    assert r.success and len(r.predicted_path.poses) == 21
    assert "no trained model for 'box' yet: baseline 'attached'" in r.message
    # max_horizon lowered: a horizon or a push needing more steps is refused from now on
    assert _set(node, "max_horizon", 10) == (True, "")
    for horizon in (20, 0):
        r = predict(horizon=horizon)
        assert not r.success and "above max_horizon 10" in r.message, r.message
    assert predict(horizon=10).success
    # out of range or of the wrong type: refused with the reason, the old value serves on
    ok, why = _set(node, "max_horizon", 0)
    assert not ok and "parameter max_horizon: must be a whole number in [1, 1000000], got 0" in why
    ok, why = _set(node, "max_horizon", 2.5)
    assert not ok and "Wrong parameter type, expected 'Type.INTEGER'" in why  # rclpy's own check
    assert node.config.max_horizon == 10 and node.get_parameter("max_horizon").value == 10
    r = predict(horizon=20)
    assert not r.success and "above max_horizon 10" in r.message
    assert _set(node, "max_horizon", 3000)[0]
    # still_time: a push given by its parameters rests 0.5 s at both ends (8 + 1 s = 135 steps)
    assert len(predict().predicted_path.poses) == 151
    assert _set(node, "still_time", 0.5)[0]
    assert len(predict().predicted_path.poses) == 136
    # object_id: requests that name none are answered for the new object
    assert _set(node, "object_id", "cylinder")[0]
    r = predict(horizon=5)
    assert r.success and "no trained model for 'cylinder' yet" in r.message
    ok, why = _set(node, "object_id", "")
    assert not ok and "object_id: must be a non-empty text" in why and node.config.object_id == "cylinder"
    # fallback: the static baseline answers (the object stays where it is)
    assert _set(node, "fallback", "static")[0]
    r = predict(object_id="box")
    pos = np.array([[q.pose.position.x, q.pose.position.y, q.pose.position.z] for q in r.predicted_path.poses])
    assert r.success and "baseline 'static'" in r.message and np.allclose(pos, OBJ_P)
    ok, why = _set(node, "fallback", "physics")
    assert not ok and "fallback: 'physics' must be 'static' or 'attached'" in why
    assert "baseline 'static'" in predict(object_id="box", horizon=5).message
    # PredictPushes limits
    two = {"pushes": [PUSH, MISS], "initial_pose": (OBJ_P, OBJ_Q), "object_id": "box"}
    assert client.predict_many(**two).success
    assert _set(node, "max_candidates", 1)[0]
    r = client.predict_many(**two)
    assert not r.success and "candidates: 2 given, above max_candidates 1" in r.message
    ok, why = _set(node, "max_samples", 300)
    assert not ok and r"max_samples: must be a whole number in [0, 256]" in why and node.config.max_samples == 16
    # read at start-up: refused, the node keeps serving with the values it started with
    for name, value in (("model_dir", str(tmp_path / "other")), ("model", "model_0001"), ("rate", 30.0),
                        ("predictor", "static"), ("object_pose_topic", "/elsewhere")):
        ok, why = _set(node, name, value)
        assert not ok and f"read-only parameter: {name}" in why, why
    assert node.config.model_dir == str(tmp_path) and node.model_dir == tmp_path and node.config.rate == 15.0
    described = node.describe_parameter("model")
    assert described.read_only and described.description.endswith(
        "(read at start-up: load another model with the load_model service)"
    )
    assert not node.describe_parameter("max_horizon").read_only
    r = predict(object_id="box", horizon=3)
    stamps = [q.header.stamp.sec + 1e-9 * q.header.stamp.nanosec for q in r.predicted_path.poses]
    assert r.success and np.allclose(np.diff(stamps), 1 / 15.0, atol=1e-6)


@pytest.fixture
def planner(rclpy_context: Context, tmp_path: Path) -> Iterator[tuple[Any, SuiteClient]]:
    from rclpy.parameter import Parameter

    from pushpredict_ros.clients import SuiteClient
    from pushpredict_ros.planner import PlannerNode

    node = PlannerNode(context=rclpy_context, parameter_overrides=[Parameter("model_dir", value=str(tmp_path))])
    ex, _ = _spin(rclpy_context, node)
    client = SuiteClient(context=rclpy_context, name="test_params_planner_client")
    try:
        yield node, client
    finally:
        client.close()
        ex.shutdown(timeout_sec=2.0)
        node.close()
        node.destroy_node()


def test_planner_run_time_changes_apply_to_the_next_goal(planner: Any) -> None:
    """No arm and no object here: a goal that passes the planner's checks ends waiting for the
    object, after ``pose_timeout``."""
    node, client = planner

    def goal(x: float = 0.45, budget: int = 30) -> str:
        res, _ = client.push_to_goal(x, 0.0, budget=budget, timeout=60.0)
        assert not res.success and res.pushes == 0
        return str(res.message)

    assert goal() == "refused: budget must be in [1, 20], got 30"
    assert _set(node, "max_budget", 30) == (True, "")
    assert _set(node, "pose_timeout", 0.2) == (True, "")
    t = time.monotonic()
    why = goal()
    assert why.startswith("refused: no object info") and "within 0.2 s" in why, why
    assert time.monotonic() - t < 10.0
    assert _set(node, "workspace_radius", 0.3)[0]
    assert goal() == "refused: goal (0.450, 0.000) lies outside the 0.3 m workspace"
    # refused with the reason; the old values serve on
    ok, why = _set(node, "max_budget", 0)
    assert not ok and "parameter max_budget: must be a whole number in [1, 100], got 0" in why
    ok, why = _set(node, "iterations", 20)
    assert not ok and "candidates: 64 over 20 iterations, fewer than 4 per iteration" in why
    ok, why = _set(node, "axis_frame", "world")
    assert not ok and "axis_frame: 'world' unknown" in why
    cfg = node.config
    assert (cfg.max_budget, cfg.iterations, cfg.axis_frame) == (30, 2, "table")
    assert "within 0.2 s" in goal(x=0.25, budget=30)
    assert _set(node, "cone_deg", 40.0)[0] and node.config.settings().cone_deg == 40.0
    # read at start-up: a peer cannot point the planner at another file
    for name, value in (("model", "/tmp/other.npz"), ("model_dir", "/tmp")):
        ok, why = _set(node, name, value)
        assert not ok and f"read-only parameter: {name}" in why
    assert node.config.model == "" and node.get_parameter("model").value == ""


class RecordingBackend(ArmBackend):
    """Completes every line at once (or, with ``stall``, reports one sample and stalls until
    stopped); records the rest time each push was given."""

    name = "recording"

    def __init__(self) -> None:
        super().__init__()
        self.stills: list[float] = []
        self.stall = False

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def joint_state(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        return ["j1"], np.zeros(1), np.zeros(1)

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.3, 0.0, 0.1]), OBJ_Q.copy()

    def _execute(self, start: Any, end: Any, duration: float, still: float, cb: Any) -> Trajectory:
        self.stills.append(still)
        s = self.sample()
        if cb is not None:
            cb(0.0, s)
        if self.stall:
            deadline = time.monotonic() + 10
            while not self.stop_requested() and time.monotonic() < deadline:
                time.sleep(0.01)
            return Trajectory([s], completed=False, reason="stopped")
        if cb is not None:
            cb(1.0, s)
        return Trajectory([s], completed=True)


class PacedBackend(RecordingBackend):
    """A backend with a simulated speed, as the fake rig has."""

    name = "paced"

    def __init__(self, speed: float) -> None:
        super().__init__()
        self.speed = speed


def test_arm_driver_run_time_changes(rclpy_context: Context) -> None:
    from rclpy.parameter import Parameter

    from pushpredict_ros.arm_driver import ArmDriver
    from pushpredict_ros.clients import SuiteClient

    backend = RecordingBackend()
    driver = ArmDriver(backend=backend, context=rclpy_context,
                       parameter_overrides=[Parameter("episode_wait", value=0.0)])
    ex, _ = _spin(rclpy_context, driver)
    client = SuiteClient(context=rclpy_context, name="test_params_arm_client")

    def push() -> Any:
        return client.push([0.3, 0.0, 0.1], [0.4, 0.0, 0.1], 8.0, timeout=30.0)

    try:
        assert push().success and backend.stills == [1.0]
        # still_time: the next push rests 0.25 s
        assert _set(driver, "still_time", 0.25) == (True, "")
        assert push().success and backend.stills[-1] == 0.25
        ok, why = _set(driver, "still_time", -1.0)
        assert not ok and "parameter still_time: must be a number in [0, 60], got -1.0" in why
        assert push().success and backend.stills[-1] == 0.25
        # this backend has no simulated speed: refused, not accepted and ignored
        ok, why = _set(driver, "speed", 2.0)
        assert not ok and "speed: the recording backend has no simulated speed to change" in why
        assert driver.get_parameter("speed").value == 1.0 and driver.config.speed == 1.0
        # the arm's limits are read at start-up
        ok, why = _set(driver, "max_speed", 1.0)
        assert not ok and "read-only parameter: max_speed" in why and driver.config.max_speed == 0.25
        ok, why = _set(driver, "workspace_max", [2.0, 2.0, 2.0])
        assert not ok and "read-only parameter: workspace_max" in why
        # watchdog_timeout: a stalling push is stopped after the new time-out
        ok, why = _set(driver, "watchdog_timeout", 0.0)
        assert not ok and r"watchdog_timeout: must be a number in (0, 600]" in why
        assert _set(driver, "watchdog_timeout", 0.3)[0]
        backend.stall = True
        t = time.monotonic()
        res = push()
        assert not res.success and "no state from the backend for more than 0.3 s" in res.message
        assert time.monotonic() - t < 5.0
    finally:
        client.close()
        ex.shutdown(timeout_sec=2.0)
        driver.close()
        driver.destroy_node()


def test_arm_driver_speed_is_the_given_backends_and_changes_it(rclpy_context: Context) -> None:
    from pushpredict_ros.arm_driver import ArmDriver

    backend = PacedBackend(speed=0.0)
    driver = ArmDriver(backend=backend, context=rclpy_context)
    try:
        assert driver.get_parameter("speed").value == 0.0 and driver.config.speed == 0.0
        assert _set(driver, "speed", 1.0) == (True, "") and backend.speed == 1.0
        ok, why = _set(driver, "speed", -2.0)
        assert not ok and "speed: must be a number in [0, 1000]" in why and backend.speed == 1.0
    finally:
        driver.close()
        driver.destroy_node()


@pytest.mark.parametrize(("module", "args", "typo", "known"), [
    ("pushpredict_ros.predictor", [], "max_horizn", "max_horizon"),
    ("pushpredict_ros.planner", [], "max_budgt", "max_budget"),
    ("pushpredict_ros.arm_driver", ["-p", "mode:=finger"], "watchdog_timout", "watchdog_timeout"),
    ("pushpredict_ros.tracker_node", [], "max_reproj", "max_reproj_px"),
])
def test_converted_nodes_with_a_misspelt_parameter_exit_2(
    python_exe: str, ros_env: dict[str, str], tmp_path: Path, module: str, args: list[str], typo: str, known: str
) -> None:
    proc = subprocess.run(
        [python_exe, "-m", module, "--ros-args", *args, "-p", f"{typo}:=3"],
        env=ros_env, capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and f"unknown parameter(s) '{typo}' (did you mean '{known}'?)" in errors[0], errors
    assert "Traceback" not in proc.stderr
