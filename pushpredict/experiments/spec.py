"""The paper's experiments (Sections IX-X) as data: datasets, training sizes, predictors, profiles.

Experiments
-----------
- ``L1`` polyflap, ``L2`` box, ``L3`` cylinder: forward pushes; learning curves over the
  training sizes of Tables III-VIII; every predictor variant of the tables plus
  ``physics``, ``static`` and ``attached``, and the hybrid ``HYBRID-KDEF-GA quat LB+C``
  (also in R1); 10-fold cross-validation.
- ``A``: train on forward polyflap pushes, test on backward pushes.
- ``S1``: train on forward polyflap pushes, test on forward box pushes.
- ``S2``: train on box and cylinder pushes, test on the double cylinder.
- ``S3``: downward pushes on polyflaps of random fold angle, 10-fold cross-validation.
- ``R1``: the real MIT sample, per-shape 10-fold cross-validation.
- ``R2``: the real MIT sample, leave one shape out: for each of its shapes, train one model
  on the other shapes' pushes and test it on that shape's.

Profiles scale the paper's sizes: ``full`` uses them (with at most
``test_per_fold`` predicted pushes per fold, so it fits in 3 hours on 2 cores),
``quick`` about a tenth, ``smoke`` a handful of pushes with short
optimisations (a functional check, not a result).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from pushpredict_core.errors import ValidationError
from pushpredict_core.predictors.base import available_predictors, get_predictor_class

KDE_FAMILIES = ("KDEF-G", "KDEF-GA", "KDEF-GAE", "KDE-GA", "KDE-GAE")
LWPR_FAMILIES = ("LWPR-G", "LWPR-GA", "LWPR-GAE")
BASELINES = ("physics", "static", "attached")
PARAMS = ("euler", "quat", "vmf")
EXPERIMENTS = ("L1", "L2", "L3", "A", "S1", "S2", "S3", "R1", "R2")
PROFILES = ("smoke", "quick", "full")
#: Which of a profile's settings dicts the predictors of each family
#: (:attr:`pushpredict_core.predictors.base.Predictor.family`) get, in this order; the hybrid is
#: a kernel learner on the residuals of the tuned engine, so it gets both of theirs.
FAMILY_PROFILE_SETTINGS: dict[str, tuple[str, ...]] = {
    "kernel": ("kde_settings",),
    "lwpr": ("lwpr_settings",),
    "engine": ("physics_settings",),
    "hybrid": ("kde_settings", "physics_settings"),
    "baseline": (),
}


def predictor_family(label: str) -> str:
    """The family of a variant's predictor, from its name or label (``KDEF-GA quat LB+C``: the
    predictor is the first word); an unknown predictor raises ValidationError."""
    return get_predictor_class(label.split()[0]).family


@dataclass(frozen=True)
class DataSpec:
    """One simulated dataset (cached as a bag keyed by these settings)."""

    object_id: str
    kind: str
    pushes: int
    seed: int
    fold_angle_range: tuple[float, float] | None = None
    engine: str = "pybullet"  # the world's physics engine (rig_sim.mujoco_rig.ENGINES)

    def key(self) -> str:
        """Cache key: the settings, the core and rig versions; the engine when it is not PyBullet.

        (PyBullet datasets keep the keys they had before the engine was a setting.)
        """
        from pushpredict_core import __version__

        d: dict[str, Any] = asdict(self)
        prefix = ""
        if self.engine == "pybullet":
            del d["engine"]
        else:
            prefix = f"{self.engine}-"
            d["engine_settings"] = _engine_settings(self.engine)
        text = json.dumps({**d, "core": __version__, "rig": _rig_version()}, sort_keys=True)
        digest = hashlib.sha1(text.encode()).hexdigest()[:10]
        return f"{prefix}{self.object_id}-{self.kind}-{self.pushes}-s{self.seed}-{digest}"


def _engine_settings(engine: str) -> dict[str, Any]:
    """The world engine's own settings (MuJoCo's cone, solver, rate...), so caches follow them."""
    from rig_sim.mujoco_rig import MujocoConfig

    return asdict(MujocoConfig()) if engine == "mujoco" else {}


def _rig_version() -> str:
    """rig_sim's version and a hash of its default world (physics, objects, protocol), so that
    cached datasets are regenerated whenever the simulated world changes."""
    try:
        import rig_sim
        from rig_sim.world import default_world_dict
    except ImportError:  # pragma: no cover - rig_sim is part of the package
        return "none"
    world = json.dumps(default_world_dict(), sort_keys=True, default=str)
    return f"{getattr(rig_sim, '__version__', '0')}-{hashlib.sha1(world.encode()).hexdigest()[:10]}"


#: suffix of the variants with this project's additions (learned bandwidths, contact constraint)
LEARNED_SUFFIX = "LB+C"
VARIANT_MODES = ("paper", "learned")


@dataclass(frozen=True)
class Variant:
    """A predictor and its parameterisation, named as in the paper's tables (``KDEF-GA quat``).

    ``mode``: ``paper`` (kernel predictors with the rule-of-thumb bandwidths and no contact
    term, as in the paper) or ``learned`` (this project's bandwidths chosen on held-out pushes
    and the contact constraint; labelled ``KDEF-GA quat LB+C``).
    """

    name: str
    param: str | None = None
    mode: str = "paper"

    @property
    def label(self) -> str:
        base = f"{self.name} {self.param}" if self.param else self.name
        return f"{base} {LEARNED_SUFFIX}" if self.mode == "learned" else base

    def key(self) -> list[Any]:
        """The JSON form kept in cells: ``[name, param]`` (paper) or ``[name, param, "learned"]``."""
        return [self.name, self.param] if self.mode == "paper" else [self.name, self.param, self.mode]

    @classmethod
    def from_key(cls, key: list[Any]) -> Variant:
        return cls(key[0], key[1], key[2] if len(key) > 2 else "paper")

    @property
    def family(self) -> str:
        """The predictor's family (``kernel``, ``lwpr``, ``engine``, ``hybrid`` or ``baseline``)."""
        return predictor_family(self.name)


