"""Kernel factor densities: fast paths against brute-force kernel sums."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import NotFittedError, ValidationError
from pushpredict_core.kde import FactorDensity, check_H, rule_of_thumb

PARAMS = ("euler", "quat", "vmf")


def _vectors(rot: Rotation, pos: np.ndarray, param: str) -> np.ndarray:
    if param == "euler":
        return np.hstack([pos, rot.as_euler("xyz")])
    q = rot.as_quat()
    q[q[:, 3] < 0] *= -1
    return np.hstack([pos, q])


def _data(param: str, n: int, n_x: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xs = []
    for b in range(n_x):
        # one block of arbitrary rotations (covers w ~ 0 and angles ~ +-pi), others small
        rot = Rotation.random(n, random_state=seed + b) if b == 0 else Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3)))
        xs.append(_vectors(rot, rng.normal(0, 0.05, (n, 3)), param))
    y = _vectors(Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))), rng.normal(0, 0.01, (n, 3)), param)
    return np.hstack(xs), y


def _brute_distance(a: np.ndarray, b: np.ndarray, bw: np.ndarray, param: str) -> float:
    """Obviously correct per-block kernel distance (eqs. 22-25)."""
    size = 6 if param == "euler" else 7
    d = 0.0
    for s in range(0, a.shape[0], size):
        d += float(np.sum(((a[s:s + 3] - b[s:s + 3]) / bw[s:s + 3]) ** 2))
        if param == "euler":
            diff = a[s + 3:s + 6] - b[s + 3:s + 6]
            diff[[0, 2]] = np.angle(np.exp(1j * diff[[0, 2]]))
            d += float(np.sum((diff / bw[s + 3:s + 6]) ** 2))
        elif param == "quat":
            q, qh, h = a[s + 3:s + 7], b[s + 3:s + 7], bw[s + 3:s + 7]
            d += min(float(np.sum(((q - qh) / h) ** 2)), float(np.sum(((q + qh) / h) ** 2)))
        else:
            kappa = 1.0 / bw[s + 3] ** 2
            d += 2.0 * kappa * (1.0 - abs(float(np.dot(a[s + 3:s + 7], b[s + 3:s + 7]))))
    return d


@pytest.mark.parametrize("param", PARAMS)
@pytest.mark.parametrize("index", ["tree", "scan"])
def test_neighbours_match_bruteforce(param: str, index: str) -> None:
    X, Y = _data(param, 400, 2, 1)
    f = FactorDensity(param=param, n_x=2, H=0.8, m_max=25, index=index, max_distance=50.0).fit(X, Y)
    assert f.search_ == index  # one arbitrary block: about 1.7 tree rows per sample, below the budget
    Q, _ = _data(param, 6, 2, 7)
    idx, logw = f.neighbours(Q)
    bw = f.x_space_.bandwidth
    for k in range(Q.shape[0]):
        d = np.array([_brute_distance(Q[k], X[j], bw, param) for j in range(X.shape[0])])
        best = np.sort(d)[:25]
        got = np.sort(-2.0 * logw[k])
        np.testing.assert_allclose(got, best, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(-2.0 * logw[k], d[idx[k]], rtol=1e-9, atol=1e-9)


def test_wide_euler_bandwidths_stay_exact_without_copies() -> None:
    """Wide angle bandwidths (H = 4, four arbitrary rotations): exact circular neighbours, one tree row per sample.

    The tree used to enter samples near +-pi again shifted by 2 pi; here every
    angle is "near" and that meant 2^8 copies of each row.
    """
    rng = np.random.default_rng(3)
    n, n_x = 300, 4
    rots = [Rotation.random(n, random_state=10 + b) for b in range(n_x)]
    X = np.hstack([_vectors(r, rng.normal(0, 0.05, (n, 3)), "euler") for r in rots])
    Y = _vectors(Rotation.random(n, random_state=20), rng.normal(0, 0.01, (n, 3)), "euler")
    f = FactorDensity(param="euler", n_x=n_x, H=4.0, m_max=30, max_distance=50.0).fit(X, Y)
    assert f.tree_.n == n
    Q = np.hstack([_vectors(Rotation.random(5, random_state=30 + b), rng.normal(0, 0.05, (5, 3)), "euler")
                   for b in range(n_x)])
    Q[0, 3] = np.pi  # on the seam itself
    Q[1, 5] = -np.pi
    idx, logw = f.neighbours(Q)
    bw = f.x_space_.bandwidth
    for k in range(Q.shape[0]):
        d = np.array([_brute_distance(Q[k], X[j], bw, "euler") for j in range(n)])
        np.testing.assert_allclose(np.sort(-2.0 * logw[k]), np.sort(d)[:30], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(-2.0 * logw[k], d[idx[k]], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("param", ["quat", "vmf"])
def test_many_sign_copies_fall_back_to_an_exact_scan(param: str) -> None:
    """Four arbitrary rotations: up to 16 sign copies per sample, so the tree gives way to a scan."""
    rng = np.random.default_rng(5)
    n, n_x = 300, 4
    X = np.hstack([_vectors(Rotation.random(n, random_state=40 + b), rng.normal(0, 0.05, (n, 3)), param)
                   for b in range(n_x)])
    Y = _vectors(Rotation.random(n, random_state=50), rng.normal(0, 0.01, (n, 3)), param)
    f = FactorDensity(param=param, n_x=n_x, H=1.0, m_max=20, max_distance=50.0).fit(X, Y)
    assert f.index == "tree" and f.search_ == "scan" and not hasattr(f, "tree_")
    Q = np.hstack([_vectors(Rotation.random(4, random_state=60 + b), rng.normal(0, 0.05, (4, 3)), param)
                   for b in range(n_x)])
    idx, logw = f.neighbours(Q)
    bw = f.x_space_.bandwidth
    for k in range(Q.shape[0]):
        d = np.array([_brute_distance(Q[k], X[j], bw, param) for j in range(n)])
        np.testing.assert_allclose(np.sort(-2.0 * logw[k]), np.sort(d)[:20], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(-2.0 * logw[k], d[idx[k]], rtol=1e-9, atol=1e-9)


def _planar(n: int, n_x: int, rng: np.random.Generator) -> np.ndarray:
    """Blocks of planar poses: height and tilt constant, yaw within +-2 rad (sign copies where |w| < 0.71)."""
    blocks = []
    for _b in range(n_x):
        pos = np.column_stack([rng.normal(0, 0.05, (n, 2)), np.full(n, 0.03)])
        blocks.append(_vectors(Rotation.from_euler("z", rng.uniform(-2.0, 2.0, (n, 1))), pos, "quat"))
    return np.hstack(blocks)


@pytest.mark.parametrize("param", ["quat", "vmf"])
def test_projected_neighbours_match_bruteforce(param: str) -> None:
    """Planar rows span 12 of 21 dimensions: the projected tree finds the brute-force neighbours
    and the plain tree's answer (same samples, distances to rounding)."""
    rng = np.random.default_rng(8)
    X = _planar(600, 3, rng)
    Y = _vectors(Rotation.from_rotvec(rng.normal(0, 0.1, (600, 3))), rng.normal(0, 0.01, (600, 3)), param)
    f = FactorDensity(param=param, n_x=3, H=0.5, m_max=25, max_distance=50.0).fit(X, Y)
    Q = _planar(6, 3, rng)
    Q[0, 2] += 5e-4  # off the data's subspace: 2 height bandwidths higher
    Q[1, 3] = 1e-3  # a tilted query
    Q[1, 3:7] /= np.linalg.norm(Q[1, 3:7])
    idx, logw = f.neighbours(Q, fast=True)
    assert f.ptree_ is not None and f.ptree_[1].shape == (21, 12)
    assert np.all(np.isfinite(logw))
    i0, w0 = f.neighbours(Q)
    np.testing.assert_array_equal(idx, i0)
    np.testing.assert_allclose(logw, w0, rtol=1e-12, atol=1e-12)
    bw = f.x_space_.bandwidth
    for k in range(Q.shape[0]):
        d = np.array([_brute_distance(Q[k], X[j], bw, param) for j in range(X.shape[0])])
        np.testing.assert_allclose(np.sort(-2.0 * logw[k]), np.sort(d)[:25], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(-2.0 * logw[k], d[idx[k]], rtol=1e-9, atol=1e-9)


def test_projection_declined_where_it_cannot_pay() -> None:
    """Rows spanning all dimensions, or fewer than PROJECT_MIN_DIMS: the plain tree answers."""
    X, Y = _data("quat", 300, 2, 4)
    f = FactorDensity(param="quat", n_x=2, m_max=10).fit(X, Y)
    i0, w0 = f.neighbours(X[:3])
    idx, logw = f.neighbours(X[:3], fast=True)
    assert f.ptree_ is None
    np.testing.assert_array_equal(idx, i0)
    np.testing.assert_array_equal(logw, w0)
    rng = np.random.default_rng(9)
    g = FactorDensity(param="quat", n_x=1, m_max=10).fit(_planar(300, 1, rng), Y)  # 4 of 7 dimensions
    g.neighbours(X[:3, :7], fast=True)
    assert g.ptree_ is None


@pytest.mark.parametrize("param", PARAMS)
def test_log_kernel_sum_matches_full_sum(param: str) -> None:
    X, Y = _data(param, 150, 1, 3)
    f = FactorDensity(param=param, n_x=1, H=1.0, m_max=150, max_distance=100.0).fit(X, Y)
    Q, Yq = _data(param, 3, 1, 9)
    idx, logw = f.neighbours(Q)
    got = f.log_kernel_sum(idx, logw, Yq[:, None, :].repeat(2, axis=1))
    for k in range(3):
        terms = [-0.5 * _brute_distance(Q[k], X[j], f.x_space_.bandwidth, param)
                 - 0.5 * _brute_distance(Yq[k], Y[j], f.y_space_.bandwidth, param) for j in range(150)]
        ref = np.log(np.sum(np.exp(terms)))
        np.testing.assert_allclose(got[k], [ref, ref], rtol=1e-8)


def test_no_relevant_sample_gives_minus_inf() -> None:
    X, Y = _data("quat", 100, 1, 2)
    f = FactorDensity(param="quat", n_x=1, m_max=10).fit(X, Y)
    far = X[:1].copy()
    far[0, :3] = 100.0
    idx, logw = f.neighbours(far)
    assert np.all(np.isneginf(logw))
    assert np.all(np.isneginf(f.log_kernel_sum(idx, logw, Y[None, :2])))


def test_sample_without_relevant_samples_gives_first_slot_quietly() -> None:
    X, Y = _data("quat", 100, 1, 2)
    f = FactorDensity(param="quat", n_x=1, H=0.5, m_max=10).fit(X, Y)
    far = np.vstack([X[:1], X[:1]])
    far[1, :3] = 100.0  # row 1 has no sample within reach, row 0 does
    idx, logw = f.neighbours(far)
    assert np.all(np.isneginf(logw[1])) and np.any(np.isfinite(logw[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "invalid value" from -inf - -inf
        s = f.sample(idx, logw, 20, np.random.default_rng(0))
    assert np.all(np.isfinite(s))
    spread = np.linalg.norm(s[1, :, :3] - Y[idx[1, 0], :3], axis=-1)
    assert np.all(spread < 6 * f.y_space_.bandwidth[:3].max())


def test_sample_near_training_outputs() -> None:
    X, Y = _data("quat", 200, 1, 4)
    f = FactorDensity(param="quat", n_x=1, H=0.5, m_max=5).fit(X, Y)
    idx, logw = f.neighbours(X[:2])
    s = f.sample(idx, logw, 50, np.random.default_rng(0))
    assert s.shape == (2, 50, 7)
    np.testing.assert_allclose(np.linalg.norm(s[..., 3:], axis=-1), 1.0)
    for k in range(2):
        cand = Y[idx[k]]
        nearest = np.min(np.linalg.norm(s[k][:, None, :3] - cand[None, :, :3], axis=-1), axis=1)
        assert np.all(nearest < 6 * f.y_space_.bandwidth[:3].max())


def test_rule_of_thumb_formula() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 2.0, (1000, 7))
    h = rule_of_thumb(x, "quat", 1, dim_total=7, min_bandwidth=1e-9)
    np.testing.assert_allclose(h, x.std(axis=0) * (4 / (9 * 1000)) ** (1 / 11))


def test_errors() -> None:
    X, Y = _data("quat", 20, 1, 0)
    with pytest.raises(ValidationError, match="H: must be positive"):
        FactorDensity(param="quat", n_x=1, H=0.0).fit(X, Y)
    with pytest.raises(ValidationError, match="H: must be positive"):
        check_H(-1.0)
    with pytest.raises(ValidationError, match="unknown parameterisation"):
        FactorDensity(param="rodrigues", n_x=1).fit(X, Y)
    with pytest.raises(ValidationError, match="expected X"):
        FactorDensity(param="quat", n_x=2).fit(X, Y)
    with pytest.raises(ValidationError, match="NaN"):
        Xn = X.copy()
        Xn[0, 0] = np.nan
        FactorDensity(param="quat", n_x=1).fit(Xn, Y)
    with pytest.raises(ValidationError, match="m_max"):
        FactorDensity(param="quat", n_x=1, m_max=0).fit(X, Y)
    with pytest.raises(ValidationError, match="index"):
        FactorDensity(param="quat", n_x=1, index="ball").fit(X, Y)
    with pytest.raises(NotFittedError, match="before fit"):
        FactorDensity(param="quat", n_x=1).neighbours(X)


def test_scan_constants_follow_a_refit() -> None:
    """The scan keeps per-sample constants between queries; fitting other samples replaces them."""
    X, Y = _data("quat", 200, 1, 11)
    f = FactorDensity(param="quat", n_x=1, index="scan", m_max=5).fit(X, Y)
    f.neighbours(X[:2])
    X2 = X.copy()
    X2[:, :3] += 1.0
    f.fit(X2, Y)
    idx, logw = f.neighbours(X2[:3])
    np.testing.assert_array_equal(idx[np.arange(3), np.argmax(logw, axis=1)], [0, 1, 2])
    np.testing.assert_allclose(logw.max(axis=1), 0.0, atol=1e-9)


@pytest.mark.parametrize("eps", [0.5, 2.0])
def test_approximate_neighbours_within_the_bound(eps: float) -> None:
    """``eps`` > 0 (``neighbour_eps``): the i-th neighbour returned is at most ``1 + eps`` times as
    far as the true i-th (brute force), never nearer, and its weight is its true distance's."""
    rng = np.random.default_rng(12)
    n = 800
    pos = rng.normal(0, 0.05, (n, 3))
    X = _vectors(Rotation.from_euler("z", rng.uniform(-1.0, 1.0, (n, 1))), pos, "quat")  # |w| > 0.87
    Y = _vectors(Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))), rng.normal(0, 0.01, (n, 3)), "quat")
    f = FactorDensity(param="quat", n_x=1, H=0.5, m_max=20, max_distance=50.0).fit(X, Y)
    Q = _vectors(Rotation.from_euler("z", rng.uniform(-1.0, 1.0, (8, 1))), rng.normal(0, 0.05, (8, 3)), "quat")
    idx, logw = f.neighbours(Q, eps=eps)
    i0, w0 = f.neighbours(Q)
    i1, w1 = f.neighbours(Q, eps=0.0)
    np.testing.assert_array_equal(i1, i0)
    np.testing.assert_array_equal(w1, w0)
    bw = f.x_space_.bandwidth
    worst = 0.0
    for k in range(Q.shape[0]):
        d = np.array([_brute_distance(Q[k], X[j], bw, "quat") for j in range(n)])
        best = np.sqrt(np.sort(d)[:20])
        got = np.sqrt(np.sort(-2.0 * logw[k]))
        assert np.all(got >= best - 1e-9)
        assert np.all(got <= (1.0 + eps) * best + 1e-9)
        np.testing.assert_allclose(-2.0 * logw[k], d[idx[k]], rtol=1e-9, atol=1e-9)
        worst = max(worst, float(np.max(got / best)))
    assert worst > 1.0 + 1e-6  # the search did approximate somewhere (else the test checks nothing)


