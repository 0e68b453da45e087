"""Batched rigid-body transforms in SE(3) with named frames.

Conventions
-----------
A :class:`Transform` named ``parent <- child`` holds the pose of frame
``child`` expressed in frame ``parent``: it maps a point given in ``child``
coordinates to ``parent`` coordinates, ``p_parent = R @ p_child + t``
(pytransform3d's ``child2parent``).  Names such as ``object_in_table`` follow
this convention.

Composition ``a @ b`` requires ``a.child == b.parent`` and gives
``a.parent <- b.child``.  The inverse swaps the two names.

Quaternions are unit quaternions in scipy's scalar-last order ``(x, y, z, w)``
everywhere in pushpredict (also in bags, following geometry_msgs).

Paper notation (Kopicki et al., Section III).  With poses ``X = T^{I,X}`` and
``Y = T^{I,Y}`` of two frames in an inertial frame ``I``, the inertial-frame
motion is ``T_in^{X,Y} = Y X^-1`` (eq. 1) and the body-frame motion obtained by
the similarity transform (eq. 4) is ``T^{X,Y} = X^-1 T_in^{X,Y} X = X^-1 Y``:
the body-frame transform is the pose of ``Y`` in ``X``.  :func:`relative`,
:func:`to_body` and :func:`to_inertial` implement eqs. 2-4 and 11-12.

All rotation maths is delegated to :class:`scipy.spatial.transform.Rotation`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import FrameError, ValidationError

FloatArray = NDArray[np.float64]

_UNIT_TOL = 1e-6
#: Largest absolute coordinate (m) of a position: poses beyond it are not of a table-top rig
#: (they come from corrupt data or a unit error) and would overflow the distance computations.
MAX_COORDINATE = 1000.0


def check_quaternions(quat: ArrayLike, name: str = "quaternion", *, tol: float = _UNIT_TOL) -> FloatArray:
    """Validate unit quaternions ``(..., 4)`` in ``(x, y, z, w)`` order.

    Returns a float64 array; raises :class:`ValidationError` naming ``name`` if
    the shape is wrong, a value is not finite or a norm differs from 1 by more
    than ``tol``.
    """
    q = np.asarray(quat, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValidationError(f"{name}: expected shape (..., 4), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValidationError(f"{name}: contains NaN or inf")
    norms = np.linalg.norm(q, axis=-1)
    bad = np.abs(norms - 1.0) > tol
    if np.any(bad):
        idx = int(np.flatnonzero(bad.ravel())[0])
        raise ValidationError(f"{name}: not a unit quaternion at index {idx} (norm {norms.ravel()[idx]:.6g})")
    return q


def check_positions(pos: ArrayLike, name: str = "position") -> FloatArray:
    """Validate positions ``(..., 3)``; finite float64."""
    p = np.asarray(pos, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValidationError(f"{name}: expected shape (..., 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValidationError(f"{name}: contains NaN or inf")
    if p.size and float(np.max(np.abs(p))) > MAX_COORDINATE:
        raise ValidationError(
            f"{name}: coordinate {float(np.max(np.abs(p))):.3g} m beyond +-{MAX_COORDINATE:g} m"
        )
    return p


@dataclass(frozen=True, eq=False)
class Transform:
    """A batch of ``N`` rigid transforms ``parent <- child``.

    Attributes
    ----------
    rotation : scipy Rotation
        ``N`` rotations (always a stack, even for ``N = 1``).
    translation : ndarray, shape (N, 3)
        Position of the child origin in the parent frame, metres.
    parent, child : str
        Frame names.
    """

    rotation: Rotation
    translation: FloatArray
    parent: str = "parent"
    child: str = "child"

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_pq(
        cls,
        position: ArrayLike,
        quat_xyzw: ArrayLike,
        parent: str = "parent",
        child: str = "child",
        *,
        check: bool = True,
    ) -> Transform:
        """Build from positions ``(N, 3)`` or ``(3,)`` and quaternions ``(N, 4)`` or ``(4,)``."""
        if check:
            p = check_positions(position, f"{child}_in_{parent}.position")
            q = check_quaternions(quat_xyzw, f"{child}_in_{parent}.orientation")
        else:
            p = np.asarray(position, dtype=np.float64)
            q = np.asarray(quat_xyzw, dtype=np.float64)
        p = np.atleast_2d(p)
        q = np.atleast_2d(q)
        if p.shape[0] != q.shape[0]:
            raise ValidationError(f"{child}_in_{parent}: {p.shape[0]} positions but {q.shape[0]} orientations")
        return cls(Rotation.from_quat(q), p, parent, child)

    @classmethod
    def from_matrix(cls, matrix: ArrayLike, parent: str = "parent", child: str = "child") -> Transform:
        """Build from homogeneous matrices ``(N, 4, 4)`` or ``(4, 4)``."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape[-2:] != (4, 4):
            raise ValidationError(f"{child}_in_{parent}: expected (..., 4, 4), got {m.shape}")
        m = m.reshape(-1, 4, 4)
        if not np.all(np.isfinite(m)):
            raise ValidationError(f"{child}_in_{parent}: matrix contains NaN or inf")
        return cls(Rotation.from_matrix(m[:, :3, :3]), m[:, :3, 3].copy(), parent, child)

    @classmethod
    def identity(cls, n: int = 1, parent: str = "parent", child: str = "child") -> Transform:
        """``n`` identity transforms."""
        return cls(Rotation.identity(n), np.zeros((n, 3)), parent, child)

    @classmethod
    def from_euler(
        cls,
        position: ArrayLike,
        abg: ArrayLike,
        parent: str = "parent",
        child: str = "child",
    ) -> Transform:
        """Build from positions and XYZ Euler angles ``(alpha, beta, gamma)``.

        ``R = Rz(gamma) Ry(beta) Rx(alpha)`` (paper eq. 14).
        """
        p = np.atleast_2d(check_positions(position, "position"))
        return cls(euler_to_rotation(abg), p, parent, child)

    # ------------------------------------------------------------ accessors
    def __len__(self) -> int:
        return int(self.translation.shape[0])

    def __getitem__(self, idx: int | slice | NDArray[np.int64] | Sequence[int]) -> Transform:
        if isinstance(idx, (int, np.integer)):
            idx = slice(int(idx), int(idx) + 1 if int(idx) != -1 else None)
        return Transform(self.rotation[idx], self.translation[idx], self.parent, self.child)

    @property
    def quat(self) -> FloatArray:
        """Unit quaternions ``(N, 4)``, ``(x, y, z, w)``, with ``w >= 0``."""
        return canonical_quat(self.rotation.as_quat())

    def matrix(self) -> FloatArray:
        """Homogeneous matrices ``(N, 4, 4)``."""
        n = len(self)
        m = np.zeros((n, 4, 4))
        m[:, :3, :3] = self.rotation.as_matrix()
        m[:, :3, 3] = self.translation
        m[:, 3, 3] = 1.0
        return m

    def renamed(self, parent: str, child: str) -> Transform:
        """The same transforms with other frame names."""
        return Transform(self.rotation, self.translation, parent, child)

    # ------------------------------------------------------------ algebra
    def inv(self) -> Transform:
        """Inverse: ``child <- parent``."""
        r_inv = self.rotation.inv()
        return Transform(r_inv, -r_inv.apply(self.translation), self.child, self.parent)

    def __matmul__(self, other: Transform) -> Transform:
        """Compose ``self @ other`` (``self.child`` must equal ``other.parent``).

        Batches broadcast: sizes ``N`` and ``N``, ``1`` and ``N`` or ``N`` and ``1``.
        """
        if self.child != other.parent:
            raise FrameError(
                f"cannot compose {self.parent}<-{self.child} with {other.parent}<-{other.child}: "
                f"'{self.child}' != '{other.parent}'"
            )
        n, m = len(self), len(other)
        if n != m and n != 1 and m != 1:
            raise ValidationError(f"cannot compose batches of {n} and {m} transforms")
        qa = self.rotation.as_quat()
        rot = Rotation.from_quat(quat_multiply(qa, other.rotation.as_quat()))
        trans = self.translation + rotate_vectors(qa, other.translation)
        return Transform(rot, trans.reshape(-1, 3), self.parent, other.child)

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map points from ``child`` to ``parent`` coordinates.

        Parameters
        ----------
        points : array, shape (P, 3)
            Points in the child frame (the same for every transform).

        Returns
        -------
        ndarray, shape (N, P, 3)
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rm = self.rotation.as_matrix()  # (N, 3, 3)
        return np.einsum("nij,pj->npi", rm, pts) + self.translation[:, None, :]


