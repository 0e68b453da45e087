"""Per-step inputs and targets of the learned forward models (paper Sections IV, V, VII).

Frames (paper notation): finger ``A_t``, object ``B_t``, table ``O`` (the
episodes' frame, so ``T^{I,O}`` is the identity and the table top is ``z = 0``).
All transforms are body-frame transforms ``T^{X,Y} = X^-1 Y`` (eqs. 2-4), i.e.
the pose of ``Y`` in ``X``; motions of frames fixed on a body are obtained by
the similarity transforms of eqs. 11-12.

Quasi-static inputs of one step ``t -> t+1`` (eq. 6 and eq. 10):

- global: ``T^{A_t,A_t+1}`` (finger motion), ``T^{A_t,B_t}`` (object in finger),
  ``T^{B_t,O}`` (table in object);
- agent contact: ``T^{A^l_t,A^l_t+1}`` and ``T^{A^l_t,B^l_t}``.  The finger tip
  is a sphere of radius ``finger_radius`` centred at the finger frame origin.
  ``B^l_t`` sits at the closest point ``s`` of the object surface to the sphere
  centre ``c`` (``shape.closest_points`` in the object frame), with ``z`` along
  the outward surface normal ``n``; ``A^l_t`` sits at the closest point of the
  sphere, ``c - r n``, with the same orientation.  The ``x`` axis of both is the
  object's ``z`` axis projected on the tangent plane (the object's ``x`` axis
  when the normal is within 25 degrees of the object's ``z``), so the frames
  are fixed by the object geometry.  ``A^l_t`` is then held fixed on the finger
  and ``B^l_t`` on the object for the step (eq. 11);
- environment contacts: frames ``B^{S_k}`` fixed on the object (identity
  orientation in the object frame, positions from ``shape.default_env_frames()``
  or given), each paired with ``E^{S_k}``: its projection on the table plane
  ``z = 0`` with the yaw of ``B^{S_k}``; input ``T^{E^{S_k},B^{S_k}}``.

Targets: ``T^{B_t,B_t+1}`` (global), ``T^{B^l_t,B^l_t+1}`` (agent) and
``T^{B^{S_k}_t,B^{S_k}_t+1}`` (environment), each the conjugate of the object's
body-frame motion by the local frame.

Poses are ``(p, q)`` pairs of arrays ``(..., 3)`` and ``(..., 4)`` (quaternions
``x, y, z, w``).  The small quaternion helpers below are written by hand
because scipy's ``Rotation`` only holds flat batches; these broadcast over any
leading shape, which the vectorised rollouts and the optimiser's inner loop
need.  They are checked against :mod:`pushpredict_core.transforms` in the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import Shape
from pushpredict_core.transforms import (
    PARAMETERISATIONS,
    canonical_quat,
    quat_multiply,
    rotate_vectors,
    rotation_to_euler,
)

FloatArray = NDArray[np.float64]

#: Radius (m) of the rig's finger-tip sphere: the default of the learners, the simulated rig and the
#: ROS clients (a dataset may record its own in ``params["finger_radius"]``).
DEFAULT_FINGER_RADIUS = 0.015


class Pose(NamedTuple):
    """Positions ``p`` ``(..., 3)`` and unit quaternions ``q`` ``(..., 4)`` (x, y, z, w)."""

    p: FloatArray
    q: FloatArray


# ---------------------------------------------------------------- quaternion helpers
# The Hamilton product and vector rotation broadcast over any leading shape; they are
# shared with pushpredict_core.transforms (one implementation for the whole core).
qmul = quat_multiply


def qconj(q: FloatArray) -> FloatArray:
    """Conjugate (inverse of a unit quaternion) ``(..., 4)``."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


qrot = rotate_vectors


def compose(a: Pose, b: Pose) -> Pose:
    """``a b``: the pose ``b`` (given in frame ``a``) expressed in ``a``'s parent."""
    return Pose(a.p + qrot(a.q, b.p), qmul(a.q, b.q))


def inverse(a: Pose) -> Pose:
    """Inverse pose ``a^-1``."""
    qi = qconj(a.q)
    return Pose(-qrot(qi, a.p), qi)


def relative(x: Pose, y: Pose) -> Pose:
    """Body-frame transform ``T^{X,Y} = X^-1 Y`` (eq. 4) of poses in one frame."""
    return compose(inverse(x), y)


