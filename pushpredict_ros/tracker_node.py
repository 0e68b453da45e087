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
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from std_srvs.srv import Trigger

from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_ros import common as C
from pushpredict_ros.conversions import pose_stamped, stamp_to_sec
from pushpredict_ros.tracking.calibration import BoardSpec, board_on_table, estimate_camera_in_table
from pushpredict_ros.tracking.images import image_from_buffer
from pushpredict_ros.tracking.markers import MarkerLayout, load_layout, rig_layout
from pushpredict_ros.tracking.se3 import pose_matrix, to_pq
from pushpredict_ros.tracking.tracker import REFINEMENTS, PoseTracker, TrackResult, TrackState

#: Parameters that may change while the node runs (the others are read at start-up).
RUNTIME = ("camera_in_table", "max_reproj_px", "corner_refinement", "warn_throttle_s")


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


@dataclass(frozen=True)
class TrackerSettings:
    """Run-time tracker settings copied from the node's parameters (validated)."""

    camera_in_table: np.ndarray
    max_reproj_px: float
    corner_refinement: str
    warn_throttle_s: float

    @staticmethod
    def from_values(values: dict[str, Any]) -> TrackerSettings:
        """Validate parameter values; raises :class:`ValidationError` naming the parameter."""
        ext = parse_extrinsics(values["camera_in_table"])
        mr = values["max_reproj_px"]
        if isinstance(mr, bool) or not isinstance(mr, (int, float)) or not math.isfinite(mr) or mr <= 0:
            raise ValidationError(f"max_reproj_px: must be a positive number, got {mr!r}")
        ref = values["corner_refinement"]
        if ref not in REFINEMENTS:
            raise ValidationError(f"corner_refinement: expected one of {REFINEMENTS}, got {ref!r}")
        wt = values["warn_throttle_s"]
        if isinstance(wt, bool) or not isinstance(wt, (int, float)) or not math.isfinite(wt) or wt < 0:
            raise ValidationError(f"warn_throttle_s: must be a number >= 0, got {wt!r}")
        return TrackerSettings(ext, float(mr), str(ref), float(wt))


def _layout(object_id: str, layout_file: str) -> MarkerLayout:
    if layout_file:
        return load_layout(layout_file)
    if not object_id:
        raise ValidationError("object_id: empty (set object_id or layout_file)")
    return rig_layout(object_id)


