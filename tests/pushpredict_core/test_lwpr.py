"""Tests of the hand-written LWPR (pushpredict_core.lwpr).

Reference figures of the original C library (Klanke/Vijayakumar ``lwpr``) are
single runs on random data we cannot reproduce, so the cross tests use a fixed
set of seeds and compare the median over seeds with them.

The cross data follow the library's example ``cross.c``: inputs uniform in
[-1, 1]^2, targets with uniform noise in [-0.05, 0.05] (``0.1*URAND()-0.05``),
init_D 50 I, init_alpha 250, w_gen 0.2; the full distance metric with meta
learning as in the library's ``test_lwpr_2D.m`` (500 points, a new random order
each epoch, noiseless 41 x 41 test grid, nMSE = MSE / variance of the test
targets). Checked during development against a C re-typing of the library's
``lwpr_aux.c`` fed the same data: predictions agree to 1e-14 after 20 epochs
(2-D and 20-D); over 40 seeds the library's rules give median nMSE 0.0774 /
0.0485 / 0.0294 after 1 / 5 / 20 epochs on this data, and 0.083 / 0.053 /
0.035 with Gaussian noise of sd 0.1 instead.
"""

from __future__ import annotations

import json
from dataclasses import FrozenInstanceError, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pushpredict_core.errors import NotFittedError, ValidationError
from pushpredict_core.lwpr import LWPR, LWPRSettings


def cross(X: np.ndarray) -> np.ndarray:
    """The 2-D "cross" test function of the LWPR papers, X shape (N, 2)."""
    x1, x2 = X[:, 0], X[:, 1]
    return np.maximum.reduce(
        [np.exp(-10 * x1**2), np.exp(-50 * x2**2), 1.25 * np.exp(-5 * (x1**2 + x2**2))]
    )


def grid_41() -> np.ndarray:
    g = np.linspace(-1.0, 1.0, 41)
    return np.array([[a, b] for a in g for b in g])


def nmse(pred: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean((pred - truth) ** 2) / np.var(truth))


