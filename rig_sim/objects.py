"""PyBullet bodies built from the core shapes, with explicit mass properties.

PyBullet reports (and resets) a body's *inertial* frame: its centre of mass
with the principal axes.  :class:`ObjectBody` converts to and from the
shape's *object frame* ``B`` (see :mod:`pushpredict_core.shapes`) with the
local inertial frame of :func:`getDynamicsInfo`, so every pose it returns is
``table <- object`` (positions ``(3,)`` m, quaternions ``(4,)`` xyzw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import BoxPart, CylinderPart, Mesh, Shape
from rig_sim.world import ObjectPhysics

FloatArray = NDArray[np.float64]

# Rotation taking a PyBullet cylinder (axis z) to a core cylinder part (axis x).
_CYL_Z_TO_X = Rotation.from_rotvec([0.0, math.pi / 2, 0.0])


@dataclass(frozen=True)
class MassProperties:
    """Mass, centre of mass ``com`` ``(3,)`` and inertia ``(3, 3)`` about it, object frame.

    ``principal_quat`` ``(4,)`` rotates the principal axes into the object
    frame; ``principal_moments`` ``(3,)`` are the moments about them.
    """

    mass: float
    com: FloatArray
    inertia: FloatArray
    principal_quat: FloatArray
    principal_moments: FloatArray


def _part_inertia(part: BoxPart | CylinderPart, m: float) -> FloatArray:
    """Inertia ``(3, 3)`` of a solid part of mass ``m`` about its centre, object-frame axes."""
    if isinstance(part, BoxPart):
        a, b, c = (2.0 * h for h in part.half)
        local = m / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    else:
        r, length = part.radius, 2.0 * part.half_length
        iyy = m * (3.0 * r * r + length * length) / 12.0
        local = np.diag([0.5 * m * r * r, iyy, iyy])
    rot = part.rot.as_matrix()
    return np.asarray(rot @ local @ rot.T, dtype=np.float64)


def _mesh_mass_properties(mesh: Mesh, mass: float) -> tuple[FloatArray, FloatArray]:
    """Centroid ``(3,)`` and inertia about it ``(3, 3)`` of a closed uniform-density mesh.

    Signed tetrahedra from the origin (the standard divergence-theorem sums);
    written here because numpy/scipy offer no mesh inertia.
    """
    tri = np.asarray(mesh.vertices, dtype=float)[np.asarray(mesh.faces, dtype=int)]  # (F, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    vol6 = np.einsum("fi,fi->f", a, np.cross(b, c))  # 6 x signed volumes
    vol = vol6.sum() / 6.0
    if abs(vol) < 1e-12:
        raise ValidationError(f"mesh '{mesh.name}': zero volume, cannot compute inertia")
    centroid = ((a + b + c) * vol6[:, None]).sum(axis=0) / (24.0 * vol)
    # second moments  integral x_i x_j dV over each tetrahedron (0, a, b, c)
    s = np.zeros((3, 3))
    for f in range(tri.shape[0]):
        v = tri[f]
        tot = v.sum(axis=0)
        s += (
            vol6[f]
            / 120.0
            * (
                np.outer(v[0], v[0])
                + np.outer(v[1], v[1])
                + np.outer(v[2], v[2])
                + np.outer(tot, tot)
            )
        )
    density = mass / vol
    second = density * s - mass * np.outer(centroid, centroid)  # about the centroid
    inertia = np.trace(second) * np.eye(3) - second
    return centroid, inertia


def mass_properties(
    shape: Shape, mass: float, com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> MassProperties:
    """Mass properties of ``shape`` with uniform density, centre of mass moved by ``com_offset``.

    The inertia is that of the uniform solid about its centroid, kept when the
    centre of mass is offset (an offset of a few mm models uneven density; the
    inertia change is second order).
    """
    if not (mass > 0 and math.isfinite(mass)):
        raise ValidationError(f"object mass must be positive, got {mass}")
    if isinstance(shape, Mesh):
        centroid, inertia = _mesh_mass_properties(shape, mass)
    else:
        parts = shape.parts()
        vols = np.array([p.volume for p in parts])
        masses = mass * vols / vols.sum()
        centres = np.array([p.centre for p in parts], dtype=float)
        centroid = (masses[:, None] * centres).sum(axis=0) / mass
        inertia = np.zeros((3, 3))
        for p, m, c in zip(parts, masses, centres, strict=True):
            d = c - centroid
            inertia += _part_inertia(p, float(m)) + m * (d @ d * np.eye(3) - np.outer(d, d))
    inertia = 0.5 * (inertia + inertia.T)
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1.0
    return MassProperties(
        mass=float(mass),
        com=centroid + np.asarray(com_offset, dtype=float),
        inertia=inertia,
        principal_quat=Rotation.from_matrix(axes).as_quat(),
        principal_moments=moments,
    )


def collision_shape(client: Any, shape: Shape) -> int:
    """A PyBullet collision shape (compound of primitives, or a convex hull of a mesh), object frame."""
    if isinstance(shape, Mesh):
        sid = client.createCollisionShape(
            client.GEOM_MESH, vertices=[list(v) for v in shape.vertices]
        )
    else:
        types, radii, halves, lengths, poss, orns = [], [], [], [], [], []
        for part in shape.parts():
            poss.append(list(part.centre))
            if isinstance(part, BoxPart):
                types.append(client.GEOM_BOX)
                halves.append(list(part.half))
                radii.append(0.0)
                lengths.append(0.0)
                orns.append(list(part.rot.as_quat()))
            else:
                types.append(client.GEOM_CYLINDER)
                halves.append([0.0, 0.0, 0.0])
                radii.append(part.radius)
                lengths.append(2.0 * part.half_length)
                orns.append(list((part.rot * _CYL_Z_TO_X).as_quat()))
        sid = client.createCollisionShapeArray(
            shapeTypes=types,
            radii=radii,
            halfExtents=halves,
            lengths=lengths,
            collisionFramePositions=poss,
            collisionFrameOrientations=orns,
        )
    if sid < 0:
        raise ValidationError(f"PyBullet could not create a collision shape for '{shape.kind}'")
    return int(sid)


class ObjectBody:
    """A dynamic object in a PyBullet client; poses in the object frame of its shape.

    Parameters
    ----------
    client : a ``BulletClient``.
    shape : the object's geometry.
    physics : true mass, centre-of-mass offset, friction and restitution.
    visual : PyBullet visual shape id, or -1 for none (no rendering needed).
    collision : PyBullet collision shape id (object frame) to use instead of
        :func:`collision_shape` of ``shape`` (the mass properties stay ``shape``'s).
    """

    def __init__(
        self, client: Any, shape: Shape, physics: ObjectPhysics, *, visual: int = -1, collision: int | None = None
    ) -> None:
        self.client = client
        self.shape = shape
        self.physics = physics
        self.mass_props = mass_properties(shape, physics.mass, physics.com_offset)
        mp = self.mass_props
        col = collision_shape(client, shape) if collision is None else collision
        self.body = int(
            client.createMultiBody(
                baseMass=mp.mass,
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=visual,
                basePosition=[0.0, 0.0, 1.0],
                baseOrientation=[0.0, 0.0, 0.0, 1.0],
                baseInertialFramePosition=list(mp.com),
                baseInertialFrameOrientation=list(mp.principal_quat),
            )
        )
        if self.body < 0:
            raise ValidationError(f"PyBullet could not create the body of '{shape.kind}'")
        client.changeDynamics(
            self.body,
            -1,
            localInertiaDiagonal=list(mp.principal_moments),
            lateralFriction=physics.lateral_friction,
            spinningFriction=physics.spinning_friction,
            rollingFriction=physics.rolling_friction,
            restitution=physics.restitution,
        )
        info = client.getDynamicsInfo(self.body, -1)
        # link (object frame) <- inertial frame, as PyBullet stores it
        self._inertial_pos = np.asarray(info[3], dtype=float)
        self._inertial_rot = Rotation.from_quat(info[4])

    def pose(self) -> tuple[FloatArray, FloatArray]:
        """Object pose ``table <- object``: position ``(3,)``, quaternion ``(4,)`` xyzw."""
        pos, orn = self.client.getBasePositionAndOrientation(self.body)
        p, q = self.from_inertial(np.asarray([pos], dtype=float), np.asarray([orn], dtype=float))
        return p[0], q[0]

    def raw_pose(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """PyBullet's inertial-frame pose (centre of mass, principal axes), as returned."""
        pos, orn = self.client.getBasePositionAndOrientation(self.body)
        return pos, orn

    def from_inertial(self, pos: FloatArray, quat: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Convert inertial-frame poses ``(N, 3)``, ``(N, 4)`` to object-frame poses ``table <- object``."""
        r_obj = Rotation.from_quat(quat) * self._inertial_rot.inv()
        p_obj = np.asarray(pos, dtype=float) - r_obj.apply(self._inertial_pos)
        return np.atleast_2d(p_obj), np.atleast_2d(r_obj.as_quat())

    def reset_pose(self, pos: FloatArray, quat: FloatArray) -> None:
        """Teleport the object (object-frame pose ``table <- object``) and zero its velocity."""
        r_obj = Rotation.from_quat(quat)
        p_in = np.asarray(pos, dtype=float) + r_obj.apply(self._inertial_pos)
        r_in = r_obj * self._inertial_rot
        self.client.resetBasePositionAndOrientation(self.body, list(p_in), list(r_in.as_quat()))
        self.client.resetBaseVelocity(self.body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])

    def velocity(self) -> tuple[FloatArray, FloatArray]:
        """Linear ``(3,)`` (of the centre of mass) and angular ``(3,)`` velocity, table frame."""
        lin, ang = self.client.getBaseVelocity(self.body)
        return np.asarray(lin, dtype=float), np.asarray(ang, dtype=float)


def resting_height(shape: Shape) -> float:
    """Height of the object-frame origin when the shape rests upright (identity roll/pitch) on the table."""
    lo, _ = shape.bounds()
    return float(-lo[2])
