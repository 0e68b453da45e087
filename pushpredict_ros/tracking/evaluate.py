"""Evaluation of the pose tracker on frames rendered by the PyBullet rig (rig_sim).

:func:`evaluate_on_rig` renders simulated pushes (:func:`rig_sim.dataset.iter_pushes`
with images and exact object poses), tracks every frame with :class:`.PoseTracker`
(intrinsics and ``camera_in_table`` from :class:`rig_sim.camera.Camera`, the layout
from :func:`rig_sim.camera.marker_layout`) and reports position/rotation errors
against the simulator, losses, re-acquisitions and the tracker's frame rate
(rendering excluded).  :func:`scripted_loss_case` renders a scripted sequence in
which the object leaves the view and is then fully hidden behind an occluder, to
measure loss detection and re-acquisition.  :func:`tracked_dataset` records push
episodes through the tracker (rendered frames -> tracker -> object poses at 15 Hz).

Frames: all poses are ``object_in_table`` (table frame ``O``, z up); the camera
pose is the OpenCV optical frame in the table frame.

Cost: rendering dominates (TinyRenderer, about 0.12 s per 640x480 frame and
0.03 s per 320x240 frame on one core); a push lasts 10 s, so ``rate_hz=15``
renders 151 frames per push.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.episode import Episode, interpolate_poses, make_episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.push import RECORD_HZ
from pushpredict_ros.tracking.filter import TrackState
from pushpredict_ros.tracking.markers import RIG_OBJECTS, rig_layout
from pushpredict_ros.tracking.se3 import FloatArray, pose_matrix
from pushpredict_ros.tracking.tracker import PoseTracker

__all__ = [
    "EVAL_OBJECTS",
    "FrameOutcome",
    "evaluate_on_rig",
    "render_frames",
    "rendered_pushes",
    "rig_tracker",
    "rig_world",
    "scripted_loss_case",
    "summarise_errors",
    "track_sequence",
    "tracked_dataset",
    "tracked_episode",
    "truth_at_images",
]

#: Objects the rig renders with markers (meshes other than these are not marker-textured).
EVAL_OBJECTS = RIG_OBJECTS


def _check_args(object_id: str, pushes: int, width: int, height: int, rate_hz: float) -> None:
    if object_id not in EVAL_OBJECTS:
        raise ValidationError(f"object: '{object_id}' unknown (expected one of {', '.join(EVAL_OBJECTS)})")
    if isinstance(pushes, bool) or not isinstance(pushes, (int, np.integer)) or pushes <= 0:
        raise ValidationError(f"pushes: must be a positive integer, got {pushes!r}")
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 64 <= v <= 4096:
            raise ValidationError(f"{name}: must be an integer in 64..4096 pixels, got {v!r}")
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 0 < rate_hz <= 240):
        raise ValidationError(f"rate_hz: must be a number in (0, 240], got {rate_hz!r}")


def rig_world(width: int, height: int, rate_hz: float, world: Any = None) -> Any:
    """``world`` (default: rig_sim's default world) with its camera at ``width`` x ``height``, ``rate_hz``.

    Raises :class:`ValidationError` if ``rate_hz`` does not divide the physics rate.
    """
    from rig_sim.world import load_world

    w = world if world is not None else load_world()
    steps = 1.0 / (rate_hz * w.physics.time_step)
    if abs(steps - round(steps)) > 1e-6:
        raise ValidationError(
            f"rate_hz: {rate_hz:g} Hz does not divide the physics rate {1 / w.physics.time_step:g} Hz"
        )
    return replace(w, camera=replace(w.camera, width=int(width), height=int(height), fps=float(rate_hz)))


def rig_tracker(object_id: str, world: Any, *, shape: Any = None, **settings: Any) -> PoseTracker:
    """A :class:`PoseTracker` for rig_sim's camera (``world.camera``) and object ``object_id``."""
    from rig_sim.camera import Camera

    cam = Camera(world.camera)
    k, _, _ = cam.intrinsics()
    p, q = cam.pose()
    return PoseTracker(rig_layout(object_id, shape, world), k, None, pose_matrix(p, q), **settings)


@dataclass(frozen=True)
class FrameOutcome:
    """One tracked frame: stamp (s), state, seconds spent in ``update``, errors (NaN without pose or truth)."""

    stamp: float
    state: TrackState
    update_s: float
    position_err_m: float
    rotation_err_deg: float
    n_markers: int
    reason: str
    pose: tuple[FloatArray, FloatArray] | None


def _errors(est: tuple[FloatArray, FloatArray], pos: FloatArray, quat: FloatArray) -> tuple[float, float]:
    de = float(np.linalg.norm(est[0] - pos))
    dr = float(np.degrees((Rotation.from_quat(est[1]).inv() * Rotation.from_quat(quat)).magnitude()))
    return de, dr


def track_sequence(tracker: PoseTracker, images: Sequence[tuple[float, NDArray[np.uint8]]],
                   truth: Sequence[tuple[FloatArray, FloatArray] | None]) -> list[FrameOutcome]:
    """Track RGB frames ``[(stamp, (H, W, 3) uint8)]``; ``truth[i]`` is the true pose or None (not scored)."""
    out = []
    for (t, img), gt in zip(images, truth, strict=True):
        t0 = time.perf_counter()
        res = tracker.update(img, t, encoding="rgb8")
        dt = time.perf_counter() - t0
        de = dr = math.nan
        if res.pose_in_table is not None and gt is not None:
            de, dr = _errors(res.pose_in_table, gt[0], gt[1])
        out.append(FrameOutcome(float(t), res.state, dt, de, dr, res.n_markers, res.reason, res.pose_in_table))
    return out


def _stats(values: Sequence[float], scale: float = 1.0) -> dict[str, float]:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float) * scale
    if v.size == 0:
        return {"median": math.nan, "p95": math.nan, "max": math.nan, "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max()),
            "n": int(v.size)}


