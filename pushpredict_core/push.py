"""Push geometry: the paper's record rate and the still-line-still finger profile.

One definition, used by the simulated rig (``rig_sim.protocol.finger_target``), the arm
backends (what the finger is commanded to do), and the predictor node (the finger path it
predicts for a requested push): they must agree step for step.

Protocol (Kopicki et al., Section IX-B): the finger rests :data:`STILL_S` s at the start,
moves in a straight line at constant speed for the push's motion duration (8 s in the
paper), rests :data:`STILL_S` s at the end; poses are stored at :data:`RECORD_HZ`.
All positions are in the table frame (m), times in s from the push's start.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Rate at which push episodes are recorded and predicted (paper: 15 Hz).
RECORD_HZ = 15.0
#: Seconds the finger rests at the start and at the end of a push (paper: 1 s each).
STILL_S = 1.0
#: Seconds the finger moves in the paper's protocol (1 + 8 + 1 s in all).
MOVE_S = 8.0
#: Nominal length (m) of a push in the paper's protocol (25 +- 5 cm).
PUSH_LENGTH_M = 0.25


def finger_profile(
    start: ArrayLike, end: ArrayLike, t: float | ArrayLike, *, duration: float, still: float = STILL_S
) -> FloatArray:
    """Finger position(s) at time(s) ``t`` of a still-line-still push: ``(3,)`` or ``(N, 3)``.

    Parameters
    ----------
    start, end : (3,) finger centre at the start and the end of the line (table frame, m).
    t : s from the push's start, scalar or ``(N,)``.
    duration : s of constant-speed motion from ``start`` to ``end`` (> 0).
    still : s of rest at ``start`` before the motion (the push rests at ``end`` after it).
    """
    a = np.asarray(start, dtype=float)
    b = np.asarray(end, dtype=float)
    s = np.clip((np.asarray(t, dtype=float) - still) / duration, 0.0, 1.0)
    out: FloatArray = a + np.multiply.outer(s, b - a)
    return out


@dataclass(frozen=True)
class StraightPush:
    """A straight finger push in the table frame: ``start``/``end`` ``(3,)`` m, motion ``duration`` s.

    The finger rests ``still`` s at ``start``, moves at constant speed to ``end`` in
    ``duration`` s, and rests ``still`` s at ``end`` (the paper's protocol: 1 + 8 + 1 s).
    """

    start: FloatArray
    end: FloatArray
    duration: float
    still: float = STILL_S

    @property
    def total(self) -> float:
        """s from the push's start to its end, both rests included."""
        return self.duration + 2.0 * self.still

    def finger_at(self, t: float | ArrayLike) -> FloatArray:
        """Finger position(s) at ``t`` s from the push's start (:func:`finger_profile`)."""
        return finger_profile(self.start, self.end, t, duration=self.duration, still=self.still)


def planned_finger_path(push: StraightPush, n_steps: int, rate_hz: float = RECORD_HZ) -> FloatArray:
    """Finger positions ``(n_steps + 1, 3)`` at ``t_k = k / rate_hz`` (table frame).

    The profile the arm executes: still at ``start`` for ``push.still`` s, constant speed
    to ``end`` over ``push.duration`` s, then still at ``end``.
    """
    return push.finger_at(np.arange(n_steps + 1, dtype=float) / rate_hz)

