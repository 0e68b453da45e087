"""The hybrid's correction gain: a body-frame motion scaled in translation and slerped in rotation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core.features import Pose, compose
from pushpredict_core.predictors.hybrid import scale_motion


def _motions(n: int, seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    q = Rotation.random(n, random_state=seed).as_quat()
    q[: n // 2] *= -1.0  # both signs of the same rotations
    return Pose(rng.normal(0.0, 0.01, (n, 3)), q)


def test_gain_one_is_the_motion_itself_and_zero_the_identity() -> None:
    m = _motions(8, 0)
    assert scale_motion(m, 1.0) is m
    z = scale_motion(m, 0.0)
    np.testing.assert_array_equal(z.p, np.zeros((8, 3)))
    np.testing.assert_array_equal(z.q, np.tile([0.0, 0.0, 0.0, 1.0], (8, 1)))


@pytest.mark.parametrize("gain", [0.25, 0.5, 0.75])
def test_a_gain_scales_the_translation_and_the_rotation_angle_about_the_same_axis(gain: float) -> None:
    m = _motions(16, 1)
    s = scale_motion(m, gain)
    np.testing.assert_allclose(s.p, gain * m.p, rtol=0, atol=1e-15)
    rv, rs = Rotation.from_quat(m.q).as_rotvec(), Rotation.from_quat(s.q).as_rotvec()  # shortest arc
    np.testing.assert_allclose(rs, gain * rv, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(s.q, axis=1), 1.0, atol=1e-15)


def test_two_half_rotations_make_the_whole_and_tiny_rotations_stay_finite() -> None:
    m = _motions(10, 2)
    h = scale_motion(Pose(np.zeros((10, 3)), m.q), 0.5)
    twice = compose(h, h)
    np.testing.assert_allclose(np.abs(np.sum(twice.q * m.q, axis=1)), 1.0, atol=1e-12)
    tiny = Pose(np.zeros((2, 3)), np.array([[0.0, 0.0, 1e-14, 1.0], [0.0, 0.0, 0.0, 1.0]]))
    t = scale_motion(tiny, 0.5)
    assert np.all(np.isfinite(t.q))
    np.testing.assert_allclose(t.q, [[0.0, 0.0, 5e-15, 1.0], [0.0, 0.0, 0.0, 1.0]], atol=1e-20)
