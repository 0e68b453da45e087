"""Push geometry: the one still-line-still finger profile and the record rate."""

from __future__ import annotations

import numpy as np
import pytest

from pushpredict_core.push import MOVE_S, RECORD_HZ, STILL_S, StraightPush, finger_profile, planned_finger_path

START = np.array([0.1, -0.2, 0.05])
END = np.array([0.35, 0.0, 0.05])


def slow_profile(t: float, duration: float, still: float) -> np.ndarray:
    """The profile written out case by case."""
    if t <= still:
        return START.copy()
    if t >= still + duration:
        return END.copy()
    return START + (t - still) / duration * (END - START)


@pytest.mark.parametrize(("duration", "still"), [(MOVE_S, STILL_S), (2.0, 0.0), (0.5, 3.0)])
def test_profile_matches_the_case_by_case_definition(duration: float, still: float) -> None:
    t = np.linspace(-1.0, duration + 2 * still + 1.0, 97)
    got = finger_profile(START, END, t, duration=duration, still=still)
    assert got.shape == (97, 3)
    np.testing.assert_allclose(got, [slow_profile(x, duration, still) for x in t], atol=1e-15)
    assert finger_profile(START, END, still + duration / 2, duration=duration, still=still).shape == (3,)


def test_planned_path_is_the_profile_at_the_record_rate() -> None:
    push = StraightPush(START, END, MOVE_S)
    assert push.still == STILL_S and push.total == MOVE_S + 2 * STILL_S
    path = planned_finger_path(push, 150)
    assert path.shape == (151, 3)
    np.testing.assert_allclose(path, finger_profile(START, END, np.arange(151) / RECORD_HZ, duration=MOVE_S))
    np.testing.assert_allclose(path[0], START)
    np.testing.assert_allclose(path[-1], END)
    # constant speed while moving: equal steps between 1 s and 9 s
    steps = np.linalg.norm(np.diff(path[15:136], axis=0), axis=1)
    np.testing.assert_allclose(steps, np.linalg.norm(END - START) / (MOVE_S * RECORD_HZ))

