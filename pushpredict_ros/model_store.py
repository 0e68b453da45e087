"""Model generations of the node suite on disk (one folder per training run).

A generation is a folder ``model_NNNN`` in the model directory holding one
:mod:`pushpredict_core.modelfile` file per predictor (``<predictor>.npz``). It is written as a
hidden temporary folder and renamed when every file is complete, so a reader never sees a
partial generation; a writer killed before the rename (kill -9) leaves only that hidden folder,
which :func:`remove_partial_generations` deletes when the trainer starts again. A single model
file (``*.npz``) is also accepted wherever a generation is.
Files are named after the model: ``<predictor>.npz``, or ``<predictor>@<object>.npz`` when a
generation holds models of several objects (``<predictor>@all.npz``: trained on all of them).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from pushpredict_core.errors import ModelFileError
from pushpredict_core.modelfile import load_model, save_model
from pushpredict_core.predictors.base import Predictor

GENERATION_PREFIX = "model_"
#: Object key of a model trained on every object's episodes: ``<predictor>@all``.
ALL_OBJECTS = "all"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_@" else "_" for c in name)


def save_generation(
    folder: str | Path,
    index: int,
    predictors: dict[str, Predictor],
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write fitted predictors (name -> predictor) as generation ``index``; returns its folder."""
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{GENERATION_PREFIX}{index:04d}"
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=root))
    try:
        for name, model in predictors.items():
            save_model(tmp / f"{_safe(name)}.npz", model, extra={**(extra or {}), "name": name})
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def remove_partial_generations(folder: str | Path) -> list[Path]:
    """Delete the hidden temporary folders of generations whose writing never finished.

    Only the trainer writes generations into its model folder, so at its start every
    ``.model_NNNN.*`` folder there is left by a writer that was killed. Returns what was removed.
    """
    root = Path(folder)
    if not root.is_dir():
        return []
    partial = sorted(p for p in root.glob(f".{GENERATION_PREFIX}[0-9]*.*") if p.is_dir())
    for p in partial:
        shutil.rmtree(p, ignore_errors=True)
    return partial


def load_generation(path: str | Path) -> dict[str, Predictor]:
    """Predictors of a generation folder or of one model file (name -> fitted predictor)."""
    p = Path(path)
    files = sorted(p.glob("*.npz")) if p.is_dir() else [p]
    if not p.exists():
        raise ModelFileError(f"{p}: no such model file or folder")
    if not files:
        raise ModelFileError(f"{p}: holds no model files (*.npz)")
    out: dict[str, Predictor] = {}
    for f in files:
        model, meta = load_model(f)
        out[str(meta.get("name", model.name))] = model
    return out


def generations(folder: str | Path) -> list[Path]:
    """Complete generation folders in ``folder``, oldest first."""
    root = Path(folder)
    if not root.is_dir():
        return []
    return sorted(p for p in root.glob(f"{GENERATION_PREFIX}[0-9]*") if p.is_dir())


def latest_generation(folder: str | Path) -> Path | None:
    gens = generations(folder)
    return gens[-1] if gens else None


def next_generation_index(folder: str | Path) -> int:
    gens = generations(folder)
    return int(gens[-1].name[len(GENERATION_PREFIX) :]) + 1 if gens else 0
