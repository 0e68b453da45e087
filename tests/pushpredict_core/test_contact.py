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


def test_resolve_with_slack_leaves_the_sphere_that_deep_and_shallower_ones_alone() -> None:
    from scipy.spatial.transform import Rotation
    obj = Pose(np.array([[0.0, 0.0, 0.075]] * 2), yaw_quat(np.array([0.4, 0.4])))
    local = np.array([[0.05 + RADIUS - 0.004, 0.01, 0.0], [0.05 + RADIUS - 0.002, 0.01, 0.0]])  # 4 and 2 mm deep
    finger = obj.p + Rotation.from_quat(obj.q).apply(local)
    out, depth = resolve_finger(BOX, obj, finger, RADIUS, 0.003)
    np.testing.assert_allclose(depth, [0.004, 0.002], atol=1e-12)
    after = penetration_depths(BOX, finger, out.p, out.q, RADIUS)
    np.testing.assert_allclose(after, [0.003, 0.002], atol=1e-12)  # moved by 1 mm; not moved
    normal = Rotation.from_quat(obj.q[0]).apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(out.p[0] - obj.p[0], -0.001 * normal, atol=1e-12)
    np.testing.assert_array_equal(out.p[1], obj.p[1])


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
    fp = np.stack([e.finger_pos for e in test])
    fq = np.stack([e.finger_quat for e in test])
    op = np.stack([e.object_pos[0] for e in test])
    oq = np.stack([e.object_quat[0] for e in test])
    pen = {}
    for label, settings in (("off", {"contact_constraint": False}), ("term", {"finger_slack": 0.1}),
                            ("normal", {"finger_slack": 0.0}), ("slack", {"finger_slack": 1e-3})):
        m = make_predictor("KDEF-GA", param="quat", bandwidths="rule-of-thumb", **settings).fit(train)
        pp, pq, conf = m.rollout(fp, fq, op, oq, rng=0)
        pen[label] = rollout_penetration(test, [(pp[i], pq[i], conf[i]) for i in range(len(test))], RADIUS)
    # the resolution step leaves no penetration at all; without the constraint the finger sinks in;
    # the optimiser's term alone keeps it within a few mm; a slack bounds it (1 mm here)
    assert pen["normal"]["max"] <= 1e-9
    assert pen["off"]["max"] > 1e-3
    assert pen["term"]["median_of_push_max"] < 0.3 * pen["off"]["median_of_push_max"], pen
    assert pen["slack"]["max"] <= 1e-3 + 1e-9 and pen["term"]["max"] > 1e-3 + 1e-6, pen


def test_contact_settings_are_checked() -> None:
    from pushpredict_core.errors import ValidationError
    train = sliding_episodes(3, 1, 10)
    with pytest.raises(ValidationError, match="contact_tolerance"):
        make_predictor("KDEF-GA", contact_tolerance=0.0).fit(train)
    with pytest.raises(ValidationError, match="contact_constraint must be true or false"):
        make_predictor("KDEF-GA", contact_constraint="yes").fit(train)
    for bad in (-1e-3, 0.2, True, "3 mm"):
        with pytest.raises(ValidationError, match=r"finger_slack must be in \[0, 0.1\] m"):
            make_predictor("KDEF-GA", finger_slack=bad).fit(train)


def _tilted_box(angle_deg: float, about_far_edge: bool = True):
    """A box tipped by ``angle`` about its +x bottom edge (resting on that edge), table frame."""
    from scipy.spatial.transform import Rotation
    rot = Rotation.from_euler("y", angle_deg, degrees=True)  # +y rotation lifts the -x side
    edge = np.array([0.05, 0.0, -0.075])  # the +x bottom edge in the object frame
    p = np.array([0.0, 0.0, 0.0]) - rot.apply(edge)  # put that edge on z = 0 at x = 0
    return Pose(p[None], rot.as_quat()[None])


def test_unsupported_is_true_for_a_box_on_an_edge_and_false_at_rest() -> None:
    from pushpredict_core.contact import centre_of_mass, unsupported
    outline, com = outline_points(BOX), centre_of_mass(BOX)
    assert np.linalg.norm(com) < 2e-3  # the centroid of a centred box
    for angle, want in ((0.0, False), (10.0, True), (30.0, True), (80.0, True), (90.0, False)):
        pose = _tilted_box(angle)
        from scipy.spatial.transform import Rotation
        world = pose.p[:, None, :] + Rotation.from_quat(pose.q[0]).apply(outline)[None]
        c = pose.p + Rotation.from_quat(pose.q[0]).apply(com)
        assert unsupported(world, c, 1e-3)[0] == want, angle


