"""``pushpredict diagnose``: what a learned model is doing, without writing scripts.

::

    pushpredict diagnose --model box.npz --data test.mcap [--json]

Prints, for the model on the bag's pushes:

- one-step behaviour from the recorded states: the error ratio ``sum E / sum R``
  and the median ratio of predicted to true motion on the steps where the
  object moves, how often the prediction there is exactly *no motion*, and the
  effective number of neighbours per kernel factor;
- open-loop rollouts: E_av^norm over all pushes and split into pushes that move
  the object more or less than ``--split`` (default 2 cm), beside ``static``,
  and the finger's penetration into the predicted object (median of each push's
  maximum, the maximum);
- the bandwidth multipliers in use (kernel predictors) and how they were chosen.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

import numpy as np

from pushpredict.evaluation import push_scores, rollout_episodes
from pushpredict_core import diagnostics as dg
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import DEFAULT_FINGER_RADIUS
from pushpredict_core.modelfile import load_model
from pushpredict_core.predictors.base import make_predictor
from pushpredict_data.bags import read_all

MAX_STEPS_LIMIT = 100_000


def register(sub: Any) -> None:
    p = sub.add_parser("diagnose", help="one-step, rollout and penetration diagnostics of a model",
                       description="What a learned model is doing on a bag's pushes.")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, metavar="BAG")
    p.add_argument("--steps", type=int, default=2000, help="recorded steps for the one-step statistics")
    p.add_argument("--split", type=float, default=0.02, help="displacement (m) separating moving from glancing pushes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--allow-other-object", action="store_true", help="diagnose on objects the model was not trained on")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_diagnose)


def _finite(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def run_diagnose(args: argparse.Namespace) -> int:
    if not (1 <= args.steps <= MAX_STEPS_LIMIT):
        raise ValidationError(f"--steps: must be in [1, {MAX_STEPS_LIMIT}], got {args.steps}")
    if not (math.isfinite(args.split) and 0.0 < args.split <= 1.0):
        raise ValidationError(f"--split: must be in (0, 1] m, got {args.split}")
    model, _meta = load_model(args.model)
    episodes = read_all([args.data])
    if not args.allow_other_object:
        episodes = model.check_object(episodes)
    rng = np.random.default_rng(args.seed)
    by_shape: dict[str, list[Any]] = {}
    for e in episodes:
        by_shape.setdefault(e.shape.to_json(), []).append(e)
    one_step = {
        eps[0].object_id: dg.one_step_stats(model, eps, rng, max_steps=args.steps).to_dict()
        for eps in by_shape.values()
    }
    preds = rollout_episodes(model, episodes, np.random.default_rng(args.seed))
    radius = float(getattr(model, "finger_radius", DEFAULT_FINGER_RADIUS))
    split = dg.split_summary(episodes, push_scores(episodes, preds), args.split)
    static = make_predictor("static").fit(episodes[:1])
    static_split = dg.split_summary(episodes, push_scores(episodes, rollout_episodes(static, episodes)), args.split)
    doc: dict[str, Any] = {
        "model": str(args.model),
        "predictor": model.name,
        "episodes": len(episodes),
        "one_step": one_step,
        "rollout": split,
        "static": static_split,
        "penetration_m": dg.rollout_penetration(episodes, preds, radius),
    }
    if hasattr(model, "learned_scales"):
        doc["bandwidths"] = {"mode": getattr(model, "bandwidths", None), "scales": model.learned_scales(),
                             "selection": getattr(model, "selection_", None)}
    if args.json:
        print(json.dumps(_finite(doc)))
        return 0
    print(f"{model.name} on {len(episodes)} pushes of {sorted({e.object_id for e in episodes})}")
    for obj, s in one_step.items():
        neigh = ", ".join(f"{k} {v:.1f}" for k, v in s["effective_neighbours"].items()) or "-"
        print(f"  one step ({obj}, {s['steps']} steps, {s['moving_steps']} moving): error ratio "
              f"{s['error_ratio']:.3f}, predicted/true motion {s['motion_ratio_median']:.3f}, "
              f"zero-motion mode on moving steps {100 * s['zero_mode_share']:.1f} %, "
              f"effective neighbours {neigh}")
    for key in ("all", "moving", "glancing"):
        r, b = split[key], static_split[key]
        label = {"all": "all pushes", "moving": f"moving > {args.split:g} m", "glancing": f"moving <= {args.split:g} m"}
        if r is None:
            print(f"  {label[key]}: none")
            continue
        print(f"  {label[key]} ({r['episodes']}): E_av_norm {r['E_av_norm']:.3f} +- {r['E_av_norm_se']:.3f}, "
              f"E_f_norm {r['E_f_norm']:.3f}  (static {b['E_av_norm']:.3f})")
    pen = doc["penetration_m"]
    print(f"  finger in predicted object: median of push maxima {1000 * pen['median_of_push_max']:.2f} mm, "
          f"max {1000 * pen['max']:.2f} mm, {100 * pen['share_steps_inside']:.1f} % of steps inside")
    if "bandwidths" in doc:
        print(f"  bandwidths: {doc['bandwidths']['mode']}")
        for factor, sc in doc["bandwidths"]["scales"].items():
            print(f"    {factor}: " + ", ".join(f"{k} x{v:.3g}" for k, v in sc.items()))
    return 0
