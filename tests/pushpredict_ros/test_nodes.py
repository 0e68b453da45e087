"""Nodes and their parts in-process: backends and limits, the arm driver's action, stop and
watchdog, the recorder's segmentation and dataset folder, the trainer, replay, conversions
and the command-line error paths."""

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
from pushpredict_interfaces.msg import PushEpisode
from pushpredict_interfaces.srv import Retrain
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from pushpredict.cli import main as cli_main
from pushpredict_core.episode import make_episode
from pushpredict_core.errors import BagError, ValidationError
from pushpredict_core.modelfile import read_model
from pushpredict_core.push import STILL_S, StraightPush, planned_finger_path
from pushpredict_core.shapes import Box
from pushpredict_data.bags import write_episodes
from pushpredict_data.dataset import dataset_files, read_dataset
from pushpredict_ros import common as C
from pushpredict_ros.arm_driver import ArmDriver
from pushpredict_ros.backends import backend_class, make_backend, register_backend
from pushpredict_ros.backends.base import ArmBackend, LimitError, Limits, Trajectory
from pushpredict_ros.backends.fake import FakeBackend
from pushpredict_ros.clients import SuiteClient, default_push
from pushpredict_ros.conversions import episode_from_msg, episode_msg
from pushpredict_ros.recorder import Recorder, _Stream, cut_episode
from pushpredict_ros.replay import replay
from pushpredict_ros.trainer import Trainer, parse_settings

BOX = Box(size=(0.1, 0.1, 0.15))
Q0 = np.array([0.0, 0.0, 0.0, 1.0])


def _spin(context: Context, *nodes: Node) -> tuple[MultiThreadedExecutor, threading.Thread]:
    ex = MultiThreadedExecutor(num_threads=6, context=context)
    for n in nodes:
        ex.add_node(n)
    t = threading.Thread(target=ex.spin, daemon=True)
    t.start()
    return ex, t


def _episode(n: int = 20, dx: float = 0.002, t0: float = 0.0, **params: Any) -> Any:
    t = t0 + np.arange(n) / 15.0
    f = np.column_stack([0.3 + 0.01 * np.arange(n), np.zeros(n), np.full(n, 0.075)])
    o = np.column_stack([0.4 + dx * np.arange(n), np.zeros(n), np.full(n, 0.075)])
    q = np.tile(Q0, (n, 1))
    return make_episode(t, f, q, o, q, object_id="box", shape=BOX, kind="forward", params=params)


# ---------------------------------------------------------------- backends (no ROS)
@pytest.fixture(scope="module")
def fake() -> Iterator[FakeBackend]:
    b = FakeBackend(speed=0.0, seed=2, mode="arm")
    b.connect()
    yield b
    b.close()


def test_planned_finger_path_profile() -> None:
    push = StraightPush(np.zeros(3), np.array([0.24, 0.0, 0.0]), 8.0, STILL_S)
    f = planned_finger_path(push, 150)
    assert f.shape == (151, 3)
    np.testing.assert_array_equal(f[:16], 0.0)  # still for 1 s (t = 0 .. 1)
    np.testing.assert_allclose(f[135:, 0], 0.24)  # still again from t = 9 s
    np.testing.assert_allclose(np.diff(f[15:136, 0]), 0.24 / 120)  # constant speed


