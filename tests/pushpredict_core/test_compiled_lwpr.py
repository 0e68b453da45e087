"""The compiled LWPR training (pushpredict_core.compiled_lwpr) against the numpy reference.

Both engines apply the same update rules in the same order; only sums are accumulated
in another order, so every learned value must agree to rounding, the receptive field
counts, projection counts and prune counts exactly, on the same data and seed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from sliding_block import sliding_episodes

from pushpredict_core.errors import ValidationError
from pushpredict_core.lwpr import LWPR
from pushpredict_core.predictors import make_predictor
from pushpredict_core.predictors.lwpr import LWPRPredictor

RTOL, ATOL = 1e-9, 1e-12


def cross(X: np.ndarray) -> np.ndarray:
    """The 2-D "cross" function of the LWPR papers (as test_lwpr.py)."""
    x1, x2 = X[:, 0], X[:, 1]
    return np.maximum.reduce(
        [np.exp(-10 * x1**2), np.exp(-50 * x2**2), 1.25 * np.exp(-5 * (x1**2 + x2**2))]
    )


def cross_data(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points of the library's cross.c: uniform inputs, uniform noise in [-0.05, 0.05]."""
    X = rng.uniform(-1, 1, (n, 2))
    return X, cross(X) + rng.uniform(-0.05, 0.05, n)


