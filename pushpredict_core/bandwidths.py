"""Kernel bandwidths learned from the data (an addition beyond the paper).

The paper gives each factor one meta-parameter ``H_i`` (eq. 20) over
rule-of-thumb bandwidths and tuned them by hand.  Over the 28-dimensional joint
space of the global factor the rule of thumb gives about 0.7 standard
deviations per dimension: centimetres for the finger-object relation, far too
wide for contact, so the kernel weights are almost flat over the neighbours and
the product's mode is often "no motion".

Here each factor's bandwidths get one multiplier per *block*: the position and
the rotation part of every input transform and of the output transform (for
KDEF-GA: global factor 3 + 1 transforms, agent factor 2 + 1, so 14 multipliers).
They are chosen by minimising the **held-out one-step error**: pushes left out of
the training set (``holdout`` of them, at least one), the model fitted on the
rest, and for up to ``max_steps`` of the held-out steps the object's next pose
predicted from the *recorded* state; the error is

    J = sum_i E_i / sum_i R_i

with ``E_i`` the mean distance of object points between the predicted and the
recorded next pose and ``R_i`` the mean distance the recorded points moved
(steps where nothing moves count in ``E`` only, so invented motion is
penalised).  The search is coordinate descent in ``log2`` of the multipliers:
for each block in turn, halve (or else double) it while ``J`` falls, then a
second sweep with steps of ``sqrt 2``; the optimiser inside the prediction runs
with the same random numbers for every evaluation, so comparisons are not
noise.

One-step error is not the rollout's error: multipliers that are best one step
ahead make confident open-loop predictions that go wrong where a push
bifurcates (a tipped box that falls back when the finger slides off an edge;
measured on 40 clean box pushes: moving pushes 0.205 -> 0.139 E_av^norm but
glancing ones 1.53 -> 2.37).  A second stage therefore rolls the held-out
pushes out open loop (up to ``rollout_pushes`` of them) with the multipliers
shrunk towards the rule of thumb,
``s^alpha``: ``alpha`` = 1 and 0.5, then 0.25 or 0.75 on the better side,
and keeps the ``alpha`` of the lowest held-out E_av^norm.

The search is bounded by ``max_evaluations`` one-step evaluations (so that its result
does not depend on the machine's speed) and, as a safety limit, by the time budget
``budget_s``, of which the one-step stage may use ``STAGE1_SHARE``.
When a limit is reached the best multipliers so far are kept (and reported).  The chosen multipliers are
stored in the model file and the model is refitted on all its pushes with them.

Written by hand: no library selects per-block bandwidths of a conditional
product-of-kernels density against a one-step prediction error.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.diagnostics import one_step_arrays, point_errors
from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.metrics import push_errors, step_errors

FloatArray = NDArray[np.float64]

#: the input transforms of each factor kind (their order in the factor's input vector)
FACTOR_BLOCKS: dict[str, tuple[str, ...]] = {
    "global": ("finger_motion", "object_in_finger", "table_in_object"),
    "agent": ("agent_motion", "agent_rel"),
}
MIN_SCALE = 1.0 / 64.0
MAX_SCALE = 16.0
#: share of the time budget the one-step search may use (the rest is the rollout stage's)
STAGE1_SHARE = 0.7


def block_names(factor: str, n_env: int) -> list[str]:
    """Names of a factor's input transforms (``env<k>``: one; ``GA``/``GAE``: concatenations)."""
    if factor in FACTOR_BLOCKS:
        return list(FACTOR_BLOCKS[factor])
    if factor.startswith("env"):
        return ["env_rel"]
    if factor == "GA":
        return [*FACTOR_BLOCKS["global"], *FACTOR_BLOCKS["agent"]]
    if factor == "GAE":
        return [*FACTOR_BLOCKS["global"], *FACTOR_BLOCKS["agent"], *[f"env_rel{k}" for k in range(n_env)]]
    raise ValidationError(f"factor: unknown factor '{factor}'")


