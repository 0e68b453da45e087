"""Tests of the LWPR predictors LWPR-G, LWPR-GA, LWPR-GAE (pushpredict_core.predictors.lwpr)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sliding_block import BOX

from pushpredict_core.episode import make_episode
from pushpredict_core.errors import NotFittedError, ValidationError
from pushpredict_core.features import Pose
from pushpredict_core.metrics import push_errors, step_errors, summarise
from pushpredict_core.predictors import available_predictors, get_predictor_class, make_predictor
from pushpredict_core.predictors.lwpr import LWPRPredictor

NAMES = ("LWPR-G", "LWPR-GA", "LWPR-GAE")


def _lwpr(name: str, **settings: Any) -> LWPRPredictor:
    m = make_predictor(name, **settings)
    assert isinstance(m, LWPRPredictor)
    return m


def _arrays(eps):
    return (np.stack([e.finger_pos for e in eps]), np.stack([e.finger_quat for e in eps]),
            np.stack([e.object_pos[0] for e in eps]), np.stack([e.object_quat[0] for e in eps]))


def _score(model, eps) -> float:
    pp, pq, _ = model.rollout(*_arrays(eps), rng=0)
    pts = BOX.sample_points(100, 0)
    e, r = step_errors(np.stack([x.object_pos for x in eps]), np.stack([x.object_quat for x in eps]), pp, pq, pts)
    return float(summarise([push_errors(e[k], r[k]) for k in range(len(eps))]).E_av_norm)


def straight_pushes(n: int, seed: int, n_steps: int = 30) -> list:
    """Analytic pushes: the finger moves along +x at a fixed height and speed; once the
    sphere touches the box's -x face the box translates with it (no rotation)."""
    rng = np.random.default_rng(seed)
    half = BOX.size[0] / 2
    r = 0.015
    eps = []
    for _ in range(n):
        op = np.array([*rng.uniform(-0.05, 0.05, 2), BOX.size[2] / 2])
        speed = rng.uniform(0.006, 0.01)
        start = op + np.array([-(half + r + rng.uniform(0.02, 0.1)), rng.uniform(-0.03, 0.03), 0.0])
        start[2] = 0.05
        fp = start + np.outer(np.arange(n_steps + 1) * speed, [1.0, 0.0, 0.0])
        obj = np.tile(op, (n_steps + 1, 1))
        obj[:, 0] = np.maximum.accumulate(np.maximum(op[0], fp[:, 0] + r + half))
        quat = np.tile([0.0, 0.0, 0.0, 1.0], (n_steps + 1, 1))
        eps.append(make_episode(np.arange(n_steps + 1) / 15.0, fp, quat, obj, quat, object_id="box",
                                shape=BOX, kind="forward", source="test"))
    return eps


@pytest.fixture(scope="module")
def data():
    return straight_pushes(60, 11), straight_pushes(8, 12)


@pytest.fixture(scope="module")
def lwpr_g(data):
    train, _ = data
    return _lwpr("LWPR-G", init_D=0.5, w_gen=0.2).fit(train)


def test_registered_with_euler_only() -> None:
    assert set(NAMES) <= set(available_predictors())
    for name in NAMES:
        assert get_predictor_class(name).params == ("euler",)


@pytest.mark.parametrize("name", NAMES)
def test_fit_and_rollout_shapes(name: str, data) -> None:
    train, test = data
    m = _lwpr(name, init_D=0.5, w_gen=0.2).fit(train[:6])
    n_in = {"LWPR-G": 18, "LWPR-GA": 24, "LWPR-GAE": 24 + 6 * m.env_frames_.p.shape[0]}[name]  # Table I
    assert m.model_.n_in_ == n_in and m.model_.n_out_ == 6
    assert m.n_rfs_.shape == (6,) and np.all(m.n_rfs_ >= 1)
    pp, pq, conf = m.rollout(*_arrays(test[:3]))
    assert pp.shape == (3, 31, 3) and pq.shape == (3, 31, 4) and conf.shape[0] == 3
    assert np.all(np.isfinite(pp)) and np.allclose(np.linalg.norm(pq, axis=-1), 1.0)
    assert np.all((conf >= 0) & (conf <= 1))


