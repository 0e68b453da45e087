"""Step-wise engine stepping: set the object's state, advance one recording step, read the state.

The ``physics`` baseline replays a whole planned finger trajectory
(:func:`rig_sim.replay.replay`).  The hybrid predictor (:mod:`rig_sim.hybrid`)
needs the engine one recording step at a time, from states it did not
produce itself (a recorded pose in training, a corrected pose in a rollout):

- :meth:`StepEngine.set_state` teleports the object (object-frame pose,
  table frame) with a given linear and angular velocity (of the centre of
  mass, table frame) and the finger to ``A_t`` with the velocity of the
  planned finger motion;
- :meth:`StepEngine.advance` moves the finger's drive target linearly from
  ``A_t`` to ``A_t+1`` over the ``physics rate / record rate`` physics steps
  of one recording step (as :func:`~rig_sim.replay.replay` does) and returns
  the object's pose and velocity at its end.

One :class:`StepEngine` owns one PyBullet DIRECT client (a finger-mode
:class:`~rig_sim.scene.Rig`) and reuses its bodies for every step; friction
is changed in place (:meth:`StepEngine.set_physics`).  The record rate comes
from the caller (the episodes' rate; the rig's own is ``protocol.record_hz``
of the world file) and must divide the world's physics rate.

Velocities of recorded states are not observed; :func:`finite_difference_velocity`
estimates them from the previous and the current pose (zero at the first step).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Self

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import Shape
from rig_sim.world import ObjectPhysics, WorldConfig, load_world

FloatArray = NDArray[np.float64]


def record_substeps(rate_hz: float, time_step: float, who: str = "stepper") -> int:
    """Physics steps of ``time_step`` s per recording step at ``rate_hz``; raises (naming ``who``) unless
    the rate is in [0.1, 1000] Hz and divides the physics rate."""
    if not (isinstance(rate_hz, (int, float)) and np.isfinite(rate_hz) and 0.1 <= rate_hz <= 1000.0):
        raise ValidationError(f"{who}: rate_hz must be in [0.1, 1000] Hz, got {rate_hz!r}")
    sub = 1.0 / (rate_hz * time_step)
    if abs(sub - round(sub)) > 1e-6:
        raise ValidationError(f"{who}: rate {rate_hz:g} Hz does not divide the physics rate {1 / time_step:g} Hz")
    return round(sub)


def substeps(rate_hz: float, world: WorldConfig) -> int:
    """Physics steps per recording step at ``rate_hz`` in ``world``'s physics (:func:`record_substeps`)."""
    return record_substeps(rate_hz, world.physics.time_step)


