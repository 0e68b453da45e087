"""Object shapes: geometry, point sampling and finger-tip closest points.

Every shape has an *object frame* ``B`` (the frame whose pose is reported and
predicted).  The table surface is the plane ``z = 0`` of the table frame ``O``.

- :class:`Box` ``size = (sx, sy, sz)``: frame at the box centre, axes along the edges.
- :class:`Cylinder` ``radius, length``: frame at the centre, the axis along ``x``
  (lying on its side on the table).
- :class:`Polyflap` ``side, thickness, fold_angle``: two square plates joined
  along an edge (the hinge, along ``y`` through the origin).  Plate A lies in
  ``x in [0, side], z in [0, thickness]``; plate B is plate A rotated about
  ``y`` by the fold angle (default 90 degrees: an L whose upright plate is at
  ``x in [-thickness, 0]``).
- :class:`DoubleCylinder`: two equal cylinders (axes along ``x``) side by side,
  centres at ``y = +-separation / 2``, joined rigidly.
- :class:`Mesh`: a closed triangle mesh (e.g. from an OBJ file), frame = mesh frame.

Shapes are unions of primitive *parts* (boxes and cylinders with a pose in the
object frame), except meshes.  Closest points use the exact signed distance of
each part and take the nearest part, which is exact for points outside the
object (the finger tip must be outside).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError

#: Largest object dimension (m) a shape may have (and largest mesh vertex distance from its origin).
MAX_DIMENSION = 5.0

FloatArray = NDArray[np.float64]


# ---------------------------------------------------------------- primitives
class _PosedPart:
    """The pose of a primitive part in the object frame (``centre``, ``rotvec``), shared by all parts."""

    centre: tuple[float, float, float]
    rotvec: tuple[float, float, float]

    @property
    def rot(self) -> Rotation:
        return Rotation.from_rotvec(self.rotvec)

    @cached_property
    def _frame(self) -> tuple[FloatArray, FloatArray]:
        """Rotation matrix ``(3, 3)`` and centre ``(3,)``, computed once (hot path of closest points)."""
        return self.rot.as_matrix(), np.asarray(self.centre, dtype=np.float64)

    def _to_local(self, points: FloatArray) -> FloatArray:
        r, c = self._frame
        return np.atleast_2d((np.asarray(points, dtype=np.float64) - c) @ r)

    def _to_object(self, local: FloatArray, *, vector: bool = False) -> FloatArray:
        r, c = self._frame
        out = local @ r.T
        return out if vector else out + c


@dataclass(frozen=True)
class BoxPart(_PosedPart):
    """A solid box with half extents ``half`` ``(3,)``, centred at ``centre`` and rotated by ``rot``."""

    half: tuple[float, float, float]
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)


    @property
    def volume(self) -> float:
        h = self.half
        return 8.0 * h[0] * h[1] * h[2]

    def closest(self, points: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Closest surface points ``(P, 3)``, outward normals ``(P, 3)``, signed distances ``(P,)``."""
        q = self._to_local(points)
        h = np.asarray(self.half)
        clamped = np.clip(q, -h, h)
        diff = q - clamped
        dist_out = np.linalg.norm(diff, axis=1)
        outside = dist_out > 0.0
        surf = clamped.copy()
        normal = np.zeros_like(q)
        normal[outside] = diff[outside] / dist_out[outside, None]
        sd = dist_out.copy()
        inside = ~outside
        if np.any(inside):
            qi = q[inside]
            gap = h - np.abs(qi)  # distance to each face pair
            ax = np.argmin(gap, axis=1)
            rows = np.arange(qi.shape[0])
            sign = np.where(qi[rows, ax] >= 0, 1.0, -1.0)
            si = qi.copy()
            si[rows, ax] = sign * h[ax]
            ni = np.zeros_like(qi)
            ni[rows, ax] = sign
            surf[inside] = si
            normal[inside] = ni
            sd[inside] = -gap[rows, ax]
        return self._to_object(surf), self._to_object(normal, vector=True), sd

    def sample(self, n: int, rng: np.random.Generator) -> FloatArray:
        u = rng.uniform(-1.0, 1.0, size=(n, 3)) * np.asarray(self.half)
        return np.atleast_2d(self.rot.apply(u)) + np.asarray(self.centre)

    def corners(self) -> FloatArray:
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
        return np.atleast_2d(self.rot.apply(s * np.asarray(self.half))) + np.asarray(self.centre)

    def edges(self) -> FloatArray:
        """Wireframe segments ``(12, 2, 3)``."""
        c = self.corners()
        idx = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        return np.array([[c[a], c[b]] for a, b in idx])


