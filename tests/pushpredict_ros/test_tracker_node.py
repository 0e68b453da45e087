"""The pose tracker node in-process: rig-rendered frames in, poses and track states out."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from pushpredict_ros.tracker_node import TrackerConfig, parse_extrinsics


@pytest.fixture(scope="module")
def rig():
    """Rendered box frames (320x240), their true poses, the camera's K and pose."""
    from pushpredict_ros.tracking.evaluate import render_frames, rig_world
    from rig_sim.camera import Camera

    world = rig_world(320, 240, 15.0)
    cam = Camera(world.camera)
    k, w, h = cam.intrinsics()
    cp, cq = cam.pose()
    poses = []
    for i in range(8):
        pos = np.array([0.34 + 0.004 * i, 0.01, 0.075])
        poses.append((pos, Rotation.from_euler("z", 0.3 + 0.02 * i).as_quat(), False))
    frames = render_frames("box", poses, world=world)
    return {"frames": frames, "poses": poses, "K": k, "size": (w, h), "camera": (cp, cq)}


def _image_msg(img, t, encoding="rgb8"):
    from sensor_msgs.msg import Image

    from pushpredict_ros.conversions import sec_to_stamp

    msg = Image()
    msg.header.stamp = sec_to_stamp(t)
    msg.header.frame_id = "camera"
    msg.height, msg.width = int(img.shape[0]), int(img.shape[1])
    msg.encoding = encoding
    msg.step = int(img.strides[0])
    msg.data = np.ascontiguousarray(img).tobytes()
    return msg


def _info_msg(k, size):
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    msg.width, msg.height = size
    msg.k = [float(x) for x in np.asarray(k).ravel()]
    msg.d = [0.0] * 5
    return msg