@dataclass(frozen=True)
class SelectionSettings:
    """Settings of :func:`select_bandwidths`.

    Attributes
    ----------
    holdout : share of the training pushes held out for the objective, in ``(0, 0.5]``.
    max_steps : held-out steps scored per evaluation (>= 10).
    budget_s : time limit of the search in seconds (> 0).
    seed : seeds the held-out split, the steps and the optimiser's random numbers.
    """

    holdout: float = 0.1
    max_steps: int = 600
    budget_s: float = 120.0
    seed: int = 0
    rollout_pushes: int = 24
    max_evaluations: int = 80

    def check(self) -> SelectionSettings:
        if not (isinstance(self.holdout, (int, float)) and 0.0 < self.holdout <= 0.5):
            raise ValidationError(f"bandwidth selection: holdout must be in (0, 0.5], got {self.holdout!r}")
        if not (isinstance(self.max_steps, (int, np.integer)) and 10 <= self.max_steps <= 1_000_000):
            raise ValidationError(
                f"bandwidth selection: max_steps must be an integer in [10, 1e6], got {self.max_steps!r}")
        if not (isinstance(self.rollout_pushes, (int, np.integer)) and 0 <= self.rollout_pushes <= 100_000):
            raise ValidationError(
                f"bandwidth selection: rollout_pushes must be an integer in [0, 1e5], got {self.rollout_pushes!r}")
        if not (isinstance(self.max_evaluations, (int, np.integer)) and 1 <= self.max_evaluations <= 100_000):
            raise ValidationError(
                f"bandwidth selection: max_evaluations must be an integer in [1, 1e5], got {self.max_evaluations!r}")
        if not (isinstance(self.budget_s, (int, float)) and 0.0 < self.budget_s <= 86400.0):
            raise ValidationError(f"bandwidth selection: budget_s must be in (0, 86400] s, got {self.budget_s!r}")
        return self


@dataclass
class SelectionResult:
    """What :func:`select_bandwidths` chose and how.

    ``scales[factor]`` maps ``<transform>.p`` / ``<transform>.r`` (inputs) and
    ``output.p`` / ``output.r`` to the multiplier of the rule-of-thumb bandwidth.
    ``objective_end`` is the held-out one-step objective of the returned ``scales`` (after the
    rollout stage's shrink ``s^alpha``), ``objective_one_step`` the best one of the one-step search.
    """

    scales: dict[str, dict[str, float]]
    objective_start: float
    objective_end: float
    objective_one_step: float
    evaluations: int
    seconds: float
    holdout_pushes: int
    holdout_steps: int
    stopped_by_budget: bool
    alpha: float = 1.0
    rollout_scores: dict[str, float] = field(default_factory=dict)
    history: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("history")
        return d


def split_holdout(
    episodes: Sequence[Episode], share: float, rng: np.random.Generator
) -> tuple[list[Episode], list[Episode]]:
    """Seeded split of pushes into (fit, held out); at least one push on each side."""
    n = len(episodes)
    if n < 2:
        raise ValidationError("bandwidth selection: needs at least 2 training pushes")
    k = int(min(max(1, round(share * n)), n - 1))
    order = rng.permutation(n)
    hold = set(order[:k].tolist())
    return ([e for i, e in enumerate(episodes) if i not in hold], [e for i, e in enumerate(episodes) if i in hold])


def scales_to_arrays(names: list[str], scales: dict[str, float]) -> tuple[FloatArray, FloatArray]:
    """Per-block multiplier vectors (inputs ``(2 n,)``, output ``(2,)``) from a name -> value dict."""
    x = np.array([scales.get(f"{b}.{c}", 1.0) for b in names for c in ("p", "r")])
    y = np.array([scales.get(f"output.{c}", 1.0) for c in ("p", "r")])
    return x, y


