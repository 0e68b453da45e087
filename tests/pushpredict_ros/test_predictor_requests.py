"""The predictor node in-process: answers, the attached baseline against a brute-force
reference, every bad-request case, model loading and swapping under concurrent requests."""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from nav_msgs.msg import Path as PathMsg
from pushpredict_interfaces.srv import PredictPush
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from visualization_msgs.msg import Marker, MarkerArray

from pushpredict_core.episode import make_episode
from pushpredict_core.predictors import make_predictor
from pushpredict_core.push import STILL_S, StraightPush, planned_finger_path
from pushpredict_core.shapes import Box
from pushpredict_ros import common as C
from pushpredict_ros.clients import SuiteClient
from pushpredict_ros.conversions import path_msg, pose_stamped, push_parameters
from pushpredict_ros.model_store import save_generation
from pushpredict_ros.predictor import PredictorNode

BOX = Box(size=(0.1, 0.1, 0.15))
OBJ_P = np.array([0.4, 0.0, 0.075])
OBJ_Q = np.array([0.0, 0.0, 0.0, 1.0])
PUSH = StraightPush(np.array([0.28, 0.0, 0.075]), np.array([0.53, 0.0, 0.075]), 8.0, STILL_S)
MISS = StraightPush(np.array([0.28, 0.3, 0.075]), np.array([0.53, 0.3, 0.075]), 8.0, STILL_S)


@pytest.fixture
def served(
    rclpy_context: Context, tmp_path: Path
) -> Iterator[tuple[PredictorNode, SuiteClient, Path]]:
    models = tmp_path / "models"
    node = PredictorNode(
        context=rclpy_context,
        parameter_overrides=[
            Parameter("model_dir", value=str(models)),
            Parameter("max_horizon", value=2000),
        ],
    )
    executor = MultiThreadedExecutor(num_threads=4, context=rclpy_context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = SuiteClient(context=rclpy_context, name="test_predictor_client")
    client.wait_for(services=("predict", "load", "list"), timeout=20.0)
    try:
        yield node, client, models
    finally:
        client.close()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()


def _poses(resp: Any) -> tuple[np.ndarray, np.ndarray]:
    p = np.array(
        [
            [q.pose.position.x, q.pose.position.y, q.pose.position.z]
            for q in resp.predicted_path.poses
        ]
    )
    o = np.array(
        [
            [q.pose.orientation.x, q.pose.orientation.y, q.pose.orientation.z, q.pose.orientation.w]
            for q in resp.predicted_path.poses
        ]
    )
    return p, o


def _attached_reference(push: StraightPush, n: int = 150) -> np.ndarray:
    """Brute force: the box (axis-aligned, at OBJ_P) follows the finger from the first step at
    which the sphere (r = 15 mm) is within 2 mm of the face x = 0.35 (the finger moves along x)."""
    f = planned_finger_path(push, n)
    obj = OBJ_P.copy()
    out = [obj.copy()]
    touched = False
    for k in range(n):
        gap = (obj[0] - 0.05) - f[k, 0] - 0.015
        touched = touched or (gap <= 0.002 and abs(f[k, 1] - obj[1]) <= 0.05)
        if touched:
            obj = obj + (f[k + 1] - f[k])
        out.append(obj.copy())
    return np.array(out)


def test_baseline_answers_before_any_model(served: Any) -> None:
    _, client, _ = served
    resp = client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q), object_id="box")
    assert resp.success, resp.message
    assert "no trained model" in resp.message and "baseline 'attached'" in resp.message
    pos, quat = _poses(resp)
    assert pos.shape == (151, 3) and len(resp.confidence) == 151
    np.testing.assert_allclose(pos, _attached_reference(PUSH), atol=1e-9)
    np.testing.assert_allclose(quat, np.tile(OBJ_Q, (151, 1)), atol=1e-12)
    assert resp.compute_time > 0
    assert resp.predicted_path.header.frame_id == "table"


