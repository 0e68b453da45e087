"""Node ``pose_tracker``: 6-DoF pose of one ArUco-marked object from one calibrated camera.

Subscribes to ``sensor_msgs/Image`` and ``sensor_msgs/CameraInfo`` (sensor-data QoS) and
publishes, for every processed frame,

- the object's ``geometry_msgs/PoseStamped`` in the table frame (``pose_topic``, only when a
  pose is available), and
- the track state as ``std_msgs/String`` JSON ``{"state", "confidence", "reason", "n_markers",
  "stamp", "dropped"}`` (``state_topic``; ``state`` is ``tracking``, ``reacquired`` or ``lost``).

Frames are dropped rather than queued: the image callback only puts the newest message into
a one-slot mailbox that a single worker thread empties, so a slow frame never makes the node
fall behind (``dropped`` counts frames overwritten before processing).

The camera pose ``camera_in_table`` is a parameter (``x y z qx qy qz qw``, OpenCV optical
frame in the table frame).  The ``~/calibrate`` service (``std_srvs/Trigger``) estimates it
from a marker grid board lying on the table (``board_*`` parameters) in the next
``calibration_frames`` images (:func:`pushpredict_ros.tracking.calibration.estimate_camera_in_table`)
and sets the parameter.

Bad input never stops the node: empty or corrupt images, unsupported encodings, missing or
invalid CameraInfo, an image whose size differs from the CameraInfo, no marker or only markers
of other objects give a ``lost`` state with the reason and a warning (throttled per kind).
All maths is in :mod:`pushpredict_ros.tracking`.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_ros import common as C
from pushpredict_ros.conversions import pose_stamped, stamp_to_sec
from pushpredict_ros.params import (
    NodeConfig,
    check_count,
    check_number,
    check_text,
    declare_config,
    setting,
    watch_config,
)
from pushpredict_ros.tracking.calibration import BoardSpec, board_on_table, estimate_camera_in_table
from pushpredict_ros.tracking.images import image_from_buffer
from pushpredict_ros.tracking.markers import MarkerLayout, load_layout, rig_layout
from pushpredict_ros.tracking.se3 import pose_matrix, to_pq
from pushpredict_ros.tracking.tracker import REFINEMENTS, PoseTracker, TrackResult, TrackState


def parse_extrinsics(value: Sequence[Any]) -> np.ndarray:
    """``camera_in_table`` (4, 4) from 7 numbers ``x y z qx qy qz qw`` (quaternion normalised)."""
    try:
        v = np.asarray(list(value), dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"camera_in_table: not numeric ({exc})") from exc
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise ValidationError(f"camera_in_table: expected 7 finite numbers x y z qx qy qz qw, got {list(v)}")
    n = float(np.linalg.norm(v[3:]))
    if not 0.5 < n < 1.5:
        raise ValidationError(f"camera_in_table: quaternion norm {n:.3g} is not close to 1")
    return pose_matrix(v[:3], v[3:] / n)


#: Fields that make the worker rebuild its :class:`PoseTracker` when they change.
TRACKER_FIELDS = ("camera_in_table", "max_reproj_px", "corner_refinement")


@dataclass(frozen=True)
class TrackerConfig(NodeConfig):
    """The pose tracker's parameters (``runtime`` ones may change while it runs: the camera pose,
    the outlier threshold and the corner refinement apply from the next processed frame)."""

    object_id: str = setting(
        "box", "object tracked; its rig_sim marker layout is used unless layout_file is set",
        fixed="the marker layout is loaded at start-up",
    )
    layout_file: str = setting(
        "", "marker layout JSON (pushpredict_ros.tracking.markers format)",
        fixed="the marker layout is loaded at start-up",
    )
    image_topic: str = setting(C.CAMERA_IMAGE, "sensor_msgs/Image input")
    camera_info_topic: str = setting(C.CAMERA_INFO, "sensor_msgs/CameraInfo input")
    pose_topic: str = setting(C.OBJECT_POSE, "geometry_msgs/PoseStamped output (table frame)")
    state_topic: str = setting(C.TRACK_STATE, "std_msgs/String JSON track state output")
    frame_id: str = setting(C.TABLE_FRAME, "frame id of the published poses")
    camera_in_table: tuple[float, ...] = setting(
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        "camera (OpenCV optical frame) pose in the table frame: x y z qx qy qz qw",
        runtime=True,
    )
    max_reproj_px: float = setting(
        3.0, "per-marker RMS reprojection error above which a marker is an outlier, px", runtime=True
    )
    corner_refinement: str = setting("edges", "corner refinement: edges (unbiased) or subpix", runtime=True)
    warn_throttle_s: float = setting(5.0, "seconds between two warnings of the same kind", runtime=True)
    calibration_frames: int = setting(5, "images used by the calibrate service")
    calibration_timeout_s: float = setting(10.0, "seconds the calibrate service waits for its images")
    board_markers_x: int = setting(4, "calibration board: markers per row")
    board_markers_y: int = setting(3, "calibration board: markers per column")
    board_marker_length: float = setting(0.05, "calibration board: marker side, m")
    board_marker_separation: float = setting(0.01, "calibration board: gap between markers, m")
    board_dictionary: str = setting("DICT_4X4_50", "calibration board: ArUco dictionary")
    board_first_id: int = setting(20, "calibration board: id of the first marker")
    board_pose: tuple[float, ...] = setting(
        [0.0, 0.0, 0.0], "calibration board origin on the table: x y (m) yaw (rad)"
    )

    def check(self) -> TrackerConfig:
        if not self.layout_file and not self.object_id:
            raise ValidationError("object_id: empty (set object_id or layout_file)")
        for name in ("image_topic", "camera_info_topic", "pose_topic", "state_topic", "frame_id"):
            check_text(name, getattr(self, name))
        parse_extrinsics(self.camera_in_table)
        check_number("max_reproj_px", self.max_reproj_px, 0.0, 1000.0, lo_open=True)
        if self.corner_refinement not in REFINEMENTS:
            raise ValidationError(
                f"corner_refinement: expected one of {REFINEMENTS}, got {self.corner_refinement!r}"
            )
        check_number("warn_throttle_s", self.warn_throttle_s, 0.0, 3600.0)
        check_count("calibration_frames", self.calibration_frames, 1, 1000)
        check_number("calibration_timeout_s", self.calibration_timeout_s, 0.0, 3600.0, lo_open=True)
        check_count("board_markers_x", self.board_markers_x, 1, 100)
        check_count("board_markers_y", self.board_markers_y, 1, 100)
        check_number("board_marker_length", self.board_marker_length, 0.0, 1.0, lo_open=True)
        check_number("board_marker_separation", self.board_marker_separation, 0.0, 1.0)
        self.board().grid_board()  # the dictionary and the ids
        self.board_in_table()
        return self

    def board(self) -> BoardSpec:
        """The calibration board."""
        return BoardSpec(self.board_markers_x, self.board_markers_y, self.board_marker_length,
                         self.board_marker_separation, self.board_dictionary, self.board_first_id)

    def board_in_table(self) -> np.ndarray:
        """The board origin's (4, 4) pose on the table, from ``board_pose`` (x, y, yaw)."""
        bp = self.board_pose
        if len(bp) != 3 or not all(math.isfinite(float(x)) for x in bp):
            raise ValidationError(f"board_pose: expected x y yaw, got {list(bp)}")
        return board_on_table(*(float(x) for x in bp))


