"""Locally Weighted Projection Regression (LWPR), written by hand in numpy.

LWPR (Vijayakumar, D'Souza and Schaal, "Incremental online learning in high
dimensions", Neural Computation 17(12), 2005) learns a nonlinear map online as
a weighted blend of local linear models. Each receptive field (RF) has a
centre ``c``, a distance metric ``D = M^T M`` (``M`` upper triangular), a
Gaussian activation ``w = exp(-0.5 (x-c)^T D (x-c))`` and a local partial
least squares (PLS) regression whose number of projections grows while adding
one still reduces the cross-validated error enough (``add_threshold``). The
distance metric is adapted by stochastic gradient descent on a leave-one-out
cost with a smoothness penalty (``penalty``), optionally with the learning
rates themselves adapted by incremental delta-bar-delta (``meta``). Sufficient
statistics are forgotten with a factor ``lambda`` that moves from
``init_lambda`` to ``final_lambda`` with rate ``tau_lambda``. New RFs are
created where no RF is activated more than ``w_gen``; of two RFs both
activated more than ``w_prune`` one is removed.

Why by hand: no maintained Python package implements LWPR (the reference
implementation is the C library ``lwpr`` by Stefan Klanke and Sethu
Vijayakumar, with MATLAB and defunct Python 2 bindings, LGPL). This module
follows that library's update rules (``lwpr_aux.c``: ``update_means``,
``update_regression``, ``update_distance_metric``, ``check_add_projection``,
``init_rf``, ``update_one_add_prune``, ``predict_conf_one``) including its
numerical safety heuristics, in the library's order of operations; the code is
our own. It was checked against a C re-typing of those rules on identical data
streams: on the 2-D cross function (full metric, meta learning, 20 epochs) and
its 20-D embedding the predictions agree to 1e-14 and the RF counts exactly.

Accuracy against the library's published example figures (cross function,
500 points, init_D 50 I, init_alpha 250, w_gen 0.2, full metric with meta
learning as in ``test_lwpr_2D.m``): the figures (nMSE 0.076 / 0.049 / 0.029
after 1 / 5 / 20 epochs) match data with the example's uniform noise in
[-0.05, 0.05] (``cross.c``); with Gaussian noise of sd 0.1 the same rules give
about 0.083 / 0.053 / 0.035 (median over seeds). The 20-D embedding (init_D
0.25 I, w_prune 0.7, 2000 points, 20 epochs) gives median 0.017 with 56 RFs,
above the quoted single-run 0.014.

Differences from the C library, all deliberate:

* The RFs of all output dimensions live in one pool and are updated together,
  vectorised across RFs (the C library loops over RFs and over outputs). Each
  output dimension still has its own RFs, exactly as in the library; outputs
  are learned independently. The per-RF floats are packed in one 2-D block so
  the active RFs are gathered and scattered with one indexing operation.
* With ``diag_only`` only the diagonals of ``M``, ``D``, the learning rates
  and the meta-learning terms are stored, (K, n_in), and the metric update is
  O(n_in) per RF (as the library's diagonal branch).
* Pruning follows the C library (of the two most activated RFs, the one with
  the smaller ``trace(D)``, i.e. the wider one, is removed; the MATLAB version
  removes the narrower one). A pruned RF's slot is filled with the last RF of
  the pool, as the library does within an output's list; with several outputs
  the order of an output's RFs can then differ from the library's, which only
  matters for exact ties of activation.
* When the last PLS projection of a one-input RF is not yet trustworthy the C
  library reads an undefined element; here the cross-validated error of zero
  projections (the mean-free target) is used.
* ``predict(..., return_conf=True)`` returns ``inf`` where no RF is active
  (the library returns ``1e20``).
* ``max_rfs`` (a cap on the RFs per output) is not in the library.

Training engines: by default the per-sample updates run compiled with numba
(:mod:`pushpredict_core.compiled_lwpr`, every setting: both kernels, diagonal
and full metrics, meta learning on and off); ``model._engine = "numpy"``
selects this module's numpy code, the reference. Both apply the same rules in
the same order and give the same model to rounding (sums are accumulated in
another order); ``tests/pushpredict_core/test_compiled_lwpr.py`` compares them.

Frames and units: inputs and outputs are plain feature vectors; the model does
not interpret them. ``norm_in`` / ``norm_out`` divide inputs and outputs
before learning, as the library's ``norm_in`` / ``norm_out``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import NotFittedError, ValidationError
from pushpredict_core.settings import Settings

__all__ = ["LWPR", "LWPRSettings"]

FloatArray = NDArray[np.float64]

_STATE_FORMAT = "pushpredict.lwpr"
_STATE_VERSION = 2
_KERNELS = ("gaussian", "bisquare")
_ENGINES = ("compiled", "numpy")  # training engines (LWPR._engine)
_ACTIVE_W = 0.001  # the library updates only RFs activated more than this

# Per-RF float arrays of the pool, packed side by side in one 2-D block so that
# the active RFs are gathered and scattered with one indexing operation each.
# Code letters give the trailing shape: "d" = n_in, "r" = projection capacity,
# "m" = metric shape, (n_in,) if diag_only (only the diagonal is stored) else
# (n_in, n_in).
_RF_FIELDS: dict[str, str] = {
    "c": "d",
    "M": "m",
    "D": "m",
    "alpha": "m",
    "b": "m",
    "h": "m",
    "mean_x": "d",
    "var_x": "d",
    "beta0": "",
    "U": "dr",
    "P": "dr",
    "SXresYres": "dr",
    "SSXres": "dr",
    "SSs2": "r",
    "SSYres": "r",
    "beta": "r",
    "sum_w": "r",
    "n_data": "r",
    "lam": "r",
    "sum_e_cv2": "r",
    "H": "r",
    "r": "r",
    "s": "r",
    "sum_e2": "",
    "SSp": "",
}
# Per-RF integer / boolean arrays, kept apart from the float block.
_RF_INT_FIELDS = ("n_reg", "out")
_RF_BOOL_FIELDS = ("trustworthy",)

def _shape_of(code: str, n_in: int, n_r: int, diag_only: bool) -> tuple[int, ...]:
    shape: list[int] = []
    for ch in code:
        if ch == "m":
            shape.extend((n_in,) if diag_only else (n_in, n_in))
        else:
            shape.append(n_in if ch == "d" else n_r)
    return tuple(shape)


def _check_2d(name: str, a: ArrayLike, n_cols: int | None = None) -> FloatArray:
    """Convert ``a`` to a finite float64 array of shape (N, n_cols)."""
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be numeric: {exc}") from exc
    if arr.ndim != 2:
        raise ValidationError(f"{name} must be 2-D (N, n_features), got shape {arr.shape}")
    if n_cols is not None and arr.shape[1] != n_cols:
        raise ValidationError(
            f"{name} has {arr.shape[1]} columns but the model was fitted with {n_cols}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{name} contains NaN or infinite values")
    return arr


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _positive_scalar(name: str, value: Any, *, allow_zero: bool = False) -> float:
    ok = _is_number(value) and np.isfinite(float(value))
    v = float(value) if ok else np.nan
    if not (ok and (v >= 0.0 if allow_zero else v > 0.0)):
        raise ValidationError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def _unit_range(name: str, value: Any, *, closed_low: bool) -> float:
    """A number in (0, 1] (``closed_low``: [0, 1])."""
    v = float(value) if _is_number(value) else np.nan
    if not ((0.0 <= v if closed_low else 0.0 < v) and v <= 1.0):
        raise ValidationError(f"{name} must lie in {'[0' if closed_low else '(0'}, 1], got {value!r}")
    return v


def _float_array(name: str, value: Any) -> FloatArray:
    """``value`` as a float64 array (a scalar, a list, nested lists or an array); not a bool or a string."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
        raise ValidationError(f"{name} must be numeric, got {value!r}")
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be numeric, got {value!r}") from exc