def conjugate(motion: Pose, local: Pose) -> Pose:
    """``L^-1 M L``: a body-frame motion of a body seen from a frame ``L`` fixed on it (eq. 11)."""
    return compose(inverse(local), compose(motion, local))


def unconjugate(motion_local: Pose, local: Pose) -> Pose:
    """Inverse of :func:`conjugate`: ``L M_l L^-1``."""
    return compose(local, compose(motion_local, inverse(local)))


def yaw_of(q: FloatArray) -> FloatArray:
    """Heading ``atan2(R10, R00)`` of rotations ``(..., 4)``: the yaw of the frame's ``x`` axis."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + z * w)
    return np.arctan2(r10, r00)


def yaw_quat(yaw: FloatArray) -> FloatArray:
    """Quaternions ``(..., 4)`` of rotations by ``yaw`` about ``z``."""
    q = np.zeros((*np.shape(yaw), 4))
    q[..., 2] = np.sin(0.5 * yaw)
    q[..., 3] = np.cos(0.5 * yaw)
    return q


def frame_from_normal(normal: FloatArray) -> FloatArray:
    """Quaternions ``(N, 4)`` of frames with ``z`` along unit ``normal`` ``(N, 3)`` (object frame).

    ``x`` is the object ``z`` axis projected on the tangent plane, or the object
    ``x`` axis when ``|n_z| > cos 25 deg``.
    """
    n = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
    ref = np.zeros_like(n)
    steep = np.abs(n[..., 2]) > np.cos(np.radians(25.0))
    ref[..., 2] = np.where(steep, 0.0, 1.0)
    ref[..., 0] = np.where(steep, 1.0, 0.0)
    x = ref - np.sum(ref * n, axis=-1, keepdims=True) * n
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(n, x)
    mat = np.stack([x, y, n], axis=-1)  # columns are the axes
    return canonical_quat(Rotation.from_matrix(mat.reshape(-1, 3, 3)).as_quat().reshape(*n.shape[:-1], 4))


# ---------------------------------------------------------------- parameter vectors
def to_vectors(pose: Pose, param: str) -> FloatArray:
    """Parameter vectors ``(..., 6)`` ``[p, alpha, beta, gamma]`` or ``(..., 7)`` ``[p, q]``.

    Quaternions are canonicalised to ``w >= 0`` (kernels test both signs).
    """
    if param == "euler":
        lead = pose.p.shape[:-1]
        rot = Rotation.from_quat(pose.q.reshape(-1, 4))
        abg = rotation_to_euler(rot).reshape(*lead, 3)
        return np.concatenate([pose.p, abg], axis=-1)
    if param in ("quat", "vmf"):
        return np.concatenate([pose.p, canonical_quat(pose.q)], axis=-1)
    raise ValidationError(f"param: unknown parameterisation '{param}' (expected one of {PARAMETERISATIONS})")


def from_vectors(v: FloatArray, param: str) -> Pose:
    """Inverse of :func:`to_vectors`; quaternions are re-normalised."""
    if param == "euler":
        lead = v.shape[:-1]
        q = Rotation.from_euler("xyz", v[..., 3:6].reshape(-1, 3)).as_quat().reshape(*lead, 4)
        return Pose(v[..., :3].copy(), q)
    q = v[..., 3:7]
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-300)
    return Pose(v[..., :3].copy(), q)


# ---------------------------------------------------------------- inputs
@dataclass(frozen=True)
class StepInputs:
    """Inputs of ``N`` steps (leading shape ``(N,)``; environment arrays ``(N, K, .)``).

    Attributes
    ----------
    finger_motion : ``T^{A_t,A_t+1}``.
    object_in_finger : ``T^{A_t,B_t}``.
    table_in_object : ``T^{B_t,O}``.
    agent_motion : ``T^{A^l_t,A^l_t+1}``.
    agent_rel : ``T^{A^l_t,B^l_t}``.
    contact_in_object : ``B <- B^l_t``, the agent factor's local frame in the object frame.
    env_rel : ``T^{E^{S_k}_t,B^{S_k}_t}``, ``(N, K, 3)`` / ``(N, K, 4)``.
    gap : ``(N,)`` distance from the finger sphere to the object surface (m, negative if penetrating).
    """

    finger_motion: Pose
    object_in_finger: Pose
    table_in_object: Pose
    agent_motion: Pose
    agent_rel: Pose
    contact_in_object: Pose
    env_rel: Pose
    gap: FloatArray

    def __len__(self) -> int:
        return int(self.gap.shape[0])


def env_frames_for(shape: Shape, positions: ArrayLike | None = None) -> Pose:
    """Environment-contact frames ``B^{S_k}`` in the object frame, ``(K, 3)`` / ``(K, 4)``."""
    pos = shape.default_env_frames() if positions is None else np.asarray(positions, dtype=np.float64)
    pos = np.atleast_2d(pos)
    if pos.ndim != 2 or pos.shape[1] != 3 or not np.all(np.isfinite(pos)) or pos.shape[0] == 0:
        raise ValidationError(f"env_frames: expected finite positions (K, 3), got shape {pos.shape}")
    q = np.zeros((pos.shape[0], 4))
    q[:, 3] = 1.0
    return Pose(pos.copy(), q)


def step_inputs(
    finger: Pose,
    finger_next: Pose,
    obj: Pose,
    shape: Shape,
    env_frames: Pose,
    finger_radius: float = DEFAULT_FINGER_RADIUS,
    *,
    with_env: bool = True,
) -> StepInputs:
    """Inputs of steps ``t -> t+1`` from poses in the table frame.

    Parameters
    ----------
    finger, finger_next : finger poses ``A_t``, ``A_t+1`` (table frame), ``(N, .)``.
    obj : object poses ``B_t`` (table frame), ``(N, .)``.
    shape : object geometry (object frame).
    env_frames : ``B^{S_k}`` in the object frame, ``(K, .)`` (see :func:`env_frames_for`).
    finger_radius : radius of the finger-tip sphere (m).
    with_env : compute the environment inputs ``env_rel``; ``False`` leaves them empty
        (``(N, 0, .)``), for predictors without environment factors.
    """
    finger_motion = relative(finger, finger_next)
    object_in_finger = relative(finger, obj)
    table_in_object = inverse(obj)
    # Agent contact: finger-tip centre in the object frame.
    centre = qrot(table_in_object.q, finger.p) + table_in_object.p
    surf, normal, dist = shape.closest_points(centre)
    q_local = frame_from_normal(normal)
    contact_in_object = Pose(surf, q_local)
    finger_local_in_object = Pose(centre - finger_radius * normal, q_local)
    # A^l in the finger frame: (A^-1 B) L_A
    finger_local_in_finger = compose(object_in_finger, finger_local_in_object)
    agent_motion = conjugate(finger_motion, finger_local_in_finger)
    agent_rel = relative(finger_local_in_object, contact_in_object)
    # Environment contacts.
    n, k = len(dist), env_frames.p.shape[0]
    if with_env:
        bs = compose(Pose(obj.p[:, None, :], obj.q[:, None, :]),
                     Pose(np.broadcast_to(env_frames.p, (n, k, 3)), np.broadcast_to(env_frames.q, (n, k, 4))))
        e_p = bs.p.copy()
        e_p[..., 2] = 0.0
        env_rel = relative(Pose(e_p, yaw_quat(yaw_of(bs.q))), bs)
    else:
        env_rel = Pose(np.zeros((n, 0, 3)), np.zeros((n, 0, 4)))
    return StepInputs(finger_motion, object_in_finger, table_in_object, agent_motion, agent_rel,
                      contact_in_object, env_rel, dist - finger_radius)


def object_motion(obj: Pose, obj_next: Pose) -> Pose:
    """The object's body-frame motion ``T^{B_t,B_t+1}``."""
    return relative(obj, obj_next)


