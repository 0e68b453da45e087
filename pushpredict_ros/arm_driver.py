"""Node ``arm_driver``: the 5-axis arm's joint states, finger tip pose and straight pushes.

Publishes ``/joint_states`` (sensor_msgs/JointState) and ``/pushpredict/finger_pose``
(PoseStamped, frame ``table``) at ``state_rate`` Hz when idle and at every backend sample while
moving; executes the ``/pushpredict/execute_push`` action (ExecutePush) as a Cartesian straight
line after checking the joint, velocity and workspace limits (a refused goal is aborted with
``success=false`` and the reason, before anything moves); ``/pushpredict/stop``
(std_srvs/Trigger) stops a push; a watchdog stops it when the backend stops reporting.

Push start and end are announced on ``/pushpredict/push_event`` (std_msgs/String, JSON:
``{"event": "start"|"end", "push_id", "t", ...}``, stamps on the backend clock) for the
recorder; the action result's ``episode_index`` is the index the recorder gave the episode
(matched by ``push_id`` on ``/pushpredict/episodes``), or -1 if none came within
``episode_wait`` s.

Backend ``fake`` also publishes the simulated object's true pose (``/pushpredict/object_pose``),
its identity and shape (``/pushpredict/object_info``, latched), offers
``/pushpredict/reset_object`` (Trigger) and, with ``camera_rate > 0``, camera frames and
CameraInfo (sensor-data QoS). The backend is chosen by the ``backend`` parameter
(:mod:`pushpredict_ros.backends`).
"""

from __future__ import annotations

import json
import math
import threading
import time
import uuid
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from pushpredict_interfaces.action import ExecutePush
from pushpredict_interfaces.msg import PushEpisode
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Header, String
from std_srvs.srv import Trigger

from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.push import STILL_S
from pushpredict_ros import common as C
from pushpredict_ros.backends import backend_settings, make_backend
from pushpredict_ros.backends.base import ArmBackend, LimitError, Limits, Sample, parse_vector
from pushpredict_ros.conversions import pose_stamped, sec_to_stamp
from pushpredict_ros.outbox import Outbox
from pushpredict_ros.params import (
    NodeConfig,
    check_choice,
    check_count,
    check_number,
    check_text,
    declare_config,
    setting,
    watch_config,
)
from pushpredict_ros.watchdog import PushWatchdog

#: Largest seed of the fake backend's object placements (numpy takes any int >= 0; int64 here).
MAX_SEED = 2**63 - 1
#: s between two checks of the push watchdog.
_WATCHDOG_PERIOD_S = 0.1
#: s a finished push waits for its queued samples and events to be published.
_FLUSH_TIMEOUT_S = 10.0
#: Why the arm's limits are read at start-up only.
_SAFETY = "the arm's safety limits are fixed while it runs; restart the driver to change them"


def _check_angle(name: str, value: Any) -> float:
    """A finite angle (rad), or NaN for the backend's default."""
    if isinstance(value, float) and math.isnan(value):
        return value
    return check_number(name, value, -2 * math.pi, 2 * math.pi)


