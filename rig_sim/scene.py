"""The push rig: a headless PyBullet scene with a table, one object and a finger.

Each :class:`Rig` owns its own DIRECT physics client (no module-level
pybullet state).  The finger is either

- ``mode="finger"``: the tip sphere alone, driven by a fixed constraint whose
  pivot is moved each step with a force limit (``finger.max_force``), fast for
  bulk data; or
- ``mode="arm"``: the Katana-like arm of :mod:`rig_sim.arm`, position
  controlled, with IK every ``arm.ik_every`` physics steps.

Frames: the table frame ``O`` (``z = 0`` the table surface); object poses are
those of the shape's object frame; the finger pose is the tip-sphere centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rig_sim.quiet import c_stdout_silenced

with c_stdout_silenced():
    import pybullet

from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.shapes import Shape
from rig_sim.arm import Arm
from rig_sim.bullet import direct_client
from rig_sim.objects import ObjectBody
from rig_sim.protocol import Push, finger_target, record_times
from rig_sim.world import ObjectPhysics, WorldConfig, load_world

FloatArray = NDArray[np.float64]
MODES = ("finger", "arm")
PARK = np.array([0.0, 0.0, 0.6])  # finger-only park position, far above the table


class SettleError(PushPredictError):
    """The object did not come to rest within the step limit."""


@dataclass
class Recording:
    """Arrays recorded during one trial at the record rate.

    ``stamps`` ``(T+1,)`` s; finger and true object poses ``(T+1, 3)`` /
    ``(T+1, 4)`` table frame; ``joints`` ``(T+1, 5)`` (arm mode, else empty);
    ``commanded`` ``(T+1, 3)`` commanded finger centres; ``penetration``
    ``(T+1,)`` deepest finger-object contact penetration (m, >= 0) since
    the previous record; ``images`` ``[(t, rgb)]`` when a camera was given.
    """

    stamps: FloatArray
    finger_pos: FloatArray
    finger_quat: FloatArray
    object_pos: FloatArray
    object_quat: FloatArray
    commanded: FloatArray
    penetration: FloatArray
    joints: FloatArray
    images: list[tuple[float, NDArray[np.uint8]]] = field(default_factory=list)


class Rig:
    """A push rig with one object.

    Parameters
    ----------
    shape : the object's geometry (object frame as in :mod:`pushpredict_core.shapes`).
    physics : the object's true physical properties.
    world : world configuration (default: ``rig_sim/worlds/default.yaml``).
    mode : ``finger`` (force-limited tip sphere) or ``arm`` (Katana-like arm).
    visual : PyBullet visual shape factory ``f(client) -> visual id`` for the
        object (needed only for rendering; see :mod:`rig_sim.camera`).
    """

    def __init__(
        self,
        shape: Shape,
        physics: ObjectPhysics,
        *,
        world: WorldConfig | None = None,
        mode: str = "finger",
        visual: Any = None,
    ) -> None:
        if mode not in MODES:
            raise ValidationError(f"rig mode '{mode}' unknown (expected one of {MODES})")
        self.world = world if world is not None else load_world()
        self.mode = mode
        self.shape = shape
        self.client: Any = direct_client()
        c = self.client
        ph = self.world.physics
        self.dt = ph.time_step
        c.setGravity(0.0, 0.0, -ph.gravity)
        c.setPhysicsEngineParameter(
            fixedTimeStep=ph.time_step,
            numSolverIterations=ph.solver_iterations,
            deterministicOverlappingPairs=ph.deterministic_overlapping_pairs,
            numSubSteps=0,
        )
        # table: a static slab whose top face is z = 0
        tcol = c.createCollisionShape(c.GEOM_BOX, halfExtents=[1.0, 1.0, 0.025])
        tvis = -1
        if visual is not None:
            tvis = c.createVisualShape(
                c.GEOM_BOX, halfExtents=[1.0, 1.0, 0.025], rgbaColor=[0.62, 0.5, 0.38, 1]
            )
        self.table = int(c.createMultiBody(0.0, tcol, tvis, [0.0, 0.0, -0.025]))
        c.changeDynamics(
            self.table,
            -1,
            lateralFriction=self.world.table_friction,
            restitution=1.0,
            spinningFriction=0.0,
            rollingFriction=0.0,
        )
        vid = visual(c) if visual is not None else -1
        self.obj = ObjectBody(c, shape, physics, visual=vid)
        if visual is not None and hasattr(visual, "apply"):
            visual.apply(c, self.obj.body)
        fcfg = self.world.finger
        self.arm: Arm | None = None
        self._cid = -1
        if mode == "finger":
            fcol = c.createCollisionShape(c.GEOM_SPHERE, radius=fcfg.radius)
            fvis = -1
            if visual is not None:
                fvis = c.createVisualShape(
                    c.GEOM_SPHERE, radius=fcfg.radius, rgbaColor=[0.3, 0.3, 0.32, 1]
                )
            self.finger = int(c.createMultiBody(fcfg.mass, fcol, fvis, list(PARK)))
            self._cid = int(
                c.createConstraint(
                    self.finger, -1, -1, -1, c.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(PARK)
                )
            )
            c.changeConstraint(self._cid, list(PARK), maxForce=fcfg.max_force)
            self._finger_link = -1
        else:
            self.arm = Arm(c, self.world.arm)
            self.finger = self.arm.body
            self._finger_link = self.arm.tip_link
            self.park_arm()
        c.changeDynamics(
            self.finger,
            self._finger_link,
            lateralFriction=fcfg.lateral_friction,
            restitution=fcfg.restitution,
            spinningFriction=0.0,
            rollingFriction=0.0,
        )
        self._step_count = 0

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Disconnect the physics client."""
        if getattr(self, "client", None) is not None:
            try:
                self.client.disconnect()
            except pybullet.error:
                pass
            self.client = None

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ finger
    def park_arm(self) -> None:
        """Arm mode: raise the finger well above the table (joint teleport)."""
        assert self.arm is not None
        self.arm.reset((0.0, 1.6, -0.6, -1.0, 0.0))

    def finger_pose(self) -> tuple[FloatArray, FloatArray]:
        """Tip-sphere centre ``(3,)`` and orientation ``(4,)`` xyzw, table frame."""
        if self.arm is not None:
            return self.arm.tip_pose()
        pos, orn = self.client.getBasePositionAndOrientation(self.finger)
        return np.asarray(pos, dtype=float), np.asarray(orn, dtype=float)

    def set_finger(self, pos: ArrayLike) -> None:
        """Teleport the finger (tip centre ``(3,)``) and hold it there."""
        p = np.asarray(pos, dtype=float)
        if self.arm is not None:
            self.arm.reset(self.arm.solve_reach(p))
        else:
            self.client.resetBasePositionAndOrientation(self.finger, list(p), [0, 0, 0, 1])
            self.client.resetBaseVelocity(self.finger, [0, 0, 0], [0, 0, 0])
            self.client.changeConstraint(self._cid, list(p), maxForce=self.world.finger.max_force)

    def command_finger(self, pos: ArrayLike) -> None:
        """Command the finger towards tip centre ``pos`` ``(3,)`` for the coming step(s)."""
        p = np.asarray(pos, dtype=float)
        if self.arm is not None:
            if self._step_count % self.world.arm.ik_every == 0:
                self.arm.command(self.arm.ik(p))
        else:
            self.client.changeConstraint(self._cid, list(p), maxForce=self.world.finger.max_force)

    # ------------------------------------------------------------ object
    def object_pose(self) -> tuple[FloatArray, FloatArray]:
        """Object pose ``table <- object``: ``(3,)``, ``(4,)`` xyzw."""
        return self.obj.pose()

    def place_object(self, pos: ArrayLike, quat: ArrayLike) -> None:
        """Teleport the object (object-frame pose) with zero velocity."""
        self.obj.reset_pose(np.asarray(pos, dtype=float), np.asarray(quat, dtype=float))

    def settle(
        self,
        *,
        max_steps: int | None = None,
        lin_tol: float = 1e-3,
        ang_tol: float = 1e-2,
        quiet_steps: int = 24,
    ) -> int:
        """Step until the object rests (``quiet_steps`` in a row below the tolerances); returns steps.

        Raises :class:`SettleError` after ``max_steps`` (default ``physics.settle_max_steps``).
        """
        limit = self.world.physics.settle_max_steps if max_steps is None else max_steps
        quiet = 0
        # A cylinder whose centre of mass is off its axis rocks like a pendulum with almost
        # no damping (rolling friction is tiny); damp it while settling, then restore
        # PyBullet's defaults so the push itself is undamped as before.
        body = self.obj.body
        self.client.changeDynamics(body, -1, linearDamping=2.0, angularDamping=2.0)
        try:
            for k in range(1, limit + 1):
                self.step()
                lin, ang = self.obj.velocity()
                if np.linalg.norm(lin) < lin_tol and np.linalg.norm(ang) < ang_tol:
                    quiet += 1
                    if quiet >= quiet_steps:
                        return k
                else:
                    quiet = 0
        finally:
            self.client.changeDynamics(body, -1, linearDamping=0.04, angularDamping=0.04)
        raise SettleError(f"object '{self.shape.kind}' did not settle within {limit} steps")

    def step(self) -> None:
        self.client.stepSimulation()
        self._step_count += 1

    def penetration(self) -> float:
        """Deepest current finger-object penetration (m, >= 0)."""
        pts = self.client.getContactPoints(self.obj.body, self.finger, -1, self._finger_link)
        return float(max([-cp[8] for cp in pts] + [0.0]))

    # ------------------------------------------------------------ trial
    def run_push(
        self, push: Push, *, camera: Any = None, image_hz: float | None = None
    ) -> Recording:
        """Execute one trial of the protocol (finger at ``push.start`` first) and record it.

        ``camera`` (a :class:`rig_sim.camera.Camera`) renders frames at ``image_hz``
        (default the camera's rate).
        """
        cfg = self.world.protocol
        stamps = record_times(cfg)
        n_phys = round(cfg.duration / self.dt)
        every = n_phys / (stamps.shape[0] - 1)
        if abs(every - round(every)) > 1e-9:
            raise ValidationError(
                f"world: physics rate {1 / self.dt:g} Hz is not a multiple of protocol.record_hz {cfg.record_hz:g}"
            )
        rec_every = round(every)
        img_every = 0
        if camera is not None:
            hz = image_hz if image_hz is not None else camera.fps
            img_every = max(1, round(1.0 / (hz * self.dt)))
        self.set_finger(push.start)
        self._step_count = 0
        n = stamps.shape[0]
        fp, fq = np.zeros((n, 3)), np.zeros((n, 4))
        op, oq = np.zeros((n, 3)), np.zeros((n, 4))
        cmd, pen = np.zeros((n, 3)), np.zeros(n)
        joints = np.zeros((n, 5)) if self.arm is not None else np.zeros((n, 0))
        images: list[tuple[float, NDArray[np.uint8]]] = []

        raw_pose = self.obj.raw_pose

        def record(k: int) -> None:
            fp[k], fq[k] = self.finger_pose()
            op[k], oq[k] = raw_pose()  # inertial frame; converted in one batch below
            if self.arm is not None:
                joints[k] = self.arm.joint_positions()

        record(0)
        cmd[0] = push.start
        if img_every:
            images.append((0.0, camera.render(self.client)))
        targets = finger_target(push, self.dt * np.arange(1, n_phys + 1, dtype=np.float64), cfg)
        target_lists = targets.tolist()
        contacts = self.client.getContactPoints
        step = self.client.stepSimulation
        obj_body, finger, flink = self.obj.body, self.finger, self._finger_link
        change = self.client.changeConstraint
        cid, fmax = self._cid, self.world.finger.max_force
        deepest = 0.0
        for i in range(1, n_phys + 1):
            if self.arm is None:
                change(cid, target_lists[i - 1], maxForce=fmax)  # inlined command_finger (hot loop)
            else:
                self.command_finger(targets[i - 1])
            step()
            self._step_count += 1
            for cp in contacts(obj_body, finger, -1, flink):
                if -cp[8] > deepest:
                    deepest = -cp[8]
            if i % rec_every == 0:
                k = i // rec_every
                record(k)
                cmd[k] = targets[i - 1]
                pen[k] = deepest
                deepest = 0.0
            if img_every and i % img_every == 0:
                images.append((i * self.dt, camera.render(self.client)))
        op, oq = self.obj.from_inertial(op, oq)
        return Recording(
            stamps=stamps,
            finger_pos=fp,
            finger_quat=fq,
            object_pos=op,
            object_quat=oq,
            commanded=cmd,
            penetration=pen,
            joints=joints,
            images=images,
        )
