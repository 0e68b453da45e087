"""The compiled optimiser (pushpredict_core.compiled) against the numpy code it replaces."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sliding_block import sliding_episodes

from pushpredict_core import compiled as cc
from pushpredict_core.contact import candidate_depths, outline_points
from pushpredict_core.features import Pose
from pushpredict_core.kde import normalise_quats
from pushpredict_core.predictors import make_predictor
from pushpredict_core.predictors.kdef import _shape_parts
from pushpredict_core.shapes import Box, Cylinder, Shape

KW = {"param": "quat", "bandwidths": "rule-of-thumb", "m_max": 30, "population": 12, "generations": 8}


@pytest.fixture(scope="module")
def data():
    return sliding_episodes(30, 21, 25), sliding_episodes(4, 22, 25)


def _arrays(eps):
    return (np.stack([e.finger_pos for e in eps]), np.stack([e.finger_quat for e in eps]),
            np.stack([e.object_pos[0] for e in eps]), np.stack([e.object_quat[0] for e in eps]))


def _unit(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q = rng.normal(size=(*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@pytest.mark.parametrize("shape", [Box(size=(0.1, 0.08, 0.15)), Cylinder(radius=0.04, length=0.15)])
def test_contact_term_matches_contact_module(shape: Shape) -> None:
    """The compiled finger and table depths are contact.candidate_depths' (brute-force reference)."""
    rng = np.random.default_rng(0)
    k, p = 5, 40
    obj = Pose(rng.normal(0.0, 0.03, (k, 3)) + np.array([0, 0, 0.07]), _unit(rng, (k,)))
    finger = obj.p + rng.normal(0.0, 0.05, (k, 3))
    cand = np.concatenate([rng.normal(0.0, 0.02, (k, p, 3)), _unit(rng, (k, p)) * [0.2, 0.2, 0.2, 1.0]], axis=2)
    cand = normalise_quats(cand, "quat")
    outline = outline_points(shape)
    fd, td = candidate_depths(shape, outline, obj, finger, Pose(cand[..., :3], cand[..., 3:]), 0.01)
    assert np.any(fd > 0) and np.any(td > 0) and np.any((fd == 0) & (td == 0))
    ref = -0.5 * ((fd + td) / 1e-3) ** 2
    parts = _shape_parts(shape)
    assert parts is not None
    z = np.zeros((0, k, 3, 1))
    got = cc.evaluate(cand, np.arange(k), z, np.zeros((0, k, 4, 1)), np.zeros((0, k, 1)), np.zeros((0, 7)),
                      np.zeros((0, k, 7)), np.zeros(0, dtype=np.bool_), np.ones((k, 0), dtype=np.bool_), True,
                      np.concatenate([obj.p, obj.q], axis=1), finger, outline, *parts, 0.01, 1e-3)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


def test_objective_matches_numpy_objective(data) -> None:
    """Log product of the factors plus contact term, compiled = kdef's numpy objective (to rounding)."""
    train, test = data
    m = make_predictor("KDEF-GA", **KW).fit(train)
    fp, fq, op, oq = _arrays(test)
    t = 5
    finger, finger_next = Pose(fp[:, t], fq[:, t]), Pose(fp[:, t + 1], fq[:, t + 1])
    obj = Pose(op, oq)
    q, active, _conf = m._prepare(finger, finger_next, obj)
    assert np.all(active)
    rng = np.random.default_rng(1)
    cand = normalise_quats(m._proposals(q, active, 16, rng), "quat")
    prepared = [(f, g, idx, f.prepare(idx, lw)) for f, g, idx, lw in q]
    rows = np.array([2, 0, 3])
    ref = m._log_product(cand[rows], rows, prepared, active) + m._contact_log(
        cand[rows], Pose(obj.p[rows], obj.q[rows]), finger_next.p[rows])
    parts = _shape_parts(m.shape_)
    assert parts is not None
    frames = np.stack([np.zeros((len(test), 7)) if g is None else np.concatenate([g.p, g.q], axis=1)
                       for _f, g, _i, _p in prepared])
    got = cc.evaluate(cand[rows], rows, np.stack([p["yt_pos"] for *_, p in prepared]),
                      np.stack([p["yt_quat"] for *_, p in prepared]), np.stack([p["c"] for *_, p in prepared]),
                      np.stack([f.y_space_.scale for f, *_ in prepared]), frames,
                      np.array([g is not None for _f, g, _i, _p in prepared]), active, True,
                      np.concatenate([obj.p, obj.q], axis=1), finger_next.p, m._outline(), *parts,
                      m.finger_radius, m.contact_tolerance)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("name", ["KDEF-GA", "KDEF-G", "KDE-GA"])
