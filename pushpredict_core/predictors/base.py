"""The common predictor interface and the registry of predictors by name.

A predictor is a forward model of one object: given the finger poses ``A_t``,
``A_t+1`` and the object pose ``B_t`` (table frame) it predicts ``B_t+1``.

Interface (what the CLI, the model files and the ROS nodes rely on):

- class attributes ``name`` (registry key, e.g. ``KDEF-GA``) and ``params``
  (accepted ``param`` values, empty if the predictor has none);
- ``__init__`` takes keyword-only settings and only stores them;
  :meth:`Predictor.get_settings` returns them (introspected from the signature;
  settings owned by a nested settings dataclass, such as LWPR's or the physics
  baseline's tuning, are taken through ``**`` and listed flat by
  ``setting_names`` / ``_nested_settings``);
- ``fit(episodes) -> self`` validates the episodes (one object, finite poses)
  and the settings, and learns; it sets ``object_id_`` and ``shape_``;
- ``step(finger, finger_next, obj, rng) -> (next object poses, confidence)``
  for ``K`` independent queries (:class:`~pushpredict_core.features.Pose` batches);
- ``rollout(finger_pos, finger_quat, object_pos0, object_quat0, *, rng)``
  predicts whole pushes open loop: it checks the inputs and calls the hook
  ``_rollout`` (default: iterate ``step``; a predictor with its own internal
  state, e.g. a physics engine, overrides the hook);
- ``get_state() -> (arrays, meta)`` (numpy arrays, JSON-ready dict) and the
  class method ``from_state(arrays, meta)``; the base class stores the
  settings, object id and shape, subclasses add theirs via ``_get_state`` /
  ``_set_state``.

Capabilities are class attributes, not name patterns: ``family`` (what kind of
model: :data:`FAMILIES`), ``learned`` (it learns the motion from the recorded
pushes) and ``samples`` (it draws sampled steps, ``sample_step``, for spreads and
coverage).

Registering: decorate the class with :func:`register`.  One mechanism serves every
process: on the first lookup the built-in modules are imported, then every module
named in the package entry-point group :data:`ENTRY_POINT_GROUP` (``pyproject.toml``:
LWPR-G/GA/GAE, ``physics`` and ``HYBRID-*``, which live in ``rig_sim`` because the
core must not import pybullet; a third-party package adds its predictors the same
way).  A module whose dependencies are not installed is skipped, and looking up
one of its names then says so.  :func:`add_plugin_module` adds a module at run time.
"""

from __future__ import annotations

import copy
import importlib
import importlib.metadata
import inspect
from abc import ABC, abstractmethod
from collections.abc import Sequence
from contextlib import AbstractContextManager, nullcontext
from typing import Any, ClassVar, Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.episode import Episode, check_episode
from pushpredict_core.errors import NotFittedError, ValidationError
from pushpredict_core.features import Pose
from pushpredict_core.shapes import Shape, shape_from_dict
from pushpredict_core.transforms import canonical_quat

FloatArray = NDArray[np.float64]

_REGISTRY: dict[str, type[Predictor]] = {}
_BUILTIN_MODULES = ("pushpredict_core.predictors.kdef", "pushpredict_core.predictors.baselines")
#: Entry-point group naming the modules that register further predictors.
ENTRY_POINT_GROUP = "pushpredict.predictors"
#: Modules added at run time by :func:`add_plugin_module`.
_RUNTIME_MODULES: list[str] = []
#: Entry-point modules that could not be imported: entry-point name -> reason.
_UNAVAILABLE: dict[str, str] = {}
_loaded = False
#: Values of :attr:`Predictor.family`.
FAMILIES = ("kernel", "lwpr", "engine", "hybrid", "baseline")

P = TypeVar("P", bound="Predictor")


class Stepper(Protocol):
    """Anything with a predictor's ``step``: a predictor, or a wrapper drawing samples from one."""

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator
             ) -> tuple[Pose, FloatArray]: ...


