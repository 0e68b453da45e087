"""The learned half of the hybrid predictors: a kernel density of the engine's residual motion.

A hybrid predictor (``HYBRID-KDEF-GA``, :mod:`rig_sim.hybrid`) lets a physics
engine propose the next object pose ``P_t+1`` from the current state and the
planned finger motion, and a learned model correct it.  This module is the
learned model; it never imports an engine.  The engine comes in through the
:class:`Engine` protocol (implemented on PyBullet in :mod:`rig_sim.hybrid`).

The model is a kernel density of the KDE family (:mod:`pushpredict_core.predictors.kdef`:
the same features, kernels, bandwidth selection, contact term and model-file
format), one factor (``hybrid``) whose input concatenates the global inputs
``T^{A_t,A_t+1}``, ``T^{A_t,B_t}``, ``T^{B_t,O}``, the agent-contact inputs
``T^{A^l_t,A^l_t+1}``, ``T^{A^l_t,B^l_t}`` and the **engine's proposal**
``T^{B_t,P_t+1}`` (six transforms), and whose output is the **residual**
body-frame motion ``T^{P_t+1,B_t+1} = P_t+1^-1 B_t+1``: the recorded next pose
seen from the engine's one-step proposal, which the engine made from the
recorded state ``B_t``.

The prediction is ``P_t+1 r``.  ``estimator="mean"`` (default): ``r`` is the
kernel-weighted mean of the neighbours' residuals (Nadaraya-Watson; position
and quaternion components averaged, the quaternion re-normalised), shrunk
towards the identity by ``lambda = S / (S + prior_weight)``, where ``S = sum_j
exp(log w_j / D)`` counts the neighbours as evidence (1 for an exact match,
``exp(-1/2)`` at one bandwidth per dimension, ``D`` input dimensions): the
engine counts as ``prior_weight`` exact matches saying "no correction".
``lambda`` is the confidence.  ``estimator="mode"``: ``r`` is the density's
mode found by KDEF's optimiser (eq. 27 over ``r``; the identity is in its
population), confidence as KDEF's.  Either way, where no training sample lies
within ``max_distance`` bandwidths the residual is exactly the identity: the
engine's proposal is returned unchanged with confidence 0.  With
``contact_constraint`` a finger left inside the corrected pose is resolved
(the engine itself handles falls, so there is no fall-back step; the mode
estimator's objective also gets KDEF's contact term).

``resync_tol`` (m; an addition of this project, measured in docs/learners.md): how far the
prediction may drift from the engine's own object before the engine is put back on it.  0 (the
default): after every corrected step the engine's object is moved to the corrected pose, which
restarts its contacts (PyBullet loses its contact warm start).  Above 0 the engine keeps running
with its own object while the offset between the two, ``|dp| + angle * rho`` (``rho`` the
object's bounding radius), stays within the tolerance; each proposal is then carried over to the
predicted state by that offset, so the corrections still accumulate.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from contextlib import contextmanager
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from pushpredict_core import bandwidths as _bandwidths
from pushpredict_core.contact import resolve_finger
from pushpredict_core.episode import Episode
from pushpredict_core.errors import NotFittedError, ValidationError
from pushpredict_core.features import (
    Pose,
    StepInputs,
    compose,
    env_frames_for,
    factor_frame,
    factor_inputs,
    from_vectors,
    relative,
    step_inputs,
    to_vectors,
)
from pushpredict_core.kde import FactorDensity
from pushpredict_core.predictors.kdef import _KernelPredictor

FloatArray = NDArray[np.float64]

#: the hybrid factor's input transforms, for the per-block bandwidth multipliers
_bandwidths.FACTOR_BLOCKS.setdefault(
    "hybrid", (*_bandwidths.FACTOR_BLOCKS["global"], *_bandwidths.FACTOR_BLOCKS["agent"], "proposal"))
ESTIMATORS = ("mean", "mode")
MAX_PRIOR_WEIGHT = 1e6
#: largest ``resync_tol`` (m): beyond a few centimetres the engine would push a different object
MAX_RESYNC_TOL = 0.05


class Engine(Protocol):
    """What the residual learner needs from a physics engine (all poses in the table frame)."""

    def propose(self, model: ResidualKernel, finger: Pose, finger_next: Pose, obj: Pose) -> Pose:
        """One-step proposals ``P_t+1`` ``(K, .)`` from objects at rest at ``obj`` ``(K, .)``."""
        ...

    def training_proposals(self, model: ResidualKernel, episodes: Sequence[Episode]) -> list[Pose]:
        """Per episode, the proposals ``P_t+1`` ``(T, .)`` made from each recorded state ``B_t``."""
        ...

    def rollout(
        self, model: ResidualKernel, finger_pos: FloatArray, finger_quat: FloatArray,
        object_pos0: FloatArray, object_quat0: FloatArray, rng: np.random.Generator,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Open-loop rollouts ``(K, T+1, .)`` in which ``model.correct`` corrects every engine step."""
        ...


