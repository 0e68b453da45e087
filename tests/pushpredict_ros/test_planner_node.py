"""The planner node across processes on the fake rig: PushToGoal pushes, reports each push, refuses bad goals."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from rclpy.context import Context

from pushpredict_core.episode import make_episode
from pushpredict_core.modelfile import save_model
from pushpredict_core.predictors.base import make_predictor
from pushpredict_core.shapes import Box
from pushpredict_ros.clients import SuiteClient


def _static_model(path: Path) -> Path:
    """A ``static`` model of the rig's box (every candidate predicts no motion: the plan is any touching push)."""
    n = 20
    t = np.arange(n) / 15.0
    f = np.column_stack([0.2 + 0.002 * np.arange(n), np.zeros(n), np.full(n, 0.075)])
    o = np.tile([0.35, 0.0, 0.075], (n, 1))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    ep = make_episode(t, f, q, o, q, object_id="box", shape=Box(size=(0.1, 0.1, 0.15)), kind="forward")
    return save_model(path, make_predictor("static").fit([ep]))


@pytest.fixture
def rig(tmp_path: Path, ros_env: dict[str, str], rclpy_context: Context) -> Iterator[SuiteClient]:
    model = _static_model(tmp_path / "static.npz")
    procs = [_arm(ros_env), _planner(ros_env, model)]
    client = SuiteClient(context=rclpy_context, name="planner_test")
    try:
        client.object_pose(timeout=60.0)
        yield client
    finally:
        client.close()
        _stop(procs)


def _arm(env: dict[str, str], *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "pushpredict_ros.arm_driver", "--ros-args", "-p", "mode:=finger",
                             "-p", "speed:=1.0", "-p", "episode_wait:=0.1", *extra], env=env, text=True)


def _planner(env: dict[str, str], model: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "pushpredict_ros.planner", "--ros-args", "-p", f"model:={model}",
                             "-p", "candidates:=8", "-p", "iterations:=1", "-p", "max_budget:=5", *extra],
                            env=env, text=True)


def _stop(procs: list[subprocess.Popen[str]]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()


def test_push_to_goal_pushes_reports_and_refuses(rig: SuiteClient) -> None:
    p0, _q0 = rig.object_pose(timeout=10.0)
    goal = (float(p0[0]) + 0.15, float(p0[1]) + 0.05)
    t0 = time.monotonic()
    res, feedback = rig.push_to_goal(*goal, tol_pos=0.005, budget=2, timeout=300.0)
    assert res.message in ("budget spent", "reached"), res.message
    assert res.pushes == 2 or res.success
    assert 0 < len(feedback) <= res.pushes
    assert [f.push_index for f in feedback] == list(range(len(feedback)))
    p1, _ = rig.object_pose(timeout=10.0, newer_than=t0)
    assert float(np.linalg.norm(p1[:2] - p0[:2])) > 0.005  # the executed pushes moved the box
    final = np.array([res.final_pose.position.x, res.final_pose.position.y])
    assert res.final_error_pos == pytest.approx(float(np.hypot(*(final - goal))), abs=1e-9)
    for kwargs, reason in [
        ({"x": math.nan, "y": 0.0, "budget": 2}, "finite"),
        ({"x": 5.0, "y": 0.0, "budget": 2}, "workspace"),
        ({"x": 0.4, "y": 0.0, "budget": 6}, "budget must be in"),
        ({"x": 0.4, "y": 0.0}, "budget must be in [1, 5], got 0"),  # 0 = the default 8, above max_budget
        ({"x": 0.4, "y": 0.0, "tol_pos": 0.9, "budget": 2}, "tolerance"),
    ]:
        bad, fb = rig.push_to_goal(**kwargs, timeout=30.0)
        assert not bad.success and bad.message.startswith("refused: ") and reason in bad.message, bad.message
        assert bad.pushes == 0 and fb == []
    # the node still serves after the refusals
    ok, _ = rig.push_to_goal(float(p1[0]), float(p1[1]), tol_pos=0.05, budget=1, timeout=120.0)
    assert ok.success and ok.message == "reached" and ok.pushes == 0
    # a goal cancelled while the arm pushes (3 s after it was sent: planning takes well under a
    # second with this model, and a push lasts 1 + ~8 + 1 s): the arm stops, the goal ends 'cancelled'
    cancel = threading.Event()
    threading.Timer(3.0, cancel.set).start()
    t1 = time.monotonic()
    res, fb = rig.push_to_goal(float(p1[0]) + 0.2, float(p1[1]), budget=3, timeout=120.0, cancel=cancel)
    assert res.message == "cancelled" and not res.success, res.message
    assert fb == [] and time.monotonic() - t1 < 8.0  # stopped within the first push
    # and the arm takes the next goal at once (the cancelled push does not hold it)
    t2 = time.monotonic()
    again, fb = rig.push_to_goal(float(p1[0]) + 0.2, float(p1[1]), budget=1, timeout=120.0)
    assert again.message in ("budget spent", "reached") and again.pushes == 1, again.message
    assert time.monotonic() - t2 < 30.0


def test_losing_the_object_pose_mid_sequence_aborts_with_a_clear_result(
    tmp_path: Path, ros_env: dict[str, str], rclpy_context: Context
) -> None:
    """The object pose comes through a relay (a tracker) that goes silent when the first push starts:
    the planner executes that push, waits ``pose_timeout`` for a newer pose, and ends the goal
    'lost the object pose' after one push, without success, and keeps serving."""
    model = _static_model(tmp_path / "static.npz")
    relay = Path(__file__).parent / "helper_nodes" / "pp_pose_relay.py"
    procs = [
        _arm(ros_env, "-p", "object_pose_topic:=/pp_hidden/object_pose"),
        subprocess.Popen([sys.executable, str(relay)], env=ros_env, stdout=subprocess.PIPE, text=True),
        _planner(ros_env, model, "-p", "pose_timeout:=3.0"),
    ]
    client = SuiteClient(context=rclpy_context, name="planner_lost_test")
    try:
        p0, _ = client.object_pose(timeout=60.0)
        res, feedback = client.push_to_goal(float(p0[0]) + 0.15, float(p0[1]), budget=3, timeout=300.0)
        assert res.message == "lost the object pose" and not res.success, res.message
        assert res.pushes == 1 and feedback == []  # the push ran; no observed pose to report
        assert procs[1].poll() is None
        # no pose at all now: a new goal ends the same way before any push
        again, fb = client.push_to_goal(float(p0[0]) + 0.15, float(p0[1]), budget=3, timeout=120.0)
        assert again.message == "lost the object pose" and again.pushes == 0 and fb == [], again.message
        assert procs[2].poll() is None  # the planner still runs
    finally:
        client.close()
        _stop(procs)
        assert procs[1].stdout is not None
        assert "lost the object" in procs[1].stdout.read()