def _init_D_matrix(value: Any, n_in: int | None, diag_only: bool) -> FloatArray | None:
    """Check ``init_D`` and return it as an (n_in, n_in) matrix (None without ``n_in``)."""
    D = _float_array("init_D", value)
    if D.ndim > 2 or D.size == 0 or not np.all(np.isfinite(D)) or (D.ndim < 2 and np.any(D <= 0)):
        raise ValidationError(
            "init_D must be a positive scalar or a list of positive diagonal entries, or a symmetric "
            f"positive definite matrix, got {value!r}"
        )
    if D.ndim == 2:
        if D.shape[0] != D.shape[1]:
            raise ValidationError(f"init_D must be a square matrix, got shape {D.shape}")
        if not np.allclose(D, D.T, rtol=1e-12, atol=1e-12):
            raise ValidationError("init_D must be a finite symmetric matrix")
        try:
            np.linalg.cholesky(D)
        except np.linalg.LinAlgError as exc:
            raise ValidationError("init_D must be positive definite") from exc
        if diag_only and np.any(D != np.diag(np.diag(D))):
            raise ValidationError("init_D must be diagonal when diag_only=True")
    if n_in is None:
        return None
    if D.ndim == 1 and D.shape != (n_in,):
        raise ValidationError(f"init_D has {D.shape[0]} entries but the model has {n_in} inputs")
    if D.ndim == 2 and D.shape != (n_in, n_in):
        raise ValidationError(
            f"init_D must be a scalar, ({n_in},) or ({n_in}, {n_in}), got shape {D.shape}"
        )
    if D.ndim == 0:
        return float(D) * np.eye(n_in)
    return np.diag(D) if D.ndim == 1 else D


def _init_alpha_matrix(value: Any, n_in: int | None) -> FloatArray | None:
    """Check ``init_alpha`` and return it as an (n_in, n_in) matrix (None without ``n_in``)."""
    A = _float_array("init_alpha", value)
    square = A.ndim == 0 or (A.ndim == 2 and A.shape[0] == A.shape[1] and A.size > 0)
    if not square or not np.all(np.isfinite(A)) or np.any(A <= 0):
        raise ValidationError(f"init_alpha must be a positive scalar or a square array of positives, got {value!r}")
    if n_in is None:
        return None
    if A.ndim == 0:
        return np.full((n_in, n_in), float(A))
    if A.shape != (n_in, n_in):
        raise ValidationError(
            f"init_alpha must be a positive scalar or ({n_in}, {n_in}) array of positives"
        )
    return A


def _norm_vector(name: str, value: Any, n: int | None) -> FloatArray | None:
    """Check ``norm_in`` / ``norm_out`` and return it as an (n,) vector (None without ``n``)."""
    if value is None:
        return None if n is None else np.ones(n)
    arr = _float_array(name, value)
    if arr.ndim > 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValidationError(f"{name} must be a positive scalar or a 1-D array of positives, got {value!r}")
    if n is None:
        return None
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValidationError(f"{name} must be a positive scalar or array of shape ({n},)")
    return arr.copy()


def _frozen(v: Any) -> Any:
    """A hashable, comparable form of a setting value (arrays and lists by shape and values)."""
    if isinstance(v, (list, tuple, np.ndarray)):
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            return ("raw", repr(v))
        return ("array", arr.shape, tuple(arr.ravel().tolist()))
    if isinstance(v, np.generic):
        return v.item()
    return v


@dataclass(frozen=True, eq=False)
class LWPRSettings(Settings):
    """The settings of an :class:`LWPR` model (defaults as the C library's ``lwpr_init_model``).

    Values are stored as given (a list stays a list); :meth:`check` validates them, once
    without the data widths (everything that does not depend on them) and again with them.
    Two settings are equal when their values are (arrays and lists compared by value).

    Parameters
    ----------
    init_D : float or array of shape (n_in,) or (n_in, n_in)
        Initial distance metric of new RFs, in normalised input units. A
        scalar means that times the identity, a vector a diagonal matrix.
        Must be symmetric positive definite (and diagonal if ``diag_only``).
    init_alpha : float or array of shape (n_in, n_in)
        Initial learning rates of the distance metric (> 0).
    w_gen : float in (0, 1)
        A new RF is created when no RF of an output is activated more.
    w_prune : float > 0
        When two RFs of an output are activated more, one is removed
        (values >= 1 disable pruning for the Gaussian kernel).
    diag_only : bool
        Adapt only the diagonal of the distance metric.
    update_D : bool
        Adapt the distance metric at all.
    meta : bool
        Adapt the distance-metric learning rates (incremental delta-bar-delta).
    meta_rate : float > 0
        Meta learning rate.
    penalty : float >= 0
        Smoothness penalty on large distance metrics (divided by n_in).
    init_lambda, final_lambda : float in (0, 1]; tau_lambda : float in [0, 1]
        Forgetting-factor schedule: ``lam <- tau*lam + final*(1-tau)``.
    add_threshold : float > 0
        A PLS projection is added when the last one reduced the mean squared
        cross-validated error below this fraction of the previous one.
    init_S2 : float > 0
        Initial value of the projections' sufficient statistic ``SSs2``.
    kernel : {"gaussian", "bisquare"}
        Activation function of the squared Mahalanobis distance.
    norm_in : float or array of shape (n_in,), optional
        Inputs are divided by this before learning (default 1).
    norm_out : float or array of shape (n_out,), optional
        Outputs are divided by this before learning (default 1).
    max_rfs : int, optional
        At most this many RFs per output (not in the library; default none).
    """

    init_D: float | ArrayLike = 25.0
    init_alpha: float | ArrayLike = 50.0
    w_gen: float = 0.1
    w_prune: float = 1.0
    diag_only: bool = True
    update_D: bool = True
    meta: bool = False
    meta_rate: float = 250.0
    penalty: float = 1e-6
    init_lambda: float = 0.999
    final_lambda: float = 0.99999
    tau_lambda: float = 0.9999
    add_threshold: float = 0.5
    init_S2: float = 1e-10
    kernel: str = "gaussian"
    norm_in: float | ArrayLike | None = None
    norm_out: float | ArrayLike | None = None
    max_rfs: int | None = None

    label: ClassVar[str] = "LWPR"  # the fields' order is also that of :meth:`LWPR.get_state`

    def check(self, n_in: int | None = None, n_out: int | None = None) -> LWPRSettings:
        """Validate every setting; returns ``self``.

        Without ``n_in`` / ``n_out`` the rules that need the data widths (the shapes of
        ``init_D``, ``init_alpha``, ``norm_in``, ``norm_out``) are skipped.

        Raises
        ------
        ValidationError
            Naming the first invalid setting.
        """
        w = float(self.w_gen) if _is_number(self.w_gen) else np.nan
        if not (0.0 < w < 1.0):
            raise ValidationError(f"w_gen must lie in (0, 1), got {self.w_gen!r}")
        _positive_scalar("w_prune", self.w_prune)
        for name in ("diag_only", "update_D", "meta"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise ValidationError(f"{name} must be true or false, got {v!r}")
        _positive_scalar("meta_rate", self.meta_rate)
        _positive_scalar("penalty", self.penalty, allow_zero=True)
        _unit_range("init_lambda", self.init_lambda, closed_low=False)
        _unit_range("final_lambda", self.final_lambda, closed_low=False)
        _unit_range("tau_lambda", self.tau_lambda, closed_low=True)
        _positive_scalar("add_threshold", self.add_threshold)
        _positive_scalar("init_S2", self.init_S2)
        if not (isinstance(self.kernel, str) and self.kernel in _KERNELS):
            raise ValidationError(f"kernel must be one of {_KERNELS}, got {self.kernel!r}")
        m = self.max_rfs
        if m is not None and not (_is_number(m) and np.isfinite(float(m)) and int(m) == m and m >= 1):
            raise ValidationError(f"max_rfs must be a positive integer or None, got {m!r}")
        _init_D_matrix(self.init_D, n_in, bool(self.diag_only))
        _init_alpha_matrix(self.init_alpha, n_in)
        _norm_vector("norm_in", self.norm_in, n_in)
        _norm_vector("norm_out", self.norm_out, n_out)
        return self

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LWPRSettings):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def _key(self) -> tuple[Any, ...]:
        return tuple(_frozen(getattr(self, name)) for name in self.names())


