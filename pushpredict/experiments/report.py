"""Experiment outputs: CSV and JSON results, paper-style markdown tables, plots, filmstrips, manifest."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pushpredict.experiments.paper import INFO_TABLES, L_TABLES
from pushpredict.experiments.spec import LEARNED_SUFFIX, Experiment, predictor_family

MEASURES = ("e_av_norm", "e_f_norm", "e_av", "e_f")
COLUMN = {"e_av_norm": "E_av_norm", "e_f_norm": "E_f_norm", "e_av": "E_av", "e_f": "E_f"}


def write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, default=_default))


def _default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    return str(o)


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version(), "machine": platform.machine()}
    for pkg in ("pushpredict", "numpy", "scipy", "pybullet", "rosbags"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def mean_se(values: Sequence[float]) -> tuple[float, float, int]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    se = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else 0.0
    return float(v.mean()), se, int(v.size)


def aggregate(results: Sequence[Mapping[str, Any]], *, pool_sizes: bool = False) -> list[dict[str, Any]]:
    """Pool per-push errors over folds: one row per (label, size).

    ``pool_sizes``: one row per label over every training size (R1, whose folds train on
    as many pushes as each object has; the row's ``size`` is the largest, ``sizes`` all).
    """
    groups: dict[tuple[str, int], list[Mapping[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["label"], 0 if pool_sizes else int(r["size"])), []).append(r)
    rows = []
    for (label, _), cells in groups.items():
        pushes = [p for c in cells for p in c["per_push"]]
        sizes = sorted({int(c["size"]) for c in cells})
        row: dict[str, Any] = {
            "label": label,
            "predictor": cells[0]["predictor"],
            "param": cells[0]["param"],
            "size": sizes[-1],
            "sizes": sizes,
            "pushes": len(pushes),
            "folds": len(cells),
            "failed_cells": sum(1 for c in cells if c.get("error")),
            "errors": sorted({c["error"] for c in cells if c.get("error")}),
            "ground_truth": ground_truth(cells),
            "fit_s": float(np.mean([c.get("fit_s", 0.0) for c in cells])),
            "predict_s_per_push": float(sum(c.get("predict_s", 0.0) for c in cells) / max(len(pushes), 1)),
        }
        for m in MEASURES:
            mu, se, n = mean_se([p[m] for p in pushes])
            row[COLUMN[m]], row[COLUMN[m] + "_se"], row[COLUMN[m] + "_n"] = mu, se, n
        rows.append(row)
    return rows


def aggregate_held_out(results: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """R2: one row per held-out shape and label (``held_out`` names the shape), then one row per
    label pooled over every held-out shape (``held_out`` = ``all``)."""
    rows: list[dict[str, Any]] = []
    for shape in sorted({str(r["held_out"]) for r in results}):
        rows += [
            {**row, "held_out": shape}
            for row in aggregate([r for r in results if r["held_out"] == shape], pool_sizes=True)
        ]
    rows += [{**row, "held_out": "all"} for row in aggregate(results, pool_sizes=True)]
    return rows


def ground_truth(cells: Sequence[Mapping[str, Any]]) -> str:
    """What the cells' pushes were scored against: ``exact``, ``observed`` or ``mixed``.

    Cells written before exact poses existed carry no field; they were scored on observed poses.
    """
    kinds = {str(c.get("ground_truth", "observed")) for c in cells if c.get("per_push")}
    if not kinds:
        return "none"
    return kinds.pop() if len(kinds) == 1 else "mixed"


def fmt(mu: float, se: float) -> str:
    return "n/a" if not math.isfinite(mu) else f"{mu:.3f}±{se:.3f}"


def size_table(exp: Experiment, rows: Sequence[Mapping[str, Any]], measure: str) -> str:
    """Rows: predictor variants; columns: training sizes (Tables III-VIII); the paper beside them."""
    sizes = sorted({int(r["size"]) for r in rows})
    labels = [v.label for v in exp.variants]
    by = {(r["label"], int(r["size"])): r for r in rows}
    ref = L_TABLES.get(exp.name, {}) if measure == "E_av_norm" else {}
    head = "| Predictor | " + " | ".join(f"N = {s}" for s in sizes) + (" | paper (largest N, real) |" if ref else " |")
    sep = "|---" * (len(sizes) + 1 + (1 if ref else 0)) + "|"
    lines = [head, sep]
    for lb in labels:
        cells = [fmt(by[(lb, s)][measure], by[(lb, s)][measure + "_se"]) if (lb, s) in by else "–" for s in sizes]
        extra = [f"{ref[lb]:.3f}" if lb in ref else "–"] if ref else []
        lines.append(f"| {lb} | " + " | ".join(cells + extra) + " |")
    return "\n".join(lines) + "\n"


def held_out_table(exp: Experiment, rows: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]]) -> str:
    """R2, one held-out shape: every variant's errors and its paired difference from ``static``
    (``E_av^norm`` per push, variant minus static, mean ± standard error)."""
    from pushpredict.experiments.verdicts import paired

    by = {r["label"]: r for r in rows}
    lines = ["| Predictor | E_av_norm | E_f_norm | E_av_norm − static (paired) |", "|---|---|---|---|"]
    for v in exp.variants:
        if v.label not in by:
            lines.append(f"| {v.label} | – | – | – |")
            continue
        r = by[v.label]
        diff = "" if v.label == "static" else _diff(paired(cells, v.label, "static", None))
        lines.append(
            f"| {v.label} | {fmt(r['E_av_norm'], r['E_av_norm_se'])} | "
            f"{fmt(r['E_f_norm'], r['E_f_norm_se'])} | {diff} |"
        )
    return "\n".join(lines) + "\n"


def _diff(c: Mapping[str, Any]) -> str:
    if not c.get("n"):
        return "n/a"
    return f"{c['diff']:+.3f}±{c['se']:.3f} ({c['outcome']})"


def info_level(label: str) -> tuple[str, str] | None:
    """The row and column of a learner's variant in the information tables: its method and the
    information it uses (``KDEF-GA quat`` -> ``("KDEF", "GA")``); None for the other predictors."""
    if predictor_family(label) not in ("kernel", "lwpr"):
        return None
    method, _, level = label.split()[0].partition("-")
    return method, level


def info_table(exp: Experiment, rows: Sequence[Mapping[str, Any]], measure: str) -> str:
    """Rows: methods; columns: information used (Tables IX-XVI); this project's LB+C variants
    (in their information column) and the baselines below."""
    by = {r["label"]: r for r in rows}
    ref = INFO_TABLES.get(exp.name, {}) if measure == "E_av_norm" else {}
    lines = ["| Predictor | Global (G) | G & Agent (A) | G & A & Env |", "|---|---|---|---|"]
    levels = ("G", "GA", "GAE")
    for fam in ("KDEF", "LWPR", "KDE"):
        cells = []
        for lv in levels:
            hit = [r for lb, r in by.items() if info_level(lb) == (fam, lv) and not _learned(lb)]
            txt = fmt(hit[0][measure], hit[0][measure + "_se"]) if hit else "n/a"
            if (fam, lv) in ref:
                txt += f" (paper {ref[(fam, lv)]:.3f})"
            cells.append(txt)
        lines.append(f"| {fam} | " + " | ".join(cells) + " |")
    for lb, r in by.items():
        level = info_level(lb)
        if _learned(lb) and level is not None and level[1] in levels:
            cells = ["" if lv != level[1] else fmt(r[measure], r[measure + "_se"]) for lv in levels]
            lines.append(f"| {lb} | " + " | ".join(cells) + " |")
    for lb, r in by.items():  # the hybrids: global and agent inputs plus the engine's proposal
        if predictor_family(lb) == "hybrid":
            lines.append(f"| {lb} | | {fmt(r[measure], r[measure + '_se'])} | |")
    for base in ("physics", "static", "attached"):
        if base in by:
            lines.append(f"| {base} | | | {fmt(by[base][measure], by[base][measure + '_se'])} |")
    return "\n".join(lines) + "\n"


def _learned(label: str) -> bool:
    return label.endswith(f" {LEARNED_SUFFIX}")


def write_all(
    out: Path, exps: Sequence[Experiment], results: Mapping[str, Sequence[Mapping[str, Any]]], manifest: dict[str, Any]
) -> dict[str, Any]:
    from pushpredict import plots

    summary: dict[str, Any] = {}
    csv_rows: list[dict[str, Any]] = []
    engine = manifest.get("world_engine", "pybullet")
    md = [
        "# Experiment results\n",
        f"Profile `{manifest['profile']['name']}`, seed {manifest['seed']}, "
        f"simulated world: {engine} (the `physics` baseline is PyBullet).\n",
    ]
    for exp in exps:
        rows = (
            aggregate_held_out(results[exp.name])
            if exp.leave_one_shape_out
            else aggregate(results[exp.name], pool_sizes=exp.real)
        )
        summary[exp.name] = rows
        for r in rows:
            csv_rows.append({"experiment": exp.name, **{k: v for k, v in r.items() if k not in ("errors", "sizes")}})
        md.append(f"\n## {exp.name}: {exp.title}\n")
        truths = sorted({r["ground_truth"] for r in rows} - {"none"})
        md.append(f"\nGround truth: {', '.join(truths) or 'none'} object poses (models train on observed poses).\n")
        if exp.leave_one_shape_out:
            md.append(_held_out_section(exp, rows, results[exp.name]))
            rows = [r for r in rows if r["held_out"] == "all"]  # the plots pool the held-out shapes
        elif exp.real:
            md.append(per_shape_table(results[exp.name]))
        for measure, title in (("E_av_norm", "normalised average error"), ("E_f_norm", "normalised final error")):
            table = (
                size_table(exp, rows, measure)
                if (exp.sizes and len(exp.sizes) > 1) or exp.name.startswith("L")
                else info_table(exp, rows, measure)
            )
            md.append(f"\n**{title}** ($E^{{norm}}$, mean ± standard error over pushes)\n\n{table}")
        failed = [r for r in rows if r["failed_cells"]]
        for r in failed:
            md.append(f"\n- {r['label']}: {r['failed_cells']} cell(s) failed: {'; '.join(r['errors'])[:300]}\n")
        pic = _plots(out, exp, rows, results[exp.name], plots)
        md.extend(f"\n![{p.stem}]({p.relative_to(out).as_posix()})\n" for p in pic)
    from pushpredict.experiments.verdicts import markdown, verdicts

    verdict = verdicts(summary, results)
    if verdict:
        md[2:2] = ["\n## Verdicts on the paper's hypotheses\n\n", markdown(verdict)]
    write_json(out / "results.json", {"summary": summary, "verdicts": verdict, "manifest": manifest})
    buf = io.StringIO()
    if csv_rows:
        fields = list(dict.fromkeys(k for r in csv_rows for k in r))  # R2's rows add ``held_out``
        w = csv.DictWriter(buf, fieldnames=fields)
        w.writeheader()
        w.writerows(csv_rows)
    write_text(out / "results.csv", buf.getvalue())
    write_text(out / "tables.md", "".join(md))
    write_json(out / "manifest.json", manifest)
    return summary


def per_shape_table(cells: Sequence[Mapping[str, Any]]) -> str:
    """R1: every variant's E_av^norm (mean ± standard error over pushes) on each real shape's pushes,
    from the cells' per-push errors and ``objects`` (the test pushes' object ids); empty without them."""
    by: dict[str, dict[str, list[float]]] = {}
    shapes: set[str] = set()
    for c in cells:
        objs = c.get("objects")
        if not objs or c.get("error") or len(objs) != len(c["per_push"]):
            continue
        for obj, p in zip(objs, c["per_push"], strict=True):
            by.setdefault(c["label"], {}).setdefault(obj, []).append(float(p["e_av_norm"]))
            shapes.add(obj)
    if not by:
        return ""
    cols = sorted(shapes)
    lines = ["\n**per shape** (E_av^norm, mean ± standard error over each shape's test pushes)\n\n",
             "| Predictor | " + " | ".join(cols) + " |\n", "|---|" + "---|" * len(cols) + "\n"]
    for label in sorted(by, key=lambda lb: mean_se([x for v in by[lb].values() for x in v])[0]):
        vals = [fmt(*mean_se(by[label].get(s, []))[:2]) if by[label].get(s) else "-" for s in cols]
        lines.append(f"| {label} | " + " | ".join(vals) + " |\n")
    return "".join(lines)


def _held_out_section(exp: Experiment, rows: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]]) -> str:
    """R2: a table per held-out shape (the model trained on the other shapes); the pooled tables follow."""
    parts = []
    for shape in sorted({str(r["held_out"]) for r in rows} - {"all"}):
        mine = [r for r in rows if r["held_out"] == shape]
        n_train = max(int(r["size"]) for r in mine)
        n_test = max(int(r["pushes"]) for r in mine)
        parts.append(
            f"\n**held out: {shape}** (trained on the other shapes' {n_train} pushes, tested on "
            f"{n_test} pushes of {shape}; mean ± standard error over pushes)\n\n"
            + held_out_table(exp, mine, [c for c in cells if c["held_out"] == shape])
        )
    parts.append("\n**all held-out shapes pooled**\n")
    return "".join(parts)


def _plots(
    out: Path, exp: Experiment, rows: Sequence[Mapping[str, Any]], cells: Sequence[Mapping[str, Any]], plots: Any
) -> list[Path]:
    made: list[Path] = []
    if exp.name.startswith("L") and exp.sizes:
        wanted = ["KDEF-G quat", "KDEF-GA quat", "KDEF-GAE quat", "LWPR-G euler", f"KDEF-GA quat {LEARNED_SUFFIX}",
                  f"HYBRID-KDEF-GA quat {LEARNED_SUFFIX}", "physics", "static", "attached"]
        sizes = sorted({int(r["size"]) for r in rows})
        for measure in ("E_av_norm", "E_f_norm"):
            curves = {}
            for lb in wanted:
                pts = {int(r["size"]): r for r in rows if r["label"] == lb}
                if pts:
                    curves[lb] = (
                        [pts[s][measure] if s in pts else np.nan for s in sizes],
                        [pts[s][measure + "_se"] if s in pts else np.nan for s in sizes],
                    )
            if curves:
                made.append(
                    plots.learning_curves(
                        sizes,
                        curves,
                        out / "plots" / f"{exp.name}_{measure}.png",
                        ylabel=measure.replace("_", " "),
                        title=f"{exp.name}: {exp.title}",
                    )
                )
    else:
        groups: dict[str, dict[str, tuple[float, float]]] = {}
        for r in rows:
            lv = info_level(r["label"])
            if lv:
                groups.setdefault(lv[0], {})[lv[1]] = (r["E_av_norm"], r["E_av_norm_se"])
        if groups:
            made.append(
                plots.information_bars(
                    groups, out / "plots" / f"{exp.name}_E_av_norm.png", title=f"{exp.name}: {exp.title}"
                )
            )
    strip = _filmstrip(out, exp, cells, plots)
    if strip:
        made.append(strip)
    return made


def _filmstrip(out: Path, exp: Experiment, cells: Sequence[Mapping[str, Any]], plots: Any) -> Path | None:
    from pushpredict.experiments.episodes import load

    wanted = ["KDEF-GA quat", "KDEF-GAE quat", "LWPR-G euler", "physics", "static"]
    kept = [c for c in cells if c.get("prediction") and c["label"] in wanted]
    if not kept:
        return None
    size = max(int(c["size"]) for c in kept)
    kept = [c for c in kept if int(c["size"]) == size]
    ref = kept[0]["prediction"]
    ep = load(ref["bag"])[int(ref["index"])]
    preds = {}
    for lb in wanted:
        for c in kept:
            p = c["prediction"]
            if c["label"] == lb and p["bag"] == ref["bag"] and p["index"] == ref["index"] and Path(p["npz"]).exists():
                with np.load(p["npz"], allow_pickle=False) as z:
                    preds[lb] = (z["pos"], z["quat"])
    return plots.filmstrip(
        ep,
        preds,
        out / "filmstrips" / f"{exp.name}.png",
        title=f"{exp.name}: {exp.title} ({ep.object_id}, {ep.kind} push)",
    )
