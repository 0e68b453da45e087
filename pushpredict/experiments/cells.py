"""Cells: one predictor variant, one training set, one test set; running them and their files.

Owned here: the :class:`Cell` record and its id (:func:`cell_id`, which names the cell's result
file, so a resumed run finds the cells it finished), training and scoring one cell
(:func:`run_cell`, :func:`evaluate_cell`), the folds of an incremental learner trained as one
tree (:func:`run_group`), the cell files (JSON, written atomically, in ``DIR/cells/``), and running
many cells in local processes or on a Dask cluster (:func:`execute`; the cluster's workers must
see ``DIR`` on a shared file system).  A cell is a pure function of its record.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pushpredict.evaluation import ground_truth_of, push_scores, rollout_episodes
from pushpredict.experiments.episodes import select_refs
from pushpredict.experiments.settings import make
from pushpredict.experiments.spec import Variant
from pushpredict_core.episode import Episode
from pushpredict_core.errors import PushPredictError, ValidationError
from rig_sim.workers import die_with_parent

#: Points sampled on the object's surface per scored push.
N_POINTS = 200

#: Episodes of a bag: its path and the indices of the episodes in it.
Ref = tuple[str, tuple[int, ...]]


def ref(path: str | Path, indices: Sequence[int]) -> Ref:
    """A :data:`Ref` to episodes ``indices`` of the bag ``path``."""
    return (str(path), tuple(int(i) for i in indices))


@dataclass(frozen=True)
class FoldGroup:
    """The folds of an incremental learner's variant on one pool, run together (tree cross-validation).

    ``name`` is shared by the group's cells; ``pool`` holds every push the folds split;
    ``members`` are this cell's fold (its held-out pushes).
    """

    name: str
    pool: Ref
    members: tuple[int, ...]


@dataclass(frozen=True)
class Cell:
    """One cell: ``variant`` with ``settings``, trained on ``train``, predicting ``test``.

    ``size`` is the training size of the learning curve, ``fold`` the cross-validation fold,
    ``seed`` the seed of its rollouts and scores.  The result file is
    ``cells_dir / f"{stem}-{id}.json"`` (:attr:`out`).  ``keep_prediction``: also keep the first
    test push's predicted poses (for the filmstrips); ``held_out``: the shape left out of the
    training set (R2); ``model_file``: where the fitted model is kept for other cells that train
    the same variant on the same pushes; ``group``: set on the folds of an incremental learner.
    ``settings`` is not to be changed after the cell is made (it is part of the id).
    """

    experiment: str
    variant: Variant
    size: int
    fold: int
    settings: dict[str, Any]
    train: tuple[Ref, ...]
    test: tuple[Ref, ...]
    seed: int
    cells_dir: Path
    stem: str
    keep_prediction: bool = False
    held_out: str | None = None
    model_file: Path | None = None
    group: FoldGroup | None = None

    @property
    def id(self) -> str:
        return cell_id(self)

    @property
    def out(self) -> Path:
        """The cell's result file."""
        return self.cells_dir / f"{self.stem}-{self.id}.json"