def table_variants() -> list[Variant]:
    """All predictor variants of Tables III-VIII, then the baselines."""
    out: list[Variant] = []
    for name in ("KDEF-G", "LWPR-G", "KDEF-GA", "LWPR-GA", "KDEF-GAE", "LWPR-GAE", "KDE-GA", "KDE-GAE"):
        if predictor_family(name) == "lwpr":  # the paper's tables give LWPR in Euler angles only
            out.append(Variant(name, "euler"))
        else:
            out.extend(Variant(name, p) for p in PARAMS)
    out.extend(LEARNED_VARIANTS)
    out.extend(Variant(b) for b in BASELINES)
    return out


def generalisation_variants() -> list[Variant]:
    """Gaussian quaternion KDE, Euler LWPR (as the paper uses in Sections X-B, X-C), and baselines."""
    out = [Variant(f, "quat") for f in KDE_FAMILIES] + [Variant(f, "euler") for f in LWPR_FAMILIES]
    out.extend(LEARNED_VARIANTS)
    out.extend(Variant(b) for b in BASELINES)
    return out


#: this project's variants beside the paper's (learned bandwidths + contact constraint)
LEARNED_VARIANTS = (Variant("KDEF-GA", "quat", "learned"),)
#: the hybrids (the tuned PyBullet engine corrected by a learned residual model, rig_sim.hybrid), in L1-L3 and R1
HYBRID_VARIANTS = (Variant("HYBRID-KDEF-GA", "quat", "learned"),)


@dataclass(frozen=True)
class Profile:
    """How big an experiment run is, and the settings its predictors get.

    ``kde_settings``, ``lwpr_settings`` and ``physics_settings`` go to the predictors of the
    families named in :data:`FAMILY_PROFILE_SETTINGS`; a key that one of those predictors does
    not have is refused when the profile is built (:func:`check_profile_settings`).
    """

    name: str
    scale: float  # multiplies the paper's numbers of pushes
    min_pushes: int
    test_per_fold: int  # at most this many pushes predicted per fold
    folds: int
    kde_settings: dict[str, Any] = field(default_factory=dict)
    lwpr_settings: dict[str, Any] = field(default_factory=dict)
    physics_settings: dict[str, Any] = field(default_factory=dict)
    h_grid: tuple[float, ...] = (0.5,)
    selection_budget: float = 120.0  # s per bandwidth selection of the LB+C variants
    bandwidth_pushes: int = 200  # pushes of the hold-out set each LB+C selection learns on
    lwpr_grid: tuple[float, ...] = (0.5,)  # init_D candidates of the LWPR variants
    holdout_pushes: tuple[int, int] = (40, 10)
    sizes_l: dict[str, tuple[int, ...]] = field(default_factory=dict)
    variants_l: str = "table"  # "table" or "generalisation"

    def __post_init__(self) -> None:
        check_profile_settings(self)