def episode_samples(
    episodes: Sequence[Episode],
    env_frames: Pose,
    finger_radius: float = DEFAULT_FINGER_RADIUS,
) -> tuple[StepInputs, Pose]:
    """Inputs and object body motions of all steps of all episodes (vectorised).

    Returns
    -------
    inputs : :class:`StepInputs` of ``N = sum_e T_e`` steps.
    motion : ``T^{B_t,B_t+1}`` ``(N, .)``.
    """
    if not episodes:
        raise ValidationError("episodes: no training episodes given")
    shape = episodes[0].shape
    fp = np.concatenate([e.finger_pos[:-1] for e in episodes])
    fq = np.concatenate([e.finger_quat[:-1] for e in episodes])
    fp1 = np.concatenate([e.finger_pos[1:] for e in episodes])
    fq1 = np.concatenate([e.finger_quat[1:] for e in episodes])
    op = np.concatenate([e.object_pos[:-1] for e in episodes])
    oq = np.concatenate([e.object_quat[:-1] for e in episodes])
    op1 = np.concatenate([e.object_pos[1:] for e in episodes])
    oq1 = np.concatenate([e.object_quat[1:] for e in episodes])
    inputs = step_inputs(Pose(fp, fq), Pose(fp1, fq1), Pose(op, oq), shape, env_frames, finger_radius)
    return inputs, object_motion(Pose(op, oq), Pose(op1, oq1))