def _layout(object_id: str, layout_file: str) -> MarkerLayout:
    if layout_file:
        return load_layout(layout_file)
    return rig_layout(object_id)


class TrackerNode(Node):
    """The pose tracker node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("pose_tracker", **kwargs)
        self.config = declare_config(self, TrackerConfig)
        cfg = self.config
        self.layout = _layout(cfg.object_id, cfg.layout_file)
        self.board = cfg.board()
        self.board_in_table = cfg.board_in_table()
        self.tracker = self._make_tracker(cfg)

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._slot: Image | None = None
        self._info: CameraInfo | None = None
        self._info_key: tuple[Any, ...] | None = None
        self._pending_tracker: TrackerConfig | None = None
        self._calib: dict[str, Any] | None = None
        self._stop = False
        self._last_warn: dict[str, float] = {}
        self.dropped = 0
        self.processed = 0
        self.last_result: TrackResult | None = None

        self.pub_pose = self.create_publisher(PoseStamped, cfg.pose_topic, C.STATE_QOS)
        self.pub_state = self.create_publisher(String, cfg.state_topic, C.STATE_QOS)
        inputs = MutuallyExclusiveCallbackGroup()
        self.create_subscription(Image, cfg.image_topic, self._on_image, C.SENSOR_QOS, callback_group=inputs)
        self.create_subscription(CameraInfo, cfg.camera_info_topic, self._on_info, C.SENSOR_QOS,
                                 callback_group=inputs)
        self.create_service(Trigger, "~/calibrate", self._on_calibrate,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self._worker = threading.Thread(target=self._run, name="pose_tracker_worker", daemon=True)
        self._worker.start()
        watch_config(self, lambda: self.config, self._apply)
        self.get_logger().info(
            f"tracking '{self.layout.object_id}' ({len(self.layout.markers)} markers) on {cfg.image_topic}"
        )

    # ------------------------------------------------------------ parameters
    def _make_tracker(self, cfg: TrackerConfig) -> PoseTracker:
        return PoseTracker(self.layout, None, None, parse_extrinsics(cfg.camera_in_table),
                           max_reproj_px=cfg.max_reproj_px, corner_refinement=cfg.corner_refinement)

    def _apply(self, cfg: TrackerConfig) -> None:
        """A checked run-time change of the parameters (:func:`watch_config`); the worker rebuilds
        its tracker before the next frame if the camera pose or the tracker settings changed."""
        with self._lock:
            if any(getattr(cfg, n) != getattr(self.config, n) for n in TRACKER_FIELDS):
                self._pending_tracker = cfg
            self.config = cfg

    # ------------------------------------------------------------ callbacks
    def _on_image(self, msg: Image) -> None:
        with self._wake:
            if self._slot is not None:
                self.dropped += 1
            self._slot = msg
            self._wake.notify()

    def _on_info(self, msg: CameraInfo) -> None:
        with self._lock:
            self._info = msg

    def _on_calibrate(self, _req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        done = threading.Event()
        job: dict[str, Any] = {"images": [], "done": done}
        with self._lock:
            self._calib = job
        frames, timeout = self.config.calibration_frames, self.config.calibration_timeout_s
        if not done.wait(timeout):
            with self._lock:
                self._calib = None
            resp.success = False
            resp.message = (f"calibration: got {len(job['images'])} of {frames} usable images "
                            f"in {timeout:g} s")
            return resp
        resp.success, resp.message = bool(job["success"]), str(job["message"])
        return resp

    # ------------------------------------------------------------ worker
    def close(self) -> None:
        """Stop the worker thread (called before ``destroy_node``)."""
        with self._wake:
            self._stop = True
            self._wake.notify()
        self._worker.join(timeout=2.0)

    def destroy_node(self) -> None:
        if self._worker.is_alive():
            self.close()
        super().destroy_node()

    def _run(self) -> None:
        while True:
            with self._wake:
                while self._slot is None and not self._stop:
                    self._wake.wait(0.5)
                if self._stop:
                    return
                msg, self._slot = self._slot, None
                info = self._info
                pending, self._pending_tracker = self._pending_tracker, None
                calib = self._calib
            try:
                if pending is not None:
                    self.tracker = self._make_tracker(pending)
                    self._info_key = None
                self._process(msg, info, calib)
            except Exception as exc:  # the worker must survive any bad frame
                self._warn("internal", f"frame skipped: {type(exc).__name__}: {exc}")

    def _warn(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(kind, -math.inf) >= self.config.warn_throttle_s:
            self._last_warn[kind] = now
            self.get_logger().warning(text)

    def _set_info(self, info: CameraInfo | None) -> str | None:
        """Give the tracker the CameraInfo's intrinsics; return why they are unusable, or None."""
        if info is None:
            self.tracker.set_intrinsics(None)
            return "no CameraInfo received yet"
        key = (tuple(info.k), tuple(info.d), info.width, info.height)
        if key != self._info_key:
            self._info_key = key
            self.tracker.set_intrinsics(np.asarray(info.k, dtype=float).reshape(3, 3),
                                        np.asarray(info.d, dtype=float) if len(info.d) else None)
        return self.tracker.camera_error

    def _decode(self, msg: Image, info: CameraInfo | None) -> tuple[Any, str]:
        if info is not None and (msg.width, msg.height) != (info.width, info.height) and info.width > 0:
            raise ValidationError(f"image: size {msg.width}x{msg.height} differs from the CameraInfo "
                                  f"({info.width}x{info.height})")
        if msg.is_bigendian and msg.encoding == "mono16":
            raise ValidationError("image: big-endian mono16 is not supported")
        arr = image_from_buffer(bytes(msg.data), int(msg.height), int(msg.width), str(msg.encoding),
                                int(msg.step) if msg.step else None)
        return arr, str(msg.encoding)

    def _lost(self, t: float, reason: str) -> TrackResult:
        self.tracker.update(None, t)  # counts the missed frame (and checks the stamp); our reason wins
        return TrackResult(t, TrackState.LOST, None, 0.0, 0, reason)

    def _process(self, msg: Image, info: CameraInfo | None, calib: dict[str, Any] | None) -> None:
        t = stamp_to_sec(msg.header.stamp)
        why = self._set_info(info)
        if why is not None:
            res = self._lost(t, why)
        else:
            try:
                arr, enc = self._decode(msg, info)
            except ValidationError as exc:
                res = self._lost(t, str(exc))
            else:
                res = self.tracker.update(arr, t, encoding=enc)
                if calib is not None:
                    self._calibration_frame(calib, arr, info)
        self.last_result = res
        self.processed += 1
        if res.pose_in_table is not None:
            p, q = res.pose_in_table
            self.pub_pose.publish(pose_stamped(p, q, t, self.config.frame_id))
        if res.state is TrackState.LOST:
            self._warn(res.reason.split(":")[0][:40], f"object '{self.layout.object_id}' lost: {res.reason}")
        state = {"state": res.state.value, "confidence": float(res.confidence), "reason": res.reason,
                 "n_markers": int(res.n_markers), "stamp": t, "dropped": self.dropped}
        self.pub_state.publish(String(data=json.dumps(state)))

    def _calibration_frame(self, job: dict[str, Any], image: Any, info: CameraInfo | None) -> None:
        assert info is not None and self.tracker.camera_matrix is not None
        job["images"].append(image)
        if len(job["images"]) < self.config.calibration_frames:
            return
        with self._lock:
            self._calib = None
        try:
            res = estimate_camera_in_table(job["images"], self.board, self.tracker.camera_matrix,
                                           self.tracker.dist_coeffs, self.board_in_table)
        except PushPredictError as exc:
            job["success"], job["message"] = False, f"calibration failed: {exc}"
            job["done"].set()
            return
        p, q = to_pq(res.camera_in_table)
        value = [float(x) for x in (*p, *q)]
        from rclpy.parameter import Parameter

        out = self.set_parameters([Parameter("camera_in_table", Parameter.Type.DOUBLE_ARRAY, value)])
        ok = bool(out[0].successful)
        job["success"] = ok
        job["message"] = (f"camera_in_table = {np.round(value, 5).tolist()} (rms {res.rms_px:.3f} px, "
                          f"{res.n_markers} markers, {res.rejected} rejected)" if ok else out[0].reason)
        job["camera_in_table"] = value
        job["done"].set()


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m pushpredict_ros.tracker_node [--ros-args ...]``."""
    return C.run_node(TrackerNode, argv, threads=3)


if __name__ == "__main__":
    raise SystemExit(main())