def test_missed_push_leaves_object_in_place(served: Any) -> None:
    _, client, _ = served
    pos, _ = _poses(client.predict(push=MISS, initial_pose=(OBJ_P, OBJ_Q)))
    np.testing.assert_array_equal(pos, np.tile(OBJ_P, (151, 1)))


def test_finger_path_equals_push_parameters(served: Any) -> None:
    _, client, _ = served
    by_params = _poses(client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q)))[0]
    f = planned_finger_path(PUSH, 150)
    t = 100.0 + np.arange(151) / 15.0
    q = np.tile(OBJ_Q, (151, 1))
    by_path = _poses(client.predict(finger_path=(t, f, q), initial_pose=(OBJ_P, OBJ_Q)))[0]
    np.testing.assert_allclose(by_path, by_params, atol=1e-9)
    # the same trajectory at 30 Hz is resampled to 15 Hz
    f30 = planned_finger_path(PUSH, 300, rate_hz=30.0)
    t30 = 100.0 + np.arange(301) / 30.0
    by_30 = _poses(
        client.predict(
            finger_path=(t30, f30, np.tile(OBJ_Q, (301, 1))), initial_pose=(OBJ_P, OBJ_Q)
        )
    )
    np.testing.assert_allclose(by_30[0], by_params, atol=1e-9)


@pytest.mark.parametrize(("horizon", "n_poses"), [(0, 151), (20, 21), (1, 2), (400, 401)])
def test_horizon(served: Any, horizon: int, n_poses: int) -> None:
    _, client, _ = served
    resp = client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q), horizon=horizon)
    assert resp.success and len(resp.predicted_path.poses) == n_poses
    stamps = [p.header.stamp.sec + 1e-9 * p.header.stamp.nanosec for p in resp.predicted_path.poses]
    np.testing.assert_allclose(np.diff(stamps), 1 / 15.0, atol=1e-6)


def _request(**changes: Any) -> PredictPush.Request:
    req = PredictPush.Request(object_id="box", horizon=0)
    req.initial_object_pose = pose_stamped(OBJ_P, OBJ_Q, 1.0)
    req.push = push_parameters(PUSH.start, PUSH.end, PUSH.duration)
    for k, v in changes.items():
        setattr(req, k, v)
    return req


def _path(stamps: Any, pos: Any, quat: Any = None, frame: str = "table") -> PathMsg:
    pos = np.asarray(pos, dtype=float)
    quat = np.tile(OBJ_Q, (pos.shape[0], 1)) if quat is None else np.asarray(quat, dtype=float)
    return path_msg(pos, quat, stamps, frame)


LINE = planned_finger_path(PUSH, 10)
T11 = np.arange(11) / 15.0
BAD_QUAT = np.tile([0.0, 0.0, 0.0, 2.0], (11, 1))


def _nan_line() -> np.ndarray:
    a = LINE.copy()
    a[3, 1] = math.nan
    return a