@dataclass(frozen=True)
class CylinderPart(_PosedPart):
    """A solid cylinder of ``radius`` and ``half_length`` along its local ``x`` axis."""

    radius: float
    half_length: float
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotvec: tuple[float, float, float] = (0.0, 0.0, 0.0)


    @property
    def volume(self) -> float:
        return math.pi * self.radius**2 * 2.0 * self.half_length

    def closest(self, points: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Closest surface points ``(P, 3)``, outward normals ``(P, 3)``, signed distances ``(P,)``."""
        q = self._to_local(points)
        r, h = self.radius, self.half_length
        x = q[:, 0]
        rho_vec = q[:, 1:]
        rho = np.linalg.norm(rho_vec, axis=1)
        # radial unit vector (arbitrary on the axis)
        safe = rho > 1e-15
        u = np.zeros_like(rho_vec)
        u[safe] = rho_vec[safe] / rho[safe, None]
        u[~safe] = np.array([0.0, 1.0])
        inside = (np.abs(x) <= h) & (rho <= r)
        surf = np.zeros_like(q)
        normal = np.zeros_like(q)
        sd = np.zeros(q.shape[0])
        out = ~inside
        if np.any(out):
            xc = np.clip(x[out], -h, h)
            rc = np.minimum(rho[out], r)
            s = np.column_stack([xc, rc[:, None] * u[out]])
            d = q[out] - s
            dn = np.linalg.norm(d, axis=1)
            surf[out] = s
            normal[out] = d / np.maximum(dn, 1e-300)[:, None]
            sd[out] = dn
        if np.any(inside):
            xi, ri, ui = x[inside], rho[inside], u[inside]
            gap_side = r - ri
            gap_cap = h - np.abs(xi)
            side = gap_side <= gap_cap
            s = np.column_stack([xi, ri[:, None] * ui])
            nrm = np.zeros_like(s)
            s[side, 1:] = r * ui[side]
            nrm[side, 1:] = ui[side]
            cap_sign = np.where(xi >= 0, 1.0, -1.0)
            s[~side, 0] = cap_sign[~side] * h
            nrm[~side, 0] = cap_sign[~side]
            surf[inside] = s
            normal[inside] = nrm
            sd[inside] = -np.minimum(gap_side, gap_cap)
        return self._to_object(surf), self._to_object(normal, vector=True), sd

    def sample(self, n: int, rng: np.random.Generator) -> FloatArray:
        rr = self.radius * np.sqrt(rng.uniform(0.0, 1.0, n))
        th = rng.uniform(0.0, 2.0 * math.pi, n)
        x = rng.uniform(-self.half_length, self.half_length, n)
        local = np.column_stack([x, rr * np.cos(th), rr * np.sin(th)])
        return np.atleast_2d(self.rot.apply(local)) + np.asarray(self.centre)

    def edges(self, segments: int = 24) -> FloatArray:
        """Wireframe segments: the two rims and four lines along the axis."""
        th = np.linspace(0.0, 2.0 * math.pi, segments + 1)
        segs = []
        for sx in (-self.half_length, self.half_length):
            ring = np.column_stack([np.full_like(th, sx), self.radius * np.cos(th), self.radius * np.sin(th)])
            segs += [[ring[i], ring[i + 1]] for i in range(segments)]
        for a in np.linspace(0.0, 2.0 * math.pi, 5)[:-1]:
            y, z = self.radius * math.cos(a), self.radius * math.sin(a)
            segs.append([[-self.half_length, y, z], [self.half_length, y, z]])
        arr = np.array(segs, dtype=float)
        flat = self.rot.apply(arr.reshape(-1, 3)) + np.asarray(self.centre)
        return flat.reshape(arr.shape)


Part = BoxPart | CylinderPart


# ---------------------------------------------------------------- shapes
@dataclass(frozen=True)
class Shape:
    """Base class: a union of parts in the object frame."""

    kind: str = field(init=False, default="shape")

    def parts(self) -> list[Part]:  # pragma: no cover - overridden
        raise ValidationError(f"shape kind '{self.kind}' has no parts")

    # -- description
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description, inverse of :func:`shape_from_dict`."""
        d: dict[str, Any] = {"kind": self.kind}
        for k, v in self.__dict__.items():
            if k != "kind" and not k.startswith("_"):  # skip cached values
                d[k] = list(v) if isinstance(v, tuple) else v
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    # -- geometry
    @cached_property
    def _parts(self) -> list[Part]:
        """The parts, built once per shape (closest points are on the rollouts' hot path)."""
        return self.parts()

    @property
    def volume(self) -> float:
        return float(sum(p.volume for p in self._parts))

    def closest_points(self, points: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Closest points on the object surface to ``points``.

        Parameters
        ----------
        points : array, shape (P, 3), object frame.

        Returns
        -------
        surface : (P, 3) closest surface points, object frame.
        normal : (P, 3) outward unit normals there.
        distance : (P,) signed distances (negative inside).
        """
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        best_s = np.zeros_like(pts)
        best_n = np.zeros_like(pts)
        best_d = np.full(pts.shape[0], np.inf)
        for part in self._parts:
            s, n, d = part.closest(pts)
            better = d < best_d
            best_s[better], best_n[better], best_d[better] = s[better], n[better], d[better]
        return best_s, best_n, best_d

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Whether points ``(P, 3)`` (object frame) are inside the solid."""
        return self.closest_points(points)[2] < 0.0

    def sample_points(self, n: int, rng: np.random.Generator | int | None = None) -> FloatArray:
        """``n`` points uniformly distributed in the solid, object frame ``(n, 3)``."""
        if n <= 0:
            raise ValidationError(f"sample_points: n must be positive, got {n}")
        gen = np.random.default_rng(rng)
        parts = self.parts()
        vols = np.array([p.volume for p in parts])
        counts = gen.multinomial(n, vols / vols.sum())
        chunks = [p.sample(int(c), gen) for p, c in zip(parts, counts, strict=True) if c > 0]
        return np.vstack(chunks)

    def edges(self) -> FloatArray:
        """Wireframe segments ``(E, 2, 3)`` in the object frame, for drawing outlines."""
        return np.concatenate([p.edges() for p in self.parts()], axis=0)

    def yaw_symmetry(self, orders: tuple[int, ...] = (8, 6, 4, 3, 2), tol: float = 1e-9) -> int:
        """The largest ``n`` of ``orders`` such that turning the solid by ``2 pi / n`` about its
        body ``z`` axis (through the frame origin) maps it onto itself; 1 if none does.

        Found, not declared: the signed distance of 400 seeded points around the solid (object
        frame) must not change under the turn by more than ``tol`` (m). A square box gives 4,
        a box with unequal sides and a cylinder lying along ``x`` give 2, a polyflap gives 1.
        A mass distribution that breaks the symmetry (an offset centre of mass) is not seen here.
        """
        lo, hi = self.bounds()
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo) + 0.01
        pts = centre + half * np.random.default_rng(0).uniform(-1.0, 1.0, (400, 3))
        d0 = self.closest_points(pts)[2]
        for n in sorted(orders, reverse=True):
            a = 2.0 * math.pi / n
            c, s = math.cos(a), math.sin(a)
            turned = pts @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # rows turned by +a
            if np.max(np.abs(self.closest_points(turned)[2] - d0)) <= tol:
                return n
        return 1

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounds (min ``(3,)``, max ``(3,)``) of the object frame."""
        e = self.edges().reshape(-1, 3)
        return e.min(axis=0), e.max(axis=0)

    def default_env_frames(self) -> FloatArray:
        """Positions ``(K, 3)`` of the default environment-contact frames ``B^{S_k}``.

        The frames sit on edges of the object (as in the paper, Section IX-B)
        and share the orientation of the object frame.
        """
        lo, hi = self.bounds()
        mid = 0.5 * (lo + hi)
        return np.array(
            [[lo[0], mid[1], lo[2]], [hi[0], mid[1], lo[2]], [mid[0], lo[1], lo[2]], [mid[0], hi[1], lo[2]]]
        )


@dataclass(frozen=True)
class Box(Shape):
    """Solid box of edge lengths ``size`` (m); frame at its centre."""

    size: tuple[float, float, float] = (0.10, 0.10, 0.15)
    kind: str = field(init=False, default="box")

    def __post_init__(self) -> None:
        _check_positive("box.size", self.size)

    def parts(self) -> list[Part]:
        return [BoxPart(half=tuple(0.5 * s for s in self.size))]  # type: ignore[arg-type]

    def default_env_frames(self) -> FloatArray:
        """The midpoints of the four bottom edges."""
        hx, hy, hz = (0.5 * s for s in self.size)
        return np.array([[hx, 0, -hz], [-hx, 0, -hz], [0, hy, -hz], [0, -hy, -hz]], dtype=float)


@dataclass(frozen=True)
class Cylinder(Shape):
    """Solid cylinder lying on its side: axis along ``x``, frame at its centre."""

    radius: float = 0.04
    length: float = 0.15
    kind: str = field(init=False, default="cylinder")

    def __post_init__(self) -> None:
        _check_positive("cylinder.radius", (self.radius,))
        _check_positive("cylinder.length", (self.length,))

    def parts(self) -> list[Part]:
        return [CylinderPart(radius=self.radius, half_length=0.5 * self.length)]

    def default_env_frames(self) -> FloatArray:
        """The two cap centres and two rim points on the axis plane."""
        h, r = 0.5 * self.length, self.radius
        return np.array([[h, 0, 0], [-h, 0, 0], [0, r, 0], [0, -r, 0]], dtype=float)


@dataclass(frozen=True)
class Polyflap(Shape):
    """Two square plates of edge ``side`` and ``thickness`` joined at ``fold_angle`` (rad)."""

    side: float = 0.10
    thickness: float = 0.005
    fold_angle: float = math.pi / 2
    kind: str = field(init=False, default="polyflap")

    def __post_init__(self) -> None:
        _check_positive("polyflap.side", (self.side,))
        _check_positive("polyflap.thickness", (self.thickness,))
        if not (0.1 < self.fold_angle < math.pi - 0.1):
            raise ValidationError(f"polyflap.fold_angle: {self.fold_angle:.3f} rad outside (0.1, pi - 0.1)")

    def parts(self) -> list[Part]:
        s, t = self.side, self.thickness
        plate_a = BoxPart(half=(s / 2, s / 2, t / 2), centre=(s / 2, 0.0, t / 2))
        # Plate B: plate A rotated about y by -fold (maps +x to (cos f, 0, sin f)).
        rot = Rotation.from_rotvec([0.0, -self.fold_angle, 0.0])
        centre_b = rot.apply(np.array([s / 2, 0.0, t / 2]))
        plate_b = BoxPart(
            half=(s / 2, s / 2, t / 2),
            centre=tuple(float(c) for c in centre_b),  # type: ignore[arg-type]
            rotvec=(0.0, -self.fold_angle, 0.0),
        )
        return [plate_a, plate_b]

    def default_env_frames(self) -> FloatArray:
        """Hinge ends and the free edge midpoints of both plates."""
        s = self.side
        far_b = Rotation.from_rotvec([0.0, -self.fold_angle, 0.0]).apply([s, 0.0, 0.0])
        return np.array([[0, s / 2, 0], [0, -s / 2, 0], [s, 0, 0], list(far_b)], dtype=float)


@dataclass(frozen=True)
class DoubleCylinder(Shape):
    """Two cylinders (axes along ``x``) joined rigidly side by side, touching at ``y = 0``."""

    radius: float = 0.04
    length: float = 0.15
    kind: str = field(init=False, default="double_cylinder")

    def __post_init__(self) -> None:
        _check_positive("double_cylinder.radius", (self.radius,))
        _check_positive("double_cylinder.length", (self.length,))

    def parts(self) -> list[Part]:
        h = 0.5 * self.length
        return [
            CylinderPart(self.radius, h, centre=(0.0, self.radius, 0.0)),
            CylinderPart(self.radius, h, centre=(0.0, -self.radius, 0.0)),
        ]

    def default_env_frames(self) -> FloatArray:
        h, r = 0.5 * self.length, self.radius
        return np.array([[h, r, 0], [-h, r, 0], [h, -r, 0], [-h, -r, 0]], dtype=float)


@dataclass(frozen=True)
class Mesh(Shape):
    """A closed triangle mesh; ``vertices`` ``(V, 3)`` and ``faces`` ``(F, 3)`` as nested tuples."""

    name: str = "mesh"
    vertices: tuple[tuple[float, float, float], ...] = ()
    faces: tuple[tuple[int, int, int], ...] = ()
    path: str = ""
    kind: str = field(init=False, default="mesh")

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        f = np.asarray(self.faces, dtype=int)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
            raise ValidationError(f"mesh '{self.name}': need at least 4 vertices (V, 3)")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
            raise ValidationError(f"mesh '{self.name}': need at least 4 triangles (F, 3)")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValidationError(f"mesh '{self.name}': face index out of range")
        if not np.all(np.isfinite(v)):
            raise ValidationError(f"mesh '{self.name}': vertices contain NaN or inf")
        if np.any(np.abs(v) > MAX_DIMENSION):
            raise ValidationError(f"mesh '{self.name}': vertices beyond {MAX_DIMENSION} m of the origin")

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "mesh",
            "name": self.name,
            "path": self.path,
            "vertices": [list(p) for p in self.vertices],
            "faces": [list(p) for p in self.faces],
        }

    @cached_property
    def _tri(self) -> FloatArray:
        v = np.asarray(self.vertices, dtype=float)
        return v[np.asarray(self.faces, dtype=int)]  # (F, 3, 3)

    @property
    def volume(self) -> float:
        t = self._tri
        return float(abs(np.einsum("fi,fi->f", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()) / 6.0)

    @cached_property
    def _bounds(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per triangle: bounding box corners ``(F, 3)`` and ``(F, 3)``, unit normal ``(F, 3)``."""
        tri = self._tri
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        return tri.min(axis=1), tri.max(axis=1), fn

    def closest_points(self, points: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Closest points on the triangles (exact), normals and signed distances.

        The sign comes from the angle-weighted pseudo-normal test simplified to the
        face normal of the nearest triangle (exact for points off edges).

        Only triangles that can hold the nearest point are tested: a triangle is no nearer
        than its bounding box, and the nearest point is no farther than the nearest point
        on the few triangles of nearest boxes, so triangles whose box is farther than that
        are skipped.  The result is that of testing every triangle (the candidates keep the
        triangles' order, so ties go to the same one).
        """
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        tri = self._tri
        lo_f, hi_f, fn = self._bounds
        n_f = tri.shape[0]
        k = min(8, n_f)
        surf = np.empty_like(pts)
        j = np.empty(pts.shape[0], dtype=np.int64)
        step = max(1, 100_000 // n_f)  # points per block: (block, F) arrays under a megabyte
        for lo in range(0, pts.shape[0], step):
            p = pts[lo : lo + step]
            gap = np.maximum(np.maximum(lo_f[None] - p[:, None, :], p[:, None, :] - hi_f[None]), 0.0)
            lower2 = np.einsum("pfi,pfi->pf", gap, gap)  # (B, F) squared distance to each box
            near = np.argpartition(lower2, k - 1, axis=1)[:, :k] if k < n_f else np.broadcast_to(
                np.arange(n_f), (p.shape[0], n_f))
            t = tri[near]  # (B, k, 3, 3)
            cp_near = closest_triangle_points(p[:, None, :], t[..., 0, :], t[..., 1, :], t[..., 2, :])
            upper2 = np.min(np.sum((cp_near - p[:, None, :]) ** 2, axis=2), axis=1)
            rows, faces = np.nonzero(lower2 <= upper2[:, None] * (1 + 1e-9) + 1e-18)  # sorted by row, face
            t = tri[faces]
            cp = closest_triangle_points(p[rows], t[:, 0], t[:, 1], t[:, 2])  # (pairs, 3)
            d2 = np.sum((cp - p[rows]) ** 2, axis=1)
            # per point, the first candidate of smallest distance (as np.argmin over all triangles)
            order = np.lexsort((np.arange(len(rows)), d2, rows))
            first = order[np.r_[True, rows[order][1:] != rows[order][:-1]]]
            surf[lo : lo + step] = cp[first]
            j[lo : lo + step] = faces[first]
        diff = pts - surf
        dist = np.sqrt(np.sum(diff**2, axis=1))
        sign = np.where(np.einsum("pi,pi->p", diff, fn[j]) < 0.0, -1.0, 1.0)
        normal = np.where(dist[:, None] > 1e-12, sign[:, None] * diff / np.maximum(dist, 1e-300)[:, None], fn[j])
        return surf, normal, sign * dist

    def sample_points(self, n: int, rng: np.random.Generator | int | None = None) -> FloatArray:
        """``n`` points uniform in the solid.

        A mesh that is star-shaped about its centroid (every triangle faces away
        from it, true of the convex objects of the MIT sample) is cut into
        tetrahedra (centroid, triangle); a tetrahedron is drawn with probability
        proportional to its volume and a point uniformly inside it.  Other
        meshes fall back to rejection sampling from the bounding box.
        """
        if n <= 0:
            raise ValidationError(f"sample_points: n must be positive, got {n}")
        gen = np.random.default_rng(rng)
        tri = self._tri
        centre = np.asarray(self.vertices).mean(axis=0)
        a, b, c = tri[:, 0] - centre, tri[:, 1] - centre, tri[:, 2] - centre
        vol = np.einsum("fi,fi->f", a, np.cross(b, c)) / 6.0
        if np.all(vol >= -1e-15):
            k = gen.choice(len(vol), size=n, p=vol / vol.sum())
            # uniform barycentric coordinates in a tetrahedron: sorted uniforms' gaps
            u = np.sort(gen.uniform(size=(n, 3)), axis=1)
            w = np.column_stack([u[:, 0], u[:, 1] - u[:, 0], u[:, 2] - u[:, 1]])
            return centre + w[:, :1] * a[k] + w[:, 1:2] * b[k] + w[:, 2:3] * c[k]
        v = np.asarray(self.vertices)
        lo, hi = v.min(axis=0), v.max(axis=0)
        out: list[FloatArray] = []
        have = 0
        for _ in range(1000):
            cand = gen.uniform(lo, hi, size=(max(4 * n, 64), 3))
            keep = cand[self.contains(cand)]
            out.append(keep)
            have += keep.shape[0]
            if have >= n:
                return np.vstack(out)[:n]
        raise ValidationError(f"mesh '{self.name}': could not sample interior points (not closed?)")

    def edges(self) -> FloatArray:
        """Feature edges (dihedral angle over 20 degrees, or boundary) ``(E, 2, 3)``."""
        tri = np.asarray(self.faces, dtype=int)
        v = np.asarray(self.vertices)
        fn = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        edge_faces: dict[tuple[int, int], list[int]] = {}
        for fi, (a, b, c) in enumerate(tri):
            for e in ((a, b), (b, c), (c, a)):
                edge_faces.setdefault((min(e), max(e)), []).append(fi)
        segs = []
        cos_thr = math.cos(math.radians(20.0))
        for (a, b), fs in edge_faces.items():
            if len(fs) != 2 or float(fn[fs[0]] @ fn[fs[1]]) < cos_thr:
                segs.append([v[a], v[b]])
        return np.array(segs, dtype=float).reshape(-1, 2, 3)

    def default_env_frames(self) -> FloatArray:
        """The extreme points of the mesh's bottom face along ``+-x`` and ``+-y``."""
        v = np.asarray(self.vertices)
        zmin = v[:, 2].min()
        bottom = v[np.abs(v[:, 2] - zmin) < 1e-6 + 1e-3 * np.ptp(v[:, 2])]
        picks = [
            bottom[np.argmax(bottom[:, 0])],
            bottom[np.argmin(bottom[:, 0])],
            bottom[np.argmax(bottom[:, 1])],
            bottom[np.argmin(bottom[:, 1])],
        ]
        return np.array(picks, dtype=float)


# ---------------------------------------------------------------- helpers
def _check_positive(name: str, values: tuple[float, ...]) -> None:
    for v in values:
        if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= MAX_DIMENSION):
            raise ValidationError(f"{name}: must be in (0, {MAX_DIMENSION}] m, got {values}")


def closest_point_on_triangles(points: FloatArray, tri: FloatArray) -> FloatArray:
    """Closest points on each triangle to each point (Ericson, Real-Time Collision Detection, 5.1.5).

    Parameters
    ----------
    points : (P, 3)
    tri : (F, 3, 3) triangle vertices.

    Returns
    -------
    (P, F, 3) closest points.

    Written by hand (vectorised over points and triangles): scipy offers no
    point-triangle distance.
    """
    return closest_triangle_points(points[:, None, :], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])


def closest_triangle_points(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """Closest points to ``p`` on triangles ``(a, b, c)``; all ``(..., 3)``, broadcast together
    (:func:`closest_point_on_triangles` for every pair, :meth:`Mesh.closest_points` for chosen pairs)."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.sum(ab * ap, -1)
    d2 = np.sum(ac * ap, -1)
    bp = p - b
    d3 = np.sum(ab * bp, -1)
    d4 = np.sum(ac * bp, -1)
    cpv = p - c
    d5 = np.sum(ab * cpv, -1)
    d6 = np.sum(ac * cpv, -1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-300, 1e-300, denom)
    v = vb / denom
    w = vc / denom
    res = a + ab * v[..., None] + ac * w[..., None]  # interior
    # Regions, applied from least to most specific so the last assignment wins.
    with np.errstate(divide="ignore", invalid="ignore"):
        # edge BC
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        wbc = (d4 - d3) / np.where(m, (d4 - d3) + (d5 - d6), 1.0)
        res = np.where(m[..., None], b + (c - b) * wbc[..., None], res)
        # edge AC
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        wac = d2 / np.where(m, d2 - d6, 1.0)
        res = np.where(m[..., None], a + ac * wac[..., None], res)
        # edge AB
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        vab = d1 / np.where(m, d1 - d3, 1.0)
        res = np.where(m[..., None], a + ab * vab[..., None], res)
    # vertex regions
    res = np.where(((d6 >= 0) & (d5 <= d6))[..., None], np.broadcast_to(c, res.shape), res)
    res = np.where(((d3 >= 0) & (d4 <= d3))[..., None], np.broadcast_to(b, res.shape), res)
    res = np.where(((d1 <= 0) & (d2 <= 0))[..., None], np.broadcast_to(a, res.shape), res)
    return res


def load_obj(path: str | Path, name: str | None = None, scale: float = 1.0) -> Mesh:
    """Load a triangle mesh from a Wavefront OBJ file (``v`` and ``f`` records).

    Polygons with more than three vertices are fanned into triangles.  A tiny
    parser is written here because only vertices and faces are needed.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValidationError(f"mesh file {p}: cannot read ({exc.strerror})") from exc
    verts: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        try:
            if tok[0] == "v":
                verts.append((float(tok[1]) * scale, float(tok[2]) * scale, float(tok[3]) * scale))
            elif tok[0] == "f":
                idx = [int(t.split("/")[0]) for t in tok[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                for k in range(1, len(idx) - 1):
                    faces.append((idx[0], idx[k], idx[k + 1]))
        except (ValueError, IndexError) as exc:
            raise ValidationError(f"mesh file {p}: malformed line {lineno}: {line.strip()!r}") from exc
    return Mesh(name=name or p.stem, vertices=tuple(verts), faces=tuple(faces), path=str(p))


SHAPE_KINDS = ("box", "cylinder", "polyflap", "double_cylinder", "mesh")


def shape_from_dict(d: dict[str, Any]) -> Shape:
    """Rebuild a shape from :meth:`Shape.to_dict` output; unknown kinds raise ValidationError."""
    if not isinstance(d, dict) or "kind" not in d:
        raise ValidationError("shape: expected a JSON object with a 'kind' field")
    kind = d["kind"]
    args = {k: v for k, v in d.items() if k != "kind"}
    try:
        if kind == "box":
            return Box(size=tuple(float(s) for s in args.get("size", (0.1, 0.1, 0.15))))  # type: ignore[arg-type]
        if kind == "cylinder":
            return Cylinder(**{k: float(v) for k, v in args.items()})
        if kind == "polyflap":
            return Polyflap(**{k: float(v) for k, v in args.items()})
        if kind == "double_cylinder":
            return DoubleCylinder(**{k: float(v) for k, v in args.items()})
        if kind == "mesh":
            return Mesh(
                name=str(args.get("name", "mesh")),
                vertices=tuple(tuple(map(float, v)) for v in args["vertices"]),  # type: ignore[misc]
                faces=tuple(tuple(map(int, f)) for f in args["faces"]),  # type: ignore[misc]
                path=str(args.get("path", "")),
            )
    except (TypeError, KeyError) as exc:
        raise ValidationError(f"shape '{kind}': bad parameters {sorted(args)} ({exc})") from exc
    raise ValidationError(f"unknown object shape kind '{kind}' (expected one of {SHAPE_KINDS})")


def shape_from_json(text: str) -> Shape:
    try:
        return shape_from_dict(json.loads(text))
    except json.JSONDecodeError as exc:
        raise ValidationError(f"shape: invalid JSON ({exc.msg})") from exc


def default_shape(object_id: str) -> Shape:
    """The default shape of a named rig object (``polyflap``, ``box``, ``cylinder``, ``double_cylinder``)."""
    table: dict[str, Shape] = {
        "polyflap": Polyflap(),
        "box": Box(),
        "cylinder": Cylinder(),
        "double_cylinder": DoubleCylinder(),
    }
    if object_id not in table:
        raise ValidationError(f"unknown object '{object_id}' (expected one of {sorted(table)})")
    return table[object_id]
