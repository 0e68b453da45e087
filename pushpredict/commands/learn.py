"""``pushpredict train``, ``predict`` and ``evaluate``: learned forward models on the command line.

::

    pushpredict train --predictor KDEF-GA --param quat --H 0.5 --seed 0 --data train.mcap --out box.npz
    pushpredict predict --model box.npz --data test.mcap --json
    pushpredict evaluate --model box.npz --data test.mcap --json

``evaluate`` prints the paper's measures (Section IX-C) of the model's
open-loop rollouts and, for comparison, of the ``static`` and ``attached``
baselines on the same episodes.  Rollouts start from the first observed object
pose; they are scored against the exact object poses of simulated bags (real
bags: the observed ones; ``--ground-truth observed`` always uses the observed
ones), and the output names which (``ground_truth``).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from pushpredict.evaluation import TRUTHS, data_finger_radius, ground_truth_of, push_scores, rollout_episodes
from pushpredict_core.diagnostics import penetration_depths, rollout_penetration
from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import DEFAULT_FINGER_RADIUS
from pushpredict_core.metrics import DEFAULT_POINTS, summarise
from pushpredict_core.modelfile import episodes_digest, load_model, save_model
from pushpredict_core.predictors.base import Predictor, available_predictors, get_predictor_class, make_predictor
from pushpredict_data.bags import read_all
from pushpredict_data.outputs import check_model_output, sigterm_as_interrupt


def register(sub: Any) -> None:
    names = available_predictors()
    p = sub.add_parser("train", help="learn a forward model from bags", description="Learn a forward model.")
    p.add_argument("--predictor", required=True, choices=names, help="predictor name")
    p.add_argument("--param", choices=("euler", "quat", "vmf"), help="SO(3) parameterisation (kernel predictors)")
    p.add_argument("--H", type=float, help="bandwidth meta-parameter H (> 0)")
    p.add_argument("--m-max", type=int, dest="m_max", help="most relevant samples per query")
    p.add_argument("--finger-radius", type=float, dest="finger_radius", help="finger-tip sphere radius (m)")
    p.add_argument("--bandwidths", choices=("learned", "rule-of-thumb"),
                   help="kernel predictors: chosen on held-out pushes (default) or the paper's rule of thumb")
    p.add_argument("--selection-budget", type=float, dest="selection_budget",
                   help="kernel predictors: time limit of the bandwidth selection (s, default 120)")
    p.add_argument("--contact-constraint", choices=("on", "off"), dest="contact_constraint",
                   help="kernel predictors: penalise and resolve finger/table penetration (default on; off = paper)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="any other setting")
    p.add_argument("--seed", type=int, default=0, help="seed stored in the model for predictions")
    p.add_argument("--data", nargs="+", required=True, metavar="BAG", help="training bags")
    p.add_argument("--out", required=True, metavar="MODEL", help="model file to write (.npz)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run_train)

    p = sub.add_parser("predict", help="predict pushes open loop", description="Roll out a model on episodes.")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, metavar="BAG")
    p.add_argument("--seed", type=int, help="override the model's seed")
    p.add_argument("--allow-other-object", action="store_true",
                   help="predict objects the model was not trained on (shape generalisation)")
    p.add_argument("--json", action="store_true", help="print predicted poses as JSON")
    p.set_defaults(func=run_predict)

    p = sub.add_parser("evaluate", help="evaluate a model (paper's error measures)",
                       description="Errors of open-loop rollouts against recorded pushes.")
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True, metavar="BAG")
    p.add_argument("--seed", type=int, help="override the model's seed")
    p.add_argument("--points", type=int, default=DEFAULT_POINTS, help="points per object for E_t")
    p.add_argument("--allow-other-object", action="store_true",
                   help="evaluate on objects the model was not trained on (shape generalisation)")
    p.add_argument("--ground-truth", choices=TRUTHS, default="exact", dest="ground_truth",
                   help="score against the exact object poses where the bag has them (simulated data; "
                        "default) or always against the observed ones")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_evaluate)


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    s: dict[str, Any] = {}
    for key in ("param", "H", "m_max", "finger_radius", "bandwidths", "selection_budget"):
        v = getattr(args, key)
        if v is not None:
            s[key] = v
    if args.contact_constraint is not None:
        s["contact_constraint"] = args.contact_constraint == "on"
    for item in args.set:
        if "=" not in item:
            raise ValidationError(f"--set: expected KEY=JSON, got '{item}'")
        k, v = item.split("=", 1)
        try:
            s[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            s[k.strip()] = v
    return s


def run_train(args: argparse.Namespace) -> int:
    out = check_model_output(args.out, args.data)  # before any work: never replaces an input
    if not 0 <= args.seed < 2**63:
        raise ValidationError(f"--seed must be in 0..2**63-1, got {args.seed}")
    settings = _settings(args)
    model = make_predictor(args.predictor, **settings)  # bad settings fail before the data is read
    episodes = read_all(args.data)
    radius = data_finger_radius(episodes)
    if "finger_radius" not in settings and radius is not None and "finger_radius" in set(
            get_predictor_class(args.predictor).setting_names()):
        # the recording's finger (MIT: a 4.7 mm rod), not the rig's default
        model = make_predictor(args.predictor, **settings, finger_radius=radius)
    with sigterm_as_interrupt():
        model.fit(episodes)
        training = episodes_digest(episodes)
        training["bags"] = [str(b) for b in args.data]
        save_model(out, model, extra={"training": training, "seed": args.seed})
    summary = {"model": str(args.out), "predictor": model.name, "object_id": model.object_id_, **training}
    if hasattr(model, "finger_radius"):
        summary["finger_radius"] = float(model.finger_radius)
    if hasattr(model, "learned_scales"):
        summary["bandwidths"] = {"mode": getattr(model, "bandwidths", None), "scales": model.learned_scales(),
                                 "selection": getattr(model, "selection_", None)}
    if hasattr(model, "correction_summary"):  # the hybrids: the residual's gain and resync_tol
        summary["correction"] = model.correction_summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"trained {model.name} on {training['episodes']} episodes ({training['steps']} steps) "
              f"of '{model.object_id_}' -> {args.out}")
        if "finger_radius" in summary:
            print(f"finger radius {1e3 * summary['finger_radius']:.1f} mm"
                  + (" (from the data)" if args.finger_radius is None and radius is not None else ""))
        if "bandwidths" in summary:
            sel = summary["bandwidths"]["selection"]
            how = (f"chosen on {sel['holdout_pushes']} held-out pushes in {sel['seconds']:.0f} s, "
                   f"one-step error {sel['objective_start']:.3f} -> {sel['objective_end']:.3f}"
                   if sel else "as set")
            print(f"bandwidths ({summary['bandwidths']['mode']}, multipliers of the rule of thumb; {how}):")
            for factor, sc in summary["bandwidths"]["scales"].items():
                print(f"  {factor}: " + ", ".join(f"{k} x{v:.3g}" for k, v in sc.items()))
        if "correction" in summary:
            print(_correction_line(summary["correction"]))
    return 0


def _correction_line(c: dict[str, Any]) -> str:
    """One line on a hybrid's correction gain and resync_tol, and how they were chosen."""
    sel = c.get("selection")
    if not sel:
        how = "as set"
    elif not sel.get("pushes"):
        how = str(sel.get("reason", "not chosen"))
    else:
        scores = {(s["gain"], s["resync_tol"]): s["e_av_norm"] for s in sel["scores"]}
        zero = next((v for (g, _r), v in scores.items() if g == 0.0), None)
        how = (f"chosen on {sel['pushes']} held-out pushes ({sel['folds']} folds) in {sel['seconds']:.0f} s, "
               f"held-out E_av_norm {scores[(c['gain'], c['resync_tol'])]:.3f}"
               + (f", engine alone (gain 0) {zero:.3f}" if zero is not None else ""))
    return f"correction: gain {c['gain']:g}, resync_tol {1e3 * c['resync_tol']:g} mm ({how})"


