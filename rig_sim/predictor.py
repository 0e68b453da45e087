"""The tuned physics-engine baseline ``physics`` (paper Section IX-B).

The predictor knows the object's nominal geometry (the episode's shape) and
nominal mass (from the world file), never the hidden properties of the world
that generated the data.  Its friction (lateral, spinning, rolling) and
restitution are tuned by grid search on the training episodes to minimise
``E_av^norm`` -- a more extensive grid than the learners' model selection, as
the paper did for PhysX.  Prediction replays the planned finger trajectory in
PyBullet and reports the simulated object trajectory.

Two scenes (the ``scene`` setting; ``auto`` picks one from the training pushes):

- ``rig``: the rig's finger-only scene (:func:`rig_sim.replay.replay`: a force-limited
  sphere of the data's finger radius); tuned: the object's ``lateral_friction`` (against
  the table, whose friction is 1, and times the finger's 0.5 against the finger),
  ``spinning_friction``, ``rolling_friction``, ``restitution`` (:data:`GRIDS`);
- ``mcube``: the MCube set-up of the MIT pushes (:mod:`rig_sim.mcube`: a vertical cylinder
  pusher driven along the recorded path, the object's mesh with its real mass, a planar
  surface); tuned: ``surface_friction`` (object-surface), ``pusher_friction``
  (object-pusher), ``spinning_friction``, ``rolling_friction``, ``restitution``
  (:data:`MCUBE_GRIDS`).  ``auto`` takes it when every training push is planar and from
  the MIT sample (``source`` ``mit-push:...``, as :mod:`pushpredict_data.mit_import` writes).

The scene used is recorded in the model file (``scene``); model files written before
the scene existed load as ``rig``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import Pose
from pushpredict_core.metrics import push_errors, step_errors
from pushpredict_core.predictors.base import Predictor, register
from pushpredict_core.push import RECORD_HZ
from pushpredict_core.settings import Settings
from rig_sim.mcube import MCUBE_PHYSICS, MCubePhysics, mcube_mass, replay_mcube
from rig_sim.replay import replay
from rig_sim.world import OBJECT_IDS, ObjectPhysics, WorldConfig, load_world

FloatArray = NDArray[np.float64]

GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "smoke": {
        "lateral_friction": (0.3, 0.6),
        "spinning_friction": (0.005,),
        "rolling_friction": (3e-4,),
        "restitution": (0.1,),
    },
    "quick": {
        "lateral_friction": (0.2, 0.4, 0.7),
        "spinning_friction": (0.001, 0.01),
        "rolling_friction": (3e-4,),
        "restitution": (0.1,),
    },
    "full": {
        "lateral_friction": (0.15, 0.3, 0.45, 0.6, 0.8),
        "spinning_friction": (0.001, 0.005, 0.02),
        "rolling_friction": (3e-4, 2e-3, 1e-2),
        "restitution": (0.0, 0.3),
    },
}
TUNE_PARAMS = ("lateral_friction", "spinning_friction", "rolling_friction", "restitution")
#: The MCube scene's grids (:mod:`rig_sim.mcube`): surface and pusher friction separately.
MCUBE_GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "smoke": {
        "surface_friction": (0.15, 0.3),
        "pusher_friction": (0.3,),
        "spinning_friction": (0.0,),
        "rolling_friction": (0.0,),
        "restitution": (0.0,),
    },
    "quick": {
        "surface_friction": (0.1, 0.2, 0.35),
        "pusher_friction": (0.1, 0.3, 0.6),
        "spinning_friction": (0.0,),
        "rolling_friction": (0.0,),
        "restitution": (0.0, 0.3),
    },
    "full": {
        "surface_friction": (0.08, 0.12, 0.18, 0.25, 0.35, 0.5),
        "pusher_friction": (0.1, 0.2, 0.35, 0.6, 1.0),
        "spinning_friction": (0.0, 0.002),
        "rolling_friction": (0.0,),
        "restitution": (0.0, 0.3),
    },
}
MCUBE_TUNE_PARAMS = ("surface_friction", "pusher_friction", "spinning_friction", "rolling_friction", "restitution")
#: The scenes (module docstring) and the parameters each tunes.
SCENES = ("auto", "rig", "mcube")
SCENE_PARAMS: dict[str, tuple[str, ...]] = {"rig": TUNE_PARAMS, "mcube": MCUBE_TUNE_PARAMS}
SCENE_GRIDS: dict[str, dict[str, dict[str, tuple[float, ...]]]] = {"rig": GRIDS, "mcube": MCUBE_GRIDS}
#: Largest value of each tuned parameter (as the world file allows; restitution is at most 1).
TUNE_MAX: dict[str, float] = {"lateral_friction": 10.0, "spinning_friction": 10.0, "rolling_friction": 10.0,
                              "restitution": 1.0, "surface_friction": 10.0, "pusher_friction": 10.0}


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


@dataclass(frozen=True)
class PhysicsTuning(Settings):
    """How the engine's friction and restitution are tuned: a grid search on the first training pushes.

    The one owner of these settings; the ``physics`` baseline (:class:`PhysicsPredictor`) and the
    hybrids (:mod:`rig_sim.hybrid`) hold one each and take its fields flat among their own settings.
    Values are stored as given (a list stays a list); :meth:`check` validates them.

    Parameters
    ----------
    grid : {"smoke", "quick", "full"}
        The named grid (:data:`GRIDS`).
    lateral_friction, spinning_friction, rolling_friction, restitution : list of float, optional
        Values searched instead of the named grid's (finite, >= 0, at most :data:`TUNE_MAX`).
    tune_episodes : int >= 1
        The grid is scored on the first this many training pushes.
    seed : int >= 0
        Seed of the object surface points the scores are measured at.
    scene : {"auto", "rig", "mcube"}
        The PyBullet scene (module docstring); ``auto``: ``mcube`` for planar MIT pushes, else ``rig``.
    surface_friction, pusher_friction : list of float, optional
        The ``mcube`` scene's object-surface and object-pusher friction searched instead of the
        named grid's (:data:`MCUBE_GRIDS`).  ``lateral_friction`` is the ``rig`` scene's only, and
        these the ``mcube`` scene's: a list for the other scene than the one named is refused.
    """

    grid: str = "quick"
    lateral_friction: Sequence[float] | None = None
    spinning_friction: Sequence[float] | None = None
    rolling_friction: Sequence[float] | None = None
    restitution: Sequence[float] | None = None
    tune_episodes: int = 8
    seed: int = 0
    scene: str = "auto"
    surface_friction: Sequence[float] | None = None
    pusher_friction: Sequence[float] | None = None

    label: ClassVar[str] = "physics tuning"

    def check(self) -> PhysicsTuning:
        """Validate every setting (:meth:`search_grid` included); returns ``self``.

        Raises
        ------
        ValidationError
            Naming the first invalid setting.
        """
        if not (isinstance(self.scene, str) and self.scene in SCENES):
            raise ValidationError(f"unknown scene {self.scene!r} (expected one of {list(SCENES)})")
        for scene in ("rig", "mcube") if self.scene == "auto" else (self.scene,):
            self.search_grid(scene)
        if self.scene != "auto":
            other = "mcube" if self.scene == "rig" else "rig"
            own = SCENE_PARAMS[self.scene]
            wrong = [k for k in SCENE_PARAMS[other] if k not in own and getattr(self, k) is not None]
            if wrong:
                raise ValidationError(f"{wrong[0]} is a setting of the {other} scene, not of scene {self.scene!r}")
        if not (_is_int(self.tune_episodes) and self.tune_episodes >= 1):
            raise ValidationError(f"tune_episodes must be an integer >= 1, got {self.tune_episodes!r}")
        if not (_is_int(self.seed) and self.seed >= 0):
            raise ValidationError(f"seed must be an integer >= 0, got {self.seed!r}")
        return self

    def search_grid(self, scene: str = "rig") -> dict[str, tuple[float, ...]]:
        """The grid searched in ``scene`` (``rig`` or ``mcube``): the named grid, with explicit lists
        overriding it; keys :data:`TUNE_PARAMS` or :data:`MCUBE_TUNE_PARAMS`."""
        if not (isinstance(self.grid, str) and self.grid in GRIDS):
            raise ValidationError(f"unknown grid {self.grid!r} (expected one of {sorted(GRIDS)})")
        g = dict(SCENE_GRIDS[scene][self.grid])
        for k in SCENE_PARAMS[scene]:
            v = getattr(self, k)
            if v is None:
                continue
            if isinstance(v, (str, bytes)) or not isinstance(v, (Sequence, np.ndarray)) or not all(
                isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))
                for x in v
            ):
                raise ValidationError(f"{k} must be a list of numbers, got {v!r}")
            g[k] = tuple(float(x) for x in v)
        for k, vals in g.items():
            if len(vals) == 0:
                raise ValidationError(f"empty tuning grid for {k}")
            if any(not np.isfinite(x) or x < 0 for x in vals):
                raise ValidationError(f"{k} values must be finite and >= 0, got {vals}")
            if k == "restitution" and any(x > 1 for x in vals):
                raise ValidationError("restitution must be in [0, 1]")
            if any(x > TUNE_MAX[k] for x in vals):
                raise ValidationError(f"{k} values must be at most {TUNE_MAX[k]:g}, got {vals}")
        return g


#: replays of tuning episodes, per process: the folds of a cross-validation tune on
#: mostly the same first training pushes, and a replay is deterministic
_REPLAYS: dict[str, tuple[FloatArray, FloatArray]] = {}
_REPLAYS_MAX = 20_000  # about 150 x 7 floats each: under 200 MB


def is_planar(episodes: Sequence[Episode], tol: float = 1e-6) -> bool:
    """True when every episode moves in the table plane exactly (constant height, no roll or pitch):
    planar recordings such as the MIT pushes, whose objects start at rest on the table."""
    for ep in episodes:
        if np.ptp(ep.object_pos[:, 2]) > tol or np.abs(ep.object_quat[:, :2]).max() > tol:
            return False
    return True


def is_mcube(episodes: Sequence[Episode]) -> bool:
    """True when every episode is a planar push of the MIT MCube sample (``source`` ``mit-push:...``)."""
    return bool(episodes) and all(ep.source.startswith("mit-push:") for ep in episodes) and is_planar(episodes)


def resolve_scene(scene: str, episodes: Sequence[Episode]) -> str:
    """The scene ``scene`` names for training pushes ``episodes`` (``auto``: :func:`is_mcube`)."""
    if scene != "auto":
        return scene
    return "mcube" if is_mcube(episodes) else "rig"


def _replay_world(finger_radius: float | None) -> WorldConfig:
    """The default world with the finger radius of the data (e.g. the MIT pusher's 4.7 mm; None: the rig's)."""
    world = load_world()
    if finger_radius is None or finger_radius == world.finger.radius:
        return world
    return replace(world, finger=replace(world.finger, radius=finger_radius))


def _memo_replay(
    ep: Episode, phys: ObjectPhysics, rate_hz: float, *, finger_radius: float | None = None, settle: bool = True
) -> tuple[FloatArray, FloatArray]:
    """:func:`rig_sim.replay.replay` of ``ep``'s finger trajectory, memoised on its inputs."""
    h = hashlib.sha1()
    for a in (ep.finger_pos, ep.object_pos[0], ep.object_quat[0]):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(
        json.dumps(
            [ep.shape.to_dict(), asdict(phys), rate_hz, finger_radius, settle], sort_keys=True, default=str
        ).encode()
    )
    key = h.hexdigest()
    hit = _REPLAYS.get(key)
    if hit is None:
        pos, quat = replay(
            ep.shape,
            ep.finger_pos,
            ep.object_pos[0],
            ep.object_quat[0],
            phys,
            rate_hz=rate_hz,
            world=_replay_world(finger_radius),
            settle=settle,
        )
        if len(_REPLAYS) >= _REPLAYS_MAX:
            _REPLAYS.clear()
        hit = _REPLAYS[key] = (pos, quat)
    return hit[0].copy(), hit[1].copy()


