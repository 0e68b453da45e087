"""Push planning with a forward model: straight pushes that bring an object to a goal pose.

An addition beyond the paper, which stops at prediction (issue 17).  A push is a straight
finger line of the rig's protocol (:mod:`pushpredict_core.push`: rest, constant speed, rest),
parameterised by

- ``theta``: its direction in the table plane (rad, table frame ``O``),
- ``offset``: where its line passes the object's centre, along the horizontal perpendicular
  ``(-sin theta, cos theta)`` (m),
- ``length``: how far the finger travels past its first contact (m),

at a fixed finger-centre height.  The line's first contact is found by sphere tracing
(:func:`pushpredict_core.trace.trace_contacts`); the finger starts ``approach`` before it.
All candidates of one plan share one speed (the protocol's) and one number of steps: shorter
pushes rest at their end, so the predictor rolls them out in one batched call.

:func:`plan_push` searches the parameters by the cross-entropy method: sample candidates,
roll them out, keep the elite, refit a Gaussian, repeat; the cost of a candidate is the
distance of its predicted final pose to the goal (position plus ``yaw_weight`` times the yaw
difference), plus ``spread_weight`` times the spread of sampled rollouts where the predictor
can sample.  :func:`push_to_goal` closes the loop over pushes: observe, plan, execute,
until the object is within tolerance or the push budget is spent.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_core.features import qmul, qrot, yaw_quat
from pushpredict_core.push import MOVE_S, RECORD_HZ, STILL_S, finger_profile
from pushpredict_core.rollout import sampled_rollouts
from pushpredict_core.shapes import Shape
from pushpredict_core.trace import trace_contacts

FloatArray = NDArray[np.float64]

#: the protocol's finger speed: 25 cm in 8 s (Section IX-B)
PROTOCOL_SPEED = 0.25 / MOVE_S


@dataclass(frozen=True)
class PlannerSettings:
    """Settings of :func:`plan_push` and :func:`push_to_goal` (unknown keys are refused by :meth:`from_dict`).

    Attributes
    ----------
    candidates : rollouts per planned push, over all iterations (>= 4).
    iterations : cross-entropy iterations (>= 1).
    elite : share of each iteration's candidates kept to refit the search distribution, (0, 1).
    min_length, max_length : finger travel past first contact (m).
    approach : finger travel before first contact (m).
    height : finger-centre height above the table (m); None: the object's centre height,
        at least ``radius + 5 mm``.
    cone_deg : full angle of allowed push directions around ``axis_deg`` (360: any direction).
    axis_deg : centre of the allowed directions (deg, table frame); None: from the goal's side,
        i.e. the direction from the object to the goal.
    axis_in_object : ``axis_deg`` is measured from the object's body x axis instead (e.g. to push
        only the faces and directions a model has seen in training: the rig's box pushes run along
        body +x within +-45 deg).
    symmetric_faces : with ``axis_in_object``, also push the faces that the shape's own symmetry
        maps onto the trained one (:meth:`Shape.yaw_symmetry`: 4 for the rig's square box, 2 for a
        cylinder on its side): the object's pose is relabelled by that turn about its body z axis
        before the rollout (the same solid, so the same physics) and the prediction turned back,
        so every push the model is asked about is one of the kind it was trained on.
    yaw_weight : metres of cost per radian of yaw error (0.1: 10 deg cost as much as 1.7 cm).
    spread_weight : cost per metre of final-position spread of sampled rollouts (0: not sampled;
        predictors without a conditional density to sample are planned without it).
    samples : sampled rollouts per candidate for the spread (only with ``spread_weight`` > 0).
    speed : finger speed (m/s); the protocol's 25 cm in 8 s by default.
    rate_hz : recording rate of the steps the predictor rolls out.
    seed : seed of the search.
    """

    candidates: int = 64
    iterations: int = 2
    elite: float = 0.25
    min_length: float = 0.03
    max_length: float = 0.25
    approach: float = 0.02
    height: float | None = None
    cone_deg: float = 360.0
    axis_deg: float | None = None
    axis_in_object: bool = False
    symmetric_faces: bool = True
    yaw_weight: float = 0.1
    spread_weight: float = 0.0
    samples: int = 4
    speed: float = PROTOCOL_SPEED
    rate_hz: float = RECORD_HZ
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlannerSettings:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValidationError(f"planner: unknown setting '{unknown[0]}' (expected one of {sorted(names)})")
        return cls(**d).check()

    def check(self) -> PlannerSettings:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValidationError(f"planner: {msg}")

        need(isinstance(self.candidates, (int, np.integer)) and 4 <= self.candidates <= 4096,
             f"candidates must be an integer in [4, 4096], got {self.candidates!r}")
        need(isinstance(self.iterations, (int, np.integer)) and 1 <= self.iterations <= 20,
             f"iterations must be an integer in [1, 20], got {self.iterations!r}")
        need(self.candidates // self.iterations >= 4, "candidates / iterations must be at least 4")
        need(0.0 < self.elite < 1.0, f"elite must be in (0, 1), got {self.elite!r}")
        need(0.0 < self.min_length <= self.max_length <= 1.0,
             f"lengths must satisfy 0 < min_length <= max_length <= 1 m, got {self.min_length}, {self.max_length}")
        need(0.0 <= self.approach <= 0.2, f"approach must be in [0, 0.2] m, got {self.approach!r}")
        need(self.height is None or 0.0 < self.height < 1.0, f"height must be in (0, 1) m, got {self.height!r}")
        need(0.0 < self.cone_deg <= 360.0, f"cone_deg must be in (0, 360], got {self.cone_deg!r}")
        need(self.axis_deg is None or np.isfinite(self.axis_deg), f"axis_deg must be finite, got {self.axis_deg!r}")
        need(isinstance(self.axis_in_object, (bool, np.bool_)),
             f"axis_in_object must be a bool, got {self.axis_in_object!r}")
        need(isinstance(self.symmetric_faces, (bool, np.bool_)),
             f"symmetric_faces must be a bool, got {self.symmetric_faces!r}")
        need(self.yaw_weight >= 0 and np.isfinite(self.yaw_weight), f"yaw_weight must be >= 0, got {self.yaw_weight!r}")
        need(self.spread_weight >= 0 and np.isfinite(self.spread_weight),
             f"spread_weight must be >= 0, got {self.spread_weight!r}")
        need(isinstance(self.samples, (int, np.integer)) and 2 <= self.samples <= 64,
             f"samples must be an integer in [2, 64], got {self.samples!r}")
        need(0.001 <= self.speed <= 1.0, f"speed must be in [0.001, 1] m/s, got {self.speed!r}")
        need(1.0 <= self.rate_hz <= 1000.0, f"rate_hz must be in [1, 1000], got {self.rate_hz!r}")
        return self


@dataclass(frozen=True)
class Goal:
    """A goal pose in the table plane and its tolerances: ``xy`` (m), ``yaw`` (rad, None: any)."""

    x: float
    y: float
    yaw: float | None = None
    tol_pos: float = 0.02
    tol_yaw: float = np.radians(10.0)

    def check(self, workspace: float = 2.0) -> Goal:
        vals = [self.x, self.y, self.tol_pos, self.tol_yaw] + ([] if self.yaw is None else [self.yaw])
        if not all(np.isfinite(v) for v in vals):
            raise ValidationError("goal: every value must be finite")
        if max(abs(self.x), abs(self.y)) > workspace:
            raise ValidationError(f"goal: ({self.x:.3f}, {self.y:.3f}) m lies outside the {workspace} m workspace")
        if not (0.0 < self.tol_pos <= 0.5):
            raise ValidationError(f"goal: position tolerance must be in (0, 0.5] m, got {self.tol_pos}")
        if not (0.0 < self.tol_yaw <= np.pi):
            raise ValidationError(f"goal: yaw tolerance must be in (0, pi] rad, got {self.tol_yaw}")
        return self


@dataclass(frozen=True)
class PlannedPush:
    """The chosen push and what the model predicts for it.

    ``finger`` ``(T+1, 3)`` finger-centre path (table frame); ``start``/``end`` ``(3,)``;
    ``params`` (theta rad, offset m, length m); ``predicted_pos`` ``(T+1, 3)``,
    ``predicted_quat`` ``(T+1, 4)``; ``cost`` (m); ``evaluated`` candidates; ``seconds`` planning time
    (wall) and ``cpu_seconds`` the CPU time of this process meanwhile (what the plan cost when
    other jobs share the cores).
    """

    finger: FloatArray
    start: FloatArray
    end: FloatArray
    params: tuple[float, float, float]
    predicted_pos: FloatArray
    predicted_quat: FloatArray
    cost: float
    evaluated: int
    seconds: float
    cpu_seconds: float = 0.0


def yaw_of(quat: ArrayLike) -> FloatArray:
    """Yaw (rad) of quaternions ``(..., 4)`` (x, y, z, w): the heading of the body x axis in the table plane."""
    q = np.asarray(quat, dtype=np.float64)
    x = qrot(q, np.broadcast_to(np.array([1.0, 0.0, 0.0]), (*q.shape[:-1], 3)))
    out: FloatArray = np.arctan2(x[..., 1], x[..., 0])
    return out


def wrap(a: ArrayLike) -> FloatArray:
    """Angles wrapped to ``[-pi, pi)``."""
    out: FloatArray = (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi
    return out


def pose_error(pos: ArrayLike, quat: ArrayLike, goal: Goal) -> tuple[FloatArray, FloatArray]:
    """Position error (m, in the table plane) and absolute yaw error (rad; 0 if the goal has no yaw)."""
    p = np.asarray(pos, dtype=np.float64)
    e_pos: FloatArray = np.hypot(p[..., 0] - goal.x, p[..., 1] - goal.y)
    if goal.yaw is None:
        return e_pos, np.zeros_like(e_pos)
    e_yaw: FloatArray = np.abs(wrap(yaw_of(quat) - goal.yaw))
    return e_pos, e_yaw


def reached(pos: ArrayLike, quat: ArrayLike, goal: Goal) -> bool:
    """Whether a pose is within the goal's tolerances."""
    e_pos, e_yaw = pose_error(pos, quat, goal)
    return bool(e_pos <= goal.tol_pos and e_yaw <= goal.tol_yaw)


