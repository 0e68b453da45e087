"""Model selection: the learned variants' meta-parameters, chosen once before the experiments run.

Owned here: the hold-out choice of the kernel variants' bandwidth factor ``H`` and the LWPR
variants' initial distance metric ``init_D`` (:func:`model_selection`, run as cells named
``select-...``), and the LB+C variants' bandwidth multipliers per kind of training pushes
(:func:`learned_bandwidths`).  Both results go into the run's ``selection.json`` and stay fixed
for every experiment, as in the paper.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from pushpredict.experiments.cells import Cell, execute, ref
from pushpredict.experiments.data import ensure_dataset
from pushpredict.experiments.episodes import load
from pushpredict.experiments.settings import make, variant_settings
from pushpredict.experiments.spec import DataSpec, Experiment, Profile, Variant, bandwidth_spec
from rig_sim.workers import die_with_parent


def selection_grids(variants: Iterable[Variant], prof: Profile) -> dict[str, tuple[str, tuple[float, ...]]]:
    """``{label: (setting, candidates)}`` of the variants whose meta-parameter is chosen: the paper's
    kernel variants ``H`` from ``prof.h_grid``, the LWPR variants ``init_D`` from ``prof.lwpr_grid``."""
    grids: dict[str, tuple[str, tuple[float, ...]]] = {}
    for v in variants:
        family = v.family
        if family == "kernel" and v.mode == "paper":
            grids[v.label] = ("H", prof.h_grid)
        elif family == "lwpr":
            grids[v.label] = ("init_D", prof.lwpr_grid)
    return grids


def selection_cells(
    searched: Sequence[Variant],
    grids: dict[str, tuple[str, tuple[float, ...]]],
    prof: Profile,
    path: str,
    cells_dir: Path,
    seed: int,
) -> list[tuple[str, str, float, Cell]]:
    """The model-selection cells: ``(label, setting, value, cell)`` for each candidate value of
    each searched variant, trained and tested on the hold-out bag ``path``."""
    n_train, n_test = prof.holdout_pushes
    out = []
    for v in searched:
        key, grid = grids[v.label]
        for value in grid:
            s = variant_settings(v, prof, {})
            s[key] = value
            tag = "H" if key == "H" else "D"
            cell = Cell(
                experiment="select",
                variant=v,
                size=n_train,
                fold=0,
                settings=s,
                train=(ref(path, range(n_train)),),
                test=(ref(path, range(n_train, n_train + n_test)),),
                seed=seed,
                cells_dir=cells_dir,
                stem=f"select-{v.label.replace(' ', '_')}-{tag}{value}",
            )
            out.append((v.label, key, value, cell))
    return out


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

    Kernel variants choose the bandwidth factor ``H`` from ``prof.h_grid``, LWPR
    variants the initial distance metric ``init_D`` from ``prof.lwpr_grid``
    (:func:`selection_grids`), by the mean ``E_av^norm`` of the hold-out pushes.  Returns
    ``{label: {name: value}}``, kept fixed for every experiment, as in the paper.
    """
    variants = list(variants)
    grids = selection_grids(variants, prof)
    fixed = {label: {key: grid[0]} for label, (key, grid) in grids.items() if len(grid) < 2}
    searched = [v for v in variants if v.label in grids and v.label not in fixed]
    if not searched:
        return fixed
    n_train, n_test = prof.holdout_pushes
    spec = DataSpec("box", "forward", n_train + n_test, seed + 9001, engine=engine)
    path = str(ensure_dataset(spec, cache, jobs=jobs, progress=progress))
    planned = selection_cells(searched, grids, prof, path, cells_dir, seed)
    res = execute([c for *_x, c in planned], jobs=jobs, scheduler=scheduler, progress=progress,
                  desc="model selection")
    best: dict[str, tuple[str, float, float]] = {}
    for (label, key, value, _c), r in zip(planned, res, strict=True):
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

    learned = [v for v in variants if v.mode == "learned"]
    keys = sorted({e.train_key for e in exps if e.train_key})
    jobs_: list[tuple[Variant, str, str]] = []
    for key in keys:
        spec = bandwidth_spec(key, prof, seed, engine)
        path = str(ensure_dataset(spec, cache, jobs=jobs, progress=progress))
        jobs_ += [(v, key, path) for v in learned]
    found: dict[int, tuple[Any, Any]] = {}
    bar = tqdm(total=len(jobs_), desc="bandwidths", unit="fit", disable=not progress)
    if jobs > 1 and len(jobs_) > 1:  # independent fits: one per worker process
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                 initializer=die_with_parent) as pool:
            futs = {pool.submit(_fit_bandwidths, v, prof, path): i for i, (v, _key, path) in enumerate(jobs_)}
            for fut in as_completed(futs):
                found[futs[fut]] = fut.result()
                bar.update(1)
    else:
        for i, (v, _key, path) in enumerate(jobs_):
            found[i] = _fit_bandwidths(v, prof, path)
            bar.update(1)
    bar.close()
    out: dict[str, Any] = {}
    for i, (v, key, _path) in enumerate(jobs_):  # in plan order, whatever order the fits ended in
        out[f"{v.label}@{key}"], out[f"{v.label}@{key}:selection"] = found[i]
    return out


def _fit_bandwidths(v: Variant, prof: Profile, path: str) -> tuple[Any, Any]:
    """One LB+C fit on a hold-out dataset: its bandwidth multipliers and the selection's record."""
    model: Any = make(v, variant_settings(v, prof, {})).fit(load(path))
    return model.learned_scales(), model.selection_
