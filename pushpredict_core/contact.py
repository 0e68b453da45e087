"""Contact consistency of predicted object motions (an addition beyond the paper).

The learned densities never saw a finger inside the object or an object inside
the table, so nothing in their product penalises such candidates, and in an
open-loop rollout the finger can sink centimetres into the predicted object.
This module scores candidate motions by how deep they leave

- the finger sphere inside the object: ``max(0, r - d)``, ``d`` the signed
  distance of the sphere centre ``A_t+1`` to the surface of the object at its
  candidate pose ``B_t m`` (from :meth:`Shape.closest_points`);
- the object inside the table: how far the lowest of the shape's outline
  points (its edge end points) lies below ``z = 0``;

and resolves what is left after the optimiser by the smallest translation of
the object in the table plane along the contact normal (the finger slides
along the face; it does not shove the object along its own path).

Frames: candidate motions ``m = T^{B_t,B_t+1}`` are body-frame motions of the
object; finger positions are in the table frame ``O`` unless said otherwise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.features import Pose, compose, inverse, qconj, qrot
from pushpredict_core.shapes import Shape

FloatArray = NDArray[np.float64]


def outline_points(shape: Shape) -> FloatArray:
    """The distinct end points of the shape's edge segments ``(P, 3)``, object frame."""
    pts = np.asarray(shape.edges(), dtype=np.float64).reshape(-1, 3)
    return np.unique(np.round(pts, 9), axis=0)


def finger_depth(shape: Shape, centre_in_object: FloatArray, radius: float) -> FloatArray:
    """Penetration ``max(0, r - d)`` of spheres with centres ``(..., 3)`` (object frame) -> ``(...)``."""
    c = np.asarray(centre_in_object, dtype=np.float64)
    _s, _n, d = shape.closest_points(c.reshape(-1, 3))
    return np.maximum(radius - d, 0.0).reshape(c.shape[:-1])


def candidate_depths(
    shape: Shape,
    outline: FloatArray,
    obj: Pose,
    finger_next: FloatArray,
    motion: Pose,
    radius: float,
) -> tuple[FloatArray, FloatArray]:
    """Finger and table penetration of candidate motions.

    Parameters
    ----------
    shape : object geometry; ``outline`` its :func:`outline_points` ``(P, 3)``.
    obj : current object poses ``B_t`` ``(K, .)``, table frame.
    finger_next : ``(K, 3)`` next finger-sphere centres ``A_t+1``, table frame.
    motion : candidate body motions ``(K, n, .)``.
    radius : finger-sphere radius (m).

    Returns
    -------
    finger : ``(K, n)`` depth of the sphere in the object at ``B_t m`` (m).
    table : ``(K, n)`` depth of the object's lowest outline point below ``z = 0`` (m).
    """
    inv = inverse(obj)
    c = qrot(inv.q, finger_next) + inv.p  # A_t+1 in B_t, (K, 3)
    # in B_t+1 = B_t m: m^-1 c
    cq = qconj(motion.q)
    c_new = qrot(cq, c[:, None, :] - motion.p)
    fd = finger_depth(shape, c_new, radius)
    nxt = compose(Pose(obj.p[:, None, :], obj.q[:, None, :]), motion)  # (K, n)
    pts = np.broadcast_to(outline, (*nxt.p.shape[:-1], *outline.shape))
    z = nxt.p[..., None, 2] + qrot(nxt.q[..., None, :], pts)[..., 2]
    td = np.maximum(-z.min(axis=-1), 0.0)
    return fd, td


def resolve_finger(shape: Shape, obj_next: Pose, finger_next: FloatArray, radius: float) -> tuple[Pose, FloatArray]:
    """Move penetrated objects out of the finger by the smallest table-plane translation.

    Parameters
    ----------
    obj_next : predicted object poses ``B_t+1`` ``(K, .)``, table frame.
    finger_next : ``(K, 3)`` finger-sphere centres ``A_t+1``, table frame.

    Returns
    -------
    poses : ``(K, .)`` with each penetrated object translated along the horizontal part of
        the contact normal until the sphere touches the surface (orientation unchanged; not
        moved where the normal is within 30 degrees of vertical).
    depth : ``(K,)`` penetration before the correction (m).
    """
    inv = inverse(obj_next)
    c = qrot(inv.q, finger_next) + inv.p
    _s, n_obj, d = shape.closest_points(c)
    depth = np.maximum(radius - d, 0.0)
    n_table = qrot(obj_next.q, n_obj)
    horiz = n_table.copy()
    horiz[:, 2] = 0.0
    norm = np.linalg.norm(horiz, axis=1)
    ok = (depth > 0) & (norm > 0.5)
    p = obj_next.p.copy()
    if np.any(ok):
        u = horiz[ok] / norm[ok, None]
        # moving the object by -s u moves the sphere by +s u relative to it; the normal's
        # horizontal part covers |n_h| of the depth per unit of travel
        p[ok] -= u * (depth[ok] / norm[ok])[:, None]
    return Pose(p, obj_next.q.copy()), depth
