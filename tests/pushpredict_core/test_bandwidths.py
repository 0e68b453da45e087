"""Learned bandwidths: per-block multipliers, the held-out selection, model files, settings."""

from __future__ import annotations

import numpy as np
import pytest
from sliding_block import sliding_episodes

from pushpredict_core.bandwidths import (
    SelectionSettings,
    block_names,
    scales_to_arrays,
    select_bandwidths,
    split_holdout,
)
from pushpredict_core.diagnostics import one_step_arrays, point_errors
from pushpredict_core.errors import ValidationError
from pushpredict_core.kde import FactorDensity, KernelSpace
from pushpredict_core.modelfile import load_model, save_model
from pushpredict_core.predictors import make_predictor


def test_block_scales_multiply_the_rule_of_thumb_per_block() -> None:
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.normal(size=(200, 3)), np.tile([0, 0, 0, 1.0], (200, 1)),
                         rng.normal(size=(200, 3)), np.tile([0, 0, 0, 1.0], (200, 1))])
    x[:, 3:7] += rng.normal(0, 0.05, (200, 4))
    x[:, 3:7] /= np.linalg.norm(x[:, 3:7], axis=1, keepdims=True)
    x[:, 10:14] = x[:, 3:7]
    y = x[:, :7].copy()
    f = FactorDensity(param="quat", n_x=2).fit(x, y)
    base_x, base_y = f.x_space_.bandwidth.copy(), f.y_space_.bandwidth.copy()
    f.with_block_scales(np.array([0.5, 2.0, 0.25, 1.0]), np.array([0.125, 4.0]))
    want_x = base_x * np.repeat([0.5, 2.0, 0.25, 1.0], [3, 4, 3, 4])
    np.testing.assert_allclose(f.x_space_.bandwidth, want_x)
    np.testing.assert_allclose(f.y_space_.bandwidth, base_y * np.repeat([0.125, 4.0], [3, 4]))
    sx, sy = f.block_scales()
    np.testing.assert_allclose(sx, [0.5, 2.0, 0.25, 1.0])
    np.testing.assert_allclose(sy, [0.125, 4.0])
    # the neighbour search uses the new metric: exact against a brute-force distance
    q = x[:5] + rng.normal(0, 0.01, x[:5].shape)
    idx, logw = f.neighbours(q)
    d = KernelSpace("quat", 2, f.x_space_.bandwidth).distance(q[:, None, :], x[None, :, :])
    best = np.sort(d, axis=1)[:, : idx.shape[1]]
    got = np.sort(-2 * logw, axis=1)
    inside = best <= f.d_max_  # beyond max_distance bandwidths a sample counts as irrelevant (-inf)
    assert inside.sum() > 50
    np.testing.assert_allclose(got[inside], best[inside], rtol=1e-9, atol=1e-9)
    assert np.all(np.isinf(got[~inside]))
    with pytest.raises(ValidationError, match="bandwidth scales"):
        f.with_block_scales(np.array([1.0, -1.0, 1.0, 1.0]), np.array([1.0, 1.0]))


def test_holdout_split_is_seeded_and_leaves_both_sides() -> None:
    eps = sliding_episodes(10, 1, 5)
    a1, b1 = split_holdout(eps, 0.2, np.random.default_rng(4))
    _a2, b2 = split_holdout(eps, 0.2, np.random.default_rng(4))
    assert [id(e) for e in b1] == [id(e) for e in b2] and len(b1) == 2 and len(a1) == 8
    assert len(split_holdout(eps[:2], 0.5, np.random.default_rng(0))[0]) == 1
    with pytest.raises(ValidationError, match="at least 2"):
        split_holdout(eps[:1], 0.2, np.random.default_rng(0))


def _objective(model, hold, seed=0):
    pairs = [(e, t) for e, ep in enumerate(hold) for t in range(ep.n_steps)]
    f, fn, o, on = one_step_arrays(hold, pairs)
    pred, _ = model.step(f, fn, o, np.random.default_rng([seed, 2]))
    e, r, _ = point_errors(on, pred, o, hold[0].shape.sample_points(50, rng=np.random.default_rng(0)))
    return e.sum() / r.sum()


