from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture()
def mit_dir() -> Path:
    """A vendored 12-file subset of the MIT MCube ABS sample (3 pushes per shape) and its meshes."""
    return DATA / "mit-push" / "abs" / "train"


@pytest.fixture()
def renamed_predictors(monkeypatch: pytest.MonkeyPatch) -> None:
    """Registers, for one test, two predictors whose names say nothing of their kind: ``SMOOTH-GA``
    (KDEF-GA under another name, family ``kernel``) and ``RESID-GA`` (HYBRID-KDEF-GA under another
    name, family ``hybrid``); code that tests the family, not the name, treats them as their kind."""
    from pushpredict_core.predictors import base

    base.available_predictors()  # load the built-ins and plug-ins first
    for name, like in (("SMOOTH-GA", "KDEF-GA"), ("RESID-GA", "HYBRID-KDEF-GA")):
        parent = base.get_predictor_class(like)
        monkeypatch.setitem(base._REGISTRY, name, type(name.replace("-", ""), (parent,), {"name": name}))
