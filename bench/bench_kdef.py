"""Benchmark KDEF-GA (quat): fit, one 150-step rollout, 64 rollouts at once.

Data: 700 synthetic sliding-block pushes of 150 steps (105,000 steps; see
``tests/pushpredict_core/sliding_block.py``) and 64 test pushes.

Reference, current and new, measured in the same run on the same fitted model with the same
seed: ``engine="numpy"`` (the reference implementation), ``engine="compiled"`` (each optimiser
generation in numba; the default) and ``engine="fast"`` (``compiled`` plus the k-d tree in the
principal subspace of the global factor's rows and the vectorised exp of the kernel sums).  The
output gives medians over the repeats (wall and CPU), the ratios to the reference and to
``compiled``, E_av^norm of each on the 64 test pushes and the largest difference of each
engine's predictions from the reference's.

With ``--naive`` also the baseline ("naive"): the same model with every
factor's neighbour search replaced by a full scan computing each sample's
distance with unfused per-dimension kernels and a full ``argsort``, and the
optimiser's kernel sums evaluated by broadcasting over ``(K, P, m, D)``
instead of the matrix-product expansion.  Its 64-rollout time is measured on
the first ``--naive-steps`` steps and scaled to 150 (stated in the output).

Run on one core: ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_kdef.py
[--pushes 700] [--repeat 3] [--model FILE] [--naive] [--profile]``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "pushpredict_core"))
from sliding_block import sliding_episodes

from pushpredict_core.kde import FactorDensity, _logsumexp
from pushpredict_core.metrics import push_errors, step_errors, summarise
from pushpredict_core.modelfile import load_model, save_model
from pushpredict_core.predictors import make_predictor


def _naive(f: FactorDensity) -> None:
    """Swap a factor's fast paths for the naive ones (same maths)."""

    def neighbours(x: np.ndarray, *, fast: bool = False) -> tuple[np.ndarray, np.ndarray]:
        m = min(f.m_max, f.X_.shape[0])
        idx = np.empty((x.shape[0], m), dtype=np.int64)
        logw = np.empty((x.shape[0], m))
        for k in range(x.shape[0]):
            d = f.x_space_.distance(x[k][None, :], f.X_)  # unfused, every sample
            order = np.argsort(d)[:m]  # full sort
            idx[k] = order
            logw[k] = np.where(d[order] <= f.d_max_, -0.5 * d[order], -np.inf)
        return idx, logw

    def lks_prepared(prep: dict[str, Any], y: np.ndarray) -> np.ndarray:
        yj = f.Y_[prep["idx"]]
        d = f.y_space_.distance(y[:, :, None, :], yj[:, None, :, :])
        return _logsumexp(prep["logw"][:, None, :] - 0.5 * d)

    f.neighbours = neighbours  # type: ignore[method-assign,assignment]
    f.log_kernel_sum_prepared = lks_prepared  # type: ignore[method-assign]


CPU: list[float] = []


