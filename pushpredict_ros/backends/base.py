"""The arm backend interface the ``arm_driver`` node drives (no ROS imports here).

A backend moves the finger tip of one arm in straight Cartesian lines in the table frame
(``z = 0`` on the table surface, metres) and reports joint states and the tip pose. Limits are
checked before anything moves (:meth:`ArmBackend.check_line`); a refused line raises
:class:`LimitError` whose message gives the reason.

Backends: ``fake`` (:mod:`pushpredict_ros.backends.fake`, the simulated Katana of rig_sim);
more are added through :mod:`pushpredict_ros.backends` (a registry by name).
"""

from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import PushPredictError, ValidationError

FloatArray = NDArray[np.float64]


class LimitError(ValidationError):
    """A commanded motion violates a joint, velocity or workspace limit; nothing moved."""


class MotionAborted(PushPredictError):
    """A motion was stopped (stop request, watchdog) before it finished."""


@dataclass(frozen=True)
class Limits:
    """Cartesian and joint limits checked before every motion.

    Attributes
    ----------
    workspace_min, workspace_max : (3,) corners of the box (table frame, m) the tip must stay in.
    max_speed : largest tip speed along a line, m/s.
    max_duration : longest accepted motion, s.
    max_joint_speed : largest joint speed of the planned motion, rad/s (checked by backends
        that know their kinematics).
    """

    workspace_min: tuple[float, float, float] = (0.05, -0.45, 0.016)
    workspace_max: tuple[float, float, float] = (0.80, 0.45, 0.60)
    max_speed: float = 0.25
    max_duration: float = 60.0
    max_joint_speed: float = 1.5

    def check(self) -> Limits:
        """Validate the limits themselves; raises ValidationError naming the field."""
        lo = np.asarray(self.workspace_min, dtype=float)
        hi = np.asarray(self.workspace_max, dtype=float)
        if (
            lo.shape != (3,)
            or hi.shape != (3,)
            or not np.all(np.isfinite(lo))
            or not np.all(np.isfinite(hi))
        ):
            raise ValidationError("workspace_min/workspace_max: must be 3 finite numbers each")
        if np.any(lo >= hi):
            raise ValidationError(
                f"workspace_min {lo.tolist()} must be below workspace_max {hi.tolist()} on every axis"
            )
        for name in ("max_speed", "max_duration", "max_joint_speed"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValidationError(f"{name}: must be a positive number, got {v!r}")
        return self


@dataclass(frozen=True)
class Sample:
    """One state sample during or between motions; ``t`` on the backend's clock (s).

    ``tip_pos`` (3,), ``tip_quat`` (4,) xyzw table frame; ``joint_pos``/``joint_vel`` (J,);
    ``object_pos``/``object_quat`` the true object pose if the backend knows it, else None;
    ``image`` an (H, W, 3) uint8 RGB camera frame taken at ``t`` or None.
    """

    t: float
    tip_pos: FloatArray
    tip_quat: FloatArray
    joint_pos: FloatArray
    joint_vel: FloatArray
    object_pos: FloatArray | None = None
    object_quat: FloatArray | None = None
    image: NDArray[np.uint8] | None = None


@dataclass
class Trajectory:
    """What a motion recorded: samples in time order, and whether it ran to the end."""

    samples: list[Sample] = field(default_factory=list)
    completed: bool = False
    reason: str = ""

    @property
    def stamps(self) -> FloatArray:
        return np.array([s.t for s in self.samples], dtype=float)

    @property
    def tip_pos(self) -> FloatArray:
        return np.array([s.tip_pos for s in self.samples], dtype=float).reshape(-1, 3)


#: ``feedback_cb(progress, sample)``: progress in [0, 1], called for every state sample.
FeedbackCallback = Callable[[float, Sample], None]


class ArmBackend(ABC):
    """One arm. Thread-safe: state queries may come from other threads during a motion.

    Subclasses implement :meth:`connect`, :meth:`joint_state`, :meth:`tip_pose`,
    :meth:`_execute` and :meth:`close`; they may override :meth:`object_pose`,
    :meth:`_check_joints` and :meth:`now`.
    """

    name: ClassVar[str] = ""

    def __init__(self, *, limits: Limits | None = None) -> None:
        self.limits = (limits if limits is not None else Limits()).check()
        self._stop = threading.Event()

    # -- lifecycle -------------------------------------------------------------------------
    @abstractmethod
    def connect(self) -> None:
        """Open the connection to the arm (or start the simulation)."""

    @abstractmethod
    def close(self) -> None:
        """Release the arm; further calls are undefined."""

    # -- state -----------------------------------------------------------------------------
    @abstractmethod
    def joint_state(self) -> tuple[list[str], FloatArray, FloatArray]:
        """Joint names, positions (rad) ``(J,)`` and velocities (rad/s) ``(J,)``."""

    @abstractmethod
    def tip_pose(self) -> tuple[FloatArray, FloatArray]:
        """Finger tip centre ``(3,)`` and orientation ``(4,)`` xyzw in the table frame."""

    def object_pose(self) -> tuple[FloatArray, FloatArray] | None:
        """Ground-truth object pose ``(3,)``, ``(4,)`` (table frame), or None if unknown."""
        return None

    def object_info(self) -> dict[str, Any] | None:
        """``{"object_id": ..., "shape": shape.to_dict()}`` if the backend knows its object."""
        return None

    def now(self) -> float:
        """The backend's clock, s (stamps of its samples). Default: wall time."""
        return time.time()

    def sample(self) -> Sample:
        """The current state as a :class:`Sample` (no image)."""
        _names, q, qd = self.joint_state()
        p, quat = self.tip_pose()
        obj = self.object_pose()
        return Sample(
            self.now(),
            p,
            quat,
            q,
            qd,
            None if obj is None else obj[0],
            None if obj is None else obj[1],
        )

    # -- motion ----------------------------------------------------------------------------
    def check_line(self, start: ArrayLike, end: ArrayLike, duration: float) -> None:
        """Refuse a line that breaks a limit; raises :class:`LimitError` with the reason.

        Checks: finite inputs; ``0 < duration <= max_duration``; start and end inside the
        workspace box (a box is convex, so the whole line is); speed ``<= max_speed``; then
        the backend's joint checks (:meth:`_check_joints`).
        """
        s = np.asarray(start, dtype=float)
        e = np.asarray(end, dtype=float)
        if s.shape != (3,) or e.shape != (3,):
            raise LimitError("start and end must be 3-D points")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(e)) and math.isfinite(duration)):
            raise LimitError("start, end and duration must be finite (NaN or inf given)")
        lim = self.limits
        if not 0 < duration <= lim.max_duration:
            raise LimitError(f"duration {duration:g} s outside (0, {lim.max_duration:g}] s")
        lo, hi = np.asarray(lim.workspace_min), np.asarray(lim.workspace_max)
        for name, p in (("start", s), ("end", e)):
            out = (p < lo) | (p > hi)
            if np.any(out):
                axis = "xyz"[int(np.flatnonzero(out)[0])]
                raise LimitError(
                    f"workspace: {name} {np.round(p, 4).tolist()} outside the workspace on {axis} "
                    f"(box {list(lim.workspace_min)} .. {list(lim.workspace_max)})"
                )
        speed = float(np.linalg.norm(e - s)) / duration
        if speed > lim.max_speed:
            raise LimitError(
                f"velocity: tip speed {speed:.3f} m/s exceeds max_speed {lim.max_speed:g} m/s"
            )
        self._check_joints(s, e, duration)

    def _check_joints(self, start: FloatArray, end: FloatArray, duration: float) -> None:  # noqa: B027
        """Backend hook: raise :class:`LimitError` if the line leaves joint or joint-speed limits."""

    def execute_line(
        self,
        start: ArrayLike,
        end: ArrayLike,
        duration: float,
        feedback_cb: FeedbackCallback | None = None,
        *,
        still: float = 1.0,
    ) -> Trajectory:
        """Check the limits, then move the tip to ``start``, rest ``still`` s, move in a straight
        line to ``end`` in ``duration`` s at constant speed, rest ``still`` s.

        Returns the recorded :class:`Trajectory` (``completed`` False if stopped, with the
        reason). Raises :class:`LimitError` (nothing moved) if a limit would be broken.
        """
        s = np.asarray(start, dtype=float)
        e = np.asarray(end, dtype=float)
        self.check_line(s, e, float(duration))
        if not (math.isfinite(still) and still >= 0):
            raise LimitError(f"still: must be >= 0 s, got {still}")
        self._stop.clear()
        return self._execute(s, e, float(duration), float(still), feedback_cb)

    @abstractmethod
    def _execute(
        self,
        start: FloatArray,
        end: FloatArray,
        duration: float,
        still: float,
        feedback_cb: FeedbackCallback | None,
    ) -> Trajectory:
        """Run a checked line; poll :meth:`stop_requested` and end early when it is set."""

    def stop(self) -> None:
        """Stop the current motion as soon as possible (thread-safe; no-op when idle)."""
        self._stop.set()

    def stop_requested(self) -> bool:
        return self._stop.is_set()


def parse_vector(values: Sequence[float], name: str) -> tuple[float, float, float]:
    """Three finite floats from a parameter value; raises ValidationError naming ``name``."""
    v = [float(x) for x in values]
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValidationError(f"{name}: expected 3 finite numbers, got {list(values)!r}")
    return (v[0], v[1], v[2])
