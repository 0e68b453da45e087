"""Open-loop rollouts (paper Section IV): predict a whole push before it starts.

From the initial finger and object poses and the planned finger trajectory
``A_0..A_T`` the object poses ``B_1..B_T`` are predicted one step at a time,
each prediction being fed back as the next step's input.  ``K`` pushes are
predicted at once (a planner scores many candidate pushes), vectorised across
pushes inside each step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_core.features import Pose
from pushpredict_core.transforms import canonical_quat

if TYPE_CHECKING:
    from pushpredict_core.predictors.base import Predictor

FloatArray = NDArray[np.float64]


def check_rollout_inputs(
    finger_pos: ArrayLike, finger_quat: ArrayLike, object_pos0: ArrayLike, object_quat0: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Validate rollout inputs; single pushes ``(T+1, 3)`` / ``(3,)`` are promoted to ``K = 1``."""
    fp = np.asarray(finger_pos, dtype=np.float64)
    fq = np.asarray(finger_quat, dtype=np.float64)
    op = np.asarray(object_pos0, dtype=np.float64)
    oq = np.asarray(object_quat0, dtype=np.float64)
    if fp.ndim == 2:
        fp, fq, op, oq = fp[None], fq[None] if fq.ndim == 2 else fq, np.atleast_2d(op), np.atleast_2d(oq)
    if fp.ndim != 3 or fp.shape[-1] != 3:
        raise ValidationError(f"finger_pos: expected shape (K, T+1, 3), got {fp.shape}")
    if fq.shape != (*fp.shape[:2], 4):
        raise ValidationError(f"finger_quat: expected shape {(*fp.shape[:2], 4)}, got {fq.shape}")
    if fp.shape[1] < 2:
        raise ValidationError(
            f"finger trajectory: need at least 2 poses (T >= 1 steps), got {fp.shape[1]}"
        )
    k = fp.shape[0]
    if op.shape != (k, 3):
        raise ValidationError(f"object_pos0: expected shape ({k}, 3), got {op.shape}")
    if oq.shape != (k, 4):
        raise ValidationError(f"object_quat0: expected shape ({k}, 4), got {oq.shape}")
    for name, a in (("finger_pos", fp), ("finger_quat", fq), ("object_pos0", op), ("object_quat0", oq)):
        if not np.all(np.isfinite(a)):
            raise ValidationError(f"{name}: contains NaN or inf")
    for name, q in (("finger_quat", fq), ("object_quat0", oq)):
        n = np.linalg.norm(q, axis=-1)
        if np.any(np.abs(n - 1.0) > 1e-4):
            worst = n.ravel()[np.argmax(np.abs(n - 1).ravel())]
            raise ValidationError(f"{name}: not unit quaternions (norm {worst:.6g})")
    fq = fq / np.linalg.norm(fq, axis=-1, keepdims=True)
    oq = oq / np.linalg.norm(oq, axis=-1, keepdims=True)
    return fp, fq, op, oq


def step_loop(
    model: Predictor | _Sampling,
    finger_pos: FloatArray,
    finger_quat: FloatArray,
    object_pos0: FloatArray,
    object_quat0: FloatArray,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Iterate ``model.step`` over ``t = 0..T-1`` for validated inputs (see :func:`rollout`)."""
    k, t1 = finger_pos.shape[:2]
    pos = np.empty((k, t1, 3))
    quat = np.empty((k, t1, 4))
    conf = np.empty((k, t1))
    pos[:, 0], quat[:, 0], conf[:, 0] = object_pos0, canonical_quat(object_quat0), 1.0
    obj = Pose(pos[:, 0].copy(), quat[:, 0].copy())
    for t in range(t1 - 1):
        finger = Pose(finger_pos[:, t], finger_quat[:, t])
        finger_next = Pose(finger_pos[:, t + 1], finger_quat[:, t + 1])
        nxt, c = model.step(finger, finger_next, obj, rng)
        q = nxt.q / np.linalg.norm(nxt.q, axis=-1, keepdims=True)
        obj = Pose(nxt.p, canonical_quat(q))
        pos[:, t + 1], quat[:, t + 1], conf[:, t + 1] = obj.p, obj.q, c
    return pos, quat, conf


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
    if not hasattr(model, "sample_step"):
        raise ValidationError(f"{model.name}: has no conditional density to sample rollouts from")
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 1):
        raise ValidationError(f"n_samples: must be a positive integer, got {n_samples!r}")
    model._require_fit()
    fp, fq, op, oq = check_rollout_inputs(finger_pos, finger_quat, object_pos0, object_quat0)
    k, t1 = fp.shape[:2]
    s = int(n_samples)
    rep = np.repeat(np.arange(k), s)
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