@pytest.mark.parametrize(
    ("start", "end", "duration", "match"),
    [
        (
            [0.3, 0.0, 0.075],
            [0.5, 0.0, 0.075],
            0.5,
            r"velocity: tip speed 0\.400 m/s exceeds max_speed",
        ),
        ([0.3, 0.0, 0.075], [0.5, 0.0, 0.9], 8.0, "workspace: end .* outside the workspace on z"),
        (
            [0.3, -0.6, 0.075],
            [0.5, 0.0, 0.075],
            8.0,
            "workspace: start .* outside the workspace on y",
        ),
        ([0.3, 0.0, 0.075], [0.5, 0.0, 0.075], 0.0, r"duration 0 s outside \(0, 60\]"),
        ([0.3, 0.0, 0.075], [0.5, 0.0, 0.075], 100.0, r"duration 100 s outside \(0, 60\]"),
        ([0.3, math.nan, 0.075], [0.5, 0.0, 0.075], 8.0, "must be finite"),
        ([0.78, 0.44, 0.58], [0.78, 0.40, 0.58], 8.0, "joint limits: "),
    ],
)
def test_limits_refuse_before_moving(
    fake: FakeBackend, start: Any, end: Any, duration: float, match: str
) -> None:
    tip0, q0 = fake.tip_pose()[0], fake.joint_state()[1]
    with pytest.raises(LimitError, match=match):
        fake.execute_line(start, end, duration)
    np.testing.assert_array_equal(fake.tip_pose()[0], tip0)
    np.testing.assert_array_equal(fake.joint_state()[1], q0)


def test_start_inside_the_object_is_refused(fake: FakeBackend) -> None:
    pos, _ = fake.object_pose()
    with pytest.raises(LimitError, match=r"start .* is inside the object"):
        fake.check_line(pos, pos + np.array([0.1, 0.0, 0.0]), 8.0)


def test_joint_speed_limit() -> None:
    b = FakeBackend(speed=0.0, limits=Limits(max_joint_speed=0.05))
    b.connect()
    try:
        with pytest.raises(LimitError, match=r"velocity: joint j\d would move at .* rad/s"):
            b.check_line([0.2, -0.2, 0.1], [0.2, 0.2, 0.1], 8.0)
    finally:
        b.close()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "legs"}, "mode: 'legs' unknown"),
        ({"speed": -1.0}, "speed: must be >= 0"),
        ({"sample_hz": 0.0}, "sample_hz: must be > 0"),
        ({"tip_orientation": "up"}, "tip_orientation: 'up' unknown"),
        ({"limits": Limits(workspace_min=(0.0, 0.0, 1.0))}, "must be below workspace_max"),
        ({"limits": Limits(max_speed=-1.0)}, "max_speed: must be a positive number"),
    ],
)
def test_fake_backend_settings_are_checked(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        FakeBackend(**kwargs)


def test_fake_backend_unknown_object() -> None:
    b = FakeBackend(object_id="banana")
    with pytest.raises(ValidationError, match="object_id: unknown object 'banana'"):
        b.connect()


def test_backend_registry() -> None:
    assert backend_class("fake") is FakeBackend
    with pytest.raises(ValidationError, match="unknown backend 'nope'"):
        backend_class("nope")
    with pytest.raises(ValidationError, match=r"cannot import no_such_pkg\.mod"):
        backend_class("no_such_pkg.mod:Backend")
    with pytest.raises(ValidationError, match="is not an ArmBackend subclass"):
        backend_class("os.path:join")
    with pytest.raises(ValidationError, match=r"target must be 'package\.module:Class'"):
        register_backend("x", "nocolon")
    register_backend("sim", "pushpredict_ros.backends.fake:FakeBackend")
    b = make_backend("sim", speed=0.0, unrelated_setting=1)
    assert isinstance(b, FakeBackend) and b.speed == 0.0


def test_fake_line_is_followed_paced_and_stoppable() -> None:
    b = FakeBackend(speed=0.0, mode="finger", seed=1)
    b.connect()
    try:
        pos0, _quat0 = b.object_pose()
        start, end = np.array([0.25, 0.3, 0.05]), np.array([0.45, 0.3, 0.05])  # beside the object
        progress: list[float] = []
        tr = b.execute_line(start, end, 2.0, lambda p, s: progress.append(p), still=0.5)
        assert tr.completed and len(tr.samples) == 91  # 3 s at 30 Hz
        assert progress[0] == 0.0 and progress[-1] == 1.0 and np.all(np.diff(progress) > 0)
        want = start + np.clip((tr.stamps - tr.stamps[0] - 0.5) / 2.0, 0, 1)[:, None] * (
            end - start
        )
        assert np.abs(tr.tip_pos - want).max() < 5e-3
        np.testing.assert_allclose(
            tr.stamps - tr.stamps[0], np.arange(91) / 30.0, atol=1e-6
        )  # epoch-scale floats
        np.testing.assert_allclose(b.object_pose()[0], pos0, atol=1e-4)  # not touched
        assert b.now() >= tr.stamps[-1]
        b.speed = 4.0
        t = time.monotonic()
        tr2 = b.execute_line(start, end, 1.0, still=0.25)  # 1.5 s simulated at 4x: >= 0.375 s
        assert time.monotonic() - t >= 0.37 and tr2.stamps[0] >= tr.stamps[-1]
        b.speed = 1.0
        threading.Timer(0.2, b.stop).start()
        t = time.monotonic()
        tr3 = b.execute_line(start, end, 8.0)
        assert not tr3.completed and tr3.reason == "stopped" and time.monotonic() - t < 2.0
    finally:
        b.close()


# ---------------------------------------------------------------- arm driver + recorder
class StallingBackend(ArmBackend):
    """Reports one sample, then stalls until stopped (to trigger the watchdog)."""

    name = "stalling"

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    def joint_state(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        return ["j1"], np.zeros(1), np.zeros(1)

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.3, 0.0, 0.1]), Q0.copy()

    def _execute(self, start: Any, end: Any, duration: float, still: float, cb: Any) -> Trajectory:
        s = self.sample()
        if cb is not None:
            cb(0.0, s)
        deadline = time.monotonic() + 10
        while not self.stop_requested() and time.monotonic() < deadline:
            time.sleep(0.01)
        return Trajectory([s], completed=False, reason="stopped")


