"""Sphere tracing of the finger tip against an object: where a straight finger line first touches it.

One owner for the rig's push protocol (:func:`rig_sim.protocol.sample_push`) and the push
planner (:mod:`pushpredict_core.planner`): both put a finger-centre line through the
object's silhouette and need the first point where the tip sphere touches the surface.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.features import qconj, qrot
from pushpredict_core.shapes import Shape

FloatArray = NDArray[np.float64]


def trace_contacts(
    shape: Shape,
    obj_pos: ArrayLike,
    obj_quat: ArrayLike,
    origins: ArrayLike,
    directions: ArrayLike,
    radius: float,
    max_dist: float,
    *,
    max_iter: int = 400,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """First touch of finger spheres moving along rays ``origins + s d`` (table frame).

    Parameters
    ----------
    shape : the object's geometry; ``obj_pos`` ``(3,)`` and ``obj_quat`` ``(4,)`` (x, y, z, w) its pose.
    origins, directions : ``(N, 3)`` sphere-centre start points and unit directions (table frame).
    radius : finger-sphere radius (m); ``max_dist`` the longest travel (m).

    Returns
    -------
    contacts : ``(N, 3)`` sphere centres at first contact (table frame; where they stopped for misses).
    hit : ``(N,)`` which rays touch the object within ``max_dist``.

    The shapes' signed distance is exact outside the object, so each step of
    ``distance - radius`` cannot overshoot.
    """
    o = np.atleast_2d(np.asarray(origins, dtype=np.float64))
    d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
    p = np.asarray(obj_pos, dtype=np.float64)
    qi = np.broadcast_to(qconj(np.asarray(obj_quat, dtype=np.float64)), (o.shape[0], 4))
    o_obj = qrot(qi, o - p)
    d_obj = qrot(qi, np.broadcast_to(d, o.shape))
    s = np.zeros(o.shape[0])
    hit = np.zeros(o.shape[0], dtype=bool)
    alive = np.ones(o.shape[0], dtype=bool)
    for _ in range(max_iter):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        pts = o_obj[idx] + s[idx, None] * d_obj[idx]
        dist = shape.closest_points(pts)[2] - radius
        done = dist < 1e-5
        hit[idx[done]] = True
        alive[idx[done]] = False
        s[idx[~done]] += dist[~done]
        alive &= s <= max_dist
    return o + s[:, None] * d, hit & (s <= max_dist)