def check_rollout_inputs(
    finger_pos: ArrayLike, finger_quat: ArrayLike, object_pos0: ArrayLike, object_quat0: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Validate rollout inputs; single pushes ``(T+1, 3)`` / ``(3,)`` are promoted to ``K = 1``."""
    fp = np.asarray(finger_pos, dtype=np.float64)
    fq = np.asarray(finger_quat, dtype=np.float64)
    op = np.asarray(object_pos0, dtype=np.float64)
    oq = np.asarray(object_quat0, dtype=np.float64)
    if fp.ndim == 2:
        fp, fq, op, oq = fp[None], fq[None] if fq.ndim == 2 else fq, np.atleast_2d(op), np.atleast_2d(oq)
    if fp.ndim != 3 or fp.shape[-1] != 3:
        raise ValidationError(f"finger_pos: expected shape (K, T+1, 3), got {fp.shape}")
    if fq.shape != (*fp.shape[:2], 4):
        raise ValidationError(f"finger_quat: expected shape {(*fp.shape[:2], 4)}, got {fq.shape}")
    if fp.shape[1] < 2:
        raise ValidationError(
            f"finger trajectory: need at least 2 poses (T >= 1 steps), got {fp.shape[1]}"
        )
    k = fp.shape[0]
    if op.shape != (k, 3):
        raise ValidationError(f"object_pos0: expected shape ({k}, 3), got {op.shape}")
    if oq.shape != (k, 4):
        raise ValidationError(f"object_quat0: expected shape ({k}, 4), got {oq.shape}")
    for name, a in (("finger_pos", fp), ("finger_quat", fq), ("object_pos0", op), ("object_quat0", oq)):
        if not np.all(np.isfinite(a)):
            raise ValidationError(f"{name}: contains NaN or inf")
    for name, q in (("finger_quat", fq), ("object_quat0", oq)):
        n = np.linalg.norm(q, axis=-1)
        if np.any(np.abs(n - 1.0) > 1e-4):
            worst = n.ravel()[np.argmax(np.abs(n - 1).ravel())]
            raise ValidationError(f"{name}: not unit quaternions (norm {worst:.6g})")
    fq = fq / np.linalg.norm(fq, axis=-1, keepdims=True)
    oq = oq / np.linalg.norm(oq, axis=-1, keepdims=True)
    return fp, fq, op, oq


def step_loop(
    model: Stepper,
    finger_pos: FloatArray,
    finger_quat: FloatArray,
    object_pos0: FloatArray,
    object_quat0: FloatArray,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Iterate ``model.step`` over ``t = 0..T-1`` for validated inputs (see :func:`rollout`)."""
    k, t1 = finger_pos.shape[:2]
    pos = np.empty((k, t1, 3))
    quat = np.empty((k, t1, 4))
    conf = np.empty((k, t1))
    pos[:, 0], quat[:, 0], conf[:, 0] = object_pos0, canonical_quat(object_quat0), 1.0
    obj = Pose(pos[:, 0].copy(), quat[:, 0].copy())
    for t in range(t1 - 1):
        finger = Pose(finger_pos[:, t], finger_quat[:, t])
        finger_next = Pose(finger_pos[:, t + 1], finger_quat[:, t + 1])
        nxt, c = model.step(finger, finger_next, obj, rng)
        q = nxt.q / np.linalg.norm(nxt.q, axis=-1, keepdims=True)
        obj = Pose(nxt.p, canonical_quat(q))
        pos[:, t + 1], quat[:, t + 1], conf[:, t + 1] = obj.p, obj.q, c
    return pos, quat, conf


def register(cls: type[P]) -> type[P]:
    """Class decorator: add a predictor class to the registry under ``cls.name``."""
    name = getattr(cls, "name", "")
    if not name:
        raise ValidationError(f"predictor class {cls.__name__} has no name")
    if cls.family not in FAMILIES:
        raise ValidationError(f"predictor class {cls.__name__}: family '{cls.family}' not one of {FAMILIES}")
    if cls.samples != callable(getattr(cls, "sample_step", None)):
        have = "missing" if cls.samples else "defined"
        raise ValidationError(f"predictor class {cls.__name__}: samples = {cls.samples} but sample_step is {have}")
    _REGISTRY[name] = cls
    return cls


def add_plugin_module(module: str) -> None:
    """Import ``module`` (which registers its predictors) now and on later lookups."""
    if module not in _RUNTIME_MODULES:
        _RUNTIME_MODULES.append(module)
    importlib.import_module(module)


def entry_point_modules() -> dict[str, str]:
    """The modules of the entry-point group :data:`ENTRY_POINT_GROUP`: name -> module."""
    return {ep.name: ep.module for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _load() -> None:
    global _loaded
    if _loaded:
        return
    for mod in _BUILTIN_MODULES:
        importlib.import_module(mod)
    for name, mod in entry_point_modules().items():
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:  # an optional dependency (e.g. pybullet) is missing
            _UNAVAILABLE[name] = f"module {mod} needs '{exc.name}', which is not installed"
    for mod in _RUNTIME_MODULES:
        importlib.import_module(mod)
    _loaded = True


def available_predictors() -> list[str]:
    """Names of all registered predictors."""
    _load()
    return sorted(_REGISTRY)


def get_predictor_class(name: str) -> type[Predictor]:
    """The predictor class registered as ``name``; unknown names raise ValidationError."""
    _load()
    if name not in _REGISTRY:
        missing = "".join(f"; not loaded: {k} ({why})" for k, why in sorted(_UNAVAILABLE.items()))
        raise ValidationError(
            f"predictor: unknown predictor '{name}' (available: {', '.join(sorted(_REGISTRY))}){missing}"
        )
    return _REGISTRY[name]


#: Range of every numeric setting that enters from outside (CLI, node parameters, model files);
#: the predictors' own checks narrow it (e.g. ``H`` must also be positive).
MAX_SETTING = 1e9
#: Largest bandwidth meta-parameter ``H`` (bandwidths are data spreads times ``H``).
MAX_H = 100.0


def check_setting_values(name: str, settings: dict[str, Any]) -> None:
    """Numbers finite and within +-:data:`MAX_SETTING`; ``H`` at most :data:`MAX_H`."""
    for key, v in settings.items():
        vals = v if isinstance(v, (list, tuple)) else [v]
        for x in vals:
            if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
                continue
            if not (np.isfinite(float(x)) and abs(float(x)) <= MAX_SETTING):
                raise ValidationError(f"{name}: setting {key} = {v!r} is not a finite number within +-{MAX_SETTING:g}")
    h = settings.get("H")
    if isinstance(h, (int, float)) and not isinstance(h, bool) and h > MAX_H:
        raise ValidationError(f"{name}: H must be in (0, {MAX_H:g}], got {h!r}")


def make_predictor(name: str, **settings: Any) -> Predictor:
    """Construct a registered predictor with keyword settings (unknown settings raise)."""
    cls = get_predictor_class(name)
    allowed = cls.setting_names()
    unknown = sorted(set(settings) - set(allowed))
    if unknown:
        raise ValidationError(f"{name}: unknown setting(s) {unknown} (allowed: {sorted(allowed)})")
    check_setting_values(name, settings)
    return cls(**settings)


def check_training_episodes(
    episodes: Sequence[Episode], object_id: str | None = None, *, allowed: Sequence[str] | None = None
) -> list[Episode]:
    """Validate episodes (finite poses, unit quaternions, >= 1 step).

    With ``object_id`` all episodes must be of that object; with ``allowed``
    each must be of one of those objects; with neither, any objects may mix
    (a model trained on several objects, as in experiment S2).
    """
    if len(episodes) == 0:
        raise ValidationError("episodes: no episodes given")
    out = [check_episode(e, min_steps=1) for e in episodes]
    ok = [object_id] if object_id is not None else (list(allowed) if allowed is not None else None)
    if ok is not None:
        for i, e in enumerate(out):
            if e.object_id not in ok:
                raise ValidationError(
                    f"episodes: episode {i} is of object '{e.object_id}' but the model is for object "
                    f"'{'+'.join(ok)}' (use the model's own objects, or allow other objects explicitly)"
                )
    return out


class Predictor(ABC):
    """Base class of all predictors (see the module docstring for the interface)."""

    name: ClassVar[str] = ""
    params: ClassVar[tuple[str, ...]] = ()
    #: What kind of model it is (one of :data:`FAMILIES`); the experiments give each family
    #: its profile settings.
    family: ClassVar[str] = "baseline"
    #: Whether it learns the object's motion from recorded pushes (a learned result).
    learned: ClassVar[bool] = False
    #: Whether it draws sampled steps (``sample_step``) for rollout spreads and coverage.
    samples: ClassVar[bool] = False

    # ------------------------------------------------------------ settings
    @classmethod
    def setting_names(cls) -> list[str]:
        """The constructor's named keyword settings (a ``**`` catch-all is not one: a predictor that
        takes a nested settings object's fields through it lists them by overriding this)."""
        sig = inspect.signature(cls.__init__)
        return [n for n, p in sig.parameters.items()
                if n != "self" and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]

    def get_settings(self) -> dict[str, Any]:
        """The constructor settings (JSON-ready values), flat: those held in a nested settings
        object (:meth:`_nested_settings`) among the predictor's own attributes."""
        nested = self._nested_settings()
        return {k: nested[k] if k in nested else getattr(self, k) for k in self.setting_names()}

    def _nested_settings(self) -> dict[str, Any]:
        """Settings held in a nested settings object (e.g. LWPR's), by name; default none."""
        return {}

    def _check_settings(self) -> None:
        """Validate settings (called by :meth:`fit` and :meth:`from_state`)."""
        if self.params and getattr(self, "param", None) not in self.params:
            raise ValidationError(
                f"{self.name}: param '{getattr(self, 'param', None)}' not one of {self.params}"
            )

    # ------------------------------------------------------------ learning
    def fit(self: P, episodes: Sequence[Episode]) -> P:
        """Learn from ``episodes`` (of one or several objects); returns ``self``.

        ``object_id_`` names the object(s) (``box+cylinder`` for a mix) and
        ``shape_`` is the shape used for prediction (the first episode's; see
        :meth:`for_shape` to predict for another object).
        """
        self._check_settings()
        eps = check_training_episodes(episodes)
        ids = sorted({e.object_id for e in eps})
        self.object_ids_ = ids
        self.object_id_ = "+".join(ids)
        self.shape_ = eps[0].shape
        self._fit(eps)
        return self

    def _fit(self, episodes: list[Episode]) -> None:  # noqa: B027 - optional hook
        """Learn from validated episodes (default: nothing to learn)."""

    def _require_fit(self) -> None:
        if not hasattr(self, "object_id_"):
            raise NotFittedError(f"{self.name}: predictor used before fit")

    def check_object(self, episodes: Sequence[Episode]) -> list[Episode]:
        """Validate episodes for prediction: they must be of (one of) the model's object(s)."""
        self._require_fit()
        return check_training_episodes(episodes, allowed=self.trained_objects())

    def trained_objects(self) -> list[str]:
        """The object ids the model was trained on."""
        self._require_fit()
        return list(getattr(self, "object_ids_", self.object_id_.split("+")))

    def for_shape(self: P, object_id: str, shape: Shape) -> P:
        """A view of this fitted model that predicts for another object's shape.

        The learned data are shared (shallow copy); only the geometry used to
        compute contacts changes.  This is how the density predictors
        generalise to new shapes (experiments S1, S2).
        """
        self._require_fit()
        if object_id == self.object_id_ and shape.to_dict() == self.shape_.to_dict():
            return self
        other = copy.copy(self)
        other.object_id_ = object_id
        other.object_ids_ = [object_id]
        other.shape_ = shape
        other._rebind_shape()
        return other

    def _rebind_shape(self) -> None:  # noqa: B027 - optional hook
        """Recompute shape-dependent attributes after :meth:`for_shape` (default: none)."""

    # ------------------------------------------------------------ prediction
    @abstractmethod
    def step(
        self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator
    ) -> tuple[Pose, FloatArray]:
        """Predict ``B_t+1`` for ``K`` queries.

        Parameters
        ----------
        finger, finger_next : finger poses ``A_t``, ``A_t+1`` in the table frame, ``(K, .)``.
        obj : object poses ``B_t`` in the table frame, ``(K, .)``.
        rng : random generator.

        Returns
        -------
        next_obj : predicted ``B_t+1`` ``(K, .)``, table frame.
        confidence : ``(K,)`` in ``[0, 1]`` (0: no relevant training data).
        """

    def rollout(
        self,
        finger_pos: ArrayLike,
        finger_quat: ArrayLike,
        object_pos0: ArrayLike,
        object_quat0: ArrayLike,
        *,
        rng: np.random.Generator | int | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Open-loop prediction of ``K`` pushes; see :func:`pushpredict_core.rollout.rollout`.

        Checks the model and the inputs once, then :meth:`_rollout` predicts."""
        self._require_fit()
        fp, fq, op, oq = check_rollout_inputs(finger_pos, finger_quat, object_pos0, object_quat0)
        with self.rollout_scope():
            return self._rollout(fp, fq, op, oq, np.random.default_rng(rng))

    def rollout_scope(self) -> AbstractContextManager[object]:
        """The context of one rollout's steps (default: none).  A predictor that carries something
        from step to step of one rollout, e.g. remembered neighbour searches, opens it here;
        :func:`pushpredict_core.rollout.sampled_rollouts` enters it too."""
        return nullcontext()

    def _rollout(
        self, fp: FloatArray, fq: FloatArray, op: FloatArray, oq: FloatArray, rng: np.random.Generator
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Rollouts of validated inputs (``(K, T+1, .)`` finger path, ``(K, .)`` start poses): iterate
        :meth:`step`; a predictor with its own internal state (an engine) overrides this."""
        return step_loop(self, fp, fq, op, oq, rng)

    # ------------------------------------------------------------ state
    def get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        """Arrays (numpy, no objects) and JSON-ready metadata for :meth:`from_state`."""
        self._require_fit()
        arrays, extra = self._get_state()
        meta = {
            "predictor": self.name,
            "settings": _jsonable(self.get_settings()),
            "object_id": self.object_id_,
            "shape": self.shape_.to_dict(),
            "state": extra,
        }
        return arrays, meta

    def _get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        return {}, {}

    def _set_state(self, arrays: dict[str, FloatArray], extra: dict[str, Any]) -> None:  # noqa: B027
        """Restore learned attributes (default: none)."""

    @classmethod
    def from_state(cls: type[P], arrays: dict[str, FloatArray], meta: dict[str, Any]) -> P:
        """Rebuild a fitted predictor from :meth:`get_state` output."""
        if meta.get("predictor") != cls.name:
            raise ValidationError(f"state is of predictor '{meta.get('predictor')}', not '{cls.name}'")
        settings = dict(meta.get("settings", {}))
        unknown = sorted(set(settings) - set(cls.setting_names()))
        if unknown:
            raise ValidationError(f"{cls.name}: unknown setting(s) {unknown} in saved state")
        check_setting_values(cls.name, settings)
        obj = cls(**settings)
        obj._check_settings()
        obj.object_id_ = str(meta["object_id"])
        shape: Shape = shape_from_dict(meta["shape"])
        obj.shape_ = shape
        obj._set_state(arrays, dict(meta.get("state", {})))
        return obj


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    return v
