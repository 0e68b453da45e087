"""What a learned forward model is doing: one-step statistics, penetration, split scores.

These are the numbers behind ``pushpredict diagnose`` (and the bandwidth
selection's objective), so that the next person to touch a learner sees what
it does without writing scripts:

- one-step prediction from *recorded* (observed) states, scored against the next
  exact pose where the episode has one (simulated data), else the observed one: the ratio of
  predicted to true motion and the error ratio ``sum_i E_i / sum_i R_i`` (``E_i``
  the mean distance of object points between the predicted and recorded next
  pose, ``R_i`` the mean distance the recorded points moved), over the steps
  on which the object moves (``R_i`` above ``moving``), and how often the
  prediction there is *exactly* no motion (a zero-motion mode);
- the effective number of neighbours ``(sum w)^2 / sum w^2`` of each kernel
  factor's input weights;
- penetration of the finger sphere into an object pose (predicted or recorded),
  from the shape's signed distance;
- the paper's measures split by how far the pushes move the object.

Frames: poses in the table frame ``O``; object points in the object frame ``B``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import Pose, inverse, qrot
from pushpredict_core.metrics import PushErrors, summarise, transform_points
from pushpredict_core.shapes import Shape

FloatArray = NDArray[np.float64]

#: a one-step motion counts as "moving" when the object's points move more than this on average (m)
DEFAULT_MOVING = 5e-4
#: a predicted motion counts as "no motion" when its points move less than this on average (m)
ZERO_MOTION = 1e-6


def penetration_depths(
    shape: Shape, finger_pos: FloatArray, object_pos: FloatArray, object_quat: FloatArray, finger_radius: float
) -> FloatArray:
    """Depth of the finger sphere inside the object, ``max(0, r - d)`` (m).

    Parameters
    ----------
    shape : object geometry (object frame).
    finger_pos : ``(..., 3)`` finger-sphere centres, table frame.
    object_pos, object_quat : ``(..., 3)``, ``(..., 4)`` object poses ``B``, table frame.
    finger_radius : sphere radius ``r`` (m).

    Returns
    -------
    ``(...)`` penetration depths, 0 where the sphere is outside the object.
    """
    fp = np.asarray(finger_pos, dtype=np.float64)
    lead = fp.shape[:-1]
    inv = inverse(Pose(np.asarray(object_pos, dtype=np.float64), np.asarray(object_quat, dtype=np.float64)))
    centre = qrot(inv.q, fp) + inv.p
    _s, _n, dist = shape.closest_points(centre.reshape(-1, 3))
    return np.maximum(finger_radius - dist, 0.0).reshape(lead)


@dataclass(frozen=True)
class OneStepStats:
    """One-step behaviour of a model on recorded states (see the module docstring)."""

    steps: int
    moving_steps: int
    error_ratio: float
    motion_ratio_median: float
    zero_mode_share: float
    effective_neighbours: dict[str, float]
    relevant_share: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _steps_of(episodes: Sequence[Episode], max_steps: int, rng: np.random.Generator) -> list[tuple[int, int]]:
    pairs = [(e, t) for e, ep in enumerate(episodes) for t in range(ep.n_steps)]
    if len(pairs) > max_steps:
        pick = np.sort(rng.choice(len(pairs), size=max_steps, replace=False))
        pairs = [pairs[i] for i in pick]
    return pairs


def one_step_arrays(
    episodes: Sequence[Episode], pairs: Sequence[tuple[int, int]], *, truth: bool = False
) -> tuple[Pose, Pose, Pose, Pose]:
    """Finger ``A_t``, ``A_t+1`` and object ``B_t``, ``B_t+1`` of the listed ``(episode, t)`` steps ``(N, .)``.

    ``truth``: the object poses are the ones to score against (exact where the episode has them).
    """
    def take(attr: str, off: int) -> FloatArray:
        return np.stack([getattr(episodes[e], attr)[t + off] for e, t in pairs])

    p, q = ("truth_pos", "truth_quat") if truth else ("object_pos", "object_quat")
    return (Pose(take("finger_pos", 0), take("finger_quat", 0)), Pose(take("finger_pos", 1), take("finger_quat", 1)),
            Pose(take(p, 0), take(q, 0)), Pose(take(p, 1), take(q, 1)))


def point_errors(
    obj_next: Pose, pred_next: Pose, obj: Pose, points: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per step ``(N,)``: ``E`` (prediction vs truth), ``R`` (truth moved), ``R^`` (prediction moved), metres."""
    pt = transform_points(obj_next.p, obj_next.q, points)
    pp = transform_points(pred_next.p, pred_next.q, points)
    p0 = transform_points(obj.p, obj.q, points)
    e = np.linalg.norm(pp - pt, axis=-1).mean(axis=-1)
    r = np.linalg.norm(pt - p0, axis=-1).mean(axis=-1)
    rh = np.linalg.norm(pp - p0, axis=-1).mean(axis=-1)
    return e, r, rh