def test_lwpr_g_beats_static_on_straight_pushes(lwpr_g, data) -> None:
    _, test = data
    s_static = _score(make_predictor("static").fit(data[0]), test)
    s_lwpr = _score(lwpr_g, test)
    # the box translates with the finger once touched: LWPR-G must follow it
    assert s_lwpr < 0.6 * s_static, (s_lwpr, s_static)


def test_far_from_data_predicts_no_motion(lwpr_g, data) -> None:
    _, test = data
    fp, fq, op, oq = _arrays(test[:1])
    far = fp + np.array([3.0, 3.0, 2.0])  # finger far away: inputs outside the training data
    pp, _, conf = lwpr_g.rollout(far, fq, op, oq)
    np.testing.assert_allclose(pp[0], np.broadcast_to(op[0], pp[0].shape), atol=1e-12)
    assert np.all(conf[0, 1:] == 0.0) if conf.ndim == 2 else np.all(conf == 0.0)


def test_state_round_trip_predicts_identically(lwpr_g, data, tmp_path: Path) -> None:
    _, test = data
    arrays, meta = lwpr_g.get_state()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in arrays.values())
    np.savez(tmp_path / "m.npz", **arrays)
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with np.load(tmp_path / "m.npz", allow_pickle=False) as npz:
        loaded = {k: npz[k] for k in npz.files}
    again = get_predictor_class("LWPR-G").from_state(loaded, json.loads((tmp_path / "m.json").read_text()))
    a = lwpr_g.rollout(*_arrays(test[:4]))
    assert isinstance(again, LWPRPredictor)
    b = again.rollout(*_arrays(test[:4]))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(again.n_rfs_, lwpr_g.n_rfs_)


def test_epochs_and_seed_are_used(data) -> None:
    train, _ = data
    one = _lwpr("LWPR-G", init_D=0.5, n_epochs=1, seed=3).fit(train[:6])
    two = _lwpr("LWPR-G", init_D=0.5, n_epochs=2, seed=3).fit(train[:6])
    again = _lwpr("LWPR-G", init_D=0.5, n_epochs=1, seed=3).fit(train[:6])
    assert two.model_.n_data_ == 2 * one.model_.n_data_ == 2 * one.n_samples_
    np.testing.assert_array_equal(one.model_.get_state()["rf.c"], again.model_.get_state()["rf.c"])


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        (dict(init_D=-1.0), "init_D must be a positive scalar .*positive definite"),
        (dict(init_D=[1.0] * 17 + [0.0]), "init_D must be a positive scalar"),
        (dict(init_D=[1.0, 2.0]), "init_D has 2 entries but the model has 18 inputs"),
        (dict(w_gen=0.0), "w_gen must lie in"),
        (dict(w_gen=1.0), "w_gen must lie in"),
        (dict(param="quat"), "param 'quat' not one of"),
        (dict(n_epochs=0), "n_epochs must be a positive integer"),
        (dict(min_scale=0.0), "min_scale must be > 0"),
        (dict(rel_scale=0.0), "rel_scale must lie in"),
        (dict(finger_radius=-0.1), "finger_radius"),
        (dict(seed=1.5), "seed must be an integer"),
        (dict(w_prune=0.0), "LWPR-G: w_prune must be > 0"),
        (dict(init_alpha=-1.0), "LWPR-G: init_alpha"),
    ],
)
def test_bad_settings(settings: dict[str, Any], match: str, data) -> None:
    with pytest.raises(ValidationError, match=match):
        make_predictor("LWPR-G", **settings).fit(data[0][:2])


def test_not_fitted_and_bad_state(lwpr_g) -> None:
    m = _lwpr("LWPR-G")
    with pytest.raises(NotFittedError, match="before fit"):
        m.step(Pose(np.zeros((1, 3)), np.eye(4)[None, 3]), Pose(np.zeros((1, 3)), np.eye(4)[None, 3]),
               Pose(np.zeros((1, 3)), np.eye(4)[None, 3]), np.random.default_rng(0))
    with pytest.raises(NotFittedError, match="before fit"):
        _ = m.n_rfs_
    arrays, meta = lwpr_g.get_state()
    cls = get_predictor_class("LWPR-G")
    with pytest.raises(ValidationError, match="missing 'env_frames'"):
        cls.from_state({k: v for k, v in arrays.items() if k != "env_frames"}, meta)
    with pytest.raises(ValidationError, match=r"missing key 'rf\.M'"):
        cls.from_state({k: v for k, v in arrays.items() if k != "lwpr.rf.M"}, meta)