class ResidualKernel(_KernelPredictor):
    """KDEF-GA on the engine's residual (module docstring); subclasses supply the engine.

    A subclass sets ``engine_`` (an :class:`Engine`) before :meth:`fit` calls
    :meth:`_fit_factors` and after :meth:`from_state`.
    """

    layout: ClassVar[tuple[str, ...]] = ("hybrid",)
    family: ClassVar[str] = "hybrid"

    def __init__(
        self, *, estimator: str = "mean", prior_weight: float = 2.0, resync_tol: float = 0.0, **kernel: Any
    ) -> None:
        super().__init__(**kernel)
        self.estimator = estimator
        self.prior_weight = prior_weight
        self.resync_tol = resync_tol

    @classmethod
    def setting_names(cls) -> list[str]:
        kernel = [p for p in inspect.signature(_KernelPredictor.__init__).parameters if p != "self"]
        return ["estimator", "prior_weight", "resync_tol", *kernel]

    def _check_settings(self) -> None:
        super()._check_settings()
        if self.estimator not in ESTIMATORS:
            raise ValidationError(f"{self.name}: estimator '{self.estimator}' not one of {ESTIMATORS}")
        w = self.prior_weight
        if isinstance(w, bool) or not (isinstance(w, (int, float)) and 0.0 <= w <= MAX_PRIOR_WEIGHT):
            raise ValidationError(f"{self.name}: prior_weight must be in [0, {MAX_PRIOR_WEIGHT:g}], got {w!r}")
        r = self.resync_tol
        if isinstance(r, bool) or not (isinstance(r, (int, float)) and 0.0 <= r <= MAX_RESYNC_TOL):
            raise ValidationError(f"{self.name}: resync_tol must be in [0, {MAX_RESYNC_TOL:g}] m, got {r!r}")

    @staticmethod
    def _n_x(factor: str, n_env: int) -> int:
        return {"hybrid": 6}[factor]

    def _engine(self) -> Engine:
        eng = getattr(self, "engine_", None)
        if eng is None:
            raise NotFittedError(f"{self.name}: no engine attached")
        return eng  # type: ignore[no-any-return]

    # ------------------------------------------------------------ learning
    def _fit_factors(self, episodes: list[Episode]) -> None:
        """Factors on the residuals of the engine's proposals from the recorded states."""
        self.env_frames_ = env_frames_for(self.shape_, self.env_frames)
        n_env = self.env_frames_.p.shape[0]
        self.factor_names_ = self._factor_names(n_env)
        props = self._engine().training_proposals(self, episodes)
        xs: list[list[FloatArray]] = [[] for _ in self.factor_names_]
        ys: list[list[FloatArray]] = [[] for _ in self.factor_names_]
        groups: dict[str, list[int]] = {}
        for i, ep in enumerate(episodes):
            groups.setdefault(ep.shape.to_json(), []).append(i)
        n = 0
        for idx in groups.values():
            eps = [episodes[i] for i in idx]
            shape = eps[0].shape
            frames = env_frames_for(shape, self.env_frames)
            def cat(attr: str, sl: slice, eps: list[Episode] = eps) -> FloatArray:
                return np.concatenate([getattr(e, attr)[sl] for e in eps])

            head, tail = slice(None, -1), slice(1, None)
            obj, nxt = Pose(cat("object_pos", head), cat("object_quat", head)), Pose(cat("object_pos", tail),
                                                                                       cat("object_quat", tail))
            finger, finger1 = Pose(cat("finger_pos", head), cat("finger_quat", head)), Pose(cat("finger_pos", tail),
                                                                                              cat("finger_quat", tail))
            prop = Pose(np.concatenate([props[i].p for i in idx]), np.concatenate([props[i].q for i in idx]))
            inputs = step_inputs(finger, finger1, obj, shape, frames, self.finger_radius)
            proposal = relative(obj, prop)
            residual = relative(prop, nxt)
            n += len(inputs)
            for i, f in enumerate(self.factor_names_):
                xs[i].append(self._inputs(inputs, f, proposal))
                ys[i].append(to_vectors(self._to_factor(residual, factor_frame(inputs, f, frames)), self.param))
        self.factors_ = [
            self._density(self._n_x(f, n_env)).fit(np.concatenate(xs[i]), np.concatenate(ys[i]))
            for i, f in enumerate(self.factor_names_)
        ]
        self.n_samples_ = n

    def _inputs(self, inputs: StepInputs, factor: str, proposal: Pose) -> FloatArray:
        if factor != "hybrid":
            raise ValidationError(f"{self.name}: unknown factor '{factor}'")
        return np.concatenate([factor_inputs(inputs, "GA", self.param), to_vectors(proposal, self.param)], axis=-1)

    # ------------------------------------------------------------ prediction
    @contextmanager
    def _at(self, obj: Pose, proposal: Pose) -> Any:
        """The inputs of the coming optimisation: recorded / predicted state ``obj`` and the proposal."""
        self._ctx = (obj, relative(obj, proposal))
        try:
            yield
        finally:
            del self._ctx

    def _prepare(self, finger: Pose, finger_next: Pose, obj: Pose) -> tuple[list[Any], NDArray[np.bool_], FloatArray]:
        # ``obj`` is the proposal (the pose the residual is applied to and the contact term scores);
        # the inputs are those of the current state held by :meth:`_at`.
        self._require_fit()
        state, proposal = self._ctx
        inputs = step_inputs(finger, finger_next, state, self.shape_, self.env_frames_, self.finger_radius)
        q = []
        for name, f in zip(self.factor_names_, self.factors_, strict=True):
            idx, logw = f.neighbours(self._inputs(inputs, name, proposal), eps=float(self.neighbour_eps))
            q.append((f, factor_frame(inputs, name, self.env_frames_), idx, logw))
        active = np.stack([np.any(np.isfinite(lw), axis=1) for _, _, _, lw in q], axis=1)
        best = np.max(q[0][3], axis=1)
        conf = np.where(np.isfinite(best), np.exp(best / q[0][0].X_.shape[1]), 0.0)
        return q, active, conf

    def correct(
        self, finger: Pose, finger_next: Pose, obj: Pose, proposal: Pose, rng: np.random.Generator
    ) -> tuple[Pose, FloatArray, NDArray[np.bool_]]:
        """Corrected next poses ``(K, .)`` of proposals ``P_t+1`` made from states ``obj`` ``(K, .)``.

        Returns the poses, the confidences ``(K,)`` and whether each proposal was changed
        (False where the residual is exactly the identity: no relevant data).
        """
        with self._at(obj, proposal):
            if self.estimator == "mode":
                motion, conf = self.predict_motion(finger, finger_next, proposal, rng)
            else:
                motion, conf = self.mean_residual(finger, finger_next, proposal)
        changed = np.any(to_vectors(motion, self.param) != self._identity((len(conf),)), axis=-1)
        nxt = compose(proposal, motion)
        if self.contact_constraint and np.any(changed):
            fixed, _depth = resolve_finger(self.shape_, nxt, finger_next.p, self.finger_radius)
            nxt = Pose(np.where(changed[:, None], fixed.p, proposal.p), np.where(changed[:, None], fixed.q, proposal.q))
        nxt = Pose(np.where(changed[:, None], nxt.p, proposal.p), np.where(changed[:, None], nxt.q, proposal.q))
        return nxt, conf, changed

    def mean_residual(self, finger: Pose, finger_next: Pose, proposal: Pose) -> tuple[Pose, FloatArray]:
        """The shrunk kernel-weighted mean residual ``(K, .)`` and ``lambda`` ``(K,)`` (module docstring);
        call inside :meth:`_at`."""
        q, active, _conf = self._prepare(finger, finger_next, proposal)
        f, _frame, idx, logw = q[0]
        k = idx.shape[0]
        out = self._identity((k,))
        lam = np.zeros(k)
        ok = active[:, 0]
        if np.any(ok):
            lw = logw[ok]
            top = np.max(lw, axis=1, keepdims=True)
            w = np.where(np.isfinite(lw), np.exp(lw - top), 0.0)
            w /= w.sum(axis=1, keepdims=True)
            y = f.Y_[idx[ok]].copy()  # (K', m, P)
            if self.param != "euler":  # quaternions on one side of the identity before averaging
                y[..., 3:] *= np.where(y[..., 6:7] < 0, -1.0, 1.0)
            mean = np.einsum("km,kmp->kp", w, y)
            evidence = np.sum(np.where(np.isfinite(lw), np.exp(lw / f.X_.shape[1]), 0.0), axis=1)
            lam_ok = evidence / (evidence + self.prior_weight) if self.prior_weight > 0 else np.ones_like(evidence)
            ident = self._identity((int(ok.sum()),))
            out[ok] = ident + lam_ok[:, None] * (mean - ident)
            lam[ok] = lam_ok
        return from_vectors(out, self.param), lam

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator) -> tuple[Pose, FloatArray]:
        """The engine's proposal from objects at rest at ``obj``, corrected (rollouts carry the
        engine's velocities instead; :meth:`rollout`)."""
        self._require_fit()
        proposal = self._engine().propose(self, finger, finger_next, obj)
        nxt, conf, _changed = self.correct(finger, finger_next, obj, proposal, rng)
        return nxt, conf

    def sample(
        self, finger: Pose, finger_next: Pose, obj: Pose, n: int, rng: np.random.Generator
    ) -> tuple[Pose, FloatArray]:
        """``n`` next poses per query ``(K, n, .)``: the engine's proposal times ``n`` residuals drawn by
        KDEF's sampling-importance-resampling (the proposal itself where there is no relevant data)."""
        self._require_fit()
        proposal = self._engine().propose(self, finger, finger_next, obj)
        with self._at(obj, proposal):
            return super().sample(finger, finger_next, proposal, n, rng)

    def _rollout(
        self, fp: FloatArray, fq: FloatArray, op: FloatArray, oq: FloatArray, rng: np.random.Generator
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Open-loop rollouts by the engine, every step corrected (see :class:`Engine`)."""
        return self._engine().rollout(self, fp, fq, op, oq, rng)

    # ------------------------------------------------------------ state
    def _set_state(self, arrays: dict[str, FloatArray], extra: dict[str, Any]) -> None:
        super()._set_state(arrays, extra)
        if list(self.factor_names_) != list(self.layout):
            raise ValidationError(
                f"{self.name}: the model file's factors {self.factor_names_} are not {list(self.layout)}")
        for name, f in zip(self.factor_names_, self.factors_, strict=True):
            if not isinstance(f, FactorDensity) or f.n_x != self._n_x(name, 0):
                raise ValidationError(f"{self.name}: factor '{name}' of the model file has the wrong input width")