# ---------------------------------------------------------------- functions
def quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton products ``a * b`` of quaternions ``(..., 4)`` (x, y, z, w), broadcasting.

    Written out because scipy 1.17's ``Rotation.__mul__`` costs about 0.9 us
    per element (40x this); the result is wrapped back into a ``Rotation``,
    which normalises it.
    """
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def rotate_vectors(q: FloatArray, v: FloatArray) -> FloatArray:
    """Rotate vectors ``(..., 3)`` by unit quaternions ``(..., 4)`` (x, y, z, w), broadcasting.

    ``v' = v + 2 w (u x v) + 2 u x (u x v)`` with ``u`` the vector part; the
    same formula scipy uses, vectorised without per-call overhead.
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    ux, uy, uz, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    # the cross products written out in np.cross's order of operations (bitwise the same
    # results; np.cross's axis handling cost 60 % of a rollout's time)
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    ddx = uy * cz - uz * cy
    ddy = uz * cx - ux * cz
    ddz = ux * cy - uy * cx
    return np.stack([vx + 2.0 * (w * cx + ddx), vy + 2.0 * (w * cy + ddy), vz + 2.0 * (w * cz + ddz)], axis=-1)


def relative(x_in_i: Transform, y_in_i: Transform) -> Transform:
    """Body-frame transform ``T^{X,Y} = X^-1 Y``: the pose of ``Y`` in ``X``.

    Equals the similarity transform of eq. 4 applied to ``T_in^{X,Y} = Y X^-1``.
    Both arguments must share their parent (the inertial frame ``I``).
    Shapes: ``(N,)`` and ``(N,)`` batches (or one of size 1) -> ``(N,)``.
    """
    if x_in_i.parent != y_in_i.parent:
        raise FrameError(f"relative: poses are in different frames '{x_in_i.parent}' and '{y_in_i.parent}'")
    return x_in_i.inv() @ y_in_i


