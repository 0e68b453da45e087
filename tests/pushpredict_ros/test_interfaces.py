"""The generated pushpredict_interfaces types: construction, serialization round trips, a
PredictPush call across two processes, and the build script's error paths."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Vector3
from nav_msgs.msg import Path as PathMsg
from pushpredict_interfaces.action import ExecutePush
from pushpredict_interfaces.msg import Prediction, PushEpisode, PushParameters
from pushpredict_interfaces.srv import ListModels, LoadModel, PredictPush, Retrain
from rclpy.action import ActionClient
from rclpy.context import Context
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message

M = TypeVar("M")

REPO = Path(__file__).resolve().parents[2]
SOURCE = REPO / "pushpredict_ros" / "interfaces" / "pushpredict_interfaces"
BUILD_SCRIPT = REPO / "scripts" / "build_interfaces.sh"


def _pose(x: float, y: float, yaw: float) -> Pose:
    return Pose(
        position=Point(x=x, y=y, z=0.01),
        orientation=Quaternion(z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
    )


def _roundtrip(msg: M) -> M:
    return deserialize_message(serialize_message(msg), type(msg))


def test_installed_interface_files_match_source() -> None:
    """The venv holds a build of the current .msg/.srv/.action files (not a stale one)."""
    import pushpredict_interfaces

    prefix = Path(pushpredict_interfaces.__file__).resolve().parents[4]
    share = prefix / "share" / "pushpredict_interfaces"
    sources = sorted(SOURCE.glob("msg/*.msg")) + sorted(SOURCE.glob("srv/*.srv"))
    sources += sorted(SOURCE.glob("action/*.action"))
    assert len(sources) == 10  # 3 msg, 5 srv (PredictPushes since issue 16), 2 actions (PushToGoal, issue 17)
    for src in sources:
        installed = share / src.parent.name / src.name
        assert installed.read_text() == src.read_text(), f"{installed} is stale; rebuild"


def test_push_episode_roundtrip() -> None:
    n = 5
    episode = PushEpisode(
        episode_id="ep-0007",
        object_id="box_small",
        shape_json='{"type": "box", "size": [0.1, 0.05, 0.04]}',
        kind="straight",
        params_json='{"length": 0.2}',
        source="sim",
        stamps=[Time(sec=10 + i, nanosec=1000 * i) for i in range(n)],
        finger_poses=[_pose(0.01 * i, 0.0, 0.0) for i in range(n)],
        object_poses=[_pose(0.1 + 0.01 * i, 0.002 * i, 0.05 * i) for i in range(n)],
        frame_id="table",
    )
    back = _roundtrip(episode)
    assert back == episode
    assert isinstance(back, PushEpisode)
    assert [s.sec for s in back.stamps] == [10, 11, 12, 13, 14]
    assert back.object_poses[4].orientation.z == pytest.approx(math.sin(0.1))
    assert back.frame_id == "table"


def test_prediction_roundtrip() -> None:
    path = PathMsg()
    path.header.frame_id = "table"
    path.poses = [PoseStamped(pose=_pose(0.1 * i, 0.0, 0.0)) for i in range(3)]
    msg = Prediction(
        model_name="m1",
        predictor="product",
        object_id="box",
        path=path,
        confidence=[1.0, 0.5, 0.25],
    )
    msg.header.frame_id = "table"
    back = _roundtrip(msg)
    assert back == msg
    assert list(back.confidence) == [1.0, 0.5, 0.25]
    assert back.path.poses[2].pose.position.x == pytest.approx(0.2)


def test_predict_push_request_response_fields() -> None:
    push = PushParameters(
        start=Point(x=0.1), direction=Vector3(y=1.0), length=0.2, duration=2.0, kind="straight"
    )
    request = PredictPush.Request(object_id="box", model_name="", push=push, horizon=0)
    assert PredictPush.Request.HORIZON_DEFAULT == 150
    assert _roundtrip(request) == request
    response = PredictPush.Response(
        confidence=[0.9], success=True, message="ok", compute_time=0.01
    )
    assert _roundtrip(response) == response


def test_other_services_and_action_construct() -> None:
    cases: list[Any] = [
        ListModels.Request(),
        ListModels.Response(
            names=["a", "b"], predictors=["product", "global"], active="a", success=True
        ),
        LoadModel.Request(name="/tmp/model.h5"),
        LoadModel.Response(success=False, message="missing"),
        Retrain.Request(predictors=["product"], wait=True),
        Retrain.Response(success=True, message="done", model_path="/tmp/m.h5"),
        ExecutePush.Goal(start=Point(x=0.1), end=Point(x=0.3), duration=2.0, frame_id="table"),
        ExecutePush.Result(success=True, message="", episode_index=4),
        ExecutePush.Feedback(progress=0.5, tip=Point(x=0.2)),
    ]
    for msg in cases:
        assert _roundtrip(msg) == msg


def test_wrong_field_type_is_rejected() -> None:
    with pytest.raises(AssertionError, match="horizon"):
        PredictPush.Request(horizon="150", check_fields=True)


def _expected_positions(
    start: Point, direction: Vector3, length: float, n: int
) -> list[tuple[float, float, float]]:
    norm = math.sqrt(direction.x**2 + direction.y**2 + direction.z**2)
    return [
        (
            start.x + length * i / n * direction.x / norm,
            start.y + length * i / n * direction.y / norm,
            start.z + length * i / n * direction.z / norm,
        )
        for i in range(1, n + 1)
    ]


def _wait_for_line(proc: subprocess.Popen[str], text: str, timeout: float) -> None:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if text in line:
            return
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"server did not print {text!r} within {timeout} s")


def test_predict_push_across_processes(ros_env: dict[str, str], rclpy_context: Context) -> None:
    server = subprocess.Popen(
        [sys.executable, "-m", "pp_predict_server"],
        env=ros_env,
        stdout=subprocess.PIPE,
        text=True,
    )
    node: Node | None = None
    try:
        _wait_for_line(server, "ready", timeout=20.0)
        node = rclpy.create_node("pp_test_client", context=rclpy_context)
        client = node.create_client(PredictPush, "pp_predict_push")
        assert client.wait_for_service(timeout_sec=15.0), "PredictPush service not discovered"
        executor = rclpy.executors.SingleThreadedExecutor(context=rclpy_context)
        executor.add_node(node)

        initial = PoseStamped(pose=_pose(0.3, -0.1, 0.4))
        initial.header.frame_id = "table"
        push = PushParameters(
            start=Point(x=0.25, y=-0.1), direction=Vector3(x=3.0, y=4.0), length=0.2, kind="s"
        )
        for horizon, n in ((0, 150), (7, 7)):
            request = PredictPush.Request(
                object_id="box", model_name="m1", initial_object_pose=initial, push=push,
                horizon=horizon,
            )
            future = client.call_async(request)
            executor.spin_until_future_complete(future, timeout_sec=10.0)
            assert future.done(), "PredictPush call timed out"
            response = future.result()
            assert response.success
            assert response.message == "box/m1"
            assert response.compute_time == 0.25
            assert len(response.predicted_path.poses) == n
            got = [
                (p.pose.position.x, p.pose.position.y, p.pose.position.z)
                for p in response.predicted_path.poses
            ]
            want = _expected_positions(initial.pose.position, push.direction, push.length, n)
            np.testing.assert_allclose(np.array(got), np.array(want), rtol=0, atol=1e-12)
            assert response.predicted_path.poses[-1].pose.orientation == initial.pose.orientation
            assert list(response.confidence) == pytest.approx([1 / (1 + i) for i in range(n)])

        # The action type works across processes too (feedback is not relied on).
        action_client = ActionClient(node, ExecutePush, "pp_execute_push")
        assert action_client.wait_for_server(timeout_sec=15.0), "ExecutePush not discovered"
        goal = ExecutePush.Goal(start=Point(x=0.1), end=Point(x=0.35), duration=2.5, frame_id="t")
        goal_future = action_client.send_goal_async(goal)
        executor.spin_until_future_complete(goal_future, timeout_sec=10.0)
        assert goal_future.done() and goal_future.result().accepted
        result_future = goal_future.result().get_result_async()
        executor.spin_until_future_complete(result_future, timeout_sec=10.0)
        assert result_future.done(), "ExecutePush result timed out"
        result = result_future.result().result
        assert (result.success, result.message, result.episode_index) == (True, "t:0.250", 25)
        action_client.destroy()
        executor.shutdown()
    finally:
        if node is not None:
            node.destroy_node()
        server.send_signal(signal.SIGINT)
        try:
            code = server.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=5.0)
            raise
    assert code == 0


def _run_build(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(BUILD_SCRIPT), *args], capture_output=True, text=True, timeout=30
    )


def test_build_script_usage_error() -> None:
    result = _run_build()
    assert result.returncode == 2
    assert "usage:" in result.stderr


def test_build_script_rejects_missing_venv(tmp_path: Path) -> None:
    result = _run_build(str(tmp_path / "nope"))
    assert result.returncode == 2
    assert "is not a directory" in result.stderr


def test_build_script_rejects_venv_without_ros_wheels(tmp_path: Path) -> None:
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    os.symlink(sys.executable, venv / "bin" / "python3")
    result = _run_build(str(venv), str(tmp_path / "build"))
    assert result.returncode == 1
    assert "share/ament_cmake/cmake missing" in result.stderr
    assert not (tmp_path / "build").exists()
