"""Run the paper's experiments: plan their cells, run them (resumable), report.

Owned here: the cells of each experiment (:func:`plan_cells`: training sets, cross-validation
folds, which cells share a fitted model or run as one tree), the whole run (:func:`run`: model
selection, datasets, cells, report; or, with ``report_only``, the report of what is finished), the
one world engine of a run folder, and the experiment and variant names a run is asked for
(:func:`check_names`, :func:`only_variants`).  The rest lives in the modules named in
docs/dev/architecture.md: datasets in :mod:`~pushpredict.experiments.data`, cells in
:mod:`~pushpredict.experiments.cells`, model selection in
:mod:`~pushpredict.experiments.selection`, settings in :mod:`~pushpredict.experiments.settings`.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from pushpredict.evaluation import data_finger_radius
from pushpredict.experiments.cells import Cell, FoldGroup, Ref, cell_id, execute, read_cell, ref, run_cell
from pushpredict.experiments.data import SHIPPED_MIT, dataset_path, ensure_dataset
from pushpredict.experiments.episodes import load
from pushpredict.experiments.selection import learned_bandwidths, model_selection
from pushpredict.experiments.settings import accepts, variant_settings
from pushpredict.experiments.spec import EXPERIMENTS, DataSpec, Experiment, Profile, Variant, build, fold_count
from pushpredict_core.errors import ValidationError

#: Imported from here by the CLI, tests and scripts (they live in the modules above).
__all__ = [
    "SHIPPED_MIT",
    "Cell",
    "cell_id",
    "check_names",
    "dataset_path",
    "ensure_dataset",
    "execute",
    "load",
    "only_variants",
    "plan_cells",
    "run",
    "run_cell",
]


def incremental(v: Variant) -> bool:
    """Whether a variant's learner is incremental (LWPR), so its folds can share training."""
    return v.family == "lwpr"


def _split(n: int, folds: int, seed: int) -> list[np.ndarray]:
    perm = np.random.default_rng(seed).permutation(n)
    return [np.sort(f) for f in np.array_split(perm, folds)]


