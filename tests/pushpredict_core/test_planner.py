"""The push planner against an analytic forward model whose best push is known."""

from __future__ import annotations

import os

import numpy as np
import pytest

from pushpredict_core.errors import ValidationError
from pushpredict_core.planner import (
    Goal,
    PlannerSettings,
    finger_paths,
    n_steps,
    plan_push,
    pose_error,
    push_to_goal,
    yaw_of,
)
from pushpredict_core.shapes import Polyflap, shape_from_dict

BOX = shape_from_dict({"kind": "box", "size": [0.1, 0.1, 0.15]})
R = 0.015
P0 = np.array([0.36, 0.0, 0.075])
Q0 = np.array([0.0, 0.0, 0.0, 1.0])


class Carried:
    """Analytic model: once the finger is within ``R`` of the box's surface the box translates with it.

    (A box pushed at its centre line with a sticking finger, no rotation.)  The planner should
    find the push straight at the goal whose travel equals the goal distance.
    """

    name = "carried"

    def rollout(self, fp, fq, op, oq, *, rng=None):
        n, t1, _ = fp.shape
        pos = np.repeat(op[:, None, :], t1, axis=1).copy()
        quat = np.repeat(oq[:, None, :], t1, axis=1).copy()
        for t in range(1, t1):
            rel = fp[:, t] - pos[:, t - 1]
            _s, _n, d = BOX.closest_points(rel)
            push = d < R - 1e-9
            step = fp[:, t] - fp[:, t - 1]
            pos[:, t] = pos[:, t - 1] + np.where(push[:, None], step, 0.0)
        return pos, quat, np.ones((n, t1))


def test_finger_paths_touch_the_box_and_rest_at_both_ends() -> None:
    st = PlannerSettings()
    params = np.array([[0.0, 0.0, 0.1], [np.pi / 2, 0.02, 0.05], [0.0, 0.5, 0.1]])
    paths, starts, ends, ok = finger_paths(BOX, P0, Q0, params, R, st)
    assert ok.tolist() == [True, True, False]  # the third line passes 50 cm beside the box
    assert paths.shape == (3, n_steps(st) + 1, 3)
    # first contact: the sphere touches the -x face (x = 0.31) at the box's centre height
    np.testing.assert_allclose(starts[0] + [st.approach, 0, 0], [0.31 - R, 0.0, 0.075], atol=1e-4)
    np.testing.assert_allclose(ends[0], [0.31 - R + 0.1, 0.0, 0.075], atol=1e-4)
    np.testing.assert_allclose(paths[0, 0], starts[0])
    np.testing.assert_allclose(paths[0, -1], ends[0], atol=1e-9)
    speed = np.linalg.norm(np.diff(paths[0], axis=0), axis=1) * st.rate_hz
    assert speed.max() == pytest.approx(st.speed, rel=1e-9)
    assert np.all(speed[: int(st.rate_hz) - 1] == 0)  # the first second rests


def test_plan_push_finds_the_straight_push_of_the_right_length() -> None:
    goal = Goal(x=0.48, y=0.03)
    plan = plan_push(Carried(), BOX, P0, Q0, goal, finger_radius=R,
                     settings=PlannerSettings(candidates=96, iterations=3), rng=0)
    e_pos, _ = pose_error(plan.predicted_pos[-1], plan.predicted_quat[-1], goal)
    assert e_pos < 0.01
    assert plan.evaluated == 96
    # the process's CPU time during the plan: positive, at most its wall time on every core (plus the
    # clocks' resolution)
    assert 0.0 < plan.cpu_seconds <= plan.seconds * (os.cpu_count() or 1) + 0.02
    direction = plan.end - plan.start
    assert abs(np.arctan2(direction[1], direction[0]) - np.arctan2(0.03, 0.12)) < 0.15


def test_push_to_goal_closes_the_loop_and_stops_at_the_goal() -> None:
    model = Carried()
    state = {"p": P0.copy(), "q": Q0.copy()}
    executed = []

    def observe():
        return state["p"].copy(), state["q"].copy()

    def execute(plan):
        pos, quat, _ = model.rollout(plan.finger[None], np.tile([0.0, 0.0, 0.0, 1.0], (1, plan.finger.shape[0], 1)),
                                     state["p"][None], state["q"][None])
        executed.append(plan)
        state["p"], state["q"] = pos[0, -1], quat[0, -1]

    goal = Goal(x=0.30, y=-0.12, tol_pos=0.015)
    ep = push_to_goal(model, BOX, observe, execute, goal, finger_radius=R, budget=6,
                      settings=PlannerSettings(candidates=64, iterations=2), rng=1)
    assert ep.success and ep.reason == "reached"
    assert 1 <= ep.pushes == len(executed) <= 6
    assert pose_error(state["p"], state["q"], goal)[0] <= 0.015
    # already there: no push at all
    again = push_to_goal(model, BOX, observe, execute, goal, finger_radius=R, budget=6, rng=1)
    assert again.success and again.pushes == 0


