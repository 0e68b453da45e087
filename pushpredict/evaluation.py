"""Roll a fitted model out on recorded episodes and score it with the paper's measures.

Shared by the command-line tool (``predict``, ``evaluate``), the experiment
runner and the ROS trainer, so all of them predict and score the same way.

Ground truth.  A rollout starts from the episode's first *observed* object pose
(what a real system knows when it asks for a prediction; on simulated data that
pose carries the tracker's noise) and follows the recorded finger.  It is scored
against the *exact* object poses when the episode has them (simulated data,
``Episode.object_pos_exact``), else against the observed ones (real data), as the
paper scores its simulated experiments against perfect ground truth.
:func:`ground_truth_of` names what a set of scores used.  On exact ground truth
the ``static`` baseline's ``E_t`` is ``R_t`` give or take the initial observation
error (``|E_t - R_t| <=`` the mean point displacement between the observed and
exact ``B_0``, under a millimetre with the rig's tracker noise), so it scores about,
not exactly, 1 on pushes that move the object.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.metrics import DEFAULT_R_MIN, ErrorSummary, PushErrors, push_errors, step_errors, summarise

FloatArray = NDArray[np.float64]
Prediction = tuple[FloatArray, FloatArray, FloatArray]
TRUTHS = ("exact", "observed")


def _check_truth(truth: str) -> None:
    if truth not in TRUTHS:
        raise ValidationError(f"ground truth: expected one of {', '.join(TRUTHS)}, got {truth!r}")


def ground_truth_of(episodes: Sequence[Episode], truth: str = "exact") -> str:
    """What ``push_scores(episodes, ..., truth=truth)`` scores against.

    ``exact`` if every episode is scored on exact poses, ``observed`` if none is,
    ``mixed`` otherwise (e.g. simulated and real episodes together).
    """
    _check_truth(truth)
    if truth == "observed":
        return "observed"
    n = sum(e.has_exact for e in episodes)
    if n == len(episodes) and n > 0:
        return "exact"
    return "observed" if n == 0 else "mixed"


def data_finger_radius(episodes: Sequence[Episode]) -> float | None:
    """The finger-tip radius the episodes were recorded with (m), if they all name the same one.

    Recorders keep it as ``params["finger_radius"]`` (the rig's 15 mm sphere, the MIT pusher's
    4.7 mm rod); ``None`` if an episode has none or they differ.  Learners default to the rig's
    radius, so training on other data must pass this one.
    """
    radii = {float(e.params["finger_radius"]) if "finger_radius" in e.params else None for e in episodes}
    if len(radii) != 1:
        return None
    (r,) = radii
    return r


def truth_poses(ep: Episode, truth: str = "exact") -> tuple[FloatArray, FloatArray]:
    """Object poses ``(pos (T+1, 3), quat (T+1, 4))``, table frame, that a prediction of ``ep`` is scored against.

    ``truth="exact"``: the exact poses if the episode has them, else the observed ones;
    ``truth="observed"``: always the observed ones.
    """
    _check_truth(truth)
    if truth == "observed":
        return ep.object_pos, ep.object_quat
    return ep.truth_pos, ep.truth_quat


def rollout_episodes(
    model: Any, episodes: Sequence[Episode], rng: np.random.Generator | int | None = None
) -> list[Prediction]:
    """Open-loop predictions ``(pos (T+1, 3), quat (T+1, 4), confidence (T+1,))`` of each episode.

    Episodes are grouped by object and length and each group is rolled out in one
    vectorised call; an episode of an object the model was not trained on is
    predicted with the model applied to its shape (:meth:`Predictor.for_shape`).
    Every rollout starts from the episode's first *observed* object pose.
    """
    gen = np.random.default_rng(rng)
    out: list[Prediction | None] = [None] * len(episodes)
    groups: dict[tuple[str, str, int], list[int]] = {}
    for i, ep in enumerate(episodes):
        groups.setdefault((ep.object_id, ep.shape.to_json(), ep.n_steps), []).append(i)
    for (_obj, _shape, _n), idx in groups.items():
        first = episodes[idx[0]]
        m = model.for_shape(first.object_id, first.shape) if hasattr(model, "for_shape") else model
        fp = np.stack([episodes[i].finger_pos for i in idx])
        fq = np.stack([episodes[i].finger_quat for i in idx])
        op = np.stack([episodes[i].object_pos[0] for i in idx])
        oq = np.stack([episodes[i].object_quat[0] for i in idx])
        pos, quat, conf = m.rollout(fp, fq, op, oq, rng=gen)
        for j, i in enumerate(idx):
            out[i] = (pos[j], quat[j], conf[j])
    return [o for o in out if o is not None]


def push_scores(
    episodes: Sequence[Episode],
    preds: Sequence[Prediction | tuple[FloatArray, FloatArray]],
    *,
    n_points: int = 200,
    seed: int = 0,
    r_min: float = DEFAULT_R_MIN,
    truth: str = "exact",
) -> list[PushErrors]:
    """Per-push errors against :func:`truth_poses` (``truth``: ``exact`` or ``observed``);
    each push's object points are sampled from its own shape (seeded by push index)."""
    if n_points < 1:
        raise ValidationError(f"points: must be positive, got {n_points}")
    _check_truth(truth)
    per = []
    for k, (ep, pred) in enumerate(zip(episodes, preds, strict=True)):
        pts = ep.shape.sample_points(n_points, rng=np.random.default_rng([seed, k]))
        tp, tq = truth_poses(ep, truth)
        e, r = step_errors(tp, tq, pred[0], pred[1], pts)
        per.append(push_errors(e, r, r_min=r_min))
    return per


def evaluate(
    model: Any,
    episodes: Sequence[Episode],
    *,
    rng: np.random.Generator | int | None = None,
    n_points: int = 200,
    seed: int = 0,
    truth: str = "exact",
) -> ErrorSummary:
    """The paper's measures of ``model`` on ``episodes`` (scored as :func:`push_scores`)."""
    preds = rollout_episodes(model, episodes, rng)
    return summarise(push_scores(episodes, preds, n_points=n_points, seed=seed, truth=truth))
