"""Run the paper's experiments: data, model selection, cross-validation cells, resumable.

Work is split into *cells* (one predictor variant, one training set, one test
set).  Each cell is a pure function of its task description; its result is a
small JSON file in ``DIR/cells/`` written atomically, so an interrupted run
resumes from the cells it had finished.  Cells run in local processes
(``--jobs``) or on an existing Dask distributed cluster (``--scheduler``;
the cluster's workers must see ``DIR`` on a shared file system).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np

from pushpredict.evaluation import data_finger_radius, ground_truth_of, push_scores, rollout_episodes
from pushpredict.experiments.episodes import load, select_refs
from pushpredict.experiments.spec import DataSpec, Experiment, Profile, Variant, fold_count
from pushpredict_core.episode import Episode
from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_data.bags import write_episodes

SHIPPED_MIT = Path(__file__).resolve().parents[2] / "bags" / "mit-abs-sample.mcap"
N_POINTS = 200


# ---------------------------------------------------------------- data
def dataset_path(spec: DataSpec, cache: Path) -> Path:
    return cache / f"{spec.key()}.mcap"


def ensure_dataset(spec: DataSpec, cache: Path, jobs: int = 1, progress: bool = True) -> Path:
    """Simulate and cache a dataset unless its bag exists already."""
    path = dataset_path(spec, cache)
    if path.exists():
        return path
    from rig_sim.dataset import simulate_pushes

    cache.mkdir(parents=True, exist_ok=True)
    eps = simulate_pushes(
        spec.object_id,
        spec.kind,
        spec.pushes,
        spec.seed,
        jobs=jobs,
        fold_angle_range=spec.fold_angle_range,
        progress=progress,
        engine=spec.engine,
    )
    write_episodes(path, eps)
    return path


# ---------------------------------------------------------------- predictors
def variant_settings(
    v: Variant, prof: Profile, selection: dict[str, Any], seed: int, train_key: str | None = None
) -> dict[str, Any]:
    """Settings of a predictor variant: the profile's, then the model-selection result.

    Kernel variants of the paper get the rule-of-thumb bandwidths and no contact term; the
    LB+C variants the bandwidth multipliers chosen for their kind of training pushes
    (``selection["<label>@<train_key>"]``), or, where none were chosen, a search inside the fit.
    """
    s: dict[str, Any] = {}
    if v.param is not None:
        s["param"] = v.param
    if v.name.startswith("HYBRID-"):  # a kernel learner on the residuals of the tuned engine
        s.update(prof.kde_settings)
        s.update(prof.physics_settings)
        s.update(bandwidths="learned", contact_constraint=True, selection_budget=prof.selection_budget)
        scales = selection.get(f"{v.label}@{train_key}") if train_key else None
        if scales is not None:
            s["bandwidth_scales"] = scales
    elif v.name.startswith("KDE"):
        s.update(prof.kde_settings)
        if v.mode == "paper":
            s.update(bandwidths="rule-of-thumb", contact_constraint=False)
        else:
            s.update(bandwidths="learned", contact_constraint=True, selection_budget=prof.selection_budget)
            scales = selection.get(f"{v.label}@{train_key}") if train_key else None
            if scales is not None:
                s["bandwidth_scales"] = scales
    elif v.name.startswith("LWPR"):
        s.update(prof.lwpr_settings)
    elif v.name == "physics":
        s.update(prof.physics_settings)
    s.update(selection.get(v.label, {}))
    return s


def accepts(v: Variant, setting: str) -> bool:
    """Whether the variant's predictor has the setting ``setting``."""
    from pushpredict_core.predictors.base import get_predictor_class

    return setting in set(get_predictor_class(v.name).setting_names())


def make(v: Variant, settings: dict[str, Any]) -> Any:
    from pushpredict_core.predictors.base import get_predictor_class, make_predictor

    cls = get_predictor_class(v.name)
    allowed = set(cls.setting_names())
    return make_predictor(v.name, **{k: val for k, val in settings.items() if k in allowed})


