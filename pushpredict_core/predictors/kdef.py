"""Kernel density forward models: KDEF-G, KDEF-GA, KDEF-GAE, KDE-GA, KDE-GAE (Sections VII, VIII-C).

The conditional density of the object's body-frame motion ``m = T^{B_t,B_t+1}``
is a product of factors (eq. 9/19), each a kernel density
(:class:`~pushpredict_core.kde.FactorDensity`) in its own frame ``G_i``:

- ``global``  ``p(m | T^{A_t,A_t+1}, T^{A_t,B_t}, T^{B_t,O})`` (``G`` = object frame);
- ``agent``   ``p(G^-1 m G | T^{A^l_t,A^l_t+1}, T^{A^l_t,B^l_t})``, ``G = B^l_t``;
- ``env<k>``  ``p(G^-1 m G | T^{E^{S_k},B^{S_k}})``, ``G = B^{S_k}`` (one density per contact).

KDEF-G uses the global factor, KDEF-GA global and agent, KDEF-GAE global,
agent and all environment factors.  KDE-GA and KDE-GAE use one factor whose
input is the concatenation of the global and agent (and environment) inputs,
with output ``m``.

Prediction (eq. 27): the input weights of each factor's ``m_max`` most relevant
samples are computed once per step; then differential evolution maximises the
log product over ``m`` (a vector in the ``param`` parameterisation).  Its
initial population is drawn from the factors: pick a factor at random, a
sample ``j`` with probability ``w_ij / sum_j w_ij``, perturb its ``y_ij`` with
the factor's output bandwidths and map it back to an object motion
``G_i y G_i^-1``; one member is the zero motion.  Quaternions are re-normalised
after every change.

No relevant data: when the first factor (global, or the single KDE factor) has
no training sample within ``max_distance`` bandwidths of the query (e.g. the
finger is far from anything seen in training), the prediction is *no motion*
and the confidence 0.  An agent or environment factor without relevant samples
is left out of that step's product.  Confidence otherwise is
``exp(-d_min / (2 D))`` of the first factor's nearest sample (distance ``d_min``
in ``D`` input dimensions): 1 for an exact match, ``exp(-1/2)`` at one
bandwidth per dimension.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.bandwidths import (
    MAX_SCALE,
    MIN_SCALE,
    SelectionSettings,
    block_names,
    scales_to_arrays,
    select_bandwidths,
    split_holdout,
)
from pushpredict_core.contact import (
    candidate_depths,
    centre_of_mass,
    outline_points,
    penetration_gap,
    resolve_finger,
    settle_unsupported,
)
from pushpredict_core.de import DESettings, maximise
from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import (
    DEFAULT_FINGER_RADIUS,
    Pose,
    StepInputs,
    compose,
    conjugate,
    env_frames_for,
    factor_frame,
    factor_inputs,
    from_vectors,
    inverse,
    samples_by_shape,
    step_inputs,
    to_vectors,
    unconjugate,
)
from pushpredict_core.kde import (
    INDEX_KINDS,
    FactorDensity,
    block_size,
    check_H,
    current_memory,
    normalise_quats,
    remembered_neighbours,
)
from pushpredict_core.predictors.base import Predictor, register
from pushpredict_core.shapes import BoxPart, CylinderPart, Shape
from pushpredict_core.transforms import PARAMETERISATIONS

FloatArray = NDArray[np.float64]

#: fall rate of an unsupported object (deg per step) where the training data show too few falls
DEFAULT_FALL_RATE_DEG = 6.0
MIN_FALL_SAMPLES = 20
#: ``learned``: per-block multipliers chosen on held-out pushes; ``rule-of-thumb``: the paper's bandwidths
BANDWIDTH_MODES = ("learned", "rule-of-thumb")
#: ``finger_slack`` (m; ``contact_constraint`` on): how deep the finger may stay inside the
#: optimiser's chosen pose before a rollout step moves the object out along the contact's horizontal
#: normal, by the depth beyond it (:func:`~pushpredict_core.contact.resolve_finger`).  Within it the
#: optimiser's penetration term alone keeps the finger on the surface.  KDEF's default since
#: 2026-12-25 is ``DEFAULT_FINGER_SLACK``; 0 is the rule before (every penetration resolved; the
#: hybrid's default), ``MAX_FINGER_SLACK`` resolves nothing.  Measured in docs/results.md ("The
#: finger's resolution step").
DEFAULT_FINGER_SLACK = 3e-3
MAX_FINGER_SLACK = 0.1
#: ``fast`` (default): ``compiled`` with the k-d tree in the principal subspace the factor's rows span
#: (``FactorDensity.neighbours(fast=True)``), a compiled merge of its answers and the kernel
#: sums' exponentials vectorised (``compiled.exp_sum``), the same predictions to rounding;
#: ``compiled``: the optimiser's generations in numba (:mod:`pushpredict_core.compiled`; quaternion
#: parameterisations of shapes made of box and cylinder parts, else ``numpy``); ``numpy``: the reference
ENGINES = ("fast", "compiled", "numpy")
#: Largest ``neighbour_eps``: the k-d tree's approximation factor (``1 + eps`` times the true k-th
#: distance at most); 0 is the exact search.  An addition of this project (issue 16), measured in
#: docs/results.md; beyond a few the tree returns near-random neighbours.
MAX_NEIGHBOUR_EPS = 10.0


def _check_scales(name: str, scales: object) -> None:
    if not isinstance(scales, dict):
        raise ValidationError(f"{name}: bandwidth_scales must be a mapping factor -> block -> multiplier")
    for factor, blocks in scales.items():
        if not isinstance(blocks, dict):
            raise ValidationError(f"{name}: bandwidth_scales['{factor}'] must be a mapping block -> multiplier")
        for block, v in blocks.items():
            if not (isinstance(v, (int, float)) and MIN_SCALE <= v <= MAX_SCALE):
                raise ValidationError(
                    f"{name}: bandwidth_scales['{factor}']['{block}'] must be in [{MIN_SCALE}, {MAX_SCALE}], got {v!r}")


class _KernelPredictor(Predictor):
    """Shared implementation; subclasses set ``name`` and ``layout``."""

    params: ClassVar[tuple[str, ...]] = PARAMETERISATIONS
    family: ClassVar[str] = "kernel"
    learned: ClassVar[bool] = True
    samples: ClassVar[bool] = True
    #: factor kinds: "global", "agent", "env" (expanded to env0..envK-1), "GA", "GAE"
    layout: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        *,
        param: str = "quat",
        H: float = 1.0,
        m_max: int = 100,
        finger_radius: float = DEFAULT_FINGER_RADIUS,
        env_frames: list[list[float]] | None = None,
        index: str = "tree",
        min_bandwidth: float = 5e-4,
        max_distance: float = 5.0,
        population: int = 24,
        generations: int = 20,
        crossover: float = 0.8,
        weight: float = 0.6,
        tol: float = 1e-3,
        patience: int = 3,
        bandwidths: str = "learned",
        bandwidth_scales: dict[str, dict[str, float]] | None = None,
        selection_budget: float = 120.0,
        selection_holdout: float = 0.1,
        selection_steps: int = 600,
        selection_evaluations: int = 80,
        contact_constraint: bool = True,
        contact_tolerance: float = 1e-3,
        support_gap: float = 3e-3,
        fall_rate_deg: float | None = None,
        finger_slack: float = DEFAULT_FINGER_SLACK,
        engine: str = "fast",
        neighbour_eps: float = 0.0,
    ) -> None:
        self.param = param
        self.H = H
        self.m_max = m_max
        self.finger_radius = finger_radius
        self.env_frames = env_frames
        self.index = index
        self.min_bandwidth = min_bandwidth
        self.max_distance = max_distance
        self.population = population
        self.generations = generations
        self.crossover = crossover
        self.weight = weight
        self.tol = tol
        self.patience = patience
        self.bandwidths = bandwidths
        self.bandwidth_scales = bandwidth_scales
        self.selection_budget = selection_budget
        self.selection_holdout = selection_holdout
        self.selection_steps = selection_steps
        self.selection_evaluations = selection_evaluations
        self.contact_constraint = contact_constraint
        self.contact_tolerance = contact_tolerance
        self.support_gap = support_gap
        self.fall_rate_deg = fall_rate_deg
        self.finger_slack = finger_slack
        self.engine = engine
        self.neighbour_eps = neighbour_eps

    # ------------------------------------------------------------ settings
    def _check_settings(self) -> None:
        super()._check_settings()
        check_H(self.H)
        if not (isinstance(self.m_max, (int, np.integer)) and self.m_max >= 1):
            raise ValidationError(f"{self.name}: m_max must be a positive integer, got {self.m_max!r}")
        if not (isinstance(self.finger_radius, (int, float)) and 0 <= self.finger_radius < 1):
            raise ValidationError(f"{self.name}: finger_radius must be in [0, 1) m, got {self.finger_radius!r}")
        if self.index not in INDEX_KINDS:
            raise ValidationError(f"{self.name}: index '{self.index}' not one of {INDEX_KINDS}")
        self.de_settings.check()
        if self.bandwidths not in BANDWIDTH_MODES:
            raise ValidationError(f"{self.name}: bandwidths '{self.bandwidths}' not one of {BANDWIDTH_MODES}")
        if self.bandwidth_scales is not None:
            _check_scales(self.name, self.bandwidth_scales)
        self.selection_settings.check()
        if not isinstance(self.contact_constraint, (bool, np.bool_)):
            raise ValidationError(
                f"{self.name}: contact_constraint must be true or false, got {self.contact_constraint!r}")
        if not (isinstance(self.contact_tolerance, (int, float)) and 1e-6 <= self.contact_tolerance <= 0.1):
            raise ValidationError(
                f"{self.name}: contact_tolerance must be in [1e-6, 0.1] m, got {self.contact_tolerance!r}")

        if self.engine not in ENGINES:
            raise ValidationError(f"{self.name}: engine '{self.engine}' not one of {ENGINES}")
        if not (isinstance(self.neighbour_eps, (int, float)) and not isinstance(self.neighbour_eps, bool)
                and 0.0 <= self.neighbour_eps <= MAX_NEIGHBOUR_EPS):
            raise ValidationError(
                f"{self.name}: neighbour_eps must be in [0, {MAX_NEIGHBOUR_EPS:g}], got {self.neighbour_eps!r}")
        if not (isinstance(self.support_gap, (int, float)) and 0.0 < self.support_gap <= 0.1):
            raise ValidationError(f"{self.name}: support_gap must be in (0, 0.1] m, got {self.support_gap!r}")
        if isinstance(self.finger_slack, bool) or not (
                isinstance(self.finger_slack, (int, float)) and 0.0 <= self.finger_slack <= MAX_FINGER_SLACK):
            raise ValidationError(
                f"{self.name}: finger_slack must be in [0, {MAX_FINGER_SLACK:g}] m, got {self.finger_slack!r}")
        if self.fall_rate_deg is not None and not (
                isinstance(self.fall_rate_deg, (int, float)) and 0.0 <= self.fall_rate_deg <= 90.0):
            raise ValidationError(
                f"{self.name}: fall_rate_deg must be in [0, 90] or null (learned), got {self.fall_rate_deg!r}")

    @property
    def selection_settings(self) -> SelectionSettings:
        return SelectionSettings(holdout=self.selection_holdout, max_steps=self.selection_steps,
                                 budget_s=self.selection_budget, max_evaluations=self.selection_evaluations)

    @property
    def de_settings(self) -> DESettings:
        return DESettings(self.population, self.generations, self.crossover, self.weight, self.tol, self.patience)

    def _density(self, n_x: int) -> FactorDensity:
        return FactorDensity(param=self.param, n_x=n_x, H=self.H, m_max=self.m_max, index=self.index,
                             min_bandwidth=self.min_bandwidth, max_distance=self.max_distance)

    def _factor_names(self, n_env: int) -> list[str]:
        names: list[str] = []
        for kind in self.layout:
            names += [f"env{k}" for k in range(n_env)] if kind == "env" else [kind]
        return names

    @staticmethod
    def _n_x(factor: str, n_env: int) -> int:
        return {"global": 3, "agent": 2, "GA": 5, "GAE": 5 + n_env}.get(factor, 1)

    # ------------------------------------------------------------ learning
    def _fit(self, episodes: list[Episode]) -> None:
        """Fit the factors; with ``bandwidths="learned"`` choose their bandwidth multipliers first
        on a held-out share of the pushes (:mod:`pushpredict_core.bandwidths`), then refit on all."""
        self.selection_: dict[str, Any] | None = None
        self._learn_fall_rate(episodes)
        if self.bandwidths == "learned" and self.bandwidth_scales is None and len(episodes) >= 2:
            fit, hold = split_holdout(episodes, self.selection_holdout, np.random.default_rng([0, len(episodes)]))
            self._fit_factors(fit)
            shape = self.shape_
            same = [e for e in hold if e.shape.to_json() == shape.to_json()] or hold
            res = select_bandwidths(self.for_shape(same[0].object_id, same[0].shape), same, self.selection_settings)
            self.selection_ = res.to_dict()
            self._fit_factors(episodes)
            self._apply_scales(res.scales)
            return
        self._fit_factors(episodes)
        if self.bandwidth_scales is not None:
            self._apply_scales(self.bandwidth_scales)

    def _apply_scales(self, scales: dict[str, dict[str, float]]) -> None:
        n_env = self.env_frames_.p.shape[0]
        for name, f in zip(self.factor_names_, self.factors_, strict=True):
            x, y = scales_to_arrays(block_names(name, n_env), scales.get(name, {}))
            f.with_block_scales(x, y)

    def learned_scales(self) -> dict[str, dict[str, float]]:
        """The bandwidth multipliers in use, per factor and block (1 = rule of thumb)."""
        self._require_fit()
        n_env = self.env_frames_.p.shape[0]
        out: dict[str, dict[str, float]] = {}
        for name, f in zip(self.factor_names_, self.factors_, strict=True):
            xs, ys = f.block_scales()
            d = {f"{b}.{c}": float(xs[2 * j + i]) for j, b in enumerate(block_names(name, n_env))
                 for i, c in enumerate(("p", "r"))}
            d.update({"output.p": float(ys[0]), "output.r": float(ys[1])})
            out[name] = d
        return out

    def _fit_factors(self, episodes: list[Episode]) -> None:
        self.env_frames_ = env_frames_for(self.shape_, self.env_frames)
        n_env = self.env_frames_.p.shape[0]
        self.factor_names_ = self._factor_names(n_env)
        # Episodes of several objects (experiment S2): each shape's steps get its own
        # contacts and environment frames; the factors pool all of them.
        xs: list[list[FloatArray]] = [[] for _ in self.factor_names_]
        ys: list[list[FloatArray]] = [[] for _ in self.factor_names_]
        n = 0
        for _shape, frames, inputs, motion in samples_by_shape(episodes, self.env_frames, self.finger_radius):
            if frames.p.shape[0] != n_env:
                raise ValidationError(f"{self.name}: these objects have different numbers of environment frames")
            n += len(inputs)
            for i, f in enumerate(self.factor_names_):
                xs[i].append(factor_inputs(inputs, f, self.param))
                ys[i].append(to_vectors(self._to_factor(motion, factor_frame(inputs, f, frames)), self.param))
        self.factors_ = [
            self._density(self._n_x(f, n_env)).fit(np.concatenate(xs[i]), np.concatenate(ys[i]))
            for i, f in enumerate(self.factor_names_)
        ]
        self.n_samples_ = n

    def _rebind_shape(self) -> None:
        if self.env_frames is None:
            self.env_frames_ = env_frames_for(self.shape_, None)

    @staticmethod
    def _to_factor(motion: Pose, frame: Pose | None) -> Pose:
        return motion if frame is None else conjugate(motion, frame)

    def _get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        arrays: dict[str, FloatArray] = {"env_frames": self.env_frames_.p}
        metas = []
        for i, f in enumerate(self.factors_):
            a, m = f.get_state()
            arrays.update({f"factor{i}.{k}": v for k, v in a.items()})
            metas.append(m)
        return arrays, {"factors": self.factor_names_, "densities": metas, "n_samples": self.n_samples_,
                        "selection": getattr(self, "selection_", None),
                        "fall_rate_deg": self._fall_rate(), "fall_samples": getattr(self, "fall_samples_", 0)}

    @classmethod
    def from_state(cls, arrays: dict[str, FloatArray], meta: dict[str, Any]) -> Any:
        """:meth:`Predictor.from_state`; files written before ``finger_slack`` existed resolved every
        penetration of the finger, and load so (slack 0), predicting as before."""
        settings = meta.get("settings")
        if isinstance(settings, dict) and "finger_slack" not in settings:
            meta = {**meta, "settings": {**settings, "finger_slack": 0.0}}
        return super().from_state(arrays, meta)

    def _set_state(self, arrays: dict[str, FloatArray], extra: dict[str, Any]) -> None:
        self.env_frames_ = env_frames_for(self.shape_, arrays["env_frames"])
        self.factor_names_ = list(extra["factors"])
        self.n_samples_ = int(extra["n_samples"])
        self.selection_ = extra.get("selection")
        rate = extra.get("fall_rate_deg", DEFAULT_FALL_RATE_DEG)
        if not (isinstance(rate, (int, float)) and 0.0 <= rate <= 90.0):
            raise ValidationError(f"{self.name}: fall_rate_deg in the model file must be in [0, 90], got {rate!r}")
        self.fall_rate_ = float(rate)
        self.fall_samples_ = int(extra.get("fall_samples", 0))
        self.factors_ = []
        for i, meta in enumerate(extra["densities"]):
            a = {k: arrays[f"factor{i}.{k}"] for k in ("X", "Y", "hx", "hy", "sx", "sy") if f"factor{i}.{k}" in arrays}
            self.factors_.append(FactorDensity.from_state(a, dict(meta)))

    # ------------------------------------------------------------ prediction
    def rollout_scope(self) -> AbstractContextManager[object]:
        """With ``engine="fast"`` and an exact search: the neighbour searches of a rollout's steps
        share a :class:`~pushpredict_core.kde.NeighbourMemory` (the same predictions, fewer tree queries)."""
        if self.engine == "fast" and float(self.neighbour_eps) == 0.0:
            return remembered_neighbours()
        return nullcontext()

    def _query(self, inputs: StepInputs) -> list[tuple[FactorDensity, Pose | None, Any, Any]]:
        out = []
        for name, f in zip(self.factor_names_, self.factors_, strict=True):
            x = factor_inputs(inputs, name, self.param)
            idx, logw = f.neighbours(x, fast=self.engine == "fast", eps=float(self.neighbour_eps),
                                     memory=current_memory())
            out.append((f, factor_frame(inputs, name, self.env_frames_), idx, logw))
        return out

    def _log_product(
        self, cand: FloatArray, rows: NDArray[np.int64], q: list[Any], active: NDArray[np.bool_]
    ) -> FloatArray:
        """Log product density of object motions ``cand`` ``(k, n, D)`` of queries ``rows`` -> ``(k, n)``."""
        m = from_vectors(cand, self.param)
        total = np.zeros(cand.shape[:2])
        full = rows.shape[0] == active.shape[0]
        for i, (f, frame, _idx, prep) in enumerate(q):
            if frame is None:
                y = cand
            else:
                g = Pose(frame.p[rows, None, :], frame.q[rows, None, :])
                y = to_vectors(conjugate(m, g), self.param)
            sub = prep if full else {k: v[rows] for k, v in prep.items()}
            lp = f.log_kernel_sum_prepared(sub, y)
            total += np.where(active[rows, i, None], lp, 0.0)
        return total

    def _proposals(self, q: list[Any], active: NDArray[np.bool_], n: int, rng: np.random.Generator) -> FloatArray:
        """``n`` object-motion candidates ``(K, n, D)`` drawn from the active factors."""
        k = active.shape[0]
        draws = []
        fast = self.engine == "fast" and self.param != "euler"
        if fast:
            from pushpredict_core import compiled as cc
        for f, frame, idx, logw in q:
            if fast:
                # FactorDensity.sample's random numbers, drawn the same way, and its maths compiled
                u = rng.random((idx.shape[0], n))
                z = rng.standard_normal((idx.shape[0], n, f.Y_.shape[1]))
                gv = np.zeros((k, 7)) if frame is None else np.concatenate([frame.p, frame.q], axis=1)
                draws.append(cc.sample_motions(idx, logw, u, z, f.Y_, f.y_space_.bandwidth, gv, frame is not None))
                continue
            y = f.sample(idx, logw, n, rng)
            if frame is None:
                draws.append(y)
            else:
                g = Pose(frame.p[:, None, :], frame.q[:, None, :])
                draws.append(to_vectors(unconjugate(from_vectors(y, self.param), g), self.param))
        stack = np.stack(draws, axis=0)  # (F, K, n, D)
        # choose an active factor per draw
        probs = active / np.maximum(active.sum(axis=1, keepdims=True), 1)
        cdf = np.cumsum(probs, axis=1)
        u = rng.random((k, n))
        pick = np.minimum((cdf[:, None, :] <= u[..., None]).sum(-1), len(q) - 1)  # (K, n)
        return stack[pick, np.arange(k)[:, None], np.arange(n)[None, :]]

    def _prepare(self, finger: Pose, finger_next: Pose, obj: Pose) -> tuple[list[Any], NDArray[np.bool_], FloatArray]:
        self._require_fit()
        env = any(n.startswith("env") or n == "GAE" for n in self.factor_names_)
        inputs = step_inputs(finger, finger_next, obj, self.shape_, self.env_frames_, self.finger_radius,
                             with_env=env)
        q = self._query(inputs)
        active = np.stack([np.any(np.isfinite(lw), axis=1) for _, _, _, lw in q], axis=1)
        best = np.max(q[0][3], axis=1)
        conf = np.where(np.isfinite(best), np.exp(best / q[0][0].X_.shape[1]), 0.0)
        return q, active, conf

    def _identity(self, shape: tuple[int, ...]) -> FloatArray:
        v = np.zeros((*shape, block_size(self.param)))
        if self.param != "euler":
            v[..., 6] = 1.0
        return v

    def predict_motion(
        self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator
    ) -> tuple[Pose, FloatArray]:
        """Most probable object body motions ``T^{B_t,B_t+1}`` ``(K, .)`` (eq. 27) and confidences."""
        q, active, conf = self._prepare(finger, finger_next, obj)
        k = active.shape[0]
        best = self._identity((k,))
        ok = active[:, 0]
        if np.any(ok):
            sub = [(f, None if g is None else Pose(g.p[ok], g.q[ok]), idx[ok], lw[ok]) for f, g, idx, lw in q]
            act = active[ok]
            init = self._proposals(sub, act, self.population, rng)
            init[:, 0] = self._identity((int(ok.sum()),))
            prepared = [(f, g, idx, f.prepare(idx, lw)) for f, g, idx, lw in sub]
            o_ok, f_ok = Pose(obj.p[ok], obj.q[ok]), finger_next.p[ok]

            def objective(c: FloatArray, r: NDArray[np.int64]) -> FloatArray:
                val = self._log_product(c, r, prepared, act)
                if self.contact_constraint:
                    val = val + self._contact_log(c, Pose(o_ok.p[r], o_ok.q[r]), f_ok[r])
                return val

            if self._compiled_ok():
                best[ok] = self._maximise_compiled(init, prepared, act, o_ok, f_ok, rng)
            else:
                res = maximise(objective, init, self.de_settings, rng,
                               project=lambda c: normalise_quats(c, self.param))
                best[ok] = res.x
        return from_vectors(best, self.param), conf

    def _compiled_ok(self) -> bool:
        return self.engine in ("compiled", "fast") and self.param != "euler" and _shape_parts(self.shape_) is not None

    def _maximise_compiled(
        self, init: FloatArray, prepared: list[Any], act: NDArray[np.bool_], obj: Pose, finger_next: FloatArray,
        rng: np.random.Generator,
    ) -> FloatArray:
        """:func:`~pushpredict_core.de.maximise` of the objective of :meth:`predict_motion`, each generation
        one compiled call (:mod:`pushpredict_core.compiled`); the same random numbers in the same order."""
        from pushpredict_core import compiled as cc

        parts = _shape_parts(self.shape_)
        assert parts is not None
        kinds, rots, centres, dims = parts
        k = init.shape[0]
        vpos = np.stack([p["yt_pos"] for _f, _g, _i, p in prepared])
        vquat = np.stack([p["yt_quat"] for _f, _g, _i, p in prepared])
        const = np.stack([p["c"] for _f, _g, _i, p in prepared])
        yscale = np.stack([f.y_space_.scale for f, _g, _i, _p in prepared])
        frames = np.zeros((len(prepared), k, 7))
        has_frame = np.zeros(len(prepared), dtype=np.bool_)
        for i, (_f, g, _i, _p) in enumerate(prepared):
            if g is not None:
                frames[i] = np.concatenate([g.p, g.q], axis=1)
                has_frame[i] = True
        objv = np.ascontiguousarray(np.concatenate([obj.p, obj.q], axis=1))
        fin = np.ascontiguousarray(finger_next, dtype=np.float64)
        outline = self._outline()
        act_c = np.ascontiguousarray(act)
        fast_exp = self.engine == "fast"

        def objective(c: FloatArray, rows: NDArray[np.int64]) -> FloatArray:
            return cc.evaluate(c, rows, vpos, vquat, const, yscale, frames, has_frame, act_c,
                               bool(self.contact_constraint), objv, fin, outline, kinds, rots, centres, dims,
                               float(self.finger_radius), float(self.contact_tolerance), fast_exp)

        st = self.de_settings
        pop = np.array(init, dtype=np.float64)
        if fast_exp:  # engine "fast": the generation loop compiled too, the same random numbers
            return cc.de_run(pop, rng, int(st.generations), float(st.crossover), float(st.weight), float(st.tol),
                             int(st.patience), vpos, vquat, const, yscale, frames, has_frame, act_c,
                             bool(self.contact_constraint), objv, fin, outline, kinds, rots, centres, dims,
                             float(self.finger_radius), float(self.contact_tolerance), True)
        cc.normalise(pop)
        _k, p, dim = pop.shape
        val = objective(pop, np.arange(k))
        best = np.max(val, axis=1)
        stall = np.zeros(k, dtype=np.int64)
        live = np.arange(k)
        for _gen in range(st.generations):
            n = live.shape[0]
            r1 = rng.integers(1, p, size=(n, p))
            r2 = rng.integers(1, p - 1, size=(n, p))
            r3 = rng.integers(1, p - 2, size=(n, p))
            cross = rng.random((n, p, dim))
            forced = rng.integers(0, dim, size=(n, p))
            trial = cc.trials(pop, live, r1, r2, r3, cross, forced, float(st.crossover), float(st.weight))
            tval = objective(trial, live)
            live = cc.select(pop, val, best, stall, live, trial, tval, float(st.tol), int(st.patience))
            if live.size == 0:
                break
        arg = np.argmax(val, axis=1)
        return pop[np.arange(k), arg]

    def _geometry(self) -> tuple[FloatArray, FloatArray]:
        """Outline points ``(P, 3)`` and centre of mass ``(3,)`` of the current shape (cached)."""
        key = self.shape_.to_json()
        cache = getattr(self, "_geometry_cache", None)
        if cache is None or cache[0] != key:
            cache = (key, outline_points(self.shape_), centre_of_mass(self.shape_))
            self._geometry_cache = cache
        return cache[1], cache[2]

    def _fall_rate(self) -> float:
        """Degrees per step an unsupported object falls: the setting, else learned in :meth:`_fit`."""
        if self.fall_rate_deg is not None:
            return float(self.fall_rate_deg)
        return float(getattr(self, "fall_rate_", DEFAULT_FALL_RATE_DEG))

    def _learn_fall_rate(self, episodes: list[Episode]) -> None:
        """The median rotation per step of training states that rest on an edge or corner with the
        finger more than ``support_gap`` away (:func:`~pushpredict_core.contact.settle_unsupported`'s
        test); :data:`DEFAULT_FALL_RATE_DEG` where fewer than ``MIN_FALL_SAMPLES`` such steps exist."""
        self.fall_rate_ = DEFAULT_FALL_RATE_DEG
        self.fall_samples_ = 0
        if not self.contact_constraint:
            return
        rates: list[FloatArray] = []
        for shape, _frames, inputs, motion in samples_by_shape(episodes, self.env_frames, self.finger_radius):
            obj = inverse(inputs.table_in_object)
            free = inputs.gap > self.support_gap
            _p, unstable = settle_unsupported(shape, outline_points(shape), centre_of_mass(shape),
                                              Pose(obj.p, obj.q), free, np.radians(1.0))
            rot = 2.0 * np.degrees(np.arccos(np.clip(np.abs(motion.q[unstable, 3]), 0.0, 1.0)))
            rates.append(rot)
        r = np.concatenate(rates) if rates else np.zeros(0)
        self.fall_samples_ = int(r.size)
        if r.size >= MIN_FALL_SAMPLES:
            self.fall_rate_ = float(np.clip(np.median(r), 0.0, 90.0))

    def _outline(self) -> FloatArray:
        return self._geometry()[0]

    def _contact_log(self, cand: FloatArray, obj: Pose, finger_next: FloatArray) -> FloatArray:
        """Contact term of candidates ``(K, n, D)``: ``-(d_finger + d_table)^2 / (2 tol^2)`` ``(K, n)``."""
        fd, td = candidate_depths(self.shape_, self._outline(), obj, finger_next,
                                  from_vectors(cand, self.param), self.finger_radius)
        return -0.5 * ((fd + td) / self.contact_tolerance) ** 2

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator) -> tuple[Pose, FloatArray]:
        """Next object poses (eq. 27's mode); with ``contact_constraint`` the finger's penetration
        beyond ``finger_slack`` left by the optimiser is resolved by
        :func:`~pushpredict_core.contact.resolve_finger`."""
        motion, conf = self.predict_motion(finger, finger_next, obj, rng)
        return self._settle(compose(obj, motion), finger_next), conf

    def _settle(self, nxt: Pose, finger_next: Pose) -> Pose:
        """With ``contact_constraint``: resolve the finger's penetration beyond ``finger_slack``, and let
        unsupported objects fall (resolving again after a fall)."""
        if self.contact_constraint:
            slack = float(self.finger_slack)
            resolve = slack < MAX_FINGER_SLACK
            if resolve:
                nxt, _depth = resolve_finger(self.shape_, nxt, finger_next.p, self.finger_radius, slack)
            rate = self._fall_rate()
            if rate > 0:
                outline, com = self._geometry()
                gap = -penetration_gap(self.shape_, nxt, finger_next.p, self.finger_radius)
                nxt, settled = settle_unsupported(self.shape_, outline, com, nxt, gap > self.support_gap,
                                                  np.radians(rate))
                if resolve and np.any(settled):  # a fall must not end inside the finger either
                    nxt, _depth = resolve_finger(self.shape_, nxt, finger_next.p, self.finger_radius, slack)
        return nxt

    def sample_step(
        self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator
    ) -> tuple[Pose, FloatArray]:
        """One sampled next pose per query (:meth:`sample` with ``n = 1``), contact-resolved as
        :meth:`step` resolves its mode: a step of a sampled rollout
        (:func:`pushpredict_core.rollout.sampled_rollouts`)."""
        nxt, conf = self.sample(finger, finger_next, obj, 1, rng)
        return self._settle(Pose(nxt.p[:, 0], nxt.q[:, 0]), finger_next), conf

    def sample(
        self, finger: Pose, finger_next: Pose, obj: Pose, n: int, rng: np.random.Generator
    ) -> tuple[Pose, FloatArray]:
        """``n`` plausible next object poses per query, ``(K, n, .)``, for multi-hypothesis rollouts.

        Sampling-importance-resampling: ``8 n`` proposals from the factor
        mixture (as for the optimiser's population) are resampled with weights
        ``prod_i p_i / mean_i p_i`` (factors normalised over their selected
        samples, Gaussian normalisers included).  Queries without relevant
        data get ``n`` copies of the current pose.  Also returns the confidences ``(K,)``.
        """
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ValidationError(f"sample: n must be a positive integer, got {n!r}")
        q, active, conf = self._prepare(finger, finger_next, obj)
        k = active.shape[0]
        out = self._identity((k, n))
        ok = active[:, 0]
        if np.any(ok):
            sub = [(f, None if g is None else Pose(g.p[ok], g.q[ok]), idx[ok], lw[ok]) for f, g, idx, lw in q]
            act = active[ok]
            prop = self._proposals(sub, act, 8 * n, rng)
            logp = self._normalised_logs(prop, sub)  # (F, K', N)
            lp = np.where(act.T[:, :, None], logp, 0.0).sum(axis=0)
            mix = np.where(act.T[:, :, None], logp, -np.inf)
            mx = np.max(mix, axis=0)
            lq = mx + np.log(np.sum(np.exp(mix - mx), axis=0)) - np.log(act.sum(axis=1))[:, None]
            lw = lp - lq
            if self.contact_constraint:
                lw = lw + self._contact_log(prop, Pose(obj.p[ok], obj.q[ok]), finger_next.p[ok])
            lw = np.where(np.isfinite(lw), lw, -np.inf)
            w = np.exp(lw - np.max(lw, axis=1, keepdims=True))
            w = np.where(np.isfinite(w), w, 0.0)
            cdf = np.cumsum(w, axis=1) / w.sum(axis=1, keepdims=True)
            u = rng.random((prop.shape[0], n))
            pick = np.minimum((cdf[:, None, :] <= u[..., None]).sum(-1), prop.shape[1] - 1)
            out[ok] = np.take_along_axis(prop, pick[..., None], axis=1)
        motion = from_vectors(out, self.param)
        base = Pose(obj.p[:, None, :], obj.q[:, None, :])
        return compose(base, motion), conf

    def _normalised_logs(self, cand: FloatArray, q: list[Any]) -> FloatArray:
        m = from_vectors(cand, self.param)
        outs = []
        for f, frame, idx, logw in q:
            if frame is None:
                y = cand
            else:
                g = Pose(frame.p[:, None, :], frame.q[:, None, :])
                y = to_vectors(conjugate(m, g), self.param)
            lw = logw - np.max(np.where(np.isfinite(logw), logw, -np.inf), axis=1, keepdims=True)
            with np.errstate(invalid="ignore"):
                lnorm = np.log(np.sum(np.exp(np.where(np.isfinite(lw), lw, -np.inf)), axis=1, keepdims=True))
            lk = f.log_kernel_sum(idx, lw - lnorm, y)
            bw = f.y_space_.bandwidth
            lk = lk - np.sum(np.log(bw)) - 0.5 * bw.size * np.log(2 * np.pi)
            outs.append(lk)
        return np.stack(outs, axis=0)


def _shape_parts(shape: Shape) -> tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray] | None:
    """The shape's parts as :func:`pushpredict_core.compiled.evaluate` takes them (kinds, rotations,
    centres, dimensions), or ``None`` where the shape's closest points are not those of its parts."""
    if type(shape).closest_points is not Shape.closest_points:
        return None
    kinds, rots, centres, dims = [], [], [], []
    for part in shape._parts:
        r, c = part._frame
        if isinstance(part, BoxPart):
            kinds.append(0)
            dims.append([float(v) for v in part.half])
        elif isinstance(part, CylinderPart):
            kinds.append(1)
            dims.append([float(part.radius), float(part.half_length), 0.0])
        else:
            return None
        rots.append(np.asarray(r, dtype=np.float64))
        centres.append(np.asarray(c, dtype=np.float64))
    if not kinds:
        return None
    return (np.asarray(kinds, dtype=np.int64), np.ascontiguousarray(rots), np.ascontiguousarray(centres),
            np.ascontiguousarray(dims))


@register
class KDEFG(_KernelPredictor):
    """KDEF with the global factor only."""

    name = "KDEF-G"
    layout = ("global",)


@register
class KDEFGA(_KernelPredictor):
    """KDEF with the global and agent factors."""

    name = "KDEF-GA"
    layout = ("global", "agent")


@register
class KDEFGAE(_KernelPredictor):
    """KDEF with the global, agent and environment factors."""

    name = "KDEF-GAE"
    layout = ("global", "agent", "env")


@register
class KDEGA(_KernelPredictor):
    """One kernel density with the global and agent inputs concatenated."""

    name = "KDE-GA"
    layout = ("GA",)


@register
class KDEGAE(_KernelPredictor):
    """One kernel density with global, agent and environment inputs concatenated (eq. 8)."""

    name = "KDE-GAE"
    layout = ("GAE",)


KERNEL_PREDICTORS: Sequence[str] = ("KDEF-G", "KDEF-GA", "KDEF-GAE", "KDE-GA", "KDE-GAE")