def test_an_unsupported_box_falls_back_onto_its_face_and_stays() -> None:
    from scipy.spatial.transform import Rotation

    from pushpredict_core.contact import centre_of_mass, settle_unsupported
    outline, com = outline_points(BOX), centre_of_mass(BOX)
    pose = _tilted_box(20.0)  # the centre of mass is over the table side: it falls back (below 33.7 deg)
    step = np.radians(6.0)
    angles = []
    for _ in range(6):
        pose, settled = settle_unsupported(BOX, outline, com, pose, np.array([True]), step)
        tilt = np.degrees(Rotation.from_quat(pose.q[0]).magnitude())
        angles.append(tilt)
    # 20 -> 14 -> 8 -> 2 -> 0 (lands, not beyond) -> stays at rest
    np.testing.assert_allclose(angles[:3], [14.0, 8.0, 2.0], atol=0.05)
    assert angles[3] < 0.5 and angles[4] == pytest.approx(angles[3]) and not settled[0]
    # it rotated about the edge on the table: that edge did not move, the box rests on its face again
    world = pose.p[0] + Rotation.from_quat(pose.q[0]).apply(outline)
    assert world[:, 2].min() == pytest.approx(0.0, abs=2e-3)
    assert np.sort(world[:, 2])[3] == pytest.approx(0.0, abs=2e-3)  # four corners down
    # beyond the tipping angle (atan(10/15) = 33.7 deg) the box topples forward instead
    fwd, _ = settle_unsupported(BOX, outline, com, _tilted_box(40.0), np.array([True]), step)
    assert np.degrees(Rotation.from_quat(fwd.q[0]).magnitude()) == pytest.approx(46.0, abs=0.05)
    # a touched object is left to the learned model
    _same, s2 = settle_unsupported(BOX, outline, com, _tilted_box(20.0), np.array([False]), step)
    assert not s2[0]


def test_a_cylinder_on_its_side_is_supported() -> None:
    from scipy.spatial.transform import Rotation

    from pushpredict_core.contact import centre_of_mass, unsupported
    from pushpredict_core.shapes import Cylinder
    cyl = Cylinder(radius=0.04, length=0.15)  # axis along its local x
    outline, com = outline_points(cyl), centre_of_mass(cyl)
    for yaw in (0.0, 0.7):
        r = Rotation.from_euler("z", yaw)
        p = np.array([0.1, 0.2, 0.04])
        world = p + r.apply(outline)
        c = p + r.apply(com)
        assert not unsupported(world[None], c[None], 1e-3)[0]


def test_fall_rate_is_learned_from_falls_in_the_data_or_defaults() -> None:
    from pushpredict_core.predictors.kdef import DEFAULT_FALL_RATE_DEG
    train = sliding_episodes(6, 3, 10)  # the sliding block never tips: no falls to learn from
    m = make_predictor("KDEF-GA", bandwidths="rule-of-thumb").fit(train)
    assert m.fall_samples_ == 0 and m._fall_rate() == DEFAULT_FALL_RATE_DEG
    m2 = make_predictor("KDEF-GA", bandwidths="rule-of-thumb", fall_rate_deg=2.5).fit(train)
    assert m2._fall_rate() == 2.5
    from pushpredict_core.errors import ValidationError
    with pytest.raises(ValidationError, match="fall_rate_deg"):
        make_predictor("KDEF-GA", fall_rate_deg=400.0).fit(train)


def test_a_model_state_without_finger_slack_loads_with_the_rule_before(block_data) -> None:
    """State written before the setting existed (no ``finger_slack`` among its settings) loads with
    slack 0, every penetration resolved as then, and predicts as a model fitted with slack 0."""
    from pushpredict_core.predictors.kdef import KDEFGA

    train, test = block_data
    old = make_predictor("KDEF-GA", param="quat", bandwidths="rule-of-thumb", finger_slack=0.0).fit(train[:10])
    arrays, meta = old.get_state()
    del meta["settings"]["finger_slack"]
    loaded = KDEFGA.from_state(arrays, meta)
    assert loaded.finger_slack == 0.0
    ep = test[0]
    args = (ep.finger_pos[None], ep.finger_quat[None], ep.object_pos[:1], ep.object_quat[:1])
    np.testing.assert_array_equal(loaded.rollout(*args, rng=0)[0], old.rollout(*args, rng=0)[0])
    arrays, meta = old.get_state()
    assert KDEFGA.from_state(arrays, meta).finger_slack == 0.0  # a recorded value is kept
    meta["settings"]["finger_slack"] = 0.003
    assert KDEFGA.from_state(arrays, meta).finger_slack == 0.003