def test_compiled_rollouts_equal_numpy_rollouts(name: str, data) -> None:
    """Same settings, same seed: the compiled engine predicts what the numpy reference predicts."""
    train, test = data
    m = make_predictor(name, **KW).fit(train)
    fp, fq, op, oq = _arrays(test)
    out = {}
    for engine in ("numpy", "compiled"):
        m.engine = engine
        out[engine] = m.rollout(fp, fq, op, oq, rng=3)
    for a, b in zip(out["numpy"], out["compiled"], strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)


def test_exp_sum_matches_math_exp() -> None:
    """The vectorised exponentials: within 1 ulp per term of math.exp; -inf and below -700 give 0."""
    rng = np.random.default_rng(4)
    s = np.concatenate([-rng.random(997) * 60.0, [0.0, -np.inf, -701.0]])
    mx = float(s.max())
    ref = math.fsum(math.exp(v - mx) for v in s[:-2])
    buf = (np.empty(s.size), np.empty(s.size), np.empty(s.size, dtype=np.int64))
    assert abs(cc.exp_sum(s, mx, *buf) - ref) <= 1e-15 * ref
    for v in (-1e-300, -0.5, -0.3465, -0.3466, -1.0, -37.0, -699.0):
        one = np.array([v])
        assert abs(cc.exp_sum(one, 0.0, *[b[:1] for b in buf]) - math.exp(v)) <= 2.3e-16 * math.exp(v)


@pytest.mark.parametrize("name", ["KDEF-GA", "KDE-GA"])
def test_compiled_proposals_match_numpy_proposals(name: str, data) -> None:
    """The fast engine's proposals (compiled.sample_motions: FactorDensity.sample + unconjugate) are
    the numpy engine's from the same random numbers, a factor without samples included."""
    train, test = data
    m = make_predictor(name, **KW).fit(train)
    fp, fq, op, oq = _arrays(test)
    t = 4
    q, active, _conf = m._prepare(Pose(fp[:, t], fq[:, t]), Pose(fp[:, t + 1], fq[:, t + 1]), Pose(op, oq))
    f, g, idx, lw = q[-1]
    lw = lw.copy()
    lw[1] = -np.inf  # no relevant sample: the first slot's output
    q[-1] = (f, g, idx, lw)
    active[1, -1] = name == "KDE-GA"
    out = {}
    for engine in ("numpy", "fast"):
        m.engine = engine
        out[engine] = m._proposals(q, active, 16, np.random.default_rng(5))
    np.testing.assert_allclose(out["fast"], out["numpy"], rtol=0, atol=1e-12)