def n_steps(settings: PlannerSettings) -> int:
    """Steps of every candidate: the longest push's approach and travel at ``speed``, plus both rests."""
    move = (settings.approach + settings.max_length) / settings.speed
    return int(np.ceil((move + 2 * STILL_S) * settings.rate_hz))


def finger_paths(
    shape: Shape,
    obj_pos: ArrayLike,
    obj_quat: ArrayLike,
    params: FloatArray,
    radius: float,
    settings: PlannerSettings,
) -> tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """Finger paths of push parameters ``(N, 3)`` (theta, offset, length) at an object pose.

    Returns
    -------
    paths : ``(N, T+1, 3)`` finger centres at ``t_k = k / rate_hz`` (table frame), ``T = n_steps``.
    starts, ends : ``(N, 3)``.
    ok : ``(N,)`` lines that touch the object (the others are straight lines through nothing).
    """
    p = np.asarray(obj_pos, dtype=np.float64)
    theta, offset, length = params[:, 0], params[:, 1], params[:, 2]
    u = np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=1)
    perp = np.stack([-np.sin(theta), np.cos(theta), np.zeros_like(theta)], axis=1)
    h = settings.height if settings.height is not None else max(float(p[2]), radius + 0.005)
    extent = float(np.abs(shape.edges()).max()) * 2.0 + 2 * radius + 0.05
    origins = np.stack([p[0] + 0 * theta, p[1] + 0 * theta, np.full_like(theta, h)], axis=1)
    origins = origins + offset[:, None] * perp - extent * u
    contact, ok = trace_contacts(shape, p, obj_quat, origins, u, radius, 2.0 * extent)
    starts = contact - settings.approach * u
    ends = contact + length[:, None] * u
    t = np.arange(n_steps(settings) + 1) / settings.rate_hz
    durations = (settings.approach + length) / settings.speed
    paths = np.stack([finger_profile(a, b, t, duration=float(d), still=STILL_S)
                      for a, b, d in zip(starts, ends, durations, strict=True)])
    return paths, starts, ends, ok