def cross_data(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` training points of cross.c: uniform inputs, uniform noise in [-0.05, 0.05]."""
    X = rng.uniform(-1, 1, (n, 2))
    return X, cross(X) + rng.uniform(-0.05, 0.05, n)


def train_cross(
    model: LWPR, X: np.ndarray, y: np.ndarray, Xt: np.ndarray, yt: np.ndarray,
    rng: np.random.Generator, epochs: tuple[int, ...],
) -> dict[int, tuple[float, int]]:
    """Train epoch by epoch in a fresh random order (as test_lwpr_2D.m)."""
    out = {}
    for ep in range(1, max(epochs) + 1):
        perm = rng.permutation(len(X))
        model.partial_fit(X[perm], y[perm])
        if ep in epochs:
            out[ep] = (nmse(model.predict(Xt), yt), int(model.n_rfs_[0]))
    return out


# ----------------------------------------------------------- acceptance tests
CROSS_C_NMSE = {1: 0.076, 5: 0.049, 20: 0.029}  # C library, init_D 50 I, alpha 250, w_gen 0.2


@pytest.mark.slow
def test_cross_2d_matches_c_library() -> None:
    # Settings and data: see the module docstring.
    Xt = grid_41()
    yt = cross(Xt)
    runs = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        X, y = cross_data(rng, 500)
        model = LWPR(init_D=50.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=True)
        runs.append(train_cross(model, X, y, Xt, yt, rng, (1, 5, 20)))
    med = {ep: float(np.median([r[ep][0] for r in runs])) for ep in (1, 5, 20)}
    n_rfs = [r[20][1] for r in runs]
    # The acceptance figures: within 10% of the C library at 1, 5 and 20 epochs.
    # Measured medians (seeds 0-4): 0.0775, 0.0465, 0.0273; RFs 46-50 after 20 epochs.
    for ep in (1, 5, 20):
        assert med[ep] <= 1.1 * CROSS_C_NMSE[ep], (ep, med)
    assert all(40 <= n <= 60 for n in n_rfs), n_rfs  # "about 50" in the C library


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="Known gap to the issue's figure: 0.0177 (57 RFs) against 1.1 x 0.014; the C library's own update "
    "rules, re-run on the same data, give the same 0.0177 (seeds 0-5: 0.011-0.019), so the C figure is one "
    "favourable run. Kept at the issue's bound so the gap stays visible; strict, so a fix makes it fail loudly.",
)
def test_cross_embedded_in_20d() -> None:
    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((20, 20)))
    X2, y = cross_data(rng, 2000)
    Xt2 = grid_41()
    model = LWPR(
        init_D=0.25, init_alpha=250.0, w_gen=0.2, w_prune=0.7, diag_only=False, meta=True
    )
    res = train_cross(model, X2 @ Q[:, :2].T, y, Xt2 @ Q[:, :2].T, cross(Xt2), rng, (20,))
    err, n_rfs = res[20]
    # The acceptance figure: within 10% of the C library's nMSE 0.014 (56 RFs).
    # Measured: 0.0177 with 57 RFs, identical (to 1e-14) to the C library's rules on the
    # same data; over seeds 0-5 those rules give 0.011-0.019, median 0.0174 (56 RFs).
    # This figure is NOT met; the bound stays at the figure (the lead decides).
    assert err <= 1.1 * 0.014, err
    assert 45 <= n_rfs <= 67, n_rfs  # 56 +- 20%
    assert np.all(model.n_projections() >= 2)


# ------------------------------------------------------------- analytic cases
def test_linear_function_learned_by_one_rf() -> None:
    rng = np.random.default_rng(1)
    # one input: the single PLS projection is a weighted least-squares fit, exact
    X = rng.uniform(-1, 1, (400, 1))
    model = LWPR(init_D=1e-4, w_gen=0.1, update_D=False).fit(X, 0.7 * X[:, 0] + 0.5)
    assert model.n_rfs_.tolist() == [1]
    Xt = rng.uniform(-1, 1, (100, 1))
    np.testing.assert_allclose(model.predict(Xt), 0.7 * Xt[:, 0] + 0.5, atol=1e-10)
    # two inputs: incremental PLS converges as the early statistics are forgotten
    X = rng.uniform(-1, 1, (400, 2))
    a = np.array([0.7, -1.3])
    Xt = rng.uniform(-1, 1, (100, 2))
    errs = []
    for epochs in (1, 5, 10):
        model = LWPR(init_D=1e-4, w_gen=0.1, update_D=False).fit(X, X @ a + 0.5, n_epochs=epochs)
        assert model.n_rfs_.tolist() == [1]
        errs.append(np.abs(model.predict(Xt) - (Xt @ a + 0.5)).max())
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 2e-3, errs


def test_constant_data_predicts_constant() -> None:
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (300, 2))
    Y = np.column_stack([np.full(300, 3.0), np.full(300, -1.5)])
    model = LWPR().fit(X, Y)
    yp, conf = model.predict(X[:50], return_conf=True)
    assert yp.shape == (50, 2)
    np.testing.assert_allclose(yp, np.broadcast_to([3.0, -1.5], (50, 2)), atol=1e-12)
    assert np.all(conf < 1e-5)


def test_partial_fit_in_halves_equals_fit() -> None:
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (300, 2))
    Y = np.column_stack([cross(X), np.sin(3 * X[:, 0])])
    kw: dict[str, Any] = dict(
        init_D=50.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=True, w_prune=0.9
    )
    whole = LWPR(**kw).fit(X, Y)
    halves = LWPR(**kw).partial_fit(X[:150], Y[:150]).partial_fit(X[150:], Y[150:])
    s1, s2 = whole.get_state(), halves.get_state()
    assert s1.keys() == s2.keys()
    for key in s1:
        if isinstance(s1[key], np.ndarray):
            np.testing.assert_array_equal(s1[key], s2[key], err_msg=key)
        else:
            assert s1[key] == s2[key], key


@pytest.mark.parametrize("diag_only", [False, True])
def test_vectorised_update_equals_per_rf_loop(diag_only: bool) -> None:
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (200, 3))
    Y = np.column_stack([cross(X[:, :2]) + 0.1 * X[:, 2], X[:, 0] * X[:, 1]])
    kw: dict[str, Any] = dict(
        init_D=20.0, init_alpha=100.0, w_gen=0.3, diag_only=diag_only, meta=True, w_prune=0.8
    )
    fast = LWPR(**kw)
    fast._engine = "numpy"  # the vectorised numpy code (the compiled engine: test_compiled_lwpr.py)
    fast.fit(X, Y, n_epochs=2)
    slow = LWPR(**kw)
    slow._loop_rfs = True
    slow.fit(X, Y, n_epochs=2)
    s1, s2 = fast.get_state(), slow.get_state()
    for key in s1:
        if isinstance(s1[key], np.ndarray):
            np.testing.assert_allclose(s1[key], s2[key], rtol=1e-9, atol=1e-12, err_msg=key)


def test_outputs_are_learned_independently() -> None:
    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, (300, 2))
    Y = np.column_stack([cross(X), np.cos(2 * X[:, 1]), X[:, 0] ** 2])
    kw: dict[str, Any] = dict(init_D=30.0, w_gen=0.2, diag_only=False, meta=True)
    joint = LWPR(**kw).fit(X, Y, n_epochs=2)
    Xt = rng.uniform(-1, 1, (200, 2))
    yj, cj = joint.predict(Xt, return_conf=True)
    for o in range(3):
        single = LWPR(**kw).fit(X, Y[:, o], n_epochs=2)
        ys, cs = single.predict(Xt, return_conf=True)
        assert ys.shape == (200,)
        np.testing.assert_allclose(yj[:, o], ys, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(cj[:, o], cs, rtol=1e-10, atol=1e-12)
        assert joint.n_rfs_[o] == single.n_rfs_[0]


def test_confidence_grows_away_from_data_and_is_inf_outside() -> None:
    rng = np.random.default_rng(6)
    X = rng.uniform(-1, 1, (500, 2))
    y = cross(X) + 0.1 * rng.standard_normal(500)
    model = LWPR(init_D=50.0, init_alpha=250.0, w_gen=0.2).fit(X, y, n_epochs=3)
    _, conf = model.predict(np.array([[0.0, 0.0], [0.5, 0.5], [50.0, 50.0]]), return_conf=True)
    assert np.all(np.isfinite(conf[:2])) and np.all(conf[:2] > 0)
    assert conf[2] == np.inf


def test_norm_in_out_scaling_is_equivariant() -> None:
    rng = np.random.default_rng(7)
    X = rng.uniform(-1, 1, (300, 2))
    y = cross(X)
    base = LWPR(init_D=40.0, w_gen=0.2).fit(X, y)
    scaled = LWPR(init_D=40.0, w_gen=0.2, norm_in=[10.0, 0.1], norm_out=5.0).fit(
        X * [10.0, 0.1], 5.0 * y
    )
    Xt = rng.uniform(-1, 1, (100, 2))
    np.testing.assert_allclose(scaled.predict(Xt * [10.0, 0.1]), 5.0 * base.predict(Xt),
                               rtol=1e-9, atol=1e-12)


def test_bisquare_kernel_and_max_rfs() -> None:
    rng = np.random.default_rng(8)
    X = rng.uniform(-1, 1, (400, 2))
    y = cross(X)
    model = LWPR(init_D=50.0, w_gen=0.2, kernel="bisquare").fit(X, y, n_epochs=2)
    assert nmse(model.predict(X), y) < 0.2
    capped = LWPR(init_D=50.0, w_gen=0.2, max_rfs=5).fit(X, y)
    assert capped.n_rfs_.tolist() == [5]


def test_state_round_trip_through_npz_and_json(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    X = rng.uniform(-1, 1, (300, 2))
    Y = np.column_stack([cross(X), X[:, 0]])
    model = LWPR(init_D=[30.0, 60.0], init_alpha=200.0, w_gen=0.2, meta=True).fit(X, Y)
    state = model.get_state()
    arrays: dict[str, Any] = {k: v for k, v in state.items() if isinstance(v, np.ndarray)}
    scalars = {k: v for k, v in state.items() if not isinstance(v, np.ndarray)}
    np.savez(tmp_path / "m.npz", **arrays)
    (tmp_path / "m.json").write_text(json.dumps(scalars))
    with np.load(tmp_path / "m.npz", allow_pickle=False) as npz:
        loaded = {k: npz[k] for k in npz.files}
    loaded.update(json.loads((tmp_path / "m.json").read_text()))
    again = LWPR.from_state(loaded)
    Xt = rng.uniform(-1.2, 1.2, (400, 2))
    y1, c1 = model.predict(Xt, return_conf=True)
    y2, c2 = again.predict(Xt, return_conf=True)
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(c1, c2)
    # the settings come back as they were, and so does the whole state
    assert isinstance(again.settings, LWPRSettings) and again.settings == model.settings
    assert again.settings.init_D is not model.settings.init_D  # an array now, equal by value
    again_state = again.get_state()
    assert again_state.keys() == state.keys()
    for key, v in state.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(again_state[key], v, err_msg=key)
        else:
            assert again_state[key] == v, key
    # training continues identically
    model.partial_fit(X[:50], Y[:50])
    again.partial_fit(X[:50], Y[:50])
    np.testing.assert_array_equal(model.predict(Xt), again.predict(Xt))


# ----------------------------------------------------------------- error paths
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(init_D=np.array([[1.0, 2.0], [2.0, 1.0]]), diag_only=False), "positive definite"),
        (dict(init_D=-3.0), "positive definite"),
        (dict(init_D=np.array([[1.0, 0.5], [0.0, 1.0]]), diag_only=False), "symmetric"),
        (dict(init_D=np.eye(3)), "init_D must be a scalar"),
        (dict(init_D=np.array([[2.0, 0.5], [0.5, 2.0]])), "diagonal when diag_only"),
        (dict(w_gen=0.0), "w_gen must lie in"),
        (dict(w_gen=1.0), "w_gen must lie in"),
        (dict(w_prune=0.0), "w_prune"),
        (dict(init_alpha=0.0), "init_alpha"),
        (dict(init_lambda=1.5), "init_lambda"),
        (dict(tau_lambda=-0.1), "tau_lambda"),
        (dict(meta_rate=-1.0), "meta_rate"),
        (dict(penalty=-1.0), "penalty"),
        (dict(add_threshold=0.0), "add_threshold"),
        (dict(init_S2=0.0), "init_S2"),
        (dict(kernel="cauchy"), "kernel"),
        (dict(norm_in=[1.0, 0.0]), "norm_in"),
        (dict(norm_out=[1.0, 2.0]), "norm_out"),
        (dict(max_rfs=0), "max_rfs"),
    ],
)
def test_bad_settings(kwargs: dict, match: str) -> None:
    X = np.zeros((3, 2))
    with pytest.raises(ValidationError, match=match):
        LWPR(**kwargs).fit(X, np.zeros(3))


def test_bad_data() -> None:
    X = np.zeros((4, 2))
    with pytest.raises(ValidationError, match="X contains NaN"):
        LWPR().fit(np.array([[0.0, np.nan]] * 4), np.zeros(4))
    with pytest.raises(ValidationError, match="y contains NaN"):
        LWPR().fit(X, np.array([0.0, np.inf, 0.0, 0.0]))
    with pytest.raises(ValidationError, match="X must be 2-D"):
        LWPR().fit(np.zeros(4), np.zeros(4))
    with pytest.raises(ValidationError, match="X has 4 rows but y has 3"):
        LWPR().fit(X, np.zeros(3))
    with pytest.raises(ValidationError, match="at least one sample"):
        LWPR().fit(np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(ValidationError, match="n_epochs"):
        LWPR().fit(X, np.zeros(4), n_epochs=0)
    with pytest.raises(ValidationError, match="X must be numeric"):
        LWPR().fit([["a", "b"]], [0.0])
    model = LWPR().fit(X, np.zeros(4))
    with pytest.raises(ValidationError, match="X has 3 columns but the model was fitted with 2"):
        model.predict(np.zeros((1, 3)))
    with pytest.raises(ValidationError, match="X has 3 columns"):
        model.partial_fit(np.zeros((1, 3)), np.zeros(1))
    with pytest.raises(ValidationError, match="y has shape"):
        model.partial_fit(np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValidationError, match="X contains NaN"):
        model.predict(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValidationError, match="cutoff"):
        model.predict(X, cutoff=-1.0)


def test_not_fitted() -> None:
    model = LWPR()
    with pytest.raises(NotFittedError, match="before fit"):
        model.predict(np.zeros((1, 2)))
    with pytest.raises(NotFittedError, match="before fit"):
        model.get_state()
    with pytest.raises(NotFittedError, match="before fit"):
        _ = model.n_rfs_
    with pytest.raises(NotFittedError, match="before fit"):
        model.n_projections()
    with pytest.raises(NotFittedError, match="before fit"):
        model.max_activation(np.zeros((1, 2)))


def test_bad_state() -> None:
    state = LWPR().fit(np.zeros((3, 2)), np.zeros(3)).get_state()
    with pytest.raises(ValidationError, match="state format"):
        LWPR.from_state({**state, "format": "other"})
    with pytest.raises(ValidationError, match="version 99"):
        LWPR.from_state({**state, "version": 99})
    broken = dict(state)
    del broken["rf.M"]
    with pytest.raises(ValidationError, match=r"missing key 'rf\.M'"):
        LWPR.from_state(broken)
    with pytest.raises(ValidationError, match="out-of-range"):
        LWPR.from_state({**state, "rf.out": np.full_like(state["rf.out"], 7)})
    with pytest.raises(ValidationError, match=r"rf\.c has shape"):
        LWPR.from_state({**state, "rf.c": np.zeros((state["rf.c"].shape[0], 5))})


def test_max_activation_is_one_at_centres_and_zero_far_away() -> None:
    rng = np.random.default_rng(10)
    X = rng.uniform(-1, 1, (300, 2))
    Y = np.column_stack([cross(X), X[:, 0]])
    for diag_only in (True, False):
        model = LWPR(init_D=30.0, w_gen=0.2, diag_only=diag_only, norm_in=[2.0, 0.5]).fit(X, Y)
        st = model.get_state()
        centres = st["rf.c"][st["rf.out"] == 1] * [2.0, 0.5]  # raw units
        act = model.max_activation(centres)
        assert act.shape == (len(centres), 2)
        np.testing.assert_allclose(act[:, 1], 1.0, atol=1e-12)
        # brute force: max over the RFs of output 0 of exp(-0.5 |M (x - c)|^2)
        M = st["rf.M"][st["rf.out"] == 0]
        c = st["rf.c"][st["rf.out"] == 0]
        xn = centres[:5] / [2.0, 0.5]
        Ms = M if not diag_only else np.stack([np.diag(m) for m in M])
        ref = np.max(np.exp(-0.5 * np.sum(np.einsum("kij,nkj->nki", Ms, xn[:, None] - c[None]) ** 2,
                                            axis=2)), axis=1)
        np.testing.assert_allclose(act[:5, 0], ref, rtol=1e-10, atol=1e-14)
        assert np.all(model.max_activation(np.array([[60.0, 60.0]])) == 0.0)


# ----------------------------------------------------------------- settings
def test_settings_are_one_frozen_object_with_the_library_defaults() -> None:
    s = LWPRSettings()
    assert LWPRSettings.names() == (
        "init_D", "init_alpha", "w_gen", "w_prune", "diag_only", "update_D", "meta", "meta_rate", "penalty",
        "init_lambda", "final_lambda", "tau_lambda", "add_threshold", "init_S2", "kernel", "norm_in", "norm_out",
        "max_rfs",
    )
    assert s.to_dict() == {
        "init_D": 25.0, "init_alpha": 50.0, "w_gen": 0.1, "w_prune": 1.0, "diag_only": True, "update_D": True,
        "meta": False, "meta_rate": 250.0, "penalty": 1e-6, "init_lambda": 0.999, "final_lambda": 0.99999,
        "tau_lambda": 0.9999, "add_threshold": 0.5, "init_S2": 1e-10, "kernel": "gaussian", "norm_in": None,
        "norm_out": None, "max_rfs": None,
    }
    with pytest.raises(FrozenInstanceError):
        s.w_gen = 0.5  # type: ignore[misc]
    assert LWPR().settings == s
    # keyword settings go through from_dict; values are stored as given
    m = LWPR(init_D=[30.0, 60.0], w_gen=0.2)
    assert m.settings == LWPRSettings.from_dict({"init_D": [30.0, 60.0], "w_gen": 0.2})
    assert m.settings.init_D == [30.0, 60.0]
    assert LWPR(settings=m.settings).settings is m.settings
    base = LWPRSettings(w_gen=0.3)
    assert LWPRSettings.from_dict({"meta": True}, base=base) == LWPRSettings(w_gen=0.3, meta=True)
    assert LWPRSettings(init_D=np.array([1.0, 2.0])) == LWPRSettings(init_D=[1.0, 2.0])
    assert LWPRSettings(init_D=[1.0, 2.0]) != LWPRSettings(init_D=[1.0, 3.0])
    assert hash(LWPRSettings(init_D=np.array([1.0, 2.0]))) == hash(LWPRSettings(init_D=[1.0, 2.0]))


def test_unknown_settings_are_refused() -> None:
    with pytest.raises(ValidationError, match=r"LWPR: unknown setting\(s\) \['w_gen_'\]"):
        LWPR(w_gen_=0.2)
    with pytest.raises(ValidationError, match=r"unknown setting\(s\) \['bandwidth'\]"):
        LWPRSettings.from_dict({"bandwidth": 1.0, "w_gen": 0.2})
    with pytest.raises(TypeError, match="not both"):
        LWPR(settings=LWPRSettings(), w_gen=0.2)
    with pytest.raises(TypeError, match="must be an LWPRSettings"):
        LWPR(settings={"w_gen": 0.2})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("values", "match"),
    [
        ({"w_gen": "0.5"}, "w_gen must lie in"),
        ({"w_gen": True}, "w_gen must lie in"),
        ({"w_prune": np.nan}, "w_prune must be > 0"),
        ({"diag_only": 1}, "diag_only must be true or false, got 1"),
        ({"meta": "yes"}, "meta must be true or false"),
        ({"update_D": None}, "update_D must be true or false"),
        ({"final_lambda": 0.0}, r"final_lambda must lie in \(0, 1\]"),
        ({"init_D": "abc"}, "init_D must be numeric, got 'abc'"),
        ({"init_D": True}, "init_D must be numeric"),
        ({"init_D": [[1.0, 2.0]]}, "init_D must be a square matrix"),
        ({"init_D": [1.0, np.inf]}, "init_D must be a positive scalar"),
        ({"init_D": np.ones((2, 2, 2))}, "init_D must be a positive scalar"),
        ({"init_alpha": [1.0, 2.0]}, "init_alpha must be a positive scalar or a square array"),
        ({"kernel": ["gaussian"]}, "kernel must be one of"),
        ({"max_rfs": 2.5}, "max_rfs must be a positive integer"),
        ({"max_rfs": True}, "max_rfs must be a positive integer"),
        ({"norm_in": [[1.0]]}, "norm_in must be a positive scalar or a 1-D array"),
    ],
)
def test_check_names_the_bad_setting_without_the_data_widths(values: dict[str, Any], match: str) -> None:
    s = LWPRSettings.from_dict(values)
    with pytest.raises(ValidationError, match=match):
        s.check()
    with pytest.raises(ValidationError, match=match):  # and the same at fit
        LWPR(settings=s).fit(np.zeros((3, 2)), np.zeros(3))


def test_check_with_widths_adds_the_shape_rules() -> None:
    s = LWPRSettings(init_D=[1.0, 2.0, 3.0], init_alpha=np.ones((3, 3)), norm_in=[1.0, 2.0, 3.0], norm_out=2.0)
    assert s.check() is s and s.check(3, 1) is s and s.check(3, 4) is s
    with pytest.raises(ValidationError, match="init_D has 3 entries but the model has 2 inputs"):
        s.check(2, 1)
    with pytest.raises(ValidationError, match=r"init_alpha must be a positive scalar or \(4, 4\)"):
        replace(s, init_D=1.0).check(4, 1)
    with pytest.raises(ValidationError, match=r"norm_out must be a positive scalar or array of shape \(2,\)"):
        replace(s, norm_out=[1.0, 2.0, 3.0]).check(3, 2)
    # the derived internals follow the checked settings
    m = LWPR(settings=s).fit(np.zeros((4, 3)), np.zeros(4))
    np.testing.assert_array_equal(m._init_D, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(m._norm_in, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(m._norm_out, [2.0])


def test_state_settings_are_checked_and_unknown_ones_refused() -> None:
    state = LWPR(w_gen=0.2).fit(np.zeros((3, 2)), np.zeros(3)).get_state()
    with pytest.raises(ValidationError, match=r"unknown setting\(s\) \['setting.w_gen_'\]"):
        LWPR.from_state({**state, "setting.w_gen_": 0.2})
    with pytest.raises(ValidationError, match="w_gen must lie in"):
        LWPR.from_state({**state, "setting.w_gen": 1.5})
    broken = dict(state)
    del broken["setting.kernel"]
    with pytest.raises(ValidationError, match=r"missing key 'setting\.kernel'"):
        LWPR.from_state(broken)


def test_a_state_written_before_the_settings_object_loads() -> None:
    """The LWPR state inside a model file written by the code before :class:`LWPRSettings`
    (tests/data/models/lwpr-ga-v1.npz) loads with the settings it was trained with."""
    from pushpredict_core.modelfile import read_model

    arrays, meta = read_model(Path(__file__).parents[1] / "data" / "models" / "lwpr-ga-v1.npz")
    state: dict[str, Any] = dict(meta["state"]["lwpr"])
    state.update({k[5:]: v for k, v in arrays.items() if k.startswith("lwpr.")})
    model = LWPR.from_state(state)
    assert model.settings == replace(
        LWPRSettings(init_D=[0.1] * 24, init_alpha=40.0, w_gen=0.3, w_prune=0.95, meta_rate=200.0,
                     penalty=1e-5, init_lambda=0.99, final_lambda=0.9999, tau_lambda=0.999, add_threshold=0.4,
                     max_rfs=6),
        norm_in=state["setting.norm_in"], norm_out=state["setting.norm_out"],
    )
    assert model.n_in_ == 24 and model.n_out_ == 6 and list(model.n_rfs_) == [6, 2, 2, 2, 2, 2]