def test_yaw_of_matches_rotation_about_z() -> None:
    a = np.array([-3.0, -1.0, 0.0, 0.7, 2.9])
    q = np.stack([np.zeros_like(a), np.zeros_like(a), np.sin(a / 2), np.cos(a / 2)], axis=1)
    np.testing.assert_allclose(yaw_of(q), a, atol=1e-12)
    e_pos, e_yaw = pose_error([0.1, 0.0, 0.0], q[3], Goal(x=0.1, y=0.1, yaw=-0.7))
    assert e_pos == pytest.approx(0.1) and e_yaw == pytest.approx(1.4)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"candidates": 2}, "candidates"),
        ({"iterations": 0}, "iterations"),
        ({"min_length": 0.3, "max_length": 0.1}, "lengths"),
        ({"cone_deg": 0.0}, "cone_deg"),
        ({"yaw_weight": float("nan")}, "yaw_weight"),
    ],
)
def test_bad_settings_are_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        PlannerSettings(**kwargs).check()


def test_unknown_setting_and_bad_goals_are_refused() -> None:
    with pytest.raises(ValidationError, match="unknown setting 'candidate'"):
        PlannerSettings.from_dict({"candidate": 8})
    with pytest.raises(ValidationError, match="finite"):
        Goal(x=float("nan"), y=0.0).check()
    with pytest.raises(ValidationError, match="outside"):
        Goal(x=5.0, y=0.0).check()
    with pytest.raises(ValidationError, match="budget"):
        push_to_goal(Carried(), BOX, lambda: (P0, Q0), lambda p: None, Goal(x=0.4, y=0.0), finger_radius=R, budget=0)


def test_no_line_reaching_the_object_ends_the_loop_with_a_reason() -> None:
    """Finger lines 50 cm above the box touch nothing: the loop ends, saying why, without a push."""
    executed = []
    ep = push_to_goal(Carried(), BOX, lambda: (P0, Q0), executed.append, Goal(x=0.45, y=0.0), finger_radius=R,
                      budget=3, settings=PlannerSettings(candidates=8, iterations=1, height=0.5))
    assert not ep.success and ep.pushes == 0 and executed == []
    assert ep.reason.startswith("no plan: planner: no candidate push line touches the object")


class CarriedAlongBodyX(Carried):
    """``Carried``, but it records the direction of every queried push in the object's body frame
    (the relabelled one it is given): a model trained on pushes along body +x only."""

    def __init__(self) -> None:
        self.body_dirs: list[float] = []

    def rollout(self, fp, fq, op, oq, *, rng=None):
        d = fp[:, -1] - fp[:, 0]
        self.body_dirs.extend((np.arctan2(d[:, 1], d[:, 0]) - yaw_of(oq)).tolist())
        return super().rollout(fp, fq, op, oq, rng=rng)


@pytest.mark.parametrize("symmetric", [False, True])
def test_symmetric_faces_reach_a_goal_behind_the_box_with_pushes_of_the_trained_kind(symmetric: bool) -> None:
    # the box turned 30 deg; the goal 12 cm behind it (along its body -x axis)
    yaw0 = np.radians(30.0)
    q0 = np.array([0.0, 0.0, np.sin(yaw0 / 2), np.cos(yaw0 / 2)])
    goal = Goal(x=P0[0] - 0.12 * np.cos(yaw0), y=P0[1] - 0.12 * np.sin(yaw0))
    model = CarriedAlongBodyX()
    st = PlannerSettings(candidates=128, iterations=4, cone_deg=100.0, axis_deg=0.0, axis_in_object=True,
                         symmetric_faces=symmetric)
    plan = plan_push(model, BOX, P0, q0, goal, finger_radius=R, settings=st, rng=0)
    # every push the model saw ran along its body +x within the cone (+-50 deg)
    rel = (np.asarray(model.body_dirs) + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(rel).max() <= np.radians(50.0) + 1e-9
    e_pos, e_yaw = pose_error(plan.predicted_pos[-1], plan.predicted_quat[-1], Goal(goal.x, goal.y, yaw0))
    # the prediction comes back in the box's own frame (this model does not turn it)
    assert e_yaw < 1e-9
    if symmetric:  # the square box has 4 equivalent faces: the one facing the goal is pushed
        assert e_pos < 0.01
        d = plan.end - plan.start
        assert abs(((np.arctan2(d[1], d[0]) - (yaw0 + np.pi)) + np.pi) % (2 * np.pi) - np.pi) < 0.2
    else:  # only pushes along body +x: the goal behind cannot be approached
        assert e_pos > 0.11


def test_yaw_symmetry_of_the_shapes() -> None:
    assert BOX.yaw_symmetry() == 4  # square footprint
    assert shape_from_dict({"kind": "box", "size": [0.1, 0.14, 0.15]}).yaw_symmetry() == 2
    assert shape_from_dict({"kind": "cylinder", "radius": 0.04, "length": 0.15}).yaw_symmetry() == 2
    assert Polyflap().yaw_symmetry() == 1
