"""Backend ``fake``: the rig_sim Katana-like arm (or the finger alone) in PyBullet.

The simulation steps at the world's physics rate (240 Hz) and is paced to ``speed`` times real
time (``speed = 0``: as fast as possible). Its clock (:meth:`FakeBackend.now`) starts at the
wall time of :meth:`connect`, advances with the simulated time during a motion and with the wall
clock between motions, so stamps stay monotonic whatever the speed.

The finger frame reported is the tip-sphere centre; with ``tip_orientation="table"`` (default)
its orientation is the table's (the sphere is symmetric, so predictors get the same finger
orientation the planned trajectories use); ``"link"`` reports the arm's tip link orientation.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import finger_profile
from pushpredict_ros.backends.base import (
    ArmBackend,
    FeedbackCallback,
    LimitError,
    Limits,
    Sample,
    Trajectory,
)

FloatArray = NDArray[np.float64]
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
MODES = ("arm", "finger")


class FakeBackend(ArmBackend):
    """The simulated rig with one object.

    Parameters (keyword-only)
    ----------
    object_id : a rig_sim world object (``box``, ``polyflap``, ``cylinder``, ``double_cylinder``).
    mode : ``arm`` (the 5-axis arm, IK at 60 Hz) or ``finger`` (force-limited sphere only).
    speed : simulated seconds per wall second (``0``: unpaced, as fast as possible).
    sample_hz : state samples per simulated second during a motion (feedback, recording).
    seed : seeds the object placements of :meth:`reset_object`.
    world_path : rig_sim world YAML ("" = the default world).
    camera_hz : camera frames per simulated second during motions (0: no camera).
    tip_orientation : ``table`` or ``link`` (see the module docstring).
    limits : Cartesian limits (joint limits come from the arm model).
    """

    name = "fake"

    def __init__(
        self,
        *,
        object_id: str = "box",
        mode: str = "arm",
        speed: float = 1.0,
        sample_hz: float = 30.0,
        seed: int = 0,
        world_path: str = "",
        camera_hz: float = 0.0,
        tip_orientation: str = "table",
        limits: Limits | None = None,
    ) -> None:
        super().__init__(limits=limits)
        if mode not in MODES:
            raise ValidationError(f"mode: '{mode}' unknown (expected one of {MODES})")
        if not (math.isfinite(speed) and speed >= 0):
            raise ValidationError(f"speed: must be >= 0 (0 = as fast as possible), got {speed}")
        if not (math.isfinite(sample_hz) and sample_hz > 0):
            raise ValidationError(f"sample_hz: must be > 0, got {sample_hz}")
        if not (math.isfinite(camera_hz) and camera_hz >= 0):
            raise ValidationError(f"camera_hz: must be >= 0, got {camera_hz}")
        if tip_orientation not in ("table", "link"):
            raise ValidationError(
                f"tip_orientation: '{tip_orientation}' unknown (expected 'table' or 'link')"
            )
        self.object_id = object_id
        self.mode = mode
        self.speed = float(speed)
        self.sample_hz = float(sample_hz)
        self.seed = int(seed)
        self.world_path = world_path
        self.camera_hz = float(camera_hz)
        self.tip_orientation = tip_orientation
        self._lock = threading.RLock()
        self._rig: Any = None
        self._camera: Any = None
        self._rng = np.random.default_rng(seed)
        self._idle_sim = 0.0
        self._idle_mono = 0.0
        self._busy_t: float | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        from rig_sim.dataset import varied_physics
        from rig_sim.scene import Rig
        from rig_sim.world import load_world

        world = load_world(self.world_path) if self.world_path else load_world()
        if self.object_id not in world.objects:
            raise ValidationError(
                f"object_id: unknown object '{self.object_id}' (world has {sorted(world.objects)})"
            )
        cfg = world.object(self.object_id)
        self._world = world
        self._cfg = cfg
        visual = None
        if self.camera_hz > 0:
            from rig_sim.camera import Camera, marker_visual

            self._camera = Camera(world.camera)
            visual = marker_visual(cfg.shape)
        physics = varied_physics(cfg, self._rng)
        with self._lock:
            self._rig = Rig(cfg.shape, physics, world=world, mode=self.mode, visual=visual)
            self._dt = self._rig.dt
            self._idle_sim = time.time()
            self._idle_mono = time.monotonic()
            self._reset_locked(None)

    def close(self) -> None:
        with self._lock:
            if self._rig is not None:
                self._rig.close()
                self._rig = None

    def _require(self) -> Any:
        if self._rig is None:
            raise ValidationError("fake backend: not connected (call connect() first)")
        return self._rig

    # -- clock and state -------------------------------------------------------------------
    def now(self) -> float:
        busy = self._busy_t
        if busy is not None:
            return busy
        return self._idle_sim + (time.monotonic() - self._idle_mono)

    def joint_state(self) -> tuple[list[str], FloatArray, FloatArray]:
        from rig_sim.arm import JOINT_NAMES

        with self._lock:
            rig = self._require()
            if rig.arm is None:
                return [], np.zeros(0), np.zeros(0)
            return list(JOINT_NAMES), rig.arm.joint_positions(), rig.arm.joint_velocities()

    def tip_pose(self) -> tuple[FloatArray, FloatArray]:
        with self._lock:
            p, q = self._require().finger_pose()
        return p, (IDENTITY.copy() if self.tip_orientation == "table" else q)

    def object_pose(self) -> tuple[FloatArray, FloatArray]:
        with self._lock:
            return self._require().object_pose()  # type: ignore[no-any-return]

    def object_info(self) -> dict[str, Any]:
        return {
            "object_id": self.object_id,
            "shape": self._cfg.shape.to_dict(),
            "finger_radius": self._world.finger.radius,
            "arm_base_xy": list(self._world.arm.base_xy),
        }

    def camera_intrinsics(self) -> tuple[FloatArray, int, int] | None:
        """``K`` (3, 3), width, height of the simulated camera, or None without camera."""
        if self._camera is None:
            return None
        return self._camera.intrinsics()  # type: ignore[no-any-return]

    def camera_frame_id(self) -> str:
        return "camera"

    # -- object placement ------------------------------------------------------------------
    def reset_object(
        self, pose: tuple[FloatArray, FloatArray] | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Park the finger and place the object: at ``pose`` (table frame) or, if None, at the
        protocol's nominal position with its jitter and a forward-push yaw drawn from the seed;
        then let it settle. Returns the settled pose."""
        with self._lock:
            return self._reset_locked(pose)

    def _reset_locked(
        self, pose: tuple[FloatArray, FloatArray] | None
    ) -> tuple[FloatArray, FloatArray]:
        from rig_sim.objects import resting_height
        from rig_sim.protocol import initial_yaw
        from rig_sim.scene import PARK

        rig = self._require()
        if rig.arm is not None:
            rig.park_arm()
        else:
            rig.set_finger(PARK)
        if pose is None:
            prot = self._world.protocol
            xy = np.asarray(prot.object_xy, dtype=float) + self._rng.uniform(
                -prot.object_xy_jitter, prot.object_xy_jitter, 2
            )
            yaw = initial_yaw(
                self._cfg.shape,
                "forward",
                xy,
                np.asarray(self._world.arm.base_xy, float),
                self._cfg.yaw_jitter_deg,
                self._rng,
            )
            z = resting_height(self._cfg.shape) + 0.001
            rig.place_object([xy[0], xy[1], z], Rotation.from_euler("z", yaw).as_quat())
        else:
            rig.place_object(pose[0], pose[1])
        rig.settle()
        return rig.object_pose()  # type: ignore[no-any-return]

    # -- motion ----------------------------------------------------------------------------
    def _check_joints(self, start: FloatArray, end: FloatArray, duration: float) -> None:
        with self._lock:
            rig = self._require()
            pos, quat = rig.object_pose()
            shape = self._cfg.shape
            radius = self._world.finger.radius
            inv = Rotation.from_quat(quat).inv()
            d = shape.closest_points(inv.apply(start - pos)[None])[2][0]
            if d < radius:
                raise LimitError(
                    f"workspace: start {np.round(start, 4).tolist()} is inside the object "
                    f"(tip {1e3 * (d - radius):.1f} mm from its surface)"
                )
            if rig.arm is None:
                return
            from rig_sim.arm import JOINT_NAMES, ArmError

            arm = rig.arm
            saved = arm.joint_positions()
            n = 12
            pts = start + np.linspace(0.0, 1.0, n + 1)[:, None] * (end - start)
            try:
                q = [arm.solve_reach(pts[0])]
                for p in pts[1:]:
                    q.append(arm.ik(p, seed=q[-1]))
            except ArmError as exc:
                raise LimitError(f"joint limits: {exc}") from exc
            finally:
                for j, v in zip(arm.joints, saved, strict=True):
                    rig.client.resetJointState(arm.body, j, float(v), 0.0)
            qa = np.asarray(q)
            rate = np.abs(np.diff(qa, axis=0)).max(axis=0) / (duration / n)
            worst = int(np.argmax(rate))
            if rate[worst] > self.limits.max_joint_speed:
                raise LimitError(
                    f"velocity: joint {JOINT_NAMES[worst]} would move at {rate[worst]:.2f} rad/s "
                    f"(max_joint_speed {self.limits.max_joint_speed:g} rad/s)"
                )

    def _sample_locked(self, t: float, with_image: bool) -> Sample:
        rig = self._rig
        p, q = rig.finger_pose()
        if self.tip_orientation == "table":
            q = IDENTITY.copy()
        if rig.arm is not None:
            jp, jv = rig.arm.joint_positions(), rig.arm.joint_velocities()
        else:
            jp, jv = np.zeros(0), np.zeros(0)
        op, oq = rig.object_pose()
        img = self._camera.render(rig.client) if with_image and self._camera is not None else None
        return Sample(t, p, q, jp, jv, op, oq, img)

    def _execute(
        self,
        start: FloatArray,
        end: FloatArray,
        duration: float,
        still: float,
        feedback_cb: FeedbackCallback | None,
    ) -> Trajectory:
        traj = Trajectory()
        total = duration + 2.0 * still
        with self._lock:
            rig = self._require()
            dt = self._dt
            n_phys = round(total / dt)
            every = max(1, round(1.0 / (self.sample_hz * dt)))
            img_every = (
                max(1, round(1.0 / (self.camera_hz * dt))) if self._camera is not None else 0
            )
            t0 = self.now()
            rig.set_finger(start)
            self._busy_t = t0
        wall0 = time.monotonic()
        try:
            with self._lock:
                s = self._sample_locked(t0, bool(img_every))
            traj.samples.append(s)
            if feedback_cb is not None:
                feedback_cb(0.0, s)
            i = 0
            while i < n_phys:
                if self.stop_requested():
                    traj.reason = "stopped"
                    return traj
                with self._lock:
                    # Step until the next sample instant, holding the lock for one chunk only.
                    nxt = min(n_phys, (i // every + 1) * every)
                    while i < nxt:
                        i += 1
                        rig.command_finger(finger_profile(start, end, i * dt, duration=duration, still=still))
                        rig.step()
                    t = t0 + i * dt
                    self._busy_t = t
                    img = bool(img_every) and (i % img_every < every)
                    s = self._sample_locked(t, img)
                traj.samples.append(s)
                if feedback_cb is not None:
                    feedback_cb(min(1.0, i / n_phys), s)
                if self.speed > 0:
                    lag = (i * dt) / self.speed - (time.monotonic() - wall0)
                    if lag > 0:
                        time.sleep(lag)
            traj.completed = True
            return traj
        finally:
            with self._lock:
                self._idle_sim = self._busy_t if self._busy_t is not None else self.now()
                self._idle_mono = time.monotonic()
                self._busy_t = None
