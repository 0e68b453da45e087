"""Issue 14's accuracy figures: box pushes on the rig, scored on exact poses, every variant beside the baselines.

    .venv/bin/python scripts/accuracy_box.py [--out out/accuracy] [--train 400] [--test 80] [--jobs 2]

For the clean world (no per-trial variation, no observation noise) and the default world
(variation, tracker-like noise), simulates ``--train`` training and ``--test`` test box pushes
(forward, the rig's protocol with its yaw jitter; cached in ``--out``), trains

- ``KDEF-GA quat`` as in the paper (rule-of-thumb bandwidths, no contact term),
- the same with learned bandwidths only, with the contact constraint only, and with both (LB+C),
  LB+C also with every penetration of the finger resolved (``finger_slack=0``, the rule before
  2026-12-25) and with none resolved (``finger_slack=0.1``),
- ``physics`` (the tuned PyBullet baseline), ``static`` and ``attached``,

and prints a markdown table of E_av^norm ± standard error over all test pushes, over those
that move the box more than 3 cm and over the rest, and the median of each push's maximum
finger penetration into the predicted box.  The same numbers go to ``<out>/accuracy.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pushpredict.evaluation import push_scores, rollout_episodes  # noqa: E402
from pushpredict_core import diagnostics as dg  # noqa: E402
from pushpredict_core.predictors.base import make_predictor  # noqa: E402
from pushpredict_data.bags import read_all  # noqa: E402

CLEAN_WORLD = """noise: {model: none}
objects:
  box:
    variation: {friction_rel: 0.0, mass_rel: 0.0, com_std: 0.0}
"""
KDE = {"param": "quat"}
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "KDEF-GA quat (paper)": ("KDEF-GA", {**KDE, "bandwidths": "rule-of-thumb", "contact_constraint": False}),
    "KDEF-GA quat, learned bandwidths": ("KDEF-GA", {**KDE, "contact_constraint": False}),
    "KDEF-GA quat, contact constraint": ("KDEF-GA", {**KDE, "bandwidths": "rule-of-thumb"}),
    "KDEF-GA quat LB+C, slack 0 (before)": ("KDEF-GA", {**KDE, "finger_slack": 0.0}),
    "KDEF-GA quat LB+C, no resolution": ("KDEF-GA", {**KDE, "finger_slack": 0.1}),
    "KDEF-GA quat LB+C (default)": ("KDEF-GA", {**KDE}),
    "physics": ("physics", {}),
    "static": ("static", {}),
    "attached": ("attached", {}),
}


def simulate(out: Path, name: str, pushes: int, seed: int, world: Path | None, jobs: int) -> Path:
    path = out / f"{name}.mcap"
    if not path.exists():
        cmd = [sys.executable, "-m", "pushpredict.cli", "simulate", "--object", "box", "--pushes", str(pushes),
               "--seed", str(seed), "--jobs", str(jobs), "--out", str(path)]
        if world is not None:
            cmd += ["--world", str(world)]
        subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/accuracy")
    ap.add_argument("--train", type=int, default=400)
    ap.add_argument("--test", type=int, default=80)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--budget", type=float, default=1200.0,
                    help="bandwidth selection time limit (s); the evaluation count bounds it first")
    ap.add_argument("--only", nargs="*", help="variants to run (labels as in the table)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    clean = out / "clean.yaml"
    clean.write_text(CLEAN_WORLD)
    results: dict[str, Any] = {}
    for world_name, world in (("clean", clean), ("default", None)):
        train = read_all([simulate(out, f"{world_name}-train", args.train, 11, world, args.jobs)])
        test = read_all([simulate(out, f"{world_name}-test", args.test, 99, world, args.jobs)])
        for label, (name, settings) in VARIANTS.items():
            if args.only and label not in args.only:
                continue
            s = dict(settings)
            if name == "KDEF-GA":
                s["selection_budget"] = args.budget
            t0 = time.perf_counter()
            model = make_predictor(name, **s).fit(train)
            fit_s = time.perf_counter() - t0
            preds = rollout_episodes(model, test, np.random.default_rng(0))
            split = dg.split_summary(test, push_scores(test, preds), 0.03)
            pen = dg.rollout_penetration(test, preds, 0.015)
            results[f"{world_name}/{label}"] = {"split": split, "penetration_m": pen, "fit_s": fit_s,
                                                "selection": getattr(model, "selection_", None)}
            r = split
            print(f"{world_name:8s} {label:36s} all {r['all']['E_av_norm']:.3f} +- {r['all']['E_av_norm_se']:.3f}  "
                  f"moving {r['moving']['E_av_norm']:.3f}  rest {r['glancing']['E_av_norm']:.3f}  "
                  f"pen {1000 * pen['median_of_push_max']:.2f} mm  fit {fit_s:.0f} s", flush=True)
    (out / "accuracy.json").write_text(json.dumps(results, indent=1, default=float))
    print()
    print("| world | predictor | all pushes | moving > 3 cm | the rest | penetration (median of push max) |")
    print("|---|---|---|---|---|---|")
    for key, r in results.items():
        w, label = key.split("/", 1)
        sp = r["split"]
        cells = [f"{sp[k]['E_av_norm']:.3f} ± {sp[k]['E_av_norm_se']:.3f} ({sp[k]['episodes']})" if sp[k] else "-"
                 for k in ("all", "moving", "glancing")]
        print(f"| {w} | {label} | {' | '.join(cells)} | {1000 * r['penetration_m']['median_of_push_max']:.2f} mm |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
