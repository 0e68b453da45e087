"""Kernel conditional densities of rigid-body transforms (paper Section VIII-C, eqs. 20-26).

A factor is a conditional density ``p(y | x)`` over stacked transform vectors
(``x`` of ``D^x`` transforms, ``y`` of one) estimated as a mixture of product
kernels centred on training samples (eq. 20)::

    p(y | x) ~ sum_j K(x, x_j, H h^x) K(y, y_j, H h^y),   K = exp(-d / 2)   (eq. 21)

Distances ``d`` per parameterisation (per transform block):

- ``euler``: Gaussian (eq. 22) on ``[p, alpha, beta, gamma]``, angle
  differences taken circularly;
- ``quat``: Gaussian on ``[p, q]`` with one bandwidth per component; for the
  quaternion part the sign of ``q_j`` closest to ``q`` (in the kernel metric) is
  used, i.e. ``min(d(q, q_j), d(q, -q_j))`` (double cover, Section VIII-A);
- ``vmf``: Gaussian on ``p`` plus the von Mises-Fisher kernel
  ``2 kappa (1 - |q . q_j|)`` (eqs. 24-25) with ``kappa = 1 / (H h^o)^2``, where
  ``h^o`` is the rule-of-thumb bandwidth of the quaternion components pooled
  (one value per block).  For unit quaternions ``2 (1 - |q . q_j|) =
  min |q -+ q_j|^2``, so the vMF kernel is an isotropic Gaussian on the
  quaternion with the sign chosen as above.

Bandwidths come from the multivariate rule of thumb per dimension,
``h = sigma (4 / ((D + 2) n))^(1 / (D + 4))`` with ``D`` the dimension of the
joint ``(x, y)`` vector and ``n`` the number of samples (circular standard
deviations for Euler angles), floored at ``min_bandwidth``, and multiplied by
the meta-parameter ``H``.

Only the ``m_max`` most relevant samples (the highest input weights) are used
per query.  They are found exactly with a k-d tree (``scipy.spatial.cKDTree``)
on bandwidth-scaled inputs, in which the squared Euclidean distance is the
kernel distance: Euler angle columns are periodic dimensions of the tree
(``boxsize``, period ``2 pi`` scaled), so angle differences are circular
exactly and no sample is entered twice for them; samples whose quaternion
blocks are far from ``w = 1`` are entered again with the other sign, and
queries with quaternions far from ``w = 1`` are asked with both signs;
duplicates are merged keeping the smaller distance.  Where those copies would
exceed ``TREE_COPY_BUDGET`` rows per sample on average (many quaternion blocks far
from ``w = 1``, e.g. a rolling cylinder in KDE-GAE: up to 2^6 copies) the factor
scans instead, which is exact too and there the faster (measured: 67 ms against
30 s per query on 20 cylinder pushes; 144 against 225 ms at 5.7 copies on 400 box
pushes; the tree wins below about 3).  ``index="scan"``
ranks every sample by a matrix-product expansion of the distance, partially
sorted with ``np.argpartition``, and gives the nearest exact distances (in
every engine; compiled, :func:`pushpredict_core.compiled.scan_sorted`), ordered
by distance and then sample index (:meth:`FactorDensity._scan`).  Samples
further than ``max_distance`` bandwidths RMS per input dimension
(``d > max_distance^2 D``) count as irrelevant.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pushpredict_core.errors import NotFittedError, ValidationError
from pushpredict_core.transforms import PARAMETERISATIONS, circular_difference

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

INDEX_KINDS = ("tree", "scan")
#: ``index="tree"`` scans instead when the tree would hold more rows than this many per sample.
TREE_COPY_BUDGET = 3.0
#: the projected tree (``neighbours(..., fast=True)``) is used only when every tree row lies
#: within this distance (bandwidth-scaled units) of the span of the kept principal directions
SUBSPACE_TOL = 1e-9
#: ... and spans at least this many dimensions (below, the plain tree is faster)
PROJECT_MIN_DIMS = 8
#: a remembered neighbour search (:class:`NeighbourMemory`) asks the tree for this many times
#: ``m_max`` rows, so that the next steps of a rollout find their ``m_max`` nearest among them
MEMORY_ROWS = 4
#: the memory serves factors on the plain tree, and on the projected tree where it keeps at least
#: this many dimensions (measured: at 17 of 21 a projected query of 100 rows costs about 0.5 ms and
#: the memory pays 1.6x on a plan; at 10 of 21 it costs under 0.1 ms and the memory loses 10-25 %)
MEMORY_MIN_DIMS = 14
#: after this many steps a factor whose queries were mostly not answered from memory (under half:
#: fast-changing inputs, or exact ties, as in noise-free data) is searched without it
MEMORY_TRIAL_STEPS = 10
#: relative margin on a remembered search's reach (the projected tree orders rows by a distance
#: that equals the full one only to rounding)
MEMORY_MARGIN = 1e-9
#: bound on the relative rounding error of a scan's ranking by the expansion ``|u|^2 + |v|^2 - 2 u.v``
#: (a few ulps of ``|u|^2 + |v|^2``; this is millions of them)
SCAN_ROUNDING = 1e-9
#: the scan without a memory ranks this many rows beyond ``m`` before it computes exact distances
SCAN_SPARE = 16
#: a scanned factor's memory keeps this many times ``m_max`` samples (a remembered query measures
#: only those its triangle inequality cannot rule out, so more rows cost little)
SCAN_MEMORY_ROWS = 16
#: ... as far as their inputs fit in this many bytes per factor (at least ``MEMORY_ROWS`` times ``m_max``)
SCAN_MEMORY_BYTES = 64 * 2**20


@dataclass
class _Remembered:
    """One factor's last tree answers in a rollout: per query variant row ``(nq, .)``."""

    flips: list[NDArray[np.bool_]]
    qowner: IntArray  # (nq,) query of each variant row
    coords: FloatArray  # (nq, D) the variant rows' tree coordinates when the tree was asked
    rows: IntArray  # (nq, k) tree rows it answered (``tree.n`` where missing)
    points: FloatArray  # (nq, k, D) their coordinates (copied together, so read from the cache)
    dist: FloatArray  # (nq, k) their distances to ``coords``, ascending (``inf`` where missing)
    reach: FloatArray  # (nq,) every tree row not in ``rows`` is at least this far from ``coords``
    steps: int = 0  # queries made with this memory ...
    reused: int = 0  # ... and answered from it, over the query rows


@dataclass
class _ScanRemembered:
    """One scanned factor's last answers in a rollout: per query ``(K, .)``."""

    x: FloatArray  # (K, D) the queries when the rows were scanned
    rows: IntArray  # (K, kq) the samples kept (the kq nearest), nearest first
    points: FloatArray  # (K, kq, D) their inputs
    old: FloatArray  # (K, kq) their distances to ``x`` (kernel distance, not squared), ascending
    reach: FloatArray  # (K,) every sample not in ``rows`` is at least this far (kernel distance, not squared)
    steps: int = 0
    reused: int = 0


