"""Trivial baselines every learned predictor is compared with.

- ``static``: the object never moves.
- ``attached``: the object is rigidly carried by the finger once touched:
  from the first step at which the distance between the finger-tip sphere and
  the object surface is at most ``threshold``, the object follows the finger's
  inertial motion, ``B_t+1 = T_in^{A_t,A_t+1} B_t = A_t+1 A_t^-1 B_t``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_core.features import DEFAULT_FINGER_RADIUS, Pose, compose, inverse, qrot
from pushpredict_core.predictors.base import Predictor, register
from pushpredict_core.transforms import canonical_quat

FloatArray = NDArray[np.float64]


@register
class StaticPredictor(Predictor):
    """The object stays where it is."""

    name = "static"

    def __init__(self) -> None:
        pass

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator) -> tuple[Pose, FloatArray]:
        return Pose(obj.p.copy(), obj.q.copy()), np.ones(obj.p.shape[0])


@register
class AttachedPredictor(Predictor):
    """Once touched, the object moves rigidly with the finger.

    Parameters (keyword-only)
    ----------
    finger_radius : finger-tip sphere radius (m).
    threshold : contact distance (m) between the sphere and the object surface.
    """

    name = "attached"

    def __init__(self, *, finger_radius: float = DEFAULT_FINGER_RADIUS, threshold: float = 0.002) -> None:
        self.finger_radius = finger_radius
        self.threshold = threshold

    def _check_settings(self) -> None:
        if not (self.finger_radius >= 0 and np.isfinite(self.finger_radius)):
            raise ValidationError(f"attached.finger_radius: must be >= 0, got {self.finger_radius!r}")
        if not (self.threshold >= 0 and np.isfinite(self.threshold)):
            raise ValidationError(f"attached.threshold: must be >= 0, got {self.threshold!r}")

    def touching(self, finger: Pose, obj: Pose) -> NDArray[np.bool_]:
        """Whether the sphere is within ``threshold`` of the object surface ``(K,)``."""
        inv = inverse(obj)
        centre = qrot(inv.q, finger.p) + inv.p
        dist = self.shape_.closest_points(centre)[2] - self.finger_radius
        return np.asarray(dist <= self.threshold)

    def _follow(self, finger: Pose, finger_next: Pose, obj: Pose, moving: NDArray[np.bool_]) -> Pose:
        carried = compose(finger_next, compose(inverse(finger), obj))
        p = np.where(moving[:, None], carried.p, obj.p)
        q = np.where(moving[:, None], carried.q, obj.q)
        return Pose(p, canonical_quat(q / np.linalg.norm(q, axis=-1, keepdims=True)))

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator) -> tuple[Pose, FloatArray]:
        self._require_fit()
        return self._follow(finger, finger_next, obj, self.touching(finger, obj)), np.ones(obj.p.shape[0])

    def _rollout(
        self, fp: FloatArray, fq: FloatArray, op: FloatArray, oq: FloatArray, rng: np.random.Generator
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """As :func:`pushpredict_core.rollout.rollout`; contact is sticky once made."""
        k, t1 = fp.shape[:2]
        pos = np.empty((k, t1, 3))
        quat = np.empty((k, t1, 4))
        obj = Pose(op.copy(), canonical_quat(oq))
        pos[:, 0], quat[:, 0] = obj.p, obj.q
        attached = np.zeros(k, dtype=bool)
        for t in range(t1 - 1):
            finger = Pose(fp[:, t], fq[:, t])
            attached |= self.touching(finger, obj)
            obj = self._follow(finger, Pose(fp[:, t + 1], fq[:, t + 1]), obj, attached)
            pos[:, t + 1], quat[:, t + 1] = obj.p, obj.q
        return pos, quat, np.ones((k, t1))