def test_squared_distance_sums_as_the_tree_does() -> None:
    """The memory's distances are the k-d tree's to the last bit (its summation order), for any
    number of columns; a column-by-column sum is not (the test can tell them apart)."""
    from scipy.spatial import cKDTree

    from pushpredict_core.compiled import _squared_distance

    rng = np.random.default_rng(3)
    for dims in (3, 7, 14, 21):
        X = rng.normal(size=(3000, dims)) * rng.uniform(0.1, 10.0, dims)
        Q = rng.normal(size=(40, dims)) * 2.0
        dist, idx = cKDTree(X).query(Q, k=30)
        ours = np.array([[np.sqrt(_squared_distance(Q[i], X[j])) for j in row] for i, row in enumerate(idx)])
        np.testing.assert_array_equal(ours, dist)
        if dims >= 8:
            plain = np.sqrt(np.sum((Q[:, None, :] - X[idx]) ** 2, axis=-1))
            assert np.any(plain != dist)


def _walk(f: FactorDensity, start: np.ndarray, steps: int, scale: float, rng: np.random.Generator) -> list[np.ndarray]:
    """Queries that drift as a rollout's do: small steps, quaternion blocks kept unit and w >= 0."""
    out, q = [], start.copy()
    for t in range(steps):
        # every fifth step a jump, which the remembered rows may no longer cover
        q = q + rng.normal(0.0, scale * (10.0 if t % 5 == 4 else 1.0), q.shape) * f.x_space_.bandwidth
        for sl in f.x_space_.quat_blocks():
            q[:, sl] /= np.linalg.norm(q[:, sl], axis=1, keepdims=True)
            q[:, sl] *= np.where(q[:, sl.stop - 1:sl.stop] < 0, -1.0, 1.0)
        out.append(q.copy())
    return out


