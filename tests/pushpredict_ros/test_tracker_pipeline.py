"""Rendered camera frames -> pose_tracker -> recorder -> episode, on the fake rig.

Launches ``pushpredict_ros/config/fake_rig_tracked.yaml`` (folders moved to a temporary
directory) through the launcher, in separate processes, executes two pushes through the
ExecutePush action and checks that the recorded episodes' object poses are the tracker's:
not bit-identical to the simulator's true pose (published by the arm driver on
``/pushpredict/object_pose_truth`` and recorded here independently), yet within ~1 cm of it
(median well under that), and that KDEF-GA can be trained on them and rolled out.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import yaml
from geometry_msgs.msg import PoseStamped
from launched_suite import LaunchedSuite
from rclpy.context import Context
from scipy.spatial.transform import Rotation

from pushpredict_core.episode import interpolate_poses
from pushpredict_core.predictors.base import make_predictor
from pushpredict_data.dataset import read_dataset
from pushpredict_ros import common as C
from pushpredict_ros.clients import SuiteClient
from pushpredict_ros.conversions import pose_arrays, stamp_to_sec

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "pushpredict_ros" / "config" / "fake_rig_tracked.yaml"
TRUTH_TOPIC = "/pushpredict/object_pose_truth"
PUSHES = 2


def _node(cfg: dict[str, Any], name: str) -> dict[str, Any]:
    return next(n for n in cfg["nodes"] if n["name"] == name)


class TrackedSuite(LaunchedSuite):
    """The tracked-rig launch config, started by the launcher in a subprocess."""

    def __init__(self, root: Path, domain: int) -> None:
        cfg = yaml.safe_load(CONFIG.read_text())
        self.config = cfg
        self.dataset = root / "dataset"
        models = root / "models"
        _node(cfg, "recorder")["parameters"]["dataset_dir"] = str(self.dataset)
        trainer = _node(cfg, "trainer").setdefault("parameters", {})
        trainer.update(dataset_dir=str(self.dataset), model_dir=str(models), load_existing=False)
        _node(cfg, "predictor").setdefault("parameters", {})["model_dir"] = str(models)
        arm = _node(cfg, "arm_driver")["parameters"]
        arm["seed"] = 4
        arm["world"] = str(REPO / arm["world"])
        path = root / "suite.yaml"
        path.write_text(yaml.safe_dump(cfg))
        super().__init__(path, domain)


class TruthRecorder:
    """Stamps and poses of the simulator's true object pose topic."""

    def __init__(self, client: SuiteClient) -> None:
        self.stamps: list[float] = []
        self.rows: list[np.ndarray] = []
        self._lock = threading.Lock()
        client.node.create_subscription(PoseStamped, TRUTH_TOPIC, self._on_pose, C.STATE_QOS)

    def _on_pose(self, msg: PoseStamped) -> None:
        p, q = pose_arrays(msg.pose)
        t = stamp_to_sec(msg.header.stamp)
        with self._lock:
            if not self.stamps or t > self.stamps[-1]:
                self.stamps.append(t)
                self.rows.append(np.concatenate([p, q]))

    def at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True object pose (position (M, 3), quaternion (M, 4)) interpolated at ``times``."""
        with self._lock:
            ts, rows = np.array(self.stamps), np.array(self.rows)
        assert ts[0] <= times[0] and times[-1] <= ts[-1]
        return interpolate_poses(ts, rows[:, :3], rows[:, 3:], times)


@pytest.fixture(scope="module")
def tracked(
    tmp_path_factory: pytest.TempPathFactory, ros_domain_id: int
) -> Iterator[tuple[TrackedSuite, SuiteClient, TruthRecorder]]:
    s = TrackedSuite(tmp_path_factory.mktemp("tracked"), ros_domain_id)
    context = Context()
    rclpy.init(context=context)
    client = SuiteClient(context=context, name="test_tracker_pipeline_client")
    truth = TruthRecorder(client)
    try:
        client.wait_for(services=("push", "reset"), timeout=60.0)
        yield s, client, truth
    finally:
        client.close()
        context.try_shutdown()
        code = s.stop()
        assert code == 0, "\n".join(s.lines[-30:])


def test_config_extrinsics_are_the_rig_camera() -> None:
    from rig_sim.camera import Camera
    from rig_sim.world import load_world

    cfg = yaml.safe_load(CONFIG.read_text())
    world = load_world(REPO / _node(cfg, "arm_driver")["parameters"]["world"])
    p, q = Camera(world.camera).pose()
    np.testing.assert_allclose(_node(cfg, "pose_tracker")["parameters"]["camera_in_table"],
                               [*p, *q], atol=1e-6)
    arm = _node(cfg, "arm_driver")["parameters"]
    assert arm["object_pose_topic"] != C.OBJECT_POSE and arm["camera_rate"] > 0
    assert _node(cfg, "pose_tracker")["parameters"]["pose_topic"] == C.OBJECT_POSE
    assert _node(cfg, "recorder")["parameters"]["object_pose_topic"] == C.OBJECT_POSE
    # the simulator's pose is kept as the episodes' exact poses
    assert _node(cfg, "recorder")["parameters"]["object_pose_exact_topic"] == arm["object_pose_topic"]


def test_tracked_episodes_recorded_and_trainable(
    tracked: tuple[TrackedSuite, SuiteClient, TruthRecorder],
) -> None:
    from rig_sim.protocol import sample_push
    from rig_sim.world import load_world

    s, client, truth = tracked
    world = load_world()
    _, shape = client.object_shape(timeout=30.0)
    rng = np.random.default_rng(7)
    results = []
    # Push 0 warms the pipeline up: the arm driver publishes the first camera frame before the
    # first CameraInfo, so the tracker loses that frame and the recorder may refuse the push
    # (object poses not covering its start); it is recorded or not, never wrong.
    for _ in range(PUSHES + 1):
        pos, quat = client.reset_object()
        # The reset teleports the object without rendering a frame. Wait longer than the
        # tracker's max_coast (0.5 s on the rig clock) so that its track of the old pose is
        # dropped and the push's first frame starts a new one (else the gate rejects it and the
        # coasted old pose is reported for the first frames).
        time.sleep(1.0)
        p = sample_push(shape, pos, quat, "forward", world.protocol, world.finger.radius,
                        np.zeros(2), rng)
        res = client.push(p.start, p.end, 8.0)
        assert res.success, res.message + "\n" + "\n".join(s.lines[-30:])
        results.append(res.episode_index)
    first = results[1]
    assert results[0] in (-1, 0) and first == results[0] + 1, "\n".join(s.lines[-40:])
    assert results[1:] == list(range(first, first + PUSHES)), "\n".join(s.lines[-40:])
    episodes = read_dataset(s.dataset)
    assert [e.params["episode_index"] for e in episodes] == list(range(first + PUSHES))
    pos_err, rot_err = [], []
    for ep in episodes:
        assert ep.n_steps == 150 and ep.source == "ros_tracker"
        tp, tq = truth.at(ep.params["t_start"] + ep.stamps)
        # the recorder kept the same true pose (recorded independently here) as exact poses
        assert ep.ground_truth == "exact"
        np.testing.assert_allclose(ep.object_pos_exact, tp, atol=1e-6)
        np.testing.assert_allclose(np.abs(np.sum(ep.object_quat_exact * tq, axis=1)), 1.0, atol=1e-6)
        d = np.linalg.norm(ep.object_pos - tp, axis=1)
        r = np.degrees((Rotation.from_quat(ep.object_quat).inv() * Rotation.from_quat(tq)).magnitude())
        pos_err.append(d)
        rot_err.append(r)
        # the object was pushed, and the tracked poses follow it
        moved = np.linalg.norm(tp[-1] - tp[0])
        assert moved > 0.02
        assert np.linalg.norm(ep.object_pos[-1] - ep.object_pos[0]) == pytest.approx(moved, abs=0.01)
    d_all, r_all = np.concatenate(pos_err), np.concatenate(rot_err)
    print(f"tracked vs true object pose over {d_all.size} recorded steps: position median "
          f"{1e3 * np.median(d_all):.2f} mm, p95 {1e3 * np.percentile(d_all, 95):.2f} mm, max "
          f"{1e3 * d_all.max():.2f} mm; rotation median {np.median(r_all):.3f} deg, p95 "
          f"{np.percentile(r_all, 95):.3f} deg")
    assert np.median(d_all) > 1e-5  # not the ground truth itself
    assert np.median(d_all) < 0.005 and np.percentile(d_all, 95) < 0.01
    assert np.median(r_all) < 2.0
    # a learner trains on the tracked episodes; rolled out on them it beats the static baseline
    def mean_error(model: Any) -> float:
        errs = []
        for ep in episodes:
            pred_p, _q, conf = model.rollout(
                ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0], rng=0
            )
            assert pred_p.shape == (1, *ep.object_pos.shape) and np.all(np.isfinite(pred_p))
            assert conf.shape == (1, ep.object_pos.shape[0])
            errs.append(np.linalg.norm(pred_p[0] - ep.object_pos, axis=1).mean())
        return float(np.mean(errs))

    kdef = mean_error(make_predictor("KDEF-GA", param="quat", generations=4).fit(episodes))
    static = mean_error(make_predictor("static").fit(episodes))
    print(f"mean rollout position error on the tracked episodes: KDEF-GA {1e3 * kdef:.1f} mm, "
          f"static {1e3 * static:.1f} mm")
    assert kdef < static