def predict_episodes(model: Any, episodes: Sequence[Episode], seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Open-loop predictions (positions, quaternions) of each test episode."""
    return [(p, q) for p, q, _c in rollout_episodes(model, episodes, seed)]


def errors_of(
    episodes: Sequence[Episode], preds: Sequence[tuple[np.ndarray, np.ndarray]], seed: int
) -> list[dict[str, float]]:
    """Per-push errors against the exact object poses where the episodes have them (simulated data),
    else the observed ones; the models train on the observed poses and roll out from the first one."""
    return [asdict(pe) for pe in push_scores(episodes, preds, n_points=N_POINTS, seed=seed)]


# ---------------------------------------------------------------- cells
def cell_id(task: dict[str, Any]) -> str:
    text = json.dumps(
        {k: task[k] for k in ("experiment", "variant", "size", "fold", "settings", "train", "test")},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def run_cell(task: dict[str, Any]) -> dict[str, Any]:
    """Train one variant and predict its test pushes; write and return the cell's result."""
    out = Path(task["out"])
    if out.exists():
        return dict(json.loads(out.read_text()))
    t0 = time.perf_counter()
    v = Variant.from_key(task["variant"])
    train = select_refs(task["train"])
    try:
        model = _fit_or_reuse(task, v, train)
    except PushPredictError as exc:
        return _write_cell(task, _cell_head(task, len(train)), error=str(exc), t0=t0)
    return evaluate_cell(task, model, n_train=len(train), fit_s=time.perf_counter() - t0, t0=t0)


def _fit_or_reuse(task: dict[str, Any], v: Variant, train: list[Episode]) -> Any:
    """Fit the cell's model, or load it from ``task["model_file"]`` when another experiment
    already fitted the same variant, settings and training pushes (A and S1 share theirs).

    The file is the project's model format (npz + JSON, no pickle), written atomically;
    a loaded model predicts exactly as the fitted one (tested in the model-file round trips).
    """
    from pushpredict_core.modelfile import load_model, save_model

    path = Path(task["model_file"]) if task.get("model_file") else None
    if path is not None and path.exists():
        model, _meta = load_model(path)
        return model
    model = make(v, task["settings"]).fit(train)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_model(path, model)
    return model


def _cell_head(task: dict[str, Any], n_train: int) -> dict[str, Any]:
    v = Variant.from_key(task["variant"])
    result: dict[str, Any] = {k: task[k] for k in ("experiment", "size", "fold", "settings")}
    n_test = sum(len(idx) for _p, idx in task["test"])
    result.update({"predictor": v.name, "param": v.param, "label": v.label, "n_train": n_train, "n_test": n_test})
    if "held_out" in task:  # R2: the shape left out of the training set
        result["held_out"] = task["held_out"]
    return result


def evaluate_cell(task: dict[str, Any], model: Any, *, n_train: int, fit_s: float, t0: float) -> dict[str, Any]:
    """Predict a cell's test pushes with a trained ``model``; write and return the cell's result."""
    out = Path(task["out"])
    result = _cell_head(task, n_train)
    t1 = time.perf_counter()
    try:
        test = select_refs(task["test"])
        preds = predict_episodes(model, test, seed=int(task["seed"]))
        result["per_push"] = errors_of(test, preds, seed=int(task["seed"]))
        result["ground_truth"] = ground_truth_of(test)
        result["fit_s"] = fit_s
        result["predict_s"] = time.perf_counter() - t1
        if task.get("keep_prediction") and preds:
            npz = out.with_suffix(".npz")
            tmpz = npz.with_name(f".{npz.stem}.tmp.npz")
            np.savez_compressed(tmpz, pos=preds[0][0], quat=preds[0][1])
            os.replace(tmpz, npz)
            result["prediction"] = {"npz": str(npz), "bag": task["test"][0][0], "index": task["test"][0][1][0]}
    except PushPredictError as exc:
        return _write_cell(task, result, error=str(exc), t0=t0)
    return _write_cell(task, result, error=None, t0=t0)


def _write_cell(task: dict[str, Any], result: dict[str, Any], *, error: str | None, t0: float) -> dict[str, Any]:
    if error is not None:
        result["per_push"] = []
    result["error"] = error
    result["wall_s"] = time.perf_counter() - t0
    out = Path(task["out"])
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, out)
    return result