def test_selection_lowers_the_held_out_one_step_error_it_reports() -> None:
    train = sliding_episodes(24, 5, 20)
    fit, hold = split_holdout(train, 0.15, np.random.default_rng(0))
    m = make_predictor("KDEF-GA", param="quat", bandwidths="rule-of-thumb").fit(fit)
    before = _objective(m, hold)
    # bounded by its evaluation count, not by time (a time budget cut short on a loaded machine
    # changes what is chosen)
    res = select_bandwidths(m, hold, SelectionSettings(max_steps=10_000, budget_s=3600.0))
    assert not res.stopped_by_budget
    after = _objective(m, hold)
    # the reported objective is the one recomputed independently here, and it fell
    assert res.objective_start == pytest.approx(before, rel=1e-12)
    assert res.objective_end == pytest.approx(after, rel=1e-12)
    assert after < 0.9 * before
    assert res.evaluations == len(res.history) and min(res.history) == pytest.approx(res.objective_one_step)
    assert res.alpha != 1.0 or res.objective_one_step == res.objective_end
    assert set(res.scales) == {"global", "agent"}
    assert set(res.scales["agent"]) == {"agent_motion.p", "agent_motion.r", "agent_rel.p", "agent_rel.r",
                                        "output.p", "output.r"}


def test_selection_stops_at_its_budget() -> None:
    train = sliding_episodes(12, 6, 20)
    fit, hold = split_holdout(train, 0.2, np.random.default_rng(0))
    m = make_predictor("KDEF-G", param="quat", bandwidths="rule-of-thumb").fit(fit)
    res = select_bandwidths(m, hold, SelectionSettings(budget_s=1e-6))
    assert res.stopped_by_budget and res.evaluations == 1


def test_learned_model_file_keeps_its_multipliers_and_predicts_identically(tmp_path) -> None:
    train, test = sliding_episodes(20, 7, 20), sliding_episodes(3, 8, 20)
    m = make_predictor("KDEF-GA", param="quat", selection_budget=20.0).fit(train)
    assert m.selection_ is not None and m.selection_["holdout_pushes"] == 2
    scales = m.learned_scales()
    assert any(v != 1.0 for sc in scales.values() for v in sc.values())
    save_model(tmp_path / "m.npz", m)
    m2, _ = load_model(tmp_path / "m.npz")
    assert m2.learned_scales() == scales
    args = (np.stack([e.finger_pos for e in test]), np.stack([e.finger_quat for e in test]),
            np.stack([e.object_pos[0] for e in test]), np.stack([e.object_quat[0] for e in test]))
    a = m.rollout(*args, rng=3)
    b = m2.rollout(*args, rng=3)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    # explicit multipliers (e.g. from an earlier selection) give the same factors without a search
    m3 = make_predictor("KDEF-GA", param="quat", bandwidth_scales=scales).fit(train)
    assert m3.selection_ is None and m3.learned_scales() == scales


def test_rule_of_thumb_is_the_papers_variant() -> None:
    train = sliding_episodes(6, 9, 10)
    m = make_predictor("KDEF-GA", param="euler", bandwidths="rule-of-thumb").fit(train)
    assert m.selection_ is None
    assert all(v == 1.0 for sc in m.learned_scales().values() for v in sc.values())
    x, y = scales_to_arrays(block_names("global", 0), {})
    assert x.tolist() == [1.0] * 6 and y.tolist() == [1.0, 1.0]


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"bandwidths": "silverman"}, "bandwidths 'silverman' not one of"),
        ({"bandwidth_scales": {"global": {"output.p": 1e9}}}, r"bandwidth_scales\['global'\]\['output.p'\]"),
        ({"selection_budget": -1.0}, "budget_s must be in"),
        ({"selection_holdout": 0.9}, "holdout must be in"),
        ({"selection_steps": 3}, "max_steps must be"),
    ],
)
def test_bad_bandwidth_settings_are_refused(settings, match) -> None:
    with pytest.raises(ValidationError, match=match):
        make_predictor("KDEF-GA", **settings).fit(sliding_episodes(3, 1, 10))


def test_block_names_cover_every_factor_kind() -> None:
    assert block_names("GAE", 2)[-2:] == ["env_rel0", "env_rel1"]
    assert block_names("env3", 4) == ["env_rel"]
    with pytest.raises(ValidationError, match="unknown factor"):
        block_names("nope", 0)
