"""The hybrid's ``resync_tol`` and correction ``gain`` measured on a MuJoCo reality (issue 19): how far the
prediction may drift from the engine's own object before the engine is put back on it, and how much of the
learned residual to apply.

    .venv/bin/python scripts/hybrid_resync.py [--out out/hybrid-resync] [--objects cylinder box]
        [--train 20 40] [--test 10] [--tols 0 0.002 0.005 0.01]
    .venv/bin/python scripts/hybrid_resync.py --mode gain --out out/hybrid-gain [--objects cylinder box]
        [--train 20 40] [--test 10] [--states observed exact smoothed] [--smoothing 9]

``--mode gain``: per object ``physics`` once, then per kind of training states one ``HYBRID-KDEF-GA`` with
``gain="auto"`` and ``resync_tol="auto"`` (chosen on held-out training pushes, ``--gain-folds`` /
``--gain-pushes``), its engine fixed to the ``physics`` fit's tuned values (the same engine in every row).
Training states: ``observed`` (the recorded, noisy poses), ``exact`` (the simulator's exact poses put in
their place: a diagnostic, real data have none) or ``smoothed`` (``state_smoothing=--smoothing``).  Each
fit's test pushes are rolled out with the chosen values (``auto``), with the old defaults (``old``: gain 1,
resync_tol 0) and with each ``--test-gains`` value (resync_tol 0).  Rows and per-push scores go to
``gain-<states>.json`` after every row; the paired differences are against ``physics``, the same fit's ``old`` row,
and the ``old`` row trained on observed states.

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
from dataclasses import replace
from pathlib import Path
from typing import Any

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


def gain_mode(args: argparse.Namespace, out: Path) -> int:
    """``--mode gain`` (module docstring)."""
    rows: list[dict[str, Any]] = []
    path = out / f"gain-{'-'.join(args.states)}.json"
    for obj, n_train in zip(args.objects, args.train, strict=True):
        train = dataset(out, obj, n_train, 501)
        test = dataset(out, obj, args.test, 502)
        t0 = time.perf_counter()
        phys: Any = make_predictor("physics", grid="quick", tune_episodes=4).fit(train)
        e_phys = scores(phys, test)
        print(f"{obj}: physics fitted in {time.perf_counter() - t0:.0f} s, tuned {phys.tuned_}, "
              f"E_av^norm {e_phys.mean():.3f}", flush=True)
        rows.append({"object": obj, "train": n_train, "test": len(test), "states": "-", "config": "physics",
                     "e_av_norm": float(e_phys.mean()), "se": float(e_phys.std(ddof=1) / np.sqrt(len(e_phys))),
                     "per_push": e_phys.tolist()})
        engine = {k: [v] for k, v in phys.tuned_.items()}  # the physics fit's engine, fixed
        old_observed = None
        for states in args.states:
            eps = train
            if states == "exact":
                eps = [replace(e, object_pos=e.object_pos_exact, object_quat=e.object_quat_exact) for e in train]
            t1 = time.perf_counter()
            hyb: Any = make_predictor("HYBRID-KDEF-GA", param="quat", grid="quick", tune_episodes=4, **engine,
                                 selection_budget=args.budget, gain="auto", resync_tol="auto",
                                 gain_folds=args.gain_folds, gain_pushes=args.gain_pushes,
                                 state_smoothing=args.smoothing if states == "smoothed" else 0).fit(eps)
            corr = hyb.correction_summary()
            print(f"{obj} [{states}]: fitted in {time.perf_counter() - t1:.0f} s (choice "
                  f"{corr['selection']['seconds']:.0f} s), gain {corr['gain']:g}, resync_tol "
                  f"{1e3 * corr['resync_tol']:g} mm; held-out: "
                  + ", ".join(f"{s['gain']:g}/{1e3 * s['resync_tol']:g}mm {s['e_av_norm']:.3f}"
                              for s in corr["selection"]["scores"]), flush=True)
            configs = [("auto", "auto", "auto"), ("old", 1.0, 0.0), *((f"gain {g:g}", g, 0.0) for g in args.test_gains)]
            old = None
            for label, g, tol in configs:
                hyb.gain, hyb.resync_tol = g, tol
                t2 = time.perf_counter()
                e = scores(hyb, test)
                if label == "old":
                    old = e
                    old_observed = e if states == "observed" else old_observed
                row = {"object": obj, "train": n_train, "test": len(test), "states": states, "config": label,
                       "gain": hyb.gain_in_use(), "resync_tol": hyb.resync_tol_in_use(),
                       "e_av_norm": float(e.mean()), "se": float(e.std(ddof=1) / np.sqrt(len(e))),
                       "vs_physics": paired(e, e_phys), "per_push": e.tolist(), "selection": corr["selection"],
                       "rollout_s": (time.perf_counter() - t2) / len(test)}
                rows.append(row)
                path.write_text(json.dumps(rows, indent=1))
                print(json.dumps({k: v for k, v in row.items() if k not in ("selection", "per_push")}), flush=True)
            for r in rows:
                if r["object"] == obj and r["states"] == states and old is not None:
                    r["vs_old"] = paired(np.array(r["per_push"]), old)
                    if old_observed is not None:
                        r["vs_old_observed"] = paired(np.array(r["per_push"]), old_observed)
            path.write_text(json.dumps(rows, indent=1))
    print("\n| object (train/test) | training states | config | gain | resync_tol | E_av^norm | − physics | − old "
          "(same fit) | − old (observed) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["config"] == "physics":
            print(f"| {r['object']} ({r['train']}/{r['test']}) | - | physics | - | - | {r['e_av_norm']:.3f} ± "
                  f"{r['se']:.3f} | | | |")
            continue
        print(f"| {r['object']} ({r['train']}/{r['test']}) | {r['states']} | {r['config']} | {r['gain']:g} | "
              f"{1e3 * r['resync_tol']:g} mm | {r['e_av_norm']:.3f} ± {r['se']:.3f} | {r['vs_physics']} | "
              f"{r.get('vs_old', '')} | {r.get('vs_old_observed', '')} |")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/hybrid-resync")
    ap.add_argument("--objects", nargs="+", default=["cylinder", "box"])
    ap.add_argument("--train", nargs="+", type=int, default=[20, 40])
    ap.add_argument("--test", type=int, default=10)
    ap.add_argument("--tols", nargs="+", type=float, default=[0.0, 0.002, 0.005, 0.01])
    ap.add_argument("--budget", type=float, default=60.0, help="bandwidth selection budget (s)")
    ap.add_argument("--mode", choices=("tols", "gain"), default="tols")
    ap.add_argument("--states", nargs="+", choices=("observed", "exact", "smoothed"), default=["observed"])
    ap.add_argument("--smoothing", type=int, default=9, help="state_smoothing window of --states smoothed")
    ap.add_argument("--gain-folds", type=int, default=3)
    ap.add_argument("--gain-pushes", type=int, default=10)
    ap.add_argument("--test-gains", nargs="*", type=float, default=[])
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.mode == "gain":
        return gain_mode(args, out)
    rows = []
    for obj, n_train in zip(args.objects, args.train, strict=True):
        train = dataset(out, obj, n_train, 501)
        test = dataset(out, obj, args.test, 502)
        t0 = time.perf_counter()
        phys = make_predictor("physics", grid="quick", tune_episodes=4).fit(train)
        e_phys = scores(phys, test)
        hyb: Any = make_predictor("HYBRID-KDEF-GA", param="quat", grid="quick", tune_episodes=4,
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
