"""Verdicts on the paper's three hypotheses from an experiment run, with paired comparisons.

The paper claims (Section X): H1 learned predictors beat a tuned physics engine
(experiments L1-L3); H2 they generalise to new actions (A); H3 they generalise to
new shapes (S1-S3).  Each verdict here compares the best learned variant of an
experiment (lowest mean ``E_av^norm`` at the largest training size) with a
baseline on *the same test pushes*: the paired difference ``d = learner -
baseline`` per push, its mean and standard error.  "better" means
``mean(d) + 2 se < 0``, "worse" ``mean(d) - 2 se > 0``, otherwise "no
significant difference".  Choosing the best of many variants before testing
favours the learners; the verdicts say so rather than correct for it.

- H1, per L experiment: learner against ``physics``; supported if better in
  at least two of the three.
- R1 (not one of the paper's): learner against ``static`` on the real MIT pushes; ``H1-real``: learner against
  ``physics`` there (H1 on real data).
- R2 (not one of the paper's), per held-out MIT shape: the best learner on that shape
  against ``static``; supported if better on all shapes but at most one (3 of 4).  Beside it, the
  same learner against ``physics`` tuned on the other shapes' pushes (counted, not part of the rule).
- HYB (not one of the paper's; issue 19), per L experiment: the best hybrid (``HYBRID-*``) against
  ``physics`` and against the best pure learner; supported if better than both in at least two of
  the three.
- H2 (A) and H3 (each of S1-S3): learner against ``static`` (it predicts
  something useful on the new action or shape) and against ``physics``;
  supported where it is better than ``static`` and not worse than ``physics``
  (for H3, in at least two of the three).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

LEARNED = ("KDEF", "KDE", "LWPR")


def _is_learned(label: str) -> bool:
    return label.split()[0].split("-")[0] in LEARNED


def _is_hybrid(label: str) -> bool:
    return label.startswith("HYBRID-")


def _per_push(cells: Sequence[Mapping[str, Any]], label: str, size: int | None) -> dict[tuple[int, int], float]:
    """``{(k, j): E_av^norm}`` of one variant at one size (None: all): push ``j`` of the variant's
    ``k``-th cell.  Cells come in plan order (per training set and fold, every variant once), so the
    ``k``-th cells of two variants predicted the same test pushes."""
    out: dict[tuple[int, int], float] = {}
    k = -1
    for c in cells:
        if c["label"] != label:
            continue
        k += 1
        if (size is None or int(c["size"]) == size) and not c.get("error"):
            for j, p in enumerate(c["per_push"]):
                out[(k, j)] = float(p["e_av_norm"])
    return out


def paired(cells: Sequence[Mapping[str, Any]], a: str, b: str, size: int | None) -> dict[str, Any]:
    """Paired difference of ``E_av^norm``, variant ``a`` minus ``b``, over their common test pushes."""
    pa, pb = _per_push(cells, a, size), _per_push(cells, b, size)
    keys = sorted(k for k in set(pa) & set(pb) if math.isfinite(pa[k]) and math.isfinite(pb[k]))
    d = np.array([pa[k] - pb[k] for k in keys])
    if d.size == 0:
        return {"a": a, "b": b, "n": 0, "mean_a": math.nan, "mean_b": math.nan, "diff": math.nan, "se": math.nan,
                "outcome": "no data"}
    se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else math.inf
    mu = float(d.mean())
    outcome = "better" if mu + 2 * se < 0 else "worse" if mu - 2 * se > 0 else "no significant difference"
    return {
        "a": a,
        "b": b,
        "n": int(d.size),
        "mean_a": float(np.mean([pa[k] for k in keys])),
        "mean_b": float(np.mean([pb[k] for k in keys])),
        "diff": mu,
        "se": se,
        "outcome": outcome,
    }


def best_learner(rows: Sequence[Mapping[str, Any]], size: int, *, hybrid: bool = False) -> str | None:
    """The learned variant (``hybrid``: the hybrid) with the lowest mean ``E_av^norm`` at ``size``."""
    kind = _is_hybrid if hybrid else _is_learned
    cand = [r for r in rows if int(r["size"]) == size and kind(r["label"]) and math.isfinite(r["E_av_norm"])]
    return min(cand, key=lambda r: r["E_av_norm"])["label"] if cand else None


def _compare_hybrid(rows: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]],
                    *, all_sizes: bool = False) -> dict[str, Any]:
    """The best hybrid against ``physics`` and the best pure learner at the largest size."""
    size = max(int(r["size"]) for r in rows)
    hyb, learner = best_learner(rows, size, hybrid=True), best_learner(rows, size)
    sz = None if all_sizes else size
    res: dict[str, Any] = {"size": "all" if all_sizes else size, "hybrid": hyb}
    res["physics"] = paired(cells, hyb, "physics", sz) if hyb else {"outcome": "no data"}
    res["learner"] = (paired(cells, hyb, learner, sz) if hyb and learner
                      else {"b": "best pure learner", "outcome": "no data"})
    return res


def _compare(summary_rows: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]],
             baselines: Sequence[str], *, all_sizes: bool = False) -> dict[str, Any]:
    """The best learner against ``baselines`` at the largest size (``all_sizes``: over every
    cell, for R1 whose folds train on different sizes; its summary rows pool all sizes, see
    :func:`pushpredict.experiments.report.aggregate`)."""
    size = max(int(r["size"]) for r in summary_rows)
    best = best_learner(summary_rows, size)
    res: dict[str, Any] = {"size": "all" if all_sizes else size, "learner": best}
    for b in baselines:
        res[b] = paired(cells, best, b, None if all_sizes else size) if best else {"outcome": "no data"}
    return res


def verdicts(summary: Mapping[str, Sequence[Mapping[str, Any]]],
             cells: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, Any]:
    """``{"H1": {...}, "H2": {...}, "H3": {...}}``, each with its per-experiment comparisons and a verdict."""
    out: dict[str, Any] = {}
    h1 = {e: _compare(summary[e], cells[e], ("physics",)) for e in ("L1", "L2", "L3") if e in summary}
    if h1:
        wins = sum(1 for v in h1.values() if v["physics"]["outcome"] == "better")
        out["H1"] = {"experiments": h1, "supported": wins >= 2, "rule": "learner better than physics in >= 2 of L1-L3"}

    hyb = {e: _compare_hybrid(summary[e], cells[e]) for e in ("L1", "L2", "L3")
           if e in summary and any(_is_hybrid(r["label"]) for r in summary[e])}
    if hyb:
        wins = sum(1 for v in hyb.values()
                   if v["physics"]["outcome"] == "better" and v["learner"]["outcome"] == "better")
        out["HYB"] = {"experiments": hyb, "supported": wins >= 2,
                      "rule": "hybrid better than physics and the best pure learner in >= 2 of L1-L3"}

    def useful(v: Mapping[str, Any]) -> bool:
        return bool(v["static"]["outcome"] == "better" and v["physics"]["outcome"] != "worse")

    if "A" in summary:
        a = {"A": _compare(summary["A"], cells["A"], ("static", "physics"))}
        out["H2"] = {"experiments": a, "supported": useful(a["A"]),
                     "rule": "learner better than static and not worse than physics on A"}
    h3 = {e: _compare(summary[e], cells[e], ("static", "physics")) for e in ("S1", "S2", "S3") if e in summary}
    if h3:
        n = sum(1 for v in h3.values() if useful(v))
        out["H3"] = {"experiments": h3, "supported": n >= 2,
                     "rule": "learner better than static and not worse than physics in >= 2 of S1-S3"}
    if "R1" in summary:
        has_physics = any(r["label"] == "physics" for r in summary["R1"])
        r = {"R1": _compare(summary["R1"], cells["R1"], ("static",), all_sizes=True)}
        out["R1"] = {"experiments": r, "supported": r["R1"]["static"]["outcome"] == "better",
                     "rule": "learner better than static on the real MIT pushes"}
        if has_physics:  # H1 on real data: the tuned PyBullet replay of the MIT pushes
            p = {"R1": _compare(summary["R1"], cells["R1"], ("physics",), all_sizes=True)}
            out["H1-real"] = {"experiments": p, "supported": p["R1"]["physics"]["outcome"] == "better",
                              "rule": "learner better than the tuned physics engine on the real MIT pushes"}
    if "R2" in summary:
        out["R2"] = held_out_verdict(summary["R2"], cells["R2"])
    return out


def held_out_verdict(rows: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """R2: per held-out shape, the best learner on that shape's pushes against ``static`` (paired);
    ``wins`` counts the shapes where it is better by more than two standard errors."""
    shapes = sorted({str(r["held_out"]) for r in rows} - {"all"})
    exps: dict[str, Any] = {}
    for shape in shapes:
        mine = [r for r in rows if r["held_out"] == shape]
        size = max(int(r["size"]) for r in mine)
        best = best_learner(mine, size)
        shape_cells = [c for c in cells if c.get("held_out") == shape]
        exps[f"held out {shape}"] = {
            "size": size, "learner": best,
            "static": paired(shape_cells, best, "static", None) if best else {"outcome": "no data"},
        }
        if best and any(r["label"] == "physics" for r in mine):  # H1 on a shape neither has seen
            exps[f"held out {shape}"]["physics"] = paired(shape_cells, best, "physics", None)
    wins = sum(1 for c in exps.values() if c["static"]["outcome"] == "better")
    need = max(1, len(shapes) - 1)
    out = {"experiments": exps, "wins": wins, "shapes": len(shapes), "supported": bool(shapes) and wins >= need,
           "rule": f"learner better than static on >= {need} of the {len(shapes)} held-out shapes"}
    if any("physics" in c for c in exps.values()):
        out["physics_wins"] = sum(1 for c in exps.values() if c.get("physics", {}).get("outcome") == "better")
        out["physics_losses"] = sum(1 for c in exps.values() if c.get("physics", {}).get("outcome") == "worse")
    return out


def _line(c: Mapping[str, Any]) -> str:
    if c.get("n", 0) == 0:
        return f"{c.get('b', '?')}: no data"
    return (f"{c['a']} {c['mean_a']:.3f} vs {c['b']} {c['mean_b']:.3f} (paired diff {c['diff']:+.3f} ± "
            f"{c['se']:.3f}, {c['n']} pushes: {c['outcome']})")


def markdown(v: Mapping[str, Any]) -> str:
    """The verdicts as a markdown table."""
    names = {"H1": "H1: learning beats a tuned physics engine", "H2": "H2: generalisation to new actions (A)",
             "H3": "H3: generalisation to new shapes (S1-S3)", "R1": "(real data, R1) learning predicts real pushes",
             "H1-real": "H1 on real data (R1): learning beats a tuned physics engine",
             "R2": "(real data, R2) learning predicts real pushes of a shape it has not seen",
             "HYB": "(issue 19) the hybrid beats the tuned engine and the best pure learner"}
    lines = ["| hypothesis | verdict | the numbers (E_av^norm, largest training size) |", "|---|---|---|"]
    for h, title in names.items():
        if h not in v:
            continue
        parts = []
        for e, comp in v[h]["experiments"].items():
            bs = [_line(comp[b]) for b in ("physics", "static", "learner") if isinstance(comp.get(b), dict)]
            parts.append(f"{e} (N = {comp['size']}): " + "; ".join(bs))
        verdict = "**supported**" if v[h]["supported"] else "**not supported**"
        if "wins" in v[h]:
            verdict += f", better on {v[h]['wins']} of {v[h]['shapes']} shapes"
        if "physics_wins" in v[h]:
            verdict += (f"; against physics tuned on the other shapes: better on {v[h]['physics_wins']}, "
                        f"worse on {v[h]['physics_losses']}")
        lines.append(f"| {title} | {verdict} ({v[h]['rule']}) | " + "<br>".join(parts) + " |")
    return "\n".join(lines) + "\n"
