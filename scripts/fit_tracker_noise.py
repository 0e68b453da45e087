"""Fit the rig's tracker noise model (rig_sim/noise.py) to the marker tracker's errors on rendered pushes.

Renders forward box pushes with rig_sim's camera (640x480, 15 Hz), tracks every frame with the
project's pose tracker, and prints the signed per-axis errors' statistics (table frame) and a fit
of their autocorrelation ``rho_k = beta exp(-k dt / tau)`` for k >= 1: ``beta`` is the drifting
bias's share of the variance, ``tau`` its time constant (docs/rig.md, "Observation noise").

Usage: .venv/bin/python scripts/fit_tracker_noise.py [PUSHES] [SEED]   (default 4 0; ~15 s a push)
"""

from __future__ import annotations

import math
import sys

import numpy as np
from scipy.optimize import curve_fit
from scipy.spatial.transform import Rotation

from pushpredict_ros.tracking.evaluate import rendered_pushes, rig_tracker, rig_world, track_sequence, truth_at_images

RATE = 15.0


def errors(pushes: int, seed: int) -> list[np.ndarray]:
    """Per push, (N, 6) signed errors: position (m) and rotation vector of ``tracked * exact^-1`` (rad)."""
    w = rig_world(640, 480, RATE)
    out = []
    for res in rendered_pushes("box", pushes, seed, w, "forward", 1):
        truth = truth_at_images(res.episode, res.images)
        frames = track_sequence(rig_tracker("box", w, shape=res.episode.shape), res.images, truth)
        rows = []
        for f, gt in zip(frames, truth, strict=True):
            if f.pose is None or gt is None:
                continue
            dr = (Rotation.from_quat(f.pose[1]) * Rotation.from_quat(gt[1]).inv()).as_rotvec()
            rows.append([*(np.asarray(f.pose[0]) - gt[0]), *dr])
        out.append(np.asarray(rows))
    return out


def main() -> None:
    pushes = int(sys.argv[1]) if len(sys.argv) > 1 else 4
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    per_push = errors(pushes, seed)
    e = np.concatenate(per_push)
    print(f"{len(per_push)} pushes, {e.shape[0]} tracked frames")
    lags = np.arange(31)
    groups = (("position", slice(0, 3), 1e3, "mm"), ("rotation", slice(3, 6), math.degrees(1), "deg"))
    for name, cols, scale, unit in groups:
        var = float(np.mean(e[:, cols] ** 2))
        acf = np.array([
            sum(float(np.sum(x[: len(x) - k, cols] * x[k:, cols])) for x in per_push)
            / sum(x[: len(x) - k, cols].size for x in per_push) / var
            for k in lags
        ])
        (beta, tau), _ = curve_fit(lambda k, b, t: b * np.exp(-k / RATE / t), lags[1:], acf[1:], p0=(0.5, 1.0))
        med = float(np.median(np.linalg.norm(e[:, cols], axis=1))) * scale
        s = med / 1.5382  # per-axis std of an isotropic Gaussian with this median norm
        print(f"{name}: median norm {med:.3f} {unit} -> per-axis std {s:.4f} {unit}; "
              f"per-axis rms {math.sqrt(var) * scale:.4f} {unit}")
        print(f"  autocorrelation at lags 1, 2, 5, 10, 20, 30: {np.round(acf[[1, 2, 5, 10, 20, 30]], 2).tolist()}")
        print(f"  fit: bias share {beta:.2f}, tau {tau:.2f} s -> bias std {s * math.sqrt(beta):.4f} {unit}, "
              f"white std {s * math.sqrt(1 - beta):.4f} {unit}")


if __name__ == "__main__":
    main()