MAX_POINTS = 100_000


def _load(args: argparse.Namespace) -> tuple[Predictor, list[Episode], np.random.Generator]:
    if args.seed is not None and not 0 <= args.seed < 2**63:
        raise ValidationError(f"--seed must be in 0..2**63-1, got {args.seed}")
    if not 1 <= getattr(args, "points", 1) <= MAX_POINTS:
        raise ValidationError(f"--points must be in 1..{MAX_POINTS}, got {args.points}")
    model, meta = load_model(args.model)
    episodes = read_all([args.data])
    if not args.allow_other_object:
        episodes = model.check_object(episodes)
    seed = args.seed if args.seed is not None else int(meta.get("seed", 0))
    return model, episodes, np.random.default_rng(seed)


def run_predict(args: argparse.Namespace) -> int:
    model, episodes, rng = _load(args)
    preds = rollout_episodes(model, episodes, rng)
    radius = float(getattr(model, "finger_radius", DEFAULT_FINGER_RADIUS))
    if args.json:
        doc = {
            "model": str(args.model),
            "predictor": model.name,
            "episodes": [
                {"index": i, "object_id": e.object_id, "stamps": e.stamps.tolist(),
                 "object_pos": p.tolist(), "object_quat": q.tolist(), "confidence": c.tolist(),
                 "max_penetration_m": float(penetration_depths(e.shape, e.finger_pos, p, q, radius).max())}
                for i, (e, (p, q, c)) in enumerate(zip(episodes, preds, strict=True))
            ],
        }
        json.dump(doc, sys.stdout)
        print()
    else:
        for i, (e, (p, _q, c)) in enumerate(zip(episodes, preds, strict=True)):
            moved = float(np.linalg.norm(p[-1] - p[0]))
            print(f"episode {i}: {e.n_steps} steps, predicted displacement {moved:.4f} m, "
                  f"mean confidence {c.mean():.2f}")
    return 0


