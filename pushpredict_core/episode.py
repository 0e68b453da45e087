"""Push episodes: the validated record of one push.

An episode holds, for steps ``t = 0..T``, the time stamps, the finger pose
``A_t`` and the object pose ``B_t``, both in the table frame ``O`` (positions in
metres, quaternions ``(x, y, z, w)``), with the object's identity and shape, the
push kind and parameters, and where the data came from.

``B_t`` is the *observed* object pose (what a tracker reported, noise
included): learners train on it and predictions start from its first sample.
Simulated episodes also keep the *exact* pose (``object_pos_exact``,
``object_quat_exact``); predictions are scored against it when it is there
(:attr:`Episode.truth_pos`, :attr:`Episode.ground_truth`).  Real data (MIT
imports, ROS recordings) has observed poses only and is scored against them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import RECORD_HZ
from pushpredict_core.shapes import Shape
from pushpredict_core.transforms import Transform, canonical_quat, check_positions, check_quaternions

FloatArray = NDArray[np.float64]

PUSH_KINDS = ("forward", "backward", "down", "real", "unknown")
MIN_STEPS = 2


@dataclass(frozen=True, eq=False)
class Episode:
    """One push, sampled at ``T + 1`` instants.

    Attributes
    ----------
    stamps : (T+1,) seconds, strictly increasing.
    finger_pos, object_pos : (T+1, 3) positions in the table frame, metres.
    finger_quat, object_quat : (T+1, 4) unit quaternions (x, y, z, w), table frame.
    object_id : name of the object (e.g. ``box``, ``rect1``).
    shape : the object's geometry.
    kind : push kind (``forward``, ``backward``, ``down``, ``real``, ``unknown``).
    params : push parameters (JSON-serialisable).
    source : where the data came from (e.g. ``rig_sim``, ``mit-push:<file>``).
    object_pos_exact, object_quat_exact : (T+1, 3) / (T+1, 4) exact object poses in
        the table frame (simulated data), or both None (real data: observed poses only).
    """

    stamps: FloatArray
    finger_pos: FloatArray
    finger_quat: FloatArray
    object_pos: FloatArray
    object_quat: FloatArray
    object_id: str
    shape: Shape
    kind: str = "unknown"
    params: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    object_pos_exact: FloatArray | None = None
    object_quat_exact: FloatArray | None = None

    @property
    def n_steps(self) -> int:
        """Number of motion steps ``T`` (one fewer than the number of poses)."""
        return int(self.stamps.shape[0]) - 1

    @property
    def finger(self) -> Transform:
        """Finger poses ``table <- finger`` ``(T+1,)``."""
        return Transform.from_pq(self.finger_pos, self.finger_quat, "table", "finger", check=False)

    @property
    def object(self) -> Transform:
        """Object poses ``table <- object`` ``(T+1,)``."""
        return Transform.from_pq(self.object_pos, self.object_quat, "table", "object", check=False)

    @property
    def duration(self) -> float:
        return float(self.stamps[-1] - self.stamps[0])

    @property
    def has_exact(self) -> bool:
        """Whether the episode carries exact object poses beside the observed ones."""
        return self.object_pos_exact is not None

    @property
    def ground_truth(self) -> str:
        """``exact`` when predictions are scored against exact poses, else ``observed``."""
        return "exact" if self.has_exact else "observed"

    @property
    def truth_pos(self) -> FloatArray:
        """(T+1, 3) object positions to score against: exact if known, else observed (table frame)."""
        return self.object_pos_exact if self.object_pos_exact is not None else self.object_pos

    @property
    def truth_quat(self) -> FloatArray:
        """(T+1, 4) object quaternions to score against: exact if known, else observed (table frame)."""
        return self.object_quat_exact if self.object_quat_exact is not None else self.object_quat

    def observed_only(self) -> Episode:
        """A copy without the exact poses (as a real recording would be)."""
        return replace(self, object_pos_exact=None, object_quat_exact=None)

    def with_object(self, pos: FloatArray, quat: FloatArray) -> Episode:
        """A copy with other object poses (e.g. a prediction) and no exact poses, validated."""
        return check_episode(
            replace(self, object_pos=pos, object_quat=quat, object_pos_exact=None, object_quat_exact=None)
        )


def check_episode(ep: Episode, *, min_steps: int = MIN_STEPS, known_objects: set[str] | None = None) -> Episode:
    """Validate an episode and return it with float64, canonical arrays.

    Raises :class:`ValidationError` naming the offending field for
    non-monotonic or duplicate stamps, NaN/inf, non-unit quaternions, length
    mismatch, too few steps or an unknown object.
    """
    stamps = np.asarray(ep.stamps, dtype=np.float64)
    if stamps.ndim != 1:
        raise ValidationError(f"episode.stamps: expected 1-D, got shape {stamps.shape}")
    n = stamps.shape[0]
    if n < min_steps + 1:
        raise ValidationError(
            f"episode.stamps: {max(n - 1, 0)} steps, at least {min_steps} required (empty trajectory?)"
        )
    if not np.all(np.isfinite(stamps)):
        raise ValidationError("episode.stamps: contains NaN or inf")
    d = np.diff(stamps)
    if np.any(d == 0):
        raise ValidationError(f"episode.stamps: duplicate stamp at index {int(np.flatnonzero(d == 0)[0]) + 1}")
    if np.any(d < 0):
        raise ValidationError(f"episode.stamps: not increasing at index {int(np.flatnonzero(d < 0)[0]) + 1}")
    arrays: dict[str, Any] = {}
    for name in ("finger_pos", "object_pos"):
        a = check_positions(getattr(ep, name), f"episode.{name}")
        if a.shape != (n, 3):
            raise ValidationError(f"episode.{name}: length {a.shape[0]} != {n} stamps (shape {a.shape})")
        arrays[name] = a
    for name in ("finger_quat", "object_quat"):
        q = check_quaternions(getattr(ep, name), f"episode.{name}", tol=1e-4)
        if q.shape != (n, 4):
            raise ValidationError(f"episode.{name}: length {q.shape[0]} != {n} stamps (shape {q.shape})")
        norm = np.linalg.norm(q, axis=1, keepdims=True)
        # Renormalise only where needed, so valid data round-trips bit for bit.
        q = np.where(np.abs(norm - 1.0) > 1e-12, q / norm, q)
        arrays[name] = canonical_quat(q)
    if (ep.object_pos_exact is None) != (ep.object_quat_exact is None):
        raise ValidationError("episode.object_pos_exact/object_quat_exact: give both or neither")
    if ep.object_pos_exact is not None and ep.object_quat_exact is not None:
        a = check_positions(ep.object_pos_exact, "episode.object_pos_exact")
        if a.shape != (n, 3):
            raise ValidationError(f"episode.object_pos_exact: length {a.shape[0]} != {n} stamps (shape {a.shape})")
        arrays["object_pos_exact"] = a
        q = check_quaternions(ep.object_quat_exact, "episode.object_quat_exact", tol=1e-4)
        if q.shape != (n, 4):
            raise ValidationError(f"episode.object_quat_exact: length {q.shape[0]} != {n} stamps (shape {q.shape})")
        norm = np.linalg.norm(q, axis=1, keepdims=True)
        arrays["object_quat_exact"] = canonical_quat(np.where(np.abs(norm - 1.0) > 1e-12, q / norm, q))
    if not isinstance(ep.object_id, str) or not ep.object_id:
        raise ValidationError("episode.object_id: must be a non-empty string")
    if known_objects is not None and ep.object_id not in known_objects:
        raise ValidationError(f"episode.object_id: unknown object '{ep.object_id}' (known: {sorted(known_objects)})")
    if not isinstance(ep.shape, Shape):
        raise ValidationError("episode.shape: not a shape description")
    if ep.kind not in PUSH_KINDS:
        raise ValidationError(f"episode.kind: unknown push kind '{ep.kind}' (expected one of {PUSH_KINDS})")
    return replace(ep, stamps=stamps, **arrays)


def make_episode(
    stamps: ArrayLike,
    finger_pos: ArrayLike,
    finger_quat: ArrayLike,
    object_pos: ArrayLike,
    object_quat: ArrayLike,
    *,
    object_id: str,
    shape: Shape,
    kind: str = "unknown",
    params: dict[str, Any] | None = None,
    source: str = "",
    min_steps: int = MIN_STEPS,
    object_pos_exact: ArrayLike | None = None,
    object_quat_exact: ArrayLike | None = None,
) -> Episode:
    """Build and validate an episode (see :func:`check_episode`).

    ``object_pos_exact`` (T+1, 3) and ``object_quat_exact`` (T+1, 4) are the exact
    object poses of simulated data (table frame), both or neither.
    """
    ep = Episode(
        stamps=np.asarray(stamps, dtype=np.float64),
        finger_pos=np.asarray(finger_pos, dtype=np.float64),
        finger_quat=np.asarray(finger_quat, dtype=np.float64),
        object_pos=np.asarray(object_pos, dtype=np.float64),
        object_quat=np.asarray(object_quat, dtype=np.float64),
        object_id=object_id,
        shape=shape,
        kind=kind,
        params=dict(params or {}),
        source=source,
        object_pos_exact=None if object_pos_exact is None else np.asarray(object_pos_exact, dtype=np.float64),
        object_quat_exact=None if object_quat_exact is None else np.asarray(object_quat_exact, dtype=np.float64),
    )
    return check_episode(ep, min_steps=min_steps)


def interpolate_poses(
    stamps: ArrayLike, pos: ArrayLike, quat: ArrayLike, new_stamps: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Interpolate a pose stream at ``new_stamps``: linear in position, slerp in rotation.

    Parameters
    ----------
    stamps : (N,) strictly increasing times.
    pos : (N, 3), quat : (N, 4) (x, y, z, w).
    new_stamps : (M,) times inside ``[stamps[0], stamps[-1]]``.

    Returns
    -------
    pos (M, 3), quat (M, 4) canonical (w >= 0).
    """
    t = np.asarray(stamps, dtype=np.float64)
    tn = np.asarray(new_stamps, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] < 2:
        raise ValidationError("interpolate_poses: need at least 2 stamps")
    if np.any(np.diff(t) <= 0):
        raise ValidationError("interpolate_poses: stamps must be strictly increasing")
    if tn.min() < t[0] - 1e-9 or tn.max() > t[-1] + 1e-9:
        raise ValidationError("interpolate_poses: new stamps outside the recorded interval")
    tn = np.clip(tn, t[0], t[-1])
    p = np.asarray(pos, dtype=np.float64)
    new_pos = np.column_stack([np.interp(tn, t, p[:, k]) for k in range(3)])
    slerp = Slerp(t, Rotation.from_quat(np.asarray(quat, dtype=np.float64)))
    new_quat = canonical_quat(slerp(tn).as_quat())
    return new_pos, new_quat