@pytest.fixture
def rig(
    rclpy_context: Context, tmp_path: Path
) -> Iterator[tuple[ArmDriver, Recorder, SuiteClient, Path]]:
    ds = tmp_path / "ds"
    driver = ArmDriver(
        backend=FakeBackend(speed=0.0, seed=4),
        context=rclpy_context,
        parameter_overrides=[Parameter("episode_wait", value=10.0)],
    )
    rec = Recorder(
        context=rclpy_context,
        parameter_overrides=[
            Parameter("dataset_dir", value=str(ds)),
            Parameter("kind", value="forward"),
        ],
    )
    ex, _ = _spin(rclpy_context, driver, rec)
    client = SuiteClient(context=rclpy_context, name="test_nodes_client")
    client.wait_for(services=("push", "reset", "stop"), timeout=20)
    try:
        yield driver, rec, client, ds
    finally:
        client.close()
        ex.shutdown(timeout_sec=2)
        driver.close()
        driver.destroy_node()
        rec.destroy_node()


def test_push_action_records_an_episode(rig: Any) -> None:
    _driver, _rec, client, ds = rig
    joints: list[JointState] = []
    client.node.create_subscription(JointState, C.JOINT_STATES, joints.append, C.STATE_QOS)
    oid, shape = client.object_shape()
    assert oid == "box"
    pos, _quat = client.reset_object()
    push = default_push(pos, shape)
    # idle publishing at state_rate (30 Hz): judged from the messages' own stamps, not from how
    # many arrive in a wall-clock second, which depends on the load of the machine running the test
    n_before = len(joints)
    deadline = time.monotonic() + 10.0
    while len(joints) - n_before < 16 and time.monotonic() < deadline:
        time.sleep(0.05)
    idle = joints[n_before:]
    assert len(idle) >= 16, f"only {len(idle)} joint states in 10 s"
    stamps = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for m in idle])
    gaps = np.diff(stamps)
    assert np.all(gaps > 0) and np.median(gaps) == pytest.approx(1 / 30.0, rel=0.35), gaps
    assert joints[-1].name == ["j1", "j2", "j3", "j4", "j5"] and len(joints[-1].position) == 5
    res = client.push(push.start, push.end, push.duration)
    assert res.success and res.episode_index == 0, res.message
    assert "recorded as episode 0" in res.message
    files = dataset_files(ds)
    assert [f.name for f in files] == ["episode_000000.mcap"]
    (ep,) = read_dataset(ds)
    assert ep.n_steps == 150 and ep.kind == "forward" and ep.object_id == "box"
    np.testing.assert_allclose(np.diff(ep.stamps), 1 / 15.0, atol=1e-9)
    np.testing.assert_allclose(ep.finger_pos[0], push.start, atol=2e-3)
    np.testing.assert_allclose(ep.object_pos[0], pos, atol=1e-6)
    assert np.linalg.norm(ep.object_pos[-1] - pos) > 0.02  # the push moved the box
    assert ep.params["push_start"] == pytest.approx(push.start.tolist())
    msg = next(m for m in client.episodes if m.episode_id == ep.params["push_id"])
    np.testing.assert_allclose(episode_from_msg(msg).object_pos, ep.object_pos, atol=1e-12)