def inertial_motion(x_t: Transform, x_t1: Transform) -> Transform:
    """Inertial-frame motion ``T_in^{X_t,X_t+1} = X_t+1 X_t^-1`` (eq. 1), ``I <- I``."""
    if x_t.parent != x_t1.parent:
        raise FrameError("inertial_motion: poses are in different frames")
    m = x_t1 @ x_t.inv().renamed(x_t.child, x_t.parent)
    return m.renamed(x_t.parent, x_t.parent)


def to_body(t_in: Transform, frame: Transform) -> Transform:
    """Similarity transform to the body frame, eq. 2: ``G^-1 T_in G``.

    Parameters
    ----------
    t_in : Transform ``I <- I``, shape (N,)
        A motion expressed in the inertial frame.
    frame : Transform ``I <- G``, shape (N,) or (1,)
        The instantaneous body frame ``G`` in the inertial frame.

    Returns
    -------
    Transform ``G <- G``: the motion as seen in the body frame.
    """
    if t_in.parent != frame.parent or t_in.child != frame.parent:
        raise FrameError(f"to_body: motion {t_in.parent}<-{t_in.child} is not in the frame's parent '{frame.parent}'")
    return frame.inv() @ t_in @ frame


def to_inertial(t_body: Transform, frame: Transform) -> Transform:
    """Inverse similarity transform, eq. 3: ``G T_body G^-1`` (``I <- I``)."""
    if t_body.parent != frame.child or t_body.child != frame.child:
        raise FrameError(f"to_inertial: motion {t_body.parent}<-{t_body.child} is not in body frame '{frame.child}'")
    return frame @ t_body @ frame.inv()


