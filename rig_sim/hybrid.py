"""Hybrid predictors: the tuned PyBullet engine plus a learned correction (``HYBRID-KDEF-GA``).

At every step the engine (the ``physics`` baseline's scene, stepped:
:class:`~rig_sim.stepper.StepEngine` for the rig's scene, nominal geometry and mass;
:class:`~rig_sim.mcube_stepper.MCubeStepEngine` for the MCube scene of the MIT pushes,
their pusher rod and real masses; friction and restitution tuned by the baseline's own
grid search, :class:`~rig_sim.predictor.PhysicsPredictor`, which also picks the scene)
proposes the next object pose from the current state and the planned finger
motion; the residual kernel model of
:mod:`pushpredict_core.predictors.hybrid` corrects it.

- Rollout: the engine runs the push as the ``physics`` baseline replays it
  (same settling, same finger drive); after each recording step the learner
  corrects the object's pose and the engine continues from the corrected pose
  with its own velocities (the finger keeps its state).  Where the learner
  leaves a step unchanged (no relevant data) the engine is not touched, so a
  hybrid without relevant data predicts exactly what ``physics`` predicts.
- Training ("teacher forcing"): the engine runs along each recorded push in
  the same way, except that after every step its object is put on the
  *recorded* pose ``B_t`` (with the engine's own velocities); the proposal
  ``P_t+1`` of each step is thus made from the recorded state exactly as a
  rollout makes it from the corrected one, and the residual ``P_t+1^-1 B_t+1``
  is the learner's target.  (Restarting each step from rest, or with
  finite-difference velocities and a teleported finger, loses the contact's
  and the finger's state: on 4 MuJoCo box pushes such a restarted engine had
  10x the error of the carried replay.)
- One PyBullet client per object shape, kept for the predictor's lifetime
  (bodies reused; friction set in place).

The recording rate is the training episodes' own (their stamps), checked to
divide the world's physics rate.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.features import Pose, compose, relative
from pushpredict_core.predictors.base import register
from pushpredict_core.predictors.hybrid import ResidualKernel
from pushpredict_core.shapes import Shape
from pushpredict_core.transforms import canonical_quat
from rig_sim.mcube import MCubePhysics, mcube_mass
from rig_sim.mcube_stepper import MCubeStepEngine, mcube_substeps
from rig_sim.predictor import SCENE_PARAMS, TUNE_MAX, PhysicsPredictor, PhysicsTuning, _replay_world
from rig_sim.stepper import StepEngine, substeps
from rig_sim.world import OBJECT_IDS, ObjectPhysics, load_world

FloatArray = NDArray[np.float64]

#: training proposals per process, keyed on the episode and the engine (cross-validation folds share pushes)
_PROPOSALS: dict[str, Pose] = {}
_PROPOSALS_MAX = 20_000

def episode_rate(episodes: Sequence[Episode]) -> float:
    """The recording rate (Hz) of the episodes: from their stamps (which must be evenly spaced within
    1 %), rounded to 1 mHz (stamps of real data are floats: 1 / 0.0666666 s is 15 Hz); all must share it."""
    rates = []
    for i, ep in enumerate(episodes):
        dt = np.diff(ep.stamps)
        med = float(np.median(dt))
        if not (med > 0 and np.all(np.abs(dt - med) <= 0.01 * med)):
            raise ValidationError(f"hybrid: episode {i} is not sampled at a constant rate (resample it first)")
        rates.append(float(np.round(1.0 / med, 3)))
    r = float(np.median(rates))
    if any(x != r for x in rates):
        raise ValidationError(f"hybrid: the episodes have different rates ({min(rates):.6g}-{max(rates):.6g} Hz)")
    return r


def nominal_physics(object_id: str, shape: Shape, tuned: dict[str, float]) -> ObjectPhysics:
    """The engine's object: the rig's nominal mass (else 1000 kg/m^3, as ``physics``) and the tuned values."""
    world = load_world()
    mass = world.object(object_id).nominal_mass if object_id in OBJECT_IDS else 1000.0 * shape.volume
    return ObjectPhysics(mass=mass, **tuned)  # type: ignore[arg-type]  # the four TUNE_PARAMS


def check_tuned(name: str, tuned: Any, scene: str = "rig") -> dict[str, float]:
    """Tuned engine parameters of ``scene``: its ``SCENE_PARAMS``, finite, >= 0, at most ``TUNE_MAX``
    (restitution 1)."""
    try:
        out = {k: float(tuned[k]) for k in SCENE_PARAMS[scene]}
    except (KeyError, TypeError, ValueError) as exc:
        raise ValidationError(f"{name}: tuned engine parameters missing or not numbers ({exc})") from exc
    for k, v in out.items():
        if not (np.isfinite(v) and 0.0 <= v <= TUNE_MAX[k]):
            raise ValidationError(f"{name}: tuned {k} = {v!r} out of range")
    return out


class PyBulletEngine:
    """The :class:`~pushpredict_core.predictors.hybrid.Engine` of the hybrids, on PyBullet, in the
    ``physics`` baseline's scene ``scene``: ``rig`` (:class:`~rig_sim.stepper.StepEngine`) or ``mcube``
    (:class:`~rig_sim.mcube_stepper.MCubeStepEngine`: the MIT set-up, the objects' real masses)."""

    def __init__(
        self, tuned: dict[str, float], *, rate_hz: float, finger_radius: float, settle: bool, scene: str = "rig"
    ) -> None:
        if scene not in SCENE_PARAMS:
            raise ValidationError(f"hybrid: scene {scene!r} unknown (expected one of {sorted(SCENE_PARAMS)})")
        self.scene = scene
        self.tuned = check_tuned("hybrid", tuned, scene)
        self.rate_hz = float(rate_hz)
        self.finger_radius = float(finger_radius)
        self.settle = bool(settle)
        self.world = _replay_world(self.finger_radius)
        if scene == "mcube":
            mcube_substeps(self.rate_hz)
        else:
            substeps(self.rate_hz, self.world)
        self._engines: dict[str, StepEngine | MCubeStepEngine] = {}
        self._last: tuple[str, Pose] | None = None
        self._known: dict[bytes, tuple[FloatArray, FloatArray]] = {}

    def close(self) -> None:
        for e in self._engines.values():
            e.close()
        self._engines.clear()

    def __del__(self) -> None:  # clients are freed with the predictor
        try:
            self.close()
        except Exception:
            pass

    def __copy__(self) -> PyBulletEngine:  # for_shape views share the clients
        return self

    def __deepcopy__(self, memo: dict[int, Any]) -> PyBulletEngine:
        return PyBulletEngine(self.tuned, rate_hz=self.rate_hz, finger_radius=self.finger_radius, settle=self.settle,
                              scene=self.scene)

    def engine_for(self, object_id: str, shape: Shape) -> StepEngine | MCubeStepEngine:
        key = json.dumps([object_id, shape.to_dict()], sort_keys=True, default=str)
        eng = self._engines.get(key)
        if eng is None:
            if self.scene == "mcube":
                params = MCubePhysics(mass=mcube_mass(object_id, shape), **self.tuned)
                eng = MCubeStepEngine(shape, params, rate_hz=self.rate_hz, pusher_radius=self.finger_radius)
            else:
                phys = nominal_physics(object_id, shape, self.tuned)
                eng = StepEngine(shape, phys, rate_hz=self.rate_hz, world=self.world)
            self._engines[key] = eng
        return eng

    def _key(self, *parts: Any) -> str:
        h = hashlib.sha1()
        for a in parts:
            if isinstance(a, np.ndarray):
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
            else:
                h.update(json.dumps(a, sort_keys=True, default=str).encode())
        return h.hexdigest()

    # ------------------------------------------------------------ the protocol
    def propose(self, model: ResidualKernel, finger: Pose, finger_next: Pose, obj: Pose) -> Pose:
        """One recording step from objects at rest at ``obj`` ``(K, .)`` (the finger moving at the planned
        velocity); steps of pushes given to :meth:`remember` get their carried proposals instead.  The
        last call is memoised (bandwidth selection scores the same held-out steps many times)."""
        key = self._key(finger.p, finger_next.p, obj.p, obj.q, model.object_id_, model.shape_.to_dict(), self.tuned)
        if self._last is not None and self._last[0] == key:
            return Pose(self._last[1].p.copy(), self._last[1].q.copy())
        eng = self.engine_for(model.object_id_, model.shape_)
        k = obj.p.shape[0]
        p, q = np.empty((k, 3)), np.empty((k, 4))
        zero = np.zeros(3)
        for i in range(k):
            hit = self._known.get(self._row_key(finger.p[i], finger_next.p[i], obj.p[i], obj.q[i]))
            if hit is not None:
                p[i], q[i] = hit
            else:
                p[i], q[i], _l, _a = eng.step_from(obj.p[i], obj.q[i], zero, zero, finger.p[i], finger_next.p[i])
        out = Pose(p, canonical_quat(q))
        self._last = (key, out)
        return Pose(p.copy(), out.q.copy())

    def training_proposals(self, model: ResidualKernel, episodes: Sequence[Episode]) -> list[Pose]:
        """Per episode the proposals ``P_t+1`` ``(T, .)`` from every recorded state (memoised per process)."""
        out = []
        for ep in episodes:
            key = self._key(ep.finger_pos, ep.object_pos, ep.object_quat, ep.object_id, ep.shape.to_dict(),
                            self.tuned, self.rate_hz, self.finger_radius, self.scene)
            hit = _PROPOSALS.get(key)
            if hit is None:
                hit = self._forced(ep)
                if len(_PROPOSALS) >= _PROPOSALS_MAX:
                    _PROPOSALS.clear()
                _PROPOSALS[key] = hit
            out.append(Pose(hit.p.copy(), hit.q.copy()))
        return out

    def _forced(self, ep: Episode) -> Pose:
        """The engine run along a recorded push: started as a rollout starts, and after every step its
        object put back on the recorded pose with the engine's own velocities (the finger untouched), as a
        rollout puts it on the corrected pose; returns the proposals ``P_1..P_T``."""
        eng = self.engine_for(ep.object_id, ep.shape)
        n = ep.n_steps
        p, q = np.empty((n, 3)), np.empty((n, 4))
        zero = np.zeros(3)
        fp = ep.finger_pos
        if self.settle:
            eng.settle(ep.object_pos[0], ep.object_quat[0], fp[0])
        else:
            eng.set_state(ep.object_pos[0], ep.object_quat[0], zero, zero, fp[0], zero)
        lin, ang = zero, zero
        for t in range(n):
            eng.set_object(ep.object_pos[t], ep.object_quat[t], lin, ang)
            p[t], q[t], lin, ang = eng.advance(fp[t], fp[t + 1])
        return Pose(p, canonical_quat(q))

    def remember(self, model: ResidualKernel, episodes: Sequence[Episode]) -> None:
        """Let :meth:`propose` answer the recorded steps of ``episodes`` with their carried proposals
        (:meth:`training_proposals`), so that one-step scores of recorded steps (the bandwidth
        selection's) see the proposals the learner was trained on."""
        for ep, prop in zip(episodes, self.training_proposals(model, episodes), strict=True):
            for t in range(ep.n_steps):
                key = self._row_key(ep.finger_pos[t], ep.finger_pos[t + 1], ep.object_pos[t], ep.object_quat[t])
                self._known[key] = (prop.p[t], prop.q[t])

    @staticmethod
    def _row_key(*rows: FloatArray) -> bytes:
        return b"".join(np.ascontiguousarray(r, dtype=np.float64).tobytes() for r in rows)

    def rollout(
        self, model: ResidualKernel, finger_pos: FloatArray, finger_quat: FloatArray,
        object_pos0: FloatArray, object_quat0: FloatArray, rng: np.random.Generator,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Each push in turn: the engine's replay (as ``physics``), corrected after every step."""
        eng = self.engine_for(model.object_id_, model.shape_)
        k, t1 = finger_pos.shape[:2]
        pos, quat, conf = np.empty((k, t1, 3)), np.empty((k, t1, 4)), np.ones((k, t1))
        zero = np.zeros(3)
        tol = model.resync_tol_in_use()
        lo, hi = model.shape_.bounds()
        rho = 0.5 * float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
        for i in range(k):
            fp = finger_pos[i]
            if self.settle:
                p0, q0 = eng.settle(object_pos0[i], object_quat0[i], fp[0])
            else:
                eng.set_state(object_pos0[i], object_quat0[i], zero, zero, fp[0], zero)
                p0, q0, _l, _a = eng.get_state()
            pos[i, 0], quat[i, 0] = p0, canonical_quat(q0)
            offset: Pose | None = None  # engine object -> prediction, while within resync_tol
            for t in range(t1 - 1):
                p, q, lin, ang = eng.advance(fp[t], fp[t + 1])
                own = Pose(p[None], canonical_quat(q)[None])
                proposal = own if offset is None else compose(own, offset)
                cur = Pose(pos[i, t][None], quat[i, t][None])
                nxt, c, changed = model.correct(
                    Pose(fp[t][None], finger_quat[i, t][None]), Pose(fp[t + 1][None], finger_quat[i, t + 1][None]),
                    cur, proposal, rng)
                if changed[0]:
                    gap = relative(own, nxt)
                    angle = 2.0 * float(np.arccos(np.clip(abs(gap.q[0, 3]), 0.0, 1.0)))
                    if float(np.linalg.norm(gap.p[0])) + angle * rho > tol:
                        eng.set_object(nxt.p[0], nxt.q[0], lin, ang)
                        offset = None
                    else:
                        offset = gap
                pos[i, t + 1], quat[i, t + 1], conf[i, t + 1] = nxt.p[0], canonical_quat(nxt.q[0]), c[0]
        return pos, quat, conf


class _Hybrid(ResidualKernel):
    """A residual kernel learner on the tuned PyBullet engine (module docstring).

    Settings (keyword-only): the engine's tuning, the fields of
    :class:`~rig_sim.predictor.PhysicsTuning` (``grid``, ``lateral_friction``, ...,
    ``tune_episodes``, ``seed``; held in :attr:`tuning`, tuned as the ``physics`` baseline
    tunes), then those of :class:`~pushpredict_core.predictors.hybrid.ResidualKernel`.
    """

    def __init__(self, **settings: Any) -> None:
        tuning = {k: settings.pop(k) for k in PhysicsTuning.names() if k in settings}
        super().__init__(**settings)
        self.tuning = PhysicsTuning.from_dict(tuning)

    @classmethod
    def setting_names(cls) -> list[str]:
        return [*PhysicsTuning.names(), *ResidualKernel.setting_names()]

    def _nested_settings(self) -> dict[str, Any]:
        return self.tuning.to_dict()

    def _physics(self, rate_hz: float) -> PhysicsPredictor:
        """The ``physics`` baseline the engine is tuned as (its scene: ``auto`` picks ``mcube`` for the MIT pushes)."""
        return PhysicsPredictor(rate_hz=rate_hz, **self.tuning.to_dict())

    def _check_settings(self) -> None:
        super()._check_settings()
        try:
            self.tuning.check()
        except ValidationError as exc:
            raise ValidationError(f"{self.name}: {exc}") from exc

    def _fit(self, episodes: list[Episode]) -> None:
        """Tune the engine as ``physics`` does, then learn the residuals of its proposals."""
        rate = episode_rate(episodes)
        phys = self._physics(rate).fit(episodes)
        self.tuned_ = dict(phys.tuned_)
        self.tuning_score_ = float(phys.tuning_score_)
        self.rate_hz_ = rate
        self.engine_ = PyBulletEngine(self.tuned_, rate_hz=rate, finger_radius=phys.finger_radius_,
                                      settle=phys.settle_, scene=phys.scene_)
        super()._fit(episodes)

    def _training_states(self, episodes: list[Episode]) -> None:
        self.engine_.remember(self, episodes)

    def _get_state(self) -> tuple[dict[str, FloatArray], dict[str, Any]]:
        arrays, extra = super()._get_state()
        eng = self.engine_
        extra["engine"] = {"tuned": self.tuned_, "tuning_score": self.tuning_score_, "rate_hz": eng.rate_hz,
                           "finger_radius": eng.finger_radius, "settle": eng.settle, "scene": eng.scene}
        return arrays, extra

    def _set_state(self, arrays: dict[str, FloatArray], extra: dict[str, Any]) -> None:
        super()._set_state(arrays, extra)
        e = extra.get("engine")
        if not isinstance(e, dict):
            raise ValidationError(f"{self.name}: the model file has no engine parameters")
        scene = e.get("scene", "rig")  # files written before the MCube step engine used the rig's scene
        if scene not in SCENE_PARAMS:
            raise ValidationError(f"{self.name}: scene {scene!r} in the model file unknown "
                                  f"(expected one of {sorted(SCENE_PARAMS)})")
        self.tuned_ = check_tuned(self.name, e.get("tuned"), str(scene))
        rate, radius = e.get("rate_hz"), e.get("finger_radius")
        if not (isinstance(radius, (int, float)) and 0.0 < radius <= 0.1):
            raise ValidationError(f"{self.name}: finger_radius in the model file must be in (0, 0.1] m, got {radius!r}")
        if not isinstance(rate, (int, float)) or isinstance(rate, bool):
            raise ValidationError(f"{self.name}: rate_hz in the model file must be a number, got {rate!r}")
        self.tuning_score_ = float(e.get("tuning_score", float("nan")))
        self.rate_hz_ = float(rate)
        self.engine_ = PyBulletEngine(self.tuned_, rate_hz=float(rate), finger_radius=float(radius),
                                      settle=bool(e.get("settle", True)), scene=str(scene))


@register
class HybridKDEFGA(_Hybrid):
    """The tuned PyBullet engine corrected by a kernel density of its residuals (global, agent and engine inputs)."""

    name = "HYBRID-KDEF-GA"