def test_refused_and_stopped_pushes_move_nothing_and_record_nothing(rig: Any) -> None:
    driver, rec, client, ds = rig
    tip0 = driver.backend.tip_pose()[0]
    res = client.push([0.3, 0.0, 0.075], [0.3, 0.0, 0.9], 8.0)
    assert not res.success and res.message.startswith("refused: workspace: end")
    res = client.push([0.3, 0.0, 0.075], [0.5, 0.0, 0.075], 0.2)
    assert not res.success and "velocity: tip speed" in res.message
    res = client.push([0.3, 0.0, 0.075], [0.5, 0.0, 0.075], 8.0, frame_id="world")
    assert not res.success and "unknown frame 'world'" in res.message
    np.testing.assert_array_equal(driver.backend.tip_pose()[0], tip0)
    # stop during a real-time push
    assert not driver.set_parameters([Parameter("speed", value=-2.0)])[0].successful
    assert driver.set_parameters([Parameter("speed", value=1.0)])[0].successful
    pos, _ = client.reset_object()
    _, shape = client.object_shape()
    push = default_push(pos, shape)
    threading.Timer(0.5, client.stop).start()
    t = time.monotonic()
    res = client.push(push.start, push.end, push.duration)
    assert not res.success and res.message == "stopped: stopped" and time.monotonic() - t < 5
    time.sleep(0.3)
    assert rec.recorded == 0 and dataset_files(ds) == []
    assert "idle" in client.stop()


def test_watchdog_stops_a_silent_backend(rclpy_context: Context) -> None:
    driver = ArmDriver(
        backend=StallingBackend(),
        context=rclpy_context,
        parameter_overrides=[Parameter("watchdog_timeout", value=0.3)],
    )
    ex, _ = _spin(rclpy_context, driver)
    client = SuiteClient(context=rclpy_context, name="test_watchdog_client")
    try:
        t = time.monotonic()
        res = client.push([0.3, 0.0, 0.1], [0.4, 0.0, 0.1], 8.0)
        assert not res.success and "watchdog: no state from the backend" in res.message
        assert time.monotonic() - t < 3.0
    finally:
        client.close()
        ex.shutdown(timeout_sec=2)
        driver.destroy_node()


def test_arm_driver_rejects_bad_parameters(rclpy_context: Context) -> None:
    with pytest.raises(ValidationError, match=r"parameter state_rate: must be a number in \(0, 1000\], got 0.0"):
        ArmDriver(
            backend=StallingBackend(),
            context=rclpy_context,
            parameter_overrides=[Parameter("state_rate", value=0.0)],
        )