def _asked_with_and_without_memory(
    f: FactorDensity, queries: list[np.ndarray]
) -> tuple[Any, list[tuple[np.ndarray, np.ndarray]]]:
    """Each query asked with one NeighbourMemory and without: the same answers, bit for bit.
    Returns the memory and the answers ``(idx, logw)``."""
    from pushpredict_core.kde import remembered_neighbours

    answers = []
    with remembered_neighbours() as mem:
        for q in queries:
            got_i, got_w = f.neighbours(q, fast=True, memory=mem)
            ref_i, ref_w = f.neighbours(q, fast=True)
            np.testing.assert_array_equal(got_i, ref_i)
            np.testing.assert_array_equal(got_w, ref_w)
            answers.append((got_i, got_w))
    return mem, answers


@pytest.mark.parametrize("case", ["copies", "ties", "projected"])
def test_remembered_neighbours_are_the_trees(case: str) -> None:
    """Over a drifting sequence of queries, the searches answered from a NeighbourMemory give the
    same samples and the same log weights, bit for bit, as the tree without memory and as brute
    force; most are answered from memory.  ``copies``: quaternions far from w = 1 (sign copies in
    the tree and query variants); ``ties``: every sample entered twice (equal distances);
    ``projected``: rows in a 20-dimensional subspace, searched with the projected tree."""
    from pushpredict_core.kde import MEMORY_MIN_DIMS, MEMORY_TRIAL_STEPS

    rng = np.random.default_rng(5)
    n = 1500
    yaw = rng.uniform(-2.5, 2.5, n) if case == "copies" else rng.uniform(-0.6, 0.6, n)
    tilt = rng.normal(0, 0.05, (n, 2))
    first = Rotation.from_rotvec(np.column_stack([tilt, np.zeros(n)])) * Rotation.from_euler("z", yaw[:, None])
    X = np.hstack([_vectors(first, rng.normal(0, 0.05, (n, 3)), "quat"),
                   _vectors(Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3))), rng.normal(0, 0.02, (n, 3)), "quat")])
    Y = _vectors(Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))), rng.normal(0, 0.01, (n, 3)), "quat")
    if case == "ties":
        X, Y = np.vstack([X, X]), np.vstack([Y, Y])
    n_x = 2
    if case == "projected":  # a third block whose height is constant: rows span 20 of 21 dimensions
        third = _vectors(Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3))), rng.normal(0, 0.02, (n, 3)), "quat")
        third[:, 2] = 0.01
        X, n_x = np.hstack([X, third]), 3
    f = FactorDensity(param="quat", n_x=n_x, H=0.6, m_max=20, max_distance=50.0).fit(X, Y)
    proj = f._projection()
    if case == "projected":
        assert proj is not None and proj[1].shape[1] == 20 >= MEMORY_MIN_DIMS
    else:
        assert proj is None
    if case == "copies":
        assert f.tree_.n > X.shape[0]
    queries = _walk(f, X[:6].copy(), 40, 0.02, rng)
    bw = f.x_space_.bandwidth
    mem, answers = _asked_with_and_without_memory(f, queries)
    for q, (_got_i, got_w) in zip(queries[::10], answers[::10], strict=True):
        for k in range(q.shape[0]):
            d = np.array([_brute_distance(q[k], X[j], bw, "quat") for j in range(X.shape[0])])
            np.testing.assert_allclose(np.sort(-2.0 * got_w[k]), np.sort(d)[:20], rtol=1e-9, atol=1e-9)
    if case in ("copies", "projected"):
        assert mem.reused + mem.asked == 6 * 40
        assert mem.reused > 2 * mem.asked  # the memory answered most of them
    else:  # ties are left to the tree, and after its trial steps the memory stands aside
        assert (mem.reused, mem.asked) == (0, 6 * MEMORY_TRIAL_STEPS)


