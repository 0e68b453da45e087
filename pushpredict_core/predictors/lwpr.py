"""LWPR forward models LWPR-G, LWPR-GA and LWPR-GAE (paper Section VIII-B, Table I).

Each predictor regresses the object's body-frame motion ``T^{B_t,B_t+1}``
(a 6-D Euler vector ``[x y z a b g]``, metres and radians) on the step inputs
of :mod:`pushpredict_core.features`, with one
:class:`~pushpredict_core.lwpr.LWPR` model (each output dimension has its own
receptive fields):

- ``LWPR-G``: 18 inputs ``T^{A_t,A_t+1}``, ``T^{A_t,B_t}``, ``T^{B_t,O}``;
- ``LWPR-GA``: 24 inputs, plus the agent contact ``T^{A^l_t,B^l_t}``
  (Table I; unlike ``features.factor_inputs(.., "GA", ..)`` of the kernel
  predictors, the agent motion ``T^{A^l_t,A^l_t+1}`` is not an input);
- ``LWPR-GAE``: ``24 + N x 6`` inputs, plus the environment inputs
  ``T^{E^{S_k},B^{S_k}}`` of the ``N`` environment-contact frames.

All transforms are 6-D Euler vectors (``param`` is fixed to ``"euler"``). A
step predicts the motion and applies it, ``B_t+1 = B_t T``. Where no receptive
field is active LWPR predicts zero motion, so the object stays put.

Inputs and outputs are divided by their training standard deviations
(``norm_in``/``norm_out`` of the LWPR model; an input's scale is floored at
``rel_scale`` times the largest spread within its 3-vector and at
``min_scale``), so ``init_D`` is in units of one standard deviation per input:
a new receptive field covers roughly ``1/sqrt(init_D)`` standard deviations in
every input.

The confidence of a step is the largest activation of any receptive field
(the library's ``max_w``) over the six outputs' smallest: 0 far from the
training data, 1 at a receptive field centre.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import (
    DEFAULT_FINGER_RADIUS,
    Pose,
    StepInputs,
    compose,
    concat_inputs,
    env_frames_for,
    factor_inputs,
    from_vectors,
    samples_by_shape,
    step_inputs,
    to_vectors,
)
from pushpredict_core.lwpr import LWPR, LWPRSettings
from pushpredict_core.predictors.base import Predictor, check_training_episodes, register

FloatArray = NDArray[np.float64]

#: The LWPR settings of these predictors: the library's (:class:`LWPRSettings`, their one owner), with
#: wider first receptive fields and pruning (in units of one standard deviation per input).
LWPR_DEFAULTS = LWPRSettings(init_D=0.5, w_gen=0.2, w_prune=0.9)
#: LWPR settings the predictors do not take: the input and output scales come from the data,
#: ``init_S2`` and ``kernel`` stay the library's.
_LWPR_FIXED = frozenset({"init_S2", "kernel", "norm_in", "norm_out"})
#: The LWPR settings a predictor takes, flat among its own (``init_D``, ``w_gen``, ...).
LWPR_SETTING_NAMES = tuple(n for n in LWPRSettings.names() if n not in _LWPR_FIXED)


class LWPRPredictor(Predictor):
    """Shared implementation; subclasses set ``name`` and ``factor``.

    Parameters (keyword-only)
    ----------
    param : "euler"
        Parameterisation of the transforms (the only one LWPR uses).
    init_D, init_alpha, w_gen, w_prune, diag_only, update_D, meta, meta_rate, penalty,
    init_lambda, final_lambda, tau_lambda, add_threshold, max_rfs
        The LWPR model's settings (:class:`~pushpredict_core.lwpr.LWPRSettings`, which owns
        their meaning and checks), defaults :data:`LWPR_DEFAULTS`: ``init_D`` 0.5 (a scalar
        times the identity, or a list of one positive entry per input, in normalised input units),
        ``w_gen`` 0.2, ``w_prune`` 0.9, the others the library's.  Held together in
        :attr:`lwpr`.
    n_epochs : int
        Passes over the training steps.
    shuffle : bool
        Visit the steps in a new random order each pass (from ``seed``).
    seed : int
        Seed of the shuffling.
    min_scale : float
        Floor of the input/output standard deviations used for normalising.
    rel_scale : float in (0, 1]
        An input's scale is at least this times the largest standard deviation
        of its 3-vector (translation or rotation part of the same transform).
    finger_radius : float
        Finger-tip sphere radius (m) for the agent-contact frames.
    env_frames : list of [x, y, z], optional
        Environment-contact frame positions in the object frame (LWPR-GAE).

    Attributes
    ----------
    lwpr : LWPRSettings
        The LWPR settings (without the data's scales, which :meth:`fit` adds).
    """

    params: ClassVar[tuple[str, ...]] = ("euler",)
    family: ClassVar[str] = "lwpr"
    learned: ClassVar[bool] = True
    #: input layout of :func:`pushpredict_core.features.factor_inputs`
    factor: ClassVar[str] = "global"

    def __init__(
        self,
        *,
        param: str = "euler",
        n_epochs: int = 1,
        shuffle: bool = True,
        seed: int = 0,
        min_scale: float = 1e-6,
        rel_scale: float = 0.1,
        finger_radius: float = DEFAULT_FINGER_RADIUS,
        env_frames: list[list[float]] | None = None,
        **lwpr: Any,
    ) -> None:
        unknown = sorted(set(lwpr) - set(LWPR_SETTING_NAMES))
        if unknown:
            raise TypeError(f"{type(self).__name__}: unexpected keyword argument(s) {unknown}")
        self.param = param
        self.lwpr = LWPRSettings.from_dict(lwpr, base=LWPR_DEFAULTS)
        self.n_epochs = n_epochs
        self.shuffle = shuffle
        self.seed = seed
        self.min_scale = min_scale
        self.rel_scale = rel_scale
        self.finger_radius = finger_radius
        self.env_frames = env_frames

    # ------------------------------------------------------------ settings
    @classmethod
    def setting_names(cls) -> list[str]:
        own = super().setting_names()  # the constructor's named settings, param first
        return [own[0], *LWPR_SETTING_NAMES, *own[1:]]

    def _nested_settings(self) -> dict[str, Any]:
        return {k: getattr(self.lwpr, k) for k in LWPR_SETTING_NAMES}

    def _check_settings(self) -> None:
        super()._check_settings()
        if not (isinstance(self.n_epochs, (int, np.integer)) and self.n_epochs >= 1):
            raise ValidationError(f"{self.name}: n_epochs must be a positive integer, got {self.n_epochs!r}")
        if not (isinstance(self.seed, (int, np.integer))):
            raise ValidationError(f"{self.name}: seed must be an integer, got {self.seed!r}")
        if not (isinstance(self.min_scale, (int, float)) and self.min_scale > 0 and np.isfinite(self.min_scale)):
            raise ValidationError(f"{self.name}: min_scale must be > 0, got {self.min_scale!r}")
        if not (isinstance(self.rel_scale, (int, float)) and 0 < self.rel_scale <= 1):
            raise ValidationError(f"{self.name}: rel_scale must lie in (0, 1], got {self.rel_scale!r}")
        if not (isinstance(self.finger_radius, (int, float)) and 0 <= self.finger_radius < 1):
            raise ValidationError(f"{self.name}: finger_radius must be in [0, 1) m, got {self.finger_radius!r}")
        self._check_lwpr(self.lwpr)
        if np.ndim(self.lwpr.init_D) > 1:  # a flat setting: the library's matrix form is not offered
            raise ValidationError(
                f"{self.name}: init_D must be a positive scalar or a list of positive diagonal entries, "
                f"not a matrix, got {self.lwpr.init_D!r}"
            )

    def _check_lwpr(self, settings: LWPRSettings, n_in: int | None = None) -> None:
        """:meth:`LWPRSettings.check`, its message prefixed with the predictor's name."""
        try:
            settings.check(n_in, None if n_in is None else 6)
        except ValidationError as exc:
            raise ValidationError(f"{self.name}: {exc}") from exc

    def _lwpr(self, n_in: int, norm_in: FloatArray, norm_out: FloatArray) -> LWPR:
        """A new LWPR model of ``n_in`` inputs with the given scales, its settings checked."""
        settings = replace(self.lwpr, norm_in=norm_in, norm_out=norm_out)
        D = settings.init_D
        if isinstance(D, (int, np.integer)) and not isinstance(D, bool):
            settings = replace(settings, init_D=float(D))  # a scalar reaches the model files as a float
        self._check_lwpr(settings, n_in)
        return LWPR(settings=settings)

    # ------------------------------------------------------------ learning
    def _inputs(self, inputs: StepInputs) -> FloatArray:
        """Input vectors ``(N, n_in)`` of Table I."""
        parts = [factor_inputs(inputs, "global", "euler")]
        if self.factor in ("GA", "GAE"):
            parts.append(to_vectors(inputs.agent_rel, "euler"))
        if self.factor == "GAE":
            parts += [factor_inputs(inputs, f"env{k}", "euler") for k in range(inputs.env_rel.p.shape[1])]
        return np.concatenate(parts, axis=-1)

    def _samples(self, episodes: list[Episode]) -> tuple[FloatArray, FloatArray]:
        """Training inputs ``(N, n_in)`` and body-frame motions ``(N, 6)`` of every step."""
        groups = samples_by_shape(episodes, self.env_frames, self.finger_radius)
        inputs = concat_inputs([g[2] for g in groups])
        motion = Pose(np.concatenate([g[3].p for g in groups]), np.concatenate([g[3].q for g in groups]))
        return self._inputs(inputs), to_vectors(motion, "euler")

    def _fit(self, episodes: list[Episode]) -> None:
        self.env_frames_ = env_frames_for(self.shape_, self.env_frames)
        X, Y = self._samples(episodes)
        norm_in = self._input_scales(X)
        norm_out = np.maximum(Y.std(axis=0), self.min_scale)
        model = self._lwpr(X.shape[1], norm_in, norm_out)
        self.model_ = model.fit(X, Y, n_epochs=int(self.n_epochs), shuffle=bool(self.shuffle), seed=int(self.seed))
        self.n_samples_ = len(X)

    def partial_fit(self, episodes: Sequence[Episode]) -> LWPRPredictor:
        """Continue learning with more ``episodes`` (LWPR is incremental); returns ``self``.

        Starts with :meth:`fit` if the model is new.  The input and output scales
        stay those of the first training set; the new steps are visited
        ``n_epochs`` times in a shuffled order seeded from ``seed`` and the number
        of steps seen so far.  Used by tree cross-validation
        (:mod:`pushpredict.experiments.incremental`).
        """
        if not hasattr(self, "model_"):
            return self.fit(episodes)
        eps = check_training_episodes(episodes)
        ids = sorted(set(self.object_ids_) | {e.object_id for e in eps})
        self.object_ids_ = ids
        self.object_id_ = "+".join(ids)
        X, Y = self._samples(eps)
        rng = np.random.default_rng([int(self.seed), int(self.n_samples_)])
        for _ in range(int(self.n_epochs)):
            order = rng.permutation(len(X)) if self.shuffle else np.arange(len(X))
            self.model_.partial_fit(X[order], Y[order])
        self.n_samples_ += len(X)
        return self

    def _rebind_shape(self) -> None:
        if self.env_frames is None:
            self.env_frames_ = env_frames_for(self.shape_, None)

    def _input_scales(self, X: FloatArray) -> FloatArray:
        """``norm_in`` ``(n_in,)``: each input's standard deviation, floored at
        ``rel_scale`` times the largest one of its 3-vector (the translation or the
        rotation part of one transform) and at ``min_scale``, so that nearly
        constant inputs (e.g. the finger's height change) are not blown up to unit
        spread and their noise does not dominate the distances."""
        std = X.std(axis=0)
        block = std.reshape(-1, 3).max(axis=1, keepdims=True)
        floor = np.broadcast_to(float(self.rel_scale) * block, (std.size // 3, 3)).reshape(-1)
        return np.maximum(np.maximum(std, floor), float(self.min_scale))

    @property
    def n_rfs_(self) -> NDArray[np.int64]:
        """Receptive fields per output dimension ``(6,)``."""
        self._require_fit()
        return self.model_.n_rfs_

    # ------------------------------------------------------------ state
    def _get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        arrays: dict[str, FloatArray] = {"env_frames": self.env_frames_.p}
        scalars: dict[str, Any] = {}
        for k, v in self.model_.get_state().items():
            if isinstance(v, np.ndarray):
                arrays[f"lwpr.{k}"] = v
            else:
                scalars[k] = v
        return arrays, {"lwpr": scalars, "n_samples": self.n_samples_}

    def _set_state(self, arrays: dict[str, FloatArray], extra: dict[str, Any]) -> None:
        try:
            self.env_frames_ = env_frames_for(self.shape_, arrays["env_frames"])
            state: dict[str, Any] = dict(extra["lwpr"])
            state.update({k[5:]: np.asarray(v) for k, v in arrays.items() if k.startswith("lwpr.")})
            self.n_samples_ = int(extra["n_samples"])
        except KeyError as exc:
            raise ValidationError(f"{self.name}: saved state is missing {exc.args[0]!r}") from exc
        self.model_ = LWPR.from_state(state)

    # ------------------------------------------------------------ prediction
    def predict_motion(self, finger: Pose, finger_next: Pose, obj: Pose) -> tuple[Pose, FloatArray]:
        """Predicted body motions ``T^{B_t,B_t+1}`` ``(K, .)`` and confidences ``(K,)``."""
        self._require_fit()
        inputs = step_inputs(finger, finger_next, obj, self.shape_, self.env_frames_, self.finger_radius)
        X = self._inputs(inputs)
        v = self.model_.predict(X)
        conf = self.model_.max_activation(X).min(axis=1)
        return from_vectors(v, "euler"), conf

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator) -> tuple[Pose, FloatArray]:
        motion, conf = self.predict_motion(finger, finger_next, obj)
        return compose(obj, motion), conf


@register
class LWPRG(LWPRPredictor):
    """LWPR on the global inputs (18-D)."""

    name = "LWPR-G"
    factor = "global"


@register
class LWPRGA(LWPRPredictor):
    """LWPR on the global and agent-contact inputs (24-D)."""

    name = "LWPR-GA"
    factor = "GA"


@register
class LWPRGAE(LWPRPredictor):
    """LWPR on the global, agent and environment-contact inputs (24 + 6 N)."""

    name = "LWPR-GAE"
    factor = "GAE"