def finite_difference_velocity(
    pos0: FloatArray, quat0: FloatArray, pos1: FloatArray, quat1: FloatArray, com: FloatArray, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Mean linear velocity of the centre of mass and angular velocity over one step ``(N, 3)`` each.

    ``pos*``, ``quat*``: object-frame poses ``table <- object`` ``(N, 3)``, ``(N, 4)`` at ``t-1`` and
    ``t``; ``com``: the centre of mass in the object frame ``(3,)``; ``dt`` the step (s).
    Both velocities are in the table frame.
    """
    r0, r1 = Rotation.from_quat(quat0), Rotation.from_quat(quat1)
    c0 = pos0 + r0.apply(com)
    c1 = pos1 + r1.apply(com)
    lin = (c1 - c0) / dt
    ang = (r1 * r0.inv()).as_rotvec() / dt
    return np.atleast_2d(lin), np.atleast_2d(ang)


class SteppedScene(ABC):
    """What the step engines share: a context manager around ``close()``, and :meth:`step_from` from
    their ``set_state`` and ``advance`` (and ``rate_hz``)."""

    rate_hz: float

    @abstractmethod
    def close(self) -> None:
        """Free the engine's physics client."""

    @abstractmethod
    def set_state(self, obj_pos: ArrayLike, obj_quat: ArrayLike, lin_vel: ArrayLike, ang_vel: ArrayLike,
                  finger_pos: ArrayLike, finger_vel: ArrayLike) -> None:
        """Teleport the object and the finger (see the engines)."""

    @abstractmethod
    def advance(self, finger_from: ArrayLike, finger_to: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray,
                                                                               FloatArray]:
        """One recording step of the finger; the object's pose and velocities at its end."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def step_from(self, obj_pos: ArrayLike, obj_quat: ArrayLike, lin_vel: ArrayLike, ang_vel: ArrayLike,
                  finger_pos: ArrayLike, finger_next: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray,
                                                                          FloatArray]:
        """``set_state`` (the finger moving at the planned velocity), then ``advance``."""
        a = np.asarray(finger_pos, dtype=float)
        b = np.asarray(finger_next, dtype=float)
        self.set_state(obj_pos, obj_quat, lin_vel, ang_vel, a, (b - a) * self.rate_hz)
        return self.advance(a, b)


class StepEngine(SteppedScene):
    """A finger-mode PyBullet rig advanced one recording step at a time (see the module docstring).

    Parameters
    ----------
    shape : nominal object geometry (object frame).
    physics : mass, friction, restitution and COM offset of the engine's object.
    rate_hz : recording rate; one :meth:`advance` lasts ``1 / rate_hz`` s.
    world : physics settings and finger (default world); its objects are not used.
    """

    def __init__(
        self, shape: Shape, physics: ObjectPhysics, *, rate_hz: float, world: WorldConfig | None = None
    ) -> None:
        self.world = world if world is not None else load_world()
        self.n_sub = substeps(rate_hz, self.world)
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        from rig_sim.scene import Rig  # PyBullet starts only when an engine is made (no banner on import)

        self.rig = Rig(shape, physics, world=self.world, mode="finger")
        self.physics = physics
        body = self.rig.obj
        self.com = np.asarray(body.mass_props.com, dtype=float)
        self._frac = np.arange(1, self.n_sub + 1, dtype=float) / self.n_sub
        self._inertial_pos = body._inertial_pos
        self._inertial_rot = body._inertial_rot

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        self.rig.close()

    def set_physics(self, physics: ObjectPhysics) -> None:
        """Change the object's friction and restitution in place (mass and COM must stay)."""
        if physics.mass != self.physics.mass or tuple(physics.com_offset) != tuple(self.physics.com_offset):
            raise ValidationError("stepper: set_physics changes friction and restitution only (mass and COM fixed)")
        self.rig.client.changeDynamics(
            self.rig.obj.body,
            -1,
            lateralFriction=physics.lateral_friction,
            spinningFriction=physics.spinning_friction,
            rollingFriction=physics.rolling_friction,
            restitution=physics.restitution,
        )
        self.physics = physics

    # ------------------------------------------------------------ state
    def set_state(
        self,
        obj_pos: ArrayLike,
        obj_quat: ArrayLike,
        lin_vel: ArrayLike,
        ang_vel: ArrayLike,
        finger_pos: ArrayLike,
        finger_vel: ArrayLike,
    ) -> None:
        """Teleport the object (pose ``table <- object`` ``(3,)``, ``(4,)``; COM velocity and angular
        velocity ``(3,)`` each, table frame) and the finger (centre ``(3,)``, velocity ``(3,)``)."""
        c = self.rig.client
        self.set_object(obj_pos, obj_quat, lin_vel, ang_vel)
        fp = np.asarray(finger_pos, dtype=float).tolist()
        c.resetBasePositionAndOrientation(self.rig.finger, fp, [0.0, 0.0, 0.0, 1.0])
        c.resetBaseVelocity(self.rig.finger, [float(x) for x in np.asarray(finger_vel, dtype=float)], [0.0, 0.0, 0.0])
        c.changeConstraint(self.rig._cid, fp, maxForce=self.world.finger.max_force)

    def set_object(self, obj_pos: ArrayLike, obj_quat: ArrayLike, lin_vel: ArrayLike, ang_vel: ArrayLike) -> None:
        """Teleport the object only (pose ``table <- object``, COM and angular velocity, table frame);
        the finger keeps its state."""
        c = self.rig.client
        q = np.asarray(obj_quat, dtype=float)
        r_obj = Rotation.from_quat(q / np.linalg.norm(q))
        p_in = np.asarray(obj_pos, dtype=float) + r_obj.apply(self._inertial_pos)
        r_in = (r_obj * self._inertial_rot).as_quat()
        c.resetBasePositionAndOrientation(self.rig.obj.body, p_in.tolist(), r_in.tolist())
        c.resetBaseVelocity(self.rig.obj.body, [float(x) for x in np.asarray(lin_vel, dtype=float)],
                            [float(x) for x in np.asarray(ang_vel, dtype=float)])

    def get_state(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Object pose ``(3,)``, ``(4,)`` (object frame) and COM / angular velocity ``(3,)``, table frame."""
        c = self.rig.client
        pos, orn = c.getBasePositionAndOrientation(self.rig.obj.body)
        lin, ang = c.getBaseVelocity(self.rig.obj.body)
        r_obj = Rotation.from_quat(orn) * self._inertial_rot.inv()
        p_obj = np.asarray(pos, dtype=float) - r_obj.apply(self._inertial_pos)
        return p_obj, r_obj.as_quat(), np.asarray(lin, dtype=float), np.asarray(ang, dtype=float)

    def advance(self, finger_from: ArrayLike, finger_to: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray,
                                                                               FloatArray]:
        """One recording step with the finger target moving linearly ``finger_from -> finger_to`` ``(3,)``;
        returns :meth:`get_state` at its end."""
        a = np.asarray(finger_from, dtype=float)
        b = np.asarray(finger_to, dtype=float)
        targets = (a + np.multiply.outer(self._frac, b - a)).tolist()
        c = self.rig.client
        change, step = c.changeConstraint, c.stepSimulation
        cid, fmax = self.rig._cid, self.world.finger.max_force
        for tgt in targets:
            change(cid, tgt, maxForce=fmax)
            step()
        return self.get_state()

    def settle(self, obj_pos: ArrayLike, obj_quat: ArrayLike, finger_pos: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Place the object at rest with the finger held at ``finger_pos`` and let it settle
        (as :func:`~rig_sim.replay.replay` does before a push); returns the settled pose."""
        self.set_state(obj_pos, obj_quat, np.zeros(3), np.zeros(3), finger_pos, np.zeros(3))
        self.rig.settle()
        p, q, _l, _a = self.get_state()
        return p, q
