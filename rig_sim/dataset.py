"""Simulated push datasets: many seeded pushes, in parallel, deterministic for any job count.

The world's engine (``PushOptions.engine``: PyBullet, or MuJoCo via
:mod:`rig_sim.mujoco_rig`) is recorded in each episode's ``params["engine"]``.
Push ``i`` of a run with seed ``S`` draws everything (object pose, per-trial
physics variation, push line, tracker noise, fold angle) from
``numpy.random.default_rng(SeedSequence(S).spawn(n)[i])`` and runs in a fresh
scene, so its result does not depend on which worker ran it or on ``jobs``.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.episode import Episode, make_episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import Polyflap, Shape
from rig_sim.arm import ArmError
from rig_sim.noise import observe
from rig_sim.objects import resting_height
from rig_sim.protocol import check_kind, initial_yaw, sample_push
from rig_sim.scene import Recording, Rig
from rig_sim.workers import die_with_parent
from rig_sim.world import OBJECT_IDS, ObjectConfig, ObjectPhysics, WorldConfig, load_world

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PushOptions:
    """Options of one simulated push (see :func:`simulate_pushes`)."""

    arm: bool = False
    with_images: bool = False
    ground_truth: bool = False
    fold_angle_range: tuple[float, float] | None = None  # degrees, polyflap only
    engine: str = "pybullet"  # world engine: pybullet or mujoco (rig_sim.mujoco_rig)


@dataclass
class PushResult:
    """One simulated push: the episode (observed and exact object poses), and optional joint
    states and camera frames."""

    episode: Episode
    joints: FloatArray = field(default_factory=lambda: np.zeros((0, 5)))
    images: list[tuple[float, NDArray[np.uint8]]] = field(default_factory=list)
    camera_k: FloatArray | None = None
    camera_size: tuple[int, int] = (0, 0)
    penetration_max: float = 0.0
    recording: Recording | None = None


def varied_physics(cfg: ObjectConfig, rng: np.random.Generator) -> ObjectPhysics:
    """The object's true physics with this trial's variation drawn from ``rng`` (always 5 normals + 3)."""
    ph, va = cfg.physics, cfg.variation
    z = rng.standard_normal(5)
    com = rng.standard_normal(3)

    def scale(x: float, rel: float, zi: float) -> float:
        # Small variation: the factor stays in [0.5, 1.5], so a rolling friction never
        # drops to the zero at which PyBullet's rolling cylinders gain energy.
        return float(x * min(1.5, max(0.5, 1.0 + rel * zi)))

    return replace(
        ph,
        lateral_friction=scale(ph.lateral_friction, va.friction_rel, z[0]),
        spinning_friction=scale(ph.spinning_friction, va.friction_rel, z[1]),
        rolling_friction=scale(ph.rolling_friction, va.friction_rel, z[2]),
        restitution=min(1.0, scale(ph.restitution, va.friction_rel, z[3])),
        mass=float(ph.mass * max(0.2, 1.0 + va.mass_rel * z[4])),
        com_offset=tuple(float(c) for c in np.asarray(ph.com_offset) + va.com_std * com),  # type: ignore[arg-type]
    )


def nominal_physics(world: WorldConfig, object_id: str, **params: float) -> ObjectPhysics:
    """What a predictor is told: the nominal mass, centred COM, default friction unless given in ``params``."""
    cfg = world.object(object_id)
    base = ObjectPhysics(mass=cfg.nominal_mass)
    allowed = {"lateral_friction", "spinning_friction", "rolling_friction", "restitution", "mass"}
    unknown = set(params) - allowed
    if unknown:
        raise ValidationError(
            f"nominal_physics: unknown parameter(s) {sorted(unknown)} (allowed {sorted(allowed)})"
        )
    return replace(base, **params)  # type: ignore[arg-type]  # keys checked above


def _check_object(object_id: str, world: WorldConfig) -> ObjectConfig:
    if object_id not in OBJECT_IDS and object_id not in world.objects:
        raise ValidationError(
            f"unknown object '{object_id}' (expected one of {sorted(world.objects)})"
        )
    return world.object(object_id)


def simulate_push(
    object_id: str,
    kind: str,
    seed: np.random.SeedSequence | int,
    world: WorldConfig | None = None,
    options: PushOptions | None = None,
    *,
    shape: Shape | None = None,
    keep_recording: bool = False,
) -> PushResult:
    """Simulate one push in a fresh scene and return it as a validated episode.

    Parameters
    ----------
    object_id : a world object (``polyflap``, ``box``, ``cylinder``, ``double_cylinder``).
    kind : ``forward``, ``backward`` or ``down``.
    seed : seed sequence (or int) of this push.
    world : world configuration (default world if None).
    options : arm mode, camera frames, ground truth, polyflap fold-angle range.
    shape : override the world's shape of the object (e.g. a mesh).
    """
    world = world if world is not None else load_world()
    opts = options if options is not None else PushOptions()
    check_kind(kind)
    check_options(opts)
    cfg = _check_object(object_id, world)
    rng = np.random.default_rng(seed)
    shp = shape if shape is not None else cfg.shape
    fold_deg = None
    if opts.fold_angle_range is not None:
        if not isinstance(shp, Polyflap):
            raise ValidationError(
                f"--fold-angle-range applies to the polyflap only, not '{object_id}'"
            )
        a, b = opts.fold_angle_range
        fold_deg = float(rng.uniform(a, b))
        shp = replace(shp, fold_angle=math.radians(fold_deg))
    else:
        rng.uniform()  # keep the stream aligned whether or not the fold varies
    physics = varied_physics(cfg, rng)
    prot = world.protocol
    base_xy = np.asarray(world.arm.base_xy, dtype=float)
    xy = np.asarray(prot.object_xy, dtype=float) + rng.uniform(
        -prot.object_xy_jitter, prot.object_xy_jitter, 2
    )
    yaw = initial_yaw(shp, kind, xy, base_xy, cfg.yaw_jitter_deg, rng)
    camera = None
    visual = None
    if opts.with_images:
        from rig_sim.camera import Camera, marker_visual

        camera = Camera(world.camera)
        visual = marker_visual(shp)
    rig_ctx: Any
    if opts.engine == "mujoco":  # same seed stream, scene and recording; only the engine differs
        from rig_sim.mujoco_rig import MujocoRig

        rig_ctx = MujocoRig(shp, physics, world=world)
    else:
        rig_ctx = Rig(shp, physics, world=world, mode="arm" if opts.arm else "finger", visual=visual)
    with rig_ctx as rig:
        z0 = resting_height(shp) + 0.001
        rig.place_object([xy[0], xy[1], z0], Rotation.from_euler("z", yaw).as_quat())
        rig.settle()
        pos0, quat0 = rig.object_pose()
        push = sample_push(shp, pos0, quat0, kind, prot, world.finger.radius, base_xy, rng)
        if rig.arm is not None:
            for _ in range(20):  # the arm must reach the whole line within its joint limits
                if rig.arm.check_line(push.start, push.end):
                    break
                push = sample_push(shp, pos0, quat0, kind, prot, world.finger.radius, base_xy, rng)
            else:
                raise ArmError(
                    f"no push line reachable by the arm for '{object_id}' ({kind}) in 20 draws"
                )
            rig.park_arm()
        rec = rig.run_push(push, camera=camera)
    # The tracker's noise (rig_sim.noise) is drawn last, so the noise model changes nothing else.
    if opts.ground_truth:
        obj_pos, obj_quat = rec.object_pos.copy(), rec.object_quat.copy()
    else:
        obj_pos, obj_quat = observe(rec.stamps, rec.object_pos, rec.object_quat, world.noise, rng)
    params: dict[str, Any] = {
        **push.to_params(),
        "kind": kind,
        "mode": rig.mode,
        "engine": opts.engine,
        "rate_hz": prot.record_hz,
        "still_s": prot.still,
        "ground_truth": opts.ground_truth,
        "noise_model": "none" if opts.ground_truth else world.noise.model,
        "world": world.source,
        "finger_radius": world.finger.radius,
        "nominal_mass": cfg.nominal_mass,
    }
    if fold_deg is not None:
        params["fold_angle_deg"] = fold_deg
    ep = make_episode(
        rec.stamps,
        rec.finger_pos,
        rec.finger_quat,
        obj_pos,
        obj_quat,
        object_id=object_id,
        shape=shp,
        kind=kind,
        params=params,
        source="rig_sim",
        object_pos_exact=rec.object_pos,
        object_quat_exact=rec.object_quat,
    )
    return PushResult(
        episode=ep,
        joints=rec.joints,
        images=rec.images,
        camera_k=camera.intrinsics()[0] if camera is not None else None,
        camera_size=(camera.width, camera.height) if camera is not None else (0, 0),
        penetration_max=float(rec.penetration.max()),
        recording=rec if keep_recording else None,
    )


def _worker(args: tuple[str, str, np.random.SeedSequence, WorldConfig, PushOptions]) -> PushResult:
    object_id, kind, seq, world, opts = args
    return simulate_push(object_id, kind, seq, world, opts)


def _context() -> Any:
    """The workers' start method: ``spawn`` (fresh interpreters).  ``fork`` was used before 2026-12-25;
    a forked worker inherits the parent's signal handlers and the locks its threads hold (tqdm's, a
    pool's), and an ``experiment all --profile smoke`` hung with its parent waiting in the pool's
    ``terminate()`` for a forked worker blocked on a semaphore (rig_sim/workers.py)."""
    return mp.get_context("spawn")


def check_options(opts: PushOptions) -> None:
    """Validate the engine of ``opts`` and what it supports; raises :class:`ValidationError`."""
    from rig_sim.mujoco_rig import check_engine

    check_engine(opts.engine)
    if opts.engine == "mujoco" and (opts.arm or opts.with_images):
        raise ValidationError(
            "the MuJoCo world has the finger-only mode and no camera: --arm and --with-images need --engine pybullet"
        )


def check_request(
    object_id: str,
    kind: str,
    n: int,
    jobs: int,
    world: WorldConfig,
    fold_angle_range: tuple[float, float] | None,
) -> None:
    """Validate a dataset request; raises :class:`ValidationError` naming the bad argument."""
    _check_object(object_id, world)
    check_kind(kind)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValidationError(f"pushes must be a positive integer, got {n}")
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or jobs <= 0:
        raise ValidationError(f"jobs must be a positive integer, got {jobs}")
    if fold_angle_range is not None:
        a, b = fold_angle_range
        if not (10.0 <= a <= b <= 170.0):
            raise ValidationError(
                f"fold-angle-range must satisfy 10 <= A <= B <= 170 degrees, got {a} {b}"
            )
        if object_id != "polyflap":
            raise ValidationError(
                f"fold-angle-range applies to the polyflap only, not '{object_id}'"
            )


def iter_pushes(
    object_id: str,
    kind: str,
    n: int,
    seed: int,
    world: WorldConfig | None = None,
    jobs: int = 1,
    options: PushOptions | None = None,
) -> Iterator[PushResult]:
    """Yield ``n`` push results in order (push ``i`` from child seed ``i``), computed on ``jobs`` processes."""
    world = world if world is not None else load_world()
    opts = options if options is not None else PushOptions()
    check_request(object_id, kind, n, jobs, world, opts.fold_angle_range)
    check_options(opts)
    seqs = np.random.SeedSequence(seed).spawn(int(n))
    tasks = [(object_id, kind, s, world, opts) for s in seqs]
    if jobs == 1:
        for t in tasks:
            yield _worker(t)
        return
    with _context().Pool(processes=int(jobs), initializer=die_with_parent) as pool:
        yield from pool.imap(_worker, tasks, chunksize=1)


def simulate_pushes(
    object_id: str,
    kind: str,
    n: int,
    seed: int,
    world: WorldConfig | None = None,
    jobs: int = 1,
    *,
    arm: bool = False,
    ground_truth: bool = False,
    fold_angle_range: tuple[float, float] | None = None,
    progress: bool = False,
    engine: str = "pybullet",
) -> list[Episode]:
    """Simulate ``n`` pushes and return their episodes (identical for any ``jobs``).

    Parameters
    ----------
    object_id : ``polyflap``, ``box``, ``cylinder`` or ``double_cylinder`` (or another world object).
    kind : ``forward``, ``backward`` or ``down``.
    n : number of pushes (> 0).
    seed : run seed; push ``i`` uses ``SeedSequence(seed).spawn(n)[i]``.
    world : world configuration (default world if None).
    jobs : worker processes.
    arm : drive the finger with the arm (slower) instead of the force-limited sphere.
    ground_truth : observed object poses are the exact ones (no tracker noise).  Either way
        every episode also keeps the exact poses (``object_pos_exact``, ``object_quat_exact``).
    fold_angle_range : (A, B) degrees: polyflap fold angle uniform per push (experiment S3).
    progress : show a tqdm progress bar.
    engine : world engine, ``pybullet`` (default) or ``mujoco`` (:mod:`rig_sim.mujoco_rig`).
    """
    opts = PushOptions(
        arm=arm, ground_truth=ground_truth, fold_angle_range=fold_angle_range, engine=engine
    )
    it: Any = iter_pushes(object_id, kind, n, seed, world, jobs, opts)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=n, desc=f"simulate {object_id}/{kind}", unit="push")
    return [r.episode for r in it]
