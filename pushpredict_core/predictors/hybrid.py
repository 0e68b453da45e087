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

``gain`` (an addition of this project, docs/learners.md): the learned residual ``r`` is applied
scaled, ``r^g`` (position times ``g``, rotation slerped from the identity towards ``r``); ``g = 1``
(the default) is the behaviour above, ``g = 0`` the engine alone (no residual is computed and the
engine's object is never moved: exactly the ``physics`` prediction, confidence 0).  ``gain="auto"``
chooses ``g`` from :data:`AUTO_GAINS` at training time by the open-loop rollout error
(``E_av^norm``, :mod:`pushpredict_core.metrics`, against the recorded poses) on pushes held out
from the training set: the pushes are split into ``gain_folds`` seeded folds, the residual model is
refitted on the other folds (bandwidth multipliers and the engine kept from the full fit), and at
most ``gain_pushes`` held-out pushes are rolled out per grid value; ``gain_rule="one-se"`` (default)
takes the smallest gain (then tolerance) whose paired difference from the lowest mean is within one
standard error, ``"min"`` the lowest mean (ties go to the smaller gain);
``resync_tol="auto"`` chooses the tolerance from :data:`AUTO_RESYNC_TOLS` on the same rollouts
(jointly with the gain when both are ``auto``).  The chosen values and the scores are kept in the
model file (``state.correction``); files without it predict with gain 1 and their ``resync_tol``.

``state_smoothing`` (an addition of this project; 0, the default, is off): the recorded object
poses the residual is learned from (the teacher-forced states ``B_t`` and the targets ``B_t+1``)
are first smoothed over each whole recorded push by a Savitzky-Golay filter of that many steps
(odd, quadratic; positions, and quaternion components made sign-continuous then re-normalised),
to keep the tracker's noise out of the residuals.  The engine is tuned, and the held-out pushes
of ``gain="auto"`` are scored, on the recorded poses as they are.
"""

from __future__ import annotations

import copy
import inspect
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import replace
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.signal import savgol_filter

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
from pushpredict_core.metrics import push_errors, step_errors
from pushpredict_core.predictors.kdef import _KernelPredictor
from pushpredict_core.transforms import canonical_quat

FloatArray = NDArray[np.float64]

#: the hybrid factor's input transforms, for the per-block bandwidth multipliers
_bandwidths.FACTOR_BLOCKS.setdefault(
    "hybrid", (*_bandwidths.FACTOR_BLOCKS["global"], *_bandwidths.FACTOR_BLOCKS["agent"], "proposal"))
ESTIMATORS = ("mean", "mode")
MAX_PRIOR_WEIGHT = 1e6
#: largest ``resync_tol`` (m): beyond a few centimetres the engine would push a different object
MAX_RESYNC_TOL = 0.05
#: the gains ``gain="auto"`` chooses from (0: the engine alone, 1: the full learned residual)
AUTO_GAINS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: the tolerances (m) ``resync_tol="auto"`` chooses from
AUTO_RESYNC_TOLS = (0.0, 0.005)
MAX_GAIN_FOLDS = 20
#: how ``auto`` picks from the held-out scores: ``one-se``, the smallest gain (then tolerance) whose paired
#: difference from the lowest mean is within one standard error (the engine unless the correction
#: clearly helps); ``min``, the lowest mean
GAIN_RULES = ("one-se", "min")
MAX_GAIN_PUSHES = 1000
#: points per object and floor of the held-out scores (as the evaluation's ``push_scores``)
_SCORE_POINTS = 200
#: longest ``state_smoothing`` window (recording steps)
MAX_SMOOTHING = 61


def smooth_states(ep: Episode, window: int) -> Episode:
    """``ep`` with its recorded object poses smoothed over the whole push (``window`` steps, odd >= 3;
    Savitzky-Golay, quadratic, ``interp`` ends; quaternions sign-continuous, then re-normalised); a push
    shorter than the window is smoothed with the longest odd window it has (>= 3), else left as it is."""
    n = ep.object_pos.shape[0]
    w = min(window, n if n % 2 else n - 1)
    if w < 3:
        return ep
    order = min(2, w - 1)
    pos = savgol_filter(ep.object_pos, w, order, axis=0, mode="interp")
    q = np.array(ep.object_quat, dtype=np.float64, copy=True)
    flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=1) < 0, -1.0, 1.0))
    q[1:] *= flip[:, None]
    q = savgol_filter(q, w, order, axis=0, mode="interp")
    q = canonical_quat(q / np.linalg.norm(q, axis=1, keepdims=True))
    return replace(ep, object_pos=pos, object_quat=q)


def scale_motion(motion: Pose, gain: float) -> Pose:
    """A body-frame motion ``(..., .)`` scaled by ``gain`` in [0, 1]: its translation times ``gain``, its
    rotation slerped from the identity (``q^gain``, shortest arc).  ``gain`` 1 returns ``motion`` itself."""
    if gain == 1.0:
        return motion
    q = canonical_quat(motion.q)
    w = np.clip(q[..., 3], -1.0, 1.0)
    half = np.arccos(w)  # half the rotation angle, in [0, pi/2]
    s = np.sin(half)
    small = s < 1e-12
    factor = np.where(small, gain, np.sin(gain * half) / np.where(small, 1.0, s))
    out = np.concatenate([q[..., :3] * factor[..., None], np.cos(gain * half)[..., None]], axis=-1)
    return Pose(gain * motion.p, out / np.linalg.norm(out, axis=-1, keepdims=True))


def choose_correction(errs: FloatArray, rule: str) -> tuple[int, int]:
    """The chosen and the lowest-mean row of held-out errors ``(C, M)`` (rows: the grid values in order of
    preference, the engine alone first; columns: the same ``M`` pushes).  ``rule`` ``min``: the lowest
    mean (the first of equal ones); ``one-se``: the first row whose paired difference from that one has a
    mean within one standard error of zero or below."""
    if rule not in GAIN_RULES:
        raise ValidationError(f"gain_rule '{rule}' not one of {GAIN_RULES}")
    best = int(np.argmin(errs.mean(axis=1)))
    if rule == "min":
        return best, best
    m = errs.shape[1]
    for c in range(errs.shape[0]):
        d = errs[c] - errs[best]
        if d.mean() <= (d.std(ddof=1) / np.sqrt(m) if m > 1 else 0.0):
            return c, best
    return best, best


def _check_fraction_or_auto(name: str, key: str, v: object, hi: float, unit: str = "") -> None:
    if v == "auto" and isinstance(v, str):
        return
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0.0 <= v <= hi):
        raise ValidationError(f"{name}: {key} must be in [0, {hi:g}]{unit} or \"auto\", got {v!r}")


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
        self, *, estimator: str = "mean", prior_weight: float = 2.0, resync_tol: float | str = 0.0,
        gain: float | str = 1.0, gain_folds: int = 3, gain_pushes: int = 10, gain_rule: str = "one-se",
        state_smoothing: int = 0, **kernel: Any
    ) -> None:
        # every penetration of a correction stays resolved (the proposal it corrects is the engine's,
        # contact-consistent; a hybrid with slack is not measured): see kdef.DEFAULT_FINGER_SLACK
        kernel.setdefault("finger_slack", 0.0)
        super().__init__(**kernel)
        self.estimator = estimator
        self.prior_weight = prior_weight
        self.resync_tol = resync_tol
        self.gain = gain
        self.gain_folds = gain_folds
        self.gain_pushes = gain_pushes
        self.gain_rule = gain_rule
        self.state_smoothing = state_smoothing

    @classmethod
    def setting_names(cls) -> list[str]:
        kernel = [p for p in inspect.signature(_KernelPredictor.__init__).parameters if p != "self"]
        return ["estimator", "prior_weight", "resync_tol", "gain", "gain_folds", "gain_pushes", "gain_rule",
                "state_smoothing", *kernel]

    def _check_settings(self) -> None:
        super()._check_settings()
        if self.estimator not in ESTIMATORS:
            raise ValidationError(f"{self.name}: estimator '{self.estimator}' not one of {ESTIMATORS}")
        w = self.prior_weight
        if isinstance(w, bool) or not (isinstance(w, (int, float)) and 0.0 <= w <= MAX_PRIOR_WEIGHT):
            raise ValidationError(f"{self.name}: prior_weight must be in [0, {MAX_PRIOR_WEIGHT:g}], got {w!r}")
        _check_fraction_or_auto(self.name, "resync_tol", self.resync_tol, MAX_RESYNC_TOL, " m")
        _check_fraction_or_auto(self.name, "gain", self.gain, 1.0)
        for key, hi in (("gain_folds", MAX_GAIN_FOLDS), ("gain_pushes", MAX_GAIN_PUSHES)):
            v = getattr(self, key)
            lo = 2 if key == "gain_folds" else 1
            if isinstance(v, bool) or not (isinstance(v, (int, np.integer)) and lo <= v <= hi):
                raise ValidationError(f"{self.name}: {key} must be an integer in [{lo}, {hi}], got {v!r}")
        if self.gain_rule not in GAIN_RULES:
            raise ValidationError(f"{self.name}: gain_rule '{self.gain_rule}' not one of {GAIN_RULES}")
        w = self.state_smoothing
        if isinstance(w, bool) or not (isinstance(w, (int, np.integer)) and (w == 0 or (
                3 <= w <= MAX_SMOOTHING and w % 2 == 1))):
            raise ValidationError(
                f"{self.name}: state_smoothing must be 0 (off) or an odd integer in [3, {MAX_SMOOTHING}], got {w!r}")

    # ------------------------------------------------------------ the correction in use
    def gain_in_use(self) -> float:
        """The residual's gain: the ``gain`` setting, or with ``"auto"`` the one chosen at training
        (1, the full residual, for a model file without one)."""
        if isinstance(self.gain, str):
            return float(getattr(self, "gain_", 1.0))
        return float(self.gain)

    def resync_tol_in_use(self) -> float:
        """The engine's ``resync_tol`` (m): the setting, or with ``"auto"`` the one chosen at training."""
        if isinstance(self.resync_tol, str):
            return float(getattr(self, "resync_tol_", 0.0))
        return float(self.resync_tol)

    def correction_summary(self) -> dict[str, Any]:
        """The gain and ``resync_tol`` in use, and how they were chosen (``selection``: None if set)."""
        return {"gain": self.gain_in_use(), "resync_tol": self.resync_tol_in_use(),
                "selection": getattr(self, "correction_selection_", None)}

    @staticmethod
    def _n_x(factor: str, n_env: int) -> int:
        return {"hybrid": 6}[factor]

    def _engine(self) -> Engine:
        eng = getattr(self, "engine_", None)
        if eng is None:
            raise NotFittedError(f"{self.name}: no engine attached")
        return eng  # type: ignore[no-any-return]

    # ------------------------------------------------------------ learning
    def _fit(self, episodes: list[Episode]) -> None:
        """Fit the residual density (bandwidths as KDEF), then, with ``gain`` or ``resync_tol``
        ``"auto"``, choose them on held-out pushes (module docstring)."""
        self.correction_selection_: dict[str, Any] | None = None
        for attr in ("gain_", "resync_tol_"):  # a refit starts afresh (the bandwidths are chosen at gain 1)
            if hasattr(self, attr):
                delattr(self, attr)
        states = [smooth_states(e, int(self.state_smoothing)) for e in episodes] if self.state_smoothing else episodes
        self._training_states(states)
        super()._fit(states)
        if isinstance(self.gain, str) or isinstance(self.resync_tol, str):
            self._select_correction(episodes, states)

    def _training_states(self, episodes: list[Episode]) -> None:
        """Called with the episodes the residual will be learned from, before it is (default: nothing)."""

    def _select_correction(self, episodes: list[Episode], states: list[Episode]) -> None:
        """``gain_`` / ``resync_tol_`` by the mean held-out ``E_av^norm`` over their grids (the residual
        refitted on ``states``, the other folds; the held-out ``episodes`` scored as recorded)."""
        t0 = time.perf_counter()
        gains = AUTO_GAINS if isinstance(self.gain, str) else (float(self.gain),)
        tols = AUTO_RESYNC_TOLS if isinstance(self.resync_tol, str) else (float(self.resync_tol),)
        n = len(episodes)
        if n < 2:  # nothing to hold out: the full residual (the behaviour without the setting)
            self.gain_, self.resync_tol_ = (1.0 if len(gains) > 1 else gains[0]), tols[0]
            self.correction_selection_ = {"gain": self.gain_, "resync_tol": self.resync_tol_, "pushes": 0,
                                          "reason": "fewer than 2 training pushes: nothing to hold out"}
            return
        rng = np.random.default_rng([19, n])
        perm = rng.permutation(n)
        k = min(int(self.gain_folds), n)
        fold = np.empty(n, dtype=np.int64)
        fold[perm] = np.arange(n) % k
        evaluated = perm[: min(int(self.gain_pushes), n)]
        combos = [(g, r) for g in gains for r in (tols if g > 0 else tols[:1])]
        errs = np.full((len(combos), evaluated.size), np.nan)
        scales = [f.block_scales() for f in self.factors_]
        for j in range(k):
            held = [int(i) for i in evaluated if fold[i] == j]
            if not held:
                continue
            sub = copy.copy(self)
            sub._fit_factors([states[i] for i in range(n) if fold[i] != j])
            for f, (xs, ys) in zip(sub.factors_, scales, strict=True):
                f.with_block_scales(xs, ys)
            for c, (g, r) in enumerate(combos):
                sub.gain, sub.resync_tol = g, r
                for i in held:
                    errs[c, int(np.flatnonzero(evaluated == i)[0])] = sub._held_out_error(episodes[i])
        mean = errs.mean(axis=1)
        m = errs.shape[1]
        se = errs.std(axis=1, ddof=1) / np.sqrt(m) if m > 1 else np.zeros(len(combos))
        chosen, best = choose_correction(errs, self.gain_rule)
        self.gain_, self.resync_tol_ = combos[chosen]
        self.correction_selection_ = {
            "gain": self.gain_, "resync_tol": self.resync_tol_, "rule": self.gain_rule,
            "lowest": {"gain": combos[best][0], "resync_tol": combos[best][1]},
            "pushes": int(evaluated.size), "folds": k,
            "scores": [{"gain": g, "resync_tol": r, "e_av_norm": float(mu), "se": float(e),
                        "per_push": [float(x) for x in row]}
                       for (g, r), mu, e, row in zip(combos, mean, se, errs, strict=True)],
            "seconds": time.perf_counter() - t0,
        }

    def _held_out_error(self, ep: Episode) -> float:
        """``E_av^norm`` of this model's open-loop rollout of ``ep`` against its recorded poses."""
        m = self.for_shape(ep.object_id, ep.shape)
        pos, quat, _c = m.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0], rng=0)
        pts = ep.shape.sample_points(_SCORE_POINTS, rng=np.random.default_rng(0))
        e, r = step_errors(ep.object_pos, ep.object_quat, pos[0], quat[0], pts)
        return push_errors(e, r).e_av_norm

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
        gain = self.gain_in_use()
        if gain == 0.0:  # the engine alone: nothing is computed and nothing changed
            k = proposal.p.shape[0]
            return proposal, np.zeros(k), np.zeros(k, dtype=bool)
        with self._at(obj, proposal):
            if self.estimator == "mode":
                motion, conf = self.predict_motion(finger, finger_next, proposal, rng)
            else:
                motion, conf = self.mean_residual(finger, finger_next, proposal)
        motion = scale_motion(motion, gain)
        changed = np.any(to_vectors(motion, self.param) != self._identity((len(conf),)), axis=-1)
        nxt = compose(proposal, motion)
        if self.contact_constraint and np.any(changed):
            slack = float(self.finger_slack)
            fixed, _depth = resolve_finger(self.shape_, nxt, finger_next.p, self.finger_radius, slack)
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
        gain = self.gain_in_use()
        base = Pose(proposal.p[:, None, :], proposal.q[:, None, :])
        if gain == 0.0:
            if not (isinstance(n, (int, np.integer)) and n >= 1):
                raise ValidationError(f"sample: n must be a positive integer, got {n!r}")
            k = proposal.p.shape[0]
            return Pose(np.repeat(base.p, n, axis=1), np.repeat(base.q, n, axis=1)), np.zeros(k)
        with self._at(obj, proposal):
            out, conf = super().sample(finger, finger_next, proposal, n, rng)
        if gain == 1.0:
            return out, conf
        return compose(base, scale_motion(relative(base, out), gain)), conf

    def _rollout(
        self, fp: FloatArray, fq: FloatArray, op: FloatArray, oq: FloatArray, rng: np.random.Generator
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Open-loop rollouts by the engine, every step corrected (see :class:`Engine`)."""
        return self._engine().rollout(self, fp, fq, op, oq, rng)

    # ------------------------------------------------------------ state
    def _get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        arrays, extra = super()._get_state()
        if hasattr(self, "gain_") or hasattr(self, "resync_tol_"):
            extra["correction"] = {"gain": self.gain_in_use(), "resync_tol": self.resync_tol_in_use(),
                                   "selection": getattr(self, "correction_selection_", None)}
        return arrays, extra

    def _set_state(self, arrays: dict[str, FloatArray], extra: dict[str, Any]) -> None:
        super()._set_state(arrays, extra)
        corr = extra.get("correction")
        if corr is not None:
            if not isinstance(corr, dict):
                raise ValidationError(f"{self.name}: the model file's correction must be a mapping")
            g, r = corr.get("gain"), corr.get("resync_tol")
            if isinstance(g, bool) or not (isinstance(g, (int, float)) and 0.0 <= g <= 1.0):
                raise ValidationError(f"{self.name}: gain in the model file must be in [0, 1], got {g!r}")
            if isinstance(r, bool) or not (isinstance(r, (int, float)) and 0.0 <= r <= MAX_RESYNC_TOL):
                raise ValidationError(
                    f"{self.name}: resync_tol in the model file must be in [0, {MAX_RESYNC_TOL:g}] m, got {r!r}")
            self.gain_, self.resync_tol_ = float(g), float(r)
            self.correction_selection_ = corr.get("selection")
        if list(self.factor_names_) != list(self.layout):
            raise ValidationError(
                f"{self.name}: the model file's factors {self.factor_names_} are not {list(self.layout)}")
        for name, f in zip(self.factor_names_, self.factors_, strict=True):
            if not isinstance(f, FactorDensity) or f.n_x != self._n_x(name, 0):
                raise ValidationError(f"{self.name}: factor '{name}' of the model file has the wrong input width")
