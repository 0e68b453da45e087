"""Benchmark of pushpredict_core.lwpr.LWPR training and of the LWPR-G predictor.

Prints medians over repeats and, for each case, the ratio to a named baseline
measured in the same run. Every time is given twice, wall clock
(``time.perf_counter``) and CPU time of this process (``time.process_time``),
because the machine may be shared.

* Engines: each case is trained with the compiled engine (default,
  ``pushpredict_core.compiled_lwpr``) and with the numpy reference
  (``LWPR._engine = "numpy"``) on the same data in the same order: seconds per
  epoch of each, the ratio numpy / compiled, and how far the two models are
  apart (RFs per output, largest prediction difference).
* ``cross 2-D``: the 2-D cross function (500 points, init_D 50 I, init_alpha
  250, w_gen 0.2, full metric with meta learning): seconds per epoch and RFs.
  Also the older baseline of the numpy engine: the SAME update rules applied
  receptive field by receptive field in a Python loop (``LWPR._loop_rfs =
  True``), measured on the first points of a fresh model.
* ``push-like``: an 18-input, 6-output synthetic map whose inputs lie near a
  4-D manifold (as push inputs do: a push has few degrees of freedom),
  normalised by their standard deviations, init_D 0.5, w_gen 0.2, diagonal
  metric (the LWPR predictors' configuration): seconds per epoch of ``--n``
  points and RFs.
* ``LWPR-G`` on simulated rig pushes (``rig_sim``, box, forward;
  ``--pushes``, default 140, about 20,000 steps; ``--pushes 700`` gives about
  100,000 steps): training time with both engines, RFs per output, and the
  open-loop rollout time of 10 pushes of 150 steps (baseline: the ``attached``
  predictor's rollout of the same pushes). Skipped with ``--no-rig`` (PyBullet
  needed); ``--rig-only`` runs only this case, ``--ground-truth`` uses exact
  poses instead of the simulated tracker's, ``--jobs`` simulator processes.

Run on one core (as the other benches): ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
.venv/bin/python bench/bench_lwpr.py [--repeats 3] [--numpy-repeats 3] [--n 20000]
[--pushes 140]``. Training does not use BLAS, but LWPR's predictions do (small matrix
products): on the loaded 2-core machine two OpenBLAS threads made the LWPR-G rollout about
10x slower than one.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

from pushpredict_core.lwpr import LWPR

ENGINES = ("compiled", "numpy")


def cross(X: np.ndarray) -> np.ndarray:
    x1, x2 = X[:, 0], X[:, 1]
    return np.maximum.reduce(
        [np.exp(-10 * x1**2), np.exp(-50 * x2**2), 1.25 * np.exp(-5 * (x1**2 + x2**2))]
    )


def push_like(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """18 inputs near a 4-D manifold (finger/object poses of a push), 6 outputs (object motion)."""
    Z = rng.uniform(-1, 1, (n, 4))
    A = rng.standard_normal((4, 18))
    X = np.tanh(Z @ A) + 0.01 * rng.standard_normal((n, 18))
    W = rng.standard_normal((4, 6)) / 2.0
    Y = np.tanh(Z @ W) + 0.3 * np.sin(2.0 * Z[:, :1]) * Z[:, 1:2]
    Y += 0.02 * rng.standard_normal((n, 6))
    return X, Y


@contextmanager
def lwpr_engine(engine: str) -> Iterator[None]:
    """Make every LWPR model built inside use ``engine`` (for the predictors, which build their own)."""
    old = LWPR._engine
    LWPR._engine = engine
    try:
        yield
    finally:
        LWPR._engine = old


def time_epochs(make: Callable[[], LWPR], X: np.ndarray, Y: np.ndarray, epochs: int,
                engine: str = "compiled", loop: bool = False) -> tuple[float, float, LWPR]:
    """Wall and CPU seconds per epoch (medians over epochs) and the trained model."""
    model = make()
    model._engine = engine
    model._loop_rfs = loop
    walls, cpus = [], []
    for _ in range(epochs):
        t0, c0 = time.perf_counter(), time.process_time()
        model.partial_fit(X, Y)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus)), model


def warm_up() -> None:
    """Load (or, the first time, compile and cache) the numba kernels; report how long it took."""
    t0, c0 = time.perf_counter(), time.process_time()
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (20, 2))
    for diag in (True, False):
        LWPR(init_D=20.0, diag_only=diag).fit(X, X[:, 0])
    print(f"compiled engine ready in {time.perf_counter() - t0:.1f} s wall, "
          f"{time.process_time() - c0:.1f} s CPU (numba cache load, or compile on the first run)")


def compare_models(a: LWPR, b: LWPR, X: np.ndarray) -> str:
    same = np.array_equal(a.n_rfs_, b.n_rfs_) and np.array_equal(a.n_pruned_, b.n_pruned_)
    diff = float(np.max(np.abs(a.predict(X) - b.predict(X)))) if same else float("nan")
    return (f"RFs per output {'equal' if same else 'DIFFER'} "
            f"({a.n_rfs_.tolist()} / {b.n_rfs_.tolist()}), largest prediction difference {diff:.1e}")


def bench_case(name: str, make: Callable[[], LWPR], X: np.ndarray, Y: np.ndarray, *, epochs: int,
               repeats: int, numpy_repeats: int, loop_prefix: int = 0) -> None:
    times: dict[str, list[tuple[float, float]]] = {e: [] for e in ENGINES}
    models: dict[str, LWPR] = {}
    rfs = []
    for r in range(max(repeats, numpy_repeats)):
        for engine in ENGINES:
            if r < (repeats if engine == "compiled" else numpy_repeats):
                wall, cpu, models[engine] = time_epochs(make, X, Y, epochs, engine)
                times[engine].append((wall, cpu))
        rfs.append(int(models["compiled"].n_rfs_.sum()))
    med = {e: np.median(np.array(times[e]), axis=0) for e in ENGINES}
    n_out = Y.reshape(len(Y), -1).shape[1]
    print(f"{name}: {len(X)} points, {n_out} outputs, {epochs} epoch(s), "
          f"{int(np.median(rfs))} RFs in total after them")
    for engine in ENGINES:
        wall, cpu = med[engine]
        print(f"  {engine:8s}: {wall:7.3g} s/epoch wall, {cpu:7.3g} s/epoch CPU (median of "
              f"{len(times[engine])} runs x {epochs} epochs), {cpu / len(X) * 1e3:.3f} ms CPU/point")
    ratio_wall = med["numpy"][0] / med["compiled"][0]
    ratio_cpu = med["numpy"][1] / med["compiled"][1]
    print(f"  numpy / compiled: {ratio_wall:.1f}x wall, {ratio_cpu:.1f}x CPU")
    print(f"  models: {compare_models(models['numpy'], models['compiled'], X)}")
    if loop_prefix:
        base = []
        for _ in range(repeats):
            t_loop = time_epochs(make, X[:loop_prefix], Y[:loop_prefix], 1, "numpy", loop=True)[1]
            t_vec = time_epochs(make, X[:loop_prefix], Y[:loop_prefix], 1, "numpy")[1]
            base.append(t_loop / t_vec)
        print(f"  numpy engine: per-RF Python loop / vectorised (CPU, first epoch, first {loop_prefix} "
              f"points): {np.median(base):.1f}x")


def bench_rig(n_pushes: int, repeats: int, numpy_repeats: int, ground_truth: bool, jobs: int) -> None:
    from pushpredict_core.predictors import make_predictor
    from pushpredict_core.predictors.lwpr import LWPRG
    from rig_sim.dataset import simulate_pushes  # needs PyBullet

    t0 = time.perf_counter()
    eps = simulate_pushes("box", "forward", n_pushes + 10, 0, jobs=jobs, ground_truth=ground_truth)
    t_sim = time.perf_counter() - t0
    train, test = eps[:n_pushes], eps[n_pushes:]
    steps = sum(e.n_steps for e in train)
    kind = "exact poses" if ground_truth else "tracked poses"
    print(f"LWPR-G on rig_sim box forward pushes ({kind}): {n_pushes} pushes, {steps} steps "
          f"(simulated in {t_sim:.0f} s), init_D 0.5 (normalised inputs), w_gen 0.2, 1 epoch")
    fits: dict[str, list[tuple[float, float]]] = {e: [] for e in ENGINES}
    models: dict[str, LWPRG] = {}
    for r in range(max(repeats, numpy_repeats)):
        for engine in ENGINES:
            if r < (repeats if engine == "compiled" else numpy_repeats):
                with lwpr_engine(engine):
                    t0, c0 = time.perf_counter(), time.process_time()
                    models[engine] = LWPRG(init_D=0.5, w_gen=0.2).fit(train)
                    fits[engine].append((time.perf_counter() - t0, time.process_time() - c0))
    med = {e: np.median(np.array(fits[e]), axis=0) for e in ENGINES}
    for engine in ENGINES:
        wall, cpu = med[engine]
        print(f"  training, {engine:8s}: {wall:7.1f} s wall, {cpu:7.1f} s CPU (median of "
              f"{len(fits[engine])}), {cpu / steps * 1e3:.3f} ms CPU/step")
    print(f"  numpy / compiled: {med['numpy'][0] / med['compiled'][0]:.1f}x wall, "
          f"{med['numpy'][1] / med['compiled'][1]:.1f}x CPU")
    model = models["compiled"]
    args = (np.stack([e.finger_pos for e in test]), np.stack([e.finger_quat for e in test]),
            np.stack([e.object_pos[0] for e in test]), np.stack([e.object_quat[0] for e in test]))
    Xt, _ = model._samples(test)
    print(f"  models: {compare_models(models['numpy'].model_, model.model_, Xt)}")
    pa = models["numpy"].rollout(*args, rng=0)[0]
    pb = model.rollout(*args, rng=0)[0]
    print(f"  rollouts of the {len(test)} test pushes: largest position difference between the "
          f"engines' models {np.max(np.abs(pa - pb)):.1e} m")
    attached = make_predictor("attached").fit(train)
    t_roll, t_att = [], []
    for _ in range(max(3, repeats)):
        c0 = time.process_time()
        model.rollout(*args, rng=0)
        t_roll.append(time.process_time() - c0)
        c0 = time.process_time()
        attached.rollout(*args, rng=0)
        t_att.append(time.process_time() - c0)
    print(f"  RFs per output {model.n_rfs_.tolist()}; rollout of {len(test)} pushes x "
          f"{test[0].n_steps} steps: {np.median(t_roll):.2f} s CPU; baseline 'attached' rollout "
          f"{np.median(t_att):.2f} s CPU; ratio {np.median(t_roll) / np.median(t_att):.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3, help="runs of the compiled engine")
    ap.add_argument("--numpy-repeats", type=int, default=None,
                    help="runs of the numpy engine (default: --repeats)")
    ap.add_argument("--n", type=int, default=20000, help="push-like points")
    ap.add_argument("--pushes", type=int, default=140, help="rig pushes for LWPR-G")
    ap.add_argument("--jobs", type=int, default=1, help="simulator processes for the rig pushes")
    ap.add_argument("--no-rig", action="store_true", help="skip the rig_sim LWPR-G case")
    ap.add_argument("--ground-truth", action="store_true", help="rig pushes without tracker noise")
    ap.add_argument("--rig-only", action="store_true", help="only the rig_sim LWPR-G case")
    args = ap.parse_args()
    numpy_repeats = args.repeats if args.numpy_repeats is None else args.numpy_repeats
    threads = {k: os.environ.get(k, "unset") for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    print("threads:", ", ".join(f"{k}={v}" for k, v in threads.items()))
    warm_up()
    if args.rig_only:
        bench_rig(args.pushes, args.repeats, numpy_repeats, args.ground_truth, args.jobs)
        return
    rng = np.random.default_rng(0)

    X = rng.uniform(-1, 1, (500, 2))
    y = cross(X) + rng.uniform(-0.05, 0.05, 500)
    bench_case(
        "cross 2-D",
        lambda: LWPR(init_D=50.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=True),
        X, y, epochs=5, repeats=args.repeats, numpy_repeats=numpy_repeats, loop_prefix=500,
    )
    Xp, Yp = push_like(args.n, rng)
    bench_case(
        "push-like 18-in 6-out (4-D manifold)",
        lambda: LWPR(init_D=0.5, w_gen=0.2, norm_in=Xp.std(axis=0), norm_out=Yp.std(axis=0)),
        Xp, Yp, epochs=1, repeats=args.repeats, numpy_repeats=numpy_repeats,
    )
    if not args.no_rig:
        bench_rig(args.pushes, args.repeats, numpy_repeats, args.ground_truth, args.jobs)


if __name__ == "__main__":
    main()