def one_step_stats(
    model: Any,
    episodes: Sequence[Episode],
    rng: np.random.Generator,
    *,
    max_steps: int = 2000,
    moving: float = DEFAULT_MOVING,
    n_points: int = 50,
) -> OneStepStats:
    """One-step statistics of ``model`` on up to ``max_steps`` recorded steps of ``episodes``.

    ``episodes`` must be of one shape (the model's or one it is applied to with ``for_shape``).
    """
    if not episodes:
        raise ValidationError("diagnose: no episodes")
    shape = episodes[0].shape
    pairs = _steps_of(episodes, max_steps, rng)
    finger, finger_next, obj, _obs_next = one_step_arrays(episodes, pairs)
    _f, _fn, true_now, obj_next = one_step_arrays(episodes, pairs, truth=True)
    m = model.for_shape(episodes[0].object_id, shape) if hasattr(model, "for_shape") else model
    pred, _conf = m.step(finger, finger_next, obj, rng)
    pts = shape.sample_points(n_points, rng=np.random.default_rng(0))
    e, r, _ = point_errors(obj_next, pred, true_now, pts)
    rh = point_errors(obj_next, pred, obj, pts)[2]  # how far the prediction moved the observed pose
    mov = r > moving
    neff: dict[str, float] = {}
    relevant: dict[str, float] = {}
    if hasattr(m, "_prepare") and hasattr(m, "factor_names_"):
        q, _active, _c = m._prepare(finger, finger_next, obj)
        for name, (_f, _g, _idx, logw) in zip(m.factor_names_, q, strict=True):
            ok = np.any(np.isfinite(logw), axis=1)
            lw = logw[ok]
            w = np.exp(lw - np.max(lw, axis=1, keepdims=True))
            w = np.where(np.isfinite(w), w, 0.0)
            neff[name] = float(np.median(w.sum(1) ** 2 / np.sum(w * w, axis=1))) if lw.size else 0.0
            relevant[name] = float(ok.mean())
    return OneStepStats(
        steps=len(pairs),
        moving_steps=int(mov.sum()),
        error_ratio=float(e[mov].sum() / r[mov].sum()) if mov.any() else float("nan"),
        motion_ratio_median=float(np.median(rh[mov] / r[mov])) if mov.any() else float("nan"),
        zero_mode_share=float(np.mean(rh[mov] < ZERO_MOTION)) if mov.any() else float("nan"),
        effective_neighbours=neff,
        relevant_share=relevant,
    )


def displacement(ep: Episode, n_points: int = 50) -> float:
    """How far the recorded push moved the object: mean point distance between its first and last pose (m)."""
    pts = ep.shape.sample_points(n_points, rng=np.random.default_rng(0))
    a = transform_points(ep.truth_pos[0], ep.truth_quat[0], pts)
    b = transform_points(ep.truth_pos[-1], ep.truth_quat[-1], pts)
    return float(np.linalg.norm(b - a, axis=-1).mean())


def split_summary(
    episodes: Sequence[Episode], per_push: Sequence[PushErrors], threshold: float = 0.02
) -> dict[str, Any]:
    """E_av^norm etc. over all pushes and split into pushes moving the object more / less than ``threshold``."""
    disp = np.array([displacement(ep) for ep in episodes])
    out: dict[str, Any] = {"threshold_m": threshold}
    for key, sel in (("all", np.ones(len(disp), bool)), ("moving", disp > threshold), ("glancing", disp <= threshold)):
        chosen = [p for p, s in zip(per_push, sel, strict=True) if s]
        out[key] = summarise(chosen).to_dict() if chosen else None
    return out


def rollout_penetration(
    episodes: Sequence[Episode], preds: Sequence[tuple[FloatArray, FloatArray, FloatArray]], finger_radius: float
) -> dict[str, float]:
    """Penetration of the recorded finger into the predicted object over whole rollouts (m).

    Returns the median over pushes of each push's maximum, the overall maximum,
    and the median over all steps in contact (depth > 0).
    """
    per_max = []
    depths = []
    for ep, (pos, quat, _c) in zip(episodes, preds, strict=True):
        d = penetration_depths(ep.shape, ep.finger_pos, pos, quat, finger_radius)
        per_max.append(float(d.max()))
        depths.append(d)
    all_d = np.concatenate(depths) if depths else np.zeros(0)
    inside = all_d[all_d > 0]
    return {
        "median_of_push_max": float(np.median(per_max)) if per_max else float("nan"),
        "max": float(np.max(per_max)) if per_max else float("nan"),
        "median_inside": float(np.median(inside)) if inside.size else 0.0,
        "share_steps_inside": float(inside.size / max(all_d.size, 1)),
    }


def object_table_penetration(shape: Shape, object_pos: FloatArray, object_quat: FloatArray) -> FloatArray:
    """How far the object's lowest surface point is below the table ``z = 0`` (m, >= 0), ``(...)``."""
    pts = surface_points(shape)
    world = transform_points(np.asarray(object_pos), np.asarray(object_quat), pts)
    return np.maximum(-world[..., 2].min(axis=-1), 0.0)


def surface_points(shape: Shape) -> FloatArray:
    """A fixed set of points on the object's outline ``(P, 3)`` (object frame): its edge polylines."""
    return np.asarray(shape.edges(), dtype=np.float64).reshape(-1, 3)


__all__ = [
    "OneStepStats",
    "displacement",
    "object_table_penetration",
    "one_step_arrays",
    "one_step_stats",
    "penetration_depths",
    "point_errors",
    "rollout_penetration",
    "split_summary",
    "surface_points",
]