def errors_of(
    episodes: list[Episode], preds: list[Any], n_points: int, seed: int, truth: str = "exact"
) -> dict[str, Any]:
    """Paper's error summary of predictions against episodes (each push's points from its own shape)."""
    return summarise(push_scores(episodes, preds, n_points=n_points, seed=seed, truth=truth)).to_dict()


def _clean(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def run_evaluate(args: argparse.Namespace) -> int:
    model, episodes, rng = _load(args)
    truth = args.ground_truth
    result: dict[str, Any] = {"model": str(args.model), "predictor": model.name,
                              "ground_truth": ground_truth_of(episodes, truth)}
    preds = rollout_episodes(model, episodes, rng)
    result.update(errors_of(episodes, preds, args.points, 0, truth))
    result["penetration_m"] = rollout_penetration(
        episodes, preds, float(getattr(model, "finger_radius", DEFAULT_FINGER_RADIUS)))
    baselines = {}
    for name in ("static", "attached"):
        if name == model.name:
            continue
        settings = {}
        if name == "attached" and hasattr(model, "finger_radius"):
            settings = {"finger_radius": model.finger_radius}
        base = make_predictor(name, **settings).fit(episodes[:1])
        baselines[name] = _clean(errors_of(episodes, rollout_episodes(base, episodes, rng), args.points, 0, truth))
    result = _clean(result)
    result["baselines"] = baselines
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{model.name} on {result['episodes']} episodes ({result['ground_truth']} ground truth): "
              f"E_av_norm {result['E_av_norm']} +- {result['E_av_norm_se']}, E_f_norm {result['E_f_norm']}, "
              f"E_av {result['E_av']} m, E_f {result['E_f']} m")
        pen = result["penetration_m"]
        print(f"  finger in the predicted object: median of push maxima {1000 * pen['median_of_push_max']:.2f} mm, "
              f"max {1000 * pen['max']:.2f} mm")
        for name, b in baselines.items():
            print(f"  {name}: E_av_norm {b['E_av_norm']}, E_f_norm {b['E_f_norm']}")
    return 0