class LWPR:
    """Locally Weighted Projection Regression (online, multi-output).

    Parameters (keyword-only)
    ----------
    settings : LWPRSettings, optional
        The model's settings (see there); default the library's.
    **kwargs
        Or the settings by name, as :meth:`LWPRSettings.from_dict` (unknown names are
        refused); not together with ``settings``.  They are checked by :meth:`fit`,
        :meth:`partial_fit` and :meth:`from_state`.

    Attributes
    ----------
    settings : LWPRSettings
        The settings.

    Attributes (after fit)
    ----------
    n_in_, n_out_ : int
        Input and output widths.
    n_rfs_ : ndarray of int, shape (n_out,)
        Number of RFs per output dimension.
    n_pruned_ : ndarray of int, shape (n_out,)
        RFs removed so far per output dimension.
    n_data_ : int
        Number of training samples seen.
    mean_x_, var_x_ : ndarray, shape (n_in,)
        Running mean and variance of the raw inputs (informational, as the library).
    """

    def __init__(self, *, settings: LWPRSettings | None = None, **kwargs: Any) -> None:
        if settings is not None and kwargs:
            raise TypeError("LWPR: give settings or keyword settings, not both")
        if settings is not None and not isinstance(settings, LWPRSettings):
            raise TypeError(f"LWPR: settings must be an LWPRSettings, got {type(settings).__name__}")
        self.settings = settings if settings is not None else LWPRSettings.from_dict(kwargs)
        self._fitted = False
        self._y_1d = False
        # Per-RF looping instead of vectorising; for benchmarks and tests only.
        self._loop_rfs = False

    # ------------------------------------------------------------------ setup
    def _derive(self, n_in: int, n_out: int) -> None:
        """Check the settings against the data widths and derive the internals used in training."""
        s = self.settings.check(n_in, n_out)
        self._diag = bool(s.diag_only)
        self._update_D = bool(s.update_D)
        self._meta = bool(s.meta)
        self._gaussian = s.kernel == "gaussian"
        self._max_rfs = None if s.max_rfs is None else int(s.max_rfs)
        self._w_gen = float(s.w_gen)
        self._w_prune = float(s.w_prune)
        self._meta_rate = float(s.meta_rate)
        self._penalty = float(s.penalty)
        self._init_lambda = float(s.init_lambda)
        self._final_lambda = float(s.final_lambda)
        self._tau_lambda = float(s.tau_lambda)
        self._add_threshold = float(s.add_threshold)
        self._init_S2 = float(s.init_S2)

        # init_D -> matrix, positive definite; its upper Cholesky factor M.
        D0 = _init_D_matrix(s.init_D, n_in, self._diag)
        A0 = _init_alpha_matrix(s.init_alpha, n_in)
        norm_in = _norm_vector("norm_in", s.norm_in, n_in)
        norm_out = _norm_vector("norm_out", s.norm_out, n_out)
        assert D0 is not None and A0 is not None and norm_in is not None and norm_out is not None
        L = np.linalg.cholesky(D0)
        self._init_D = 0.5 * (D0 + D0.T)
        self._init_M = np.triu(L.T)
        if self._diag:
            self._init_D = np.diag(self._init_D).copy()
            self._init_M = np.sqrt(self._init_D)
        self._init_alpha = np.diag(A0).copy() if self._diag else A0
        self._norm_in = norm_in
        self._norm_out = norm_out
        self._tri = np.triu(np.ones((n_in, n_in), dtype=bool))  # used when not diag_only

    def _reset(self, n_in: int, n_out: int) -> None:
        self._derive(n_in, n_out)
        self.n_in_ = n_in
        self.n_out_ = n_out
        self.n_data_ = 0
        self.mean_x_ = np.zeros(n_in)
        self.var_x_ = np.zeros(n_in)
        self.n_pruned_ = np.zeros(n_out, dtype=np.int64)
        self._K = 0
        self._R = min(n_in, 3)  # projection capacity; grows on demand
        self._layout()
        self._blk = np.zeros((16, self._width))
        self._n_reg = np.zeros(16, dtype=np.int64)
        self._out = np.zeros(16, dtype=np.int64)
        self._trust = np.zeros(16, dtype=bool)
        self._mirror_all()
        self._out_idx: list[NDArray[np.intp]] | None = None
        self._fitted = True

    def _mirror_all(self) -> None:
        """Contiguous copies of all RFs' centres and metric factors: the activations of
        every RF are computed for each training sample, and reading them from the
        wide block is strided and slow for thousands of RFs."""
        cap = self._blk.shape[0]
        a, b, _ = self._slots["c"]
        self._cc = np.ascontiguousarray(self._blk[:, a:b])
        a, b, shape = self._slots["M"]
        self._Mc = np.ascontiguousarray(self._blk[:, a:b]).reshape((cap, *shape))

    def _mirror_rows(self, rows: NDArray[np.intp] | list[int]) -> None:
        a, b, _ = self._slots["c"]
        self._cc[rows] = self._blk[rows, a:b]
        a, b, shape = self._slots["M"]
        self._Mc[rows] = self._blk[rows, a:b].reshape((len(rows), *shape))

    def _layout(self) -> None:
        """Column ranges and trailing shapes of the float fields in the RF block."""
        self._slots: dict[str, tuple[int, int, tuple[int, ...]]] = {}
        off = 0
        for name, code in _RF_FIELDS.items():
            shape = _shape_of(code, self.n_in_, self._R, self._diag)
            size = int(np.prod(shape)) if shape else 1
            self._slots[name] = (off, off + size, shape)
            off += size
        self._width = off

    def _views(self, blk: FloatArray) -> dict[str, np.ndarray]:
        """Named views (rows, *trailing shape) into a block of RF rows."""
        n = blk.shape[0]
        return {name: blk[:, a:b].reshape((n, *shape))
                for name, (a, b, shape) in self._slots.items()}

    @property
    def _rf(self) -> dict[str, np.ndarray]:
        """Views of all RFs' fields, first axis = RF (ints/bools included)."""
        K = self._K
        v = self._views(self._blk[:K])
        v["n_reg"] = self._n_reg[:K]
        v["out"] = self._out[:K]
        v["trustworthy"] = self._trust[:K]
        return v

    def _alloc(self, cap: int) -> None:
        """Reallocate the pool with capacity ``cap`` keeping the first K RFs."""
        K = self._K
        blk = np.zeros((cap, self._width))
        blk[:K] = self._blk[:K]
        self._blk = blk
        for name in ("_n_reg", "_out", "_trust"):
            old = getattr(self, name)
            new = np.zeros(cap, dtype=old.dtype)
            new[:K] = old[:K]
            setattr(self, name, new)
        self._mirror_all()

    def _grow_projections(self, n_r: int) -> None:
        """Enlarge the projection capacity to ``n_r``, filling fresh slots."""
        old_r = self._R
        old_views = self._views(self._blk)
        cap = self._blk.shape[0]
        self._R = n_r
        self._layout()
        self._blk = np.zeros((cap, self._width))
        new_views = self._views(self._blk)
        for name, code in _RF_FIELDS.items():
            if "r" in code:
                new_views[name][..., :old_r] = old_views[name]
            else:
                new_views[name][...] = old_views[name]
        rows = np.arange(self._K)
        for j in range(old_r, n_r):
            self._fresh_projection(new_views, rows, j)
        self._mirror_all()

    def _fresh_projection(self, v: dict[str, np.ndarray], rows: NDArray[np.intp], j: int) -> None:
        """Set projection slot ``j`` of ``rows`` (in views ``v``) to the library's
        new-projection values."""
        v["SSs2"][rows, j] = self._init_S2
        v["U"][rows, :, j] = 0.0
        v["U"][rows, j, j] = 1.0
        v["P"][rows, :, j] = 0.0
        v["P"][rows, j, j] = 1.0
        v["sum_w"][rows, j] = 1e-10
        v["lam"][rows, j] = self._init_lambda
        v["n_data"][rows, j] = 0.0

    # ------------------------------------------------------------ public API
    def fit(
        self,
        X: ArrayLike,
        y: ArrayLike,
        *,
        n_epochs: int = 1,
        shuffle: bool = False,
        seed: int | None = None,
    ) -> LWPR:
        """Reset the model and train it for ``n_epochs`` passes over (X, y).

        Parameters
        ----------
        X : array of shape (N, n_in)
            Inputs.
        y : array of shape (N,) or (N, n_out)
            Outputs; each output dimension gets its own receptive fields.
        n_epochs : int
            Number of passes.
        shuffle : bool
            Visit the samples in a new random order each epoch (from ``seed``);
            otherwise in the given order.
        seed : int, optional
            Seed of the shuffling.

        Returns
        -------
        self
        """
        Xa, Ya = self._check_xy(X, y, fitted=False)
        if int(n_epochs) != n_epochs or n_epochs < 1:
            raise ValidationError(f"n_epochs must be a positive integer, got {n_epochs!r}")
        self._reset(Xa.shape[1], Ya.shape[1])
        rng = np.random.default_rng(seed)
        for _ in range(int(n_epochs)):
            order = rng.permutation(len(Xa)) if shuffle else np.arange(len(Xa))
            self._train(Xa[order], Ya[order])
        return self

    def partial_fit(self, X: ArrayLike, y: ArrayLike) -> LWPR:
        """Update the model with one pass over (X, y) in the given order.

        Starts a new model if none was fitted. Shapes as in :meth:`fit`.
        """
        Xa, Ya = self._check_xy(X, y, fitted=self._fitted)
        if not self._fitted:
            self._reset(Xa.shape[1], Ya.shape[1])
        self._train(Xa, Ya)
        return self

    @overload
    def predict(
        self, X: ArrayLike, *, return_conf: Literal[False] = ..., cutoff: float = ...
    ) -> FloatArray: ...

    @overload
    def predict(
        self, X: ArrayLike, *, return_conf: Literal[True], cutoff: float = ...
    ) -> tuple[FloatArray, FloatArray]: ...

    def predict(
        self, X: ArrayLike, *, return_conf: bool = False, cutoff: float = 0.001
    ) -> FloatArray | tuple[FloatArray, FloatArray]:
        """Predict outputs (and optionally confidence bounds) for many inputs.

        Parameters
        ----------
        X : array of shape (N, n_in)
            Inputs.
        return_conf : bool
            Also return the library's confidence bound (a predictive standard
            deviation combining local noise estimates and the spread of the
            local predictions), ``inf`` where no RF is active.
        cutoff : float
            RFs activated less than this are ignored (library's ``cutoff``).

        Returns
        -------
        y : array of shape (N, n_out), or (N,) if fitted with 1-D y
        conf : array of the same shape, only if ``return_conf``
        """
        if not self._fitted:
            raise NotFittedError("LWPR.predict called before fit/partial_fit")
        Xa = _check_2d("X", X, self.n_in_)
        cutoff = _positive_scalar("cutoff", cutoff, allow_zero=True)
        yp, conf = self._predict(Xa / self._norm_in, cutoff, return_conf)
        yp *= self._norm_out
        if self._y_1d:
            yp = yp[:, 0]
        if not return_conf:
            return yp
        assert conf is not None
        conf *= self._norm_out
        if self._y_1d:
            conf = conf[:, 0]
        return yp, conf

    @property
    def n_rfs_(self) -> NDArray[np.int64]:
        """Number of receptive fields per output dimension, shape (n_out,)."""
        if not self._fitted:
            raise NotFittedError("LWPR.n_rfs_ read before fit/partial_fit")
        return np.bincount(self._rf["out"][: self._K], minlength=self.n_out_).astype(np.int64)

    def n_projections(self) -> NDArray[np.int64]:
        """PLS projections of each RF, shape (sum(n_rfs_),), output-major order."""
        if not self._fitted:
            raise NotFittedError("LWPR.n_projections called before fit/partial_fit")
        K = self._K
        order = np.argsort(self._rf["out"][:K], kind="stable")
        return self._rf["n_reg"][:K][order].copy()

    # --------------------------------------------------------------- checks
    def _check_xy(
        self, X: ArrayLike, y: ArrayLike, *, fitted: bool
    ) -> tuple[FloatArray, FloatArray]:
        Xa = _check_2d("X", X, self.n_in_ if fitted else None)
        try:
            Ya = np.asarray(y, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValidationError(f"y must be numeric: {exc}") from exc
        y_1d = Ya.ndim == 1
        if y_1d:
            Ya = Ya[:, None]
        if Ya.ndim != 2:
            raise ValidationError(f"y must be 1-D or 2-D, got shape {Ya.shape}")
        if fitted and (Ya.shape[1] != self.n_out_ or y_1d != self._y_1d):
            raise ValidationError(
                f"y has shape {Ya.shape} but the model was fitted with {self.n_out_} outputs"
                f" ({'1-D' if self._y_1d else '2-D'} y)"
            )
        if len(Ya) != len(Xa):
            raise ValidationError(f"X has {len(Xa)} rows but y has {len(Ya)}")
        if len(Xa) == 0:
            raise ValidationError("X and y must contain at least one sample")
        if not np.all(np.isfinite(Ya)):
            raise ValidationError("y contains NaN or infinite values")
        if not fitted:
            self._y_1d = y_1d
        return Xa, Ya

    # ------------------------------------------------------------- training
    #: Training engine: "compiled" (default) runs the per-sample updates in numba
    #: (pushpredict_core.compiled_lwpr), "numpy" is the reference implementation
    #: (_update); both give the same model to rounding. Set on an instance
    #: (``model._engine = "numpy"``) to select; ``_loop_rfs`` implies "numpy".
    _engine: str = "compiled"

    def _train(self, X: FloatArray, Y: FloatArray) -> None:
        if self._engine not in _ENGINES:
            raise ValidationError(f"LWPR engine must be one of {_ENGINES}, got {self._engine!r}")
        if self._engine == "compiled" and not self._loop_rfs:
            self._train_compiled(X, Y)
            return
        for x, y in zip(X, Y, strict=True):
            self._update(x, y)

    def _train_compiled(self, X: FloatArray, Y: FloatArray) -> None:
        """:meth:`_update` for every row of (X, Y), in numba (same rules and order)."""
        from pushpredict_core import compiled_lwpr as cl

        X = np.ascontiguousarray(X, dtype=np.float64)
        Xn = np.ascontiguousarray(X / self._norm_in)
        Yn = np.ascontiguousarray(Y / self._norm_out)
        d, n_out = self.n_in_, self.n_out_
        settings = {
            "w_gen": self._w_gen, "w_prune": self._w_prune, "meta_rate": self._meta_rate,
            "penalty": self._penalty, "init_lambda": self._init_lambda,
            "final_lambda": self._final_lambda, "tau_lambda": self._tau_lambda,
            "add_threshold": self._add_threshold, "init_S2": self._init_S2,
            "max_rfs": -1.0 if self._max_rfs is None else float(self._max_rfs),
        }
        par = np.array([settings[name] for name in cl.PARAMS], dtype=np.float64)
        flag_values = {"diag_only": self._diag, "update_D": self._update_D, "meta": self._meta,
                       "bisquare": not self._gaussian}
        flags = np.array([bool(flag_values[name]) for name in cl.FLAGS], dtype=np.int64)
        init_D = np.ascontiguousarray(self._init_D, dtype=np.float64).ravel()
        init_M = np.ascontiguousarray(self._init_M, dtype=np.float64).ravel()
        init_alpha = np.ascontiguousarray(self._init_alpha, dtype=np.float64).ravel()
        # updated in place by the kernel: fresh arrays, as the numpy path makes
        self.mean_x_ = np.array(self.mean_x_, dtype=np.float64)
        self.var_x_ = np.array(self.var_x_, dtype=np.float64)
        n0 = self.n_data_
        i, N = 0, len(X)
        while i < N:
            cap = self._blk.shape[0]
            if cap - self._K < n_out:
                self._alloc(max(2 * cap, self._K + n_out))
                cap = self._blk.shape[0]
            max_reg = int(self._n_reg[: self._K].max()) if self._K else 0
            if max_reg >= self._R and self._R < d:
                self._grow_projections(min(d, max_reg + 1))
            offs = np.array([self._slots[name][0] for name in cl.FIELDS], dtype=np.int64)
            assert self._Mc.flags.c_contiguous  # so that the reshape below is a view
            i, K = cl.train(
                X, Xn, Yn, i, n0, self._blk, self._cc, self._Mc.reshape(cap, -1), self._n_reg,
                self._out, self._trust, self.n_pruned_, self.mean_x_, self.var_x_, self._K,
                self._R, offs, par, flags, init_D, init_M, init_alpha,
            )
            self._K = int(K)
            self.n_data_ = n0 + int(i)
            self._out_idx = None
        max_reg = int(self._n_reg[: self._K].max()) if self._K else 0
        if max_reg >= self._R and self._R < d:
            self._grow_projections(min(d, max_reg + 1))

    def _kernel(self, dist: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Activation and its first two derivatives w.r.t. the squared distance."""
        if self._gaussian:
            w = np.exp(-0.5 * dist)
            return w, -0.5 * w, 0.25 * w
        t = 1.0 - 0.25 * dist
        pos = t > 0
        t = np.where(pos, t, 0.0)
        return t * t, -0.5 * t, np.where(pos, 0.125, 0.0)

    def _update(self, x: FloatArray, y: FloatArray) -> None:
        """One library ``lwpr_update`` for all outputs (raw units in, internal units used)."""
        n = self.n_data_
        self.mean_x_ = (self.mean_x_ * n + x) / (n + 1)
        self.var_x_ = (self.var_x_ * n + (x - self.mean_x_) ** 2) / (n + 1)
        self.n_data_ = n + 1
        xn = x / self._norm_in
        yn = y / self._norm_out

        K = self._K
        dx = xn - self._cc[:K]
        if self._diag:
            Mdx = self._Mc[:K] * dx
        else:
            Mdx = np.einsum("kij,kj->ki", self._Mc[:K], dx)
        dist = np.einsum("ki,ki->k", Mdx, Mdx)
        w, dwdq, ddwdqdq = self._kernel(dist)

        # the two most activated RFs of each output, before this update
        if self._out_idx is None:
            outs = self._out[:K]
            self._out_idx = [np.flatnonzero(outs == o) for o in range(self.n_out_)]
        top: list[tuple[float, int, float, int]] = []
        for idx in self._out_idx:
            if len(idx) == 0:
                top.append((0.0, -1, 0.0, -1))
                continue
            wo = w[idx]
            i1 = int(np.argmax(wo))
            w1 = float(wo[i1])
            if len(idx) > 1:
                wo2 = wo.copy()
                wo2[i1] = -1.0
                i2 = int(np.argmax(wo2))
                top.append((w1, int(idx[i1]), float(wo2[i2]), int(idx[i2])))
            else:
                top.append((w1, int(idx[i1]), 0.0, -1))

        active = np.flatnonzero(w > _ACTIVE_W)
        if len(active):
            if self._loop_rfs:
                for k in active:
                    ak = np.array([k])
                    self._update_active(ak, xn, yn, w[ak], dwdq[ak], ddwdqdq[ak], Mdx[ak], dx[ak])
            else:
                self._update_active(
                    active, xn, yn, w[active], dwdq[active], ddwdqdq[active], Mdx[active],
                    dx[active]
                )

        # add / prune per output (library's lwpr_aux_update_one_add_prune)
        adds: list[tuple[int, int]] = []  # (output, template or -1)
        prunes: list[int] = []
        for o, (w1, i1, w2, i2) in enumerate(top):
            if w1 <= self._w_gen:
                if self._max_rfs is not None and len(self._out_idx[o]) >= self._max_rfs:
                    continue
                tmpl = i1 if (w1 > 0.1 * self._w_gen and self._trust[i1]) else -1
                adds.append((o, tmpl))
            elif w2 > self._w_prune:
                tr1 = self._trace_D(i1)
                tr2 = self._trace_D(i2)
                prunes.append(i1 if tr1 < tr2 else i2)
                self.n_pruned_[o] += 1
        for o, tmpl in adds:
            self._add_rf(o, tmpl, xn, float(yn[o]))
        # As the library: a pruned RF's slot is filled with the last RF (O(1) per prune).
        for p in sorted(prunes, reverse=True):
            last = self._K - 1
            if p < last:
                for arr in (self._blk, self._n_reg, self._out, self._trust):
                    arr[p] = arr[last]
                self._mirror_rows([p])
            self._K = last
        if adds or prunes:
            self._out_idx = None

    def _trace_D(self, k: int) -> float:
        a, b, shape = self._slots["D"]
        row = self._blk[k, a:b]
        return float(row.sum() if self._diag else np.trace(row.reshape(shape)))

    def _add_rf(self, out: int, tmpl: int, xn: FloatArray, yn: float) -> None:
        """Append a new RF centred at ``xn`` (library's ``lwpr_aux_init_rf``)."""
        if self._K == self._blk.shape[0]:
            self._alloc(2 * self._K)
        k = self._K
        self._K += 1
        self._blk[k] = 0.0
        v = self._views(self._blk[k : k + 1])
        if tmpl < 0:
            n_reg = 2 if self.n_in_ > 1 else 1
            v["D"][0] = self._init_D
            v["M"][0] = self._init_M
            v["alpha"][0] = self._init_alpha
            v["beta0"][0] = yn
        else:
            n_reg = int(self._n_reg[tmpl])
            t = self._views(self._blk[tmpl : tmpl + 1])
            for name in ("D", "M", "alpha", "beta0"):
                v[name][0] = t[name][0]
        v["c"][0] = xn
        self._out[k] = out
        self._n_reg[k] = n_reg
        self._trust[k] = False
        rows = np.array([0])
        for j in range(self._R):
            self._fresh_projection(v, rows, j)
        v["n_data"][0, :n_reg] = 1e-10
        if self._diag:
            v["b"][0] = np.log(v["alpha"][0] + 1e-10)
        else:
            v["b"][0] = np.where(self._tri, np.log(v["alpha"][0] + 1e-10), 0.0)
        self._mirror_rows([k])
        if n_reg >= self._R and self._R < self.n_in_:
            self._grow_projections(min(self.n_in_, n_reg + 1))

    def _update_active(
        self,
        idx: NDArray[np.intp],
        xn: FloatArray,
        yn: FloatArray,
        w: FloatArray,
        dwdq: FloatArray,
        ddwdqdq: FloatArray,
        Mdx: FloatArray,
        dx: FloatArray,
    ) -> None:
        """Update the RFs ``idx`` (all activated > 0.001) with one sample, vectorised.

        Shapes: ``w, dwdq, ddwdqdq`` (A,), ``Mdx, dx`` (A, n_in) with
        ``dx = xn - c`` and ``Mdx = M dx``. Follows the library's
        ``update_means``, ``update_regression``, ``update_distance_metric``
        and ``check_add_projection`` for each RF.
        """
        blk = self._blk[idx]  # one gather of all float fields
        g = self._views(blk)  # writes into g[...] land in blk
        d = self.n_in_
        R = self._R
        A = len(idx)
        ar = np.arange(A)
        y = yn[self._out[idx]]
        n_reg = self._n_reg[idx]
        pm = np.arange(R)[None, :] < n_reg[:, None]  # (A, R) projections in use
        lam = g["lam"].copy()
        n_data = g["n_data"].copy()

        # --- update_means
        swl = g["sum_w"][:, 0] * lam[:, 0]
        inv = 1.0 / (swl + w)
        mean_x = (swl[:, None] * g["mean_x"] + w[:, None] * xn) * inv[:, None]
        xmz = xn - mean_x
        g["var_x"][...] = (swl[:, None] * g["var_x"] + w[:, None] * xmz * xmz) * inv[:, None]
        g["mean_x"][...] = mean_x
        beta0 = (swl * g["beta0"] + w * y) * inv
        g["beta0"][...] = beta0
        ymz = y - beta0

        # --- update_regression: residual projections with the old U, P
        U = g["U"]
        P = g["P"]
        xres = np.empty((A, d, R))
        cur = xmz
        s = np.empty((A, R))
        for j in range(R):
            xres[:, :, j] = cur
            sj = np.einsum("ki,ki->k", U[:, :, j], cur) * pm[:, j]
            s[:, j] = sj
            cur = cur - P[:, :, j] * sj[:, None]
        yres = np.cumsum(g["beta"] * s, axis=1)
        g["sum_w"][...] = np.where(pm, g["sum_w"] * lam + w[:, None], g["sum_w"])
        e_cv = ymz[:, None] - yres
        ytarget = np.concatenate([ymz[:, None], e_cv[:, :-1]], axis=1)
        wpm = w[:, None] * pm
        lam_slow = 0.9 + 0.1 * lam
        SXY = g["SXresYres"] * lam_slow[:, None, :] + (wpm * ytarget)[:, None, :] * xres
        g["SXresYres"][...] = SXY
        un2 = np.einsum("kir,kir->kr", SXY, SXY)
        ok = (un2 > 1e-24) & pm
        U[...] = np.where(ok[:, None, :], SXY / np.sqrt(np.where(ok, un2, 1.0))[:, None, :], U)
        wpms = wpm * s
        SSs2 = np.where(pm, lam * g["SSs2"] + wpms * s, g["SSs2"])
        g["SSs2"][...] = SSs2
        g["SSYres"][...] = lam * g["SSYres"] + wpms * ytarget
        SSXres = lam[:, None, :] * g["SSXres"] + wpms[:, None, :] * xres
        g["SSXres"][...] = SSXres
        inv_SSs2 = 1.0 / SSs2
        beta = np.where(pm, g["SSYres"] * inv_SSs2, 0.0)
        g["beta"][...] = beta
        P[...] = np.where(pm[:, None, :], SSXres * inv_SSs2[:, None, :], P)
        last = n_reg - 1
        lam_last = lam[ar, last]
        g["SSp"][...] = lam_last * g["SSp"] + np.sum(wpms * wpms * inv_SSs2, axis=1)

        # new projection of the sample with the updated U, P
        cur = xmz
        s = g["s"]
        for j in range(R):
            sj = np.einsum("ki,ki->k", U[:, :, j], cur) * pm[:, j]
            s[:, j] = sj
            cur = cur - P[:, :, j] * sj[:, None]
        last_ok = n_data[ar, last] > 2.0 * d
        n_eff = n_reg - (~last_ok).astype(np.int64)
        pe = np.arange(R)[None, :] < n_eff[:, None]
        ypred = np.sum(beta * s * pe, axis=1)
        e_cv_r = np.where(n_eff >= 1, e_cv[ar, np.maximum(n_eff - 1, 0)], ymz)
        e = ymz - ypred
        upd = n_data[:, 0] * (1.0 - lam[:, 0]) > 0.1
        g["sum_e2"][...] = np.where(upd, g["sum_e2"] * lam_last + w * e * e, g["sum_e2"])
        g["sum_e_cv2"][...] = np.where(
            upd[:, None] & pm, g["sum_e_cv2"] * lam + w[:, None] * e_cv * e_cv, g["sum_e_cv2"]
        )
        self._trust[idx] = self._trust[idx] | (n_data[:, 0] > 2.0 * d)

        # --- update_distance_metric
        if self._update_D:
            dm = np.flatnonzero(upd)  # the library's derivOk[0]
            if len(dm):
                sub = blk[dm]
                self._update_metric(self._views(sub), n_reg[dm], n_data[dm], lam[dm], w[dm],
                                    dwdq[dm], ddwdqdq[dm], e_cv_r[dm], e[dm], Mdx[dm], dx[dm],
                                    pm[dm])
                blk[dm] = sub

        # --- check_add_projection
        if R > 1:
            sum_e_cv2 = g["sum_e_cv2"]
            sum_w = g["sum_w"]
            mse_n = sum_e_cv2[ar, last] / sum_w[ar, last] + 1e-10
            prev = np.maximum(last - 1, 0)
            mse_p = sum_e_cv2[ar, prev] / sum_w[ar, prev] + 1e-10
            nd_last = n_data[ar, last]
            add = (
                (n_reg < d)
                & (n_reg >= 2)
                & (mse_n < self._add_threshold * mse_p)
                & (nd_last > 0.99 * n_data[:, 0])
                & (nd_last * (1.0 - lam[ar, last]) > 0.5)
            )
            if np.any(add):
                n_reg = n_reg + add
                g["SSp"][...] = np.where(add, 0.0, g["SSp"])
                pm = np.arange(R)[None, :] < n_reg[:, None]

        # --- forgetting schedule and data counts
        g["n_data"][...] = np.where(pm, n_data * lam + 1.0, n_data)
        g["lam"][...] = np.where(
            pm, self._tau_lambda * lam + self._final_lambda * (1.0 - self._tau_lambda), lam
        )

        self._blk[idx] = blk  # one scatter
        self._Mc[idx] = g["M"]
        self._n_reg[idx] = n_reg
        max_reg = int(n_reg.max())
        if max_reg >= R and R < d:
            self._grow_projections(min(d, max_reg + 1))

    def _update_metric(
        self,
        g: dict[str, np.ndarray],
        n_reg: NDArray[np.int64],
        n_data: FloatArray,
        lam: FloatArray,
        w: FloatArray,
        dwdq: FloatArray,
        ddwdqdq: FloatArray,
        e_cv: FloatArray,
        e: FloatArray,
        Mdx: FloatArray,
        dx: FloatArray,
        pm: NDArray[np.bool_],
    ) -> None:
        """Gradient step on the distance metric of the RFs in views ``g`` (in place).

        ``n_data`` and ``lam`` are the values before this sample's update, as in
        the library. With ``diag_only`` the metric arrays are (A, n_in) diagonals
        and every operation is O(n_in) per RF; otherwise (A, n_in, n_in) with
        the upper triangle of ``M`` adapted.
        """
        d = self.n_in_
        diag = self._diag
        M = g["M"]
        D = g["D"]
        s = g["s"]
        SSs2 = g["SSs2"]
        sum_e_cv2 = g["sum_e_cv2"]
        H = g["H"]
        r = g["r"]
        ar = np.arange(len(w))

        deriv_ok = (n_data * (1.0 - lam[:, :1]) > 0.1) & pm
        Ps = np.where(deriv_ok, s / SSs2, 0.0)
        h = w * np.sum(Ps * s, axis=1)
        W = g["sum_w"][:, 0]
        last = n_reg - 1
        e_idx = np.where(n_reg == 1, 0, np.where(n_data[ar, last] > 2 * d, last, last - 1))
        E = sum_e_cv2[ar, e_idx]
        tm = np.minimum(1.0, (g["sum_e2"] / (E + 1e-10)) ** 4)
        e2 = e * e
        e_cv2 = e_cv * e_cv
        Pse = e[:, None] * Ps
        dJ1dw = (-E / W + e_cv2 - np.sum(2.0 * Pse * H + 2.0 * Ps * Ps * r, axis=1)) / W
        wW = w / W
        pen = self._penalty / d

        if diag:
            # metric arrays are diagonals (A, d); D = M**2
            dqdM = 2.0 * Mdx * dx
            dwdM = dqdM * dwdq[:, None]
            dJdM = (wW[:, None] * 4.0 * pen) * M * D + dwdM * dJ1dw[:, None]
            mask: Any = True
            tmb = tm[:, None]
            col: tuple[Any, ...] = (slice(None), None)
        else:
            tri = self._tri
            dqdM = 2.0 * Mdx[:, :, None] * dx[:, None, :] * tri
            dwdM = dqdM * dwdq[:, None, None]
            dJdM = (wW[:, None, None] * 4.0 * pen) * np.matmul(M, D) * tri + dwdM * dJ1dw[
                :, None, None
            ]
            mask = tri
            tmb = tm[:, None, None]
            col = (slice(None), None, None)
        alpha = g["alpha"]

        if self._meta:
            b = g["b"]
            hm = g["h"]
            sPse = np.sum(s * Pse, axis=1)
            ddJ1dwdw = (
                2.0 * (e2 * h / w - e_cv2 / W)
                + E / (W * W)
                + np.sum(4.0 * (Pse / W[:, None] + Ps * sPse[:, None]) * H, axis=1)
            ) / W
            if diag:
                ddwdMdM = ddwdqdq[:, None] * dqdM * dqdM + 2.0 * dwdq[:, None] * dx * dx
                ddJ2dMdM = 4.0 * pen * (D + 2.0 * M * M)
            else:
                ddwdMdM = (
                    ddwdqdq[:, None, None] * dqdM * dqdM
                    + 2.0 * dwdq[:, None, None] * (dx * dx)[:, None, :]
                )
                Dmm = np.einsum("kii->ki", D)
                rowsq = np.sum(M * M, axis=2)
                ddJ2dMdM = 4.0 * pen * (Dmm[:, None, :] + rowsq[:, :, None] + M * M)
            ddJdMdM = (
                wW[col] * ddJ2dMdM + ddwdMdM * dJ1dw[col] + dwdM * dwdM * ddJ1dwdw[col]
            )
            aux = np.clip(self._meta_rate * tmb * dJdM * hm, -0.1, 0.1)
            b_new = np.clip(b - aux, -10.0, 10.0)
            b_new = np.where(mask, b_new, b)
            b[...] = b_new
            alpha_new = np.where(mask, np.exp(b_new), alpha)
            aux = np.maximum(0.0, 1.0 - alpha_new * ddJdMdM * tmb)
            hm[...] = np.where(mask, hm * aux - alpha_new * tmb * dJdM, hm)
            alpha[...] = alpha_new

        if diag:
            maxM = np.max(np.abs(M), axis=1)
            delta = alpha * tmb * dJdM
            reduced = delta > 0.1 * maxM[:, None]
            alpha[...] = np.where(reduced, 0.5 * alpha, alpha)
            M[...] = np.where(reduced, M, M - delta)
            D[...] = M * M
        else:
            maxM = np.max(np.abs(M * tri), axis=(1, 2))
            delta = alpha * tmb * dJdM
            reduced = (delta > 0.1 * maxM[:, None, None]) & tri
            alpha[...] = np.where(reduced, 0.5 * alpha, alpha)
            M[...] = np.where(tri & ~reduced, M - delta, M)
            D[...] = np.matmul(np.swapaxes(M, 1, 2), M)

        fac = 1.0 / (1.0 - h)
        H_new = lam * H + ((w * fac * e_cv * tm)[:, None]) * s
        r_new = lam * r + ((w * w * e_cv2 * fac * tm)[:, None]) * s * s
        H[...] = np.where(deriv_ok, H_new, H)
        r[...] = np.where(deriv_ok, r_new, r)

    # ----------------------------------------------------------- prediction
    def _local_maps(self) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Linear maps of the RFs: ``S`` (K, R, n_in) with ``s = S (x - mean_x)``,
        ``slope`` (K, n_in), and the mask (K, R) of projections used in prediction.

        Cached until the next training sample (the library caches slopes too)."""
        key = (self.n_data_, self._K, self._R)
        cache = getattr(self, "_maps_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        maps = self._compute_local_maps()
        self._maps_cache = (key, maps)
        return maps

    def _compute_local_maps(self) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        rf = self._rf
        K, d, R = self._K, self.n_in_, self._R
        U = rf["U"][:K]
        P = rf["P"][:K]
        n_reg = rf["n_reg"][:K]
        last_ok = rf["n_data"][np.arange(K), np.maximum(n_reg - 1, 0)] > 2.0 * d
        n_eff = n_reg - (~last_ok).astype(np.int64)
        pe = np.arange(R)[None, :] < n_eff[:, None]
        S = np.empty((K, R, d))
        cur = np.broadcast_to(np.eye(d), (K, d, d)).copy()  # columns: basis vectors
        for j in range(R):
            sj = np.einsum("ki,kin->kn", U[:, :, j], cur) * pe[:, j, None]
            S[:, j, :] = sj
            cur = cur - P[:, :, j, None] * sj[:, None, :]
        slope = np.einsum("kr,krn->kn", rf["beta"][:K] * pe, S)
        return S, slope, pe

    def _predict(
        self, Xn: FloatArray, cutoff: float, with_conf: bool
    ) -> tuple[FloatArray, FloatArray | None]:
        rf = self._rf
        K, d, n_out = self._K, self.n_in_, self.n_out_
        N = len(Xn)
        yp = np.zeros((N, n_out))
        conf = np.full((N, n_out), np.inf) if with_conf else None
        if K == 0:
            return yp, conf
        S, slope, pe = self._local_maps()
        mean_x = rf["mean_x"][:K]
        beta0 = rf["beta0"][:K]
        trust = rf["trustworthy"][:K]
        onehot = np.zeros((K, n_out))
        onehot[np.arange(K), rf["out"][:K]] = 1.0
        offset = beta0 - np.einsum("kn,kn->k", slope, mean_x)
        if with_conf:
            n_eff = pe.sum(axis=1)
            li = np.maximum(n_eff - 1, 0)
            ar = np.arange(K)
            gamma = rf["sum_e_cv2"][ar, li] / (rf["sum_w"][ar, li] - rf["SSp"][:K])
            Sm = np.einsum("krn,kn->kr", S, mean_x)
            inv_SSs2 = np.where(pe, 1.0 / rf["SSs2"][:K], 0.0)
        chunk = max(1, int(4_000_000 // max(1, K * d)))
        for a in range(0, N, chunk):
            Xc = Xn[a : a + chunk]
            w = self._activations(Xc)
            wv = np.where((w > cutoff) & trust[None, :], w, 0.0)
            ypn = Xc @ slope.T + offset[None, :]
            den = wv @ onehot
            num = (wv * ypn) @ onehot
            with np.errstate(invalid="ignore", divide="ignore"):
                ypc = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
            yp[a : a + chunk] = ypc
            if with_conf:
                assert conf is not None
                proj = np.einsum("krn,in->ikr", S, Xc) - Sm[None]
                q = np.einsum("ikr,kr->ik", proj * proj, inv_SSs2)
                sig2 = gamma[None, :] * (1.0 + w * q)
                sum_conf = (wv * sig2) @ onehot
                sum_wyy = (wv * ypn * ypn) @ onehot
                with np.errstate(invalid="ignore", divide="ignore"):
                    cc = np.sqrt(np.abs(sum_conf + sum_wyy - num * ypc)) / den
                conf[a : a + chunk] = np.where(den > 0, cc, np.inf)
        return yp, conf

    def _metric_terms(self) -> tuple[FloatArray, ...]:
        """Contiguous per-RF terms of the squared distances (cached like the local maps)."""
        key = (self.n_data_, self._K, self._R)
        cache = getattr(self, "_dist_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]
        rf = self._rf
        c = np.ascontiguousarray(rf["c"])
        M = np.ascontiguousarray(rf["M"])
        if self._diag:
            M2 = M * M
            terms: tuple[FloatArray, ...] = (M2.T.copy(), (M2 * c).T.copy(), np.sum(M2 * c * c, axis=1))
        else:
            terms = (M, np.einsum("kij,kj->ki", M, c))
        self._dist_cache = (key, terms)
        return terms

    def _activations(self, Xc: FloatArray) -> FloatArray:
        """Activations (N, K) of all RFs for normalised inputs ``Xc`` (N, n_in)."""
        terms = self._metric_terms()
        if self._diag:
            # |M (x - c)|^2 = x^2 . m^2 - 2 x . (m^2 c) + c^2 . m^2 with BLAS products
            M2T, M2cT, cMc = terms
            dist = np.maximum((Xc * Xc) @ M2T - 2.0 * (Xc @ M2cT) + cMc[None, :], 0.0)
        else:
            M, Mc = terms
            diff = np.einsum("kij,nj->nki", M, Xc) - Mc[None]
            dist = np.einsum("nki,nki->nk", diff, diff)
        return self._kernel(dist)[0]

    def max_activation(self, X: ArrayLike) -> FloatArray:
        """Largest RF activation per output (library's ``max_w``), shape (N, n_out).

        0 where an output has no RF; a value in (0, 1] (Gaussian kernel) tells
        how close the input lies to the data the model was trained on.
        """
        if not self._fitted:
            raise NotFittedError("LWPR.max_activation called before fit/partial_fit")
        Xn = _check_2d("X", X, self.n_in_) / self._norm_in
        K, N = self._K, len(Xn)
        out = np.zeros((N, self.n_out_))
        if K == 0:
            return out
        rf = self._rf
        outs = rf["out"]
        chunk = max(1, int(4_000_000 // max(1, K * self.n_in_)))
        for a in range(0, N, chunk):
            w = self._activations(Xn[a : a + chunk])
            for o in range(self.n_out_):
                sel = outs == o
                if np.any(sel):
                    out[a : a + chunk, o] = w[:, sel].max(axis=1)
        return out

    # ------------------------------------------------------------ save/load
    def get_state(self) -> dict[str, Any]:
        """Everything needed to rebuild the model, as arrays and JSON scalars.

        Returns
        -------
        dict
            Keys ``"format"``, ``"version"``, ``"setting.<name>"`` (settings),
            ``"model.<name>"`` (model-level learned values) and ``"rf.<name>"``
            (per-RF arrays, first axis = RF). Values are numpy arrays or
            Python scalars / strings / None, so the dict can be split into
            an npz (arrays) and JSON (the rest) without pickle.
        """
        if not self._fitted:
            raise NotFittedError("LWPR.get_state called before fit/partial_fit")
        st: dict[str, Any] = {"format": _STATE_FORMAT, "version": _STATE_VERSION}
        for name, v in self.settings.to_dict().items():
            if isinstance(v, np.generic):
                v = v.item()
            if isinstance(v, (bool, int, float, str)) or v is None:
                st[f"setting.{name}"] = v
            else:
                st[f"setting.{name}"] = np.array(v, dtype=np.float64)
        st["model.n_in"] = int(self.n_in_)
        st["model.n_out"] = int(self.n_out_)
        st["model.y_1d"] = bool(self._y_1d)
        st["model.n_data"] = int(self.n_data_)
        st["model.n_reg_capacity"] = int(self._R)
        st["model.mean_x"] = self.mean_x_.copy()
        st["model.var_x"] = self.var_x_.copy()
        st["model.n_pruned"] = self.n_pruned_.copy()
        for name, arr in self._rf.items():
            st[f"rf.{name}"] = arr[: self._K].copy()
        return st

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> LWPR:
        """Rebuild a model from :meth:`get_state` output.

        Raises
        ------
        ValidationError
            If the state is of another format, a future version, or incomplete.
        """
        if state.get("format") != _STATE_FORMAT:
            raise ValidationError(
                f"state format must be {_STATE_FORMAT!r}, got {state.get('format')!r}"
            )
        if state.get("version") != _STATE_VERSION:
            raise ValidationError(f"state version {state.get('version')!r} is not supported")
        names = LWPRSettings.names()
        unknown = sorted(k for k in state if k.startswith("setting.") and k[len("setting."):] not in names)
        if unknown:
            raise ValidationError(f"state has unknown setting(s) {unknown}")
        try:
            settings = {}
            for name in names:
                v = state[f"setting.{name}"]
                if isinstance(v, np.ndarray) and v.ndim == 0:
                    v = v.item()
                settings[name] = v
            model = cls(settings=LWPRSettings.from_dict(settings))
            n_in = int(state["model.n_in"])
            n_out = int(state["model.n_out"])
            model._reset(n_in, n_out)
            model._y_1d = bool(state["model.y_1d"])
            model.n_data_ = int(state["model.n_data"])
            model.mean_x_ = np.array(state["model.mean_x"], dtype=np.float64)
            model.var_x_ = np.array(state["model.var_x"], dtype=np.float64)
            model.n_pruned_ = np.array(state["model.n_pruned"], dtype=np.int64)
            model._R = int(state["model.n_reg_capacity"])
            model._layout()
            K = int(np.asarray(state["rf.c"]).shape[0])
            model._K = 0
            model._blk = np.zeros((max(16, K), model._width))
            model._n_reg = np.zeros(max(16, K), dtype=np.int64)
            model._out = np.zeros(max(16, K), dtype=np.int64)
            model._trust = np.zeros(max(16, K), dtype=bool)
            views = model._views(model._blk[:K])
            for name in (*_RF_FIELDS, *_RF_INT_FIELDS, *_RF_BOOL_FIELDS):
                arr = np.asarray(state[f"rf.{name}"])
                code = _RF_FIELDS.get(name, "")
                want = (K, *_shape_of(code, n_in, model._R, model._diag))
                if arr.shape != want:
                    raise ValidationError(f"state rf.{name} has shape {arr.shape}, expected {want}")
                if name in _RF_FIELDS:
                    views[name][...] = arr
                elif name == "n_reg":
                    model._n_reg[:K] = arr
                elif name == "out":
                    model._out[:K] = arr
                else:
                    model._trust[:K] = arr
            if K and (np.any(model._n_reg[:K] < 1) or np.any(model._n_reg[:K] > model._R)
                      or np.any(model._out[:K] < 0) or np.any(model._out[:K] >= n_out)):
                raise ValidationError("state rf.n_reg or rf.out holds out-of-range values")
        except KeyError as exc:
            raise ValidationError(f"state is missing key {exc.args[0]!r}") from exc
        model._K = K
        model._mirror_all()
        model._out_idx = None
        return model