def with_objects(cells: Sequence[Cell], results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The results of real-data cells with ``objects``: the object id of each test push (in the
    order of ``per_push``), for the per-shape tables of R1.  Simulated cells are returned as they are."""
    for c, r in zip(cells, results, strict=True):
        if any(Path(path).resolve() == SHIPPED_MIT.resolve() for path, _idx in c.test):
            r["objects"] = [e.object_id for path, idx in c.test for e in (load(Path(path))[i] for i in idx)]
    return results


def plan_cells(
    exp: Experiment,
    prof: Profile,
    paths: dict[DataSpec, Path],
    selection: dict[str, Any],
    cells_dir: Path,
    seed: int = 0,
) -> list[Cell]:
    """All cells of an experiment (for :func:`~pushpredict.experiments.cells.execute`), per training
    set and fold every variant once, in this order (the verdicts pair the variants' cells by it)."""
    cells: list[Cell] = []
    # real pushes: the pusher of the recording (the MIT rod, 4.7 mm), not the rig's finger the learners default to
    radius = data_finger_radius(load(SHIPPED_MIT)) if exp.real else None

    def add(
        v: Variant,
        size: int,
        fold: int,
        train: Sequence[Ref],
        test: Sequence[Ref],
        keep: bool,
        pool: Ref | None = None,
        held_out: Sequence[int] | None = None,
        shape: str | None = None,
        share_model: bool = False,
    ) -> None:
        settings = variant_settings(v, prof, selection, exp.train_key)
        if radius is not None and accepts(v, "finger_radius"):
            settings["finger_radius"] = radius
        if exp.real and accepts(v, "scene"):
            # the MCube scene (cylindrical pusher, real masses; rig_sim.mcube) for physics and the hybrid's
            # step engine, named so that the cells of the rig's scene, which both used on the real pushes
            # before, are not reused
            settings["scene"] = "mcube"
        label = v.label.replace(" ", "_")
        group = model_file = None
        if pool is not None and held_out is not None and incremental(v):
            # the folds of an incremental learner run together (tree cross-validation)
            # keyed by the pool alone: the folds of one pool may train on different sizes (R1)
            members = hashlib.sha1(json.dumps([pool[0], pool[1]]).encode()).hexdigest()[:12]
            group = FoldGroup(f"{exp.name}-{v.label}-{members}", pool, tuple(int(i) for i in held_out))
        if share_model and incremental(v):
            # costly fits (LWPR) are kept and reused by experiments with the same training set
            key = hashlib.sha1(
                json.dumps([v.key(), settings, list(train)], sort_keys=True, default=str).encode()
            ).hexdigest()[:16]
            model_file = cells_dir.parent / "models" / f"{label}-{key}.npz"
        cells.append(Cell(
            experiment=exp.name,
            variant=v,
            size=size,
            fold=fold,
            settings=settings,
            train=tuple(train),
            test=tuple(test),
            seed=seed + 1000 * fold + size,
            cells_dir=cells_dir,
            stem=f"{exp.name}-{label}-n{size}-f{fold}",
            keep_prediction=keep,
            held_out=shape,
            model_file=model_file,
            group=group,
        ))

    if exp.real:
        eps = load(SHIPPED_MIT)
        by_obj: dict[str, list[int]] = {}
        for i, e in enumerate(eps):
            by_obj.setdefault(e.object_id, []).append(i)
        if exp.leave_one_shape_out:
            # one model of the other shapes per held-out shape (a model of several objects, as S2),
            # applied to the held-out shape (``for_shape``) on at most test_per_fold * folds of its pushes
            for f, (obj, idx) in enumerate(sorted(by_obj.items())):
                train_i = [i for i in range(len(eps)) if eps[i].object_id != obj]
                test_i = idx[: prof.test_per_fold * prof.folds]
                for v in exp.variants:
                    add(v, len(train_i), f, [ref(SHIPPED_MIT, train_i)], [ref(SHIPPED_MIT, test_i)],
                        keep=(f == 0), shape=obj)
            return cells
        for obj, idx in sorted(by_obj.items()):
            k = fold_count(len(idx), prof.folds)
            for f, test_pos in enumerate(_split(len(idx), k, seed)):
                held_out = [idx[j] for j in test_pos]
                test_i = held_out[: prof.test_per_fold]
                train_i = [i for i in idx if i not in held_out]
                for v in exp.variants:
                    add(
                        v,
                        len(train_i),
                        f,
                        [ref(SHIPPED_MIT, train_i)],
                        [ref(SHIPPED_MIT, test_i)],
                        keep=(f == 0 and obj == sorted(by_obj)[0]),
                        pool=ref(SHIPPED_MIT, idx),
                        held_out=held_out,
                    )
        return cells
    if exp.pool:
        for size, spec in zip(exp.sizes, exp.pool, strict=True):
            path = paths[spec]
            k = fold_count(spec.pushes, prof.folds)
            for f, test_idx in enumerate(_split(spec.pushes, k, seed + size)):
                held = [int(i) for i in test_idx]
                test_i = held[: prof.test_per_fold]
                # the other folds (the pool is sized so that they hold about ``size`` pushes)
                train_i = [i for i in range(spec.pushes) if i not in set(held)]
                for v in exp.variants:
                    add(
                        v,
                        size,
                        f,
                        [ref(path, train_i)],
                        [ref(path, test_i)],
                        keep=(f == 0 and size == exp.sizes[-1]),
                        pool=ref(path, range(spec.pushes)),
                        held_out=held,
                    )
        return cells
    train = [ref(paths[s], range(s.pushes)) for s in exp.train]
    n_test = min(sum(s.pushes for s in exp.test), prof.test_per_fold * prof.folds)
    test: list[Ref] = []
    left = n_test
    for s in exp.test:
        take = min(left, s.pushes)
        test.append(ref(paths[s], range(take)))
        left -= take
    size = sum(s.pushes for s in exp.train)
    # Generalisation experiments train once on the fixed training set and predict every test push.
    for v in exp.variants:
        add(v, size, 0, train, test, keep=True, share_model=True)
    return cells


# ---------------------------------------------------------------- whole run
def run(
    names: Sequence[str],
    prof: Profile,
    out: Path,
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    seed: int = 0,
    progress: bool = True,
    log: Callable[[str], None] = print,
    report_only: bool = False,
    world_engine: str = "pybullet",
    variants: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run experiments ``names`` under ``prof`` into ``out``; returns the aggregated results.

    ``variants``: run (and report) only the variants with these labels (e.g. ``physics``,
    ``HYBRID-KDEF-GA quat LB+C``); unknown labels raise.  Cells are shared with a full run.

    ``world_engine``: the physics engine simulating every dataset (the "reality"): ``pybullet``
    or ``mujoco``.  The ``physics`` baseline stays PyBullet, tuned on the training pushes.

    ``report_only``: compute nothing; write the report of the experiments whose cells are all
    finished in ``out`` (e.g. while a long run is still going) and list the others.
    """
    from pushpredict.experiments import report
    from rig_sim.mujoco_rig import check_engine

    check_engine(world_engine)
    if report_only:
        return _report_only(names, prof, out, seed=seed, log=log, world_engine=world_engine, variants=variants)
    t0 = time.time()
    out.mkdir(parents=True, exist_ok=True)
    cache, cells_dir = out / "cache", out / "cells"
    cells_dir.mkdir(exist_ok=True)
    _check_world_engine(out, world_engine)
    report.write_json(out / "world.json", {"world_engine": world_engine})
    exps = [only_variants(build(n, prof, seed, world_engine), variants) for n in names]
    all_variants = {v for e in exps for v in e.variants}
    sel_path = out / "selection.json"
    if sel_path.exists():
        selection = json.loads(sel_path.read_text())
    else:
        selection = model_selection(
            sorted(all_variants, key=lambda v: v.label),
            prof,
            cache,
            cells_dir,
            jobs=jobs,
            scheduler=scheduler,
            seed=seed,
            progress=progress,
            engine=world_engine,
        )
        report.write_json(sel_path, selection)
    if any(v.mode == "learned" for v in all_variants):
        missing = [e for e in exps if e.train_key and not any(
            k.endswith(f"@{e.train_key}") for k in selection)]
        if missing:
            selection.update(learned_bandwidths(sorted(all_variants, key=lambda v: v.label), missing, prof, cache,
                                                jobs=jobs, seed=seed, progress=progress, engine=world_engine))
            report.write_json(sel_path, selection)
    paths: dict[DataSpec, Path] = {}
    for e in exps:
        for spec in (*e.pool, *e.train, *e.test):
            if spec not in paths:
                log(f"[data] {spec.object_id} {spec.kind} x{spec.pushes} (seed {spec.seed}, {spec.engine})")
                paths[spec] = ensure_dataset(spec, cache, jobs=jobs, progress=progress)
    results: dict[str, list[dict[str, Any]]] = {}
    for e in exps:
        cells = plan_cells(e, prof, paths, selection, cells_dir, seed)
        results[e.name] = with_objects(cells, execute(cells, jobs=jobs, scheduler=scheduler, progress=progress,
                                                      desc=e.name))
    manifest = {
        "experiments": list(names),
        "profile": asdict(prof),
        "seed": seed,
        "world_engine": world_engine,
        "jobs": jobs,
        "scheduler": scheduler,
        "selection": selection,
        "datasets": {str(p): asdict(s) for s, p in paths.items()},
        "versions": report.versions(),
        "wall_s": time.time() - t0,
    }
    summary = report.write_all(out, exps, results, manifest)
    return summary


def _check_world_engine(out: Path, world_engine: str) -> None:
    """Refuse to mix realities: a run folder holds the cells of one world engine (world.json, else
    manifest.json; a folder of a run from before the engine was a setting is PyBullet)."""
    marker, old = out / "world.json", out / "manifest.json"
    before = None
    if marker.exists():
        before = json.loads(marker.read_text()).get("world_engine")
    elif old.exists():
        before = json.loads(old.read_text()).get("world_engine", "pybullet")
    elif (out / "selection.json").exists():
        before = "pybullet"
    if before is not None and before != world_engine:
        raise ValidationError(
            f"{out}: holds a run on the {before} world; use another --out for --world-engine {world_engine}"
        )


def _report_only(
    names: Sequence[str],
    prof: Profile,
    out: Path,
    *,
    seed: int,
    log: Callable[[str], None],
    world_engine: str = "pybullet",
    variants: Sequence[str] | None = None,
) -> dict[str, Any]:
    from pushpredict.experiments import report

    sel_path = out / "selection.json"
    if not sel_path.exists():
        raise ValidationError(f"{out}: no run to report on (selection.json is missing)")
    selection = json.loads(sel_path.read_text())
    cache, cells_dir = out / "cache", out / "cells"
    done: list[Experiment] = []
    unfinished: list[str] = []
    results: dict[str, list[dict[str, Any]]] = {}
    paths: dict[DataSpec, Path] = {}
    _check_world_engine(out, world_engine)
    for name in names:
        e = only_variants(build(name, prof, seed, world_engine), variants)
        specs = (*e.pool, *e.train, *e.test)
        if not all(dataset_path(s, cache).exists() for s in specs):
            unfinished.append(name)
            continue
        paths.update({s: dataset_path(s, cache) for s in specs})
        cells = plan_cells(e, prof, paths, selection, cells_dir, seed)
        missing = sum(1 for c in cells if not c.out.exists())
        if missing:
            log(f"[report] {name}: {missing} of {len(cells)} cells not finished; left out")
            unfinished.append(name)
            continue
        results[name] = with_objects(cells, [read_cell(c.out) for c in cells])
        done.append(e)
    if not done:
        raise ValidationError(f"{out}: none of {', '.join(names)} is finished")
    old = out / "manifest.json"
    # keep what only the computing run knows (its wall time, jobs, scheduler)
    manifest = {
        **(json.loads(old.read_text()) if old.exists() else {}),
        "experiments": [e.name for e in done],
        "unfinished": unfinished,
        "report_only": True,
        "profile": asdict(prof),
        "seed": seed,
        "world_engine": world_engine,
        "selection": selection,
        "datasets": {str(p): asdict(s) for s, p in paths.items()},
        "versions": report.versions(),
    }
    return report.write_all(out, done, results, manifest)


def only_variants(exp: Experiment, labels: Sequence[str] | None) -> Experiment:
    """``exp`` with only the variants labelled ``labels`` (all for None); a label no experiment
    variant has raises (with the experiment's labels)."""
    if labels is None:
        return exp
    have = [v.label for v in exp.variants]
    unknown = [x for x in labels if x not in have]
    if unknown:
        raise ValidationError(f"--variants: {exp.name} has no variant {unknown} (it has: {', '.join(have)})")
    return replace(exp, variants=tuple(v for v in exp.variants if v.label in labels))


def check_names(names: Sequence[str]) -> list[str]:
    """The experiments named (``all``: every one), in order, each once; an unknown name raises."""
    out: list[str] = []
    for n in names:
        if n == "all":
            out.extend(x for x in EXPERIMENTS if x not in out)
        elif n in EXPERIMENTS:
            if n not in out:
                out.append(n)
        else:
            raise ValidationError(f"unknown experiment '{n}' (expected one of {', '.join(EXPERIMENTS)} or all)")
    return out