@pytest.mark.parametrize("param", PARAMS)
@pytest.mark.parametrize("ties", [False, True])
def test_remembered_scans_are_the_scans(param: str, ties: bool) -> None:
    """Scanned factors (as the rolling cylinder's global factor): over a drifting sequence of queries,
    the answers from a NeighbourMemory are the scan's without memory, bit for bit, and brute force's;
    most come from memory.  ``ties``: every sample entered twice (equal distances), which the scan
    orders by sample index, so the memory answers them too."""

    rng = np.random.default_rng(9)
    X, Y = _data(param, 1200, 2, 3)
    if ties:
        X, Y = np.vstack([X, X]), np.vstack([Y, Y])
    f = FactorDensity(param=param, n_x=2, H=0.6, m_max=20, index="scan", max_distance=50.0).fit(X, Y)
    assert f.search_ == "scan"
    queries = _walk(f, X[:6].copy(), 40, 0.02, rng)
    bw = f.x_space_.bandwidth
    mem, answers = _asked_with_and_without_memory(f, queries)
    for q, (got_i, got_w) in zip(queries[::10], answers[::10], strict=True):
        for k in range(q.shape[0]):
            d = np.array([_brute_distance(q[k], X[j], bw, param) for j in range(X.shape[0])])
            best = np.lexsort((np.arange(d.shape[0]), np.round(d, 9)))[:20]
            np.testing.assert_allclose(-2.0 * got_w[k], d[best], rtol=1e-9, atol=1e-9)
            # ordered by distance, then sample index (duplicates: the first copy first)
            assert np.all(np.diff(-2.0 * got_w[k]) >= 0)
            if ties:
                np.testing.assert_array_equal(np.sort(got_i[k] % 1200), np.sort(best % 1200))
            else:
                np.testing.assert_array_equal(got_i[k], best)
    assert mem.reused + mem.asked == 6 * 40
    assert mem.reused > 2 * mem.asked  # the memory answered most of them


