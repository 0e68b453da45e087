"""Compiled training loop of the hand-written LWPR (numba).

One call of :func:`train` does what :meth:`pushpredict_core.lwpr.LWPR._update`
does for a run of samples: the model's running input statistics, the
activations of all receptive fields (RFs), the update of every RF activated
more than 0.001 (the library's ``update_means``, ``update_regression``,
``update_distance_metric`` and ``check_add_projection``), then per output the
addition of an RF where none is activated more than ``w_gen`` and the pruning
of one of two RFs activated more than ``w_prune``, in the same order and with
the same expressions as the numpy code, so that the two give the same model
(sums over inputs and projections are accumulated in another order than
numpy's ``einsum`` / ``sum``, which changes the last bits only).

Where the numpy code evaluates the activation ``exp(-q/2)`` of every RF,
this one evaluates it only for RFs that can be active (``q < 14``) or can be
one of the two most activated of their output (see :func:`train`), and it
computes the squared distances ``q`` of the diagonal metric input by input
over transposed copies of the centres and metric factors; neither changes a
result.

It works in place on the model's packed RF block (one row per RF, the fields
of ``pushpredict_core.lwpr._RF_FIELDS`` side by side, located by the column
offsets ``offs`` in the order of :data:`FIELDS`) and the contiguous mirrors of
the centres and metric factors. It returns early, before a sample, when fewer
than ``n_out`` free rows are left (the caller enlarges the pool), and after a
sample in which an RF reached the projection capacity ``R`` (the caller adds
projection slots, as the numpy code does after that sample's updates); both
only change storage, never values, because unused projection slots hold the
library's new-projection values, which the updates leave untouched.

Shapes: ``X``, ``Xn`` (N, n_in) raw and normalised inputs, ``Yn`` (N, n_out)
normalised outputs; ``blk`` (cap, width); ``cc`` (cap, n_in) centres; ``Mc``
(cap, n_in) diagonal or (cap, n_in * n_in) row-major full metric factors.
Metric fields in ``blk`` are (n_in,) diagonals (``diag_only``) or row-major
(n_in, n_in); projection fields "dr" are row-major (n_in, R).

Written by hand: the update rules are those of ``pushpredict_core.lwpr``
(itself a re-writing of the C library's), so no package provides them.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")

#: field names of the RF block in the order of ``offs``
FIELDS = (
    "c", "M", "D", "alpha", "b", "h", "mean_x", "var_x", "beta0", "U", "P", "SXresYres",
    "SSXres", "SSs2", "SSYres", "beta", "sum_w", "n_data", "lam", "sum_e_cv2", "H", "r", "s",
    "sum_e2", "SSp",
)
(_C, _M, _D, _ALPHA, _B, _HM, _MEANX, _VARX, _BETA0, _U, _P, _SXY, _SSX, _SSS2, _SSY, _BETA,
 _SUMW, _NDATA, _LAM, _SECV, _H, _R, _S, _SE2, _SSP) = range(len(FIELDS))

#: positions in the float settings vector ``par``
PARAMS = ("w_gen", "w_prune", "meta_rate", "penalty", "init_lambda", "final_lambda",
          "tau_lambda", "add_threshold", "init_S2", "max_rfs")
(_P_WGEN, _P_WPRUNE, _P_METARATE, _P_PENALTY, _P_INITLAM, _P_FINALLAM, _P_TAU, _P_ADDTHR,
 _P_INITS2, _P_MAXRFS) = range(len(PARAMS))

#: positions in the integer flags vector ``flags``
FLAGS = ("diag_only", "update_D", "meta", "bisquare")
_F_DIAG, _F_UPDATED, _F_META, _F_BISQUARE = range(len(FLAGS))

_ACTIVE_W = 0.001  # as pushpredict_core.lwpr._ACTIVE_W


@_jit
def _clip(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)


@_jit
def _metric_diag(row: FloatArray, offs: IntArray, d: int, meta: bool, w: float, dwdq: float,
                 ddwdqdq: float, Mdx: FloatArray, dx: FloatArray, tm: float, wW: float, pen: float,
                 dJ1dw: float, ddJ1dwdw: float, meta_rate: float, dJdM: FloatArray,
                 dwdM: FloatArray, dqdM: FloatArray) -> None:
    """Gradient step on a diagonal metric (``_update_metric``'s diag branch)."""
    oM, oD, oA, oB, oHM = offs[_M], offs[_D], offs[_ALPHA], offs[_B], offs[_HM]
    for a in range(d):
        dqdM[a] = 2.0 * Mdx[a] * dx[a]
        dwdM[a] = dqdM[a] * dwdq
        dJdM[a] = (wW * 4.0 * pen) * row[oM + a] * row[oD + a] + dwdM[a] * dJ1dw
    if meta:
        for a in range(d):
            Ma = row[oM + a]
            ddwdMdM = ddwdqdq * dqdM[a] * dqdM[a] + 2.0 * dwdq * dx[a] * dx[a]
            ddJ2dMdM = 4.0 * pen * (row[oD + a] + 2.0 * Ma * Ma)
            ddJdMdM = wW * ddJ2dMdM + ddwdMdM * dJ1dw + dwdM[a] * dwdM[a] * ddJ1dwdw
            hm = row[oHM + a]
            aux = _clip(meta_rate * tm * dJdM[a] * hm, -0.1, 0.1)
            b_new = _clip(row[oB + a] - aux, -10.0, 10.0)
            row[oB + a] = b_new
            alpha_new = math.exp(b_new)
            aux = max(0.0, 1.0 - alpha_new * ddJdMdM * tm)
            row[oHM + a] = hm * aux - alpha_new * tm * dJdM[a]
            row[oA + a] = alpha_new
    maxM = 0.0
    for a in range(d):
        maxM = max(maxM, abs(row[oM + a]))
    for a in range(d):
        alpha = row[oA + a]
        delta = alpha * tm * dJdM[a]
        if delta > 0.1 * maxM:
            row[oA + a] = 0.5 * alpha
        else:
            row[oM + a] = row[oM + a] - delta
        Ma = row[oM + a]
        row[oD + a] = Ma * Ma


@_jit
def _metric_full(row: FloatArray, offs: IntArray, d: int, meta: bool, w: float, dwdq: float,
                 ddwdqdq: float, Mdx: FloatArray, dx: FloatArray, tm: float, wW: float, pen: float,
                 dJ1dw: float, ddJ1dwdw: float, meta_rate: float, dJdM: FloatArray,
                 dwdM: FloatArray, dqdM: FloatArray) -> None:
    """Gradient step on the upper triangle of a full metric factor (``_update_metric``)."""
    oM, oD, oA, oB, oHM = offs[_M], offs[_D], offs[_ALPHA], offs[_B], offs[_HM]
    c = wW * 4.0 * pen
    for a in range(d):
        for b in range(a, d):
            md = 0.0
            for m in range(d):
                md += row[oM + a * d + m] * row[oD + m * d + b]
            q = 2.0 * Mdx[a] * dx[b]
            dqdM[a * d + b] = q
            dwdM[a * d + b] = q * dwdq
            dJdM[a * d + b] = c * md + q * dwdq * dJ1dw
    if meta:
        for a in range(d):
            rowsq = 0.0
            for m in range(d):
                rowsq += row[oM + a * d + m] * row[oM + a * d + m]
            for b in range(a, d):
                i = a * d + b
                Mab = row[oM + i]
                ddwdMdM = ddwdqdq * dqdM[i] * dqdM[i] + 2.0 * dwdq * (dx[b] * dx[b])
                ddJ2dMdM = 4.0 * pen * (row[oD + b * d + b] + rowsq + Mab * Mab)
                ddJdMdM = wW * ddJ2dMdM + ddwdMdM * dJ1dw + dwdM[i] * dwdM[i] * ddJ1dwdw
                hm = row[oHM + i]
                aux = _clip(meta_rate * tm * dJdM[i] * hm, -0.1, 0.1)
                b_new = _clip(row[oB + i] - aux, -10.0, 10.0)
                row[oB + i] = b_new
                alpha_new = math.exp(b_new)
                aux = max(0.0, 1.0 - alpha_new * ddJdMdM * tm)
                row[oHM + i] = hm * aux - alpha_new * tm * dJdM[i]
                row[oA + i] = alpha_new
    maxM = 0.0
    for a in range(d):
        for b in range(a, d):
            maxM = max(maxM, abs(row[oM + a * d + b]))
    for a in range(d):
        for b in range(a, d):
            i = a * d + b
            alpha = row[oA + i]
            delta = alpha * tm * dJdM[i]
            if delta > 0.1 * maxM:
                row[oA + i] = 0.5 * alpha
            else:
                row[oM + i] = row[oM + i] - delta
    for a in range(d):
        for b in range(d):
            acc = 0.0
            for m in range(d):
                acc += row[oM + m * d + a] * row[oM + m * d + b]
            row[oD + a * d + b] = acc


@_jit
def _update_rf(row: FloatArray, offs: IntArray, d: int, R: int, nr: int, xn: FloatArray, y: float,
               w: float, dwdq: float, ddwdqdq: float, Mdx: FloatArray, dx: FloatArray,
               par: FloatArray, diag: bool, update_D: bool, meta: bool, ws: FloatArray
               ) -> tuple[int, bool]:
    """Update one RF (row of the block) with one sample (``_update_active`` for one RF).

    ``ws`` is scratch space of at least ``6 d + 2 d R + 3 d^2 + 10 R`` floats.
    Returns the new number of projections and whether the RF became trustworthy.
    """
    lam = ws[0:R]
    nd = ws[R:2 * R]
    s_old = ws[2 * R:3 * R]
    yres = ws[3 * R:4 * R]
    e_cv = ws[4 * R:5 * R]
    ytarget = ws[5 * R:6 * R]
    inv_s2 = ws[6 * R:7 * R]
    Ps = ws[7 * R:8 * R]
    o = 8 * R
    xmz = ws[o:o + d]
    cur = ws[o + d:o + 2 * d]
    xres = ws[o + 2 * d:o + 2 * d + d * R]
    o = o + 2 * d + d * R
    msz = d if diag else d * d
    dJdM = ws[o:o + msz]
    dwdM = ws[o + msz:o + 2 * msz]
    dqdM = ws[o + 2 * msz:o + 3 * msz]

    oU, oP, oSXY, oSSX = offs[_U], offs[_P], offs[_SXY], offs[_SSX]
    oSS2, oSSY, oBETA, oSW = offs[_SSS2], offs[_SSY], offs[_BETA], offs[_SUMW]
    oND, oLAM, oSECV, oH, oRR, oS = (offs[_NDATA], offs[_LAM], offs[_SECV], offs[_H], offs[_R],
                                     offs[_S])
    for j in range(R):
        lam[j] = row[oLAM + j]
        nd[j] = row[oND + j]

    # --- update_means
    swl = row[oSW] * lam[0]
    inv = 1.0 / (swl + w)
    oMX, oVX = offs[_MEANX], offs[_VARX]
    for a in range(d):
        mx = (swl * row[oMX + a] + w * xn[a]) * inv
        t = xn[a] - mx
        xmz[a] = t
        row[oVX + a] = (swl * row[oVX + a] + w * t * t) * inv
        row[oMX + a] = mx
    beta0 = (swl * row[offs[_BETA0]] + w * y) * inv
    row[offs[_BETA0]] = beta0
    ymz = y - beta0

    # --- update_regression: residual projections with the old U, P
    for a in range(d):
        cur[a] = xmz[a]
    for j in range(nr):
        sj = 0.0
        for a in range(d):
            xres[a * R + j] = cur[a]
            sj += row[oU + a * R + j] * cur[a]
        s_old[j] = sj
        for a in range(d):
            cur[a] = cur[a] - row[oP + a * R + j] * sj
    acc = 0.0
    for j in range(nr):
        acc += row[oBETA + j] * s_old[j]
        yres[j] = acc
    for j in range(nr):
        row[oSW + j] = row[oSW + j] * lam[j] + w
        e_cv[j] = ymz - yres[j]
    ytarget[0] = ymz
    for j in range(1, nr):
        ytarget[j] = e_cv[j - 1]
    for j in range(nr):
        lam_slow = 0.9 + 0.1 * lam[j]
        cy = w * ytarget[j]
        un2 = 0.0
        for a in range(d):
            v = row[oSXY + a * R + j] * lam_slow + cy * xres[a * R + j]
            row[oSXY + a * R + j] = v
            un2 += v * v
        if un2 > 1e-24:
            sq = math.sqrt(un2)
            for a in range(d):
                row[oU + a * R + j] = row[oSXY + a * R + j] / sq
    ssp = 0.0
    for j in range(nr):
        wps = w * s_old[j]
        ss2 = lam[j] * row[oSS2 + j] + wps * s_old[j]
        row[oSS2 + j] = ss2
        ssy = lam[j] * row[oSSY + j] + wps * ytarget[j]
        row[oSSY + j] = ssy
        invs = 1.0 / ss2
        inv_s2[j] = invs
        row[oBETA + j] = ssy * invs
        for a in range(d):
            v = lam[j] * row[oSSX + a * R + j] + wps * xres[a * R + j]
            row[oSSX + a * R + j] = v
            row[oP + a * R + j] = v * invs
        ssp += wps * wps * invs
    last = nr - 1
    lam_last = lam[last]
    oSSP = offs[_SSP]
    row[oSSP] = lam_last * row[oSSP] + ssp

    # new projection of the sample with the updated U, P
    for a in range(d):
        cur[a] = xmz[a]
    for j in range(nr):
        sj = 0.0
        for a in range(d):
            sj += row[oU + a * R + j] * cur[a]
        row[oS + j] = sj
        for a in range(d):
            cur[a] = cur[a] - row[oP + a * R + j] * sj
    for j in range(nr, R):
        row[oS + j] = 0.0
    n_eff = nr if nd[last] > 2.0 * d else nr - 1
    ypred = 0.0
    for j in range(n_eff):
        ypred += row[oBETA + j] * row[oS + j]
    e_cv_r = e_cv[n_eff - 1] if n_eff >= 1 else ymz
    e = ymz - ypred
    upd = nd[0] * (1.0 - lam[0]) > 0.1
    oSE2 = offs[_SE2]
    if upd:
        row[oSE2] = row[oSE2] * lam_last + w * e * e
        for j in range(nr):
            row[oSECV + j] = row[oSECV + j] * lam[j] + w * e_cv[j] * e_cv[j]
    trusted = nd[0] > 2.0 * d

    # --- update_distance_metric
    if update_D and upd:
        W = row[oSW]
        h = 0.0
        for j in range(R):
            if j < nr and nd[j] * (1.0 - lam[0]) > 0.1:
                Ps[j] = row[oS + j] / row[oSS2 + j]
            else:
                Ps[j] = 0.0
            h += Ps[j] * row[oS + j]
        h = w * h
        if nr == 1:
            e_idx = 0
        elif nd[last] > 2 * d:
            e_idx = last
        else:
            e_idx = last - 1
        E = row[oSECV + e_idx]
        tm = min(1.0, math.pow(row[oSE2] / (E + 1e-10), 4.0))
        e2 = e * e
        e_cv2 = e_cv_r * e_cv_r
        sum1 = 0.0
        for j in range(nr):
            Pse = e * Ps[j]
            sum1 += 2.0 * Pse * row[oH + j] + 2.0 * Ps[j] * Ps[j] * row[oRR + j]
        dJ1dw = (-E / W + e_cv2 - sum1) / W
        wW = w / W
        pen = par[_P_PENALTY] / d
        ddJ1dwdw = 0.0
        if meta:
            sPse = 0.0
            for j in range(nr):
                sPse += row[oS + j] * (e * Ps[j])
            sum2 = 0.0
            for j in range(nr):
                sum2 += 4.0 * (e * Ps[j] / W + Ps[j] * sPse) * row[oH + j]
            ddJ1dwdw = (2.0 * (e2 * h / w - e_cv2 / W) + E / (W * W) + sum2) / W
        if diag:
            _metric_diag(row, offs, d, meta, w, dwdq, ddwdqdq, Mdx, dx, tm, wW, pen, dJ1dw,
                         ddJ1dwdw, par[_P_METARATE], dJdM, dwdM, dqdM)
        else:
            _metric_full(row, offs, d, meta, w, dwdq, ddwdqdq, Mdx, dx, tm, wW, pen, dJ1dw,
                         ddJ1dwdw, par[_P_METARATE], dJdM, dwdM, dqdM)
        fac = 1.0 / (1.0 - h)
        cH = w * fac * e_cv_r * tm
        cR = w * w * e_cv2 * fac * tm
        for j in range(nr):
            if nd[j] * (1.0 - lam[0]) > 0.1:
                sj = row[oS + j]
                row[oH + j] = lam[j] * row[oH + j] + cH * sj
                row[oRR + j] = lam[j] * row[oRR + j] + cR * sj * sj

    # --- check_add_projection
    if R > 1:
        mse_n = row[oSECV + last] / row[oSW + last] + 1e-10
        prev = max(last - 1, 0)
        mse_p = row[oSECV + prev] / row[oSW + prev] + 1e-10
        nd_last = nd[last]
        if (nr < d and nr >= 2 and mse_n < par[_P_ADDTHR] * mse_p and nd_last > 0.99 * nd[0]
                and nd_last * (1.0 - lam[last]) > 0.5):
            nr += 1
            row[oSSP] = 0.0

    # --- forgetting schedule and data counts
    tau = par[_P_TAU]
    fin = par[_P_FINALLAM] * (1.0 - tau)
    for j in range(nr):
        row[oND + j] = nd[j] * lam[j] + 1.0
        row[oLAM + j] = tau * lam[j] + fin
    return nr, trusted


@_jit
def _add_rf(blk: FloatArray, cc: FloatArray, Mc: FloatArray, n_reg: IntArray,
            out: IntArray, trust: NDArray[np.bool_], offs: IntArray, k: int, tmpl: int,
            o: int, xn: FloatArray, yo: float, d: int, R: int, diag: bool, par: FloatArray,
            init_D: FloatArray, init_M: FloatArray, init_alpha: FloatArray) -> int:
    """Fill row ``k`` with a new RF of output ``o`` centred at ``xn`` (``LWPR._add_rf``)."""
    row = blk[k]
    row[:] = 0.0
    msz = init_D.shape[0]
    oM, oD, oA = offs[_M], offs[_D], offs[_ALPHA]
    if tmpl < 0:
        nr = 2 if d > 1 else 1
        for a in range(msz):
            row[oD + a] = init_D[a]
            row[oM + a] = init_M[a]
            row[oA + a] = init_alpha[a]
        row[offs[_BETA0]] = yo
    else:
        nr = n_reg[tmpl]
        t = blk[tmpl]
        for a in range(msz):
            row[oD + a] = t[oD + a]
            row[oM + a] = t[oM + a]
            row[oA + a] = t[oA + a]
        row[offs[_BETA0]] = t[offs[_BETA0]]
    for a in range(d):
        row[offs[_C] + a] = xn[a]
    out[k] = o
    n_reg[k] = nr
    trust[k] = False
    oU, oP = offs[_U], offs[_P]
    for j in range(R):
        row[offs[_SSS2] + j] = par[_P_INITS2]
        for a in range(d):
            row[oU + a * R + j] = 0.0
            row[oP + a * R + j] = 0.0
        row[oU + j * R + j] = 1.0
        row[oP + j * R + j] = 1.0
        row[offs[_SUMW] + j] = 1e-10
        row[offs[_LAM] + j] = par[_P_INITLAM]
        row[offs[_NDATA] + j] = 0.0
    for j in range(nr):
        row[offs[_NDATA] + j] = 1e-10
    oB = offs[_B]
    for a in range(msz):
        if diag or (a // d) <= (a % d):
            row[oB + a] = math.log(row[oA + a] + 1e-10)
        else:
            row[oB + a] = 0.0
    for a in range(d):
        cc[k, a] = xn[a]
    for a in range(msz):
        Mc[k, a] = row[oM + a]
    return nr


@_jit
def _top2(k: int, o: int, wk: float, w1: FloatArray, i1: IntArray, w2: FloatArray,
          i2: IntArray) -> None:
    """Running two largest activations of output ``o`` (first index wins ties, as np.argmax)."""
    if wk > w1[o]:
        w2[o] = w1[o]
        i2[o] = i1[o]
        w1[o] = wk
        i1[o] = k
    elif wk > w2[o]:
        w2[o] = wk
        i2[o] = k


@_jit
def _trace_D(row: FloatArray, offs: IntArray, d: int, diag: bool) -> float:
    oD = offs[_D]
    acc = 0.0
    for a in range(d):
        acc += row[oD + a] if diag else row[oD + a * d + a]
    return acc


@_jit
def train(X: FloatArray, Xn: FloatArray, Yn: FloatArray, i0: int, n0: int, blk: FloatArray,
          cc: FloatArray, Mc: FloatArray, n_reg: IntArray, out: IntArray,
          trust: NDArray[np.bool_], n_pruned: IntArray, mean_x: FloatArray, var_x: FloatArray,
          K: int, R: int, offs: IntArray, par: FloatArray, flags: IntArray, init_D: FloatArray,
          init_M: FloatArray, init_alpha: FloatArray) -> tuple[int, int]:
    """Train on samples ``i0, i0 + 1, ...`` of (``Xn``, ``Yn``) in place (``LWPR._update`` each).

    ``n0`` is the model's sample count before sample 0; ``K`` the RFs in use, ``R`` the
    projection capacity. Returns (index of the next sample to train on, new ``K``): ``N``
    when done, earlier when the pool needs more rows or projection slots (see the module
    docstring).
    """
    N, d = Xn.shape
    n_out = Yn.shape[1]
    cap = blk.shape[0]
    diag = flags[_F_DIAG] != 0
    update_D = flags[_F_UPDATED] != 0
    meta = flags[_F_META] != 0
    bisquare = flags[_F_BISQUARE] != 0
    msz = d if diag else d * d
    w_gen = par[_P_WGEN]
    w_prune = par[_P_WPRUNE]
    max_rfs = par[_P_MAXRFS]
    w_all = np.empty(cap)
    dist_all = np.empty(cap)
    # transposed copies of the diagonal metric factors and centres, (n_in, cap)
    McT = np.empty((d, cap)) if diag else np.empty((0, 0))
    ccT = np.empty((d, cap)) if diag else np.empty((0, 0))
    if diag:
        for k in range(K):
            for a in range(d):
                McT[a, k] = Mc[k, a]
                ccT[a, k] = cc[k, a]
    dq_all = np.empty(cap)
    ddq_all = np.empty(cap)
    Mdx = np.empty(d)
    dx = np.empty(d)
    ws = np.empty(6 * d + 2 * d * R + 3 * msz + 10 * R + 16)
    w1 = np.empty(n_out)
    dmin1 = np.empty(n_out)
    dmin2 = np.empty(n_out)
    lim = np.empty(n_out)
    w2 = np.empty(n_out)
    i1 = np.empty(n_out, dtype=np.int64)
    i2 = np.empty(n_out, dtype=np.int64)
    cnt = np.empty(n_out, dtype=np.int64)
    add_o = np.empty(n_out, dtype=np.int64)
    add_t = np.empty(n_out, dtype=np.int64)
    prunes = np.empty(n_out, dtype=np.int64)
    i = i0
    while i < N:
        if cap - K < n_out:
            break
        x = X[i]
        xn = Xn[i]
        yn = Yn[i]
        n = n0 + i
        for a in range(d):
            mean_x[a] = (mean_x[a] * n + x[a]) / (n + 1)
            t = x[a] - mean_x[a]
            var_x[a] = (var_x[a] * n + t * t) / (n + 1)

        # activations of all RFs, and the two most activated of each output
        for o in range(n_out):
            w1[o] = -1.0
            w2[o] = -1.0
            i1[o] = -1
            i2[o] = -1
            cnt[o] = 0
        if diag:
            # |M (x - c)|^2 input by input over all RFs (vectorisable; each RF's sum in input order)
            for k in range(K):
                dist_all[k] = 0.0
            for a in range(d):
                xa = xn[a]
                m_a = McT[a]
                c_a = ccT[a]
                for k in range(K):
                    t = m_a[k] * (xa - c_a[k])
                    dist_all[k] += t * t
        else:
            for k in range(K):
                dist = 0.0
                for a in range(d):
                    t = 0.0
                    for b in range(d):
                        t += Mc[k, a * d + b] * (xn[b] - cc[k, b])
                    dist += t * t
                dist_all[k] = dist
        if bisquare:
            for k in range(K):
                t = 1.0 - 0.25 * dist_all[k]
                if t > 0.0:
                    w_all[k] = t * t
                    dq_all[k] = -0.5 * t
                    ddq_all[k] = 0.125
                else:
                    w_all[k] = 0.0
                    dq_all[k] = 0.0
                    ddq_all[k] = 0.0
            for k in range(K):
                _top2(k, out[k], w_all[k], w1, i1, w2, i2)
                cnt[out[k]] += 1
        else:
            # exp only where it can matter: RFs that may be active (dist < 14; w < 0.001
            # beyond) and candidates for the two most activated of their output (dist up to
            # the output's second smallest plus a margin far wider than the rounding of w,
            # so ties of w are resolved by index as np.argmax does); every other RF is
            # inactive and less activated than its output's top two
            for o in range(n_out):
                dmin1[o] = np.inf
                dmin2[o] = np.inf
            for k in range(K):
                o = out[k]
                cnt[o] += 1
                dk = dist_all[k]
                if dk < dmin1[o]:
                    dmin2[o] = dmin1[o]
                    dmin1[o] = dk
                elif dk < dmin2[o]:
                    dmin2[o] = dk
            for o in range(n_out):
                lim[o] = max(14.0, dmin2[o] * (1.0 + 1e-9) + 1e-12) if dmin2[o] < 1000.0 else np.inf
            for k in range(K):
                dk = dist_all[k]
                o = out[k]
                if dk < lim[o]:
                    wk = math.exp(-0.5 * dk)
                    w_all[k] = wk
                    dq_all[k] = -0.5 * wk
                    ddq_all[k] = 0.25 * wk
                    _top2(k, o, wk, w1, i1, w2, i2)
                else:
                    w_all[k] = 0.0
        for o in range(n_out):
            if cnt[o] == 0:
                w1[o] = 0.0
            if cnt[o] <= 1:
                w2[o] = 0.0
                i2[o] = -1

        # update the active RFs
        grow = False
        for k in range(K):
            if w_all[k] > _ACTIVE_W:
                row = blk[k]
                if diag:
                    for a in range(d):
                        dx[a] = xn[a] - cc[k, a]
                        Mdx[a] = Mc[k, a] * dx[a]
                else:
                    for a in range(d):
                        dx[a] = xn[a] - cc[k, a]
                    for a in range(d):
                        t = 0.0
                        for b in range(d):
                            t += Mc[k, a * d + b] * dx[b]
                        Mdx[a] = t
                nr, trusted = _update_rf(row, offs, d, R, n_reg[k], xn, yn[out[k]], w_all[k],
                                         dq_all[k], ddq_all[k], Mdx, dx, par, diag, update_D,
                                         meta, ws)
                n_reg[k] = nr
                trust[k] = trust[k] or trusted
                oM = offs[_M]
                for a in range(msz):
                    Mc[k, a] = row[oM + a]
                if diag:
                    for a in range(d):
                        McT[a, k] = row[oM + a]
                if nr >= R and R < d:
                    grow = True

        # add / prune per output (library's lwpr_aux_update_one_add_prune)
        na = 0
        npr = 0
        for o in range(n_out):
            if w1[o] <= w_gen:
                if max_rfs >= 0.0 and cnt[o] >= max_rfs:
                    continue
                if w1[o] > 0.1 * w_gen and trust[i1[o]]:
                    add_t[na] = i1[o]
                else:
                    add_t[na] = -1
                add_o[na] = o
                na += 1
            elif w2[o] > w_prune:
                tr1 = _trace_D(blk[i1[o]], offs, d, diag)
                tr2 = _trace_D(blk[i2[o]], offs, d, diag)
                prunes[npr] = i1[o] if tr1 < tr2 else i2[o]
                npr += 1
                n_pruned[o] += 1
        for a in range(na):
            o = add_o[a]
            nr = _add_rf(blk, cc, Mc, n_reg, out, trust, offs, K, add_t[a], o, xn, yn[o], d, R,
                         diag, par, init_D, init_M, init_alpha)
            if diag:
                for b in range(d):
                    McT[b, K] = Mc[K, b]
                    ccT[b, K] = cc[K, b]
            K += 1
            if nr >= R and R < d:
                grow = True
        # largest index first; a pruned RF's row is filled with the last RF's
        for a in range(1, npr):
            p = prunes[a]
            b = a - 1
            while b >= 0 and prunes[b] < p:
                prunes[b + 1] = prunes[b]
                b -= 1
            prunes[b + 1] = p
        for a in range(npr):
            p = prunes[a]
            last = K - 1
            if p < last:
                blk[p] = blk[last]
                n_reg[p] = n_reg[last]
                out[p] = out[last]
                trust[p] = trust[last]
                for b in range(d):
                    cc[p, b] = cc[last, b]
                for b in range(msz):
                    Mc[p, b] = Mc[last, b]
                if diag:
                    for b in range(d):
                        McT[b, p] = McT[b, last]
                        ccT[b, p] = ccT[b, last]
            K = last
        i += 1
        if grow:
            break
    return i, K
