"""Benchmark of the MuJoCo world engine (rig_sim.mujoco_rig) beside the PyBullet rig.

For each object, the same seeded forward pushes (same object pose, physics
variation and push line) are simulated in both engines on one core, back to
back as dataset generation runs them (``simulate_push``: building the scene,
settling, the 10 s trial).  Prints pushes per second per core of each engine
with the ratio MuJoCo / PyBullet (the baseline, measured in the same run),
and what the two realities do with the same pushes: the fraction of pushes
after which the object has tipped (final tilt of its up axis > 45 degrees)
and the median distance between the two engines' final object positions.
(For the box and the polyflap a tilt of the up axis above 45 degrees means it
toppled; for the cylinder, lying on its side, that it rolled.)

Run: .venv/bin/python bench/bench_mujoco.py [--pushes N] [--objects box polyflap cylinder]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from rig_sim.dataset import PushOptions, simulate_push
from rig_sim.world import load_world


def _tilt_deg(quat0: np.ndarray, quat1: np.ndarray) -> float:
    """Angle (deg) between the object's up axis (object-frame z) before and after the push."""
    z0 = Rotation.from_quat(quat0).apply([0.0, 0.0, 1.0])
    z1 = Rotation.from_quat(quat1).apply([0.0, 0.0, 1.0])
    return float(np.degrees(np.arccos(np.clip(z0 @ z1, -1.0, 1.0))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--pushes", type=int, default=40, help="pushes per object and engine (default 40)")
    ap.add_argument("--objects", nargs="+", default=["box", "polyflap", "cylinder"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    world = load_world()
    simulate_push("box", "forward", 0, world, PushOptions(engine="mujoco"))  # import / warm-up
    simulate_push("box", "forward", 0, world)
    for obj in args.objects:
        seqs = np.random.SeedSequence(args.seed).spawn(args.pushes)
        res: dict[str, list] = {}
        secs: dict[str, float] = {}
        for engine in ("pybullet", "mujoco"):
            t0 = time.perf_counter()
            res[engine] = [
                simulate_push(obj, "forward", s, world, PushOptions(engine=engine, ground_truth=True)) for s in seqs
            ]
            secs[engine] = time.perf_counter() - t0
        rate = {e: args.pushes / secs[e] for e in secs}
        tipped = {
            e: np.mean([_tilt_deg(r.episode.object_quat[0], r.episode.object_quat[-1]) > 45.0 for r in res[e]])
            for e in res
        }
        gap = np.median(
            [
                np.linalg.norm(a.episode.object_pos[-1] - b.episode.object_pos[-1])
                for a, b in zip(res["pybullet"], res["mujoco"], strict=True)
            ]
        )
        pen = {e: max(r.penetration_max for r in res[e]) for e in res}
        print(
            f"{obj:9s} pybullet {rate['pybullet']:6.2f} pushes/s/core (baseline)  "
            f"mujoco {rate['mujoco']:6.2f} pushes/s/core  ({rate['mujoco'] / rate['pybullet']:.2f} x baseline)"
        )
        print(
            f"{'':9s} up axis turned > 45 deg: pybullet {tipped['pybullet']:.0%}, "
            f"mujoco {tipped['mujoco']:.0%} of {args.pushes}; "
            f"median final-position gap {gap * 1e3:.1f} mm; max finger penetration "
            f"pybullet {pen['pybullet'] * 1e3:.1f} mm, mujoco {pen['mujoco'] * 1e3:.1f} mm"
        )


if __name__ == "__main__":
    main()
