"""The hybrid on the real MIT pushes: per-shape k-fold (R1-like) and leave one shape out (R2-like).

A cheaper stand-in for ``pushpredict experiment R1`` (whose 40 hybrid cells each choose their own
bandwidths): per shape of ``bags/mit-abs-sample.mcap``, ``--folds``-fold cross-validation; and for
each shape a model trained on the other three shapes' pushes and tested on it.  Variants:
``physics`` (quick grid, 4 tuning pushes), ``HYBRID-KDEF-GA`` and ``KDEF-GA`` (quat, learned
bandwidths within ``--budget`` s, contact constraint; the quick profile's kernel settings),
``static``; the kernel models get the data's finger radius, as the experiment runner sets it.
Scored against the observed poses (real data), E_av^norm per push; prints the means
and the paired differences hybrid minus each other variant with their standard errors, and
writes everything to ``--out`` (JSON).

``--variants`` runs a subset (comma-separated labels; ``static`` is always run); the label
``HYBRID-KDEF-GA gain auto`` is the hybrid with ``gain`` and ``resync_tol`` chosen on held-out
training pushes (docs/learners.md).  Every hybrid row gets its paired differences from the others.

Run: nice -n 10 .venv/bin/python scripts/hybrid_mit.py [--folds 3] [--budget 20] [--out out/hybrid-mit.json]
    [--variants "physics,HYBRID-KDEF-GA,HYBRID-KDEF-GA gain auto,KDEF-GA LB+C,static"]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from pushpredict.evaluation import data_finger_radius, push_scores, rollout_episodes
from pushpredict_core.predictors.base import make_predictor
from pushpredict_data.bags import read_episodes

KERNEL = {"param": "quat", "m_max": 50, "population": 16, "generations": 10, "bandwidths": "learned",
          "contact_constraint": True}
PHYSICS = {"grid": "quick", "tune_episodes": 4}


def variants(budget: float) -> dict[str, tuple[str, dict[str, Any]]]:
    k = {**KERNEL, "selection_budget": budget}
    return {"physics": ("physics", PHYSICS), "HYBRID-KDEF-GA": ("HYBRID-KDEF-GA", {**k, **PHYSICS}),
            "HYBRID-KDEF-GA gain auto": ("HYBRID-KDEF-GA", {**k, **PHYSICS, "gain": "auto", "resync_tol": "auto"}),
            "KDEF-GA LB+C": ("KDEF-GA", k), "static": ("static", {})}


def scores(model: Any, test: list[Any], seed: int) -> list[float]:
    preds = [(p, q) for p, q, _c in rollout_episodes(model, test, seed)]
    return [float(s.e_av_norm) for s in push_scores(test, preds, n_points=100, seed=seed)]


def paired(a: list[float], b: list[float]) -> tuple[float, float]:
    d = np.asarray(a) - np.asarray(b)
    return float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else math.inf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--bag", default="bags/mit-abs-sample.mcap")
    ap.add_argument("--folds", type=int, default=3)
    ap.add_argument("--budget", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/hybrid-mit.json")
    ap.add_argument("--variants", default="physics,HYBRID-KDEF-GA,KDEF-GA LB+C,static")
    args = ap.parse_args()
    eps = read_episodes(args.bag)
    shapes = sorted({e.object_id for e in eps})
    every = variants(args.budget)
    wanted = {x.strip() for x in args.variants.split(",") if x.strip()} | {"static"}
    unknown = sorted(wanted - set(every))
    if unknown:
        ap.error(f"unknown variants {unknown} (known: {sorted(every)})")
    vs = {k: v for k, v in every.items() if k in wanted}
    radius = data_finger_radius(eps)  # the MIT pusher (4.7 mm), as the runner and the CLI set it
    if radius is not None:
        for name, s in vs.values():
            if name != "physics" and name != "static":
                s["finger_radius"] = radius
    res: dict[str, dict[str, list[float]]] = {"R1": {v: [] for v in vs}, "R2": {v: [] for v in vs}}
    per_shape: dict[str, dict[str, list[float]]] = {}
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    for shape in shapes:
        mine = [e for e in eps if e.object_id == shape]
        order = rng.permutation(len(mine))
        folds = np.array_split(order, args.folds)
        per_shape[shape] = {v: [] for v in vs}
        for k, test_idx in enumerate(folds):
            train = [mine[i] for i in order if i not in set(test_idx)]
            test = [mine[i] for i in test_idx]
            for label, (name, s) in vs.items():
                m = make_predictor(name, **s).fit(train)
                sc = scores(m, test, args.seed)
                res["R1"][label] += sc
                per_shape[shape][label] += sc
            print(f"[R1] {shape} fold {k}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
            dump(args.out, vars(args), res, per_shape, vs)
        others = [e for e in eps if e.object_id != shape]
        for label, (name, s) in vs.items():
            m = make_predictor(name, **s).fit(others)  # rollout_episodes predicts for the held-out shape
            res["R2"][label] += scores(m, mine, args.seed)
        print(f"[R2] held out {shape}: done ({time.perf_counter() - t0:.0f} s)", flush=True)
        dump(args.out, vars(args), res, per_shape, vs)
    print(json.dumps(dump(args.out, vars(args), res, per_shape, vs), indent=1))


def dump(out: str, settings: dict[str, Any], res: dict[str, dict[str, list[float]]],
         per_shape: dict[str, dict[str, list[float]]], vs: dict[str, Any]) -> dict[str, Any]:
    """Write the results so far (means, paired differences, per push) to ``out``; returns the summary."""
    summary: dict[str, Any] = {}
    for exp, by in res.items():
        if not by["static"]:
            continue
        summary[exp] = {v: {"mean": float(np.mean(x)), "se": float(np.std(x, ddof=1) / math.sqrt(len(x))), "n": len(x)}
                        for v, x in by.items()}
        for h in (x for x in vs if x.startswith("HYBRID")):
            for v in vs:
                if v != h and len(by[h]) == len(by[v]):
                    d, se = paired(by[h], by[v])
                    summary[exp][f"{h} - {v}"] = {"diff": d, "se": se}
    summary["R1 per shape"] = {sh: {v: float(np.mean(x)) for v, x in d.items() if x} for sh, d in per_shape.items()}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps({"settings": settings, "summary": summary, "per_push": res}, indent=1))
    return summary


if __name__ == "__main__":
    main()