@dataclass
class NeighbourMemory:
    """Neighbour searches remembered over the steps of one rollout (an addition beyond the paper).

    The queries of consecutive steps of a rollout lie close together, so a factor asks its k-d
    tree for ``MEMORY_ROWS * m_max`` rows once and answers later queries from those rows for as
    long as the triangle inequality proves them complete: a tree row outside the remembered set
    is at least ``reach - |x - x_0|`` from the new query ``x`` (``x_0``: where the tree was asked,
    ``reach``: its farthest answer), so when the ``m``-th nearest remembered row is nearer than
    that, the answer is the tree's, exactly (the same samples, distances computed the same way,
    ordered by distance and then sample index).  Otherwise the tree is asked again.  Used by the
    ``fast`` engine of the kernel predictors, for factors searched with the plain k-d tree or a
    projected one of at least :data:`MEMORY_MIN_DIMS` dimensions (a lower-dimensional projected
    tree answers fast enough), and for scanned factors (:meth:`FactorDensity._scan_remembered`:
    the same proof in the kernel distance itself, which is a metric), and only while it pays
    (:data:`MEMORY_TRIAL_STEPS`); ``asked`` and ``reused`` count the query rows.
    """

    entries: dict[int, _Remembered | _ScanRemembered] = field(default_factory=dict)
    asked: int = 0
    reused: int = 0


_MEMORY: ContextVar[NeighbourMemory | None] = ContextVar("pushpredict_neighbour_memory", default=None)


@contextmanager
def remembered_neighbours() -> Iterator[NeighbourMemory]:
    """Scope of one rollout whose neighbour searches share a :class:`NeighbourMemory`
    (:func:`current_memory` returns it inside; per thread and context, so concurrent rollouts
    do not share one)."""
    mem = NeighbourMemory()
    token = _MEMORY.set(mem)
    try:
        yield mem
    finally:
        _MEMORY.reset(token)


def current_memory() -> NeighbourMemory | None:
    """The :class:`NeighbourMemory` of the enclosing :func:`remembered_neighbours`, else None."""
    return _MEMORY.get()


def _within_reach(logw: FloatArray, qowner: IntArray, reach: FloatArray, ub: float) -> NDArray[np.bool_]:
    """Per query ``(K,)``: its ``m``-th distance (from the log weights ``(K, m)``; ``ub`` =
    ``sqrt(d_max)`` where fewer than ``m`` were found) is nearer than every row that the answers of
    its variant rows left out (``reach`` ``(nq,)``, owners ``qowner``), so it holds its ``m`` nearest."""
    horizon = np.full(logw.shape[0], np.inf)
    np.minimum.at(horizon, qowner, reach)
    with np.errstate(invalid="ignore"):
        mth = np.where(np.isfinite(logw[:, -1]), np.sqrt(np.maximum(-2.0 * logw[:, -1], 0.0)), np.inf)
    return np.asarray(np.minimum(mth, ub) < horizon)


def block_size(param: str) -> int:
    """Vector length of one transform: 6 (``euler``) or 7 (``quat``, ``vmf``)."""
    if param == "euler":
        return 6
    if param in ("quat", "vmf"):
        return 7
    raise ValidationError(f"param: unknown parameterisation '{param}' (expected one of {PARAMETERISATIONS})")


def check_H(H: float, name: str = "H") -> float:
    """Validate the bandwidth meta-parameter (positive and finite)."""
    try:
        h = float(H)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name}: must be a positive number, got {H!r}") from exc
    if not (np.isfinite(h) and h > 0):
        raise ValidationError(f"{name}: must be positive and finite, got {H!r}")
    return h


def _column_kinds(param: str, n_blocks: int) -> list[str]:
    """Kind of each column: ``pos``, ``angle``, ``beta`` (Euler pitch) or ``quat``."""
    one = ["pos"] * 3 + (["angle", "beta", "angle"] if param == "euler" else ["quat"] * 4)
    return one * n_blocks


def rule_of_thumb(
    samples: FloatArray, param: str, n_blocks: int, *, dim_total: int, min_bandwidth: float
) -> FloatArray:
    """Per-dimension rule-of-thumb bandwidths ``(D,)`` of ``samples`` ``(n, D)`` (before ``H``).

    For ``vmf`` the quaternion components of a block share one value (the RMS
    of their standard deviations).
    """
    n = samples.shape[0]
    kinds = _column_kinds(param, n_blocks)
    sig = np.empty(samples.shape[1])
    for c, kind in enumerate(kinds):
        col = samples[:, c]
        if kind == "angle":
            r = np.hypot(np.mean(np.cos(col)), np.mean(np.sin(col)))
            sig[c] = np.sqrt(-2.0 * np.log(np.clip(r, 1e-300, 1.0)))
        else:
            sig[c] = np.std(col)
    if param == "vmf":
        size = block_size(param)
        for b in range(n_blocks):
            sl = slice(b * size + 3, b * size + 7)
            sig[sl] = np.sqrt(np.mean(sig[sl] ** 2))
    factor = (4.0 / ((dim_total + 2.0) * max(n, 1))) ** (1.0 / (dim_total + 4.0))
    return np.maximum(sig * factor, min_bandwidth)


