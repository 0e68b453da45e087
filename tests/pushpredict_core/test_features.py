"""Step inputs against scipy-based transforms and brute-force closest points."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core import features as F
from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import Box, Cylinder
from pushpredict_core.transforms import Transform, conjugate, relative


def _random_poses(n: int, seed: int) -> F.Pose:
    rng = np.random.default_rng(seed)
    return F.Pose(rng.normal(0, 0.2, (n, 3)), Rotation.random(n, random_state=seed).as_quat())


def _T(p: F.Pose, parent: str = "table", child: str = "x") -> Transform:
    return Transform.from_pq(p.p, p.q, parent, child)


def _same(t: Transform, p: F.Pose) -> None:
    np.testing.assert_allclose(t.translation, p.p, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(t.rotation.as_quat() * p.q, axis=1)), 1.0, atol=1e-12)


def test_quaternion_helpers_match_transforms() -> None:
    a, b, g = _random_poses(20, 1), _random_poses(20, 2), _random_poses(20, 3)
    _same(relative(_T(a, "t", "a"), _T(b, "t", "b")), F.relative(a, b))
    m = F.relative(a, b)
    _same(conjugate(_T(m, "o", "o"), _T(g, "o", "l")), F.conjugate(m, g))
    back = F.unconjugate(F.conjugate(m, g), g)
    np.testing.assert_allclose(back.p, m.p, atol=1e-12)
    ident = F.compose(a, F.inverse(a))
    np.testing.assert_allclose(ident.p, 0, atol=1e-12)
    np.testing.assert_allclose(np.abs(ident.q[:, 3]), 1, atol=1e-12)


def test_vectors_round_trip() -> None:
    a = _random_poses(10, 4)
    for param in ("euler", "quat", "vmf"):
        v = F.to_vectors(a, param)
        b = F.from_vectors(v, param)
        np.testing.assert_allclose(np.abs(np.sum(a.q * b.q, axis=1)), 1.0, atol=1e-9)
    with pytest.raises(ValidationError, match="unknown parameterisation"):
        F.to_vectors(a, "rodrigues")


def _dense_surface(shape: Box, spacing: float) -> np.ndarray:
    h = np.array(shape.size) / 2
    pts = []
    for ax in range(3):
        others = [i for i in range(3) if i != ax]
        u = np.arange(-h[others[0]], h[others[0]] + 1e-12, spacing)
        v = np.arange(-h[others[1]], h[others[1]] + 1e-12, spacing)
        uu, vv = np.meshgrid(u, v)
        for sgn in (-1, 1):
            p = np.zeros((uu.size, 3))
            p[:, others[0]], p[:, others[1]], p[:, ax] = uu.ravel(), vv.ravel(), sgn * h[ax]
            pts.append(p)
    return np.vstack(pts)


def test_contact_frames_match_bruteforce_closest_point() -> None:
    box = Box(size=(0.10, 0.08, 0.15))
    surface = _dense_surface(box, 0.002)
    rng = np.random.default_rng(5)
    n = 30
    obj = F.Pose(
        np.column_stack([rng.normal(0, 0.05, (n, 2)), np.full(n, 0.075)]), F.yaw_quat(rng.uniform(-np.pi, np.pi, n))
    )
    # finger centres 2-6 cm outside the box, in the object frame
    local = rng.uniform(-0.12, 0.12, (n, 3))
    inside = np.all(np.abs(local) < np.array(box.size) / 2 + 0.02, axis=1)
    local[inside, 0] = np.sign(local[inside, 0] + 1e-9) * 0.09
    finger = F.Pose(obj.p + F.qrot(obj.q, local), np.tile([0, 0, 0, 1.0], (n, 1)))
    env = F.env_frames_for(box)
    inp = F.step_inputs(finger, finger, obj, box, env, 0.015)
    for k in range(n):
        d = np.linalg.norm(surface - local[k], axis=1)
        j = np.argmin(d)
        np.testing.assert_allclose(inp.contact_in_object.p[k], surface[j], atol=0.002)
        assert abs(inp.gap[k] - (d[j] - 0.015)) < 0.002
        z = Rotation.from_quat(inp.contact_in_object.q[k]).apply([0, 0, 1.0])
        np.testing.assert_allclose(z, (local[k] - surface[j]) / d[j], atol=0.05)
    # A^l -> B^l is a pure offset of -gap along z (shared orientation)
    np.testing.assert_allclose(inp.agent_rel.p[:, :2], 0, atol=1e-12)
    np.testing.assert_allclose(inp.agent_rel.p[:, 2], -inp.gap, atol=1e-12)


def test_global_env_and_agent_inputs_match_transforms() -> None:
    shape = Cylinder()
    rng = np.random.default_rng(6)
    n = 12
    obj = _random_poses(n, 7)
    finger = _random_poses(n, 8)
    nxt = F.Pose(
        finger.p + rng.normal(0, 0.01, (n, 3)),
        (Rotation.from_quat(finger.q) * Rotation.from_rotvec(rng.normal(0, 0.05, (n, 3)))).as_quat(),
    )
    env = F.env_frames_for(shape, [[0.07, 0.0, 0.0], [0.0, 0.04, 0.0]])
    inp = F.step_inputs(finger, nxt, obj, shape, env, 0.01)
    A, A1, B = _T(finger, "table", "finger"), _T(nxt, "table", "finger"), _T(obj, "table", "object")
    _same(relative(A, A1), inp.finger_motion)
    _same(relative(A, B), inp.object_in_finger)
    _same(B.inv(), inp.table_in_object)
    # agent motion: the finger's motion seen from A^l = B L_A, fixed on the finger
    rl = Rotation.from_quat(inp.contact_in_object.q)
    la_pos = inp.contact_in_object.p + inp.gap[:, None] * rl.apply([0, 0, 1.0])
    la = B @ Transform(rl, la_pos, "object", "al")
    la_in_finger = A.inv() @ la
    _same(conjugate(relative(A, A1), la_in_finger), inp.agent_motion)
    lb = B @ Transform(rl, inp.contact_in_object.p, "object", "bl")
    _same(relative(la.renamed("table", "x"), lb.renamed("table", "y")), inp.agent_rel)
    # environment: E is B^S projected on z = 0 with B^S's yaw
    for k in range(2):
        bs = B @ Transform.from_pq(env.p[k], env.q[k], "object", "env")
        R = bs.rotation.as_matrix()
        yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        e = Transform.from_pq(
            np.column_stack([bs.translation[:, :2], np.zeros(n)]),
            Rotation.from_euler("z", yaw[:, None]).as_quat(),
            "table",
            "env",
        )
        _same(relative(e, bs), F.Pose(inp.env_rel.p[:, k], inp.env_rel.q[:, k]))


def test_agent_motion_is_finger_motion_at_contact() -> None:
    box = Box()
    obj = F.Pose(np.array([[0.0, 0.0, 0.075]]), np.array([[0, 0, 0, 1.0]]))
    finger = F.Pose(np.array([[-0.08, 0.01, 0.05]]), np.array([[0, 0, 0, 1.0]]))
    nxt = F.Pose(finger.p + np.array([[0.004, 0.0, 0.0]]), finger.q)
    inp = F.step_inputs(finger, nxt, obj, box, F.env_frames_for(box), 0.015)
    # contact on the -x face: normal -x; the local frame's z is -x, so a +x push is -z locally
    np.testing.assert_allclose(inp.agent_motion.p[0], [0, 0, -0.004], atol=1e-12)
    np.testing.assert_allclose(inp.gap, [0.03 - 0.015], atol=1e-12)


def test_env_frames_validation() -> None:
    with pytest.raises(ValidationError, match="env_frames"):
        F.env_frames_for(Box(), [[0.0, 1.0]])
    with pytest.raises(ValidationError, match="factor"):
        F.factor_inputs(
            F.step_inputs(
                _random_poses(2, 1), _random_poses(2, 2), _random_poses(2, 3), Box(), F.env_frames_for(Box())
            ),
            "bogus",
            "quat",
        )


def test_samples_by_shape_uses_each_objects_geometry() -> None:
    """Mixed training data: each shape's steps get its own contacts; concatenation keeps every step."""
    from dataclasses import replace as _replace

    from sliding_block import sliding_episodes

    from pushpredict_core.features import concat_inputs, env_frames_for, episode_samples, samples_by_shape
    from pushpredict_core.shapes import Box as _Box

    eps = sliding_episodes(4, seed=3, n_steps=10)
    wide = _Box(size=(0.2, 0.2, 0.15))
    mixed = [
        eps[0],
        eps[1],
        _replace(eps[0], object_id="wide", shape=wide),
        _replace(eps[1], object_id="wide", shape=wide),
    ]
    groups = samples_by_shape(mixed)
    assert len(groups) == 2
    for shape, frames, inputs, _motion in groups:
        members = [e for e in mixed if e.shape.to_json() == shape.to_json()]
        ref, _ = episode_samples(members, env_frames_for(shape), 0.015)
        np.testing.assert_array_equal(inputs.gap, ref.gap)
        np.testing.assert_array_equal(frames.p, shape.default_env_frames())
    both = concat_inputs([g[2] for g in groups])
    assert len(both) == sum(e.n_steps for e in mixed)
    # the same finger paths reach the wide box earlier: its finger-object gaps are smaller
    assert groups[1][2].gap.mean() < groups[0][2].gap.mean()


def test_step_inputs_without_env_equal_the_others_exactly() -> None:
    """``with_env=False`` (predictors without environment factors) skips only ``env_rel``."""
    from pushpredict_core.features import Pose, env_frames_for, step_inputs
    from pushpredict_core.shapes import Box

    rng = np.random.default_rng(4)
    q = rng.normal(size=(7, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    finger, finger_next = Pose(rng.normal(size=(7, 3)), q), Pose(rng.normal(size=(7, 3)), q)
    obj = Pose(rng.normal(size=(7, 3)), q[::-1].copy())
    box = Box()
    full = step_inputs(finger, finger_next, obj, box, env_frames_for(box))
    lean = step_inputs(finger, finger_next, obj, box, env_frames_for(box), with_env=False)
    assert lean.env_rel.p.shape == (7, 0, 3) and lean.env_rel.q.shape == (7, 0, 4)
    assert full.env_rel.p.shape == (7, 4, 3)
    for name in ("finger_motion", "object_in_finger", "table_in_object", "agent_motion", "agent_rel",
                 "contact_in_object"):
        a, b = getattr(full, name), getattr(lean, name)
        assert np.array_equal(a.p, b.p) and np.array_equal(a.q, b.q), name
    assert np.array_equal(full.gap, lean.gap)