def push_like(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """18 inputs near a 4-D manifold, 6 outputs (as bench/bench_lwpr.py)."""
    Z = rng.uniform(-1, 1, (n, 4))
    A = rng.standard_normal((4, 18))
    X = np.tanh(Z @ A) + 0.01 * rng.standard_normal((n, 18))
    W = rng.standard_normal((4, 6)) / 2.0
    Y = np.tanh(Z @ W) + 0.3 * np.sin(2.0 * Z[:, :1]) * Z[:, 1:2]
    Y += 0.02 * rng.standard_normal((n, 6))
    return X, Y


def _make(engine: str, **kw: Any) -> LWPR:
    model = LWPR(**kw)
    model._engine = engine
    return model


def _train_both(kw: dict[str, Any], X: np.ndarray, Y: np.ndarray, epochs: int,
                seed: int = 0) -> tuple[LWPR, LWPR]:
    """The same settings, data and visiting orders through both engines."""
    models = []
    for engine in ("numpy", "compiled"):
        rng = np.random.default_rng(seed)
        model = _make(engine, **kw)
        for _ in range(epochs):
            perm = rng.permutation(len(X))
            model.partial_fit(X[perm], Y[perm])
        models.append(model)
    return models[0], models[1]


def assert_same_model(a: LWPR, b: LWPR, X: np.ndarray, tol: float = 1e-9) -> None:
    """Same RFs (counts exact, every learned array to rounding) and the same predictions.

    A learned array agrees to ``tol`` times its largest magnitude (sufficient statistics
    of nearly constant inputs are differences of nearly equal numbers, where the rounding
    of the last bit of an activation shows in the 7th digit of a 1e-20)."""
    np.testing.assert_array_equal(a.n_rfs_, b.n_rfs_)
    np.testing.assert_array_equal(a.n_pruned_, b.n_pruned_)
    np.testing.assert_array_equal(a.n_projections(), b.n_projections())
    sa, sb = a.get_state(), b.get_state()
    assert sa.keys() == sb.keys()
    for key, va in sa.items():
        vb = sb[key]
        if not isinstance(va, np.ndarray):
            assert va == vb, key
        elif va.dtype.kind in "biu":
            np.testing.assert_array_equal(va, vb, err_msg=key)
        else:
            scale = float(np.max(np.abs(va))) if va.size else 0.0
            np.testing.assert_allclose(vb, va, rtol=tol, atol=tol * scale + ATOL, err_msg=key)
    ya, ca = a.predict(X, return_conf=True)
    yb, cb = b.predict(X, return_conf=True)
    np.testing.assert_allclose(yb, ya, rtol=RTOL, atol=ATOL)
    # the confidence bound is the square root of a difference of nearly equal sums where one
    # RF dominates, so rounding of 1e-16 in the model shows as up to 1e-8 there
    np.testing.assert_allclose(cb, ca, rtol=RTOL, atol=1e-6)
    np.testing.assert_allclose(b.max_activation(X), a.max_activation(X), rtol=RTOL, atol=ATOL)


def test_compiled_is_the_default_and_bad_engine_is_refused() -> None:
    model = LWPR()
    assert model._engine == "compiled"
    model._engine = "fortran"
    with pytest.raises(ValidationError, match="LWPR engine must be one of"):
        model.fit(np.zeros((3, 2)), np.zeros(3))


@pytest.mark.parametrize(
    ("diag_only", "meta"),
    [(False, True), (True, False), (True, True)],
    ids=["full-meta", "diag", "diag-meta"],
)
def test_cross_2d(diag_only: bool, meta: bool) -> None:
    """(a) The library's 2-D cross example (full metric with meta learning) and the
    predictors' configuration (diagonal metric, with and without meta learning)."""
    rng = np.random.default_rng(0)
    X, y = cross_data(rng, 500)
    kw = dict(init_D=50.0, init_alpha=250.0, w_gen=0.2, diag_only=diag_only, meta=meta)
    a, b = _train_both(kw, X, y, epochs=2)
    assert a.n_rfs_[0] > 20
    Xt = rng.uniform(-1.1, 1.1, (300, 2))
    assert_same_model(a, b, Xt)
    assert np.mean((b.predict(Xt) - cross(Xt)) ** 2) / np.var(cross(Xt)) < 0.2


@pytest.mark.parametrize("meta", [False, True], ids=["plain", "meta"])
def test_push_like_18_inputs_6_outputs(meta: bool) -> None:
    """(b) An 18-input, 6-output map near a 4-D manifold, normalised, with the LWPR
    predictors' settings (init_D 0.5, w_gen 0.2, w_prune 0.9, diagonal metric)."""
    rng = np.random.default_rng(1)
    X, Y = push_like(500, rng)
    kw = dict(init_D=0.5, w_gen=0.2, w_prune=0.9, meta=meta, norm_in=X.std(axis=0),
              norm_out=Y.std(axis=0))
    a, b = _train_both(kw, X, Y, epochs=1)
    assert np.all(a.n_rfs_ > 20)
    assert_same_model(a, b, push_like(200, np.random.default_rng(2))[0])


def _record_adds(model: LWPR) -> list[int]:
    """Wrap the numpy engine's _add_rf to record its template index (-1: none)."""
    templates: list[int] = []
    add = model._add_rf

    def recording(out: int, tmpl: int, xn: np.ndarray, yn: float) -> None:
        templates.append(tmpl)
        add(out, tmpl, xn, yn)

    model._add_rf = recording  # type: ignore[method-assign]
    return templates


@pytest.mark.parametrize("case", ["cross", "push-like"])
def test_add_prune_and_new_projections(case: str) -> None:
    """(c) RFs added with and without a template, RFs pruned, projections added and
    the projection capacity enlarged, all happening, and the same in both engines."""
    rng = np.random.default_rng(3)
    if case == "cross":
        X, Y = cross_data(rng, 500)
        kw: dict[str, Any] = dict(init_D=50.0, init_alpha=250.0, w_gen=0.2, w_prune=0.5,
                                  diag_only=False, meta=True)
        epochs = 2
    else:
        X, Y = push_like(500, rng)
        kw = dict(init_D=0.5, w_gen=0.2, w_prune=0.6, init_lambda=0.95, final_lambda=0.99,
                  norm_in=X.std(axis=0), norm_out=Y.std(axis=0))
        epochs = 1
    ref = _make("numpy", **kw)
    ref.partial_fit(X[:1], Y[:1])
    templates = _record_adds(ref)
    fast = _make("compiled", **kw).partial_fit(X[:1], Y[:1])
    order = np.random.default_rng(4)
    for _ in range(epochs):
        perm = order.permutation(len(X))
        ref.partial_fit(X[perm], Y[perm])
        fast.partial_fit(X[perm], Y[perm])
    assert min(templates) == -1  # new RFs with the initial metric
    if case == "cross":
        assert max(templates) >= 0  # and with the metric of the nearest trustworthy RF
    assert ref.n_pruned_.sum() > 0
    if case == "push-like":
        assert ref._R > 3 and ref.n_projections().max() > 2  # capacity grew from min(n_in, 3)
    assert fast._R == ref._R
    assert_same_model(ref, fast, X[:200])


def test_tied_activations_pick_the_first_rf() -> None:
    """A sample exactly between two RFs activates both equally: the first one is the
    template of the new RF (np.argmax's tie rule), in both engines."""
    X = np.array([-0.5, 0.5] * 5 + [0.0] + [-0.05, 0.05] * 3)[:, None]
    y = X[:, 0] + 1.0  # the two RFs' beta0 differ, so the template shows in the new RF
    kw = dict(init_D=20.0, w_gen=0.2, update_D=False)
    ref = _make("numpy", **kw).partial_fit(X[:1], y[:1])
    templates = _record_adds(ref)
    ref.partial_fit(X[1:], y[1:])
    fast = _make("compiled", **kw).partial_fit(X[:1], y[:1]).partial_fit(X[1:], y[1:])
    assert templates == [-1, 0]
    assert_same_model(ref, fast, np.linspace(-1, 1, 41)[:, None])


@pytest.mark.parametrize(
    "kw",
    [
        dict(kernel="bisquare", init_D=30.0, w_gen=0.2, w_prune=0.6),
        dict(init_D=30.0, w_gen=0.2, max_rfs=6),
        dict(init_D=[30.0, 60.0], w_gen=0.2, update_D=False, norm_in=[2.0, 0.5], norm_out=3.0),
        dict(init_D=np.array([[40.0, 5.0], [5.0, 30.0]]), diag_only=False, w_gen=0.3),
    ],
    ids=["bisquare", "max_rfs", "fixed-metric-scaled", "full-init_D"],
)
def test_other_settings(kw: dict[str, Any]) -> None:
    """Kernels, caps, fixed metrics, scalings and a non-diagonal initial metric."""
    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, (300, 2))
    Y = np.column_stack([cross(X), np.sin(2 * X[:, 0]) * X[:, 1]])
    a, b = _train_both(kw, X, Y, epochs=2)
    assert_same_model(a, b, rng.uniform(-1.2, 1.2, (200, 2)))