def _transitions(states: Sequence[TrackState]) -> tuple[int, int]:
    """(losses, re-acquisitions): pose -> lost changes and lost -> pose changes after the first pose."""
    losses = reacq = 0
    seen = False
    prev_ok = False
    for s in states:
        ok = s is not TrackState.LOST
        if seen and prev_ok and not ok:
            losses += 1
        if seen and not prev_ok and ok:
            reacq += 1
        seen = seen or ok
        prev_ok = ok
    return losses, reacq


def summarise_errors(frames: Sequence[FrameOutcome]) -> dict[str, Any]:
    """Error statistics (mm, deg), state counts and tracker timing of tracked frames."""
    losses, reacq = _transitions([f.state for f in frames])
    upd = np.asarray([f.update_s for f in frames], dtype=float)
    return {
        "frames": len(frames),
        "frames_with_pose": sum(f.pose is not None for f in frames),
        "frames_scored": sum(math.isfinite(f.position_err_m) for f in frames),
        "position_mm": _stats([f.position_err_m for f in frames], 1e3),
        "rotation_deg": _stats([f.rotation_err_deg for f in frames]),
        "losses": losses,
        "reacquisitions": reacq,
        "tracker_ms": {"median": 1e3 * float(np.median(upd)) if upd.size else math.nan,
                       "p95": 1e3 * float(np.percentile(upd, 95)) if upd.size else math.nan},
        "tracker_fps": float(1.0 / np.median(upd)) if upd.size else math.nan,
    }


def rendered_pushes(object_id: str, pushes: int, seed: int, world: Any, kind: str,
                     jobs: int) -> Iterator[Any]:
    """Simulated pushes with camera frames and exact object poses (``rig_sim`` PushResults)."""
    from rig_sim.dataset import PushOptions, iter_pushes

    yield from iter_pushes(object_id, kind, int(pushes), int(seed), world, jobs,
                           PushOptions(with_images=True, ground_truth=True))


def truth_at_images(ep: Episode, images: Sequence[tuple[float, Any]]) -> list[tuple[FloatArray, FloatArray] | None]:
    """The exact simulator pose for frames rendered at a record instant, else None (not scored)."""
    out: list[tuple[FloatArray, FloatArray] | None] = []
    stamps = np.asarray(ep.stamps)
    for t, _ in images:
        k = int(np.argmin(np.abs(stamps - t)))
        out.append((ep.object_pos[k], ep.object_quat[k]) if abs(stamps[k] - t) < 1e-6 else None)
    return out


