"""The hybrid's ``resync_tol`` measured on a MuJoCo reality (issue 19): how far the prediction may drift
from the engine's own object before the engine is put back on it.

    .venv/bin/python scripts/hybrid_resync.py [--out out/hybrid-resync] [--objects cylinder box]
        [--train 20 40] [--test 10] [--tols 0 0.002 0.005 0.01]

Per object: ``--train`` training and ``--test`` test forward pushes simulated by MuJoCo (cached in
``--out``), ``physics`` (PyBullet, quick grid) and ``HYBRID-KDEF-GA`` (quat, learned bandwidths,
contact term) fitted once; the hybrid's test pushes are rolled out with each tolerance (the fit does
not depend on it).  Prints E_av^norm +- standard error on exact poses and the paired difference of
each tolerance from tolerance 0 (the engine put back on every corrected step) and from ``physics``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pushpredict.evaluation import push_scores, rollout_episodes  # noqa: E402
from pushpredict_core.predictors.base import make_predictor  # noqa: E402
from pushpredict_data.bags import read_all, write_episodes  # noqa: E402


def dataset(out: Path, obj: str, n: int, seed: int) -> list:
    path = out / f"{obj}-{n}-{seed}.mcap"
    if not path.exists():
        from rig_sim.dataset import simulate_pushes

        write_episodes(path, simulate_pushes(obj, "forward", n, seed, engine="mujoco", progress=True))
    return read_all([path])


def scores(model, test) -> np.ndarray:
    preds = rollout_episodes(model, test, np.random.default_rng(0))
    return np.array([s.e_av_norm for s in push_scores(test, preds)])


def paired(a: np.ndarray, b: np.ndarray) -> str:
    d = a - b
    se = d.std(ddof=1) / np.sqrt(len(d))
    return f"{d.mean():+.3f} ± {se:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/hybrid-resync")
    ap.add_argument("--objects", nargs="+", default=["cylinder", "box"])
    ap.add_argument("--train", nargs="+", type=int, default=[20, 40])
    ap.add_argument("--test", type=int, default=10)
    ap.add_argument("--tols", nargs="+", type=float, default=[0.0, 0.002, 0.005, 0.01])
    ap.add_argument("--budget", type=float, default=60.0, help="bandwidth selection budget (s)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for obj, n_train in zip(args.objects, args.train, strict=True):
        train = dataset(out, obj, n_train, 501)
        test = dataset(out, obj, args.test, 502)
        t0 = time.perf_counter()
        phys = make_predictor("physics", grid="quick", tune_episodes=4).fit(train)
        e_phys = scores(phys, test)
        hyb = make_predictor("HYBRID-KDEF-GA", param="quat", grid="quick", tune_episodes=4,
                             selection_budget=args.budget).fit(train)
        print(f"{obj}: fitted in {time.perf_counter() - t0:.0f} s; physics {e_phys.mean():.3f}", flush=True)
        base = None
        for tol in args.tols:
            hyb.resync_tol = tol
            t1 = time.perf_counter()
            e = scores(hyb, test)
            base = e if base is None else base
            row = {"object": obj, "train": n_train, "test": len(test), "resync_tol": tol,
                   "e_av_norm": float(e.mean()), "se": float(e.std(ddof=1) / np.sqrt(len(e))),
                   "vs_tol0": paired(e, base), "vs_physics": paired(e, e_phys), "physics": float(e_phys.mean()),
                   "rollout_s": (time.perf_counter() - t1) / len(test)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    (out / "resync.json").write_text(json.dumps(rows, indent=1))
    print("\n| object (train/test) | resync_tol | HYBRID E_av^norm | − tol 0 (paired) | − physics (paired) | physics |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['object']} ({r['train']}/{r['test']}) | {1000 * r['resync_tol']:.0f} mm | {r['e_av_norm']:.3f} ± "
              f"{r['se']:.3f} | {r['vs_tol0']} | {r['vs_physics']} | {r['physics']:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
