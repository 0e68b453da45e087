"""Open-loop rollouts: validation, batching, feedback of predictions."""

from __future__ import annotations

import numpy as np
import pytest
from sliding_block import sliding_episodes

from pushpredict_core.errors import ValidationError
from pushpredict_core.predictors import make_predictor
from pushpredict_core.rollout import rollout, sampled_rollouts, spread


@pytest.fixture(scope="module")
def eps():
    return sliding_episodes(20, 21, 20)


def _arrays(e):
    return (np.stack([x.finger_pos for x in e]), np.stack([x.finger_quat for x in e]),
            np.stack([x.object_pos[0] for x in e]), np.stack([x.object_quat[0] for x in e]))


def test_batch_equals_single_for_deterministic_model(eps) -> None:
    m = make_predictor("attached").fit(eps)
    fp, fq, op, oq = _arrays(eps[:4])
    pp, pq, _ = rollout(m, fp, fq, op, oq)
    for k in range(4):
        p1, q1, _ = rollout(m, fp[k], fq[k], op[k], oq[k])
        np.testing.assert_allclose(p1[0], pp[k])
        np.testing.assert_allclose(q1[0], pq[k])


def test_kdef_rollout_is_seeded_and_feeds_back(eps) -> None:
    m = make_predictor("KDEF-GA", param="quat", generations=6).fit(eps)
    fp, fq, op, oq = _arrays(eps[:3])
    a = rollout(m, fp, fq, op, oq, rng=5)
    b = rollout(m, fp, fq, op, oq, rng=5)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_allclose(a[0][:, 0], op)
    assert np.all(a[2][:, 0] == 1.0)
    # the object moves during training pushes; the rollout must move it too
    assert np.all(np.linalg.norm(a[0][:, -1] - a[0][:, 0], axis=1) > 0.01)


@pytest.mark.parametrize(
    ("change", "msg"),
    [
        (lambda fp, fq, op, oq: (fp[:, :0], fq[:, :0], op, oq), "at least 2 poses"),
        (lambda fp, fq, op, oq: (fp[:, :1], fq[:, :1], op, oq), "at least 2 poses"),
        (lambda fp, fq, op, oq: (fp, fq[:, :-1], op, oq), "finger_quat: expected shape"),
        (lambda fp, fq, op, oq: (fp, fq, op[:1], oq), "object_pos0: expected shape"),
        (lambda fp, fq, op, oq: (fp, fq, op, oq[:, :3]), "object_quat0: expected shape"),
        (lambda fp, fq, op, oq: (np.where(fp > 0.1, np.nan, fp), fq, op, oq), "finger_pos: contains NaN"),
        (lambda fp, fq, op, oq: (fp, fq * 2, op, oq), "finger_quat: not unit"),
        (lambda fp, fq, op, oq: (fp[..., :2], fq, op, oq), "finger_pos: expected shape"),
    ],
)
def test_bad_inputs(eps, change, msg) -> None:
    m = make_predictor("static").fit(eps[:1])
    with pytest.raises(ValidationError, match=msg):
        rollout(m, *change(*_arrays(eps[:2])))


def test_sampled_rollouts_spread_and_errors(eps) -> None:
    m = make_predictor("KDEF-GA", param="quat", bandwidths="rule-of-thumb", generations=4).fit(eps)
    fp, fq, op, oq = _arrays(eps[:2])
    pos, quat, conf = sampled_rollouts(m, fp, fq, op, oq, 5, rng=1)
    assert pos.shape == (2, 5, fp.shape[1], 3) and quat.shape == (2, 5, fp.shape[1], 4)
    assert conf.shape == (2, 5, fp.shape[1])
    np.testing.assert_allclose(pos[:, :, 0], np.repeat(op[:, None], 5, axis=1))
    again = sampled_rollouts(m, fp, fq, op, oq, 5, rng=1)
    np.testing.assert_array_equal(again[0], pos)
    ps, rs = spread(pos, quat)
    assert ps.shape == rs.shape == (2, fp.shape[1])
    assert np.all(ps[:, 0] < 1e-12) and np.all(ps[:, -1] > 0) and np.all(np.isfinite(rs))
    # brute force: the RMS distance to the mean position
    ref = np.sqrt(np.mean(np.sum((pos - pos.mean(axis=1, keepdims=True)) ** 2, axis=-1), axis=1))
    np.testing.assert_allclose(ps, ref)
    # identical samples have no spread
    same = np.repeat(quat[:, :1], 5, axis=1)
    _ps, rs0 = spread(np.repeat(pos[:, :1], 5, axis=1), same)
    np.testing.assert_allclose(rs0, 0.0, atol=1e-6)
    with pytest.raises(ValidationError, match="n_samples: must be a positive integer"):
        sampled_rollouts(m, fp, fq, op, oq, 0)
    with pytest.raises(ValidationError, match="no conditional density"):
        sampled_rollouts(make_predictor("attached").fit(eps), fp, fq, op, oq, 2)