def cell_id(cell: Cell) -> str:
    """The cell's id: a hash of what its result depends on (experiment, variant, size, fold,
    settings, training and test pushes).

    These are the keys, and the JSON, of the task dicts that named the cell files before
    :class:`Cell` existed (``variant`` as :meth:`Variant.key`, the pushes as ``[[path, [i, ...]],
    ...]``), so the files of runs made by the old code are found again.
    """
    text = json.dumps(
        {
            "experiment": cell.experiment,
            "variant": cell.variant.key(),
            "size": cell.size,
            "fold": cell.fold,
            "settings": cell.settings,
            "train": cell.train,
            "test": cell.test,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def predict_episodes(model: Any, episodes: Sequence[Episode], seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Open-loop predictions (positions, quaternions) of each test episode."""
    return [(p, q) for p, q, _c in rollout_episodes(model, episodes, seed)]


def errors_of(
    episodes: Sequence[Episode], preds: Sequence[tuple[np.ndarray, np.ndarray]], seed: int
) -> list[dict[str, float]]:
    """Per-push errors against the exact object poses where the episodes have them (simulated data),
    else the observed ones; the models train on the observed poses and roll out from the first one."""
    return [asdict(pe) for pe in push_scores(episodes, preds, n_points=N_POINTS, seed=seed)]


def read_cell(path: Path) -> dict[str, Any]:
    """A finished cell's result."""
    return dict(json.loads(path.read_text()))


def run_cell(cell: Cell) -> dict[str, Any]:
    """Train one variant and predict its test pushes; write and return the cell's result."""
    if cell.out.exists():
        return read_cell(cell.out)
    t0 = time.perf_counter()
    train = select_refs(cell.train)
    try:
        model = _fit_or_reuse(cell, train)
    except PushPredictError as exc:
        return _write_cell(cell, _cell_head(cell, len(train)), error=str(exc), t0=t0)
    return evaluate_cell(cell, model, n_train=len(train), fit_s=time.perf_counter() - t0, t0=t0)


def _fit_or_reuse(cell: Cell, train: list[Episode]) -> Any:
    """Fit the cell's model, or load it from ``cell.model_file`` when another experiment
    already fitted the same variant, settings and training pushes (A and S1 share theirs).

    The file is the project's model format (npz + JSON, no pickle), written atomically;
    a loaded model predicts exactly as the fitted one (tested in the model-file round trips).
    """
    from pushpredict_core.modelfile import load_model, save_model

    path = cell.model_file
    if path is not None and path.exists():
        model, _meta = load_model(path)
        return model
    model = make(cell.variant, cell.settings).fit(train)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_model(path, model)
    return model


def _cell_head(cell: Cell, n_train: int) -> dict[str, Any]:
    v = cell.variant
    result: dict[str, Any] = {
        "experiment": cell.experiment, "size": cell.size, "fold": cell.fold, "settings": cell.settings,
    }
    n_test = sum(len(idx) for _p, idx in cell.test)
    result.update({"predictor": v.name, "param": v.param, "label": v.label, "n_train": n_train, "n_test": n_test})
    if cell.held_out is not None:  # R2: the shape left out of the training set
        result["held_out"] = cell.held_out
    return result


def evaluate_cell(cell: Cell, model: Any, *, n_train: int, fit_s: float, t0: float) -> dict[str, Any]:
    """Predict a cell's test pushes with a trained ``model``; write and return the cell's result."""
    result = _cell_head(cell, n_train)
    t1 = time.perf_counter()
    try:
        test = select_refs(cell.test)
        preds = predict_episodes(model, test, seed=cell.seed)
        result["per_push"] = errors_of(test, preds, seed=cell.seed)
        result["ground_truth"] = ground_truth_of(test)
        result["fit_s"] = fit_s
        result["predict_s"] = time.perf_counter() - t1
        if cell.keep_prediction and preds:
            npz = cell.out.with_suffix(".npz")
            tmpz = npz.with_name(f".{npz.stem}.tmp.npz")
            np.savez_compressed(tmpz, pos=preds[0][0], quat=preds[0][1])
            os.replace(tmpz, npz)
            result["prediction"] = {"npz": str(npz), "bag": cell.test[0][0], "index": cell.test[0][1][0]}
    except PushPredictError as exc:
        return _write_cell(cell, result, error=str(exc), t0=t0)
    return _write_cell(cell, result, error=None, t0=t0)


def _write_cell(cell: Cell, result: dict[str, Any], *, error: str | None, t0: float) -> dict[str, Any]:
    """Write the cell's result file atomically (a temporary name, then a rename)."""
    if error is not None:
        result["per_push"] = []
    result["error"] = error
    result["wall_s"] = time.perf_counter() - t0
    out = cell.out
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(result))
    os.replace(tmp, out)
    return result


def run_group(cells: Sequence[Cell]) -> list[dict[str, Any]]:
    """The cross-validation folds of one incremental variant (LWPR), by tree cross-validation.

    ``cells`` are the folds' cells in fold order; each names its held-out pushes
    (``group.members``) and they partition the common ``group.pool``, so the training
    set of fold k (the other folds) is exactly that of :func:`run_cell`.
    """
    from pushpredict.experiments.incremental import tree_cross_validate

    outs = [c.out for c in cells]
    if all(p.exists() for p in outs):
        return [read_cell(p) for p in outs]
    groups = [c.group for c in cells]
    if len(cells) < 2 or any(g is None for g in groups):
        return [run_cell(c) for c in cells]
    t0 = time.perf_counter()
    first = cells[0].group
    assert first is not None
    path, pool = first.pool
    members = [list(g.members) for g in groups if g is not None]
    flat = sorted(i for m in members for i in m)
    if flat != sorted(pool) or any(g is not None and g.pool[0] != path for g in groups):
        raise ValidationError(f"group {first.name}: the folds do not partition the pool")
    for c, m in zip(cells, members, strict=True):
        if sorted(i for _p, idx in c.train for i in idx) != sorted(set(pool) - set(m)):
            raise ValidationError(f"group {first.name}: fold {c.fold} does not train on the other folds")
    v = cells[0].variant
    chunks = [select_refs([(path, m)]) for m in members]
    n_train = [len(pool) - len(m) for m in members]
    train_s = [0.0]

    def new_model() -> Any:
        return _Timed(make(v, cells[0].settings), train_s)

    def evaluate(k: int, model: Any) -> dict[str, Any]:
        if outs[k].exists():
            return read_cell(outs[k])
        fit_s = train_s[0] / len(cells)  # the tree's training time, shared equally
        return evaluate_cell(cells[k], model.inner, n_train=n_train[k], fit_s=fit_s, t0=t0)

    try:
        return tree_cross_validate(new_model, chunks, evaluate)
    except PushPredictError as exc:
        return [
            _write_cell(c, _cell_head(c, n), error=str(exc), t0=t0)
            for c, n in zip(cells, n_train, strict=True)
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


def run_job(cells: Sequence[Cell]) -> list[dict[str, Any]]:
    """One unit of work: a single cell, or the folds of an incremental variant (:func:`run_group`)."""
    if len(cells) == 1 and cells[0].group is None:
        return [run_cell(cells[0])]
    return run_group(cells)


def execute(
    cells: Sequence[Cell],
    *,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    desc: str = "cells",
) -> list[dict[str, Any]]:
    """Run cells (skipping finished ones) locally or on a Dask cluster; results in the cells' order."""
    from tqdm import tqdm

    results: dict[int, dict[str, Any]] = {}
    groups: dict[str, list[int]] = {}
    for i, c in enumerate(cells):
        groups.setdefault(c.group.name if c.group is not None else f"cell {i}", []).append(i)
    todo: list[list[int]] = []
    for members in groups.values():
        if all(cells[i].out.exists() for i in members):
            for i in members:
                results[i] = read_cell(cells[i].out)
        else:
            todo.append(members)
    todo.sort(key=len, reverse=True)  # the long groups first, the single cells fill in
    bar = tqdm(total=len(cells), initial=len(results), desc=desc, unit="cell", disable=not progress)

    def done(members: list[int], res: list[dict[str, Any]]) -> None:
        for i, r in zip(members, res, strict=True):
            results[i] = r
        bar.update(len(members))

    if todo and scheduler:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed

        with Client(scheduler) as client:
            futs = {client.submit(run_job, [cells[i] for i in m], pure=False): j for j, m in enumerate(todo)}
            for fut in dask_completed(futs):
                done(todo[futs[fut]], fut.result())
    elif todo and jobs > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                 initializer=die_with_parent) as pool:
            futs2 = {pool.submit(run_job, [cells[i] for i in m]): j for j, m in enumerate(todo)}
            for fut2 in as_completed(futs2):
                done(todo[futs2[fut2]], fut2.result())
    else:
        for m in todo:
            done(m, run_job([cells[i] for i in m]))
    bar.close()
    return [results[i] for i in range(len(cells))]