BAD = [
    ("empty", dict(push=push_parameters(PUSH.start, PUSH.start, 0.0)), "empty trajectory"),
    (
        "non-monotonic",
        dict(finger_path=_path(T11[[0, 2, 1, 3, 4, 5, 6, 7, 8, 9, 10]], LINE)),
        "non-monotonic",
    ),
    (
        "duplicate stamps",
        dict(finger_path=_path(np.zeros(11), LINE)),
        "not strictly increasing at pose 1",
    ),
    ("single pose", dict(finger_path=_path(T11[:1], LINE[:1])), "at least 2 needed"),
    ("NaN in path", dict(finger_path=_path(T11, _nan_line())), "finger_path: contains NaN"),
    (
        "NaN in push",
        dict(push=push_parameters([math.nan, 0, 0.07], PUSH.end, 8.0)),
        "must be finite",
    ),
    (
        "NaN initial pose",
        dict(initial_object_pose=pose_stamped([0.4, math.nan, 0.07], OBJ_Q, 1.0)),
        "initial_object_pose: contains NaN",
    ),
    ("non-unit quaternion", dict(finger_path=_path(T11, LINE, BAD_QUAT)), "not a unit quaternion"),
    (
        "unknown path frame",
        dict(finger_path=_path(T11, LINE, frame="world")),
        r"unknown frame\(s\) \['world'\]",
    ),
    (
        "unknown pose frame",
        dict(initial_object_pose=pose_stamped(OBJ_P, OBJ_Q, 1.0, "camera")),
        "initial_object_pose: unknown frame 'camera'",
    ),
    ("unknown object", dict(object_id="banana"), "unknown object 'banana'"),
    ("negative horizon", dict(horizon=-1), "horizon: must be >= 0"),
    ("huge horizon", dict(horizon=10**6), "above max_horizon 2000"),
    (
        "zero push direction",
        dict(push=push_parameters(PUSH.start, PUSH.start, 8.0)),
        "direction: must be non-zero",
    ),
    (
        "negative duration",
        dict(push=push_parameters(PUSH.start, PUSH.end, -1.0)),
        "duration: must be > 0",
    ),
    ("unknown model", dict(model_name="no-such-model"), "unknown model 'no-such-model'"),
]


@pytest.mark.parametrize(("changes", "match"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_requests_are_refused_with_a_reason(
    served: Any, changes: dict[str, Any], match: str
) -> None:
    _, client, _ = served
    import re

    resp = client._call(client.predict_client, _request(**changes), 20.0, "predict")
    assert not resp.success
    assert re.search(match, resp.message), resp.message
    assert len(resp.predicted_path.poses) == 0


def test_missing_initial_pose_uses_the_object_pose_seen_last(
    served: Any, rclpy_context: Context
) -> None:
    node, client, _ = served
    req = _request()
    req.initial_object_pose = pose_stamped([0, 0, 0], [0, 0, 0, 0], 0.0)  # "not given"
    resp = client._call(client.predict_client, req, 20.0, "predict")
    assert not resp.success and "no object pose received yet" in resp.message
    pub = client.node.create_publisher(
        type(pose_stamped(OBJ_P, OBJ_Q, 0.0)), C.OBJECT_POSE, C.STATE_QOS
    )
    deadline = time.monotonic() + 10
    while node._object_pose is None and time.monotonic() < deadline:
        pub.publish(pose_stamped(OBJ_P, OBJ_Q, 5.0))
        time.sleep(0.05)
    resp = client._call(client.predict_client, req, 20.0, "predict")
    assert resp.success
    np.testing.assert_allclose(_poses(resp)[0], _attached_reference(PUSH), atol=1e-9)


def test_markers_outline_the_object_along_the_prediction(served: Any) -> None:
    _, client, _ = served
    got: list[MarkerArray] = []
    client.node.create_subscription(MarkerArray, C.PREDICTION_MARKERS, got.append, C.EPISODE_QOS)
    time.sleep(0.5)
    client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q))
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        time.sleep(0.05)
    markers = got[-1].markers
    assert markers[0].action == Marker.DELETEALL
    drawn = markers[1:]
    assert len(drawn) == 11  # poses 0, 15, ..., 150
    n_edges = BOX.edges().shape[0]
    assert all(m.type == Marker.LINE_LIST and len(m.points) == 2 * n_edges for m in drawn)
    # the last outline's centre is the predicted final position
    last = np.array([[p.x, p.y, p.z] for p in drawn[-1].points]).mean(axis=0)
    np.testing.assert_allclose(last, _attached_reference(PUSH)[-1], atol=1e-9)


def _episode(dx: float) -> Any:
    t = np.arange(20) / 15.0
    f = np.column_stack([0.3 + 0.01 * np.arange(20), np.zeros(20), np.full(20, 0.075)])
    o = np.column_stack([0.4 + dx * np.arange(20), np.zeros(20), np.full(20, 0.075)])
    q = np.tile(OBJ_Q, (20, 1))
    return make_episode(t, f, q, o, q, object_id="box", shape=BOX, kind="forward")