class TrackerNode(Node):
    """The pose tracker node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("pose_tracker", **kwargs)

        def d(name: str, default: Any, text: str) -> None:
            self.declare_parameter(name, default, ParameterDescriptor(description=text))

        d("object_id", "box", "object tracked; its rig_sim marker layout is used unless layout_file is set")
        d("layout_file", "", "marker layout JSON (pushpredict_ros.tracking.markers format)")
        d("image_topic", C.CAMERA_IMAGE, "sensor_msgs/Image input")
        d("camera_info_topic", C.CAMERA_INFO, "sensor_msgs/CameraInfo input")
        d("pose_topic", C.OBJECT_POSE, "geometry_msgs/PoseStamped output (table frame)")
        d("state_topic", C.TRACK_STATE, "std_msgs/String JSON track state output")
        d("frame_id", C.TABLE_FRAME, "frame id of the published poses")
        d("camera_in_table", [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
          "camera (OpenCV optical frame) pose in the table frame: x y z qx qy qz qw")
        d("max_reproj_px", 3.0, "per-marker RMS reprojection error above which a marker is an outlier, px")
        d("corner_refinement", "edges", "corner refinement: edges (unbiased) or subpix")
        d("warn_throttle_s", 5.0, "seconds between two warnings of the same kind")
        d("calibration_frames", 5, "images used by the calibrate service")
        d("calibration_timeout_s", 10.0, "seconds the calibrate service waits for its images")
        d("board_markers_x", 4, "calibration board: markers per row")
        d("board_markers_y", 3, "calibration board: markers per column")
        d("board_marker_length", 0.05, "calibration board: marker side, m")
        d("board_marker_separation", 0.01, "calibration board: gap between markers, m")
        d("board_dictionary", "DICT_4X4_50", "calibration board: ArUco dictionary")
        d("board_first_id", 20, "calibration board: id of the first marker")
        d("board_pose", [0.0, 0.0, 0.0], "calibration board origin on the table: x y (m) yaw (rad)")
        p = self._value
        self.settings = TrackerSettings.from_values({n: p(n) for n in RUNTIME})
        self.layout = _layout(str(p("object_id")), str(p("layout_file")))
        self.frame_id = str(p("frame_id"))
        self.calib_frames = int(p("calibration_frames"))
        self.calib_timeout = float(p("calibration_timeout_s"))
        if self.calib_frames < 1 or not self.calib_timeout > 0:
            raise ValidationError("calibration_frames must be >= 1 and calibration_timeout_s > 0")
        bp = [float(x) for x in p("board_pose")]
        if len(bp) != 3:
            raise ValidationError(f"board_pose: expected x y yaw, got {bp}")
        self.board = BoardSpec(int(p("board_markers_x")), int(p("board_markers_y")),
                               float(p("board_marker_length")), float(p("board_marker_separation")),
                               str(p("board_dictionary")), int(p("board_first_id")))
        self.board.grid_board()  # validates the board settings
        self.board_in_table = board_on_table(*bp)
        self.tracker = self._make_tracker(self.settings)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._slot: Image | None = None
        self._info: CameraInfo | None = None
        self._info_key: tuple[Any, ...] | None = None
        self._pending_settings: TrackerSettings | None = None
        self._calib: dict[str, Any] | None = None
        self._stop = False
        self._last_warn: dict[str, float] = {}
        self.dropped = 0
        self.processed = 0
        self.last_result: TrackResult | None = None

        self.pub_pose = self.create_publisher(PoseStamped, str(p("pose_topic")), C.STATE_QOS)
        self.pub_state = self.create_publisher(String, str(p("state_topic")), C.STATE_QOS)
        inputs = MutuallyExclusiveCallbackGroup()
        self.create_subscription(Image, str(p("image_topic")), self._on_image, C.SENSOR_QOS,
                                 callback_group=inputs)
        self.create_subscription(CameraInfo, str(p("camera_info_topic")), self._on_info, C.SENSOR_QOS,
                                 callback_group=inputs)
        self.create_service(Trigger, "~/calibrate", self._on_calibrate,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self._worker = threading.Thread(target=self._run, name="pose_tracker_worker", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"tracking '{self.layout.object_id}' ({len(self.layout.markers)} markers) on {p('image_topic')}"
        )

    # ------------------------------------------------------------ parameters
    def _value(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _make_tracker(self, s: TrackerSettings) -> PoseTracker:
        return PoseTracker(self.layout, None, None, s.camera_in_table, max_reproj_px=s.max_reproj_px,
                           corner_refinement=s.corner_refinement)

    def _on_set_parameters(self, params: list[Any]) -> SetParametersResult:
        values = {n: self._value(n) for n in RUNTIME}
        for prm in params:
            if prm.name not in RUNTIME:
                return SetParametersResult(successful=False,
                                           reason=f"parameter {prm.name} is read-only at run time")
            values[prm.name] = prm.value
        try:
            settings = TrackerSettings.from_values(values)
        except ValidationError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:
            self._pending_settings = settings
        return SetParametersResult(successful=True)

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
        if not done.wait(self.calib_timeout):
            with self._lock:
                self._calib = None
            resp.success = False
            resp.message = (f"calibration: got {len(job['images'])} of {self.calib_frames} usable images "
                            f"in {self.calib_timeout:g} s")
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
                settings, self._pending_settings = self._pending_settings, None
                calib = self._calib
            try:
                if settings is not None:
                    self.settings = settings
                    self.tracker = self._make_tracker(settings)
                    self._info_key = None
                self._process(msg, info, calib)
            except Exception as exc:  # the worker must survive any bad frame
                self._warn("internal", f"frame skipped: {type(exc).__name__}: {exc}")

    def _warn(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(kind, -math.inf) >= self.settings.warn_throttle_s:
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
            self.pub_pose.publish(pose_stamped(p, q, t, self.frame_id))
        if res.state is TrackState.LOST:
            self._warn(res.reason.split(":")[0][:40], f"object '{self.layout.object_id}' lost: {res.reason}")
        state = {"state": res.state.value, "confidence": float(res.confidence), "reason": res.reason,
                 "n_markers": int(res.n_markers), "stamp": t, "dropped": self.dropped}
        self.pub_state.publish(String(data=json.dumps(state)))

    def _calibration_frame(self, job: dict[str, Any], image: Any, info: CameraInfo | None) -> None:
        assert info is not None and self.tracker.camera_matrix is not None
        job["images"].append(image)
        if len(job["images"]) < self.calib_frames:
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
