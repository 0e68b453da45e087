"""Open-loop rollouts (paper Section IV): predict a whole push before it starts.

From the initial finger and object poses and the planned finger trajectory
``A_0..A_T`` the object poses ``B_1..B_T`` are predicted one step at a time,
each prediction being fed back as the next step's input.  ``K`` pushes are
predicted at once (a planner scores many candidate pushes), vectorised across
pushes inside each step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_core.features import Pose
from pushpredict_core.predictors.base import Predictor, check_rollout_inputs, step_loop

__all__ = ["check_rollout_inputs", "rollout", "sampled_rollouts", "spread", "step_loop"]

FloatArray = NDArray[np.float64]


def rollout(
    model: Predictor,
    finger_pos: ArrayLike,
    finger_quat: ArrayLike,
    object_pos0: ArrayLike,
    object_quat0: ArrayLike,
    *,
    rng: np.random.Generator | int | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Predict ``K`` pushes open loop.

    Parameters
    ----------
    model : a fitted predictor.
    finger_pos : ``(K, T+1, 3)`` planned finger positions ``A_0..A_T``, table frame (m).
    finger_quat : ``(K, T+1, 4)`` planned finger orientations (x, y, z, w).
    object_pos0, object_quat0 : ``(K, 3)``, ``(K, 4)`` initial object pose ``B_0``.
    rng : random generator or seed (the optimiser samples candidates).

    Returns
    -------
    object_pos : ``(K, T+1, 3)`` predicted object positions (step 0 = ``B_0``).
    object_quat : ``(K, T+1, 4)`` predicted orientations, ``w >= 0``.
    confidence : ``(K, T+1)`` per-step confidence in ``[0, 1]`` (1 at step 0).
    """
    return model.rollout(finger_pos, finger_quat, object_pos0, object_quat0, rng=rng)


def sampled_rollouts(
    model: Predictor,
    finger_pos: ArrayLike,
    finger_quat: ArrayLike,
    object_pos0: ArrayLike,
    object_quat0: ArrayLike,
    n_samples: int,
    *,
    rng: np.random.Generator | int | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``n_samples`` sampled open-loop rollouts of each of ``K`` pushes (multi-hypothesis).

    Each step draws one next pose per rollout from the model's conditional density
    (``model.sample_step``, e.g. :meth:`~pushpredict_core.predictors.kdef._KernelPredictor.sample_step`)
    instead of taking its mode, so the spread of the rollouts shows how far the object may be from
    the prediction.  Inputs as :func:`rollout`; returns positions ``(K, S, T+1, 3)``, quaternions
    ``(K, S, T+1, 4)`` and confidences ``(K, S, T+1)``.  Predictors without ``sample_step`` raise.
    """
    if not getattr(model, "samples", False):
        raise ValidationError(f"{model.name}: has no conditional density to sample rollouts from")
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 1):
        raise ValidationError(f"n_samples: must be a positive integer, got {n_samples!r}")
    model._require_fit()
    fp, fq, op, oq = check_rollout_inputs(finger_pos, finger_quat, object_pos0, object_quat0)
    k, t1 = fp.shape[:2]
    s = int(n_samples)
    rep = np.repeat(np.arange(k), s)
    with model.rollout_scope():
        pos, quat, conf = step_loop(_Sampling(model), fp[rep], fq[rep], op[rep], oq[rep], np.random.default_rng(rng))
    return pos.reshape(k, s, t1, 3), quat.reshape(k, s, t1, 4), conf.reshape(k, s, t1)


class _Sampling:
    """A predictor seen through its ``sample_step`` (for :func:`step_loop`)."""

    def __init__(self, model: Predictor) -> None:
        self.model = model

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator) -> tuple[Pose, FloatArray]:
        out: tuple[Pose, FloatArray] = self.model.sample_step(finger, finger_next, obj, rng)  # type: ignore[attr-defined]
        return out


def spread(pos: FloatArray, quat: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per-step spread of sampled rollouts ``(K, S, T+1, 3/4)``, each ``(K, T+1)``: position standard
    deviation ``sqrt(mean |p - mean p|^2)`` (m) and rotation standard deviation, the RMS angle between
    each sample and the mean rotation (normalised mean of the sign-aligned quaternions; rad)."""
    dp = pos - pos.mean(axis=1, keepdims=True)
    pos_std = np.sqrt(np.mean(np.sum(dp * dp, axis=-1), axis=1))
    # mean rotation: the normalised mean of sign-aligned quaternions (aligned to the first sample)
    ref = quat[:, :1]
    sign = np.where(np.sum(quat * ref, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    mq = np.sum(quat * sign, axis=1, keepdims=True)
    mq = mq / np.maximum(np.linalg.norm(mq, axis=-1, keepdims=True), 1e-300)
    cosang = np.clip(np.abs(np.sum(quat * mq, axis=-1)), 0.0, 1.0)
    ang = 2.0 * np.arccos(cosang)
    rot_std = np.sqrt(np.mean(ang * ang, axis=1))
    return pos_std, rot_std
