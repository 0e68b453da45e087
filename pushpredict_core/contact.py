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


def penetration_gap(shape: Shape, obj: Pose, finger: FloatArray, radius: float) -> FloatArray:
    """Signed ``r - d`` ``(K,)``: positive = depth of the finger sphere inside the object, negative = gap (m)."""
    inv = inverse(obj)
    c = qrot(inv.q, finger) + inv.p
    _s, _n, d = shape.closest_points(c)
    return radius - d


def resolve_finger(
    shape: Shape, obj_next: Pose, finger_next: FloatArray, radius: float, slack: float = 0.0
) -> tuple[Pose, FloatArray]:
    """Move penetrated objects out of the finger by the smallest table-plane translation.

    Parameters
    ----------
    obj_next : predicted object poses ``B_t+1`` ``(K, .)``, table frame.
    finger_next : ``(K, 3)`` finger-sphere centres ``A_t+1``, table frame.
    radius : the finger sphere's radius (m).
    slack : penetration left as it is (m, >= 0): an object is moved only where the sphere is
        deeper, and only until it is ``slack`` deep.

    Returns
    -------
    poses : ``(K, .)`` with each penetrated object translated along the horizontal part of
        the contact normal until the sphere is ``slack`` deep (touches the surface for 0;
        orientation unchanged; not moved where the normal is within 30 degrees of vertical).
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
    ok = (depth > slack) & (norm > 0.5)
    p = obj_next.p.copy()
    if np.any(ok):
        u = horiz[ok] / norm[ok, None]
        # moving the object by -s u moves the sphere by +s u relative to it; the normal's
        # horizontal part covers |n_h| of the depth per unit of travel
        p[ok] -= u * ((depth[ok] - slack) / norm[ok])[:, None]
    return Pose(p, obj_next.q.copy()), depth


def centre_of_mass(shape: Shape, n: int = 4000) -> FloatArray:
    """Centroid of the shape's solid ``(3,)`` (object frame; uniform density), from seeded samples."""
    return np.asarray(shape.sample_points(n, rng=np.random.default_rng(0)), dtype=np.float64).mean(axis=0)