def check_profile_settings(prof: Profile) -> None:
    """Refuse a profile settings key that a predictor receiving that dict does not have.

    Every registered predictor whose family gets the dict (:data:`FAMILY_PROFILE_SETTINGS`) must
    accept every key: the experiments pass the settings on unfiltered, so a typo would otherwise
    fail in the middle of a run (or, before, silently do nothing).
    """
    classes = [get_predictor_class(n) for n in available_predictors()]
    for dict_name in ("kde_settings", "lwpr_settings", "physics_settings"):
        given = getattr(prof, dict_name)
        receivers = [c for c in classes if dict_name in FAMILY_PROFILE_SETTINGS[c.family]]
        for key in given:
            refusing = [c.name for c in receivers if key not in c.setting_names()]
            if refusing:
                families = sorted({f for f, names in FAMILY_PROFILE_SETTINGS.items() if dict_name in names})
                raise ValidationError(
                    f"profile {prof.name}: {dict_name} (for the {' and '.join(families)} predictors): "
                    f"unknown setting '{key}' (not a setting of {', '.join(refusing)})"
                )


def profile(name: str) -> Profile:
    if name == "smoke":
        return Profile(
            "smoke",
            scale=0.0,
            min_pushes=3,
            test_per_fold=1,
            folds=2,
            kde_settings={"m_max": 20, "population": 8, "generations": 3, "selection_steps": 40,
                          "selection_evaluations": 6},
            lwpr_settings={},
            physics_settings={"grid": "smoke"},
            h_grid=(0.5,),
            selection_budget=5.0,
            bandwidth_pushes=4,
            holdout_pushes=(3, 2),
            sizes_l={"L1": (2,), "L2": (2,), "L3": (2,)},
            variants_l="table",
        )
    if name == "quick":
        return Profile(
            "quick",
            scale=0.1,
            min_pushes=4,
            test_per_fold=1,
            folds=10,
            kde_settings={"m_max": 50, "population": 16, "generations": 10},
            physics_settings={"grid": "quick", "tune_episodes": 4},
            h_grid=(0.5, 1.0, 2.0),
            lwpr_grid=(0.02, 0.1, 0.5),
            selection_budget=60.0,
            bandwidth_pushes=60,
            holdout_pushes=(40, 10),
            sizes_l={"L1": (7, 70), "L2": (4, 40), "L3": (2, 20)},
            variants_l="generalisation",
        )
    if name == "full":
        return Profile(
            "full",
            scale=1.0,
            min_pushes=4,
            test_per_fold=4,
            folds=10,
            kde_settings={},
            physics_settings={"grid": "full"},
            h_grid=(0.25, 0.5, 1.0, 2.0),
            lwpr_grid=(0.005, 0.02, 0.1, 0.5),
            holdout_pushes=(100, 20),
            sizes_l={"L1": (7, 70, 700), "L2": (4, 40, 400), "L3": (2, 20, 200)},
            variants_l="table",
        )
    raise ValidationError(f"unknown profile '{name}' (expected one of {PROFILES})")


@dataclass(frozen=True)
class Experiment:
    """One experiment: cross-validated on ``pool`` or trained on ``train`` and tested on ``test``.

    ``train_key`` names the kind of training pushes (``box-forward``) whose LB+C bandwidths
    are chosen once before the cells run; ``None``: each cell's fit chooses its own.
    ``real``: the cells run on the shipped MIT sample, per shape (R1) or, with
    ``leave_one_shape_out``, trained on the other shapes and tested on each (R2).
    """

    name: str
    title: str
    variants: tuple[Variant, ...]
    sizes: tuple[int, ...] = ()  # learning-curve training sizes (CV experiments)
    pool: tuple[DataSpec, ...] = ()  # cross-validation pool, per size (same order as sizes)
    train: tuple[DataSpec, ...] = ()  # fixed training set (generalisation experiments)
    test: tuple[DataSpec, ...] = ()
    real: bool = False
    train_key: str | None = None
    leave_one_shape_out: bool = False


def bandwidth_spec(key: str, prof: Profile, seed: int, engine: str = "pybullet") -> DataSpec:
    """The hold-out dataset on which the LB+C bandwidths of training pushes ``key`` are chosen
    (simulated by the run's world engine)."""
    obj, kind = key.split("-", 1)
    fold = (60.0, 120.0) if kind == "down" else None
    return DataSpec(obj, kind, max(2, prof.bandwidth_pushes), seed + 9100 + sum(map(ord, key)), fold, engine=engine)