def evaluate_on_rig(object_id: str, pushes: int, seed: int, *, width: int = 640, height: int = 480,
                    rate_hz: float = RECORD_HZ, kind: str = "forward", scripted: bool = True,
                    jobs: int = 1, world: Any = None, tracker_settings: dict[str, Any] | None = None,
                    ) -> dict[str, Any]:
    """Track rendered rig pushes of ``object_id`` and measure the tracker against the simulator.

    Parameters
    ----------
    object_id : ``box``, ``polyflap``, ``cylinder`` or ``double_cylinder``.
    pushes : number of simulated pushes (push ``i`` from ``SeedSequence(seed).spawn(pushes)[i]``,
        the same pushes as ``simulate_pushes(object_id, kind, pushes, seed)``).
    seed : run seed.
    width, height : image size, pixels.
    rate_hz : frame rate of the camera (must divide the 240 Hz physics rate); frames at the
        15 Hz record instants are scored against the exact simulator pose.
    kind : push kind.
    scripted : also run :func:`scripted_loss_case` (leave view, full occlusion).
    jobs : worker processes for rendering.
    world : rig_sim world (default world).
    tracker_settings : keyword settings for :class:`PoseTracker`.

    Returns
    -------
    dict with ``position_mm`` and ``rotation_deg`` (``median``, ``p95``, ``max``, ``n``: errors
    of frames with a pose), ``losses``, ``reacquisitions``, ``tracker_fps`` (1 / median time of
    ``PoseTracker.update``, rendering excluded), ``render_s_per_frame`` and, with ``scripted``,
    the scripted case's results under ``scripted``.
    """
    _check_args(object_id, pushes, width, height, rate_hz)
    w = rig_world(width, height, rate_hz, world)
    settings = dict(tracker_settings or {})
    frames: list[FrameOutcome] = []
    per_push = []
    t_render = 0.0
    n_rendered = 0
    t0 = time.perf_counter()
    for res in rendered_pushes(object_id, pushes, seed, w, kind, jobs):
        t_render += time.perf_counter() - t0
        n_rendered += len(res.images)
        tracker = rig_tracker(object_id, w, shape=res.episode.shape, **settings)
        fr = track_sequence(tracker, res.images, truth_at_images(res.episode, res.images))
        frames += fr
        s = summarise_errors(fr)
        per_push.append({"position_mm_median": s["position_mm"]["median"],
                         "rotation_deg_median": s["rotation_deg"]["median"],
                         "frames_with_pose": s["frames_with_pose"], "frames": s["frames"]})
        t0 = time.perf_counter()
    out: dict[str, Any] = {"object": object_id, "pushes": int(pushes), "seed": int(seed), "kind": kind,
                           "width": int(width), "height": int(height), "rate_hz": float(rate_hz)}
    out.update(summarise_errors(frames))
    out["render_s_per_frame"] = t_render / max(1, n_rendered)  # includes the physics of the push
    out["per_push"] = per_push
    if scripted:
        out["scripted"] = scripted_loss_case(object_id, seed, width=width, height=height,
                                             rate_hz=rate_hz, world=world, tracker_settings=settings)
    return out


# ---------------------------------------------------------------- scripted loss / occlusion
#: Phases of the scripted case: (name, frames, object visible?)
SCRIPT = (("visible", 10, True), ("out_of_view", 6, False), ("returned", 8, True),
          ("occluded", 6, False), ("unoccluded", 8, True))


def _look_rotation(direction: FloatArray) -> FloatArray:
    """Quaternion (x, y, z, w) turning +z onto ``direction``."""
    z = direction / np.linalg.norm(direction)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.asarray(Rotation.from_matrix(np.column_stack([x, y, z])).as_quat())