@dataclass(frozen=True)
class ArmDriverConfig(NodeConfig):
    """The arm driver's parameters (``runtime`` ones may change while it runs; a push in progress
    keeps the rest time it started with)."""

    backend: str = setting("fake", "arm backend: 'fake' (rig_sim), 'katana', or package.module:Class")
    object_id: str = setting("box", "fake backend: the rig_sim object on the table")
    mode: str = setting("arm", "fake backend: 'arm' (5-axis arm) or 'finger' (tip sphere only)")
    speed: float = setting(1.0, "fake backend: simulated s per wall s (0 = as fast as possible)", runtime=True)
    seed: int = setting(0, "fake backend: seed of the object placements")
    world: str = setting("", "fake backend: rig_sim world YAML ('' = default world)")
    tip_orientation: str = setting("table", "fake backend: finger frame orientation, 'table' or 'link'")
    state_rate: float = setting(30.0, "Hz: joint state / tip pose publishing when idle")
    sample_rate: float = setting(30.0, "samples per simulated s while moving (fake backend)")
    still_time: float = setting(STILL_S, "s the finger rests at the start and at the end of a push", runtime=True)
    watchdog_timeout: float = setting(2.0, "s without a backend sample before the arm is stopped", runtime=True)
    # longer than the recorder's settle_timeout (5 s), or a slow episode is reported as -1
    episode_wait: float = setting(8.0, "s to wait for the recorder's episode index after a push", runtime=True)
    camera_rate: float = setting(0.0, "fake backend: camera frames per simulated s (0 = no camera)")
    publish_object_pose: bool = setting(True, "publish the backend's true object pose", runtime=True)
    katana_url: str = setting(
        "", "katana backend: tcp://host:port or a serial device ('' = environment or default)"
    )
    katana_pitch: float = setting(float("nan"), "katana backend: finger approach pitch, rad (nan = default)")
    katana_base_xyz: tuple[float, ...] = setting(
        [0.0], "katana backend: arm base in the table frame, m ([0] = default)"
    )
    katana_base_yaw: float = setting(
        float("nan"), "katana backend: arm base yaw in the table frame, rad (nan = default)"
    )
    katana_reply_timeout: float = setting(0.0, "katana backend: reply time-out per request, s (0 = default)")
    workspace_min: tuple[float, ...] = setting(
        [0.05, -0.45, 0.016], "m, table frame: lower corner of the allowed tip box", fixed=_SAFETY
    )
    workspace_max: tuple[float, ...] = setting(
        [0.80, 0.45, 0.60], "m, table frame: upper corner of the allowed tip box", fixed=_SAFETY
    )
    max_speed: float = setting(0.25, "m/s: largest tip speed of a push", fixed=_SAFETY)
    max_duration: float = setting(60.0, "s: longest push", fixed=_SAFETY)
    max_joint_speed: float = setting(1.5, "rad/s: largest joint speed of a planned push", fixed=_SAFETY)
    frame_id: str = setting(C.TABLE_FRAME, "frame of the published poses (the table)")
    joint_states_topic: str = setting(C.JOINT_STATES, "output topic, sensor_msgs/JointState")
    finger_pose_topic: str = setting(C.FINGER_POSE, "output topic, finger tip PoseStamped")
    object_pose_topic: str = setting(C.OBJECT_POSE, "output topic, true object PoseStamped (fake backend)")

    def check(self) -> ArmDriverConfig:
        check_text("backend", self.backend, max_len=500)
        check_choice("mode", self.mode, ("arm", "finger"))
        check_number("speed", self.speed, 0.0, 1000.0)
        check_count("seed", self.seed, 0, MAX_SEED)
        check_choice("tip_orientation", self.tip_orientation, ("table", "link"))
        check_number("state_rate", self.state_rate, 0.0, 1000.0, lo_open=True)
        check_number("sample_rate", self.sample_rate, 0.0, 1000.0, lo_open=True)
        check_number("still_time", self.still_time, 0.0, 60.0)
        check_number("watchdog_timeout", self.watchdog_timeout, 0.0, 600.0, lo_open=True)
        check_number("episode_wait", self.episode_wait, 0.0, 600.0)
        check_number("camera_rate", self.camera_rate, 0.0, 1000.0)
        _check_angle("katana_pitch", self.katana_pitch)
        _check_angle("katana_base_yaw", self.katana_base_yaw)
        if self.katana_base_xyz != (0.0,):
            parse_vector(self.katana_base_xyz, "katana_base_xyz")
        check_number("katana_reply_timeout", self.katana_reply_timeout, 0.0, 60.0)
        check_number("max_speed", self.max_speed, 0.0, 10.0, lo_open=True)
        check_number("max_duration", self.max_duration, 0.0, 86400.0, lo_open=True)
        check_number("max_joint_speed", self.max_joint_speed, 0.0, 100.0, lo_open=True)
        self.limits()
        for name in ("frame_id", "joint_states_topic", "finger_pose_topic", "object_pose_topic"):
            check_text(name, getattr(self, name))
        return self

    def limits(self) -> Limits:
        """The Cartesian and joint limits checked before every motion."""
        return Limits(
            workspace_min=parse_vector(self.workspace_min, "workspace_min"),
            workspace_max=parse_vector(self.workspace_max, "workspace_max"),
            max_speed=self.max_speed,
            max_duration=self.max_duration,
            max_joint_speed=self.max_joint_speed,
        ).check()

    def backend_settings(self) -> dict[str, Any]:
        """The settings of backend ``backend`` from these parameters.

        The parameters serve every backend (their descriptions say which: ``fake backend: ...``,
        ``katana backend: ...``); the backend gets those of them its constructor has settings for
        (:func:`~pushpredict_ros.backends.backend_settings`), so :func:`make_backend`, which
        refuses any other, sees none it does not have.
        """
        offered: dict[str, Any] = {
            "object_id": self.object_id,
            "mode": self.mode,
            "speed": self.speed,
            "sample_hz": self.sample_rate,
            "seed": self.seed,
            "world_path": self.world,
            "camera_hz": self.camera_rate,
            "tip_orientation": self.tip_orientation,
            "limits": self.limits(),
            **self.katana_settings(),
        }
        accepted = set(backend_settings(self.backend))
        return {k: v for k, v in offered.items() if k in accepted}

    def katana_settings(self) -> dict[str, Any]:
        """Settings of the katana backend given as parameters (unset ones keep its defaults)."""
        out: dict[str, Any] = {}
        if self.katana_url:
            out["url"] = self.katana_url
        if math.isfinite(self.katana_pitch):
            out["pitch"] = self.katana_pitch
        if len(self.katana_base_xyz) == 3:
            out["base_xyz"] = list(self.katana_base_xyz)
        if math.isfinite(self.katana_base_yaw):
            out["base_yaw"] = self.katana_base_yaw
        if self.katana_reply_timeout > 0:
            out["reply_timeout"] = self.katana_reply_timeout
        return out


