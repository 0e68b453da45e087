"""The experiments' datasets: the cache of simulated datasets and the shipped real pushes.

Owned here: where a simulated dataset (:class:`~pushpredict.experiments.spec.DataSpec`) is cached
(``<cache>/<spec.key()>.mcap``), simulating it when the bag is missing, and the path of the MIT
MCube sample shipped in ``bags/`` that the real-data experiments (R1, R2) run on.
"""

from __future__ import annotations

from pathlib import Path

from pushpredict.experiments.spec import DataSpec
from pushpredict_data.bags import write_episodes

#: The real pushes of experiments R1 and R2 (50 pushes of four MIT MCube shapes).
SHIPPED_MIT = Path(__file__).resolve().parents[2] / "bags" / "mit-abs-sample.mcap"


def dataset_path(spec: DataSpec, cache: Path) -> Path:
    """The bag of dataset ``spec`` in the folder ``cache`` (whether or not it exists yet)."""
    return cache / f"{spec.key()}.mcap"


def ensure_dataset(spec: DataSpec, cache: Path, jobs: int = 1, progress: bool = True) -> Path:
    """Simulate and cache a dataset unless its bag exists already; returns the bag's path."""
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