def test_partial_fit_continues_the_same_model(data) -> None:
    """fit(A) then partial_fit(B), unshuffled, is the core LWPR fed A then B with A's scales."""
    from pushpredict_core.lwpr import LWPR

    train, test = data
    a, b = train[:30], train[30:]
    m = _lwpr("LWPR-GA", shuffle=False).fit(a).partial_fit(b)
    Xa, Ya = m._samples(a)
    Xb, Yb = m._samples(b)
    assert m.n_samples_ == len(Xa) + len(Xb) == sum(e.n_steps for e in train)
    ref = m._lwpr(Xa.shape[1], m._input_scales(Xa), np.maximum(Ya.std(axis=0), 1e-6))
    assert isinstance(ref, LWPR) and ref is not m.model_
    ref.fit(Xa, Ya).partial_fit(Xb, Yb)
    Xt, _ = m._samples(test)
    np.testing.assert_array_equal(m.model_.predict(Xt), ref.predict(Xt))
    assert ref.n_data_ == m.model_.n_data_ == m.n_samples_
    # a new predictor's partial_fit is fit
    fresh = _lwpr("LWPR-G", shuffle=False).partial_fit(a)
    plain = _lwpr("LWPR-G", shuffle=False).fit(a)
    np.testing.assert_array_equal(fresh.model_.predict(Xt[:, :18]), plain.model_.predict(Xt[:, :18]))


# ------------------------------------------------------------------ settings interface
#: The settings interface as it was before LWPR's settings got their one owner (LWPRSettings),
#: captured from that code: experiment cells hash these dicts and model files store them.
SETTING_NAMES = [
    "param", "init_D", "init_alpha", "w_gen", "w_prune", "diag_only", "update_D", "meta", "meta_rate", "penalty",
    "init_lambda", "final_lambda", "tau_lambda", "add_threshold", "max_rfs", "n_epochs", "shuffle", "seed",
    "min_scale", "rel_scale", "finger_radius", "env_frames",
]
DEFAULT_SETTINGS = {
    "param": "euler", "init_D": 0.5, "init_alpha": 50.0, "w_gen": 0.2, "w_prune": 0.9, "diag_only": True,
    "update_D": True, "meta": False, "meta_rate": 250.0, "penalty": 1e-06, "init_lambda": 0.999,
    "final_lambda": 0.99999, "tau_lambda": 0.9999, "add_threshold": 0.5, "max_rfs": None, "n_epochs": 1,
    "shuffle": True, "seed": 0, "min_scale": 1e-06, "rel_scale": 0.1, "finger_radius": 0.015, "env_frames": None,
}
CUSTOM = {
    "init_D": [0.1] * 24, "init_alpha": 40.0, "w_gen": 0.3, "w_prune": 0.95, "diag_only": True, "update_D": True,
    "meta": True, "meta_rate": 200.0, "penalty": 1e-05, "init_lambda": 0.99, "final_lambda": 0.9999,
    "tau_lambda": 0.999, "add_threshold": 0.4, "max_rfs": 6, "n_epochs": 2, "shuffle": False, "seed": 4,
    "min_scale": 1e-05, "rel_scale": 0.2, "finger_radius": 0.01, "env_frames": [[0.05, 0.0, -0.025]],
}
MODELS = Path(__file__).parents[1] / "data" / "models"


@pytest.mark.parametrize("name", NAMES)
def test_the_flat_settings_interface_is_unchanged(name: str) -> None:
    cls = get_predictor_class(name)
    assert cls.setting_names() == SETTING_NAMES
    default = make_predictor(name).get_settings()
    assert default == DEFAULT_SETTINGS and list(default) == SETTING_NAMES
    assert make_predictor(name, init_D=0.02).get_settings() == {**DEFAULT_SETTINGS, "init_D": 0.02}
    custom = make_predictor(name, **CUSTOM).get_settings()
    assert custom == {"param": "euler", **CUSTOM} and list(custom) == SETTING_NAMES
    assert type(custom["init_D"]) is list  # values come back as given