# ---------------------------------------------------------------- recorder parts
def test_cut_episode_resamples_exactly_and_checks_coverage() -> None:
    rng = np.random.default_rng(0)
    ts = np.sort(rng.uniform(0.0, 3.0, 200))
    ts[0], ts[-1] = 0.0, 3.0
    line = lambda t: np.column_stack([0.3 + 0.05 * t, 0.01 * t, np.full_like(t, 0.07)])  # noqa: E731
    rows = np.column_stack([line(ts), np.tile(Q0, (ts.size, 1))])
    ep = cut_episode(
        (ts, rows),
        (ts, rows),
        0.5,
        2.5,
        15.0,
        object_id="box",
        shape=BOX,
        kind="forward",
        params={},
        source="test",
    )
    grid = 0.5 + np.arange(31) / 15.0
    np.testing.assert_allclose(ep.stamps, grid - 0.5, atol=1e-12)
    np.testing.assert_allclose(ep.finger_pos, line(grid), atol=1e-12)
    assert ep.params["t_start"] == 0.5 and ep.params["rate_hz"] == 15.0
    assert not ep.has_exact
    shifted = rows + np.r_[0.002, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # exact poses 2 mm beside the observed
    with_exact = cut_episode(
        (ts, rows), (ts, rows), 0.5, 2.5, 15.0, object_id="box", shape=BOX, kind="forward", params={},
        source="test", exact=(ts[::3], shifted[::3]),
    )
    np.testing.assert_allclose(with_exact.object_pos_exact, line(grid) + np.array([0.002, 0.0, 0.0]), atol=1e-12)
    np.testing.assert_array_equal(with_exact.object_pos, ep.object_pos)
    with pytest.raises(ValidationError, match=r"exact object poses cover 0\.000\.\.0\.\d+, the push"):
        short = ts <= 1.0
        cut_episode(
            (ts, rows), (ts, rows), 0.5, 2.5, 15.0, object_id="box", shape=BOX, kind="forward", params={},
            source="test", exact=(ts[short], rows[short]),
        )
    with pytest.raises(
        ValidationError, match=r"object poses cover 0\.000\.\.0\.\d+, the push 0\.500\.\.2\.500 s"
    ):
        short = ts <= 1.0
        cut_episode(
            (ts, rows),
            (ts[short], rows[short]),
            0.5,
            2.5,
            15.0,
            object_id="box",
            shape=BOX,
            kind="forward",
            params={},
            source="test",
        )
    s = _Stream(maxlen=3)
    for t in (1.0, 1.0, 0.5, 2.0, 3.0, 4.0):
        s.add(t, np.zeros(7))
    assert list(s.stamps) == [2.0, 3.0, 4.0] and s.restarts == 0
    # a publisher restarted with an earlier clock (a fake arm whose simulated clock ran ahead):
    # its samples replace the old ones instead of being dropped as out of order
    for t in (3.5, 1.5, 1.6):
        s.add(t, np.ones(7))
    assert list(s.stamps) == [1.5, 1.6] and s.restarts == 1


def test_recorder_waits_for_poses_repaired_after_a_heartbeat(rclpy_context: Context, tmp_path: Path) -> None:
    """The last poses of a push arrive 3.5 s after its end event: still one episode.

    That is what a reliable sample lost at the end of a burst looks like to the recorder:
    Fast DDS repairs it after its next heartbeat (every 3 s by default) and delivers nothing
    newer before. With the old 2 s settle timeout such a push was refused (a CI flake).
    """
    import json

    from std_msgs.msg import String

    from pushpredict_ros.conversions import pose_stamped

    rec = Recorder(context=rclpy_context, parameter_overrides=[Parameter("dataset_dir", value=str(tmp_path))])
    src = Node("test_recorder_late_source", context=rclpy_context)
    got: list[PushEpisode] = []
    src.create_subscription(PushEpisode, C.EPISODES, got.append, C.EPISODE_QOS)
    fpub = src.create_publisher(type(pose_stamped([0, 0, 0], Q0, 0.0)), C.FINGER_POSE, C.STATE_QOS)
    opub = src.create_publisher(type(pose_stamped([0, 0, 0], Q0, 0.0)), C.OBJECT_POSE, C.STATE_QOS)
    epub = src.create_publisher(String, C.PUSH_EVENT, C.EVENT_QOS)
    ex, _ = _spin(rclpy_context, rec, src)
    try:
        deadline = time.monotonic() + 10.0
        while (fpub.get_subscription_count() < 1 or epub.get_subscription_count() < 1) and time.monotonic() < deadline:
            time.sleep(0.05)
        t0, t1 = 100.0, 102.0
        ts = t0 + np.arange(0, 61) / 30.0  # 30 Hz samples over [t0, t1]
        tail = ts > t1 - 0.14  # the last four of them are "repaired" late

        def send(stamps: np.ndarray) -> None:
            for t in stamps:
                fpub.publish(pose_stamped([0.3 + 0.01 * (t - t0), 0.0, 0.075], Q0, float(t)))
                opub.publish(pose_stamped([0.4 + 0.005 * (t - t0), 0.0, 0.075], Q0, float(t)))

        epub.publish(String(data=json.dumps({"event": "start", "push_id": "late", "t": t0, "object_id": "box"})))
        send(ts[~tail])
        time.sleep(0.3)
        epub.publish(String(data=json.dumps({"event": "end", "push_id": "late", "t": t1, "completed": True})))
        time.sleep(3.5)
        send(np.append(ts[tail], t1 + 1 / 30.0))  # the repaired tail, then an idle pose
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [m.episode_id for m in got] == ["late"]
        (ep,) = read_dataset(tmp_path)
        assert ep.n_steps == 30
        np.testing.assert_allclose(ep.finger_pos[-1, 0], 0.3 + 0.01 * (t1 - t0), atol=1e-9)
    finally:
        ex.shutdown(timeout_sec=2)
        rec.destroy_node()
        src.destroy_node()


def test_dataset_folder_and_errors(tmp_path: Path, rclpy_context: Context) -> None:
    write_episodes(tmp_path / "episode_000000.mcap", [_episode(dx=0.001)])
    write_episodes(tmp_path / "episode_000001.mcap", [_episode(dx=0.002)])
    eps = read_dataset(tmp_path)
    assert [round(float(e.object_pos[-1, 0] - e.object_pos[0, 0]), 4) for e in eps] == [
        0.019,
        0.038,
    ]
    assert len(read_dataset(tmp_path / "episode_000001.mcap")) == 1
    with pytest.raises(BagError, match="no such file or folder"):
        dataset_files(tmp_path / "missing")
    with pytest.raises(ValidationError, match="parameter kind: 'sideways' unknown"):
        Recorder(
            parameter_overrides=[
                Parameter("dataset_dir", value=str(tmp_path)),
                Parameter("kind", value="sideways"),
            ],
            context=rclpy_context,
        )


def test_episode_message_round_trip_and_errors() -> None:
    ep = _episode(a=1)
    back = episode_from_msg(episode_msg(ep, episode_id="x"))
    for name in ("stamps", "finger_pos", "finger_quat", "object_pos", "object_quat"):
        np.testing.assert_allclose(getattr(back, name), getattr(ep, name), atol=1e-9)
    assert back.params == {"a": 1} and back.shape == BOX
    msg = episode_msg(ep, episode_id="x")
    msg.frame_id = "camera"
    with pytest.raises(ValidationError, match=r"episode\.frame_id: 'camera', expected 'table'"):
        episode_from_msg(msg)
    msg = episode_msg(ep, episode_id="x")
    msg.params_json = "{bad"
    with pytest.raises(ValidationError, match=r"episode\.params_json: invalid JSON"):
        episode_from_msg(msg)
    msg = episode_msg(ep, episode_id="x")
    msg.object_poses = msg.object_poses[:-1]
    with pytest.raises(ValidationError, match="20 stamps but 20 finger and 19 object poses"):
        episode_from_msg(msg)


# ---------------------------------------------------------------- trainer and replay
def test_trainer_trains_at_start_on_new_episodes_and_on_request(
    rclpy_context: Context, tmp_path: Path
) -> None:
    ds, models = tmp_path / "ds", tmp_path / "models"
    ds.mkdir()
    for i in range(3):
        write_episodes(
            ds / f"episode_{i:06d}.mcap", [_episode(dx=0.001 * (i + 1), push_id=f"p{i}")]
        )
    trainer = Trainer(
        context=rclpy_context,
        parameter_overrides=[
            Parameter("dataset_dir", value=str(ds)),
            Parameter("model_dir", value=str(models)),
            Parameter("predictors", value=["static", "attached"]),
            Parameter("retrain_every", value=2),
            Parameter("min_episodes", value=2),
        ],
    )
    ex, _ = _spin(rclpy_context, trainer)
    client = SuiteClient(context=rclpy_context, name="test_trainer_client")
    try:
        deadline = time.monotonic() + 10
        while trainer.generations_written < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sorted(p.name for p in (models / "model_0000").iterdir()) == [
            "attached.npz",
            "static.npz",
        ]
        assert read_model(models / "model_0000" / "static.npz")[1]["training"]["episodes"] == 3
        pub = client.node.create_publisher(PushEpisode, C.EPISODES, C.EPISODE_QOS)
        time.sleep(0.5)
        pub.publish(episode_msg(_episode(dx=0.004), episode_id="p0"))  # already known: ignored
        pub.publish(episode_msg(_episode(dx=0.004), episode_id="new1"))
        pub.publish(episode_msg(_episode(dx=0.005), episode_id="new2"))
        deadline = time.monotonic() + 10
        while trainer.generations_written < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert read_model(models / "model_0001" / "attached.npz")[1]["training"]["episodes"] == 5
        res = client.retrain(wait=True, predictors=["static"])
        assert res.success and res.model_path.endswith("model_0002")
        assert [p.name for p in Path(res.model_path).iterdir()] == ["static.npz"]
        res = client.retrain(wait=True, predictors=["KDEF-GA"])
        assert not res.success and "not configured" in res.message
        assert client._call(
            client.retrain_client, Retrain.Request(wait=False), 10, "retrain"
        ).success
    finally:
        client.close()
        ex.shutdown(timeout_sec=2)
        trainer.destroy_node()


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"predictors": ["nope"]}, r"parameter predictors: unknown \['nope'\]"),
        ({"settings": "{bad"}, "parameter settings: invalid JSON"),
        (
            {"predictors": ["attached"], "settings": '{"attached": {"colour": 1}}'},
            r"unknown setting\(s\) \['colour'\]",
        ),
        ({"retrain_every": 0}, r"parameter retrain_every: must be a whole number in \[1, "),
    ],
)
def test_trainer_rejects_bad_parameters(
    rclpy_context: Context, tmp_path: Path, params: dict[str, Any], match: str
) -> None:
    overrides = [
        Parameter("model_dir", value=str(tmp_path)),
        Parameter("dataset_dir", value=str(tmp_path)),
    ]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    with pytest.raises(ValidationError, match=match):
        Trainer(context=rclpy_context, parameter_overrides=overrides)