class ArmDriver(Node):
    """The arm driver; ``backend`` (an :class:`ArmBackend`) overrides the ``backend`` parameter."""

    def __init__(self, backend: ArmBackend | None = None, **kwargs: Any) -> None:
        super().__init__("arm_driver", **kwargs)
        self.config = declare_config(self, ArmDriverConfig)
        cfg = self.config
        if backend is None:
            settings = cfg.backend_settings()
            unused = sorted(set(cfg.katana_settings()) - set(settings))
            if unused:
                self.get_logger().warning(
                    f"backend {cfg.backend!r} has no setting(s) {unused}: their katana_* parameters are not used"
                )
            backend = make_backend(cfg.backend, **settings)
        else:
            cfg = self._adopt_speed(backend, cfg)
        self.backend = backend
        self.backend.connect()
        self._joint_names = list(self.backend.joint_state()[0])
        watch_config(self, lambda: self.config, self._apply)

        self._session = uuid.uuid4().hex[:8]
        self._count = 0
        self._busy = threading.Lock()
        self._moving = False
        self._idle_lock = threading.Lock()
        self._watchdog = PushWatchdog(cfg.watchdog_timeout, period=_WATCHDOG_PERIOD_S)
        self._outbox = Outbox("arm_driver-publish", lambda text: self.get_logger().error(text))
        self._watchdog_reason = ""
        self._episode_index: dict[str, int] = {}
        self._episode_cv = threading.Condition()
        self._last_feedback = 0.0

        self.pub_joints = self.create_publisher(
            JointState, cfg.joint_states_topic, C.STATE_QOS
        )
        self.pub_tip = self.create_publisher(PoseStamped, cfg.finger_pose_topic, C.STATE_QOS)
        self.pub_object = self.create_publisher(PoseStamped, cfg.object_pose_topic, C.STATE_QOS)
        self.pub_event = self.create_publisher(String, C.PUSH_EVENT, C.EVENT_QOS)
        self.pub_info = self.create_publisher(String, C.OBJECT_INFO, C.LATCHED_QOS)
        self.pub_image = self.create_publisher(Image, C.CAMERA_IMAGE, C.SENSOR_QOS)
        self.pub_caminfo = self.create_publisher(CameraInfo, C.CAMERA_INFO, C.SENSOR_QOS)
        info = self.backend.object_info()
        if info is not None:
            self.pub_info.publish(String(data=json.dumps(info)))

        reentrant = ReentrantCallbackGroup()
        timers = MutuallyExclusiveCallbackGroup()
        self.create_timer(1.0 / cfg.state_rate, self._publish_idle, callback_group=timers)
        self.create_timer(_WATCHDOG_PERIOD_S, self._check_watchdog, callback_group=MutuallyExclusiveCallbackGroup())
        self._action = ActionServer(
            self,
            ExecutePush,
            C.EXECUTE_PUSH,
            execute_callback=self._execute,
            goal_callback=lambda _goal: GoalResponse.ACCEPT,
            cancel_callback=lambda _goal: CancelResponse.ACCEPT,
            callback_group=reentrant,
        )
        self.create_service(
            Trigger, C.STOP, self._on_stop, qos_profile=C.SERVICE_QOS, callback_group=reentrant
        )
        if hasattr(self.backend, "reset_object"):
            self.create_service(Trigger, C.RESET_OBJECT, self._on_reset, callback_group=reentrant)
        self.create_subscription(
            PushEpisode, C.EPISODES, self._on_episode, C.EPISODE_QOS, callback_group=reentrant
        )
        self.get_logger().info(
            f"backend {cfg.backend!r} ready (object {cfg.object_id!r}, speed {cfg.speed}); "
            f"action {C.EXECUTE_PUSH}"
        )

    # -- parameters ------------------------------------------------------------------------
    def _adopt_speed(self, backend: ArmBackend, cfg: ArmDriverConfig) -> ArmDriverConfig:
        """A backend given to the constructor keeps its own simulated speed: the ``speed``
        parameter is set to it, so that a later change of the parameter is one."""
        speed = getattr(backend, "speed", None)
        if not isinstance(speed, int | float) or isinstance(speed, bool) or speed == cfg.speed:
            return cfg
        from rclpy.parameter import Parameter

        self.set_parameters([Parameter("speed", value=float(speed))])  # before watch_config
        self.config = replace(cfg, speed=float(speed)).check()
        return self.config

    def _apply(self, cfg: ArmDriverConfig) -> None:
        """A checked run-time change of the parameters (:func:`watch_config`); a backend without
        a simulated ``speed`` (the real arm) refuses a change of it."""
        if cfg.speed != self.config.speed:
            if not hasattr(self.backend, "speed"):
                name = getattr(self.backend, "name", type(self.backend).__name__)
                raise ValidationError(f"speed: the {name} backend has no simulated speed to change")
            self.backend.speed = cfg.speed
        self.config = cfg

    # -- publishing ------------------------------------------------------------------------
    def _publish_sample(self, s: Sample) -> None:
        stamp = sec_to_stamp(s.t)
        if s.joint_pos.size:
            names = self._joint_names[: s.joint_pos.size]
            self.pub_joints.publish(
                JointState(
                    header=Header(stamp=stamp),
                    name=names,
                    position=s.joint_pos.tolist(),
                    velocity=s.joint_vel.tolist(),
                )
            )
        cfg = self.config
        self.pub_tip.publish(pose_stamped(s.tip_pos, s.tip_quat, s.t, cfg.frame_id))
        if cfg.publish_object_pose and s.object_pos is not None and s.object_quat is not None:
            self.pub_object.publish(pose_stamped(s.object_pos, s.object_quat, s.t, cfg.frame_id))
        if s.image is not None:
            self._publish_image(s.t, s.image)

    def _publish_image(self, t: float, rgb: np.ndarray) -> None:
        intr = getattr(self.backend, "camera_intrinsics", lambda: None)()
        frame = getattr(self.backend, "camera_frame_id", lambda: "camera")()
        header = Header(stamp=sec_to_stamp(t), frame_id=frame)
        h, w = rgb.shape[:2]
        img = Image(header=header, height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w)
        img.data = np.ascontiguousarray(rgb).tobytes()
        self.pub_image.publish(img)
        if intr is not None:
            k = np.asarray(intr[0], dtype=float).reshape(3, 3)
            pm = np.zeros((3, 4))
            pm[:, :3] = k
            self.pub_caminfo.publish(
                CameraInfo(
                    header=header,
                    width=int(intr[1]),
                    height=int(intr[2]),
                    distortion_model="plumb_bob",
                    d=[0.0] * 5,
                    k=k.reshape(-1).tolist(),
                    r=np.eye(3).reshape(-1).tolist(),
                    p=pm.reshape(-1).tolist(),
                )
            )

    def _publish_idle(self) -> None:
        # Under the lock a push start waits for: no idle sample is queued after a push's first.
        with self._idle_lock:
            if self._moving:
                return
            try:
                self._outbox.put(self._publish_sample, self.backend.sample())
            except PushPredictError as exc:
                self.get_logger().warning(f"state: {exc}", throttle_duration_sec=5.0)

    def _event(self, **fields: Any) -> None:
        """Queue a push event, in order with the samples (see :class:`Outbox`)."""
        self._outbox.put(self.pub_event.publish, String(data=json.dumps(fields)))

    def _flush(self) -> None:
        """Wait until the push's samples and events are published (before the action result)."""
        if not self._outbox.flush(_FLUSH_TIMEOUT_S):
            self.get_logger().error(
                f"publishing: {self._outbox.backlog()} messages still queued after "
                f"{_FLUSH_TIMEOUT_S:g} s (a publisher blocks); the result is sent without them"
            )

    # -- watchdog --------------------------------------------------------------------------
    def _check_watchdog(self) -> None:
        if not self._moving:
            return
        dog = self._watchdog
        dog.timeout = self.config.watchdog_timeout
        n_stalls = len(dog.stalls)
        reason = dog.check(time.monotonic())
        if len(dog.stalls) > n_stalls:
            self.get_logger().warning(
                f"watchdog: the arm driver itself was not scheduled for {dog.stalls[-1]:.1f} s "
                "(an overloaded machine?); that time is not counted as backend silence"
            )
        if reason:
            if not self._watchdog_reason:
                self._watchdog_reason = reason
                self.get_logger().error(reason + "; stopping the arm")
            self.backend.stop()

    # -- services --------------------------------------------------------------------------
    def _on_stop(self, _req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        moving = self._moving
        self.backend.stop()
        resp.success = True
        resp.message = "stopping the current push" if moving else "idle: nothing to stop"
        return resp

    def _on_reset(self, _req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        if not self._busy.acquire(blocking=False):
            resp.success, resp.message = False, "busy: a push is executing"
            return resp
        try:
            pos, quat = self.backend.reset_object()  # type: ignore[attr-defined]
            resp.success = True
            resp.message = json.dumps({"position": pos.tolist(), "orientation": quat.tolist()})
        except PushPredictError as exc:
            resp.success, resp.message = False, str(exc)
        finally:
            self._busy.release()
        return resp

    def _on_episode(self, msg: PushEpisode) -> None:
        try:
            index = int(json.loads(msg.params_json or "{}").get("episode_index", -1))
        except (ValueError, TypeError, AttributeError):
            index = -1
        with self._episode_cv:
            self._episode_index[msg.episode_id] = index
            self._episode_cv.notify_all()

    # -- the action ------------------------------------------------------------------------
    def _execute(self, goal_handle: Any) -> ExecutePush.Result:
        goal = goal_handle.request
        result = ExecutePush.Result(success=False, message="", episode_index=-1)
        if goal.frame_id not in ("", self.config.frame_id):
            result.message = (
                f"frame_id: unknown frame '{goal.frame_id}' (pushes are in '{self.config.frame_id}')"
            )
            goal_handle.abort()
            return result
        if not self._busy.acquire(blocking=False):
            result.message = "busy: another push is executing"
            goal_handle.abort()
            return result
        try:
            return self._run_push(goal_handle, goal, result)
        finally:
            self._moving = False
            self._busy.release()

    def _run_push(
        self, goal_handle: Any, goal: Any, result: ExecutePush.Result
    ) -> ExecutePush.Result:
        start = np.array([goal.start.x, goal.start.y, goal.start.z])
        end = np.array([goal.end.x, goal.end.y, goal.end.z])
        duration = float(goal.duration)
        still = self.config.still_time  # the whole push rests as long as it started with
        try:
            self.backend.check_line(start, end, duration)
        except LimitError as exc:
            result.message = f"refused: {exc}"
            self.get_logger().warning(result.message)
            goal_handle.abort()
            return result
        self._count += 1
        push_id = f"{self._session}-{self._count:04d}"
        info = self.backend.object_info() or {}
        params = {
            "push_start": start.tolist(),
            "push_end": end.tolist(),
            "duration": duration,
            "still_s": still,
            "push_id": push_id,
        }
        self._watchdog_reason = ""
        self._watchdog.start(time.monotonic())
        with self._idle_lock:
            self._moving = True
        cancel = {"requested": False}

        def feedback(progress: float, s: Sample) -> None:
            # Runs on the push thread at every backend sample: it only queues the publishing.
            self._watchdog.feed(time.monotonic())
            if progress == 0.0:
                self._event(
                    event="start",
                    push_id=push_id,
                    t=s.t,
                    object_id=info.get("object_id", ""),
                    shape=info.get("shape"),
                    params=params,
                )
            self._outbox.put(self._publish_sample, s)
            if goal_handle.is_cancel_requested and not cancel["requested"]:
                cancel["requested"] = True
                self.backend.stop()
            now = time.monotonic()
            if now - self._last_feedback >= 0.1 or progress >= 1.0:
                self._last_feedback = now
                fb = ExecutePush.Feedback(
                    progress=float(progress),
                    tip=Point(x=float(s.tip_pos[0]), y=float(s.tip_pos[1]), z=float(s.tip_pos[2])),
                )
                self._outbox.put(goal_handle.publish_feedback, fb)

        try:
            traj = self.backend.execute_line(start, end, duration, feedback, still=still)
        except PushPredictError as exc:
            self._moving = False
            self._event(
                event="end", push_id=push_id, t=self.backend.now(), completed=False, reason=str(exc)
            )
            self._flush()
            result.message = f"failed: {exc}"
            goal_handle.abort()
            return result
        self._moving = False
        t_end = traj.samples[-1].t if traj.samples else self.backend.now()
        reason = self._watchdog_reason or ("canceled" if cancel["requested"] else traj.reason)
        self._event(event="end", push_id=push_id, t=t_end, completed=traj.completed, reason=reason)
        self._flush()
        if not traj.completed:
            result.message = f"stopped: {reason or 'stop requested'}"
            if cancel["requested"]:
                goal_handle.canceled()
            else:
                goal_handle.abort()
            return result
        result.success = True
        result.episode_index = self._wait_episode(push_id)
        result.message = f"push {push_id} done" + (
            f", recorded as episode {result.episode_index}"
            if result.episode_index >= 0
            else ", not recorded"
        )
        goal_handle.succeed()
        return result

    def _wait_episode(self, push_id: str) -> int:
        deadline = time.monotonic() + self.config.episode_wait
        with self._episode_cv:
            while push_id not in self._episode_index:
                left = deadline - time.monotonic()
                if left <= 0:
                    return -1
                self._episode_cv.wait(left)
            return self._episode_index.pop(push_id)

    def close(self) -> None:
        """Stop any motion and release the backend (called before the node is destroyed)."""
        self.backend.stop()
        self._outbox.close()
        self.backend.close()


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m pushpredict_ros.arm_driver [--ros-args ...]``."""
    return C.run_node(ArmDriver, argv)


if __name__ == "__main__":
    raise SystemExit(main())
