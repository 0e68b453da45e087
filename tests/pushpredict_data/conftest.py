from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture()
def mit_dir() -> Path:
    """A vendored 12-file subset of the MIT MCube ABS sample (3 pushes per shape) and its meshes."""
    return DATA / "mit-push" / "abs" / "train"