def test_load_list_and_swap_models_under_concurrent_requests(served: Any) -> None:
    _node, client, models = served
    ep = _episode(0.002)
    g0 = save_generation(models, 0, {"static": make_predictor("static").fit([ep])})
    g1 = save_generation(models, 1, {"attached": make_predictor("attached").fit([ep])})
    bad = client.load_model("model_9999")
    assert not bad.success and "no model of that name" in bad.message
    listed = client.list_models()
    assert list(listed.names) == ["model_0000", "model_0001"] and listed.active == ""
    assert list(listed.predictors) == ["static", "attached"]
    static_final = OBJ_P
    attached_final = _attached_reference(PUSH)[-1]
    answers: list[Any] = []
    errors: list[BaseException] = []

    def ask() -> None:
        try:
            for _ in range(8):
                answers.append(client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q), timeout=30))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=ask) for _ in range(3)]
    for t in threads:
        t.start()
    loads = 0
    while any(t.is_alive() for t in threads):
        assert client.load_model((g0 if loads % 2 else g1).name).success
        loads += 1
    for t in threads:
        t.join()
    assert not errors and len(answers) == 24 and loads >= 2
    for resp in answers:
        assert resp.success, resp.message
        final = _poses(resp)[0][-1]
        assert np.allclose(final, static_final, atol=1e-9) or np.allclose(
            final, attached_final, atol=1e-9
        )
        assert resp.message.startswith(
            ("model model_0000/static", "model model_0001/attached", "no trained model")
        )
    assert client.load_model("model_0000").success
    assert client.list_models().active == "model_0000"
    resp = client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q))
    assert resp.message.startswith("model model_0000/static")
    np.testing.assert_array_equal(_poses(resp)[0], np.tile(OBJ_P, (151, 1)))
    # a model of another object: the baseline answers for this one
    resp = client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q), object_id="cylinder")
    assert resp.success and "baseline 'attached'" in resp.message


# -- PredictPushes ---------------------------------------------------------------------------
FAN = [PUSH, MISS,
       StraightPush(np.array([0.28, 0.02, 0.075]), np.array([0.48, 0.02, 0.075]), 8.0, STILL_S),
       StraightPush(np.array([0.28, -0.03, 0.075]), np.array([0.43, -0.03, 0.075]), 4.0, STILL_S)]


def test_predict_pushes_equals_single_predictions_and_ranks_by_goal(served: Any) -> None:
    _, client, _ = served
    got: list[MarkerArray] = []
    client.node.create_subscription(MarkerArray, C.CANDIDATE_MARKERS, got.append, C.EPISODE_QOS)
    client.wait_for(services=("predict_many",), timeout=20.0)
    time.sleep(0.3)
    goal = np.array([0.6, 0.0, 0.075])
    resp = client.predict_many(pushes=FAN, initial_pose=(OBJ_P, OBJ_Q), samples=2, goal=goal)
    assert resp.success, resp.message
    assert "has no conditional density: no spread" in resp.message  # the attached baseline
    assert resp.steps == 151 and len(resp.predicted_paths) == 4  # the longest push: 150 steps
    assert len(resp.confidence) == 4 * 151 and len(resp.position_std) == 0
    finals = []
    for i, push in enumerate(FAN):
        single = client.predict(push=push, initial_pose=(OBJ_P, OBJ_Q), horizon=150)
        p = np.array([[q.pose.position.x, q.pose.position.y, q.pose.position.z]
                      for q in resp.predicted_paths[i].poses])
        np.testing.assert_allclose(p, _poses(single)[0], atol=1e-12)
        finals.append(p[-1])
        f = resp.final_poses[i].position
        np.testing.assert_allclose([f.x, f.y, f.z], p[-1], atol=1e-12)
    err = np.linalg.norm(np.array(finals) - goal, axis=1)
    np.testing.assert_allclose(resp.goal_error, err, atol=1e-12)
    assert resp.best == int(np.argmin(err)) == 0
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        time.sleep(0.05)
    markers = got[-1].markers
    assert markers[0].action == Marker.DELETEALL and len(markers) == 5
    assert all(m.type == Marker.LINE_STRIP and len(m.points) == 151 for m in markers[1:])
    best, worst = markers[1 + resp.best].color, markers[1 + int(np.argmax(err))].color
    assert (best.g, best.r) == (1.0, 0.0) and (worst.r, worst.g) == (1.0, 0.0)