def _inside_hull(pts: FloatArray, c: FloatArray, tol: float) -> bool:
    """Whether ``c`` ``(2,)`` lies within ``tol`` of the convex hull of ``pts`` ``(n, 2)``."""
    if pts.shape[0] == 1:
        return bool(np.linalg.norm(c - pts[0]) <= tol)
    if pts.shape[0] == 2 or np.linalg.matrix_rank(pts - pts[0], tol=1e-6) < 2:
        # a segment: distance to it
        a, b = pts[np.argmin(pts @ (pts[-1] - pts[0]))], pts[np.argmax(pts @ (pts[-1] - pts[0]))]
        ab = b - a
        s = np.clip(np.dot(c - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
        return bool(np.linalg.norm(a + s * ab - c) <= tol)
    from scipy.spatial import ConvexHull

    hull = ConvexHull(pts)
    # hull.equations: n . x + d <= 0 inside
    return bool(np.all(hull.equations[:, :2] @ c + hull.equations[:, 2] <= tol))


def unsupported(world: FloatArray, com: FloatArray, tol: float) -> NDArray[np.bool_]:
    """Which bodies cannot rest as they are: the centre of mass outside the support.

    Parameters
    ----------
    world : ``(K, P, 3)`` outline points in the table frame; ``com`` ``(K, 3)`` centres of mass.
    tol : support points lie within ``tol`` of the lowest point; the centre of mass may lie
        ``tol`` outside their convex hull.

    The test is vectorised: the centre of mass is inside the convex hull of the support
    points when, seen from it, no angular gap between consecutive points exceeds pi;
    within ``tol`` of the nearest support point or of the segment between the two extreme
    ones (a body on an edge, a cylinder on its side) counts as inside too.
    """
    z = world[..., 2]
    sup = z <= z.min(axis=1, keepdims=True) + tol
    v = world[..., :2] - com[:, None, :2]
    ang = np.where(sup, np.arctan2(v[..., 1], v[..., 0]), np.inf)
    ang = np.sort(ang, axis=1)
    n = sup.sum(axis=1)
    rows = np.arange(ang.shape[0])
    first = ang[:, 0]
    last = ang[rows, n - 1]
    gaps = np.diff(np.where(np.isfinite(ang), ang, np.nan), axis=1)
    max_gap = np.fmax(np.nanmax(np.where(np.isnan(gaps), -np.inf, gaps), axis=1, initial=-np.inf),
                      2 * np.pi - (last - first))
    inside = (n >= 3) & (max_gap < np.pi - 1e-9)
    # near the support: the nearest point, or the segment between the two farthest-apart points
    d_point = np.min(np.where(sup, np.linalg.norm(v, axis=-1), np.inf), axis=1)
    pts = world[..., :2]
    big = np.where(sup[..., None], pts, np.nan)
    lo = np.nanargmin(np.where(sup, pts[..., 0] + 1e-3 * pts[..., 1], np.inf), axis=1)
    hi = np.nanargmax(np.where(sup, pts[..., 0] + 1e-3 * pts[..., 1], -np.inf), axis=1)
    a, b = big[rows, lo], big[rows, hi]
    ab = b - a
    s = np.clip(np.sum((com[:, :2] - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-300), 0.0, 1.0)
    d_seg = np.linalg.norm(a + s[:, None] * ab - com[:, :2], axis=1)
    near = (d_point <= tol) | (d_seg <= tol)
    return ~(inside | near)


def settle_unsupported(
    shape: Shape,
    outline: FloatArray,
    com: FloatArray,
    obj_next: Pose,
    free: NDArray[np.bool_],
    max_step: float,
    support_tol: float = 1e-3,
) -> tuple[Pose, NDArray[np.bool_]]:
    """Let objects that rest on an edge or a corner with no finger contact fall towards a rest pose.

    The learned densities have almost no samples of a tipped object that the finger has
    left (on 440 clean box pushes: 50 of 66,000 steps, all of them falling), so an open-loop
    rollout that has tipped the box and then lost the finger keeps it balanced on an edge.
    A body whose centre of mass lies outside the convex hull of its lowest outline points
    (within ``support_tol`` of the lowest one) cannot stay still: it is rotated about that
    support (edge or corner) so that its centre of mass goes down, by at most ``max_step``
    radians, and not beyond the angle at which another outline point reaches the table.

    Parameters
    ----------
    outline, com : the shape's outline points ``(P, 3)`` and centre of mass ``(3,)`` (object frame).
    obj_next : predicted poses ``(K, .)``, table frame.
    free : ``(K,)`` which objects the finger does not touch (only these are settled).
    max_step : largest rotation per step (rad).

    Returns
    -------
    poses : ``(K, .)``; ``settled`` ``(K,)`` which were rotated.
    """
    p, q = obj_next.p.copy(), obj_next.q.copy()
    settled = np.zeros(p.shape[0], dtype=bool)
    cand = np.flatnonzero(free)
    if cand.size == 0:
        return Pose(p, q), settled
    world_all = p[cand, None, :] + qrot(q[cand, None, :], np.broadcast_to(outline, (cand.size, *outline.shape)))
    com_all = p[cand] + qrot(q[cand], np.broadcast_to(com, (cand.size, 3)))
    cand = cand[unsupported(world_all, com_all, support_tol)]
    for k in cand:
        world = p[k] + qrot(np.broadcast_to(q[k], (outline.shape[0], 4)), outline)
        c = p[k] + qrot(q[k], com)
        zmin = world[:, 2].min()
        sup = world[world[:, 2] <= zmin + support_tol]
        if _inside_hull(sup[:, :2], c[:2], support_tol):
            continue
        # pivot: the support point(s) nearest the centre of mass's projection
        d = np.linalg.norm(sup[:, :2] - c[:2], axis=1)
        if sup.shape[0] >= 2:
            order = np.argsort(d)
            a, b = sup[order[0]], sup[order[1]]
            axis = b - a
            axis[2] = 0.0
            if np.linalg.norm(axis) < 1e-6:
                axis = np.array([-(c - a)[1], (c - a)[0], 0.0])
        else:
            a = sup[0]
            axis = np.array([-(c - a)[1], (c - a)[0], 0.0])
        n = np.linalg.norm(axis)
        if n < 1e-9:
            continue
        axis /= n
        # sign: the rotation that lowers the centre of mass
        arm = c - a
        if np.cross(axis, arm)[2] > 0:
            axis = -axis
        # the largest angle before another outline point reaches the support plane
        best = max_step
        for ang in np.linspace(max_step / 16, max_step, 16):
            rot = _axis_angle(axis, ang)
            zz = (world - a) @ rot.T
            if np.min(zz[:, 2]) < -support_tol:
                best = ang - max_step / 16
                break
        if best <= 0:
            continue
        rot = _axis_angle(axis, best)
        from scipy.spatial.transform import Rotation

        r_new = Rotation.from_matrix(rot) * Rotation.from_quat(q[k])
        p[k] = a + rot @ (p[k] - a)
        q[k] = r_new.as_quat()
        settled[k] = True
    return Pose(p, q), settled


def _axis_angle(axis: FloatArray, angle: float) -> FloatArray:
    """Rotation matrix ``(3, 3)`` of ``angle`` rad about the unit ``axis``."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + s * k + (1 - c) * (k @ k)