def run_group(tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cross-validation folds of one incremental variant (LWPR), by tree cross-validation.

    ``tasks`` are the folds' cells in fold order; each names its held-out pushes
    (``fold_members``) and they partition the common ``pool``, so the training
    set of fold k (the other folds) is exactly that of :func:`run_cell`.
    """
    from pushpredict.experiments.incremental import tree_cross_validate

    outs = [Path(t["out"]) for t in tasks]
    if all(p.exists() for p in outs):
        return [dict(json.loads(p.read_text())) for p in outs]
    if len(tasks) < 2:
        return [run_cell(t) for t in tasks]
    t0 = time.perf_counter()
    path, pool = tasks[0]["pool"]
    members = [list(t["fold_members"]) for t in tasks]
    flat = sorted(i for m in members for i in m)
    if flat != sorted(pool) or any(t["pool"][0] != path for t in tasks):
        raise ValidationError(f"group {tasks[0]['group']}: the folds do not partition the pool")
    for t, m in zip(tasks, members, strict=True):
        if sorted(i for _p, idx in t["train"] for i in idx) != sorted(set(pool) - set(m)):
            raise ValidationError(f"group {t['group']}: fold {t['fold']} does not train on the other folds")
    v = Variant.from_key(tasks[0]["variant"])
    chunks = [select_refs([(path, m)]) for m in members]
    n_train = [len(pool) - len(m) for m in members]
    train_s = [0.0]

    def new_model() -> Any:
        return _Timed(make(v, tasks[0]["settings"]), train_s)

    def evaluate(k: int, model: Any) -> dict[str, Any]:
        if outs[k].exists():
            return dict(json.loads(outs[k].read_text()))
        fit_s = train_s[0] / len(tasks)  # the tree's training time, shared equally
        result = evaluate_cell(tasks[k], model.inner, n_train=n_train[k], fit_s=fit_s, t0=t0)
        return result

    try:
        return tree_cross_validate(new_model, chunks, evaluate)
    except PushPredictError as exc:
        return [
            _write_cell(t, _cell_head(t, n), error=str(exc), t0=t0)
            for t, n in zip(tasks, n_train, strict=True)
        ]


class _Timed:
    """A model whose ``partial_fit`` time is added to ``acc[0]``."""

    def __init__(self, inner: Any, acc: list[float]) -> None:
        self.inner = inner
        self.acc = acc

    def partial_fit(self, episodes: Sequence[Episode]) -> _Timed:
        t = time.perf_counter()
        self.inner.partial_fit(episodes)
        self.acc[0] += time.perf_counter() - t
        return self

    def __deepcopy__(self, memo: dict[int, Any]) -> _Timed:
        import copy

        return _Timed(copy.deepcopy(self.inner, memo), self.acc)


def incremental(v: Variant) -> bool:
    """Whether a variant's learner is incremental (LWPR), so its folds can share training."""
    return v.name.startswith("LWPR")


def _split(n: int, folds: int, seed: int) -> list[np.ndarray]:
    perm = np.random.default_rng(seed).permutation(n)
    return [np.sort(f) for f in np.array_split(perm, folds)]


def plan_cells(
    exp: Experiment,
    prof: Profile,
    paths: dict[DataSpec, Path],
    selection: dict[str, Any],
    cells_dir: Path,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """All cells of an experiment (tasks for :func:`run_cell`)."""
    tasks: list[dict[str, Any]] = []
    # real pushes: the pusher of the recording (the MIT rod, 4.7 mm), not the rig's finger the learners default to
    radius = data_finger_radius(load(SHIPPED_MIT)) if exp.real else None

    def add(
        v: Variant,
        size: int,
        fold: int,
        train: list[tuple[str, list[int]]],
        test: list[tuple[str, list[int]]],
        keep: bool,
        pool: tuple[str, list[int]] | None = None,
        held_out: list[int] | None = None,
    ) -> None:
        t: dict[str, Any] = {
            "experiment": exp.name,
            "variant": v.key(),
            "size": size,
            "fold": fold,
            "settings": variant_settings(v, prof, selection, seed, exp.train_key),
            "train": train,
            "test": test,
            "seed": seed + 1000 * fold + size,
            "keep_prediction": keep,
        }
        if radius is not None and accepts(v, "finger_radius"):
            t["settings"]["finger_radius"] = radius
        t["out"] = str(cells_dir / f"{exp.name}-{v.label.replace(' ', '_')}-n{size}-f{fold}-{cell_id(t)}.json")
        if pool is not None and held_out is not None and incremental(v):
            # the folds of an incremental learner run together (tree cross-validation)
            # keyed by the pool alone: the folds of one pool may train on different sizes (R1)
            members = hashlib.sha1(json.dumps([pool[0], pool[1]]).encode()).hexdigest()[:12]
            t.update(pool=pool, fold_members=held_out, group=f"{exp.name}-{v.label}-{members}")
        tasks.append(t)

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
                    add(v, len(train_i), f, [(str(SHIPPED_MIT), train_i)], [(str(SHIPPED_MIT), test_i)],
                        keep=(f == 0))
                    tasks[-1]["held_out"] = obj
            return tasks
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
                        [(str(SHIPPED_MIT), train_i)],
                        [(str(SHIPPED_MIT), test_i)],
                        keep=(f == 0 and obj == sorted(by_obj)[0]),
                        pool=(str(SHIPPED_MIT), idx),
                        held_out=held_out,
                    )
        return tasks
    if exp.pool:
        for size, spec in zip(exp.sizes, exp.pool, strict=True):
            path = str(paths[spec])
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
                        [(path, train_i)],
                        [(path, test_i)],
                        keep=(f == 0 and size == exp.sizes[-1]),
                        pool=(path, list(range(spec.pushes))),
                        held_out=held,
                    )
        return tasks
    train = [(str(paths[s]), list(range(s.pushes))) for s in exp.train]
    n_test = min(sum(s.pushes for s in exp.test), prof.test_per_fold * prof.folds)
    test: list[tuple[str, list[int]]] = []
    left = n_test
    for s in exp.test:
        take = min(left, s.pushes)
        test.append((str(paths[s]), list(range(take))))
        left -= take
    size = sum(s.pushes for s in exp.train)
    # Generalisation experiments train once on the fixed training set and predict every test push.
    for v in exp.variants:
        add(v, size, 0, train, test, keep=True)
        if incremental(v):
            # costly fits (LWPR) are kept and reused by experiments with the same training set
            t = tasks[-1]
            key = hashlib.sha1(
                json.dumps([t["variant"], t["settings"], t["train"]], sort_keys=True, default=str).encode()
            ).hexdigest()[:16]
            t["model_file"] = str(cells_dir.parent / "models" / f"{v.label.replace(' ', '_')}-{key}.npz")
    return tasks