class Harness:
    """Tracker node + a test node (publisher of images/info, subscriber of poses/states), spun
    by a multi-threaded executor in a background thread."""

    def __init__(self, context, rig, **params):
        from geometry_msgs.msg import PoseStamped
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.node import Node
        from rclpy.parameter import Parameter
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String

        from pushpredict_ros import common as C
        from pushpredict_ros.tracker_node import TrackerNode

        cp, cq = rig["camera"]
        ns = f"/test_tracker_{time.monotonic_ns()}"
        values = {"object_id": "box", "image_topic": ns + "/image", "camera_info_topic": ns + "/info",
                  "pose_topic": ns + "/pose", "state_topic": ns + "/state",
                  "camera_in_table": [float(x) for x in (*cp, *cq)], "warn_throttle_s": 0.0} | params
        overrides = [Parameter(n, value=v) for n, v in values.items()]
        self.node = TrackerNode(context=context, parameter_overrides=overrides)
        self.peer = Node("tracker_test_peer", context=context)
        self.pub_img = self.peer.create_publisher(Image, ns + "/image", C.SENSOR_QOS)
        self.pub_info = self.peer.create_publisher(CameraInfo, ns + "/info", C.SENSOR_QOS)
        self.poses: list[PoseStamped] = []
        self.states: list[dict] = []
        self.cv = threading.Condition()
        self.peer.create_subscription(PoseStamped, ns + "/pose", self._on_pose, C.STATE_QOS)
        self.peer.create_subscription(String, ns + "/state", self._on_state, C.STATE_QOS)
        self.executor = MultiThreadedExecutor(num_threads=4, context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.peer)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()
        self._wait_matched()

    def _wait_matched(self, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if (self.pub_img.get_subscription_count() and self.pub_info.get_subscription_count()
                    and self.node.pub_state.get_subscription_count()):
                return
            time.sleep(0.01)
        raise AssertionError("tracker node and test peer did not discover each other")

    def _on_pose(self, msg):
        with self.cv:
            self.poses.append(msg)
            self.cv.notify_all()

    def _on_state(self, msg):
        with self.cv:
            self.states.append(json.loads(msg.data))
            self.cv.notify_all()

    def send(self, img_msg, info=None, timeout=5.0):
        """Publish (CameraInfo and) one image; return the state published for that frame's stamp."""
        from pushpredict_ros.conversions import stamp_to_sec

        t = stamp_to_sec(img_msg.header.stamp)
        if info is not None:
            self.pub_info.publish(info)
            time.sleep(0.02)  # the info must arrive before the frame
        self.pub_img.publish(img_msg)
        end = time.monotonic() + timeout
        with self.cv:
            while True:
                hit = [s for s in self.states if abs(s["stamp"] - t) < 1e-6]
                if hit:
                    return hit[-1]
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no track state for the frame at {t}")
                self.cv.wait(left)

    def close(self):
        self.executor.shutdown()
        self.thread.join(timeout=5.0)
        assert not self.thread.is_alive()
        self.node.close()
        self.node.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def harness(rclpy_context, rig):
    h = Harness(rclpy_context, rig)
    yield h
    h.close()


def test_node_publishes_poses_and_survives_bad_input(harness, rig):
    h = harness
    info = _info_msg(rig["K"], rig["size"])
    frames, poses = rig["frames"], rig["poses"]
    # no CameraInfo yet: lost, not a crash
    st = h.send(_image_msg(frames[0], 0.1))
    assert st["state"] == "lost" and "no CameraInfo" in st["reason"]
    # good frames: poses in the table frame, within 5 mm of the truth
    for i in range(3):
        st = h.send(_image_msg(frames[i], 1.0 + i / 15), info=info if i == 0 else None)
        assert st["state"] in ("reacquired", "tracking") and st["confidence"] > 0
    time.sleep(0.1)
    assert len(h.poses) >= 3
    msg = h.poses[-1]
    assert msg.header.frame_id == "table"
    p = np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
    assert np.linalg.norm(p - poses[2][0]) < 5e-3
    # bad frames: each one lost with a reason
    t = 2.0
    grey = np.full((240, 320, 3), 110, np.uint8)
    bad = _image_msg(frames[3], t)
    bad.data = bad.data[: len(bad.data) // 2]  # truncated buffer
    cases = [
        (bad, "shorter than"),
        (_image_msg(frames[3], t + 0.1, encoding="yuv422"), "unsupported encoding"),
        (_image_msg(np.zeros((0, 0, 3), np.uint8), t + 0.2), "size 0x0 differs"),
        (_image_msg(grey, t + 0.3), "no marker visible"),
        (_image_msg(frames[3][:120, :160].copy(), t + 0.4), "differs from the CameraInfo"),
    ]
    for msg_, why in cases:
        st = h.send(msg_)
        assert st["state"] == "lost" and why in st["reason"], st
        assert st["confidence"] == 0.0
    # markers of another object only
    from pushpredict_ros.tracking.markers import box_layout, render_markers
    from pushpredict_ros.tracking.se3 import invert, pose_matrix

    other = box_layout("other", (0.1, 0.1, 0.15), 0.08, range(40, 45))
    cam_in_table = pose_matrix(*rig["camera"])
    obj = np.eye(4)
    obj[:3, 3] = [0.35, 0.0, 0.075]
    img = render_markers([(other, invert(cam_in_table) @ obj)], rig["K"], shape=(240, 320))
    st = h.send(_image_msg(img, t + 0.5, encoding="mono8"))
    assert st["state"] == "lost" and "markers of other objects" in st["reason"]
    # invalid CameraInfo (zero K): lost with the reason
    st = h.send(_image_msg(frames[4], t + 0.6), info=_info_msg(np.zeros((3, 3)), rig["size"]))
    assert st["state"] == "lost" and "invalid camera intrinsics" in st["reason"]
    # valid again: back within 3 frames
    states = [h.send(_image_msg(frames[5 + i], t + 0.7 + i / 15), info=info if i == 0 else None)["state"]
              for i in range(3)]
    assert "reacquired" in states
    assert h.node._worker.is_alive()


def test_node_processes_the_latest_frame_and_drops_the_rest(harness, rig):
    h = harness
    info = _info_msg(rig["K"], rig["size"])
    h.send(_image_msg(rig["frames"][0], 0.5), info=info)
    n0 = len(h.states)
    n = 30
    for i in range(n):
        h.pub_img.publish(_image_msg(rig["frames"][i % 8], 1.0 + i / 30))
    last = 1.0 + (n - 1) / 30
    end = time.monotonic() + 5.0
    while time.monotonic() < end:
        with h.cv:
            if any(abs(s["stamp"] - last) < 1e-6 for s in h.states):
                break
        time.sleep(0.01)
    with h.cv:
        got = h.states[n0:]
    assert any(abs(s["stamp"] - last) < 1e-6 for s in got)  # the newest frame was processed
    assert len(got) < n  # older frames were dropped, not queued
    stamps = [s["stamp"] for s in got]
    assert stamps == sorted(stamps)


def test_parameters_are_validated(harness):
    from rclpy.parameter import Parameter

    node = harness.node
    bad = [
        (Parameter("max_reproj_px", value=-1.0), r"max_reproj_px: must be a number in (0, 1000], got -1.0"),
        (Parameter("camera_in_table", value=[0.0] * 6), "camera_in_table: expected 7 finite numbers"),
        (Parameter("camera_in_table", value=[0.0] * 7), "quaternion norm"),
        (Parameter("corner_refinement", value="magic"), "corner_refinement: expected one of"),
        (Parameter("object_id", value="cylinder"), "read-only parameter: object_id"),
    ]
    for prm, why in bad:
        res = node.set_parameters([prm])[0]
        assert not res.successful and why in res.reason
    assert node.set_parameters([Parameter("max_reproj_px", value=2.0)])[0].successful


def test_run_time_camera_pose_applies_from_the_next_frame(harness, rig):
    """A run-time change of camera_in_table moves the published poses; refused changes keep it."""
    from rclpy.parameter import Parameter

    h = harness
    info = _info_msg(rig["K"], rig["size"])
    frames, poses = rig["frames"], rig["poses"]

    def pose_at(i, t):
        st = h.send(_image_msg(frames[i], t), info=info if i == 0 else None)
        assert st["state"] in ("reacquired", "tracking"), st
        end = time.monotonic() + 5.0
        with h.cv:
            while True:
                hit = [m for m in h.poses if abs(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec - t) < 1e-6]
                if hit:
                    m = hit[-1].pose.position
                    return np.array([m.x, m.y, m.z])
                assert time.monotonic() < end, f"no pose for the frame at {t}"
                h.cv.wait(0.1)

    assert np.linalg.norm(pose_at(0, 1.0) - poses[0][0]) < 5e-3
    cam = list(h.node.config.camera_in_table)
    moved = [cam[0] + 0.1, *cam[1:]]  # the camera 10 cm further along the table's x
    assert h.node.set_parameters([Parameter("camera_in_table", value=moved)])[0].successful
    assert np.linalg.norm(pose_at(1, 1.1) - (poses[1][0] + [0.1, 0.0, 0.0])) < 5e-3
    # refused: the camera pose stays the moved one
    res = h.node.set_parameters([Parameter("camera_in_table", value=[0.0] * 7)])[0]
    assert not res.successful and "camera_in_table: quaternion norm 0 is not close to 1" in res.reason
    res = h.node.set_parameters([Parameter("frame_id", value="world")])[0]
    assert not res.successful and "read-only parameter: frame_id" in res.reason
    assert list(h.node.config.camera_in_table) == moved and h.node.config.frame_id == "table"
    assert np.linalg.norm(pose_at(2, 1.2) - (poses[2][0] + [0.1, 0.0, 0.0])) < 5e-3


def test_calibration_service_estimates_the_extrinsics(rclpy_context, rig):
    from std_srvs.srv import Trigger

    from pushpredict_ros.tracking.calibration import BoardSpec, board_on_table
    from pushpredict_ros.tracking.evaluate import rig_world
    from pushpredict_ros.tracking.markers import render_markers
    from pushpredict_ros.tracking.se3 import invert, pose_matrix, rotation_angle
    from rig_sim.camera import Camera

    cam = Camera(rig_world(640, 480, 15.0).camera)  # the rig's camera at 640x480
    k640, _, _ = cam.intrinsics()
    truth = pose_matrix(*cam.pose())
    board = BoardSpec(4, 3, 0.05, 0.01, first_id=20)  # the node's default board
    b_in_t = board_on_table(0.24, 0.08, 0.0)
    img = render_markers([(board.layout(), invert(truth) @ b_in_t)], k640, shape=(480, 640),
                         quiet_zone=0.1)
    # start from a wrong extrinsic guess
    h = Harness(rclpy_context, rig, camera_in_table=[0.3, -0.4, 0.4, 0.0, 0.0, 0.0, 1.0],
                board_pose=[0.24, 0.08, 0.0], calibration_frames=3)
    try:
        cli = h.peer.create_client(Trigger, "/pose_tracker/calibrate")
        assert cli.wait_for_service(timeout_sec=5.0)
        fut = cli.call_async(Trigger.Request())
        info = _info_msg(k640, (640, 480))
        i = 0
        while not fut.done() and i < 40:
            h.send(_image_msg(img, 1.0 + i / 15, encoding="mono8"), info=info if i == 0 else None)
            i += 1
        end = time.monotonic() + 5.0
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.01)
        res = fut.result()
        assert res is not None and res.success, res
        value = h.node.get_parameter("camera_in_table").value
        est = parse_extrinsics(value)
        assert np.linalg.norm(est[:3, 3] - truth[:3, 3]) < 3e-3
        assert np.degrees(rotation_angle(est[:3, :3], truth[:3, :3])) < 0.3
    finally:
        h.close()


def test_settings_validation():
    ok = {"camera_in_table": [0.0, 0, 0, 0, 0, 0, 1], "max_reproj_px": 3.0, "corner_refinement": "edges",
          "warn_throttle_s": 1.0}
    cfg = TrackerConfig.from_values(ok)
    assert cfg.max_reproj_px == 3.0 and cfg.camera_in_table == (0.0, 0, 0, 0, 0, 0, 1)
    assert TrackerConfig.runtime() == {"camera_in_table", "max_reproj_px", "corner_refinement", "warn_throttle_s"}
    with pytest.raises(ValidationError, match=r"warn_throttle_s: must be a number in \[0, 3600\]"):
        TrackerConfig.from_values(ok | {"warn_throttle_s": -1.0})
    with pytest.raises(ValidationError, match="camera_in_table: not numeric"):
        parse_extrinsics(["a"] * 7)


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"object_id": "teapot"}, "object_id: 'teapot' has no built-in"),
        ({"object_id": ""}, "object_id: empty"),
        ({"max_reproj_px": 0.0}, r"max_reproj_px: must be a number in \(0, 1000\]"),
        ({"camera_in_table": [1.0, 2.0]}, "camera_in_table: expected 7 finite numbers"),
        ({"board_pose": [0.0, 0.0]}, "board_pose: expected x y yaw"),
        ({"calibration_frames": 0}, r"calibration_frames: must be a whole number in \[1, 1000\]"),
        ({"calibration_timeout_s": 0.0}, r"calibration_timeout_s: must be a number in \(0, 3600\]"),
        ({"board_markers_x": 0}, r"board_markers_x: must be a whole number in \[1, 100\]"),
        ({"board_first_id": 49}, r"board.first_id: ids 49..60 do not fit DICT_4X4_50"),
        ({"layout_file": "/nonexistent/layout.json"}, "layout file .* cannot read"),
    ],
)
def test_node_rejects_bad_startup_parameters(rclpy_context, params, match):
    from rclpy.parameter import Parameter

    from pushpredict_ros.tracker_node import TrackerNode

    with pytest.raises(ValidationError, match=match):
        TrackerNode(context=rclpy_context, parameter_overrides=[Parameter(n, value=v) for n, v in params.items()])
