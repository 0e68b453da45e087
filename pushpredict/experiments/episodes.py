"""The experiments' episodes: bags read once per process and test/training sets picked from them.

Owned here (not by the runner) so that the report, which draws filmstrips of recorded pushes,
and the runner both read them without importing each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from pushpredict_core.episode import Episode
from pushpredict_data.bags import read_episodes

_EP_CACHE: dict[str, list[Episode]] = {}


def load(path: str | Path) -> list[Episode]:
    """Episodes of a bag, memoised per process (workers reuse them across cells)."""
    key = str(path)
    if key not in _EP_CACHE:
        _EP_CACHE[key] = read_episodes(path)
    return _EP_CACHE[key]


def select_refs(refs: Sequence[tuple[str, Sequence[int]]]) -> list[Episode]:
    out: list[Episode] = []
    for path, idx in refs:
        eps = load(path)
        out.extend(eps[i] for i in idx)
    return out