def execute(
    tasks: Sequence[dict[str, Any]],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    desc: str = "cells",
) -> list[dict[str, Any]]:
    """Run cells (skipping finished ones) locally or on a Dask cluster; results in task order."""
    from tqdm import tqdm

    results: dict[int, dict[str, Any]] = {}
    groups: dict[str, list[int]] = {}
    for i, t in enumerate(tasks):
        groups.setdefault(str(t.get("group", f"cell {i}")), []).append(i)
    todo: list[list[int]] = []
    for members in groups.values():
        if all(Path(tasks[i]["out"]).exists() for i in members):
            for i in members:
                results[i] = json.loads(Path(tasks[i]["out"]).read_text())
        else:
            todo.append(members)
    todo.sort(key=len, reverse=True)  # the long groups first, the single cells fill in
    bar = tqdm(total=len(tasks), initial=len(results), desc=desc, unit="cell", disable=not progress)

    def done(members: list[int], res: list[dict[str, Any]]) -> None:
        for i, r in zip(members, res, strict=True):
            results[i] = r
        bar.update(len(members))

    if todo and scheduler:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed

        with Client(scheduler) as client:
            futs = {client.submit(run_job, [tasks[i] for i in m], pure=False): j for j, m in enumerate(todo)}
            for fut in dask_completed(futs):
                done(todo[futs[fut]], fut.result())
    elif todo and jobs > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            futs2 = {pool.submit(run_job, [tasks[i] for i in m]): j for j, m in enumerate(todo)}
            for fut2 in as_completed(futs2):
                done(todo[futs2[fut2]], fut2.result())
    else:
        for m in todo:
            done(m, run_job([tasks[i] for i in m]))
    bar.close()
    return [results[i] for i in range(len(tasks))]