def test_de_run_draws_what_the_python_loop_draws(data) -> None:
    """compiled.de_run (numba's Generator inside) = the generation loop in Python: the same best
    candidates, and the caller's generator left in the same state."""
    train, test = data
    m = make_predictor("KDEF-GA", **KW).fit(train)
    fp, fq, op, oq = _arrays(test)
    t = 6
    finger, finger_next, obj = Pose(fp[:, t], fq[:, t]), Pose(fp[:, t + 1], fq[:, t + 1]), Pose(op, oq)
    q, active, _conf = m._prepare(finger, finger_next, obj)
    init = m._proposals(q, active, m.population, np.random.default_rng(2))
    prepared = [(f, g, idx, f.prepare(idx, lw)) for f, g, idx, lw in q]
    out, after = {}, {}
    for engine in ("compiled", "fast"):
        m.engine = engine
        rng = np.random.default_rng(9)
        out[engine] = m._maximise_compiled(init, prepared, active, obj, finger_next.p, rng)
        after[engine] = rng.random(3)
    np.testing.assert_allclose(out["fast"], out["compiled"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(after["fast"], after["compiled"])


@pytest.mark.parametrize("m", [3, 6, 9])
def test_merge_variants_matches_kde_merge(m: int) -> None:
    """The compiled merge of query variants = kde._merge, ties (equal distances) and missing rows included."""
    from pushpredict_core.kde import _merge

    rng = np.random.default_rng(m)
    k, kq = 5, 6
    qowner = np.array([0, 1, 2, 3, 4, 1, 3, 3])
    owner = np.array([0, 1, 2, 3, 4, 5, 6, 7, 0, 2, 5, 7])  # rows 8-11 are sign copies
    dist = np.sort(rng.integers(1, 4, (8, kq)).astype(float), axis=1)
    dist[0, -2:] = np.inf
    sidx = rng.integers(0, 12, (8, kq))
    sidx[0, -2:] = 12  # not found
    ref = _merge(k, qowner, dist, sidx, owner, m)
    got = cc.merge_variants(k, qowner, dist, sidx, owner, m, 8)
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])


@pytest.mark.parametrize("name", ["KDEF-GA", "KDEF-G", "KDE-GA"])
def test_fast_rollouts_equal_numpy_rollouts(name: str, data) -> None:
    """Same settings, same seed: the fast engine (projected tree, vectorised exp) predicts what the
    numpy reference predicts."""
    train, test = data
    m = make_predictor(name, **KW).fit(train)
    fp, fq, op, oq = _arrays(test)
    out = {}
    for engine in ("numpy", "fast"):
        m.engine = engine
        out[engine] = m.rollout(fp, fq, op, oq, rng=3)
    assert m.factors_[0].ptree_ is not None  # the first factor's planar rows were projected
    for a, b in zip(out["numpy"], out["fast"], strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)
    m.engine = "compiled"
    plain = m.rollout(fp, fq, op, oq, rng=3)
    # the projected tree's distances are summed as the plain tree sums them: fast and compiled
    # weigh the same samples with the same bits, so their predictions agree exactly
    for a, b in zip(plain, out["fast"], strict=True):
        np.testing.assert_array_equal(b, a)


def test_engine_setting_is_checked(data) -> None:
    train, _test = data
    from pushpredict_core.errors import ValidationError

    with pytest.raises(ValidationError, match="engine 'gpu' not one of"):
        make_predictor("KDEF-GA", engine="gpu", **KW).fit(train[:2])


@pytest.mark.parametrize(("bad", "why"), [
    (-0.1, r"neighbour_eps must be in \[0, 10\], got -0.1"),
    (11.0, r"neighbour_eps must be in \[0, 10\], got 11.0"),
    (True, r"neighbour_eps must be in \[0, 10\], got True"),
    ("1", r"neighbour_eps must be in \[0, 10\], got '1'"),
    (float("nan"), r"setting neighbour_eps = nan is not a finite number"),
])
def test_neighbour_eps_setting_is_checked(data, bad, why) -> None:
    train, _test = data
    from pushpredict_core.errors import ValidationError

    with pytest.raises(ValidationError, match=r"KDEF-GA: " + why):
        make_predictor("KDEF-GA", neighbour_eps=bad, **KW).fit(train[:2])


