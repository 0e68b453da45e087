"""Result pictures: filmstrips of predicted against actual motion, and error plots (matplotlib PNGs).

All functions write a PNG atomically (temporary name, then rename) and return its path.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

from pushpredict_core.episode import Episode
from pushpredict_core.metrics import transform_points

FloatArray = NDArray[np.float64]
COLOURS = ("tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def _save(fig: plt.Figure, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, p)
    return p


def view_matrix(azimuth_deg: float = -60.0, elevation_deg: float = 25.0) -> FloatArray:
    """Orthographic projection ``(2, 3)`` of table-frame points for a camera at the given angles."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    right = np.array([-np.sin(az), np.cos(az), 0.0])
    fwd = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up = np.cross(right, fwd)
    return np.vstack([right, -up if up[2] < 0 else up])


def _outline(ep: Episode, pos: FloatArray, quat: FloatArray, proj: FloatArray) -> FloatArray:
    segs = ep.shape.edges()  # (E, 2, 3)
    pts = transform_points(pos, quat, segs.reshape(-1, 3)).reshape(-1, 2, 3)
    return np.einsum("ij,esj->esi", proj, pts)


def filmstrip(
    ep: Episode,
    predictions: Mapping[str, tuple[FloatArray, FloatArray]],
    path: str | Path,
    *,
    frames: Sequence[int] | None = None,
    title: str = "",
    azimuth_deg: float = -60.0,
    elevation_deg: float = 25.0,
) -> Path:
    """A row of frames of one push: the true object outline and each predictor's prediction.

    Parameters
    ----------
    ep : the recorded push; its exact object poses are drawn if it has them, else the observed ones.
    predictions : name -> (object positions (T+1, 3), quaternions (T+1, 4)), table frame.
    frames : step indices to show (default: 6 evenly spaced).
    """
    n = ep.n_steps
    idx = list(frames) if frames is not None else [round(x) for x in np.linspace(0, n, 6)]
    proj = view_matrix(azimuth_deg, elevation_deg)
    true_pos, true_quat = ep.truth_pos, ep.truth_quat
    all_pts = [_outline(ep, true_pos[idx], true_quat[idx], proj)]
    for pos, quat in predictions.values():
        all_pts.append(_outline(ep, pos[idx], quat[idx], proj))
    stacked = np.concatenate([a.reshape(-1, 2) for a in all_pts] + [(proj @ ep.finger_pos[idx].T).T])
    lo, hi = stacked.min(axis=0), stacked.max(axis=0)
    pad = 0.1 * (hi - lo).max() + 1e-3
    fig, axes = plt.subplots(1, len(idx), figsize=(2.6 * len(idx), 2.8), squeeze=False)
    for col, t in enumerate(idx):
        ax = axes[0, col]
        for seg in _outline(ep, true_pos[t : t + 1], true_quat[t : t + 1], proj):
            ax.plot(seg[:, 0], seg[:, 1], color="black", lw=1.6, alpha=0.85)
        for k, (name, (pos, quat)) in enumerate(predictions.items()):
            colour = COLOURS[k % len(COLOURS)]
            for s, seg in enumerate(_outline(ep, pos[t : t + 1], quat[t : t + 1], proj)):
                ax.plot(seg[:, 0], seg[:, 1], color=colour, lw=1.0, label=name if (col == 0 and s == 0) else None)
        f = proj @ ep.finger_pos[t]
        ax.plot(f[0], f[1], "o", color="tab:red", ms=7, alpha=0.7)
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"step {t}", fontsize=9)
    axes[0, 0].plot([], [], color="black", label="actual")
    axes[0, 0].plot([], [], "o", color="tab:red", label="finger")
    fig.legend(loc="lower center", ncol=len(predictions) + 2, fontsize=8, frameon=False, bbox_to_anchor=(0.5, -0.08))
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def learning_curves(
    sizes: Sequence[int],
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    *,
    ylabel: str = "$E_{av}^{norm}$",
    title: str = "",
) -> Path:
    """Error (mean +- standard error) against the number of training pushes (like Figs. 9, 11, 12)."""
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for k, (name, (mean, se)) in enumerate(curves.items()):
        m, s = np.asarray(mean, float), np.asarray(se, float)
        ax.errorbar(sizes, m, yerr=s, marker="o", capsize=3, label=name, color=COLOURS[k % len(COLOURS)])
    ax.set_xscale("log")
    ax.set_xlabel("training pushes")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)


def information_bars(
    groups: Mapping[str, Mapping[str, tuple[float, float]]],
    path: str | Path,
    *,
    ylabel: str = "$E_{av}^{norm}$",
    title: str = "",
) -> Path:
    """Bars of error against information used (G, G&A, G&A&E) per method (like Figs. 15-18).

    ``groups``: method -> {information level -> (mean, se)}.
    """
    levels = ["G", "GA", "GAE"]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    width = 0.8 / max(len(groups), 1)
    for k, (method, vals) in enumerate(groups.items()):
        xs = [i + k * width for i, lv in enumerate(levels) if lv in vals]
        ms = [vals[lv][0] for lv in levels if lv in vals]
        ss = [vals[lv][1] for lv in levels if lv in vals]
        ax.bar(xs, ms, width, yerr=ss, capsize=3, label=method, color=COLOURS[k % len(COLOURS)])
    ax.set_xticks([i + 0.4 - width / 2 for i in range(3)], ["global", "G & agent", "G & A & env"])
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)