def _memo_replay_mcube(
    ep: Episode, params: MCubePhysics, rate_hz: float, *, pusher_radius: float, settle: bool
) -> tuple[FloatArray, FloatArray]:
    """:func:`rig_sim.mcube.replay_mcube` of ``ep``'s pusher trajectory, memoised on its inputs."""
    h = hashlib.sha1(b"mcube")
    for a in (ep.finger_pos, ep.object_pos[0], ep.object_quat[0]):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(json.dumps([ep.shape.to_dict(), asdict(params), rate_hz, pusher_radius, settle, asdict(MCUBE_PHYSICS)],
                        sort_keys=True, default=str).encode())
    key = h.hexdigest()
    hit = _REPLAYS.get(key)
    if hit is None:
        pos, quat = replay_mcube(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], params,
                                 rate_hz=rate_hz, pusher_radius=pusher_radius, settle=settle)
        if len(_REPLAYS) >= _REPLAYS_MAX:
            _REPLAYS.clear()
        hit = _REPLAYS[key] = (pos, quat)
    return hit[0].copy(), hit[1].copy()


@register
class PhysicsPredictor(Predictor):
    """PyBullet replay with friction and restitution tuned on the training pushes.

    Parameters (keyword-only)
    ----------
    grid, lateral_friction, spinning_friction, rolling_friction, restitution, tune_episodes, seed,
    scene, surface_friction, pusher_friction
        Which scene and how the engine is tuned: the fields of :class:`PhysicsTuning` (their one owner, with
        their defaults and checks), held together in :attr:`tuning`.
    rate_hz : float
        Recording rate of the replayed pushes (Hz).
    """

    name = "physics"
    params = ()
    family = "engine"

    def __init__(self, *, rate_hz: float = RECORD_HZ, **tuning: Any) -> None:
        self.tuning = PhysicsTuning.from_dict(tuning)
        self.rate_hz = rate_hz

    # ------------------------------------------------------------ settings
    @classmethod
    def setting_names(cls) -> list[str]:
        """The tuning's settings (:class:`PhysicsTuning`) and ``rate_hz``, in their old order (before ``seed``)."""
        names = list(PhysicsTuning.names())
        names.insert(names.index("seed"), "rate_hz")
        return names

    def _nested_settings(self) -> dict[str, Any]:
        return self.tuning.to_dict()

    def _check_settings(self) -> None:
        super()._check_settings()
        try:
            self.tuning.check()
        except ValidationError as exc:
            raise ValidationError(f"{self.name}: {exc}") from exc

    def _nominal(self, object_id: str, values: dict[str, float]) -> ObjectPhysics:
        world = load_world()
        if object_id in OBJECT_IDS:
            mass = world.object(object_id).nominal_mass
        else:
            # Objects the rig does not know (e.g. meshes): a plastic density of 1000 kg/m^3.
            mass = 1000.0 * self.shape_.volume
        return ObjectPhysics(mass=mass, **values)  # type: ignore[arg-type]  # the four TUNE_PARAMS

    def _replay_one(self, ep: Episode, values: dict[str, float]) -> tuple[FloatArray, FloatArray]:
        """A (memoised) replay of training push ``ep`` in the fitted scene with tuned ``values``."""
        if self.scene_ == "mcube":
            params = MCubePhysics(mass=mcube_mass(ep.object_id, ep.shape), **values)
            return _memo_replay_mcube(ep, params, self.rate_hz, pusher_radius=self.finger_radius_, settle=self.settle_)
        phys = self._nominal(ep.object_id, values)
        return _memo_replay(ep, phys, self.rate_hz, finger_radius=self.finger_radius_, settle=self.settle_)

    # ------------------------------------------------------------ learning
    def _fit(self, episodes: list[Episode]) -> None:
        self.scene_ = resolve_scene(self.tuning.scene, episodes)
        params = SCENE_PARAMS[self.scene_]
        grid = self.tuning.search_grid(self.scene_)
        tune = episodes[: self.tuning.tune_episodes]
        # the finger of the data (episode params; the rig's default otherwise), and no settling
        # phase for planar data: a real pusher starts touching the object, which rests on the table
        self.finger_radius_ = float(episodes[0].params.get("finger_radius", load_world().finger.radius))
        self.settle_ = not is_planar(episodes)
        rng = np.random.default_rng(self.tuning.seed)
        best: tuple[float, dict[str, float]] | None = None
        scores = []
        for combo in itertools.product(*(grid[k] for k in params)):
            values = dict(zip(params, combo, strict=True))
            errs = []
            for ep in tune:
                pos, quat = self._replay_one(ep, values)
                pts = ep.shape.sample_points(100, rng=rng)
                e, r = step_errors(ep.object_pos, ep.object_quat, pos, quat, pts)
                v = push_errors(e, r).e_av_norm
                errs.append(v if np.isfinite(v) else float(e[1:].mean() / 0.01))
            score = float(np.mean(errs))
            scores.append(score)
            if best is None or score < best[0]:
                best = (score, values)
        assert best is not None
        self.tuned_ = best[1]
        self.tuning_score_ = best[0]
        self.grid_size_ = len(scores)

    # ------------------------------------------------------------ prediction
    def _rollout(
        self, fp: FloatArray, fq: FloatArray, op: FloatArray, oq: FloatArray, rng: np.random.Generator
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Replay each planned finger trajectory in the tuned nominal scene (deterministic)."""
        k, t1 = fp.shape[:2]
        pos, quat = np.empty((k, t1, 3)), np.empty((k, t1, 4))
        if self.scene_ == "mcube":
            params = MCubePhysics(mass=mcube_mass(self.object_id_, self.shape_), **self.tuned_)
            for i in range(k):
                pos[i], quat[i] = replay_mcube(self.shape_, fp[i], op[i], oq[i], params, rate_hz=self.rate_hz,
                                               pusher_radius=self.finger_radius_, settle=self.settle_)
            return pos, quat, np.ones((k, t1))
        phys = self._nominal(self.object_id_, self.tuned_)
        world = _replay_world(self.finger_radius_)
        for i in range(k):
            pos[i], quat[i] = replay(
                self.shape_, fp[i], op[i], oq[i], phys, rate_hz=self.rate_hz, world=world, settle=self.settle_
            )
        return pos, quat, np.ones((k, t1))

    def step(self, finger: Pose, finger_next: Pose, obj: Pose, rng: np.random.Generator) -> tuple[Pose, FloatArray]:
        """One step: a two-pose replay (slow; rollouts replay whole trajectories instead)."""
        self._require_fit()
        fp = np.stack([finger.p, finger_next.p], axis=1)
        fq = np.stack([finger.q, finger_next.q], axis=1)
        pos, quat, conf = self.rollout(fp, fq, obj.p, obj.q)
        return Pose(pos[:, 1], quat[:, 1]), conf[:, 1]

    # ------------------------------------------------------------ state
    def _get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        return {}, {
            "tuned": self.tuned_,
            "tuning_score": self.tuning_score_,
            "grid_size": self.grid_size_,
            "finger_radius": self.finger_radius_,
            "settle": self.settle_,
            "scene": self.scene_,
        }

    def _set_state(self, arrays: dict[str, FloatArray], extra: dict[str, Any]) -> None:
        # models saved before the scene was recorded used the rig's
        scene = extra.get("scene", "rig")
        if scene not in SCENE_PARAMS:
            raise ValidationError(f"physics: saved scene {scene!r} unknown (expected one of {sorted(SCENE_PARAMS)})")
        self.scene_ = str(scene)
        try:
            self.tuned_ = {k: float(extra["tuned"][k]) for k in SCENE_PARAMS[self.scene_]}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValidationError(f"physics: saved state lacks tuned parameters ({exc})") from exc
        self.tuning_score_ = float(extra.get("tuning_score", float("nan")))
        self.grid_size_ = int(extra.get("grid_size", 0))
        # models saved before these were recorded replayed with the rig's finger and settled
        self.finger_radius_ = float(extra.get("finger_radius", load_world().finger.radius))
        self.settle_ = bool(extra.get("settle", True))
