"""Replay a finger trajectory in a *nominal* rig: the physics-engine baseline.

A physics-engine predictor knows only the object's nominal geometry and mass
and tunes friction and restitution; :func:`replay` runs the recorded finger
path (finger-only mode, force-limited sphere) against an object with those
parameters, starting from a given pose, and returns the simulated object poses
at the finger's stamps.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import RECORD_HZ
from pushpredict_core.shapes import Shape
from pushpredict_core.transforms import check_positions, check_quaternions
from rig_sim.world import ObjectPhysics, WorldConfig, load_world

FloatArray = NDArray[np.float64]


def replay(
    shape: Shape,
    finger_pos: ArrayLike,
    object_pos: ArrayLike,
    object_quat: ArrayLike,
    params: ObjectPhysics,
    *,
    rate_hz: float = RECORD_HZ,
    world: WorldConfig | None = None,
    settle: bool = True,
) -> tuple[FloatArray, FloatArray]:
    """Simulate the object moved by a given finger trajectory.

    Parameters
    ----------
    shape : nominal object geometry.
    finger_pos : (T+1, 3) finger-tip centres, table frame, sampled at ``rate_hz``.
    object_pos, object_quat : (3,), (4,) initial object pose ``table <- object`` (xyzw).
    params : mass, friction (lateral, spinning, rolling), restitution, COM offset of the nominal object.
    rate_hz : sample rate of ``finger_pos``; the finger target is interpolated linearly per physics step.
    world : physics settings and finger (default world); its object properties are not used.
    settle : let the object come to rest (finger held at ``finger_pos[0]``) before replaying,
        which removes table penetration of a noisy initial pose.

    Returns
    -------
    pos (T+1, 3), quat (T+1, 4): object poses ``table <- object`` at the finger stamps.
    """
    fp = check_positions(finger_pos, "replay.finger_pos")
    if fp.ndim != 2 or fp.shape[0] < 2:
        raise ValidationError(f"replay.finger_pos: expected (T+1, 3) with T >= 1, got {fp.shape}")
    p0 = check_positions(object_pos, "replay.object_pos").reshape(3)
    q0 = check_quaternions(object_quat, "replay.object_quat", tol=1e-4).reshape(4)
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValidationError(f"replay.rate_hz must be positive, got {rate_hz}")
    world = world if world is not None else load_world()
    dt = world.physics.time_step
    sub = 1.0 / (rate_hz * dt)
    if abs(sub - round(sub)) > 1e-6:
        raise ValidationError(
            f"replay.rate_hz {rate_hz:g} does not divide the physics rate {1 / dt:g} Hz"
        )
    n_sub = round(sub)
    n = fp.shape[0]
    out_p, out_q = np.zeros((n, 3)), np.zeros((n, 4))
    raw_p, raw_q = np.zeros((n, 3)), np.zeros((n, 4))
    from rig_sim.scene import Rig  # here, not at import: loading the physics plug-in starts no engine

    with Rig(shape, params, world=world, mode="finger") as rig:
        rig.place_object(p0, q0 / np.linalg.norm(q0))
        rig.set_finger(fp[0])
        if settle:
            rig.settle()
        raw_p[0], raw_q[0] = rig.obj.raw_pose()
        change = rig.client.changeConstraint
        step = rig.client.stepSimulation
        cid, fmax = rig._cid, world.finger.max_force
        frac = np.arange(1, n_sub + 1) / n_sub
        for k in range(1, n):
            targets = (fp[k - 1] + np.multiply.outer(frac, fp[k] - fp[k - 1])).tolist()
            for tgt in targets:
                change(cid, tgt, maxForce=fmax)
                step()
            raw_p[k], raw_q[k] = rig.obj.raw_pose()
        out_p, out_q = rig.obj.from_inertial(raw_p, raw_q)
    return out_p, out_q