def samples_by_shape(
    episodes: Sequence[Episode],
    env_positions: ArrayLike | None = None,
    finger_radius: float = DEFAULT_FINGER_RADIUS,
) -> list[tuple[Shape, Pose, StepInputs, Pose]]:
    """:func:`episode_samples` per object shape: ``(shape, env frames, inputs, motion)`` per group.

    Episodes of several objects (experiment S2 trains on a box and a cylinder)
    need each shape's own contacts and environment frames; ``env_positions``
    (explicit frame positions) only makes sense for a single shape.
    """
    groups: dict[str, list[Episode]] = {}
    for ep in episodes:
        groups.setdefault(ep.shape.to_json(), []).append(ep)
    if len(groups) > 1 and env_positions is not None:
        raise ValidationError("env_frames: explicit positions need episodes of a single shape")
    out = []
    n_env: int | None = None
    for eps in groups.values():
        frames = env_frames_for(eps[0].shape, env_positions)
        if n_env is not None and frames.p.shape[0] != n_env:
            raise ValidationError("env_frames: objects with different numbers of environment frames cannot be mixed")
        n_env = frames.p.shape[0]
        inputs, motion = episode_samples(eps, frames, finger_radius)
        out.append((eps[0].shape, frames, inputs, motion))
    return out


def concat_inputs(parts: Sequence[StepInputs]) -> StepInputs:
    """Concatenate step inputs along the step axis."""
    kw: dict[str, Any] = {}
    for f in fields(StepInputs):
        vals = [getattr(p, f.name) for p in parts]
        if isinstance(vals[0], Pose):
            kw[f.name] = Pose(np.concatenate([v.p for v in vals]), np.concatenate([v.q for v in vals]))
        else:
            kw[f.name] = np.concatenate(vals)
    return StepInputs(**kw)


# ---------------------------------------------------------------- factor vectors
FACTOR_INPUTS = {
    "global": ("finger_motion", "object_in_finger", "table_in_object"),
    "agent": ("agent_motion", "agent_rel"),
}


def factor_inputs(inputs: StepInputs, factor: str, param: str) -> FloatArray:
    """Stacked input vectors ``x`` ``(N, D^x * P)`` of a factor (eq. 17a).

    ``factor`` is ``global``, ``agent``, ``env<k>`` (environment contact ``k``),
    ``GA`` (global + agent, KDE-GA) or ``GAE`` (global + agent + all
    environment contacts, KDE-GAE).
    """
    if factor in FACTOR_INPUTS:
        names = FACTOR_INPUTS[factor]
        return np.concatenate([to_vectors(getattr(inputs, n), param) for n in names], axis=-1)
    if factor.startswith("env") and factor[3:].isdigit():
        k = int(factor[3:])
        return to_vectors(Pose(inputs.env_rel.p[:, k], inputs.env_rel.q[:, k]), param)
    if factor == "GA":
        return np.concatenate([factor_inputs(inputs, "global", param), factor_inputs(inputs, "agent", param)], -1)
    if factor == "GAE":
        k = inputs.env_rel.p.shape[1]
        parts = [factor_inputs(inputs, "GA", param)]
        parts += [factor_inputs(inputs, f"env{i}", param) for i in range(k)]
        return np.concatenate(parts, axis=-1)
    raise ValidationError(f"factor: unknown factor '{factor}'")


def factor_frame(inputs: StepInputs, factor: str, env_frames: Pose) -> Pose | None:
    """The factor's local frame ``G_i`` in the object frame (``None`` for the object frame itself)."""
    if factor == "agent":
        return inputs.contact_in_object
    if factor.startswith("env") and factor[3:].isdigit():
        k = int(factor[3:])
        n = len(inputs)
        return Pose(np.broadcast_to(env_frames.p[k], (n, 3)), np.broadcast_to(env_frames.q[k], (n, 4)))
    return None