def render_frames(object_id: str, poses: Sequence[tuple[FloatArray, FloatArray, bool]], *,
                  world: Any) -> list[NDArray[np.uint8]]:
    """Render ``object_id`` (no physics) at each ``(position (3,), quaternion (4,), occluded)``.

    Poses are ``object_in_table``; ``occluded`` puts a 14 x 14 cm grey plate (a stand-in for
    an arm link) between the camera and the object, perpendicular to the line of sight, at
    35 % of the distance, which hides the object completely.  The camera is
    ``world.camera``.  Returns RGB frames ``(H, W, 3)`` uint8.
    """
    from rig_sim.camera import Camera, marker_visual
    from rig_sim.scene import Rig

    cfg = world.object(object_id)
    cam = Camera(world.camera)
    cam_pos, _ = cam.pose()
    visual = marker_visual(cfg.shape)
    out = []
    try:
        with Rig(cfg.shape, cfg.physics, world=world, visual=visual) as rig:
            c = rig.client
            vid = c.createVisualShape(c.GEOM_BOX, halfExtents=[0.07, 0.07, 0.004], rgbaColor=[0.45, 0.45, 0.47, 1])
            occ = int(c.createMultiBody(0.0, -1, vid, [0.0, 0.0, -5.0]))
            for pos, quat, occluded in poses:
                rig.place_object(pos, quat)
                if occluded:
                    ray = np.asarray(pos, dtype=float) - cam_pos
                    c.resetBasePositionAndOrientation(occ, list(cam_pos + 0.35 * ray), list(_look_rotation(ray)))
                else:
                    c.resetBasePositionAndOrientation(occ, [0.0, 0.0, -5.0], [0, 0, 0, 1])
                out.append(cam.render(c))
    finally:
        visual.cleanup()
    return out