@dataclass(frozen=True)
class KernelSpace:
    """Kernel distance of stacked transform vectors with fixed bandwidths.

    Attributes
    ----------
    param : ``euler``, ``quat`` or ``vmf``.
    n_blocks : number of transforms stacked.
    bandwidth : ``(D,)`` effective bandwidths ``H h`` (vmf: ``1 / sqrt(kappa)``, equal per block).
    """

    param: str
    n_blocks: int
    bandwidth: FloatArray

    @property
    def scale(self) -> FloatArray:
        return 1.0 / self.bandwidth

    @property
    def kinds(self) -> list[str]:
        return _column_kinds(self.param, self.n_blocks)

    def _cols(self, kind: str) -> IntArray:
        return np.array([i for i, k in enumerate(self.kinds) if k == kind], dtype=np.int64)

    def quat_blocks(self) -> list[slice]:
        if self.param == "euler":
            return []
        return [slice(b * 7 + 3, b * 7 + 7) for b in range(self.n_blocks)]

    def distance(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """Kernel distance ``d(a, b)`` (eq. 21's exponent times -2), broadcasting ``(..., D)``."""
        s = self.scale
        diff = a - b
        kinds = self.kinds
        ang = [i for i, k in enumerate(kinds) if k == "angle"]
        if ang:
            diff = diff.copy()
            diff[..., ang] = circular_difference(a[..., ang], b[..., ang])
        lin = [i for i, k in enumerate(kinds) if k != "quat"]
        d = np.sum((diff[..., lin] * s[lin]) ** 2, axis=-1)
        for sl in self.quat_blocks():
            dm = np.sum(((a[..., sl] - b[..., sl]) * s[sl]) ** 2, axis=-1)
            dp = np.sum(((a[..., sl] + b[..., sl]) * s[sl]) ** 2, axis=-1)
            d = d + np.minimum(dm, dp)
        return d

    def exact_distance(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """:meth:`distance` ``(...)`` with every column's term added one at a time, in column order
        (positions and angles, then each quaternion block's smaller sign), as the compiled scan
        (:func:`pushpredict_core.compiled.scan_sorted`) sums it; the reference it is tested against,
        and how far a remembered scan's query moved.  Broadcasts ``(..., D)``.

        It is a metric's square: per block the smaller of ``|a - b|`` and ``|a + b|`` (the
        distance between sign classes), circular angle differences, summed in squares."""
        s = self.scale
        acc: FloatArray | None = None

        def add(term: FloatArray) -> None:
            nonlocal acc
            acc = term if acc is None else acc + term

        for c, kind in enumerate(self.kinds):
            if kind == "quat":
                continue
            e = (circular_difference(a[..., c], b[..., c]) if kind == "angle" else a[..., c] - b[..., c]) * s[c]
            add(e * e)
        for sl in self.quat_blocks():
            dm: FloatArray | None = None
            dp: FloatArray | None = None
            for c in range(sl.start, sl.stop):
                em, ep = (a[..., c] - b[..., c]) * s[c], (a[..., c] + b[..., c]) * s[c]
                dm = em * em if dm is None else dm + em * em
                dp = ep * ep if dp is None else dp + ep * ep
            assert dm is not None and dp is not None
            add(np.minimum(dm, dp))
        assert acc is not None
        return acc

    def pairwise(self, a: FloatArray, b: FloatArray) -> FloatArray:
        """All distances between rows: ``a`` ``(..., n, D)``, ``b`` ``(..., m, D)`` -> ``(..., n, m)``.

        Linear and quaternion parts use the expansion ``|u|^2 + |v|^2 - 2 u.v``
        (one batched matrix product each, the sign choice being ``-2 |u.v|``);
        Euler angles are differenced circularly.
        """
        return self.pairwise_prepared(a, self.prepare(b))

    def prepare(self, b: FloatArray, *, contiguous: bool = False) -> dict[str, Any]:
        """The parts of :meth:`pairwise` that depend on ``b`` alone (scaled, transposed blocks and
        their squared norms), so that a fixed ``b`` (a factor's samples) is not rescaled per query.
        ``contiguous`` copies the transposed blocks (about 2x faster matrix products, rounded
        differently: for rankings whose winners get exact distances, as the scan's)."""
        s = self.scale
        sb = b * s
        kinds = self.kinds
        pos = [i for i, k in enumerate(kinds) if k in ("pos", "beta")]
        ang = [i for i, k in enumerate(kinds) if k == "angle"]
        blocks = []
        col_sets: list[list[int] | slice] = [pos, *self.quat_blocks()]
        for cols in col_sets:
            v = sb[..., cols]
            # a transposed view, as pairwise() always used: a contiguous copy makes the scan ~2x faster
            # again but rounds the matrix product differently (distances change in the last bits)
            vt = np.swapaxes(v, -1, -2)
            blocks.append((np.ascontiguousarray(vt) if contiguous else vt, np.sum(v * v, axis=-1)[..., None, :]))
        return {"cols": col_sets, "ang": ang, "blocks": blocks, "b_ang": b[..., None, :, ang] if ang else None}

    def pairwise_prepared(self, a: FloatArray, prep: dict[str, Any]) -> FloatArray:
        """:meth:`pairwise` of ``a`` against the rows :meth:`prepare` was given."""
        s = self.scale
        sa = a * s
        ang = prep["ang"]
        d: FloatArray | None = None
        # block 0 holds the positions (plain dot product), the others quaternions (sign-free |u.v|)
        for k, (cols, (vt, vv)) in enumerate(zip(prep["cols"], prep["blocks"], strict=True)):
            u = sa[..., cols]
            uu = np.sum(u * u, axis=-1)[..., :, None]
            uv = u @ vt
            part = uu + vv - 2.0 * (uv if k == 0 else np.abs(uv))
            d = part if d is None else d + part
        assert d is not None
        if ang:
            diff = circular_difference(a[..., :, None, ang], prep["b_ang"]) * s[ang]
            d = d + np.sum(diff * diff, axis=-1)
        return np.maximum(d, 0.0)


_TAU = 1.0 / np.sqrt(2.0)


def _variants(
    v: FloatArray, space: KernelSpace, *, flip: list[NDArray[np.bool_]] | None = None
) -> tuple[FloatArray, IntArray]:
    """Rows of ``v`` plus sign-flipped copies; returns ``(rows, owner)``.

    Quaternion block ``b`` of row ``i`` is entered with both signs where
    ``flip[b][i]`` (default: ``|w| < 1 / sqrt(2)``), so a row has at most
    ``2^blocks`` copies.
    """
    rows = v
    owner = np.arange(v.shape[0], dtype=np.int64)
    for b, sl in enumerate(space.quat_blocks()):
        if flip is None:
            flag = np.abs(rows[:, sl.stop - 1]) < _TAU
        else:
            flag = flip[b][owner]
        if np.any(flag):
            extra = rows[flag].copy()
            extra[:, sl] *= -1.0
            rows = np.vstack([rows, extra])
            owner = np.concatenate([owner, owner[flag]])
    return rows, owner


def _tree_coordinates(rows: FloatArray, space: KernelSpace) -> tuple[FloatArray, FloatArray]:
    """Bandwidth-scaled rows for the k-d tree and its ``boxsize`` (``0`` = not periodic).

    Scaled Euler angle columns are wrapped into ``[0, 2 pi * scale)`` and given that
    period: the tree's toroidal distance is then the circular one.
    """
    scale = space.scale
    box = np.zeros(rows.shape[1])
    ang = [i for i, k in enumerate(space.kinds) if k == "angle"]
    out = rows * scale
    if ang:
        period = 2.0 * np.pi * scale[ang]
        a = np.mod(out[:, ang], period)
        out[:, ang] = np.where(a >= period, 0.0, a)  # np.mod of a tiny negative can round up to the period
        box[ang] = period
    return out, box


def _query_flips(x: FloatArray, space: KernelSpace, bounds: list[FloatArray]) -> list[NDArray[np.bool_]]:
    """Which query quaternion blocks must also be tried with the other sign.

    Samples entered once have ``w >= tau`` and ``|q_k| <= A_k`` (``bounds``), so for a
    canonical query ``sum_k q_k q'_k / h_k^2 >= w tau / h_w^2 - sum_{xyz} |q_k| A_k / h_k^2``;
    when that is >= 0 the canonical sign is the closest one for all of them.
    """
    out = []
    for sl, a in zip(space.quat_blocks(), bounds, strict=True):
        h2 = space.bandwidth[sl] ** 2
        q = x[:, sl]
        lower = q[:, 3] * _TAU / h2[3] - np.sum(np.abs(q[:, :3]) * a / h2[:3], axis=1)
        out.append(lower < 0.0)
    return out


class FactorDensity:
    """One conditional density factor ``p_i(y | x)`` (eq. 20).

    Parameters (keyword-only)
    ----------
    param : ``euler``, ``quat`` or ``vmf``.
    n_x : number of input transforms ``D^x`` (``D^y`` is 1).
    H : bandwidth meta-parameter (> 0).
    m_max : number of most relevant samples used per query.
    index : ``tree`` (k-d tree; a scan where sign copies exceed ``TREE_COPY_BUDGET``) or ``scan``
        (full distance scan + partial sort). ``search_`` says which one a fitted factor uses.
    min_bandwidth : floor of the rule-of-thumb bandwidths (before ``H``).
    max_distance : relevance cut-off in bandwidths (RMS per input dimension).
    """

    def __init__(
        self,
        *,
        param: str,
        n_x: int,
        H: float = 1.0,
        m_max: int = 100,
        index: str = "tree",
        min_bandwidth: float = 5e-4,
        max_distance: float = 5.0,
    ) -> None:
        self.param = param
        self.n_x = n_x
        self.H = H
        self.m_max = m_max
        self.index = index
        self.min_bandwidth = min_bandwidth
        self.max_distance = max_distance

    # ------------------------------------------------------------ fitting
    def _check_settings(self) -> None:
        block_size(self.param)
        check_H(self.H)
        if not (isinstance(self.m_max, (int, np.integer)) and self.m_max >= 1):
            raise ValidationError(f"m_max: must be a positive integer, got {self.m_max!r}")
        if self.index not in INDEX_KINDS:
            raise ValidationError(f"index: unknown index '{self.index}' (expected one of {INDEX_KINDS})")
        if not (self.min_bandwidth > 0 and np.isfinite(self.min_bandwidth)):
            raise ValidationError(f"min_bandwidth: must be positive, got {self.min_bandwidth!r}")
        if not (self.max_distance > 0):
            raise ValidationError(f"max_distance: must be positive, got {self.max_distance!r}")

    def fit(self, X: FloatArray, Y: FloatArray) -> FactorDensity:
        """Store samples ``X`` ``(M, D^x P)``, ``Y`` ``(M, P)`` and their bandwidths."""
        self._check_settings()
        size = block_size(self.param)
        X = np.ascontiguousarray(X, dtype=np.float64)
        Y = np.ascontiguousarray(Y, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_x * size or Y.ndim != 2 or Y.shape[1] != size:
            raise ValidationError(
                f"factor samples: expected X (M, {self.n_x * size}) and Y (M, {size}), got {X.shape}, {Y.shape}"
            )
        if X.shape[0] != Y.shape[0] or X.shape[0] == 0:
            raise ValidationError(f"factor samples: {X.shape[0]} inputs and {Y.shape[0]} outputs")
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
            raise ValidationError("factor samples: contain NaN or inf")
        dim = X.shape[1] + Y.shape[1]
        hx = rule_of_thumb(X, self.param, self.n_x, dim_total=dim, min_bandwidth=self.min_bandwidth)
        hy = rule_of_thumb(Y, self.param, 1, dim_total=dim, min_bandwidth=self.min_bandwidth)
        return self._set(X, Y, hx, hy, self._scales(None, self.n_x), self._scales(None, 1))

    def _scales(self, blocks: FloatArray | None, n_blocks: int) -> FloatArray:
        """Per-column multipliers from per-block ones ``(2 n_blocks,)`` (position, rotation of each transform)."""
        size = block_size(self.param)
        if blocks is None:
            return np.ones(n_blocks * size)
        b = np.asarray(blocks, dtype=np.float64)
        if b.shape != (2 * n_blocks,) or not np.all(np.isfinite(b)) or np.any(b <= 0) or np.any(b > 1e3):
            raise ValidationError(
                f"bandwidth scales: expected {2 * n_blocks} positive finite values <= 1000 "
                f"(position and rotation of each transform), got {np.asarray(blocks).tolist()}"
            )
        return np.repeat(np.stack([b[0::2], b[1::2]], axis=1), [3, size - 3], axis=1).ravel()

    def block_scales(self) -> tuple[FloatArray, FloatArray]:
        """Current per-block multipliers of the rule-of-thumb bandwidths: inputs ``(2 D^x,)``, output ``(2,)``."""
        self._require()
        return _per_block(self.sx_, self.param), _per_block(self.sy_, self.param)

    def with_block_scales(self, x_blocks: FloatArray, y_blocks: FloatArray) -> FactorDensity:
        """Use bandwidths ``H h sx`` / ``H h sy`` (``h`` rule of thumb, per-block multipliers); returns ``self``."""
        self._require()
        return self._set(self.X_, self.Y_, self.hx_, self.hy_,
                         self._scales(x_blocks, self.n_x), self._scales(y_blocks, 1))

    def _set(
        self, X: FloatArray, Y: FloatArray, hx: FloatArray, hy: FloatArray, sx: FloatArray, sy: FloatArray
    ) -> FactorDensity:
        self.X_, self.Y_, self.hx_, self.hy_, self.sx_, self.sy_ = X, Y, hx, hy, sx, sy
        self.x_space_ = KernelSpace(self.param, self.n_x, self.H * hx * sx)
        self.y_space_ = KernelSpace(self.param, 1, self.H * hy * sy)
        self.d_max_ = float(self.max_distance**2 * X.shape[1])
        self.search_ = self.index
        self.scan_prep_: dict[str, Any] | None = None  # the scan's per-sample constants, made on first use
        self.scan_kernel_: tuple[FloatArray, IntArray, NDArray[np.bool_], IntArray] | None = None
        self.ptree_: tuple[FloatArray, FloatArray, cKDTree] | None = None  # the projected tree, made on first use
        self.ptree_checked_ = False
        # the memory's scan: the tree rows centred, their squared norms and the largest (first use)
        self.screen_: tuple[FloatArray, FloatArray, FloatArray, float] | None = None
        if self.index == "tree":
            rows, owner = _variants(X, self.x_space_)
            if rows.shape[0] > TREE_COPY_BUDGET * X.shape[0]:
                self.search_ = "scan"
                return self
            self.quat_bounds_ = []
            for sl in self.x_space_.quat_blocks():
                once = np.abs(X[:, sl.stop - 1]) >= _TAU
                qa = np.abs(X[once, sl.start:sl.stop - 1])
                self.quat_bounds_.append(qa.max(axis=0) if qa.size else np.zeros(3))
            self.owner_ = owner
            counts = np.bincount(owner, minlength=X.shape[0])
            self.max_variants_ = int(counts.max())
            coords, box = _tree_coordinates(rows, self.x_space_)
            self.tree_ = cKDTree(coords, boxsize=box if np.any(box) else None)
        return self

    def get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        """Arrays and JSON settings sufficient for :meth:`from_state`."""
        self._require()
        arrays = {"X": self.X_, "Y": self.Y_, "hx": self.hx_, "hy": self.hy_, "sx": self.sx_, "sy": self.sy_}
        meta = {"param": self.param, "n_x": self.n_x, "H": self.H, "m_max": int(self.m_max),
                "index": self.index, "min_bandwidth": self.min_bandwidth, "max_distance": self.max_distance}
        return arrays, meta

    @classmethod
    def from_state(cls, arrays: dict[str, FloatArray], meta: dict[str, Any]) -> FactorDensity:
        f = cls(**meta)
        f._check_settings()
        size = block_size(f.param)
        sx = arrays.get("sx", np.ones(f.n_x * size))
        sy = arrays.get("sy", np.ones(size))
        for name, v, n in (("sx", sx, f.n_x * size), ("sy", sy, size)):
            if np.shape(v) != (n,) or not np.all(np.isfinite(v)) or np.any(np.asarray(v) <= 0):
                raise ValidationError(f"factor state: {name} must be {n} positive finite values")
        return f._set(arrays["X"], arrays["Y"], arrays["hx"], arrays["hy"],
                      np.asarray(sx, dtype=np.float64), np.asarray(sy, dtype=np.float64))

    def _require(self) -> None:
        if not hasattr(self, "X_"):
            raise NotFittedError("factor density used before fit")

    # ------------------------------------------------------------ queries
    def neighbours(
        self, x: FloatArray, *, fast: bool = False, eps: float = 0.0, memory: NeighbourMemory | None = None
    ) -> tuple[IntArray, FloatArray]:
        """The ``m_max`` most relevant samples of each query ``x`` ``(K, D^x P)``.

        ``eps`` > 0 makes the k-d tree search approximate (``scipy.spatial.cKDTree.query``'s
        ``eps``: the k-th sample returned is at most ``1 + eps`` times as far, in kernel-scaled
        distance, as the true k-th); 0 (the default) is exact. Ignored by the ``scan`` index.

        ``fast`` (the kernel predictors' ``engine="fast"``) gives the same answer to rounding, faster:
        the k-d tree searches the tree rows in the principal directions they span where they lie in
        a subspace (:meth:`_projection`; the distances of the rows it finds are then recomputed in
        all dimensions), the first query asks for ``m`` rows (not ``2 m``; the horizon check asks
        again where sign copies crowded them out) and the answers of a query's sign variants are
        merged in compiled code (:func:`pushpredict_core.compiled.merge_variants`, in the order of
        :func:`_merge`).  The same samples unless two distances tie to ~1e-12 (exactly equal
        distances are ordered by sample index, as the plain path orders them where the tree holds
        sign copies).

        ``memory`` (with ``fast`` and ``eps`` 0; the queries ``x`` being the same rollouts' next
        step) answers from the rows remembered at earlier steps where that is provably exact:
        :class:`NeighbourMemory`.

        Returns
        -------
        idx : ``(K, m)`` sample indices (0 where missing), ``m = min(m_max, M)``.
        logw : ``(K, m)`` log input weights ``-d / 2`` (``-inf`` where missing).
        """
        self._require()
        x = np.atleast_2d(x)
        m = int(min(self.m_max, self.X_.shape[0]))
        if self.search_ == "scan":
            if memory is not None and fast and eps == 0.0 and self._memory_pays(memory, x.shape[0]):
                return self._scan_remembered(x, m, memory)
            return self._scan(x, m, min(self.X_.shape[0], m + SCAN_SPARE))[:2]
        flips = _query_flips(x, self.x_space_, self.quat_bounds_)
        qrows, qowner = _variants(x, self.x_space_, flip=flips)
        n_aug = self.tree_.n
        k_full = int(min(n_aug, m * self.max_variants_))
        # fast: ask for m rows first (sign copies of one sample are rarely both that near; the
        # horizon check below asks again where they were): on the bench's pushes no query was asked again
        k0 = int(min(k_full, m if fast else m * min(self.max_variants_, 2)))
        proj = self._projection() if fast else None
        if (memory is not None and fast and eps == 0.0 and (proj is None or proj[1].shape[1] >= MEMORY_MIN_DIMS)
                and self._memory_pays(memory, x.shape[0])):
            return self._remembered(x, flips, qrows, qowner, m, k_full, memory)
        idx, logw, horizon = self._tree_query(x, qrows, qowner, k0, m, fast, eps)
        # Samples beyond a query's horizon (the smallest k0-th distance of its variants)
        # were not seen; the answer is exact when its m-th distance is within the horizon.
        redo = np.flatnonzero(-0.5 * horizon**2 > logw[:, -1])
        if redo.size and k_full > k0:
            sel = np.isin(qowner, redo)
            remap = np.full(x.shape[0], -1, dtype=np.int64)
            remap[redo] = np.arange(redo.size)
            i2, w2, _ = self._tree_query(x[redo], qrows[sel], remap[qowner[sel]], k_full, m, fast, eps)
            idx[redo], logw[redo] = i2, w2
        return idx, logw

    def _memory_pays(self, memory: NeighbourMemory, k: int) -> bool:
        """Whether this factor's ``k`` queries go through ``memory``: during its first
        ``MEMORY_TRIAL_STEPS`` steps, and after them while it answered at least half of them."""
        ent = memory.entries.get(id(self))
        return ent is None or ent.steps < MEMORY_TRIAL_STEPS or 2 * ent.reused >= ent.steps * k

    def _scan(
        self, x: FloatArray, m: int, kq: int
    ) -> tuple[IntArray, FloatArray, IntArray, FloatArray, FloatArray]:
        """The exact scan: the ``m`` nearest samples of each query ``x`` ``(K, D)``, ordered by distance
        (:meth:`KernelSpace.exact_distance`) and then sample index; index 0 and log weight ``-inf``
        where missing (farther than ``d_max``).  Also returns the ``kq`` rows ranked nearest
        ``(K, kq)``, sorted as the answer is, their squared distances ``(K, kq)``, and each query's
        reach ``(K,)``: every sample not among them is at least that far (kernel distance, not
        squared; ``inf`` when ``kq`` is every sample).

        Every sample is ranked by the expansion of :meth:`KernelSpace.pairwise_prepared` (one
        matrix product per block), whose rounding error is bounded by ``SCAN_ROUNDING`` times the
        squared norms; the ``kq`` ranked nearest get exact distances.  Where the ``m``-th of them
        is not provably nearer than every sample left out (ties across the cut), every sample whose
        ranking is within the ``m``-th's distance plus that bound gets an exact distance too."""
        n_samples = self.X_.shape[0]
        if self.scan_prep_ is None:
            self.scan_prep_ = self.x_space_.prepare(self.X_, contiguous=True)
            lin = [i for i, k in enumerate(self.x_space_.kinds) if k != "angle"]
            sx = self.X_[:, lin] * self.x_space_.scale[lin]
            self.scan_prep_["norm_max"] = float(np.max(np.einsum("ij,ij->i", sx, sx)))
            self.scan_prep_["lin"] = lin
        prep = self.scan_prep_
        if kq < n_samples:
            # chunks of queries bound the (chunk, M, angles) temporaries of Euler distances
            step = max(1, int(2e6 // max(n_samples, 1)))
            ranked = np.vstack([self.x_space_.pairwise_prepared(x[i:i + step], prep)
                                for i in range(0, x.shape[0], step)])
            part = np.argpartition(ranked, kq, axis=1)
            rows = part[:, :kq]
            left = np.take_along_axis(ranked, part[:, kq:kq + 1], axis=1)[:, 0]
            sq = x[:, prep["lin"]] * self.x_space_.scale[prep["lin"]]
            bound = SCAN_ROUNDING * (np.einsum("ij,ij->i", sq, sq) + prep["norm_max"]) + 1e-12
            reach = np.sqrt(np.maximum(left - bound, 0.0))
        else:
            rows = np.broadcast_to(np.arange(n_samples), (x.shape[0], n_samples)).copy()
            reach = np.full(x.shape[0], np.inf)
        rows, dist = self._scan_sorted(x, rows, self.X_[rows])
        idx, logw, clear = self._scan_answer(rows, dist, m, reach)
        for i in np.flatnonzero(~clear):
            # ties across the cut (clean data: many samples at the same distance): every sample whose
            # ranking allows an exact distance within the m-th (or d_max) gets one
            thr = min(float(dist[i, m - 1]), self.d_max_)
            cand = np.flatnonzero(ranked[i] <= thr + bound[i])
            if cand.shape[0] < m:  # fewer within d_max: the rest are missing anyway
                cand = np.concatenate([cand, np.setdiff1d(rows[i], cand)[: m - cand.shape[0]]])
            r, d = self._scan_sorted(x[i:i + 1], cand[None, :], self.X_[cand][None, :, :])
            idx[i], logw[i], _ = self._scan_answer(r, d, m, np.full(1, np.inf))
        return idx, logw, rows, dist, reach

    def _scan_sorted(self, x: FloatArray, rows: IntArray, points: FloatArray) -> tuple[IntArray, FloatArray]:
        """Rows ``(K, k)`` with inputs ``points`` ``(K, k, D)`` ordered by their exact squared distance to
        the queries ``x`` ``(K, D)`` (:meth:`KernelSpace.exact_distance`, compiled:
        :func:`pushpredict_core.compiled.scan_sorted`) and then by sample index; returns rows and
        distances ``(K, k)``."""
        from pushpredict_core.compiled import scan_sorted  # numba, loaded on first use

        got: tuple[IntArray, FloatArray] = scan_sorted(
            np.ascontiguousarray(x), np.ascontiguousarray(rows), np.ascontiguousarray(points), *self._scan_kernel())
        return got

    def _scan_kernel(self) -> tuple[FloatArray, IntArray, NDArray[np.bool_], IntArray]:
        """The compiled scan's description of the kernel distance: per-column scales ``(D,)``, the
        columns outside quaternion blocks, which of them are angles, and the quaternion blocks'
        first columns (made once per fit)."""
        if self.scan_kernel_ is None:
            kinds = self.x_space_.kinds
            plain = np.array([c for c, kd in enumerate(kinds) if kd != "quat"], dtype=np.int64)
            angle = np.array([kinds[c] == "angle" for c in plain], dtype=np.bool_)
            starts = np.array([sl.start for sl in self.x_space_.quat_blocks()], dtype=np.int64)
            self.scan_kernel_ = (self.x_space_.scale, plain, angle, starts)
        return self.scan_kernel_

    def _scan_answer(
        self, rows: IntArray, dist: FloatArray, m: int, reach: FloatArray
    ) -> tuple[IntArray, FloatArray, NDArray[np.bool_]]:
        """The first ``m`` of sorted rows and squared distances ``(K, k)`` as ``(K, m)`` indices and log
        weights (0 and ``-inf`` beyond ``d_max``), and whether that answer is provably every query's
        own: its ``m``-th distance (or ``sqrt(d_max)``, if nearer) nearer than ``reach`` ``(K,)``."""
        d = dist[:, :m]
        near = d <= self.d_max_
        idx = np.where(near, rows[:, :m], 0).astype(np.int64)
        logw = np.where(near, -0.5 * d, -np.inf)
        mth = np.minimum(np.sqrt(d[:, -1]), np.sqrt(self.d_max_))
        return idx, logw, np.asarray(mth * (1.0 + MEMORY_MARGIN) < reach)

    def _scan_remembered(self, x: FloatArray, m: int, memory: NeighbourMemory) -> tuple[IntArray, FloatArray]:
        """:meth:`_scan` with a :class:`NeighbourMemory`: a query is answered from the samples it kept
        (``SCAN_MEMORY_ROWS * m``, fewer where ``SCAN_MEMORY_BYTES`` would not hold them) when the
        triangle inequality proves they hold its ``m`` nearest (every other sample is at least
        ``reach - |x - x_0|`` away, ``x_0`` where they were scanned); the answer is then the scan's
        own, bit for bit (the same samples, distances and order).  The others are scanned again and
        their new rows kept."""
        k = x.shape[0]
        ent = memory.entries.get(id(self))
        idx = np.zeros((k, m), dtype=np.int64)
        logw = np.full((k, m), -np.inf)
        miss = np.ones(k, dtype=bool)
        if isinstance(ent, _ScanRemembered) and ent.x.shape == x.shape:
            from pushpredict_core.compiled import remembered_scan

            ent.steps += 1
            moved = np.sqrt(self.x_space_.exact_distance(x, ent.x))
            rows, dist = remembered_scan(np.ascontiguousarray(x), ent.rows, ent.points, ent.old, moved, m,
                                         *self._scan_kernel(), MEMORY_MARGIN)
            i1, w1, ok = self._scan_answer(rows, dist, m, ent.reach - moved * (1.0 + MEMORY_MARGIN))
            idx[ok], logw[ok] = i1[ok], w1[ok]
            miss = ~ok
            memory.reused += int(ok.sum())
            ent.reused += int(ok.sum())
        else:
            ent = None
        if not np.any(miss):
            return idx, logw
        memory.asked += int(miss.sum())
        per_row = 8 * self.X_.shape[1] * k  # bytes of one kept sample's inputs over the batch
        kq = int(min(self.X_.shape[0], max(MEMORY_ROWS, min(SCAN_MEMORY_ROWS, SCAN_MEMORY_BYTES // (per_row * m))) * m))
        i2, w2, rows2, dist2, reach2 = self._scan(x[miss], m, kq)
        idx[miss], logw[miss] = i2, w2
        if ent is not None:
            ent.x[miss], ent.rows[miss], ent.points[miss] = x[miss], rows2, self.X_[rows2]
            ent.old[miss], ent.reach[miss] = np.sqrt(dist2), reach2
        else:
            memory.entries[id(self)] = _ScanRemembered(x.copy(), rows2, self.X_[rows2], np.sqrt(dist2), reach2, 1, 0)
        return idx, logw

    def _remembered(
        self, x: FloatArray, flips: list[NDArray[np.bool_]], qrows: FloatArray, qowner: IntArray, m: int,
        k_full: int, memory: NeighbourMemory,
    ) -> tuple[IntArray, FloatArray]:
        """:meth:`neighbours` (fast, exact) with a :class:`NeighbourMemory`.

        A query is answered from the remembered rows when they provably hold its ``m`` nearest
        samples and the answer is unambiguous (no two of the ``m + 1`` nearest distinct samples at
        equal distances, nor the ``m``-th and the next within ``MEMORY_MARGIN``: there the tree's own
        order decides, so the tree answers as without memory); else the tree is asked for
        ``MEMORY_ROWS * m`` rows, which are remembered.  Returns ``(K, m)`` indices and log weights."""
        from pushpredict_core.compiled import remembered_merge  # numba, loaded on first use

        k = x.shape[0]
        n_samples = self.X_.shape[0]
        data = self.tree_.data
        ub = float(np.sqrt(self.d_max_))
        coords = _tree_coordinates(qrows, self.x_space_)[0]
        idx = np.zeros((k, m), dtype=np.int64)
        logw = np.full((k, m), -np.inf)
        miss = np.ones(k, dtype=bool)
        got = memory.entries.get(id(self))
        ent = got if isinstance(got, _Remembered) else None
        same = (ent is not None and ent.qowner.shape == qowner.shape and bool(np.array_equal(ent.qowner, qowner))
                and all(np.array_equal(a, b) for a, b in zip(ent.flips, flips, strict=True)))
        if same:
            assert ent is not None
            ent.steps += 1
            moved = np.sqrt(np.sum((coords - ent.coords) ** 2, axis=1))
            i1, w1, clear = remembered_merge(k, qowner, coords, ent.points, ent.rows, ent.dist, moved, self.tree_.n,
                                             self.owner_, m, n_samples, float(self.d_max_), MEMORY_MARGIN)
            ok = clear & _within_reach(w1, qowner, ent.reach - moved, ub)
            idx[ok], logw[ok] = i1[ok], w1[ok]
            miss = ~ok
            memory.reused += int(ok.sum())
            ent.reused += int(ok.sum())
        if not np.any(miss):
            return idx, logw
        memory.asked += int(miss.sum())
        sel = miss[qowner]
        n_miss = int(miss.sum())
        remap = np.full(k, -1, dtype=np.int64)
        remap[miss] = np.arange(n_miss)
        sub_owner = remap[qowner[sel]]
        kq = int(min(self.tree_.n, max(k_full, MEMORY_ROWS * m)))  # >= k_full: exact as the redo below
        csel = coords[sel]
        if kq < self.tree_.n:
            sidx, dist, reach = self._screen_rows(csel, kq)
        else:  # every row: the tree's answer is all of them (sorted here: the projected tree's is not)
            sidx, dist = self._tree_rows(csel, kq, True, 0.0)
            order = np.argsort(dist, axis=1, kind="stable")
            sidx, dist = np.take_along_axis(sidx, order, axis=1), np.take_along_axis(dist, order, axis=1)
            sidx[~np.isfinite(dist)] = self.tree_.n
            reach = np.full(csel.shape[0], ub)
        points = data[np.minimum(sidx, data.shape[0] - 1)]
        i2, w2, clear2 = remembered_merge(n_miss, sub_owner, csel, points, sidx, dist, np.zeros(csel.shape[0]),
                                          self.tree_.n, self.owner_, m, n_samples, float(self.d_max_), MEMORY_MARGIN)
        # the screened rows hold a query's m nearest when its m-th is nearer than every row left out
        clear2 = clear2 & _within_reach(w2, sub_owner, reach, ub)
        if not np.all(clear2):  # ties, or beyond the screen: the answer the tree gives without memory
            u = np.flatnonzero(~clear2)
            i2[u], w2[u] = self.neighbours(x[np.flatnonzero(miss)[u]], fast=True)
        idx[miss], logw[miss] = i2, w2
        if same:
            assert ent is not None
            ent.coords[sel], ent.rows[sel], ent.points[sel], ent.reach[sel] = csel, sidx, points, reach
            ent.dist[sel] = dist
        else:  # every query was asked (``sel`` is all rows): the new answers are the whole entry
            memory.entries[id(self)] = _Remembered([f.copy() for f in flips], qowner.copy(), csel, sidx, points,
                                                   dist, reach, 1 + (ent.steps if ent else 0),
                                                   ent.reused if ent else 0)
        return idx, logw

    def _screen_rows(self, coords: FloatArray, kq: int) -> tuple[IntArray, FloatArray, FloatArray]:
        """The ``kq`` tree rows nearest each query row ``coords`` ``(n, D)`` (tree coordinates) by a full
        scan, for a :class:`NeighbourMemory`: rows ``(n, kq)`` in ascending distance (``tree.n`` at
        ``sqrt(d_max)`` or farther), their distances as the tree computes them, and each row's reach
        (every tree row left out is at least that far).

        The scan ranks all rows by ``|c|^2 + |x|^2 - 2 c.x`` (one matrix product over the rows,
        centred), which has a rounding error of a few ulps of ``|c|^2 + |x|^2``; the reach is the
        smallest ranked value left out less a generous bound of that error, so the answer is exact.
        Where a k-d tree cannot prune (many dimensions, queries away from the data) this costs a
        fraction of a tree query of ``kq`` rows."""
        from pushpredict_core.compiled import row_distances

        if self.screen_ is None:
            mean = self.tree_.data.mean(axis=0)
            centred = np.ascontiguousarray(self.tree_.data - mean)
            norms = np.einsum("ij,ij->i", centred, centred)
            self.screen_ = (mean, centred, norms, float(norms.max()))
        mean, centred, norms, nmax = self.screen_
        q = coords - mean
        qq = np.einsum("ij,ij->i", q, q)
        rank = qq[:, None] + norms[None, :] - 2.0 * (q @ centred.T)  # (n, rows)
        part = np.argpartition(rank, kq, axis=1)
        cand = part[:, :kq]
        left = np.take_along_axis(rank, part[:, kq:kq + 1], axis=1)[:, 0]  # the smallest left out
        reach = np.sqrt(np.maximum(left - 1e-9 * (qq + nmax) - 1e-12, 0.0))
        dist = row_distances(coords, self.tree_.data, cand, float(self.d_max_))
        order = np.argsort(dist, axis=1, kind="stable")
        rows = np.take_along_axis(cand, order, axis=1)
        dist = np.take_along_axis(dist, order, axis=1)
        rows[~np.isfinite(dist)] = self.tree_.n
        return rows, dist, np.minimum(reach, np.sqrt(self.d_max_))

    def _projection(self) -> tuple[FloatArray, FloatArray, cKDTree] | None:
        """Mean ``(D,)``, principal directions ``(D, p)`` and a k-d tree of the tree rows' coordinates
        in them, when the rows lie in a ``p < D`` dimensional affine subspace (to ``SUBSPACE_TOL``;
        e.g. planar pushes: heights and tilt components constant); else ``None``.  Built on first use.

        In such a subspace the squared distance of a query to every row is its squared distance
        in the subspace plus the same constant (the query's distance to the subspace), so the
        nearest rows are the same; the tree works in ``p`` instead of ``D`` dimensions, along axes
        that follow the data.  Not for periodic (Euler angle) columns.
        """
        if not self.ptree_checked_:
            self.ptree_checked_ = True
            data = self.tree_.data
            if self.param != "euler" and data.shape[0] > data.shape[1]:
                mean = data.mean(axis=0)
                c = data - mean
                ev, vec = np.linalg.eigh(c.T @ c)
                keep = ev > float(ev.max()) * 1e-12  # eigh leaves ~1e-16 of the largest in empty directions
                basis = np.ascontiguousarray(vec[:, keep])
                if PROJECT_MIN_DIMS <= basis.shape[1] < data.shape[1]:
                    resid = c - (c @ basis) @ basis.T
                    if float(np.sqrt(np.max(np.sum(resid * resid, axis=1)))) <= SUBSPACE_TOL:
                        self.ptree_ = (mean, basis, cKDTree(c @ basis, balanced_tree=False))
        return self.ptree_

    def _tree_query(
        self, x: FloatArray, qrows: FloatArray, qowner: IntArray, kq: int, m: int, fast: bool = False,
        eps: float = 0.0,
    ) -> tuple[IntArray, FloatArray, FloatArray]:
        coords = _tree_coordinates(qrows, self.x_space_)[0]
        sidx, dist = self._tree_rows(coords, kq, fast, eps)
        horizon = np.full(x.shape[0], np.inf)
        np.minimum.at(horizon, qowner, np.max(dist, axis=1))  # the last (kq-th) distance where sorted
        idx, logw = self._merged(x.shape[0], qowner, dist, sidx, m, fast)
        return idx, logw, horizon

    def _tree_rows(self, coords: FloatArray, kq: int, fast: bool, eps: float) -> tuple[IntArray, FloatArray]:
        """The tree's ``kq`` nearest rows ``(nq, kq)`` (``tree.n`` where missing) of query rows
        ``coords`` ``(nq, D)`` (tree coordinates) and their distances (``inf`` where missing or at
        least ``sqrt(d_max)``; sorted unless the projected tree answered)."""
        ub = np.sqrt(self.d_max_)
        proj = self._projection() if fast else None
        if proj is None:
            dist, sidx = self.tree_.query(coords, k=kq, distance_upper_bound=ub, eps=eps)
            dist = np.asarray(dist).reshape(coords.shape[0], kq)
            sidx = np.asarray(sidx).reshape(coords.shape[0], kq)
        else:
            from pushpredict_core.compiled import row_distances  # numba, loaded on first use

            mean, basis, ptree = proj
            _d, sidx = ptree.query((coords - mean) @ basis, k=kq, distance_upper_bound=ub, eps=eps)
            sidx = np.asarray(sidx).reshape(coords.shape[0], kq)
            dist = row_distances(coords, self.tree_.data, sidx, self.d_max_)  # unsorted; the tree's bound is strict
        return sidx, dist

    def _merged(
        self, k: int, qowner: IntArray, dist: FloatArray, sidx: IntArray, m: int, fast: bool
    ) -> tuple[IntArray, FloatArray]:
        """The ``m`` nearest distinct samples ``(k, m)`` of each query from its variants' tree answers."""
        if fast and (self._projection() is not None or self.owner_.shape[0] > self.X_.shape[0]):
            from pushpredict_core.compiled import merge_variants

            return merge_variants(k, qowner, dist, sidx, self.owner_, m, self.X_.shape[0])  # type: ignore[no-any-return]
        return _merge(k, qowner, dist, sidx, self.owner_, m)

    def log_kernel_sum(self, idx: IntArray, logw: FloatArray, y: FloatArray) -> FloatArray:
        """``log sum_j w_j K(y, y_j)`` over the selected samples; ``y`` ``(K, n, P)`` -> ``(K, n)``.

        Unnormalised (eq. 20 up to a factor constant in ``y``); ``-inf`` where no sample is relevant.
        """
        yj = self.Y_[idx]  # (K, m, P)
        d = self.y_space_.pairwise(y, yj)  # (K, n, m)
        s = logw[:, None, :] - 0.5 * d
        return _logsumexp(s)

    def prepare(self, idx: IntArray, logw: FloatArray) -> dict[str, Any]:
        """Per-query constants of :meth:`log_kernel_sum` for the selected samples (reused by the optimiser)."""
        yj = self.Y_[idx]
        prep: dict[str, Any] = {"idx": idx, "logw": logw}
        if self.param != "euler":
            sy = yj * self.y_space_.scale
            prep["yt_pos"] = np.ascontiguousarray(np.swapaxes(sy[..., :3], 1, 2))
            prep["yt_quat"] = np.ascontiguousarray(np.swapaxes(sy[..., 3:], 1, 2))
            prep["c"] = logw - 0.5 * np.sum(sy * sy, axis=-1)  # (K, m)
        return prep

    def log_kernel_sum_prepared(self, prep: dict[str, Any], y: FloatArray) -> FloatArray:
        """:meth:`log_kernel_sum` with :meth:`prepare`'s constants; ``y`` ``(K, n, P)`` -> ``(K, n)``.

        For quaternion parameterisations the exponent is expanded as
        ``c_j - |u|^2 / 2 + u_p . v_jp + |u_q . v_jq|`` (scaled vectors), two
        batched matrix products per call.
        """
        if self.param == "euler":
            return self.log_kernel_sum(prep["idx"], prep["logw"], y)
        sa = y * self.y_space_.scale
        s = (sa[..., :3] @ prep["yt_pos"]) + np.abs(sa[..., 3:] @ prep["yt_quat"])
        s += prep["c"][:, None, :]
        return _logsumexp(s) - 0.5 * np.sum(sa * sa, axis=-1)

    def sample(self, idx: IntArray, logw: FloatArray, n: int, rng: np.random.Generator) -> FloatArray:
        """``n`` draws ``(K, n, P)`` from ``p(y | x)``: pick ``j`` with probability ``w_j / sum w``,
        then add Gaussian noise of the output bandwidths (quaternions re-normalised).

        Rows without relevant samples give the training output of their first slot
        (callers check the weights).
        """
        finite = np.isfinite(logw)
        top = np.max(logw, axis=1, keepdims=True, initial=-np.inf, where=finite)
        # rows without a finite weight: any finite shift will do, their weights are zeroed below
        w = np.exp(logw - np.where(np.isfinite(top), top, 0.0))
        w = np.where(finite, w, 0.0)
        tot = w.sum(axis=1, keepdims=True)
        cdf = np.cumsum(w, axis=1) / np.where(tot > 0, tot, 1.0)
        u = rng.random((idx.shape[0], n))
        pick = np.minimum((cdf[:, None, :] <= u[..., None]).sum(-1), idx.shape[1] - 1)
        j = np.take_along_axis(idx, pick, axis=1)
        y = self.Y_[j] + rng.standard_normal((idx.shape[0], n, self.Y_.shape[1])) * self.y_space_.bandwidth
        return normalise_quats(y, self.param)


def _per_block(cols: FloatArray, param: str) -> FloatArray:
    """Per-block values ``(2 n,)`` (position, rotation) of per-column multipliers ``(n size,)``."""
    size = block_size(param)
    c = cols.reshape(-1, size)
    return np.stack([c[:, 0], c[:, 3]], axis=1).ravel()


def normalise_quats(v: FloatArray, param: str) -> FloatArray:
    """Re-normalise (and canonicalise to ``w >= 0``) every quaternion block of vectors ``(..., 7 n)``."""
    if param == "euler":
        return v
    out = v.copy()
    for b in range(v.shape[-1] // 7):
        sl = slice(b * 7 + 3, b * 7 + 7)
        q = out[..., sl]
        q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-300)
        q = np.where(q[..., 3:4] < 0, -q, q)
        out[..., sl] = q
    return out


def _logsumexp(s: FloatArray) -> FloatArray:
    mx = np.max(s, axis=-1)
    safe = np.where(np.isfinite(mx), mx, 0.0)
    with np.errstate(divide="ignore"):
        out = safe + np.log(np.sum(np.exp(s - safe[..., None]), axis=-1))
    return np.where(np.isfinite(mx), out, -np.inf)


def _merge(
    k: int, qowner: IntArray, dist: FloatArray, sidx: IntArray, owner: IntArray, m: int
) -> tuple[IntArray, FloatArray]:
    """Merge tree answers of query variants: unique samples, smallest distance, ``m`` best per query."""
    out_idx = np.zeros((k, m), dtype=np.int64)
    out_logw = np.full((k, m), -np.inf)
    valid = np.isfinite(dist)
    if qowner.shape[0] == k and owner.shape[0] == int(owner.max()) + 1 and dist.shape[1] >= m:
        # No variants anywhere: the tree's sorted answer is final.
        out_idx[:] = np.where(valid[:, :m], sidx[:, :m], 0)
        out_logw[:] = np.where(valid[:, :m], -0.5 * dist[:, :m] ** 2, -np.inf)
        return out_idx, out_logw
    qo = np.broadcast_to(qowner[:, None], dist.shape)[valid]
    so = owner[sidx[valid]]
    d2 = dist[valid] ** 2
    order = np.lexsort((d2, so, qo))
    qo, so, d2 = qo[order], so[order], d2[order]
    first = np.ones(qo.shape[0], dtype=bool)
    first[1:] = (qo[1:] != qo[:-1]) | (so[1:] != so[:-1])
    qo, so, d2 = qo[first], so[first], d2[first]
    order = np.lexsort((d2, qo))
    qo, so, d2 = qo[order], so[order], d2[order]
    starts = np.searchsorted(qo, np.arange(k))
    rank = np.arange(qo.shape[0]) - starts[qo]
    keep = rank < m
    out_idx[qo[keep], rank[keep]] = so[keep]
    out_logw[qo[keep], rank[keep]] = -0.5 * d2[keep]
    return out_idx, out_logw