def _candidate_cost(
    pos: FloatArray, quat: FloatArray, goal: Goal, settings: PlannerSettings
) -> FloatArray:
    e_pos, e_yaw = pose_error(pos, quat, goal)
    out: FloatArray = e_pos + settings.yaw_weight * e_yaw
    return out


def plan_push(
    predictor: Any,
    shape: Shape,
    obj_pos: ArrayLike,
    obj_quat: ArrayLike,
    goal: Goal,
    *,
    finger_radius: float,
    settings: PlannerSettings | None = None,
    rng: np.random.Generator | int | None = None,
) -> PlannedPush:
    """The push whose predicted final pose is nearest ``goal`` (cross-entropy search, batched rollouts).

    ``predictor`` is any fitted predictor of this object (its ``rollout`` takes ``(N, T+1, 3)``
    finger positions, ``(N, T+1, 4)`` orientations and ``(N, 3)``/``(N, 4)`` start poses).
    ``obj_pos`` ``(3,)``, ``obj_quat`` ``(4,)``: the object's observed pose (table frame).
    """
    st = (settings or PlannerSettings()).check()
    goal.check()
    p0 = np.asarray(obj_pos, dtype=np.float64)
    q0 = np.asarray(obj_quat, dtype=np.float64)
    if p0.shape != (3,) or q0.shape != (4,) or not (np.all(np.isfinite(p0)) and np.all(np.isfinite(q0))):
        raise ValidationError("planner: the object pose must be a finite (3,) position and (4,) quaternion")
    gen = np.random.default_rng(rng if rng is not None else st.seed)
    t0, c0 = time.perf_counter(), time.process_time()
    half = float(np.abs(shape.edges()[..., :2]).max()) + finger_radius
    if st.axis_deg is None:
        axis = float(np.arctan2(goal.y - p0[1], goal.x - p0[0]))
    else:
        axis = float(np.radians(st.axis_deg)) + (float(yaw_of(q0)) if st.axis_in_object else 0.0)
    cone = np.radians(st.cone_deg) / 2.0
    # faces: the shape's turns about body z that map it onto itself (1: only the axis itself)
    faces = shape.yaw_symmetry() if (st.symmetric_faces and st.axis_in_object) else 1
    face_p = np.full(faces, 1.0 / faces)
    # the search runs over (direction relative to its face's axis, offset, length)
    # one search distribution per face, (faces, 3)
    mean = np.tile([0.0, 0.0, 0.5 * (st.min_length + st.max_length)], (faces, 1))
    std = np.tile([min(cone, np.pi / 3), half / 2.0, 0.5 * (st.max_length - st.min_length)], (faces, 1))
    lo = np.array([-cone, -half, st.min_length])
    hi = np.array([cone, half, st.max_length])
    per_iter = st.candidates // st.iterations
    best_cost = np.inf
    best: PlannedPush | None = None
    evaluated = 0
    quat_path = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (n_steps(st) + 1, 4))
    for _it in range(st.iterations):
        if faces == 1:
            face = np.zeros(per_iter, dtype=int)
        elif _it == 0:  # every face gets its share of the first round
            face = np.arange(per_iter) % faces
        else:
            face = gen.choice(faces, size=per_iter, p=face_p)
        rel = np.clip(mean[face] + std[face] * gen.standard_normal((per_iter, 3)), lo, hi)
        turn = 2.0 * np.pi * face / faces  # (n,) rad about body z
        cand = rel.copy()
        cand[:, 0] = axis + turn + rel[:, 0]  # absolute direction (table frame)
        paths, starts, ends, ok = finger_paths(shape, p0, q0, cand, finger_radius, st)
        n = cand.shape[0]
        fq = np.broadcast_to(quat_path, (n, *quat_path.shape)).copy()
        op = np.broadcast_to(p0, (n, 3)).copy()
        # the same solid relabelled: its body x axis turned onto the pushed face's axis
        oq = qmul(np.broadcast_to(q0, (n, 4)), yaw_quat(turn))
        pos, quat, _conf = predictor.rollout(paths, fq, op, oq, rng=gen)
        if faces > 1:  # back to the object's own frame
            quat = qmul(quat, yaw_quat(-turn)[:, None, :])
        cost = _candidate_cost(pos[:, -1], quat[:, -1], goal, st)
        if st.spread_weight > 0 and getattr(predictor, "samples", False):
            cost = cost + st.spread_weight * _spread(predictor, paths, fq, op, oq, st.samples, gen)
        cost = np.where(ok, cost, np.inf)
        evaluated += n
        i = int(np.argmin(cost))
        if cost[i] < best_cost:
            best_cost = float(cost[i])
            best = PlannedPush(finger=paths[i].copy(), start=starts[i].copy(), end=ends[i].copy(),
                               params=(float(cand[i, 0]), float(cand[i, 1]), float(cand[i, 2])),
                               predicted_pos=pos[i].copy(), predicted_quat=quat[i].copy(), cost=best_cost,
                               evaluated=0, seconds=0.0)
        finite = np.flatnonzero(np.isfinite(cost))
        if finite.size >= 2:
            k = max(2, round(st.elite * n))
            best_k = finite[np.argsort(cost[finite])[:k]]
            for f in range(faces):  # refit each face's distribution to its own elite members
                elite = rel[best_k[face[best_k] == f]]
                if elite.shape[0] >= 2:
                    mean[f] = elite.mean(axis=0)
                    std[f] = np.maximum(elite.std(axis=0), 0.05 * (hi - lo))
            if faces > 1:  # the faces of the elite, smoothed so that no face is ruled out at once
                counts = np.bincount(face[best_k], minlength=faces) + 0.5
                face_p = counts / counts.sum()
    if best is None:
        raise ValidationError("planner: no candidate push line touches the object")
    return replace(best, evaluated=evaluated, seconds=time.perf_counter() - t0, cpu_seconds=time.process_time() - c0)


