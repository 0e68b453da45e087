"""Calibration of KDEF sampling (issue 16 part 3): how often the true final position lies in the predicted 90 % region.

    .venv/bin/python scripts/coverage_kdef.py [--out out/coverage] [--train 200] [--test 40] [--samples 20]
                                         [--predictor KDEF-GA] [--jobs 1]

Simulates (or reuses, cached in ``--out``) ``--train`` training and ``--test`` test box pushes of the
rig's default world (seeds 11 / 99, as scripts/accuracy_box.py), fits the predictor with its default
settings, draws ``--samples`` sampled open-loop rollouts per test push
(:func:`pushpredict_core.rollout.sampled_rollouts`) and checks, in the table plane (x, y), whether
the exact final object position lies in the predicted 90 % region, two ways:

- ``gaussian``: the ellipse of the samples' mean and covariance holding 90 % of a normal
  distribution (squared Mahalanobis distance <= 4.605, the chi-square(2) 90 % quantile);
- ``radial``: the disc around the samples' mean whose radius is the 90th percentile of the samples'
  distances to it.

Both regions are widened by ``--floor`` (default 1 mm) so that a prediction of "no motion" with no
spread covers an object that did not move either (exact poses still jitter by a fraction of a
millimetre).  Prints the coverage of each, the median region size, how the misses split into
moving and barely moving pushes, and how much wider the radial regions would have to be for 90 %;
writes ``<out>/coverage-<predictor>-<bandwidths>.json``.  Predictors without a conditional
density (LWPR, physics, static, attached) have no sampled rollouts and are refused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pushpredict.evaluation import truth_poses  # noqa: E402
from pushpredict_core.predictors.base import make_predictor  # noqa: E402
from pushpredict_core.rollout import sampled_rollouts  # noqa: E402
from pushpredict_data.bags import read_all  # noqa: E402

CHI2_2_90 = 4.605170185988091  # chi-square quantile, 2 degrees of freedom, 0.9


def simulate(out: Path, name: str, pushes: int, seed: int, jobs: int) -> Path:
    path = out / f"{name}.mcap"
    if not path.exists():
        cmd = [sys.executable, "-m", "pushpredict.cli", "simulate", "--object", "box", "--pushes", str(pushes),
               "--seed", str(seed), "--jobs", str(jobs), "--no-progress", "--out", str(path)]
        subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return path


def coverage(samples_xy: np.ndarray, truth_xy: np.ndarray, floor: float) -> dict[str, Any]:
    """Coverage of the 90 % regions of samples ``(N, S, 2)`` for true positions ``(N, 2)``."""
    mean = samples_xy.mean(axis=1)
    d = samples_xy - mean[:, None]
    n = samples_xy.shape[1]
    cov = np.einsum("nsi,nsj->nij", d, d) / max(n - 1, 1)
    # widen by the floor (isotropic) so that zero-spread predictions have a region
    cov = cov + (floor**2 / CHI2_2_90) * np.eye(2)
    e = truth_xy - mean
    m2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e)
    in_gauss = m2 <= CHI2_2_90
    r90 = np.quantile(np.linalg.norm(d, axis=-1), 0.9, axis=1) + floor
    dist = np.linalg.norm(e, axis=1)
    in_radial = dist <= r90
    return {"gaussian": in_gauss, "radial": in_radial, "r90": r90, "distance": dist}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/coverage")
    ap.add_argument("--train", type=int, default=200)
    ap.add_argument("--test", type=int, default=40)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--predictor", default="KDEF-GA")
    ap.add_argument("--floor", type=float, default=1e-3, help="m added to every region (default 1 mm)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rule-of-thumb", action="store_true", help="the paper's bandwidths instead of learned ones")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train = read_all([simulate(out, f"train-{args.train}", args.train, 11, args.jobs)])
    test = read_all([simulate(out, f"test-{args.test}", args.test, 99, args.jobs)])
    t0 = time.perf_counter()
    kw: dict[str, Any] = {"param": "quat"} if args.predictor.startswith("KDE") else {}
    if args.rule_of_thumb:
        kw["bandwidths"] = "rule-of-thumb"
    model = make_predictor(args.predictor, **kw).fit(train)
    fit_s = time.perf_counter() - t0
    if len({e.n_steps for e in test}) != 1:
        raise SystemExit("test pushes of different lengths: not supported here")
    fp = np.stack([e.finger_pos for e in test])
    fq = np.stack([e.finger_quat for e in test])
    op = np.stack([e.object_pos[0] for e in test])
    oq = np.stack([e.object_quat[0] for e in test])
    t0 = time.perf_counter()
    sp, _sq, _sc = sampled_rollouts(model, fp, fq, op, oq, args.samples, rng=args.seed)
    sample_s = time.perf_counter() - t0
    truth = np.stack([truth_poses(e)[0][-1] for e in test])
    start = np.stack([truth_poses(e)[0][0] for e in test])
    cov = coverage(sp[:, :, -1, :2], truth[:, :2], args.floor)
    moved = np.linalg.norm(truth[:, :2] - start[:, :2], axis=1) > 0.03
    # how much wider the radial regions would have to be to hold 90 % of the truths
    need = float(np.quantile((cov["distance"] - args.floor) / np.maximum(cov["r90"] - args.floor, 1e-12), 0.9))
    res = {
        "bandwidths": "rule-of-thumb" if args.rule_of_thumb else "learned",
        "widen_radial_for_90": need,
        "predictor": args.predictor, "train": len(train), "test": len(test), "samples": args.samples,
        "floor_m": args.floor, "fit_s": fit_s, "sampling_s": sample_s,
        "coverage_gaussian": float(cov["gaussian"].mean()), "coverage_radial": float(cov["radial"].mean()),
        "median_r90_m": float(np.median(cov["r90"])), "median_final_error_m": float(np.median(cov["distance"])),
        "moving_pushes": int(moved.sum()),
        "coverage_gaussian_moving": float(cov["gaussian"][moved].mean()) if moved.any() else None,
        "coverage_gaussian_rest": float(cov["gaussian"][~moved].mean()) if (~moved).any() else None,
        "coverage_radial_moving": float(cov["radial"][moved].mean()) if moved.any() else None,
        "coverage_radial_rest": float(cov["radial"][~moved].mean()) if (~moved).any() else None,
    }
    tag = "rule-of-thumb" if args.rule_of_thumb else "learned"
    (out / f"coverage-{args.predictor}-{tag}.json").write_text(json.dumps(res, indent=1))
    print(f"{args.predictor}: {len(test)} test pushes ({int(moved.sum())} move the box > 3 cm), "
          f"{args.samples} sampled rollouts each, 90 % region in the table plane (+{1000 * args.floor:g} mm)")
    print(f"  coverage gaussian ellipse {100 * res['coverage_gaussian']:.1f} %, "
          f"radial 90th percentile {100 * res['coverage_radial']:.1f} %")
    print(f"  moving pushes: gaussian {res['coverage_gaussian_moving']}, radial {res['coverage_radial_moving']}; "
          f"the rest: gaussian {res['coverage_gaussian_rest']}, radial {res['coverage_radial_rest']}")
    print(f"  median radial region radius {1000 * res['median_r90_m']:.1f} mm, median distance of the truth "
          f"to the samples' mean {1000 * res['median_final_error_m']:.1f} mm; fit {fit_s:.0f} s, "
          f"sampling {sample_s:.0f} s")
    print(f"  bandwidths {tag}; the radial regions would have to be {need:.1f}x wider to hold 90 % of the truths")
    return 0


if __name__ == "__main__":
    sys.exit(main())
