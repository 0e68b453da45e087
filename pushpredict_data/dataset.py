"""The recorder's dataset folder: one small MCAP bag per push episode.

A dataset folder holds ``episode_NNNNNN.mcap`` files (six-digit index from 0), each
written under a temporary name and renamed when complete
(:class:`pushpredict_data.bags.BagWriter`), so a reader never sees half an episode
and killing the recorder never damages earlier ones.  Other ``*.mcap`` bags in the
folder (not starting with ``episode_`` or ``.``) are read after the episodes; a
folder with a ``metadata.yaml`` is one rosbag2 directory bag, not a dataset folder.

Written by the recorder node; read by the trainer and replay nodes and by every
command that takes a dataset.
"""

from __future__ import annotations

from pathlib import Path

from pushpredict_core.episode import Episode
from pushpredict_core.errors import BagError
from pushpredict_data.bags import read_episodes

EPISODE_GLOB = "episode_*.mcap"


def episode_path(folder: Path, index: int) -> Path:
    """File of episode ``index`` in a dataset folder."""
    return folder / f"episode_{index:06d}.mcap"


def dataset_files(path: str | Path) -> list[Path]:
    """The bags of a dataset: a folder of ``episode_*.mcap`` files (sorted), or one bag."""
    p = Path(path)
    if p.is_dir() and not (p / "metadata.yaml").exists():
        return sorted(p.glob(EPISODE_GLOB)) + sorted(
            q for q in p.glob("*.mcap") if not q.name.startswith(("episode_", "."))
        )
    if not p.exists():
        raise BagError(f"{p}: no such file or folder")
    return [p]


def read_dataset(path: str | Path) -> list[Episode]:
    """All episodes of a dataset folder (see :func:`dataset_files`) or of one bag, in order."""
    eps: list[Episode] = []
    for f in dataset_files(path):
        eps.extend(read_episodes(f))
    return eps


def next_index(folder: Path) -> int:
    """One more than the highest episode index in ``folder`` (0 if none)."""
    idx = [
        int(p.stem.split("_")[1])
        for p in folder.glob(EPISODE_GLOB)
        if p.stem.split("_")[1].isdigit()
    ]
    return max(idx) + 1 if idx else 0