def test_predict_pushes_spread_of_sampled_rollouts(served: Any) -> None:
    _node, client, models = served
    eps = [_episode(dx) for dx in (0.001, 0.002, 0.003, 0.0015)]
    kdef = make_predictor("KDEF-GA", param="quat", bandwidths="rule-of-thumb", generations=3,
                          population=8, m_max=20).fit(eps)
    g = save_generation(models, 0, {"KDEF-GA": kdef})
    assert client.load_model(g.name).success
    resp = client.predict_many(pushes=FAN[:2], initial_pose=(OBJ_P, OBJ_Q), samples=3, horizon=12)
    assert resp.success, resp.message
    assert resp.steps == 13 and resp.best == -1 and len(resp.goal_error) == 0
    ps = np.array(resp.position_std).reshape(2, 13)
    rs = np.array(resp.rotation_std).reshape(2, 13)
    assert np.all(ps[:, 0] < 1e-12) and np.all(ps >= 0) and np.all(np.isfinite(rs))  # step 0: the given pose
    assert len(resp.confidence) == 26


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda r: r.pushes.clear(), "none given \\(N = 0\\)"),
        (lambda r: r.pushes.extend(r.pushes * 40), "above max_candidates 64"),
        (lambda r: setattr(r, "samples", 17), "samples: must be in \\[0, max_samples 16\\]"),
        (lambda r: setattr(r, "samples", -1), "samples: must be in"),
        (lambda r: setattr(r.pushes[1], "length", math.nan), "candidate 1: push: .*NaN"),
        (lambda r: r.finger_paths.append(path_msg(planned_finger_path(PUSH, 5), np.tile(OBJ_Q, (6, 1)),
                                                    np.arange(6) / 15.0)), "not both"),
        (lambda r: setattr(r, "candidate_object_ids", ["box", "cylinder"]), "mixed objects"),
        (lambda r: setattr(r, "candidate_object_ids", ["box"]), "1 given for 2 candidates"),
        (lambda r: setattr(r.goal.pose.position, "x", math.nan), "goal: contains NaN"),
        (lambda r: setattr(r.goal.header, "frame_id", "world"), "goal: unknown frame 'world'"),
        (lambda r: setattr(r, "horizon", 5000), "horizon: must be in \\[0, max_horizon 2000\\]"),
    ],
)
def test_predict_pushes_refuses_bad_requests(served: Any, change: Any, reason: str) -> None:
    from pushpredict_interfaces.srv import PredictPushes

    _, client, _ = served
    client.wait_for(services=("predict_many",), timeout=20.0)

    def request() -> Any:
        req = PredictPushes.Request(object_id="box")
        req.initial_object_pose = pose_stamped(OBJ_P, OBJ_Q, 0.0)
        req.pushes = [push_parameters(p.start, p.end, p.duration) for p in FAN[:2]]
        req.goal = pose_stamped(OBJ_P, OBJ_Q, 0.0)
        return req

    bad = request()
    change(bad)
    resp = client._call(client.predict_many_client, bad, 20.0, "predict_many")
    assert not resp.success
    assert re.search(reason, resp.message), resp.message
    ok = client._call(client.predict_many_client, request(), 20.0, "predict_many")
    assert ok.success, ok.message  # the node keeps serving