def select_bandwidths(
    model: Any,
    holdout: Sequence[Episode],
    settings: SelectionSettings,
    *,
    progress: Callable[[int, float], None] | None = None,
) -> SelectionResult:
    """Choose per-block bandwidth multipliers of a fitted kernel predictor's factors in place.

    Parameters
    ----------
    model : a fitted kernel predictor (``factors_``, ``factor_names_``, ``env_frames_``, ``step``),
        fitted on the pushes *not* in ``holdout``; its factors are left with the chosen multipliers.
    holdout : held-out pushes of the model's shape.
    settings : :class:`SelectionSettings`.
    progress : called as ``progress(evaluations, J)`` after each evaluation.
    """
    settings.check()
    t0 = time.perf_counter()
    rng = np.random.default_rng([settings.seed, 1])
    pairs = [(e, t) for e, ep in enumerate(holdout) for t in range(ep.n_steps)]
    if len(pairs) > settings.max_steps:
        pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), size=settings.max_steps, replace=False))]
    finger, finger_next, obj, obj_next = one_step_arrays(holdout, pairs)
    pts = holdout[0].shape.sample_points(50, rng=np.random.default_rng(0))
    n_env = model.env_frames_.p.shape[0]
    names = [block_names(f, n_env) for f in model.factor_names_]
    keys: list[tuple[int, str]] = []
    for i, nm in enumerate(names):
        keys += [(i, f"{b}.{c}") for b in nm for c in ("p", "r")]
        keys += [(i, "output.p"), (i, "output.r")]
    current: list[dict[str, float]] = [{} for _ in names]
    for i, f in enumerate(model.factors_):
        xs, ys = f.block_scales()
        for j, b in enumerate(names[i]):
            current[i][f"{b}.p"], current[i][f"{b}.r"] = float(xs[2 * j]), float(xs[2 * j + 1])
        current[i]["output.p"], current[i]["output.r"] = float(ys[0]), float(ys[1])

    def apply(i: int) -> None:
        x, y = scales_to_arrays(names[i], current[i])
        model.factors_[i].with_block_scales(x, y)

    history: list[float] = []

    def objective() -> float:
        pred, _c = model.step(finger, finger_next, obj, np.random.default_rng([settings.seed, 2]))
        e, r, _rh = point_errors(obj_next, pred, obj, pts)
        j = float(e.sum() / max(r.sum(), 1e-12))
        history.append(j)
        if progress is not None:
            progress(len(history), j)
        return j

    best = objective()
    start = best
    out_of_time = False

    def try_value(i: int, key: str, value: float) -> bool:
        nonlocal best
        old = current[i][key]
        current[i][key] = value
        apply(i)
        j = objective()
        if j < best - 1e-9:
            best = j
            return True
        current[i][key] = old
        apply(i)
        return False

    stage1_s = STAGE1_SHARE * settings.budget_s  # the rest is kept for the rollout stage
    stage1_done = True
    for step in (2.0, np.sqrt(2.0)):
        for i, key in keys:
            if time.perf_counter() - t0 > stage1_s or len(history) >= settings.max_evaluations:
                out_of_time = time.perf_counter() - t0 > stage1_s
                stage1_done = False
                break
            moved = False
            for direction in (1.0 / step, step):
                while time.perf_counter() - t0 <= stage1_s and len(history) < settings.max_evaluations:
                    v = current[i][key] * direction
                    if not (MIN_SCALE <= v <= MAX_SCALE) or not try_value(i, key, v):
                        break
                    moved = True
                if moved:
                    break
        if not stage1_done:
            break
    one_step = {i: dict(c) for i, c in enumerate(current)}
    alpha, scores = 1.0, {}
    pushes = list(holdout)[: settings.rollout_pushes]
    if pushes:
        best_score = np.inf
        todo = [1.0, 0.5]
        while todo:
            a = todo.pop(0)
            if time.perf_counter() - t0 > settings.budget_s:
                out_of_time = True
                break
            for i in one_step:
                current[i] = {k: float(v**a) for k, v in one_step[i].items()}
                apply(i)
            s = rollout_score(model, pushes, settings.seed)
            scores[f"{a:g}"] = s
            if s < best_score - 1e-12:
                best_score, alpha = s, a
            if a == 0.5:  # bisect once more on the better side
                todo.append(0.25 if alpha == 0.5 else 0.75)
        for i in one_step:
            current[i] = {k: float(v**alpha) for k, v in one_step[i].items()}
            apply(i)
    one_step_best = best
    if alpha != 1.0:  # report the one-step objective of the multipliers returned, not of the stage-1 best
        best = objective()
        history.pop()
    return SelectionResult(
        scales={model.factor_names_[i]: dict(c) for i, c in enumerate(current)},
        objective_start=start,
        objective_end=best,
        objective_one_step=one_step_best,
        evaluations=len(history),
        seconds=time.perf_counter() - t0,
        holdout_pushes=len(holdout),
        holdout_steps=len(pairs),
        stopped_by_budget=out_of_time,
        alpha=alpha,
        rollout_scores=scores,
        history=history,
    )


def rollout_score(model: Any, episodes: Sequence[Episode], seed: int) -> float:
    """Mean per-push E_av^norm of open-loop rollouts of ``episodes`` (one shape), seeded."""
    groups: dict[int, list[Episode]] = {}
    for e in episodes:
        groups.setdefault(e.n_steps, []).append(e)
    pts = episodes[0].shape.sample_points(50, rng=np.random.default_rng(0))
    vals: list[float] = []
    for n, eps in sorted(groups.items()):
        fp, fq = np.stack([e.finger_pos for e in eps]), np.stack([e.finger_quat for e in eps])
        op, oq = np.stack([e.object_pos[0] for e in eps]), np.stack([e.object_quat[0] for e in eps])
        pos, quat, _c = model.rollout(fp, fq, op, oq, rng=np.random.default_rng([seed, 3, n]))
        e_t, r_t = step_errors(np.stack([e.object_pos for e in eps]), np.stack([e.object_quat for e in eps]),
                               pos, quat, pts)
        vals += [push_errors(e_t[k], r_t[k]).e_av_norm for k in range(len(eps))]
    return float(np.mean(vals))