def test_the_lwpr_settings_are_held_in_one_lwpr_settings_object(data) -> None:
    from dataclasses import replace

    from pushpredict_core.lwpr import LWPRSettings
    from pushpredict_core.predictors.lwpr import LWPR_DEFAULTS

    m = _lwpr("LWPR-G")
    assert isinstance(m.lwpr, LWPRSettings) and m.lwpr == LWPR_DEFAULTS
    assert LWPR_DEFAULTS == replace(LWPRSettings(), init_D=0.5, w_gen=0.2, w_prune=0.9)  # the rest: the library's
    m = _lwpr("LWPR-G", init_D=0.02, meta=True).fit(data[0][:4])
    assert m.lwpr == replace(LWPR_DEFAULTS, init_D=0.02, meta=True)
    # the fitted model has exactly these settings plus the data's scales
    s = m.model_.settings
    assert s == replace(m.lwpr, norm_in=s.norm_in, norm_out=s.norm_out)
    assert np.asarray(s.norm_in).shape == (18,) and np.asarray(s.norm_out).shape == (6,)


def test_lwpr_settings_the_predictors_do_not_take_are_refused() -> None:
    for key in ("kernel", "init_S2", "norm_in", "norm_out"):
        with pytest.raises(ValidationError, match=rf"LWPR-G: unknown setting\(s\) \['{key}'\]"):
            make_predictor("LWPR-G", **{key: 1.0})
    with pytest.raises(TypeError, match=r"unexpected keyword argument\(s\) \['kernel'\]"):
        get_predictor_class("LWPR-G")(kernel="bisquare")


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"diag_only": "yes"}, "LWPR-G: diag_only must be true or false"),
        ({"init_D": "abc"}, "LWPR-G: init_D must be numeric, got 'abc'"),
        ({"max_rfs": 0}, "LWPR-G: max_rfs must be a positive integer"),
        ({"tau_lambda": 2.0}, r"LWPR-G: tau_lambda must lie in \[0, 1\]"),
        ({"init_D": np.eye(18).tolist()}, "LWPR-G: init_D must be a positive scalar or a list .*not a matrix"),
    ],
)
def test_bad_lwpr_settings_are_refused_at_fit_and_at_load(lwpr_g, data, settings: dict[str, Any], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        make_predictor("LWPR-G", **settings).fit(data[0][:2])
    arrays, meta = lwpr_g.get_state()
    meta = {**meta, "settings": {**meta["settings"], **settings}}
    with pytest.raises(ValidationError, match=match):
        get_predictor_class("LWPR-G").from_state(arrays, meta)


def test_a_model_file_written_before_the_settings_object_loads_and_predicts_identically() -> None:
    """tests/data/models/lwpr-ga-v1.npz was written by the code before LWPRSettings (see the README there)."""
    from pushpredict_core.modelfile import load_model

    m, meta = load_model(MODELS / "lwpr-ga-v1.npz")
    assert isinstance(m, LWPRPredictor) and m.name == "LWPR-GA"
    assert m.get_settings() == {"param": "euler", **CUSTOM, "meta": False} == meta["settings"]
    with np.load(MODELS / "lwpr-ga-v1.expected.npz") as z:
        want = {k: z[k] for k in z.files}
    pos, quat, conf = m.rollout(want["finger_pos"], want["finger_quat"], want["object_pos0"], want["object_quat0"],
                                rng=0)
    # the same to the last bits: numpy's AVX-512 kernels (exp, trigonometry) round some results one ulp
    # apart from the AVX2 ones of the machine that wrote the file (bit for bit there, and here with
    # NPY_DISABLE_CPU_FEATURES set to the AVX-512 features; tests/data/models/README.md)
    for got, key in ((pos, "pos"), (quat, "quat"), (conf, "conf")):
        np.testing.assert_allclose(got, want[key], rtol=1e-12, atol=1e-15)


def test_model_files_keep_the_settings_as_given(data, tmp_path: Path) -> None:
    from pushpredict_core.modelfile import load_model, save_model

    m = _lwpr("LWPR-G", init_D=[0.4] * 18, w_gen=0.25).fit(data[0][:4])
    again, meta = load_model(save_model(tmp_path / "m.npz", m))
    assert meta["settings"] == m.get_settings() == again.get_settings()
    assert again.get_settings()["init_D"] == [0.4] * 18 and again.lwpr == m.lwpr
