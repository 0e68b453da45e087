"""The node suite in separate processes on the fake rig, started by the launcher.

One suite (module fixture) serves both tests, in order: (1) pushes through the action with a
prediction before each, recorded to a dataset folder, retrained every 4 episodes; on the pushes
recorded after the first model was trained, the last model (which learnt them) predicts better
than the first (which had not seen them): the recorded episodes reach the models. (2) The predictor is killed
during a push: the launcher restarts it, it answers again with the latest model, and no episode
is lost.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import yaml
from launched_suite import LaunchedSuite
from rclpy.context import Context

from pushpredict_core.metrics import push_errors, step_errors
from pushpredict_core.modelfile import episodes_digest, read_model
from pushpredict_core.push import STILL_S, StraightPush
from pushpredict_data.dataset import read_dataset
from pushpredict_ros.clients import SuiteClient
from pushpredict_ros.conversions import episode_from_msg
from pushpredict_ros.ros_env import ros_environment

REPO = Path(__file__).resolve().parents[2]
TRAIN_PUSHES = 12
RETRAIN_EVERY = 4


class Suite(LaunchedSuite):
    def __init__(self, root: Path, domain: int) -> None:
        self.root = root
        self.dataset = root / "dataset"
        self.models = root / "models"
        cfg = {
            "sigint_timeout": 5.0,
            "nodes": [
                {
                    "name": "arm_driver",
                    "module": "pushpredict_ros.arm_driver",
                    "parameters": {"backend": "fake", "speed": 0.0, "seed": 3},
                },
                {
                    "name": "recorder",
                    "module": "pushpredict_ros.recorder",
                    "parameters": {"dataset_dir": str(self.dataset)},
                },
                {
                    "name": "trainer",
                    "module": "pushpredict_ros.trainer",
                    "parameters": {
                        "dataset_dir": str(self.dataset),
                        "model_dir": str(self.models),
                        "retrain_every": RETRAIN_EVERY,
                        "min_episodes": RETRAIN_EVERY,
                        "predictors": ["KDEF-G"],
                        "load_existing": False,
                    },
                },
                {
                    "name": "predictor",
                    "module": "pushpredict_ros.predictor",
                    "parameters": {"model_dir": str(self.models)},
                    "respawn_delay": 0.5,
                },
            ],
        }
        path = root / "suite.yaml"
        path.write_text(yaml.safe_dump(cfg))
        super().__init__(path, domain)


@pytest.fixture(scope="module")
def suite(
    tmp_path_factory: pytest.TempPathFactory, ros_domain_id: int
) -> Iterator[tuple[Suite, SuiteClient]]:
    s = Suite(tmp_path_factory.mktemp("suite"), ros_domain_id)
    context = Context()
    rclpy.init(context=context)
    client = SuiteClient(context=context, name="test_integration_client")
    try:
        client.wait_for(services=("predict", "push", "reset", "list", "load"), timeout=60.0)
        yield s, client
    finally:
        client.close()
        context.try_shutdown()
        code = s.stop()
        assert code == 0, "\n".join(s.lines[-30:])


def _sample_push(
    client: SuiteClient, rng: np.random.Generator
) -> tuple[StraightPush, tuple[Any, Any]]:
    from rig_sim.protocol import sample_push
    from rig_sim.world import load_world

    world = load_world()
    _, shape = client.object_shape()
    pos, quat = client.reset_object()
    p = sample_push(
        shape, pos, quat, "forward", world.protocol, world.finger.radius, np.zeros(2), rng
    )
    return StraightPush(p.start, p.end, 8.0, STILL_S), (pos, quat)


def _episode(client: SuiteClient, index: int) -> Any:
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        for msg in list(client.episodes):
            if json.loads(msg.params_json).get("episode_index") == index:
                return episode_from_msg(msg)
        time.sleep(0.02)
    raise AssertionError(f"episode {index} not published")


def _wait_active(client: SuiteClient, n_models: int, timeout: float = 60.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if len(client.model_updates) >= n_models:
            want = Path(client.model_updates[-1]["path"]).name
            if client.list_models().active == want:
                return want
        time.sleep(0.05)
    raise AssertionError(f"model {n_models} not active within {timeout} s")


def _require_model(s: Suite, client: SuiteClient) -> None:
    """Make sure the trainer has produced a model: the tests of this module share one suite and
    the first one trains it; a test selected on its own (``-k``) pushes until a model is active."""
    if s.models.is_dir() and any(p.name.startswith("model_") for p in s.models.iterdir()):
        return
    rng = np.random.default_rng(99)
    n = len(read_dataset(s.dataset))
    for _ in range(RETRAIN_EVERY - n % RETRAIN_EVERY):
        push, _initial = _sample_push(client, rng)
        res = client.push(push.start, push.end, push.duration)
        assert res.success, res.message
    _wait_active(client, 1)


def _error(client: SuiteClient, ep: Any, model: str, points: np.ndarray) -> float:
    push = StraightPush(
        np.array(ep.params["push_start"]), np.array(ep.params["push_end"]), 8.0, STILL_S
    )
    resp = client.predict(
        push=push, initial_pose=(ep.object_pos[0], ep.object_quat[0]), model_name=model
    )
    assert resp.success, resp.message
    pred = np.array(
        [
            [p.pose.position.x, p.pose.position.y, p.pose.position.z]
            for p in resp.predicted_path.poses
        ]
    )
    quat = np.array(
        [
            [p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w]
            for p in resp.predicted_path.poses
        ]
    )
    e, r = step_errors(ep.object_pos, ep.object_quat, pred, quat, points)
    return push_errors(e, r).e_av


def test_pushes_recorded_and_error_falls_with_training(suite: tuple[Suite, SuiteClient]) -> None:
    s, client = suite
    rng = np.random.default_rng(11)
    before = client.predict(push=_sample_push(client, rng)[0])
    assert before.success and "baseline 'attached'" in before.message
    episodes = []
    for i in range(TRAIN_PUSHES):
        push, initial = _sample_push(client, rng)
        resp = client.predict(push=push, initial_pose=initial)
        assert resp.success, resp.message
        assert len(resp.predicted_path.poses) == 151 and len(resp.confidence) == 151
        res = client.push(push.start, push.end, push.duration)
        assert res.success, res.message
        assert res.episode_index == i
        episodes.append(_episode(client, i))
        if (i + 1) % RETRAIN_EVERY == 0:
            _wait_active(client, (i + 1) // RETRAIN_EVERY)
    # the dataset folder holds every episode, as published (bag round trip)
    stored = read_dataset(s.dataset)
    assert len(stored) == TRAIN_PUSHES
    for a, b in zip(stored, episodes, strict=True):
        np.testing.assert_allclose(a.object_pos, b.object_pos, atol=1e-12)
        np.testing.assert_allclose(a.finger_pos, b.finger_pos, atol=1e-12)
        assert a.n_steps == 150
    gens = sorted(p.name for p in s.models.iterdir() if p.name.startswith("model_"))
    assert gens == [f"model_{k:04d}" for k in range(TRAIN_PUSHES // RETRAIN_EVERY)]
    # each generation was trained on exactly the episodes recorded before it (digest of the poses)
    for k, g in enumerate(gens):
        meta = read_model(s.models / g / "KDEF-G.npz")[1]
        assert meta["training"] == episodes_digest(stored[: RETRAIN_EVERY * (k + 1)]), g
    # pushes 4..11: unseen by the first model (trained on 0..3), learnt by the last (0..11)
    _, shape = client.object_shape()
    points = shape.sample_points(200, rng=0)
    later = episodes[RETRAIN_EVERY:]
    assert client.load_model(gens[0]).success
    first = float(np.mean([_error(client, ep, "", points) for ep in later]))
    assert client.load_model(gens[-1]).success
    last = float(np.mean([_error(client, ep, "", points) for ep in later]))
    print(
        f"E_av on pushes {RETRAIN_EVERY}..{TRAIN_PUSHES - 1}: {gens[0]} {1e3 * first:.1f} mm, "
        f"{gens[-1]} {1e3 * last:.1f} mm"
    )
    # More data helps on these pushes (measured: 45.7 -> 40.5 mm with this rig); the exact
    # amount depends on the simulated physics, so only the direction is asserted here.
    assert last < first


def test_predictor_killed_mid_run_is_restarted_and_no_episode_lost(
    suite: tuple[Suite, SuiteClient],
) -> None:
    s, client = suite
    _require_model(s, client)
    rng = np.random.default_rng(5)
    n_before = len(read_dataset(s.dataset))
    old_pid = s.pid("predictor")
    push, _initial = _sample_push(client, rng)
    result: dict[str, Any] = {}
    t = threading.Thread(
        target=lambda: result.update(res=client.push(push.start, push.end, push.duration))
    )
    t.start()
    time.sleep(0.3)
    os.kill(old_pid, signal.SIGKILL)
    t.join(timeout=60)
    assert result["res"].success and result["res"].episode_index == n_before
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and s.pid("predictor") == old_pid:
        time.sleep(0.1)
    assert s.pid("predictor") != old_pid
    assert any("predictor exited with code -9; restart 1/" in line for line in s.lines)
    client.wait_for(services=("predict",), timeout=30)
    push2, initial2 = _sample_push(client, rng)
    resp = client.predict(push=push2, initial_pose=initial2, timeout=30, attempts=6)
    assert resp.success and resp.message.startswith("model model_"), resp.message
    res2 = client.push(push2.start, push2.end, push2.duration)
    assert res2.success and res2.episode_index == n_before + 1
    stored = read_dataset(s.dataset)
    assert len(stored) == n_before + 2
    assert [e.params["episode_index"] for e in stored] == list(range(n_before + 2))


def _file_digests(folder: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_trainer_killed_while_training_is_restarted_and_no_model_lost(
    suite: tuple[Suite, SuiteClient],
) -> None:
    """Fault drill (issue 18): kill -9 of the trainer while it trains; every finished generation
    stays byte for byte, no partial one is left (each is written under a hidden name and
    renamed), and the restarted trainer trains the next generation, which the predictor serves."""
    s, client = suite
    _require_model(s, client)
    gens = sorted(p.name for p in s.models.iterdir() if p.name.startswith("model_"))
    before = _file_digests(s.models)
    updates = len(client.model_updates)
    old_pid = s.pid("trainer")
    res = client.retrain(wait=False)
    assert res.success and res.message == "training started", res.message
    os.kill(old_pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while s.pid("trainer") == old_pid:
        assert time.monotonic() < deadline, "trainer not restarted"
        time.sleep(0.1)
    assert any("trainer exited with code -9; restart 1/" in line for line in s.lines)
    # The new trainer gets the episodes again from the recorder (transient local) and trains
    # the next generation (the old one may have finished one before it died: also complete).
    active = _wait_active(client, updates + 1)
    assert active > gens[-1]
    after = sorted(p.name for p in s.models.iterdir())
    assert not [n for n in after if n.startswith(".")], after
    new = [n for n in after if n > gens[-1]]
    assert active in new, (active, new)
    for name in new:
        meta = read_model(s.models / name / "KDEF-G.npz")[1]
        assert meta["name"] == "KDEF-G", name
    digests = _file_digests(s.models)
    assert {k: v for k, v in digests.items() if k.split("/")[0] in gens} == before


def test_command_line_clients(suite: tuple[Suite, SuiteClient], ros_domain_id: int) -> None:
    s, client = suite
    _require_model(s, client)
    n_before = len(read_dataset(s.dataset))
    env = ros_environment(ros_domain_id)
    env["PYTHONPATH"] = str(REPO)
    base = [sys.executable, "-m", "pushpredict.cli", "call"]
    out = subprocess.run(
        [*base, "predict", "--json"], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    pred = json.loads(out.stdout)
    assert pred["success"] and pred["message"].startswith("model model_")
    assert len(pred["poses"]) == 151 and len(pred["confidence"]) == 151
    assert set(pred["poses"][0]) == {"t", "position", "orientation"}
    assert pred["push"]["duration"] == 8.0
    out = subprocess.run(
        [*base, "predict-many", "--pushes", "3", "--samples", "2", "--goal", "0.6", "0", "0.07", "--json"],
        env=env, capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    many = json.loads(out.stdout)
    assert many["success"] and many["message"].startswith("model model_"), many["message"]
    assert len(many["candidates"]) == len(many["pushes"]) == 3 and many["steps"] == 150
    assert len(many["position_std"]) == 3 and len(many["position_std"][0]) == 151
    errs = [c["goal_error"] for c in many["candidates"]]
    assert many["best"] == errs.index(min(errs))
    out = subprocess.run(
        [*base, "push", "--reset", "--json"], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["success"] and res["episode_index"] == n_before
    out = subprocess.run(
        [*base, "push", "--start", "0.3", "0", "0.07", "--end", "0.3", "0", "0.9"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1 and "refused: workspace: end" in out.stdout


def test_recorder_killed_mid_push_is_restarted_and_earlier_episodes_intact(
    suite: tuple[Suite, SuiteClient],
) -> None:
    """Fault drill (issue 18): kill -9 of the recorder once a push has started; the push in
    progress is not recorded, every finished episode stays intact, the next push is recorded."""
    from std_msgs.msg import String

    from pushpredict_ros import common as C

    s, client = suite
    rng = np.random.default_rng(11)
    before = read_dataset(s.dataset)
    old_pid = s.pid("recorder")
    started = threading.Event()
    client.node.create_subscription(
        String, C.PUSH_EVENT, lambda m: json.loads(m.data)["event"] == "start" and started.set(),
        C.EVENT_QOS,
    )
    time.sleep(0.5)
    push, _initial = _sample_push(client, rng)
    result: dict[str, Any] = {}
    t = threading.Thread(
        target=lambda: result.update(res=client.push(push.start, push.end, push.duration))
    )
    t.start()
    assert started.wait(30), "no push start event"
    os.kill(old_pid, signal.SIGKILL)
    t.join(timeout=60)
    assert result["res"].success and result["res"].episode_index == -1, result["res"].message
    deadline = time.monotonic() + 30
    while s.pid("recorder") == old_pid or not any(
        "next episode" in line for line in s.lines[-40:] if "[recorder]" in line
    ):
        assert time.monotonic() < deadline, "recorder not restarted"
        time.sleep(0.1)
    assert any("recorder exited with code -9; restart 1/" in line for line in s.lines)
    res2 = None
    for _ in range(3):  # the new recorder may not have matched the arm driver yet
        push2, _ = _sample_push(client, rng)
        res2 = client.push(push2.start, push2.end, push2.duration)
        if res2.episode_index >= 0:
            break
    assert res2 is not None and res2.success and res2.episode_index == len(before), res2
    stored = read_dataset(s.dataset)
    assert len(stored) == len(before) + 1
    assert episodes_digest(stored[: len(before)]) == episodes_digest(before)
    assert not [p.name for p in s.dataset.iterdir() if p.name.startswith(".")]


def test_arm_driver_killed_mid_push_is_restarted_and_no_episode_lost(
    suite: tuple[Suite, SuiteClient],
) -> None:
    """Fault drill (issue 18): kill -9 of the arm driver once a push has started; the caller gets
    an error instead of a result, the half push is not recorded, every finished episode stays
    intact, and the restarted driver executes the next push, which is recorded."""
    from std_msgs.msg import String

    from pushpredict_ros import common as C
    from pushpredict_ros.clients import CallError

    s, client = suite
    rng = np.random.default_rng(23)
    before = read_dataset(s.dataset)
    old_pid = s.pid("arm_driver")
    started = threading.Event()
    killed: list[str] = []

    def on_event(msg: String) -> None:
        ev = json.loads(msg.data)
        if ev["event"] == "start" and not started.is_set():
            killed.append(str(ev["push_id"]))
            started.set()

    client.node.create_subscription(String, C.PUSH_EVENT, on_event, C.EVENT_QOS)
    time.sleep(0.5)
    push, _initial = _sample_push(client, rng)
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            result["res"] = client.push(push.start, push.end, push.duration, timeout=5.0)
        except CallError as exc:
            result["error"] = str(exc)

    t = threading.Thread(target=run)
    t.start()
    assert started.wait(30), "no push start event"
    os.kill(old_pid, signal.SIGKILL)
    t.join(timeout=60)
    assert "push" in result.get("error", ""), result
    deadline = time.monotonic() + 30
    while s.pid("arm_driver") == old_pid:
        assert time.monotonic() < deadline, "arm driver not restarted"
        time.sleep(0.1)
    assert any("arm_driver exited with code -9; restart 1/" in line for line in s.lines)
    client.wait_for(services=("push", "reset"), timeout=60)
    for attempt in range(6):  # a request can be lost while the new driver's endpoints match
        try:
            client.reset_object(timeout=10.0)
            break
        except CallError:
            assert attempt < 5, "the restarted arm driver never answered reset_object"
    res2, attempts = None, 0
    while attempts < 3:  # the new driver may not have matched the recorder yet
        attempts += 1
        push2, _ = _sample_push(client, rng)
        try:
            res2 = client.push(push2.start, push2.end, push2.duration, timeout=60.0)
        except CallError:
            continue
        if res2.episode_index >= 0:
            break
    assert res2 is not None and res2.success and res2.episode_index >= len(before), res2
    stored = read_dataset(s.dataset)
    # the pushes after the restart are recorded (an early one perhaps before the new driver saw
    # its index), the killed one is not, and the finished episodes are unchanged
    assert res2.episode_index == len(stored) - 1 and 1 <= len(stored) - len(before) <= attempts
    assert killed and killed[0] not in {str(e.params.get("push_id")) for e in stored}
    assert episodes_digest(stored[: len(before)]) == episodes_digest(before)
    assert not [p.name for p in s.dataset.iterdir() if p.name.startswith(".")]