def run_job(tasks: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One unit of work: a single cell, or the folds of an incremental variant (:func:`run_group`)."""
    if len(tasks) == 1 and "group" not in tasks[0]:
        return [run_cell(tasks[0])]
    return run_group(tasks)


# ---------------------------------------------------------------- model selection
def model_selection(
    variants: Iterable[Variant],
    prof: Profile,
    cache: Path,
    cells_dir: Path,
    *,
    jobs: int,
    scheduler: str | None,
    seed: int,
    progress: bool,
    engine: str = "pybullet",
) -> dict[str, Any]:
    """Choose each learned variant's meta-parameter once, on a separate hold-out set (box pushes
    simulated by the world engine ``engine``).

    KDE variants choose the bandwidth factor ``H`` from ``prof.h_grid``, LWPR
    variants the initial distance metric ``init_D`` from ``prof.lwpr_grid``, by
    the mean ``E_av^norm`` of the hold-out pushes.  Returns ``{label: {name:
    value}}``, kept fixed for every experiment, as in the paper.
    """
    grids: dict[str, tuple[str, tuple[float, ...]]] = {}
    for v in variants:
        if v.name.startswith("KDE") and v.mode == "paper":
            grids[v.label] = ("H", prof.h_grid)
        elif v.name.startswith("LWPR"):
            grids[v.label] = ("init_D", prof.lwpr_grid)
    fixed = {label: {key: grid[0]} for label, (key, grid) in grids.items() if len(grid) < 2}
    searched = [v for v in variants if v.label in grids and v.label not in fixed]
    if not searched:
        return fixed
    n_train, n_test = prof.holdout_pushes
    spec = DataSpec("box", "forward", n_train + n_test, seed + 9001, engine=engine)
    path = str(ensure_dataset(spec, cache, jobs=jobs, progress=progress))
    tasks = []
    for v in searched:
        key, grid = grids[v.label]
        for value in grid:
            s = variant_settings(v, prof, {}, seed)
            s[key] = value
            t: dict[str, Any] = {
                "experiment": "select",
                "variant": v.key(),
                "size": n_train,
                "fold": 0,
                "settings": s,
                "train": [(path, list(range(n_train)))],
                "test": [(path, list(range(n_train, n_train + n_test)))],
                "seed": seed,
                "keep_prediction": False,
            }
            tag = "H" if key == "H" else "D"
            t["out"] = str(cells_dir / f"select-{v.label.replace(' ', '_')}-{tag}{value}-{cell_id(t)}.json")
            tasks.append((v.label, key, value, t))
    res = execute([t for *_x, t in tasks], jobs=jobs, scheduler=scheduler, progress=progress, desc="model selection")
    best: dict[str, tuple[str, float, float]] = {}
    for (label, key, value, _t), r in zip(tasks, res, strict=True):
        vals = [p["e_av_norm"] for p in r["per_push"] if np.isfinite(p["e_av_norm"])]
        score = float(np.mean(vals)) if vals else float("inf")
        if label not in best or score < best[label][2]:
            best[label] = (key, float(value), score)
    return {**fixed, **{label: {key: value} for label, (key, value, _s) in best.items()}}


def learned_bandwidths(
    variants: Iterable[Variant],
    exps: Sequence[Experiment],
    prof: Profile,
    cache: Path,
    *,
    jobs: int,
    seed: int,
    progress: bool,
    engine: str = "pybullet",
) -> dict[str, Any]:
    """Bandwidth multipliers of the LB+C variants, chosen once per kind of training pushes.

    For each ``train_key`` of the experiments (e.g. ``box-forward``) a separate hold-out
    dataset of ``prof.bandwidth_pushes`` pushes (:func:`~pushpredict.experiments.spec.bandwidth_spec`)
    is simulated and the variant fitted on it with ``bandwidths="learned"`` (its own held-out
    share, within ``prof.selection_budget``); every cell of those experiments then uses the
    chosen multipliers (as the paper fixed its bandwidths once).  Returns
    ``{"<label>@<key>": scales}``.
    """
    from tqdm import tqdm

    from pushpredict.experiments.spec import bandwidth_spec

    learned = [v for v in variants if v.mode == "learned"]
    keys = sorted({e.train_key for e in exps if e.train_key})
    jobs_: list[tuple[Variant, str, str]] = []
    for key in keys:
        spec = bandwidth_spec(key, prof, seed, engine)
        path = str(ensure_dataset(spec, cache, jobs=jobs, progress=progress))
        jobs_ += [(v, key, path) for v in learned]
    out: dict[str, Any] = {}
    bar = tqdm(total=len(jobs_), desc="bandwidths", unit="fit", disable=not progress)
    for v, key, path in jobs_:
        s = variant_settings(v, prof, {}, seed)
        model = make(v, s).fit(load(path))
        out[f"{v.label}@{key}"] = model.learned_scales()
        out[f"{v.label}@{key}:selection"] = model.selection_
        bar.update(1)
    bar.close()
    return out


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
    from pushpredict.experiments.spec import build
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
        tasks = plan_cells(e, prof, paths, selection, cells_dir, seed)
        results[e.name] = execute(tasks, jobs=jobs, scheduler=scheduler, progress=progress, desc=e.name)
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
    from pushpredict.experiments.spec import build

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
        tasks = plan_cells(e, prof, paths, selection, cells_dir, seed)
        missing = sum(1 for t in tasks if not Path(t["out"]).exists())
        if missing:
            log(f"[report] {name}: {missing} of {len(tasks)} cells not finished; left out")
            unfinished.append(name)
            continue
        results[name] = [json.loads(Path(t["out"]).read_text()) for t in tasks]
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
    from pushpredict.experiments.spec import EXPERIMENTS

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