def resample(ep: Episode, rate_hz: float = RECORD_HZ, *, n_steps: int | None = None) -> Episode:
    """Resample an episode to a fixed rate (default 15 Hz as in the paper), slerping rotations.

    The new stamps start at the first stamp; ``n_steps`` (optional) fixes the
    number of steps, otherwise as many as fit in the recording.  Exact object
    poses, if any, are resampled the same way.
    """
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValidationError(f"resample: rate must be positive, got {rate_hz}")
    dt = 1.0 / rate_hz
    if n_steps is None:
        n_steps = int(np.floor(ep.duration / dt + 1e-9))
    new_t = ep.stamps[0] + dt * np.arange(n_steps + 1)
    if new_t[-1] > ep.stamps[-1] + 1e-9:
        raise ValidationError(
            f"resample: {n_steps} steps at {rate_hz} Hz need {n_steps * dt:.3f} s, episode lasts {ep.duration:.3f} s"
        )
    fp, fq = interpolate_poses(ep.stamps, ep.finger_pos, ep.finger_quat, new_t)
    op, oq = interpolate_poses(ep.stamps, ep.object_pos, ep.object_quat, new_t)
    xp = xq = None
    if ep.object_pos_exact is not None and ep.object_quat_exact is not None:
        xp, xq = interpolate_poses(ep.stamps, ep.object_pos_exact, ep.object_quat_exact, new_t)
    params = dict(ep.params)
    params["rate_hz"] = rate_hz
    return make_episode(
        new_t,
        fp,
        fq,
        op,
        oq,
        object_id=ep.object_id,
        shape=ep.shape,
        kind=ep.kind,
        params=params,
        source=ep.source,
        object_pos_exact=xp,
        object_quat_exact=xq,
    )