def test_parse_settings_errors() -> None:
    with pytest.raises(ValidationError, match=r"predictor\(s\) \['X'\] not in predictors"):
        parse_settings('{"X": {}}', ["static"])
    with pytest.raises(ValidationError, match="expected a JSON object"):
        parse_settings("[1]", ["static"])


def test_replay_publishes_poses_and_episodes(rclpy_context: Context, tmp_path: Path) -> None:
    for i in range(2):
        write_episodes(tmp_path / f"episode_{i:06d}.mcap", [_episode(t0=10.0 * i, push_id=f"r{i}")])
    node = Node("test_replay", context=rclpy_context)
    sub = Node("test_replay_sub", context=rclpy_context)
    got: dict[str, list[Any]] = {"ep": [], "finger": []}
    from geometry_msgs.msg import PoseStamped

    sub.create_subscription(PushEpisode, C.EPISODES, got["ep"].append, C.EPISODE_QOS)
    sub.create_subscription(PoseStamped, C.FINGER_POSE, got["finger"].append, C.STATE_QOS)
    ex, _ = _spin(rclpy_context, node, sub)
    try:
        stats = replay(tmp_path, node, rate=0.0)
        assert (stats.files, stats.episodes) == (2, 2)
        deadline = time.monotonic() + 10
        while (len(got["ep"]) < 2 or len(got["finger"]) < 40) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [m.episode_id for m in got["ep"]] == ["r0", "r1"] and len(got["finger"]) == 40
        np.testing.assert_allclose(
            episode_from_msg(got["ep"][1]).object_pos, _episode().object_pos, atol=1e-12
        )
        with pytest.raises(ValidationError, match="--rate: must be >= 0"):
            replay(tmp_path, node, rate=-1.0)
    finally:
        ex.shutdown(timeout_sec=2)
        node.destroy_node()
        sub.destroy_node()


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (
            ["call", "predict", "--start", "0.3", "0", "0.07"],
            "--start and --end: give both or neither",
        ),
        (["call", "predict", "--horizon", "-2"], "--horizon: must be >= 0"),
        (
            ["call", "push", "--start", "0.3", "0", "0.07", "--end", "0.5", "0", "nan"],
            "--end: expected 3 finite",
        ),
        (["call", "push", "--duration", "0"], "--duration: must be > 0"),
        (["replay", "/no/such/bag.mcap"], "no such file or folder"),
        (["replay", "/tmp", "--rate", "-1"], "--rate: must be >= 0"),
    ],
)
def test_cli_errors(argv: list[str], match: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err


def test_cli_launch_dry_run(capsys: pytest.CaptureFixture[str]) -> None:
    cfg = Path(C.__file__).resolve().parent / "config" / "fake_rig.yaml"
    assert cli_main(["launch", str(cfg), "--dry-run", "--domain-id", "7"]) == 0
    out = capsys.readouterr().out
    for node in ("arm_driver", "recorder", "trainer", "predictor"):
        assert f"-m pushpredict_ros.{node}" in out
    assert "ROS_DOMAIN_ID=7 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in out


def test_fake_camera_frames_and_camera_info(rclpy_context: Context) -> None:
    from sensor_msgs.msg import CameraInfo, Image

    backend = FakeBackend(speed=0.0, mode="finger", camera_hz=2.0)
    driver = ArmDriver(
        backend=backend,
        context=rclpy_context,
        parameter_overrides=[Parameter("episode_wait", value=0.0)],
    )
    ex, _ = _spin(rclpy_context, driver)
    client = SuiteClient(context=rclpy_context, name="test_camera_client")
    images: list[Image] = []
    infos: list[CameraInfo] = []
    client.node.create_subscription(Image, C.CAMERA_IMAGE, images.append, C.SENSOR_QOS)
    client.node.create_subscription(CameraInfo, C.CAMERA_INFO, infos.append, C.SENSOR_QOS)
    try:
        client.wait_for(services=("push",), timeout=20)
        time.sleep(0.5)
        res = client.push(
            [0.25, 0.3, 0.05], [0.45, 0.3, 0.05], 1.0
        )  # beside the object, 3 s in all
        assert res.success and res.episode_index == -1  # no recorder running
        deadline = time.monotonic() + 5
        while len(infos) < 7 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(images) == 7 and len(infos) == 7  # t = 0, 0.5, ..., 3 s
        img = images[0]
        assert (img.width, img.height, img.encoding, img.step) == (640, 480, "rgb8", 1920)
        assert len(img.data) == 640 * 480 * 3 and img.header.frame_id == "camera"
        intr = backend.camera_intrinsics()
        assert intr is not None
        k = np.asarray(intr[0]).reshape(-1)
        np.testing.assert_allclose(infos[0].k, k)
        assert infos[0].header.stamp == img.header.stamp
    finally:
        client.close()
        ex.shutdown(timeout_sec=2)
        driver.close()
        driver.destroy_node()
