"""Rigid-body core: round trips, inverses, similarity-transform identities, Euler and quaternion parameterisations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import FrameError, ValidationError
from pushpredict_core.transforms import (
    Transform,
    canonical_quat,
    circular_difference,
    conjugate,
    euler_to_rotation,
    from_vector,
    inertial_motion,
    quat_distance,
    relative,
    rotate_vectors,
    rotation_to_euler,
    to_body,
    to_inertial,
    to_vector,
)

seeds = st.integers(min_value=0, max_value=2**32 - 1)


def rand_tf(rng: np.random.Generator, n: int, parent: str = "I", child: str = "X") -> Transform:
    return Transform(Rotation.random(n, rng=rng), rng.normal(size=(n, 3)), parent, child)


def mat(t: Transform) -> np.ndarray:
    return t.matrix()


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_compose_matches_matrix_product(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = rand_tf(rng, 7, "I", "A"), rand_tf(rng, 7, "A", "B")
    np.testing.assert_allclose(mat(a @ b), mat(a) @ mat(b), atol=1e-12)
    assert (a @ b).parent == "I" and (a @ b).child == "B"


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_inverse_is_identity(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = rand_tf(rng, 5)
    np.testing.assert_allclose(mat(a @ a.inv()), np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(mat(a.inv()), np.linalg.inv(mat(a)), atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_similarity_transform_identities(seed: int) -> None:
    """Eqs. 2-4: body motion X^-1 T_in X equals X_t^-1 X_t+1, and to_inertial undoes to_body."""
    rng = np.random.default_rng(seed)
    x0, x1 = rand_tf(rng, 4, "I", "X"), rand_tf(rng, 4, "I", "X")
    t_in = inertial_motion(x0, x1)
    np.testing.assert_allclose(mat(t_in), mat(x1) @ np.linalg.inv(mat(x0)), atol=1e-12)
    body = to_body(t_in, x0)
    np.testing.assert_allclose(mat(body), mat(relative(x0, x1)), atol=1e-12)
    # X_t+1 = X_t T_body (the relation below eq. 2)
    np.testing.assert_allclose(mat(x0) @ mat(body), mat(x1), atol=1e-12)
    back = to_inertial(body, x0)
    np.testing.assert_allclose(mat(back), mat(t_in), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_body_motion_is_independent_of_inertial_frame(seed: int) -> None:
    """Fig. 3: the body-frame motion does not depend on the inertial frame."""
    rng = np.random.default_rng(seed)
    x0, x1 = rand_tf(rng, 3, "I", "X"), rand_tf(rng, 3, "I", "X")
    g = rand_tf(rng, 1, "J", "I")
    a = relative(x0, x1)
    b = relative(g @ x0, g @ x1)
    np.testing.assert_allclose(mat(a), mat(b), atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_local_frame_motion_eq11(seed: int) -> None:
    """Eq. 11: the motion of a frame L fixed on B is L^-1 T^{B_t,B_t+1} L, and equals (B_t L)^-1 (B_t+1 L)."""
    rng = np.random.default_rng(seed)
    b0, b1 = rand_tf(rng, 4, "I", "B"), rand_tf(rng, 4, "I", "B")
    local = rand_tf(rng, 4, "B", "L")
    direct = relative(b0 @ local, b1 @ local)
    via = conjugate(relative(b0, b1), local)
    np.testing.assert_allclose(mat(direct), mat(via), atol=1e-10)


def test_frame_names_are_checked() -> None:
    rng = np.random.default_rng(0)
    a, b = rand_tf(rng, 2, "I", "A"), rand_tf(rng, 2, "B", "C")
    with pytest.raises(FrameError, match="'A' != 'B'"):
        _ = a @ b
    with pytest.raises(FrameError, match="different frames"):
        relative(rand_tf(rng, 1, "I", "A"), rand_tf(rng, 1, "J", "B"))


def test_batch_broadcast_and_mismatch() -> None:
    rng = np.random.default_rng(1)
    one, many = rand_tf(rng, 1, "I", "A"), rand_tf(rng, 6, "A", "B")
    np.testing.assert_allclose(mat(one @ many), mat(one) @ mat(many), atol=1e-12)
    with pytest.raises(ValidationError, match="batches of 2 and 3"):
        _ = rand_tf(rng, 2, "I", "A") @ rand_tf(rng, 3, "A", "B")


def test_euler_convention_is_rz_ry_rx() -> None:
    a, b, g = 0.3, -0.7, 1.9
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    np.testing.assert_allclose(euler_to_rotation([[a, b, g]]).as_matrix()[0], rz @ ry @ rx, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seeds, st.floats(min_value=-1e-6, max_value=1e-6))
def test_euler_round_trip_near_singularity(seed: int, eps: float) -> None:
    """Near beta = +-pi/2 the angles are not unique but the rotation must round-trip."""
    rng = np.random.default_rng(seed)
    beta = np.pi / 2 * rng.choice([-1.0, 1.0]) + eps
    abg = np.array([[rng.uniform(-np.pi, np.pi), beta, rng.uniform(-np.pi, np.pi)]])
    r = euler_to_rotation(abg)
    back = euler_to_rotation(rotation_to_euler(r))
    np.testing.assert_allclose(back.as_matrix(), r.as_matrix(), atol=1e-5)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_vector_round_trips(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = rand_tf(rng, 5)
    for param in ("euler", "quat", "vmf"):
        v = to_vector(t, param)
        assert v.shape == (5, 6 if param == "euler" else 7)
        np.testing.assert_allclose(mat(from_vector(v, param)), mat(t), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_double_cover(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = Rotation.random(8, rng=rng).as_quat()
    np.testing.assert_allclose(quat_distance(q, -q), 0.0, atol=1e-6)
    np.testing.assert_allclose(canonical_quat(q), canonical_quat(-q), atol=1e-15)
    t1 = Transform.from_pq(np.zeros((8, 3)), q)
    t2 = Transform.from_pq(np.zeros((8, 3)), -q)
    np.testing.assert_allclose(to_vector(t1, "quat"), to_vector(t2, "quat"), atol=1e-15)
    r = Rotation.random(8, rng=rng)
    ang = (r * Rotation.from_quat(q).inv()).magnitude()
    np.testing.assert_allclose(quat_distance(q, r.as_quat()), ang, atol=1e-6)


def test_circular_difference_wraps() -> None:
    np.testing.assert_allclose(circular_difference(np.pi - 0.1, -np.pi + 0.1), -0.2, atol=1e-12)
    np.testing.assert_allclose(circular_difference(0.5, 0.2), 0.3, atol=1e-12)
    d = circular_difference(np.linspace(-10, 10, 101), 0.0)
    assert np.all(d >= -np.pi) and np.all(d < np.pi)


def test_apply_maps_points() -> None:
    rng = np.random.default_rng(3)
    t = rand_tf(rng, 3)
    pts = rng.normal(size=(5, 3))
    expected = np.einsum("nij,pj->npi", mat(t)[:, :3, :3], pts) + mat(t)[:, None, :3, 3]
    np.testing.assert_allclose(t.apply(pts), expected, atol=1e-12)


@pytest.mark.parametrize(
    ("pos", "quat", "match"),
    [
        ([[0.0, np.nan, 0.0]], [[0, 0, 0, 1.0]], "NaN"),
        ([[0.0, 0.0, 0.0]], [[0, 0, 0, 2.0]], "not a unit quaternion"),
        ([[0.0, 0.0]], [[0, 0, 0, 1.0]], "expected shape"),
        ([[0.0, 0.0, 0.0]] * 2, [[0, 0, 0, 1.0]], "2 positions but 1 orientations"),
    ],
)
def test_bad_input(pos: list, quat: list, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        Transform.from_pq(pos, quat)


def test_unknown_parameterisation() -> None:
    with pytest.raises(ValidationError, match="unknown parameterisation"):
        to_vector(Transform.identity(1), "rodrigues")


@pytest.mark.parametrize(("q_shape", "v_shape"), [((5, 4), (5, 3)), ((7, 1, 4), (7, 9, 3)), ((4,), (6, 3)),
                                                  ((3, 2, 4), (3, 1, 3)), ((1, 4), (3,))])
def test_rotate_vectors_bitwise_equal_to_np_cross_formula(q_shape: tuple[int, ...], v_shape: tuple[int, ...]) -> None:
    """The written-out cross products give exactly the np.cross formula's results (rollouts stay identical)."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=q_shape)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    v = rng.normal(size=v_shape)
    u, w = q[..., :3], q[..., 3:4]
    uv = np.cross(u, v)
    ref = v + 2.0 * (w * uv + np.cross(u, uv))
    out = rotate_vectors(q, v)
    assert out.shape == ref.shape
    assert np.array_equal(out, ref)
