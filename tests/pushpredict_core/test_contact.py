"""Contact consistency: penetration depths against analytic boxes, the resolution step, the predictor term."""

from __future__ import annotations

import numpy as np
import pytest
from sliding_block import BOX, RADIUS, sliding_episodes

from pushpredict_core.contact import candidate_depths, finger_depth, outline_points, resolve_finger
from pushpredict_core.diagnostics import penetration_depths, rollout_penetration
from pushpredict_core.features import Pose, yaw_quat
from pushpredict_core.predictors import make_predictor

HALF = np.array([0.05, 0.05, 0.075])


def test_finger_depth_of_a_sphere_against_a_box_face_is_r_minus_distance() -> None:
    # sphere centres on the +x axis at distances 0.06 .. 0.08 from the centre: face at 0.05
    x = np.linspace(0.055, 0.08, 6)
    c = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    expected = np.maximum(RADIUS - (x - 0.05), 0.0)
    np.testing.assert_allclose(finger_depth(BOX, c, RADIUS), expected, atol=1e-12)


def test_candidate_depths_match_a_brute_force_on_the_moved_pose() -> None:
    rng = np.random.default_rng(3)
    k, n = 5, 7
    obj = Pose(np.column_stack([rng.uniform(-0.1, 0.1, (k, 2)), np.full(k, 0.075)]), yaw_quat(rng.uniform(-3, 3, k)))
    finger = obj.p + rng.uniform(-0.08, 0.08, (k, 3))
    mp = rng.normal(0, 0.01, (k, n, 3))
    mq = yaw_quat(rng.normal(0, 0.2, (k, n)))
    fd, td = candidate_depths(BOX, outline_points(BOX), obj, finger, Pose(mp, mq), RADIUS)
    for i in range(k):
        for j in range(n):
            # next pose B m in the table frame, then the independent helper
            from pushpredict_core.features import compose
            nxt = compose(Pose(obj.p[i], obj.q[i]), Pose(mp[i, j], mq[i, j]))
            want = penetration_depths(BOX, finger[i][None], nxt.p[None], nxt.q[None], RADIUS)[0]
            assert fd[i, j] == pytest.approx(want, abs=1e-12)
            corners = outline_points(BOX)
            from scipy.spatial.transform import Rotation
            z = nxt.p[2] + Rotation.from_quat(nxt.q).apply(corners)[:, 2]
            assert td[i, j] == pytest.approx(max(-z.min(), 0.0), abs=1e-12)


def test_table_depth_of_a_lowered_box() -> None:
    obj = Pose(np.array([[0.0, 0.0, 0.075]]), np.array([[0, 0, 0, 1.0]]))
    motion = Pose(np.array([[[0.0, 0.0, -0.01], [0.0, 0.0, 0.0]]]), np.tile([0, 0, 0, 1.0], (1, 2, 1)))
    _fd, td = candidate_depths(BOX, outline_points(BOX), obj, np.array([[1.0, 1.0, 1.0]]), motion, RADIUS)
    np.testing.assert_allclose(td, [[0.01, 0.0]], atol=1e-12)


def test_resolve_moves_the_box_along_the_face_normal_until_the_sphere_touches() -> None:
    yaw = np.array([0.0, 0.3, -1.0])
    obj = Pose(np.array([[0.0, 0.0, 0.075]] * 3), yaw_quat(yaw))
    # finger 4 mm inside the box's local +x face, at mid height
    local = np.array([0.05 + RADIUS - 0.004, 0.01, 0.0])
    from scipy.spatial.transform import Rotation
    finger = obj.p + Rotation.from_quat(obj.q).apply(local)
    out, depth = resolve_finger(BOX, obj, finger, RADIUS)
    np.testing.assert_allclose(depth, 0.004, atol=1e-12)
    after = penetration_depths(BOX, finger, out.p, out.q, RADIUS)
    np.testing.assert_allclose(after, 0.0, atol=1e-12)
    shift = out.p - obj.p
    normal = Rotation.from_quat(obj.q).apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(shift, -0.004 * normal, atol=1e-12)  # away from the finger, along -n
    np.testing.assert_array_equal(out.q, obj.q)


def test_resolve_leaves_objects_out_of_contact_alone() -> None:
    obj = Pose(np.array([[0.0, 0.0, 0.075]]), np.array([[0, 0, 0, 1.0]]))
    out, depth = resolve_finger(BOX, obj, np.array([[0.2, 0.0, 0.05]]), RADIUS)
    assert depth[0] == 0.0
    np.testing.assert_array_equal(out.p, obj.p)


@pytest.fixture(scope="module")
def block_data():
    return sliding_episodes(40, 21, 30), sliding_episodes(6, 22, 30)


def test_contact_constraint_keeps_the_finger_out_of_the_predicted_box(block_data) -> None:
    train, test = block_data
    preds = {}
    for on in (False, True):
        m = make_predictor("KDEF-GA", param="quat", bandwidths="rule-of-thumb", contact_constraint=on).fit(train)
        fp = np.stack([e.finger_pos for e in test])
        fq = np.stack([e.finger_quat for e in test])
        op = np.stack([e.object_pos[0] for e in test])
        oq = np.stack([e.object_quat[0] for e in test])
        pp, pq, conf = m.rollout(fp, fq, op, oq, rng=0)
        preds[on] = [(pp[i], pq[i], conf[i]) for i in range(len(test))]
    off = rollout_penetration(test, preds[False], RADIUS)
    on_ = rollout_penetration(test, preds[True], RADIUS)
    # the resolution step leaves no penetration at all; without it the finger sinks in
    assert on_["max"] <= 1e-9
    assert off["max"] > 1e-3


def test_contact_settings_are_checked() -> None:
    from pushpredict_core.errors import ValidationError
    train = sliding_episodes(3, 1, 10)
    with pytest.raises(ValidationError, match="contact_tolerance"):
        make_predictor("KDEF-GA", contact_tolerance=0.0).fit(train)
    with pytest.raises(ValidationError, match="contact_constraint must be true or false"):
        make_predictor("KDEF-GA", contact_constraint="yes").fit(train)
