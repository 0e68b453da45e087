"""Fault drill of the predictor node: poison requests, hostile model names and files, a burst of
concurrent callers. Every request gets an answer or a refusal with a reason, and the node
keeps serving (issue 18)."""

from __future__ import annotations

import io
import json
import re
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from pushpredict_interfaces.msg import PushParameters
from pushpredict_interfaces.srv import PredictPush
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter

from pushpredict_core.episode import make_episode
from pushpredict_core.modelfile import MAX_MODEL_BYTES
from pushpredict_core.predictors import make_predictor
from pushpredict_core.push import STILL_S, StraightPush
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


@pytest.fixture
def served(rclpy_context: Context, tmp_path: Path) -> Iterator[tuple[PredictorNode, SuiteClient, Path]]:
    models = tmp_path / "models"
    models.mkdir()
    node = PredictorNode(
        context=rclpy_context, parameter_overrides=[Parameter("model_dir", value=str(models))]
    )
    executor = MultiThreadedExecutor(num_threads=4, context=rclpy_context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    client = SuiteClient(context=rclpy_context, name="test_fault_drill_client")
    client.wait_for(services=("predict", "load", "list"), timeout=20.0)
    try:
        yield node, client, models
    finally:
        client.close()
        executor.shutdown(timeout_sec=2.0)
        node.destroy_node()


def _good() -> PredictPush.Request:
    req = PredictPush.Request(object_id="box")
    req.initial_object_pose = pose_stamped(OBJ_P, OBJ_Q, 1.0)
    req.push = push_parameters(PUSH.start, PUSH.end, PUSH.duration)
    return req


def _push(start: Any, direction: Any, length: float, duration: float) -> PushParameters:
    msg = PushParameters(kind="straight", length=float(length), duration=float(duration))
    msg.start.x, msg.start.y, msg.start.z = (float(v) for v in start)
    msg.direction.x, msg.direction.y, msg.direction.z = (float(v) for v in direction)
    return msg


def _long_path(n: int, dt: float) -> Any:
    t = 10.0 + dt * np.arange(n)
    pos = np.column_stack([np.linspace(0.28, 0.53, n), np.zeros(n), np.full(n, 0.075)])
    return path_msg(pos, np.tile(OBJ_Q, (n, 1)), t)


def _with(**changes: Any) -> PredictPush.Request:
    req = _good()
    for k, v in changes.items():
        setattr(req, k, v)
    return req


#: (id, request, expected refusal): each one once crashed, hung or answered nonsense.
POISON = [
    (
        "duration 1e308",
        lambda: _with(push=_push(PUSH.start, [1, 0, 0], 0.25, 1e308)),
        r"push.duration: 1e\+308 s is above max_push_duration 600 s",
    ),
    (
        "duration 500 s beyond max_horizon",
        lambda: _with(push=_push(PUSH.start, [1, 0, 0], 0.25, 500.0)),
        r"push \(1 \+ duration \+ 1 s\): 502 s is 7530 steps at 15 Hz, above max_horizon 3000",
    ),
    (
        "length 1e308",
        lambda: _with(push=_push(PUSH.start, [1, 0, 0], 1e308, 8.0)),
        r"push: end point .* beyond workspace_radius 2 m",
    ),
    (
        "10 km push",
        lambda: _with(push=_push(PUSH.start, [1, 0, 0], 10_000.0, 8.0)),
        r"push: end point \(start \+ length \* direction\): 1e\+04 m from the table origin",
    ),
    (
        "push start far away",
        lambda: _with(push=_push([5000.0, 0, 0], [1, 0, 0], 0.25, 8.0)),
        r"push.start: 5000 m from the table origin, beyond workspace_radius 2 m",
    ),
    (
        "initial pose x = 1e308",
        lambda: _with(initial_object_pose=pose_stamped([1e308, 0, 0.075], OBJ_Q, 1.0)),
        r"initial_object_pose: 1e\+308 m from the table origin",
    ),
    (
        "initial pose inf",
        lambda: _with(initial_object_pose=pose_stamped([np.inf, 0, 0.075], OBJ_Q, 1.0)),
        "initial_object_pose: contains NaN or inf",
    ),
    (
        "4000-pose path of 1 s steps",
        lambda: _with(finger_path=_long_path(4000, 1.0)),
        r"finger_path: 3999 s is 5.998e\+04 steps at 15 Hz, above max_horizon 3000",
    ),
    (
        "path of 20000 poses",
        lambda: _with(finger_path=_long_path(20_000, 1e-3)),
        "finger_path: 20000 poses, above max_path_poses 10000",
    ),
    (
        "path far away",
        lambda: _with(finger_path=path_msg([[0.3, 0, 0.07], [1e300, 0, 0.07]], np.tile(OBJ_Q, (2, 1)), [0.0, 1.0])),
        "finger_path: 1e\\+300 m from the table origin",
    ),
    (
        "pose with empty frame",
        lambda: _with(initial_object_pose=pose_stamped(OBJ_P, OBJ_Q, 1.0, "")),
        "initial_object_pose: a pose with an empty frame_id; set frame_id 'table'",
    ),
    ("object id of 10 kB", lambda: _with(object_id="x" * 10_000), "object_id / model_name: too long"),
    ("horizon int32 max", lambda: _with(horizon=2**31 - 1), "above max_horizon 3000"),
]


@pytest.mark.parametrize(("make", "match"), [p[1:] for p in POISON], ids=[p[0] for p in POISON])
def test_poison_request_is_refused_and_the_node_keeps_serving(
    served: Any, make: Any, match: str
) -> None:
    _, client, _ = served
    req = make()  # building a 20,000-pose request takes seconds on a loaded machine: not the node's time
    t0 = time.monotonic()
    resp = client._call(client.predict_client, req, 20.0, "predict")
    assert not resp.success and re.search(match, resp.message), resp.message
    # refused before any prediction: the node's own time is tiny, the round trip bounded
    assert len(resp.predicted_path.poses) == 0 and resp.compute_time < 0.5, resp.compute_time
    assert time.monotonic() - t0 < 15.0
    good = client._call(client.predict_client, _good(), 20.0, "predict")
    assert good.success and len(good.predicted_path.poses) == 151, good.message


def test_seven_poison_requests_in_a_row_then_a_good_one(served: Any) -> None:
    _, client, _ = served
    for _id, make, _match in POISON[:7]:
        resp = client._call(client.predict_client, make(), 20.0, "predict")
        assert not resp.success and resp.message, _id
    good = client._call(client.predict_client, _good(), 20.0, "predict")
    assert good.success and len(good.predicted_path.poses) == 151, good.message


def test_long_path_with_a_horizon_is_bounded(served: Any) -> None:
    _, client, _ = served
    resp = client._call(
        client.predict_client, _with(finger_path=_long_path(4000, 1.0), horizon=100), 20.0, "predict"
    )
    assert resp.success and len(resp.predicted_path.poses) == 101, resp.message


def test_default_built_request_uses_the_object_pose_seen_last(served: Any) -> None:
    node, client, _ = served
    req = PredictPush.Request()  # what a client gets without filling the pose: w = 1, frame ""
    assert req.initial_object_pose.pose.orientation.w == 1.0
    req.push = push_parameters(PUSH.start, PUSH.end, PUSH.duration)
    resp = client._call(client.predict_client, req, 20.0, "predict")
    assert not resp.success
    assert "initial_object_pose: not given and no object pose received yet" in resp.message
    pub = client.node.create_publisher(PoseStamped, C.OBJECT_POSE, C.STATE_QOS)
    bad = pose_stamped([np.nan, 0, 0], OBJ_Q, 4.0)  # a poisoned pose stream is ignored
    deadline = time.monotonic() + 10
    while node._object_pose is None and time.monotonic() < deadline:
        pub.publish(bad)
        pub.publish(pose_stamped(OBJ_P, OBJ_Q, 5.0))
        time.sleep(0.05)
    pub.publish(bad)
    time.sleep(0.2)
    resp = client._call(client.predict_client, req, 20.0, "predict")
    assert resp.success and resp.message.endswith("initial pose: the object pose seen last")
    p0 = resp.predicted_path.poses[0].pose.position
    np.testing.assert_allclose([p0.x, p0.y, p0.z], OBJ_P, atol=1e-12)


def _npz(entries: dict[str, bytes], path: Path, *, deflate: bool = False) -> Path:
    mode = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", mode) as z:
        for name, data in entries.items():
            z.writestr(name, data)
    return path


def _npy(shape: tuple[int, ...], payload: bytes = b"") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + payload


def _meta() -> bytes:
    meta = {"format": "pushpredict-model", "format_version": 1, "predictor": "static"}
    buf = io.BytesIO()
    np.save(buf, np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    return buf.getvalue()


def _zip_bomb(path: Path, nbytes: int) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("__meta__.npy", _meta())
        with z.open("X.npy", "w", force_zip64=True) as fh:
            fh.write(_npy((nbytes // 8,)))
            chunk = bytes(2**20)
            for _ in range(nbytes // len(chunk)):
                fh.write(chunk)
    return path


def test_load_model_takes_names_from_model_dir_only(served: Any, tmp_path: Path) -> None:
    _, client, models = served
    ep = make_episode(
        np.arange(20) / 15.0,
        np.column_stack([0.3 + 0.01 * np.arange(20), np.zeros(20), np.full(20, 0.075)]),
        np.tile(OBJ_Q, (20, 1)),
        np.tile(OBJ_P, (20, 1)),
        np.tile(OBJ_Q, (20, 1)),
        object_id="box",
        shape=BOX,
        kind="forward",
    )
    outside = save_generation(tmp_path / "elsewhere", 0, {"static": make_predictor("static").fit([ep])})
    save_generation(models, 0, {"static": make_predictor("static").fit([ep])})
    _npz({"__meta__.npy": _meta(), "X.npy": _npy((10**12,), bytes(800))}, models / "huge.npz")
    _zip_bomb(models / "bomb.npz", MAX_MODEL_BYTES + 2**20)
    assert (models / "bomb.npz").stat().st_size < 2 * 2**20  # small on disk, 257 MiB inflated
    (models / "link").symlink_to(outside)
    refusals = {
        str(outside): "not a path",
        "../elsewhere/model_0000": "not a path",
        "/etc/passwd": "not a path",
        "..": "not a path",
        "": "not a path",
        "link": "links outside",
        "model_0042": "no model of that name",
        "huge.npz": r"claims shape \(1000000000000,\)",
        "bomb.npz": f"bytes uncompressed, above the limit of {MAX_MODEL_BYTES} bytes",
    }
    for name, why in refusals.items():
        t0 = time.monotonic()
        resp = client.load_model(name)
        assert not resp.success and re.search(why, resp.message), (name, resp.message)
        assert time.monotonic() - t0 < 5.0, name
    assert client.list_models().active == ""
    ok = client.load_model("model_0000")
    assert ok.success, ok.message
    resp = client.predict(push=PUSH, initial_pose=(OBJ_P, OBJ_Q))
    assert resp.success and resp.message.startswith("model model_0000/static")


def test_fifty_concurrent_calls_are_all_answered(served: Any) -> None:
    node, client, _ = served
    n = 50
    answers: list[Any] = []
    errors: list[BaseException] = []
    lock = threading.Lock()
    start = threading.Barrier(n)

    def ask(i: int) -> None:
        req = _good() if i % 5 else _with(push=_push(PUSH.start, [1, 0, 0], 0.25, 1e308))
        start.wait()
        try:
            resp = client._call(client.predict_client, req, 60.0, "predict")
            with lock:
                answers.append((i, resp))
        except BaseException as exc:
            with lock:
                errors.append(exc)

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=90)
    assert not errors and len(answers) == n
    answered = sum(1 for _i, r in answers if r.success)
    refused = sum(1 for _i, r in answers if not r.success)
    print(f"{n} concurrent calls: {answered} answered, {refused} refused")
    assert (answered, refused) == (40, 10)
    assert all(r.success == bool(i % 5) for i, r in answers)
    assert node.served >= 40


# ---------------------------------------------------------------- Katana link drop and return
def _katana_counts(p: np.ndarray, pitch: float) -> tuple[int, ...]:
    from pushpredict_ros.katana.kinematics import KATANA_6M180_MOTORS, angles_to_counts, inverse_kinematics

    q = inverse_kinematics(p, pitch)
    return (*(int(c) for c in angles_to_counts(q)), KATANA_6M180_MOTORS[5].encoder_offset)


def test_katana_backend_reconnects_after_the_emulator_link_drops_and_comes_back() -> None:
    from pushpredict_ros.backends.base import LimitError
    from pushpredict_ros.backends.katana import KatanaArmBackend
    from pushpredict_ros.katana.emulator import KatanaEmulator
    from pushpredict_ros.katana.errors import KatanaError

    start, end, pitch = np.array([0.40, -0.08, 0.03]), np.array([0.40, 0.02, 0.03]), -1.0
    counts = _katana_counts(start, pitch)
    emu = KatanaEmulator(initial_counts=counts)
    host, port = emu.serve_tcp()
    backend = KatanaArmBackend(url=f"tcp://{host}:{port}", pitch=pitch, env={}, reconnect_period=0.2)
    emu2: KatanaEmulator | None = None
    try:
        backend.connect()
        backend.sample()
        emu.close()  # the link drops (controller off, cable out)
        with pytest.raises(KatanaError):
            for _ in range(3):
                backend.sample()
        assert not backend.connected
        with pytest.raises(LimitError, match="cannot read the arm position"):
            backend.execute_line(start, end, 1.0, still=0.1)
        emu2 = KatanaEmulator(initial_counts=counts)  # ... and comes back on the same address
        emu2.serve_tcp(host, port)
        deadline = time.monotonic() + 5.0
        while True:
            try:
                s = backend.sample()
                break
            except KatanaError:
                assert time.monotonic() < deadline, "the backend did not reconnect within 5 s"
                time.sleep(0.05)
        assert backend.reconnects == 1 and backend.connected
        np.testing.assert_allclose(s.tip_pos, start, atol=2e-3)
        traj = backend.execute_line(start, end, 1.0, lambda _p, _s: None, still=0.1)
        assert traj.completed and len(traj.samples) > 10
        np.testing.assert_allclose(traj.samples[-1].tip_pos, end, atol=5e-3)
    finally:
        backend.close()
        emu.close()
        if emu2 is not None:
            emu2.close()