def conjugate(t_body: Transform, local: Transform) -> Transform:
    """Express a body-frame motion of ``B`` in a frame ``L`` fixed on the body.

    ``T^{L_t,L_t+1} = L^-1 T^{B_t,B_t+1} L`` where ``local`` is ``B <- L`` (eq. 11).
    Shapes broadcast as in composition.
    """
    lt = local
    return lt.inv() @ t_body.renamed(local.parent, local.parent) @ lt


# ---------------------------------------------------------------- parameterisations
def canonical_quat(q: ArrayLike) -> FloatArray:
    """Choose the representative with ``w >= 0`` of each quaternion ``(..., 4)`` (xyzw)."""
    qa = np.array(q, dtype=np.float64, copy=True)
    flip = qa[..., 3] < 0
    qa[flip] *= -1.0
    return qa


def quat_distance(q1: ArrayLike, q2: ArrayLike) -> FloatArray:
    """Rotation angle (rad) between unit quaternions ``(..., 4)``; ``q`` and ``-q`` agree."""
    a = np.asarray(q1, dtype=np.float64)
    b = np.asarray(q2, dtype=np.float64)
    dot = np.abs(np.sum(a * b, axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def euler_to_rotation(abg: ArrayLike) -> Rotation:
    """XYZ Euler angles ``(N, 3)`` ``(alpha, beta, gamma)`` to rotations, ``Rz Ry Rx`` (eq. 14)."""
    a = np.atleast_2d(np.asarray(abg, dtype=np.float64))
    if a.shape[-1] != 3 or not np.all(np.isfinite(a)):
        raise ValidationError(f"euler angles: expected finite (N, 3), got {a.shape}")
    # scipy's lower-case 'xyz' is extrinsic: R = Rz(g) Ry(b) Rx(a).
    return Rotation.from_euler("xyz", a)


def rotation_to_euler(rot: Rotation) -> FloatArray:
    """Rotations to XYZ Euler angles ``(N, 3)``, ``alpha, gamma in (-pi, pi]``, ``beta in [-pi/2, pi/2]``."""
    import warnings

    with warnings.catch_warnings():
        # Gimbal lock: scipy warns and sets the third angle to 0, which is a valid choice.
        warnings.simplefilter("ignore", UserWarning)
        return np.atleast_2d(rot.as_euler("xyz"))


def circular_difference(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Angle differences ``a - b`` wrapped to ``[-pi, pi)``."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return (d + np.pi) % (2.0 * np.pi) - np.pi


PARAMETERISATIONS = ("euler", "quat", "vmf")


def param_size(param: str) -> int:
    """Length of one transform's parameter vector: 6 for Euler, 7 for quaternions."""
    if param == "euler":
        return 6
    if param in ("quat", "vmf"):
        return 7
    raise ValidationError(f"unknown parameterisation '{param}' (expected one of {PARAMETERISATIONS})")


def to_vector(t: Transform, param: str) -> FloatArray:
    """Parameter vectors ``(N, 6)`` ``[x y z a b g]`` or ``(N, 7)`` ``[x y z qx qy qz qw]``.

    Quaternions are canonicalised to ``w >= 0``; kernels still test both signs.
    """
    if param == "euler":
        return np.hstack([t.translation, rotation_to_euler(t.rotation)])
    if param in ("quat", "vmf"):
        return np.hstack([t.translation, t.quat])
    raise ValidationError(f"unknown parameterisation '{param}' (expected one of {PARAMETERISATIONS})")


def from_vector(v: ArrayLike, param: str, parent: str = "parent", child: str = "child") -> Transform:
    """Inverse of :func:`to_vector`; quaternions are normalised first."""
    a = np.atleast_2d(np.asarray(v, dtype=np.float64))
    size = param_size(param)
    if a.shape[-1] != size:
        raise ValidationError(f"{param} vector: expected width {size}, got {a.shape[-1]}")
    if param == "euler":
        return Transform(euler_to_rotation(a[:, 3:6]), a[:, :3].copy(), parent, child)
    q = a[:, 3:7]
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValidationError(f"{param} vector: zero quaternion")
    return Transform(Rotation.from_quat(q / norm), a[:, :3].copy(), parent, child)
