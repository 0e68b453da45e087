"""The hybrid's correction gain: a body-frame motion scaled in translation and slerped in rotation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sliding_block import BOX

from pushpredict_core.episode import Episode, make_episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import Pose, compose
from pushpredict_core.predictors.hybrid import choose_correction, scale_motion, smooth_states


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


# ------------------------------------------------------------------ smoothing of the training states
def _turning_push(n: int, noise: float, seed: int) -> tuple[Episode, np.ndarray, np.ndarray]:
    """A box sliding along a smooth curve while it turns by 40 degrees, with noisy recorded poses;
    returns the episode and the exact positions and yaws."""
    rng = np.random.default_rng(seed)
    t = np.arange(n + 1) / 15.0
    s = 0.5 - 0.5 * np.cos(np.pi * t / t[-1])
    pos = np.column_stack([0.4 + 0.1 * s, 0.02 * np.sin(2 * s), np.full(n + 1, 0.075)])
    yaw = np.radians(40.0) * s
    obs_yaw = yaw + rng.normal(0.0, np.radians(1.0), n + 1)
    q = np.column_stack([np.zeros((n + 1, 2)), np.sin(obs_yaw / 2), np.cos(obs_yaw / 2)])
    q[::3] *= -1.0  # a recording may give either sign
    finger = pos + np.array([-0.07, 0.0, -0.035])
    ep = make_episode(t, finger, np.tile([0.0, 0.0, 0.0, 1.0], (n + 1, 1)),
                      pos + rng.normal(0.0, noise, (n + 1, 3)) * [1, 1, 0], q, object_id="box", shape=BOX,
                      min_steps=1)
    return ep, pos, yaw


def test_smoothing_the_training_states_removes_most_of_the_noise_and_keeps_the_motion() -> None:
    ep, pos, yaw = _turning_push(150, 0.001, 0)
    sm = smooth_states(ep, 15)
    raw_err = np.linalg.norm(ep.object_pos - pos, axis=1).mean()
    sm_err = np.linalg.norm(sm.object_pos - pos, axis=1).mean()
    assert sm_err < 0.5 * raw_err, (sm_err, raw_err)
    sm_yaw = Rotation.from_quat(sm.object_quat).as_euler("xyz")[:, 2]
    raw_yaw = Rotation.from_quat(ep.object_quat).as_euler("xyz")[:, 2]
    assert np.abs(sm_yaw - yaw).mean() < 0.5 * np.abs(raw_yaw - yaw).mean()
    np.testing.assert_allclose(np.linalg.norm(sm.object_quat, axis=1), 1.0, atol=1e-12)
    assert np.all(sm.object_quat[:, 3] >= 0)  # canonical, the episodes' convention
    np.testing.assert_array_equal(sm.finger_pos, ep.finger_pos)  # only the object's poses change
    np.testing.assert_array_equal(sm.stamps, ep.stamps)


def test_smoothing_a_short_push_uses_the_window_it_has() -> None:
    ep, _pos, _yaw = _turning_push(6, 0.001, 1)  # 7 poses: window 7 at most
    assert smooth_states(ep, 15).object_pos.shape == (7, 3)
    tiny, _p, _y = _turning_push(1, 0.001, 2)  # 2 poses: nothing to smooth
    assert smooth_states(tiny, 15) is tiny


# ------------------------------------------------------------------ choosing the gain from held-out scores
def test_the_one_se_rule_keeps_the_engine_unless_the_correction_clearly_helps() -> None:
    rng = np.random.default_rng(0)
    engine = rng.uniform(0.05, 0.3, 10)
    noisy = engine + np.array([-0.03, 0.026] * 5)  # a lower mean (by 0.002) by chance: s.e. 0.009
    errs = np.stack([engine, noisy, engine + 0.1])
    assert np.argmin(errs.mean(axis=1)) == 1
    assert choose_correction(errs, "min") == (1, 1)
    assert choose_correction(errs, "one-se") == (0, 1)
    clear = np.stack([engine, engine - 0.03 + rng.normal(0.0, 0.005, 10), engine - 0.031 + rng.normal(0.0, 0.005, 10)])
    chosen, lowest = choose_correction(clear, "one-se")
    assert chosen == 1 and lowest in (1, 2)  # the smaller of two equally good gains
    assert choose_correction(errs[:, :1], "one-se")[0] == choose_correction(errs[:, :1], "min")[0]
    with pytest.raises(ValidationError, match="gain_rule 'best' not one of"):
        choose_correction(errs, "best")
