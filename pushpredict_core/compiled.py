"""Compiled inner loop of the kernel predictors' optimiser (numba).

One call of :func:`de_generation` does what one generation of
:func:`pushpredict_core.de.maximise` does with the KDEF objective of
:meth:`~pushpredict_core.predictors.kdef._KernelPredictor.predict_motion`
(log product of the factors' kernel sums, eq. 27, plus the contact term of
:mod:`pushpredict_core.contact`): mutation, crossover, re-normalisation of the
quaternion, evaluation and selection, for every live problem, without a numpy
temporary per operation.  The random numbers are drawn by the caller with the
same calls, in the same order, as :func:`~pushpredict_core.de.maximise`, so
the optimiser walks the same path; only the last bits of the objective differ
(sums are accumulated in another order than numpy's and BLAS's), which can flip
a comparison of two nearly equal candidates now and then.  The test
``tests/pushpredict_core/test_compiled.py`` checks every kernel against the numpy
code it replaces, and ``bench/bench_kdef.py`` measures E_av^norm of both.

Frames and shapes: candidates ``c`` are body-frame object motions
``m = T^{B_t,B_t+1}`` as ``[p, q]`` vectors (``(K, P, 7)``); factor frames ``G``
are ``[p, q]`` rows ``(F, K, 7)``; ``obj`` the current object poses ``B_t``
``(K, 7)`` and ``finger`` the next finger centres ``A_t+1`` ``(K, 3)``, table frame.
Shape parts: ``kind`` 0 = box (``dims`` = half extents), 1 = cylinder along the
local ``x`` axis (``dims`` = radius, half length, 0), each with rotation ``R``
``(3, 3)`` and centre ``(3,)`` in the object frame.

Written by hand: the objective is this project's own, so no library provides it.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")
#: exp_sum only: lets LLVM fuse its polynomial's multiply-adds (1.45x faster; as accurate)
_jit_fma = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
#: de_run only: keeps the GIL, since numba's Generator does not take the generator's lock as numpy's does
_jit_gil = numba.njit(cache=True, error_model="numpy")

# exp_sum: Cody-Waite reduction x = k ln 2 + r (|r| <= ln 2 / 2), exp(r) by its Taylor polynomial
# of degree 13 (truncation below 4e-18 relative), 2^k from the exponent bits
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_SHIFTER = 6755399441055744.0  # 1.5 * 2^52: adding it rounds to an integer in the low mantissa bits
_SHIFTER_BITS = 0x4338000000000000
_C = tuple(1.0 / math.factorial(i) for i in range(14))
_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9, _C10, _C11, _C12, _C13 = _C
#: exponents below this give 0 in exp_sum (exp(-700) = 1e-304 of a sum that is at least 1)
_EXP_FLOOR = -700.0


@_jit
def _qmul(a: FloatArray, b: FloatArray, out: FloatArray) -> None:
    ax, ay, az, aw = a[0], a[1], a[2], a[3]
    bx, by, bz, bw = b[0], b[1], b[2], b[3]
    out[0] = aw * bx + ax * bw + ay * bz - az * by
    out[1] = aw * by - ax * bz + ay * bw + az * bx
    out[2] = aw * bz + ax * by - ay * bx + az * bw
    out[3] = aw * bw - ax * bx - ay * by - az * bz


@_jit
def _qrot(q: FloatArray, v: FloatArray, out: FloatArray) -> None:
    ux, uy, uz, w = q[0], q[1], q[2], q[3]
    vx, vy, vz = v[0], v[1], v[2]
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    out[0] = vx + 2.0 * (w * cx + (uy * cz - uz * cy))
    out[1] = vy + 2.0 * (w * cy + (uz * cx - ux * cz))
    out[2] = vz + 2.0 * (w * cz + (ux * cy - uy * cx))


@_jit
def _conjugate(m: FloatArray, g: FloatArray, out: FloatArray, tmp: FloatArray) -> None:
    """``G^-1 M G`` of poses ``[p, q]`` (7,) as a vector with ``w >= 0`` (features.conjugate + to_vectors)."""
    # M G
    _qrot(m[3:7], g[0:3], tmp[0:3])
    mg_p0, mg_p1, mg_p2 = m[0] + tmp[0], m[1] + tmp[1], m[2] + tmp[2]
    _qmul(m[3:7], g[3:7], tmp[3:7])
    gi_q = np.empty(4)
    gi_q[0], gi_q[1], gi_q[2], gi_q[3] = -g[3], -g[4], -g[5], g[6]
    # G^-1 = (-R^T p, q*)
    _qrot(gi_q, g[0:3], tmp[7:10])
    v = np.empty(3)
    v[0], v[1], v[2] = mg_p0, mg_p1, mg_p2
    _qrot(gi_q, v, out[0:3])
    out[0] = -tmp[7] + out[0]
    out[1] = -tmp[8] + out[1]
    out[2] = -tmp[9] + out[2]
    _qmul(gi_q, tmp[3:7], out[3:7])
    if out[6] < 0.0:
        for i in range(3, 7):
            out[i] = -out[i]


@_jit
def _signed_distance(c: FloatArray, kinds: IntArray, rots: FloatArray, centres: FloatArray,
                     dims: FloatArray) -> float:
    """Signed distance of point ``c`` (object frame) to the union of the parts (shapes.Shape.closest_points)."""
    best = np.inf
    for k in range(kinds.shape[0]):
        d0, d1, d2 = c[0] - centres[k, 0], c[1] - centres[k, 1], c[2] - centres[k, 2]
        r = rots[k]
        l0 = d0 * r[0, 0] + d1 * r[1, 0] + d2 * r[2, 0]
        l1 = d0 * r[0, 1] + d1 * r[1, 1] + d2 * r[2, 1]
        l2 = d0 * r[0, 2] + d1 * r[1, 2] + d2 * r[2, 2]
        if kinds[k] == 0:
            h0, h1, h2 = dims[k, 0], dims[k, 1], dims[k, 2]
            e0 = l0 - min(max(l0, -h0), h0)
            e1 = l1 - min(max(l1, -h1), h1)
            e2 = l2 - min(max(l2, -h2), h2)
            out = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            if out > 0.0:
                sd = out
            else:
                sd = -min(h0 - abs(l0), min(h1 - abs(l1), h2 - abs(l2)))
        else:
            rad, hl = dims[k, 0], dims[k, 1]
            rho = math.sqrt(l1 * l1 + l2 * l2)
            if abs(l0) <= hl and rho <= rad:
                sd = -min(rad - rho, hl - abs(l0))
            else:
                xc = min(max(l0, -hl), hl)
                rc = min(rho, rad)
                if rho > 1e-15:
                    u1, u2 = l1 / rho, l2 / rho
                else:
                    u1, u2 = 0.0, 1.0
                e0, e1, e2 = l0 - xc, l1 - rc * u1, l2 - rc * u2
                sd = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if sd < best:
            best = sd
    return best


@_jit
def evaluate(
    cand: FloatArray,
    rows: IntArray,
    vpos: FloatArray,
    vquat: FloatArray,
    const: FloatArray,
    yscale: FloatArray,
    frames: FloatArray,
    has_frame: NDArray[np.bool_],
    active: NDArray[np.bool_],
    contact: bool,
    obj: FloatArray,
    finger: FloatArray,
    outline: FloatArray,
    kinds: IntArray,
    rots: FloatArray,
    centres: FloatArray,
    dims: FloatArray,
    radius: float,
    tol: float,
    fast_exp: bool = False,
) -> FloatArray:
    """The KDEF objective of candidates ``cand`` ``(n, P, 7)`` of problems ``rows`` ``(n,)`` -> ``(n, P)``.

    Factor constants (``F`` factors, ``K`` problems, ``m`` samples; FactorDensity.prepare):
    ``vpos`` ``(F, K, 3, m)``, ``vquat`` ``(F, K, 4, m)`` scaled sample outputs, ``const`` ``(F, K, m)``,
    ``yscale`` ``(F, 7)`` inverse output bandwidths; ``frames`` ``(F, K, 7)`` with ``has_frame`` ``(F,)``;
    ``active`` ``(K, F)``.  With ``contact`` the term ``-((d_finger + d_table) / tol)^2 / 2`` is added.
    With ``fast_exp`` the kernel sums take their exponentials from :func:`exp_sum` (vectorised, within
    one unit in the last place of ``math.exp``) instead of ``math.exp``.
    """
    n, p = cand.shape[0], cand.shape[1]
    n_f, m = vpos.shape[0], vpos.shape[3]
    out = np.zeros((n, p))
    y = np.empty(7)
    mv = np.empty(7)
    tmp = np.empty(10)
    s = np.empty(m)
    tb = np.empty(m)
    pb = np.empty(m)
    ib = np.empty(m, dtype=np.int64)
    c_in = np.empty(3)
    c_new = np.empty(3)
    rel = np.empty(3)
    qc = np.empty(4)
    nq = np.empty(4)
    pt = np.empty(3)
    for i in range(n):
        r = rows[i]
        if contact:
            # A_t+1 in B_t: qrot(q*, a) - qrot(q*, p)
            qc[0], qc[1], qc[2], qc[3] = -obj[r, 3], -obj[r, 4], -obj[r, 5], obj[r, 6]
            _qrot(qc, obj[r, 0:3], tmp[0:3])
            _qrot(qc, finger[r], c_in)
            for a in range(3):
                c_in[a] = c_in[a] + -tmp[a]
        for j in range(p):
            c = cand[i, j]
            nrm = math.sqrt(c[3] * c[3] + c[4] * c[4] + c[5] * c[5] + c[6] * c[6])
            nrm = max(nrm, 1e-300)
            for a in range(3):
                mv[a] = c[a]
            for a in range(3, 7):
                mv[a] = c[a] / nrm
            total = 0.0
            for f in range(n_f):
                if not active[r, f]:
                    continue
                if has_frame[f]:
                    _conjugate(mv, frames[f, r], y, tmp)
                else:
                    for a in range(7):
                        y[a] = c[a]
                sc = yscale[f]
                u0, u1, u2 = y[0] * sc[0], y[1] * sc[1], y[2] * sc[2]
                u3, u4, u5, u6 = y[3] * sc[3], y[4] * sc[4], y[5] * sc[5], y[6] * sc[6]
                uu = u0 * u0 + u1 * u1 + u2 * u2 + u3 * u3 + u4 * u4 + u5 * u5 + u6 * u6
                vp, vq, cs = vpos[f, r], vquat[f, r], const[f, r]
                mx = -np.inf
                if fast_exp:
                    # the same exponents in a loop LLVM vectorises, their maximum (exact in any order) apart
                    for k in range(m):
                        s[k] = (cs[k] + (u0 * vp[0, k] + u1 * vp[1, k] + u2 * vp[2, k])
                                + abs(u3 * vq[0, k] + u4 * vq[1, k] + u5 * vq[2, k] + u6 * vq[3, k]))
                    mx = _max(s)
                else:
                    for k in range(m):
                        v = (cs[k] + (u0 * vp[0, k] + u1 * vp[1, k] + u2 * vp[2, k])
                             + abs(u3 * vq[0, k] + u4 * vq[1, k] + u5 * vq[2, k] + u6 * vq[3, k]))
                        s[k] = v
                        if v > mx:
                            mx = v
                if mx == -np.inf:
                    total = -np.inf
                    continue
                if fast_exp:
                    acc = exp_sum(s, mx, tb, pb, ib)
                else:
                    acc = 0.0
                    for k in range(m):
                        acc += math.exp(s[k] - mx)
                total += mx + math.log(acc) - 0.5 * uu
            if contact:
                # finger depth: the sphere centre in B_t m is m^-1 c
                qc[0], qc[1], qc[2], qc[3] = -mv[3], -mv[4], -mv[5], mv[6]
                for a in range(3):
                    rel[a] = c_in[a] - mv[a]
                _qrot(qc, rel, c_new)
                d = _signed_distance(c_new, kinds, rots, centres, dims)
                fd = max(radius - d, 0.0)
                # table depth of the outline at B_t m
                _qmul(obj[r, 3:7], mv[3:7], nq)
                _qrot(obj[r, 3:7], mv[0:3], tmp[0:3])
                pz = obj[r, 2] + tmp[2]
                zmin = np.inf
                for o in range(outline.shape[0]):
                    _qrot(nq, outline[o], pt)
                    z = pz + pt[2]
                    if z < zmin:
                        zmin = z
                td = max(-zmin, 0.0)
                e = (fd + td) / tol
                total += -0.5 * (e * e)
            out[i, j] = total
    return out


@_jit
def _max(s: FloatArray) -> float:
    """Largest of ``s`` ``(m,)`` (``-inf`` if empty or all ``-inf``; no NaN expected), four running maxima."""
    m0 = m1 = m2 = m3 = -np.inf
    m = s.shape[0]
    k = 0
    while k + 4 <= m:
        m0 = max(m0, s[k])
        m1 = max(m1, s[k + 1])
        m2 = max(m2, s[k + 2])
        m3 = max(m3, s[k + 3])
        k += 4
    while k < m:
        m0 = max(m0, s[k])
        k += 1
    return max(max(m0, m1), max(m2, m3))


@_jit_fma
def exp_sum(s: FloatArray, mx: float, tb: FloatArray, pb: FloatArray, ib: IntArray) -> float:
    """``sum_k exp(s_k - mx)`` for ``s_k <= mx`` (``s`` ``(m,)``; ``tb``, ``pb``, ``ib`` ``(m,)`` scratch),
    summed in order of ``k``.  The exponentials are computed in three loops without branches or
    calls, which LLVM vectorises (and whose multiply-adds it may fuse): each is within one unit in
    the last place of ``math.exp`` (measured without fusing: largest relative difference 2.2e-16,
    90 % bitwise equal); 2.6x faster than ``math.exp`` on this machine, 3.8x with fused multiply-adds.
    Exponents below ``_EXP_FLOOR`` (and ``-inf``) give 0."""
    m = s.shape[0]
    for k in range(m):
        v = s[k] - mx
        ok = v >= _EXP_FLOOR
        v = max(v, _EXP_FLOOR)
        t = v * _LOG2E + _SHIFTER
        kf = t - _SHIFTER
        r = (v - kf * _LN2_HI) - kf * _LN2_LO
        p = _C13
        p = p * r + _C12
        p = p * r + _C11
        p = p * r + _C10
        p = p * r + _C9
        p = p * r + _C8
        p = p * r + _C7
        p = p * r + _C6
        p = p * r + _C5
        p = p * r + _C4
        p = p * r + _C3
        p = p * r + _C2
        p = p * r + _C1
        p = p * r + _C0
        tb[k] = t
        pb[k] = p if ok else 0.0
    tbits = tb.view(np.int64)
    for k in range(m):
        ib[k] = (tbits[k] - _SHIFTER_BITS + 1023) << 52  # the bits of 2^k
    scale = ib.view(np.float64)
    acc = 0.0
    for k in range(m):
        acc += pb[k] * scale[k]
    return acc


@_jit
def normalise(c: FloatArray) -> None:
    """Re-normalise and canonicalise (``w >= 0``) the quaternions of candidates ``(n, P, 7)`` in place."""
    for i in range(c.shape[0]):
        for j in range(c.shape[1]):
            q = c[i, j, 3:7]
            nrm = max(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-300)
            sign = -1.0 if q[3] / nrm < 0.0 else 1.0
            for a in range(4):
                q[a] = sign * (q[a] / nrm)


@_jit
def trials(pop: FloatArray, live: IntArray, r1: IntArray, r2: IntArray, r3: IntArray,
           cross_u: FloatArray, forced: IntArray, crossover: float, weight: float) -> FloatArray:
    """DE/rand/1/bin trial candidates of the live problems ``(n, P, D)`` (de.maximise's offsets), normalised."""
    n, p, dim = live.shape[0], pop.shape[1], pop.shape[2]
    out = np.empty((n, p, dim))
    for i in range(n):
        sub = pop[live[i]]
        for j in range(p):
            b2 = r2[i, j] + (1 if r2[i, j] >= r1[i, j] else 0)
            lo, hi = min(r1[i, j], b2), max(r1[i, j], b2)
            b3 = r3[i, j] + (1 if r3[i, j] >= lo else 0)
            b3 = b3 + (1 if b3 >= hi else 0)
            a, b, c = sub[(j + r1[i, j]) % p], sub[(j + b2) % p], sub[(j + b3) % p]
            for d in range(dim):
                if cross_u[i, j, d] < crossover or d == forced[i, j]:
                    out[i, j, d] = a[d] + weight * (b[d] - c[d])
                else:
                    out[i, j, d] = sub[j, d]
    normalise(out)
    return out


@_jit
def select(pop: FloatArray, val: FloatArray, best: FloatArray, stall: IntArray, live: IntArray,
           trial: FloatArray, tval: FloatArray, tol: float, patience: int) -> IntArray:
    """de.maximise's selection and early stop, in place on ``pop``, ``val``, ``best``, ``stall``;
    returns the problems still live."""
    n, p, dim = trial.shape[0], trial.shape[1], trial.shape[2]
    keep = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        r = live[i]
        nb = -np.inf
        for j in range(p):
            if tval[i, j] >= val[r, j]:
                for d in range(dim):
                    pop[r, j, d] = trial[i, j, d]
                val[r, j] = tval[i, j]
            if j == 0 or val[r, j] > nb:
                nb = val[r, j]
        old = best[r]
        fin = math.isfinite(nb)
        if fin and math.isfinite(old):
            gain = nb - old
        elif fin:
            gain = np.inf
        else:
            gain = 0.0
        best[r] = nb
        if patience > 0:
            stall[r] = stall[r] + 1 if gain <= tol else 0
            keep[i] = stall[r] < patience
        else:
            keep[i] = True
    return live[keep]


@_jit
def _squared_distance(a: FloatArray, b: FloatArray) -> float:
    """``|a - b|^2`` summed as ``scipy.spatial.cKDTree`` sums it: four partial sums over the columns
    in blocks of four, added left to right, then the remaining columns (the same bits as the
    distances the tree returns; tests/pushpredict_core/test_kde.py)."""
    n = a.shape[0]
    a0 = a1 = a2 = a3 = 0.0
    i = 0
    while i + 4 <= n:
        e0, e1, e2, e3 = a[i] - b[i], a[i + 1] - b[i + 1], a[i + 2] - b[i + 2], a[i + 3] - b[i + 3]
        a0 += e0 * e0
        a1 += e1 * e1
        a2 += e2 * e2
        a3 += e3 * e3
        i += 4
    acc = a0 + a1 + a2 + a3
    while i < n:
        e = a[i] - b[i]
        acc += e * e
        i += 1
    return acc


@_jit
def row_distances(coords: FloatArray, data: FloatArray, sidx: IntArray, d_max: float) -> FloatArray:
    """Distances ``(n, k)`` of query rows ``coords`` ``(n, D)`` to the rows ``data[sidx]`` (``sidx``
    ``(n, k)``; ``data.shape[0]`` = not found), ``inf`` where not found or at least ``sqrt(d_max)``
    (the squared differences summed as the k-d tree sums them, :func:`_squared_distance`: the same
    bits as the plain tree's distances, so the projected tree's answers weigh samples exactly as
    the plain tree's do)."""
    n, k = sidx.shape
    out = np.empty((n, k))
    for i in range(n):
        for j in range(k):
            r = sidx[i, j]
            if r >= data.shape[0]:
                out[i, j] = np.inf
                continue
            acc = _squared_distance(coords[i], data[r])
            out[i, j] = math.sqrt(acc) if acc < d_max else np.inf
    return out


@_jit
def _pair_distance(x: FloatArray, p: FloatArray, scale: FloatArray, plain: IntArray, angle: NDArray[np.bool_],
                   quat_starts: IntArray) -> float:
    """One pair's squared kernel distance, as :func:`scan_sorted` sums it."""
    two_pi = 2.0 * math.pi
    acc = 0.0
    for t in range(plain.shape[0]):
        c = plain[t]
        e = x[c] - p[c]
        if angle[t]:
            e = (e + math.pi) - two_pi * math.floor((e + math.pi) / two_pi) - math.pi
        e *= scale[c]
        acc += e * e
    for b in range(quat_starts.shape[0]):
        c0 = quat_starts[b]
        dm = 0.0
        dp = 0.0
        for c in range(c0, c0 + 4):
            em = (x[c] - p[c]) * scale[c]
            ep = (x[c] + p[c]) * scale[c]
            dm += em * em
            dp += ep * ep
        acc += min(dm, dp)
    return acc


@_jit
def scan_sorted(x: FloatArray, rows: IntArray, points: FloatArray, scale: FloatArray, plain: IntArray,
                angle: NDArray[np.bool_], quat_starts: IntArray) -> tuple[IntArray, FloatArray]:
    """The kernel distances of a scan's candidate rows, sorted: query ``i`` (``x`` ``(K, D)``) against
    the samples ``rows[i]`` ``(K, k)`` whose inputs are ``points[i]`` ``(K, k, D)``; returns the rows
    and their squared distances ``(K, k)`` ordered by distance and then sample index.

    The distance is :meth:`pushpredict_core.kde.KernelSpace.exact_distance`'s: the ``plain`` columns
    in order (differences scaled by ``scale``; circular where ``angle``), then per quaternion block
    (columns ``quat_starts[b]`` to ``+4``) the smaller of ``|a - b|^2`` and ``|a + b|^2``, each term
    added left to right, so a pair's value does not depend on which other rows are asked with it."""
    n, k = rows.shape
    out_rows = np.empty((n, k), dtype=np.int64)
    out_d = np.empty((n, k))
    d = np.empty(k)
    for i in range(n):
        for j in range(k):
            d[j] = _pair_distance(x[i], points[i, j], scale, plain, angle, quat_starts)
        by_row = np.argsort(rows[i])
        order = by_row[np.argsort(d[by_row], kind="mergesort")]
        for j in range(k):
            out_rows[i, j] = rows[i, order[j]]
            out_d[i, j] = d[order[j]]
    return out_rows, out_d


@_jit
def remembered_scan(x: FloatArray, rows: IntArray, points: FloatArray, old: FloatArray, moved: FloatArray, m: int,
                    scale: FloatArray, plain: IntArray, angle: NDArray[np.bool_], quat_starts: IntArray,
                    margin: float) -> tuple[IntArray, FloatArray]:
    """The ``m`` nearest of a scan's remembered rows, as :func:`scan_sorted`'s first ``m`` columns:
    rows ``rows[i]`` ``(K, k)`` (inputs ``points`` ``(K, k, D)``) in ascending order of their distance
    ``old`` ``(K, k)`` (not squared) to where they were scanned, ``moved`` ``(K,)`` from there to ``x[i]``.
    A row whose ``old - moved`` exceeds the current ``m``-th is at least that far from ``x[i]``
    (triangle inequality), and so is every row after it: the scan stops there.  Returns rows and
    squared distances ``(K, m)`` ordered by distance and then sample index."""
    n, k = rows.shape
    out_rows = np.empty((n, m), dtype=np.int64)
    out_d = np.empty((n, m))
    for i in range(n):
        cnt = 0
        for j in range(k):
            if cnt == m and old[i, j] - moved[i] * (1.0 + margin) > math.sqrt(out_d[i, m - 1]) * (1.0 + margin):
                break
            d = _pair_distance(x[i], points[i, j], scale, plain, angle, quat_starts)
            r = rows[i, j]
            if cnt == m and (d > out_d[i, m - 1] or (d == out_d[i, m - 1] and r > out_rows[i, m - 1])):
                continue
            # insert (d, r) into the sorted first cnt entries (the last falls off when full)
            pos = cnt if cnt < m else m - 1
            while pos > 0 and (out_d[i, pos - 1] > d or (out_d[i, pos - 1] == d and out_rows[i, pos - 1] > r)):
                if pos < m:
                    out_d[i, pos] = out_d[i, pos - 1]
                    out_rows[i, pos] = out_rows[i, pos - 1]
                pos -= 1
            out_d[i, pos] = d
            out_rows[i, pos] = r
            if cnt < m:
                cnt += 1
    return out_rows, out_d


@_jit
def _by_owner(qowner: IntArray, k: int) -> tuple[IntArray, IntArray]:
    """Variant rows grouped by query: ``order`` ``(nq,)`` and ``starts`` ``(k + 1,)`` (query ``i``'s rows
    are ``order[starts[i]:starts[i + 1]]``, in their original order)."""
    order = np.argsort(qowner, kind="mergesort")
    return order, np.searchsorted(qowner[order], np.arange(k + 1))


@_jit
def merge_variants(k: int, qowner: IntArray, dist: FloatArray, sidx: IntArray, owner: IntArray,
                   m: int, n_samples: int) -> tuple[IntArray, FloatArray]:
    """kde._merge: the ``m`` nearest distinct samples ``(k, m)`` of each query from the tree answers
    ``dist``, ``sidx`` ``(nq, kq)`` of its variants (``qowner`` ``(nq,)``; rows ``owner`` ``(rows,)``
    of ``n_samples`` samples),
    each sample at its smallest distance, ordered by distance and then sample index; index 0 and
    log weight ``-inf`` where missing."""
    out_idx = np.zeros((k, m), dtype=np.int64)
    out_logw = np.full((k, m), -np.inf)
    seen = np.zeros(n_samples, dtype=np.bool_)
    order, starts = _by_owner(qowner, k)
    kq = dist.shape[1]
    for i in range(k):
        rows = order[starts[i]:starts[i + 1]]
        d2 = np.empty(rows.shape[0] * kq)
        so = np.empty(rows.shape[0] * kq, dtype=np.int64)
        n = 0
        for r in rows:
            for j in range(kq):
                if math.isfinite(dist[r, j]):
                    d2[n] = dist[r, j] ** 2
                    so[n] = owner[sidx[r, j]]
                    n += 1
        d2, so = d2[:n], so[:n]
        by_sample = np.argsort(so, kind="mergesort")
        by_distance = by_sample[np.argsort(d2[by_sample], kind="mergesort")]
        got = 0
        for t in by_distance:
            s = so[t]
            if seen[s]:
                continue
            seen[s] = True
            if got < m:
                out_idx[i, got] = s
                out_logw[i, got] = -0.5 * d2[t]
                got += 1
        for t in range(n):
            seen[so[t]] = False
    return out_idx, out_logw


@_jit
def remembered_merge(k: int, qowner: IntArray, coords: FloatArray, points: FloatArray, rows: IntArray,
                     dold: FloatArray, delta: FloatArray, n_rows: int, owner: IntArray, m: int,
                     n_samples: int, d_max: float, margin: float) -> tuple[IntArray, FloatArray, NDArray[np.bool_]]:
    """:func:`merge_variants` over remembered tree rows: the ``m`` nearest distinct samples ``(k, m)``
    of each query among the tree rows ``rows`` ``(nq, kr)`` (``n_rows``: none) of its variant rows
    ``coords`` ``(nq, D)`` (tree coordinates; ``qowner`` ``(nq,)``); ``points`` ``(nq, kr, D)`` are
    those rows' coordinates, copied together so that they are read from the cache; ``dold``
    ``(nq, kr)`` their distances, ascending, to where the tree was asked and ``delta`` ``(nq,)`` how
    far each variant row has moved since: a row with ``dold - delta`` beyond the ``m + 1`` nearest
    distinct samples found first cannot be among them, so the scan of a variant row stops there.  Distances are
    computed as the k-d tree computes them (its summation order), rows at ``sqrt(d_max)`` or
    farther dropped; each sample at its smallest distance, ordered by distance and then sample
    index; index 0 and log weight ``-inf`` where missing.  Also ``clear`` ``(k,)``: no two of the
    ``m + 1`` nearest distinct samples at equal squared distances and the ``m + 1``-th farther than
    the ``m``-th by more than ``margin`` relative (where the tree's own order of ties decides which
    samples it returns)."""
    out_idx = np.zeros((k, m), dtype=np.int64)
    out_logw = np.full((k, m), -np.inf)
    clear = np.ones(k, dtype=np.bool_)
    seen = np.zeros(n_samples, dtype=np.bool_)
    order, starts = _by_owner(qowner, k)
    kr = rows.shape[1]
    for i in range(k):
        vrows = order[starts[i]:starts[i + 1]]
        # an upper bound of the (m + 1)-th nearest distinct sample's distance: the farthest of the
        # first m + 1 distinct samples met in remembered order
        bound = np.inf
        found = 0
        far = 0.0
        for r in vrows:
            for j in range(kr):
                t = rows[r, j]
                if t >= n_rows or found > m:
                    break
                s = owner[t]
                if not seen[s]:
                    seen[s] = True
                    found += 1
                    far = max(far, math.sqrt(_squared_distance(coords[r], points[r, j])))
        if found > m:
            bound = far * (1.0 + margin) + margin
        for r in vrows:
            for j in range(kr):
                t = rows[r, j]
                if t >= n_rows:
                    break
                seen[owner[t]] = False
        d2 = np.empty(vrows.shape[0] * kr)
        so = np.empty(vrows.shape[0] * kr, dtype=np.int64)
        n = 0
        for r in vrows:
            for j in range(kr):
                t = rows[r, j]
                if t >= n_rows or dold[r, j] - delta[r] > bound:
                    break  # missing rows come last; farther rows cannot be among the m + 1 nearest
                acc = _squared_distance(coords[r], points[r, j])
                if acc < d_max:
                    dist = math.sqrt(acc)
                    d2[n] = dist ** 2
                    so[n] = owner[t]
                    n += 1
        # insertion sort by (distance, sample index): the rows were remembered in their order of
        # distance to a nearby query, so they are nearly sorted and this is about linear
        srt = np.arange(n)
        for u in range(1, n):
            v = srt[u]
            w = u - 1
            while w >= 0 and (d2[srt[w]] > d2[v] or (d2[srt[w]] == d2[v] and so[srt[w]] > so[v])):
                srt[w + 1] = srt[w]
                w -= 1
            srt[w + 1] = v
        got = 0
        last = -1.0
        for t in srt:
            s = so[t]
            if seen[s]:
                continue
            seen[s] = True
            if got > 0 and d2[t] == last:
                clear[i] = False
            if got == m:
                if d2[t] <= last * (1.0 + margin):
                    clear[i] = False
                break
            out_idx[i, got] = s
            out_logw[i, got] = -0.5 * d2[t]
            last = d2[t]
            got += 1
        for t in range(n):
            seen[so[t]] = False
    return out_idx, out_logw, clear


@_jit
def _unit_canonical(q: FloatArray) -> None:
    """kde.normalise_quats of one quaternion ``(4,)`` in place: divide by the norm, then ``w >= 0``."""
    nrm = max(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-300)
    for a in range(4):
        q[a] = q[a] / nrm
    if q[3] < 0.0:
        for a in range(4):
            q[a] = -q[a]


@_jit
def sample_motions(idx: IntArray, logw: FloatArray, u: FloatArray, z: FloatArray, samples: FloatArray,
                   bandwidth: FloatArray, frames: FloatArray, has_frame: bool) -> FloatArray:
    """One factor's part of kdef's proposals: FactorDensity.sample (``u`` ``(K, n)`` uniforms,
    ``z`` ``(K, n, 7)`` normals, drawn by the caller in that order) mapped back to object motions
    ``G y G^-1`` with the factor frames ``frames`` ``(K, 7)`` where ``has_frame``; returns ``(K, n, 7)``
    (features.unconjugate + to_vectors, quaternions with ``w >= 0``).  ``samples`` ``(M, 7)`` are the
    factor's outputs, ``idx``, ``logw`` ``(K, m)`` its neighbours."""
    k, m = idx.shape
    n = u.shape[1]
    out = np.empty((k, n, 7))
    cdf = np.empty(m)
    y = np.empty(7)
    tmp = np.empty(7)
    gi = np.empty(4)
    for i in range(k):
        top = -np.inf
        for j in range(m):
            if math.isfinite(logw[i, j]) and logw[i, j] > top:
                top = logw[i, j]
        shift = top if math.isfinite(top) else 0.0
        tot = 0.0
        for j in range(m):
            w = math.exp(logw[i, j] - shift) if math.isfinite(logw[i, j]) else 0.0
            cdf[j] = w
            tot += w
        div = tot if tot > 0.0 else 1.0
        acc = 0.0
        for j in range(m):
            acc += cdf[j]
            cdf[j] = acc / div
        for s in range(n):
            pick = 0
            for j in range(m):
                if cdf[j] <= u[i, s]:
                    pick += 1
            pick = min(pick, m - 1)
            row = samples[idx[i, pick]]
            for a in range(7):
                y[a] = row[a] + z[i, s, a] * bandwidth[a]
            _unit_canonical(y[3:7])
            if has_frame:
                # from_vectors (re-normalised), then G (y G^-1): features.unconjugate
                g = frames[i]
                nrm = max(math.sqrt(y[3] * y[3] + y[4] * y[4] + y[5] * y[5] + y[6] * y[6]), 1e-300)
                for a in range(3, 7):
                    y[a] = y[a] / nrm
                gi[0], gi[1], gi[2], gi[3] = -g[3], -g[4], -g[5], g[6]
                _qrot(gi, g[0:3], tmp[0:3])  # G^-1 = (-qrot(q*, p), q*)
                for a in range(3):
                    tmp[a] = -tmp[a]
                _qrot(y[3:7], tmp[0:3], tmp[3:6])  # y G^-1
                p0, p1, p2 = y[0] + tmp[3], y[1] + tmp[4], y[2] + tmp[5]
                _qmul(y[3:7], gi, tmp[0:4])
                tmp[4], tmp[5], tmp[6] = p0, p1, p2
                _qrot(g[3:7], tmp[4:7], out[i, s, 0:3])
                for a in range(3):
                    out[i, s, a] = g[a] + out[i, s, a]
                _qmul(g[3:7], tmp[0:4], out[i, s, 3:7])
                if out[i, s, 6] < 0.0:
                    for a in range(3, 7):
                        out[i, s, a] = -out[i, s, a]
            else:
                for a in range(7):
                    out[i, s, a] = y[a]
    return out


@_jit_gil
def de_run(
    pop: FloatArray,
    rng: np.random.Generator,
    generations: int,
    crossover: float,
    weight: float,
    tol: float,
    patience: int,
    vpos: FloatArray,
    vquat: FloatArray,
    const: FloatArray,
    yscale: FloatArray,
    frames: FloatArray,
    has_frame: NDArray[np.bool_],
    active: NDArray[np.bool_],
    contact: bool,
    obj: FloatArray,
    finger: FloatArray,
    outline: FloatArray,
    kinds: IntArray,
    rots: FloatArray,
    centres: FloatArray,
    dims: FloatArray,
    radius: float,
    tol_contact: float,
    fast_exp: bool,
) -> FloatArray:
    """The whole differential evolution of kdef's ``_maximise_compiled`` in one call: ``pop``
    ``(K, P, 7)`` (normalised in place), then per generation :func:`trials`, :func:`evaluate` and
    :func:`select` with the random numbers drawn from ``rng`` by numba's Generator, which gives the
    numbers numpy's gives for the same calls and advances the caller's generator alike.  Returns the
    best candidate of each problem ``(K, 7)``."""
    k, p, dim = pop.shape
    normalise(pop)
    val = evaluate(pop, np.arange(k), vpos, vquat, const, yscale, frames, has_frame, active, contact, obj,
                   finger, outline, kinds, rots, centres, dims, radius, tol_contact, fast_exp)
    best = np.empty(k)
    for i in range(k):
        b = val[i, 0]
        for j in range(1, p):
            if val[i, j] > b:
                b = val[i, j]
        best[i] = b
    stall = np.zeros(k, dtype=np.int64)
    live = np.arange(k)
    for _gen in range(generations):
        n = live.shape[0]
        r1 = rng.integers(1, p, size=(n, p))
        r2 = rng.integers(1, p - 1, size=(n, p))
        r3 = rng.integers(1, p - 2, size=(n, p))
        cross = rng.random((n, p, dim))
        forced = rng.integers(0, dim, size=(n, p))
        trial = trials(pop, live, r1, r2, r3, cross, forced, crossover, weight)
        tval = evaluate(trial, live, vpos, vquat, const, yscale, frames, has_frame, active, contact, obj, finger,
                        outline, kinds, rots, centres, dims, radius, tol_contact, fast_exp)
        live = select(pop, val, best, stall, live, trial, tval, tol, patience)
        if live.shape[0] == 0:
            break
    out = np.empty((k, dim))
    for i in range(k):
        arg = 0
        for j in range(1, p):
            if val[i, j] > val[i, arg]:
                arg = j
        for d in range(dim):
            out[i, d] = pop[i, arg, d]
    return out