def _n(paper: int, prof: Profile) -> int:
    return max(prof.min_pushes, round(paper * prof.scale))


def build(name: str, prof: Profile, seed: int = 0, engine: str = "pybullet") -> Experiment:
    """The experiment ``name`` under profile ``prof``; its datasets are seeded from ``seed`` and
    simulated by the world engine ``engine`` (``pybullet`` or ``mujoco``; R1 is real data)."""
    exp = _build(name, prof, seed)
    if engine == "pybullet":
        return exp

    def on(specs: tuple[DataSpec, ...]) -> tuple[DataSpec, ...]:
        return tuple(replace(s, engine=engine) for s in specs)

    return replace(exp, pool=on(exp.pool), train=on(exp.train), test=on(exp.test))


def _build(name: str, prof: Profile, seed: int) -> Experiment:
    lv = tuple(table_variants() if prof.variants_l == "table" else generalisation_variants())
    gv = tuple(generalisation_variants())
    objects = {"L1": "polyflap", "L2": "box", "L3": "cylinder"}
    if name in objects:
        sizes = prof.sizes_l[name]
        folds = prof.folds
        pool = tuple(
            DataSpec(objects[name], "forward", _pool_size(s, folds), seed + 100 * (i + 1) + _obj_seed(name))
            for i, s in enumerate(sizes)
        )
        return Experiment(name, f"forward pushes on a {objects[name]}", (*lv, *HYBRID_VARIANTS), sizes=sizes, pool=pool,
                          train_key=f"{objects[name]}-forward")
    if name == "A":
        return Experiment(
            "A",
            "train forward, test backward pushes on a polyflap",
            gv,
            train=(DataSpec("polyflap", "forward", _n(900, prof), seed + 11),),
            test=(DataSpec("polyflap", "backward", _n(100, prof), seed + 12),),
            train_key="polyflap-forward",
        )
    if name == "S1":
        return Experiment(
            "S1",
            "train on a polyflap, test on a box",
            gv,
            train=(DataSpec("polyflap", "forward", _n(900, prof), seed + 11),),
            test=(DataSpec("box", "forward", _n(200, prof), seed + 21),),
            train_key="polyflap-forward",
        )
    if name == "S2":
        return Experiment(
            "S2",
            "train on a box and a cylinder, test on a double cylinder",
            gv,
            train=(
                DataSpec("box", "forward", _n(500, prof), seed + 31),
                DataSpec("cylinder", "forward", _n(100, prof), seed + 32),
            ),
            test=(DataSpec("double_cylinder", "forward", _n(100, prof), seed + 33),),
        )
    if name == "S3":
        n = _n(500, prof)
        return Experiment(
            "S3",
            "downward pushes on polyflaps of random fold angle",
            gv,
            sizes=(n,),
            pool=(
                DataSpec("polyflap", "down", _pool_size(n, prof.folds), seed + 41, fold_angle_range=(60.0, 120.0)),
            ),  # degrees
            train_key="polyflap-down",
        )
    if name == "R1":
        # physics replays the recorded pusher in PyBullet's MCube scene (rig_sim.mcube: a 4.7 mm vertical
        # cylinder, the objects' real masses; the cells name scene "mcube"), tuned per training fold
        return Experiment("R1", "real MIT MCube pushes, per shape", (*gv, *HYBRID_VARIANTS), real=True)
    if name == "R2":
        # physics is tuned on the other shapes' pushes (their friction on the same surface) and the hybrid
        # learns its residual on them, as the learners do; the LB+C variant chooses its bandwidths in each fit
        return Experiment("R2", "real MIT MCube pushes, leave one shape out", (*gv, *HYBRID_VARIANTS), real=True,
                          leave_one_shape_out=True)
    raise ValidationError(f"unknown experiment '{name}' (expected one of {', '.join(EXPERIMENTS)} or all)")


def _obj_seed(name: str) -> int:
    return {"L1": 1, "L2": 2, "L3": 3}[name]


def _pool_size(train_size: int, folds: int) -> int:
    """Pool size so that each of ``folds`` folds trains on about ``train_size`` pushes."""
    k = max(2, min(folds, train_size + 1))
    return max(train_size + 1, -(-train_size * k // (k - 1)))


def fold_count(pool: int, folds: int) -> int:
    return max(2, min(folds, pool))