def test_exact_distance_is_the_kernel_distance_and_the_compiled_one() -> None:
    """KernelSpace.exact_distance (column by column) and compiled.scan_sorted against brute force."""
    from pushpredict_core.compiled import scan_sorted

    for param in PARAMS:
        X, Y = _data(param, 300, 3, 12)
        f = FactorDensity(param=param, n_x=3, H=0.7, m_max=10, index="scan").fit(X, Y)
        Q, _ = _data(param, 4, 3, 13)
        sp = f.x_space_
        d = sp.exact_distance(Q[:, None, :], X[None, :, :])
        ref = np.array([[_brute_distance(q, x, sp.bandwidth, param) for x in X] for q in Q])
        np.testing.assert_allclose(d, ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(d, sp.distance(Q[:, None, :], X[None, :, :]), rtol=1e-12, atol=1e-12)
        rows = np.tile(np.arange(300)[::-1], (4, 1))
        kinds = sp.kinds
        plain = np.array([c for c, k in enumerate(kinds) if k != "quat"])
        got_r, got_d = scan_sorted(Q, rows, X[rows], sp.scale, plain, np.array([kinds[c] == "angle" for c in plain]),
                                   np.array([sl.start for sl in sp.quat_blocks()], dtype=np.int64))
        for k in range(4):
            np.testing.assert_array_equal(got_r[k], np.argsort(ref[k], kind="stable"))
            np.testing.assert_allclose(got_d[k], np.sort(ref[k]), rtol=1e-12, atol=1e-12)


def test_scan_ties_across_the_cut_measure_only_the_tied_samples(monkeypatch: pytest.MonkeyPatch) -> None:
    """Clean data: hundreds of samples at exactly the same input (an object at rest).  The scan's
    m-th nearest then ties with samples beyond its ranked rows; the answer is still brute force's
    (the equal samples by index), and only samples near the m-th's distance get exact distances
    (a scan of every sample per query made the experiments' clean runs many times slower)."""
    X, Y = _data("quat", 3000, 2, 21)
    X[1000:1800] = X[1000]
    f = FactorDensity(param="quat", n_x=2, H=0.6, m_max=20, index="scan", max_distance=50.0).fit(X, Y)
    measured: list[int] = []
    real = f._scan_sorted

    def counting(x: np.ndarray, rows: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        measured.append(rows.shape[1])
        return real(x, rows, points)

    monkeypatch.setattr(f, "_scan_sorted", counting)
    q = np.vstack([X[1000], X[1000] + 1e-4 * f.x_space_.bandwidth, X[5]])
    idx, logw = f.neighbours(q)
    bw = f.x_space_.bandwidth
    for k in range(q.shape[0]):
        d = np.array([_brute_distance(q[k], X[j], bw, "quat") for j in range(X.shape[0])])
        best = np.lexsort((np.arange(d.shape[0]), np.round(d, 9)))[:20]
        np.testing.assert_array_equal(idx[k], best)
        np.testing.assert_allclose(-2.0 * logw[k], d[best], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(idx[0], np.arange(1000, 1020))
    assert len(measured) == 3  # the ranked rows, then the two queries at the tied samples again ...
    assert measured[0] == 20 + 16 and all(800 <= n < 1000 for n in measured[1:])  # ... not all 3000