def test_neighbour_eps_zero_is_the_exact_search_and_survives_a_model_file(data, tmp_path) -> None:
    """``neighbour_eps`` 0 (the default) predicts what the exact search predicts; a value set before
    saving is the loaded model's; an approximate search still predicts close to the exact one."""
    from pushpredict_core.modelfile import load_model, save_model

    train, test = data
    m = make_predictor("KDEF-GA", **KW).fit(train)
    fp, fq, op, oq = _arrays(test)
    exact = m.rollout(fp, fq, op, oq, rng=3)
    m.neighbour_eps = 1.0
    save_model(tmp_path / "m.npz", m)
    loaded, _meta = load_model(tmp_path / "m.npz")
    assert loaded.neighbour_eps == 1.0
    approx = loaded.rollout(fp, fq, op, oq, rng=3)
    assert float(np.max(np.abs(approx[0] - exact[0]))) < 0.02  # m, over 25 steps
    loaded.neighbour_eps = 0.0
    for a, b in zip(exact, loaded.rollout(fp, fq, op, oq, rng=3), strict=True):
        np.testing.assert_array_equal(a, b)


def _memories(monkeypatch) -> list:
    """The NeighbourMemory of every rollout the kernel predictors make from now on (a list that fills)."""
    from contextlib import contextmanager

    import pushpredict_core.predictors.kdef as kdef_module
    from pushpredict_core import kde

    seen: list[kde.NeighbourMemory] = []

    @contextmanager
    def spy():
        with kde.remembered_neighbours() as mem:
            seen.append(mem)
            yield mem

    monkeypatch.setattr(kdef_module, "remembered_neighbours", spy)
    return seen


def test_rollouts_with_remembered_neighbours_equal_the_reference(data, monkeypatch) -> None:
    """Pushes observed with tracker-like noise (rows span every input dimension, so the global
    factor uses the plain k-d tree, where the fast engine's rollouts remember neighbour searches
    across steps): the same predictions, bit for bit, as the numpy reference, with some of the
    global factor's queries answered from memory."""
    from dataclasses import replace

    rng = np.random.default_rng(4)
    train, test = data

    def unit(q):
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    def noisy(e):
        return replace(e, object_pos=e.object_pos + rng.normal(0.0, 0.0005, e.object_pos.shape),
                       object_quat=unit(e.object_quat + rng.normal(0.0, 0.002, e.object_quat.shape)),
                       finger_pos=e.finger_pos + rng.normal(0.0, 0.0005, e.finger_pos.shape),
                       finger_quat=unit(e.finger_quat + rng.normal(0.0, 0.002, e.finger_quat.shape)))

    m = make_predictor("KDEF-GA", **KW).fit([noisy(e) for e in train])
    fp, fq, op, oq = _arrays(test)
    seen = _memories(monkeypatch)
    m.engine = "fast"
    with_memory = m.rollout(fp, fq, op, oq, rng=3)
    assert m.factors_[0]._projection() is None
    assert len(seen) == 1 and seen[0].reused > 0  # some queries were answered from memory
    m.neighbour_eps = 0.0
    m.engine = "numpy"
    reference = m.rollout(fp, fq, op, oq, rng=3)
    for a, b in zip(reference, with_memory, strict=True):
        np.testing.assert_array_equal(b, a)


def test_scanned_rollouts_with_remembered_neighbours_equal_the_reference(data, monkeypatch) -> None:
    """Factors searched by the exact scan (index="scan", as the lying cylinder's global factor): the
    fast engine's rollouts, whose scans are remembered across steps, predict what the numpy
    reference predicts, bit for bit, with most of the scans' queries answered from memory."""
    train, test = data
    m = make_predictor("KDEF-GA", **KW, index="scan").fit(train)
    assert all(f.search_ == "scan" for f in m.factors_)
    fp, fq, op, oq = _arrays(test)
    seen = _memories(monkeypatch)
    m.engine = "fast"
    with_memory = m.rollout(fp, fq, op, oq, rng=3)
    assert len(seen) == 1 and seen[0].reused > seen[0].asked
    m.engine = "numpy"
    reference = m.rollout(fp, fq, op, oq, rng=3)
    for a, b in zip(reference, with_memory, strict=True):
        np.testing.assert_array_equal(b, a)