def _spread(predictor: Any, paths: FloatArray, fq: FloatArray, p0: FloatArray, q0: FloatArray, k: int,
            rng: np.random.Generator) -> FloatArray:
    """Final-position spread ``(N,)`` (m, RMS distance to the mean) of ``k`` sampled rollouts per candidate."""
    pos, _quat, _conf = sampled_rollouts(predictor, paths, fq, p0, q0, k, rng=rng)  # (N, k, T+1, 3)
    fin = pos[:, :, -1, :2]
    out: FloatArray = np.sqrt(((fin - fin.mean(axis=1, keepdims=True)) ** 2).sum(-1).mean(axis=1))
    return out


@dataclass
class Episode:
    """What :func:`push_to_goal` did: per push the plan and the observed pose after it."""

    plans: list[PlannedPush] = field(default_factory=list)
    observed: list[tuple[FloatArray, FloatArray]] = field(default_factory=list)
    success: bool = False
    reason: str = ""

    @property
    def pushes(self) -> int:
        return len(self.plans)


def push_to_goal(
    predictor: Any,
    shape: Shape,
    observe: Callable[[], tuple[FloatArray, FloatArray]],
    execute: Callable[[PlannedPush], None],
    goal: Goal,
    *,
    finger_radius: float,
    budget: int = 8,
    settings: PlannerSettings | None = None,
    rng: np.random.Generator | int | None = None,
    on_push: Callable[[int, PlannedPush, tuple[FloatArray, FloatArray]], None] | None = None,
) -> Episode:
    """Closed loop over pushes: observe, stop if within tolerance, plan, execute; at most ``budget`` pushes.

    ``observe()`` returns the object's pose ``((3,), (4,))`` (table frame); ``execute(plan)``
    carries out ``plan.finger``; ``on_push(i, plan, observed)`` reports each push (feedback).
    """
    if not (isinstance(budget, (int, np.integer)) and 1 <= budget <= 100):
        raise ValidationError(f"planner: push budget must be an integer in [1, 100], got {budget!r}")
    goal.check()
    gen = np.random.default_rng(rng)
    out = Episode()
    pose = observe()
    for i in range(budget):
        if reached(pose[0], pose[1], goal):
            out.success, out.reason = True, "reached"
            return out
        try:
            plan = plan_push(predictor, shape, pose[0], pose[1], goal, finger_radius=finger_radius,
                             settings=settings, rng=gen)
        except ValidationError as exc:  # e.g. no line reaches an object that fell over: end, do not crash
            out.reason = f"no plan: {exc} (object at {np.round(pose[0], 3).tolist()})"
            return out
        execute(plan)
        pose = observe()
        out.plans.append(plan)
        out.observed.append(pose)
        if on_push is not None:
            on_push(i, plan, pose)
    out.success = reached(pose[0], pose[1], goal)
    out.reason = "reached" if out.success else "budget spent"
    return out