def _time(fn: Any, repeat: int) -> tuple[float, Any]:
    """Median wall time of ``repeat`` runs (the median CPU time is appended to ``CPU``)."""
    times, cpu, out = [], [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU.append(median(cpu))
    return median(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pushes", type=int, default=700)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=3, help="runs per timing (median; 64 rollouts: 1 + repeat // 3)")
    ap.add_argument("--naive", action="store_true", help="also time the naive scan (slow)")
    ap.add_argument("--naive-steps", type=int, default=10)
    ap.add_argument("--model", type=Path, default=None,
                    help="load the fitted model from this file, or fit and save it there (the bandwidth "
                         "search stops at a time budget, so fits differ between runs on a loaded machine)")
    ap.add_argument("--profile", action="store_true", help="print where the 64-rollout time goes (fast)")
    args = ap.parse_args()

    train = sliding_episodes(args.pushes, 1, args.steps)
    test = sliding_episodes(64, 2, args.steps)
    fp = np.stack([e.finger_pos for e in test])
    fq = np.stack([e.finger_quat for e in test])
    op = np.stack([e.object_pos[0] for e in test])
    oq = np.stack([e.object_quat[0] for e in test])
    pts = test[0].shape.sample_points(100, 0)
    n_steps = sum(e.n_steps for e in train)
    print(f"data: {args.pushes} pushes, {n_steps} training steps; KDEF-GA quat (defaults: learned bandwidths, "
          "contact term); one core")

    def score(pp: np.ndarray, pq: np.ndarray) -> float:
        e, r = step_errors(np.stack([x.object_pos for x in test]), np.stack([x.object_quat for x in test]),
                           pp, pq, pts)
        return summarise([push_errors(e[k], r[k]) for k in range(len(test))]).E_av_norm

    model: Any  # a fitted KDEF-GA (engine, learned_scales)
    if args.model is not None and args.model.exists():
        model, _meta = load_model(args.model)
        print(f"model: {args.model} (fitted earlier on the same pushes)")
    else:
        t_fit, model = _time(lambda: make_predictor("KDEF-GA", param="quat").fit(train), 1)
        print(f"fit {t_fit:.1f} s (CPU {CPU[-1]:.1f} s)")
        if args.model is not None:
            save_model(args.model, model)
    rows: dict[str, tuple[float, float, float, float, Any]] = {}
    r64 = 1 + args.repeat // 3
    labels = {"numpy": "reference (numpy)", "compiled": "current (compiled)", "fast": "new (fast)"}
    for engine in ("numpy", "compiled", "fast"):
        model.engine = engine
        # compile (or load numba's cache) first; the fast engine's projected tree is made on first use
        model.rollout(fp[:1, :3], fq[:1, :3], op[:1], oq[:1], rng=0)
        t1, _ = _time(lambda: model.rollout(fp[:1], fq[:1], op[:1], oq[:1], rng=0), args.repeat)
        c1 = CPU[-1]
        prof = cProfile.Profile() if (args.profile and engine == "fast") else None
        if prof:
            prof.enable()
        t64, out = _time(lambda: model.rollout(fp, fq, op, oq, rng=0), r64)
        if prof:
            prof.disable()
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(12)
            print(s.getvalue())
        rows[engine] = (t1, c1, t64, CPU[-1], out)
        print(f"[{labels[engine]}] one rollout {t1:.3f} s (CPU {c1:.3f}), 64 rollouts {t64:.2f} s "
              f"(CPU {CPU[-1]:.2f}), E_av_norm(64 test pushes) {score(out[0], out[1]):.4f}", flush=True)
    ref = rows["numpy"][4]
    for engine in ("compiled", "fast"):
        new = rows[engine][4]
        dp = float(np.max(np.abs(ref[0] - new[0])))
        dq = float(np.max(np.abs(ref[1] - new[1])))
        print(f"equality: {engine} vs reference: max |position difference| {dp:.3g} m, max |quaternion "
              f"difference| {dq:.3g} over 64 x {args.steps} steps (same seed)")
    for base in ("numpy", "compiled"):
        for engine in ("compiled", "fast"):
            if engine == base:
                continue
            a, b = rows[base], rows[engine]
            print(f"ratio {base}/{engine}: one rollout {a[0] / b[0]:.2f}x (CPU {a[1] / b[1]:.2f}x), "
                  f"64 rollouts {a[2] / b[2]:.2f}x (CPU {a[3] / b[3]:.2f}x)")
    if args.naive:
        naive = make_predictor("KDEF-GA", param="quat", bandwidth_scales=model.learned_scales(),
                               engine="numpy").fit(train)
        for f in naive.factors_:  # type: ignore[attr-defined]
            _naive(f)
        tn1, _ = _time(lambda: naive.rollout(fp[:1], fq[:1], op[:1], oq[:1], rng=0), 1)
        ns = min(args.naive_steps, args.steps)
        tn64_part, _ = _time(lambda: naive.rollout(fp[:, :ns + 1], fq[:, :ns + 1], op, oq, rng=0), 1)
        tn64 = tn64_part * args.steps / ns
        print(f"[naive]   one rollout {tn1:.2f} s; 64 rollouts {tn64:.1f} s "
              f"(measured {tn64_part:.2f} s on {ns} steps, scaled to {args.steps})")
    print("targets (issue 16): one rollout <= 0.1 s, 64 rollouts <= 2 s (wall times suffer when other jobs "
          "share the cores; CPU times are given in brackets)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
