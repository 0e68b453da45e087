"""Step-wise stepping of the MCube scene (:mod:`rig_sim.mcube`), for the hybrid on the MIT pushes.

:class:`MCubeStepEngine` is :class:`rig_sim.stepper.StepEngine` for the MCube set-up: the
same methods (``set_state``, ``set_object``, ``get_state``, ``advance``, ``settle``, and
``step_from`` of their base :class:`~rig_sim.stepper.SteppedScene`), so the hybrid's engine
(:class:`rig_sim.hybrid.PyBulletEngine`) drives either.  One engine owns one
:class:`~rig_sim.mcube.MCubeScene` (its own PyBullet DIRECT client) and reuses it for every step.
:meth:`MCubeStepEngine.advance` moves the pusher's drive target linearly between two recorded
samples, one target per physics step, exactly as :func:`rig_sim.mcube.replay_mcube` does, so a
push advanced step by step from the replay's start is that replay (tests/rig_sim/test_mcube_stepper.py).

Poses are object-frame poses ``table <- object`` (the shape's frame, as everywhere else),
velocities those of the centre of mass and the angular velocity, in the table frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.shapes import Shape
from rig_sim.mcube import MCUBE_PHYSICS, PUSHER_MAX_FORCE_N, PUSHER_RADIUS_M, MCubePhysics, MCubeScene
from rig_sim.stepper import SteppedScene, record_substeps
from rig_sim.world import PhysicsConfig

FloatArray = NDArray[np.float64]


def mcube_substeps(rate_hz: float, physics: PhysicsConfig = MCUBE_PHYSICS) -> int:
    """Physics steps per recording step at ``rate_hz`` in the MCube scene (960 Hz by default;
    :func:`~rig_sim.stepper.record_substeps`)."""
    return record_substeps(rate_hz, physics.time_step, "mcube stepper")


class MCubeStepEngine(SteppedScene):
    """The MCube scene advanced one recording step at a time (module docstring).

    Parameters
    ----------
    shape : the object's geometry (object frame).
    params : mass, friction and restitution (:class:`~rig_sim.mcube.MCubePhysics`).
    rate_hz : recording rate; one :meth:`advance` lasts ``1 / rate_hz`` s.
    pusher_radius : the rod's radius (m; the data's ``finger_radius``).
    physics : engine settings (default :data:`~rig_sim.mcube.MCUBE_PHYSICS`).
    """

    def __init__(
        self, shape: Shape, params: MCubePhysics, *, rate_hz: float, pusher_radius: float = PUSHER_RADIUS_M,
        physics: PhysicsConfig | None = None,
    ) -> None:
        ph = physics if physics is not None else MCUBE_PHYSICS
        self.n_sub = mcube_substeps(rate_hz, ph)
        self.rate_hz = float(rate_hz)
        self.physics_config = ph
        self.scene = MCubeScene(shape, params, pusher_radius=pusher_radius, physics=ph)
        self.params = params
        self._frac = np.arange(1, self.n_sub + 1, dtype=float) / self.n_sub
        body = self.scene.obj
        self.com = np.asarray(body.mass_props.com, dtype=float)

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        self.scene.close()

    # ------------------------------------------------------------ state
    def set_state(
        self, obj_pos: ArrayLike, obj_quat: ArrayLike, lin_vel: ArrayLike, ang_vel: ArrayLike,
        finger_pos: ArrayLike, finger_vel: ArrayLike,
    ) -> None:
        """Teleport the object (pose ``table <- object`` ``(3,)``, ``(4,)``; COM and angular velocity
        ``(3,)`` each, table frame) and the pusher (axis centre ``(3,)``, velocity ``(3,)``)."""
        self.set_object(obj_pos, obj_quat, lin_vel, ang_vel)
        c = self.scene.client
        fp = [float(x) for x in np.asarray(finger_pos, dtype=float).reshape(3)]
        c.resetBasePositionAndOrientation(self.scene.pusher, fp, [0.0, 0.0, 0.0, 1.0])
        c.resetBaseVelocity(self.scene.pusher, [float(x) for x in np.asarray(finger_vel, dtype=float).reshape(3)],
                            [0.0, 0.0, 0.0])
        c.changeConstraint(self.scene._cid, fp, maxForce=PUSHER_MAX_FORCE_N)

    def set_object(self, obj_pos: ArrayLike, obj_quat: ArrayLike, lin_vel: ArrayLike, ang_vel: ArrayLike) -> None:
        """Teleport the object only (pose, COM and angular velocity, table frame); the pusher keeps its state."""
        q = np.asarray(obj_quat, dtype=float).reshape(4)
        self.scene.obj.reset_pose(np.asarray(obj_pos, dtype=float).reshape(3), q / np.linalg.norm(q))
        self.scene.client.resetBaseVelocity(self.scene.obj.body,
                                            [float(x) for x in np.asarray(lin_vel, dtype=float).reshape(3)],
                                            [float(x) for x in np.asarray(ang_vel, dtype=float).reshape(3)])

    def get_state(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Object pose ``(3,)``, ``(4,)`` (object frame) and COM / angular velocity ``(3,)``, table frame."""
        raw_p, raw_q = self.scene.obj.raw_pose()
        p, q = self.scene.obj.from_inertial(np.asarray([raw_p], dtype=float), np.asarray([raw_q], dtype=float))
        lin, ang = self.scene.client.getBaseVelocity(self.scene.obj.body)
        return p[0], q[0], np.asarray(lin, dtype=float), np.asarray(ang, dtype=float)

    def advance(self, finger_from: ArrayLike, finger_to: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray,
                                                                               FloatArray]:
        """One recording step with the pusher's target moving linearly ``finger_from -> finger_to`` ``(3,)``
        (one target per physics step, as :func:`~rig_sim.mcube.replay_mcube`); returns :meth:`get_state`."""
        a = np.asarray(finger_from, dtype=float).reshape(3)
        b = np.asarray(finger_to, dtype=float).reshape(3)
        c = self.scene.client
        change, step, cid = c.changeConstraint, c.stepSimulation, self.scene._cid
        for tgt in (a + np.multiply.outer(self._frac, b - a)).tolist():
            change(cid, tgt, maxForce=PUSHER_MAX_FORCE_N)
            step()
        return self.get_state()

    def settle(self, obj_pos: ArrayLike, obj_quat: ArrayLike, finger_pos: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Place the object at rest with the pusher held at ``finger_pos`` and step until it rests (as
        :func:`~rig_sim.mcube.replay_mcube` with ``settle=True``); returns the settled pose."""
        self.set_state(obj_pos, obj_quat, np.zeros(3), np.zeros(3), finger_pos, np.zeros(3))
        self.scene.settle(self.physics_config.settle_max_steps)
        p, q, _l, _a = self.get_state()
        return p, q