def test_one_input() -> None:
    rng = np.random.default_rng(6)
    X = rng.uniform(-1, 1, (300, 1))
    y = np.sin(3 * X[:, 0]) + 0.05 * rng.standard_normal(300)
    a, b = _train_both(dict(init_D=20.0, w_gen=0.3, meta=True), X, y, epochs=3)
    assert_same_model(a, b, np.linspace(-1, 1, 50)[:, None])


@pytest.mark.parametrize(("first", "second"), [("numpy", "compiled"), ("compiled", "numpy")])
def test_saved_model_continues_in_the_other_engine(first: str, second: str) -> None:
    """(d) A model saved with get_state from one engine and rebuilt with from_state
    continues training in the other exactly as it would have in the first."""
    rng = np.random.default_rng(7)
    X, Y = push_like(500, rng)
    kw = dict(init_D=0.5, w_gen=0.2, w_prune=0.9, norm_in=X.std(axis=0), norm_out=Y.std(axis=0))
    model = _make(first, **kw).partial_fit(X[:250], Y[:250])
    moved = LWPR.from_state(model.get_state())
    moved._engine = second
    stayed = LWPR.from_state(model.get_state())
    stayed._engine = first
    moved.partial_fit(X[250:], Y[250:])
    stayed.partial_fit(X[250:], Y[250:])
    assert moved.n_data_ == stayed.n_data_ == 500
    assert_same_model(stayed, moved, X[:200])


def test_engine_switch_within_one_model() -> None:
    rng = np.random.default_rng(8)
    X, y = cross_data(rng, 400)
    kw = dict(init_D=50.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=True)
    ref = _make("numpy", **kw).partial_fit(X, y)
    mixed = _make("compiled", **kw).partial_fit(X[:200], y[:200])
    mixed._engine = "numpy"
    mixed.partial_fit(X[200:300], y[200:300])
    mixed._engine = "compiled"
    mixed.partial_fit(X[300:], y[300:])
    assert_same_model(ref, mixed, X)


def test_lwpr_predictor_same_with_either_engine(monkeypatch: pytest.MonkeyPatch) -> None:
    """LWPR-G (predictors' defaults, shuffled) trains the same model with either engine."""
    train, test = sliding_episodes(12, 21, 25), sliding_episodes(3, 22, 25)
    fast = make_predictor("LWPR-G", init_D=0.5, w_gen=0.2).fit(train)
    assert isinstance(fast, LWPRPredictor) and fast.model_._engine == "compiled"
    monkeypatch.setattr(LWPR, "_engine", "numpy")
    ref = make_predictor("LWPR-G", init_D=0.5, w_gen=0.2).fit(train)
    assert isinstance(ref, LWPRPredictor) and ref.model_._engine == "numpy"
    X, _ = ref._samples(test)
    # inputs that are constant in these pushes are divided by min_scale (1e-6), and the
    # statistics of their noise are cancellations (see assert_same_model): 1e-9 of U's scale
    assert_same_model(ref.model_, fast.model_, X, tol=1e-7)
    args = (np.stack([e.finger_pos for e in test]), np.stack([e.finger_quat for e in test]),
            np.stack([e.object_pos[0] for e in test]), np.stack([e.object_quat[0] for e in test]))
    a = ref.rollout(*args)
    b = fast.rollout(*args)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-9, atol=1e-12)