def scripted_loss_case(object_id: str, seed: int, *, width: int = 640, height: int = 480,
                       rate_hz: float = RECORD_HZ, world: Any = None,
                       tracker_settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """Render a scripted sequence that hides the object twice and track it.

    The object (teleported, no physics) slides 1.5 cm/s along the table while
    turning 10 deg/s, in phases :data:`SCRIPT`: ``visible``; ``out_of_view`` (moved
    behind the camera, outside the view frustum); ``returned`` (back on its path);
    ``occluded`` (a 14 x 14 cm grey plate -- a stand-in for an arm link -- placed
    between camera and object, perpendicular to the line of sight, hides it
    completely); ``unoccluded``.  The seed draws the start pose.

    Returns
    -------
    dict with ``phases`` (per phase: frames, states, first lost frame index within the
    phase, frames until the first pose after the object is visible again), ``loss_detected``
    (every hidden phase reports ``lost`` from its first frame), ``reacquired_within``
    (largest frames-until-pose over the returns; 0 = on the first frame back), the error
    statistics of visible frames, ``losses`` and ``reacquisitions``.
    """
    _check_args(object_id, 1, width, height, rate_hz)
    from rig_sim.camera import Camera
    from rig_sim.objects import resting_height

    w = rig_world(width, height, rate_hz, world)
    cfg = w.object(object_id)
    shape = cfg.shape
    rng = np.random.default_rng(seed)
    cam = Camera(w.camera)
    cam_pos, _ = cam.pose()
    xy0 = np.asarray(w.protocol.object_xy, dtype=float) + rng.uniform(-0.02, 0.02, 2)
    yaw0 = float(rng.uniform(-math.pi, math.pi))
    z = resting_height(shape)
    speed, turn = 0.015, math.radians(10.0)
    heading = float(rng.uniform(0.0, 2.0 * math.pi))
    direction = np.array([math.cos(heading), math.sin(heading)])
    hidden_pos = np.array([cam_pos[0], cam_pos[1] - 0.4, z])  # behind the camera
    poses: list[tuple[FloatArray, FloatArray, bool]] = []
    truth: list[tuple[FloatArray, FloatArray] | None] = []
    labels: list[str] = []
    i = 0
    for name, n, visible in SCRIPT:
        for _ in range(n):
            t = i / rate_hz
            xy = xy0 + speed * t * direction
            pos = np.array([xy[0], xy[1], z])
            quat = np.asarray(Rotation.from_euler("z", yaw0 + turn * t).as_quat())
            poses.append((hidden_pos if name == "out_of_view" else pos, quat, name == "occluded"))
            truth.append((pos, quat) if visible else None)
            labels.append(name)
            i += 1
    frames_rgb = render_frames(object_id, poses, world=w)
    images = [(k / rate_hz, img) for k, img in enumerate(frames_rgb)]
    tracker = rig_tracker(object_id, w, shape=shape, **dict(tracker_settings or {}))
    frames = track_sequence(tracker, images, truth)
    phases: dict[str, Any] = {}
    reacq_within = 0
    detected = True
    for name, _n, visible in SCRIPT:
        fr = [f for f, lab in zip(frames, labels, strict=True) if lab == name]
        states = [f.state.value for f in fr]
        first_lost = next((k for k, f in enumerate(fr) if f.state is TrackState.LOST), None)
        first_pose = next((k for k, f in enumerate(fr) if f.pose is not None), None)
        phases[name] = {"frames": len(fr), "states": states, "first_lost": first_lost,
                        "first_pose": first_pose, "reasons": sorted({f.reason for f in fr if f.reason})}
        if not visible:
            detected = detected and all(f.state is TrackState.LOST for f in fr)
        elif name != "visible":
            reacq_within = max(reacq_within, first_pose if first_pose is not None else len(fr))
    summary = summarise_errors(frames)
    return {"object": object_id, "seed": int(seed), "width": int(width), "height": int(height),
            "rate_hz": float(rate_hz), "phases": phases, "loss_detected": detected,
            "reacquired_within": int(reacq_within), **summary}


# ---------------------------------------------------------------- datasets through the tracker
def tracked_episode(ep: Episode, frames: Sequence[FrameOutcome], *, min_fraction: float = 0.5) -> Episode | None:
    """``ep`` with its object poses replaced by the tracked ones at its stamps (15 Hz).

    The poses ``ep`` held (the simulator's, rendered with ``ground_truth=True``) become its
    exact poses, so predictions are scored against them.  Frames without a pose (lost) are
    filled by interpolation between tracked frames (held constant before the first and
    after the last); returns None when fewer than ``min_fraction`` of the episode's stamps
    have a tracked pose.
    """
    stamps = np.asarray(ep.stamps)
    tp: list[float] = []
    pp: list[FloatArray] = []
    qq: list[FloatArray] = []
    for f in frames:
        k = int(np.argmin(np.abs(stamps - f.stamp)))
        if f.pose is not None and abs(stamps[k] - f.stamp) < 1e-6:
            tp.append(float(stamps[k]))
            pp.append(f.pose[0])
            qq.append(f.pose[1])
    if len(tp) < max(2, math.ceil(min_fraction * stamps.shape[0])):
        return None
    t = np.asarray(tp)
    pos, quat = interpolate_poses(t, np.asarray(pp), np.asarray(qq), np.clip(stamps, t[0], t[-1]))
    params = {**ep.params, "ground_truth": False, "object_pose_source": "tracker",
              "tracked_fraction": len(tp) / stamps.shape[0]}
    return make_episode(ep.stamps, ep.finger_pos, ep.finger_quat, pos, quat, object_id=ep.object_id,
                        shape=ep.shape, kind=ep.kind, params=params, source=ep.source,
                        object_pos_exact=ep.truth_pos, object_quat_exact=ep.truth_quat)


def tracked_dataset(object_id: str, pushes: int, seed: int, *, width: int = 640, height: int = 480,
                    kind: str = "forward", jobs: int = 1, world: Any = None,
                    with_truth: bool = False) -> Any:
    """Simulated pushes whose object poses come from the tracker on rendered frames (15 Hz).

    The pushes are those of ``rig_sim.dataset.simulate_pushes(object_id, kind, pushes, seed,
    ground_truth=True)``; only the object poses differ.  Episodes where the tracker had a
    pose in fewer than half the frames are dropped.

    Returns
    -------
    list of Episode, or with ``with_truth`` a pair ``(tracked, ground_truth)`` of equally
    long lists (the same pushes).
    """
    rate = record_rate(world)
    _check_args(object_id, pushes, width, height, rate)
    w = rig_world(width, height, rate, world)
    tracked: list[Episode] = []
    truth: list[Episode] = []
    for res in rendered_pushes(object_id, pushes, seed, w, kind, jobs):
        tracker = rig_tracker(object_id, w, shape=res.episode.shape)
        fr = track_sequence(tracker, res.images, [None] * len(res.images))
        ep = tracked_episode(res.episode, fr)
        if ep is not None:
            tracked.append(ep)
            truth.append(res.episode)
    return (tracked, truth) if with_truth else tracked


def record_rate(world: Any = None) -> float:
    """The record rate of ``world`` (default world): 15 Hz in the paper's protocol."""
    from rig_sim.world import load_world

    w = world if world is not None else load_world()
    return float(w.protocol.record_hz)
