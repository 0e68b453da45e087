"""Translate between ROS messages and pushpredict's core types (numpy arrays, episodes).

Frames: every pose here is in the table frame (``frame_id`` ``table``, z = 0 on the table
surface), positions in metres, quaternions ``(x, y, z, w)``. No maths beyond unpacking. A straight
push's finger trajectory (what the arm driver executes and the predictor predicts) is defined once,
in :mod:`pushpredict_core.push`; :data:`RECORD_HZ`, :data:`STILL_S`, :class:`StraightPush` and
:func:`planned_finger_path` are re-exported from there.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from nav_msgs.msg import Path
from numpy.typing import ArrayLike, NDArray
from pushpredict_interfaces.msg import PushEpisode, PushParameters
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from pushpredict_core.episode import Episode, make_episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.metrics import transform_points
from pushpredict_core.push import RECORD_HZ as RECORD_HZ
from pushpredict_core.push import STILL_S, StraightPush
from pushpredict_core.push import planned_finger_path as planned_finger_path
from pushpredict_core.shapes import Shape, shape_from_json
from pushpredict_data.names import TABLE_FRAME

FloatArray = NDArray[np.float64]


# ---------------------------------------------------------------- time
def sec_to_stamp(t: float) -> Time:
    """``builtin_interfaces/Time`` of ``t`` seconds (rounded to the nanosecond)."""
    ns = round(float(t) * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_to_sec(stamp: Any) -> float:
    """Seconds of a ``builtin_interfaces/Time``."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


# ---------------------------------------------------------------- poses
def pose_msg(p: ArrayLike, q: ArrayLike) -> Pose:
    """``geometry_msgs/Pose`` from a position ``(3,)`` and a quaternion ``(4,)`` xyzw."""
    pa = np.asarray(p, dtype=float)
    qa = np.asarray(q, dtype=float)
    return Pose(
        position=Point(x=float(pa[0]), y=float(pa[1]), z=float(pa[2])),
        orientation=Quaternion(x=float(qa[0]), y=float(qa[1]), z=float(qa[2]), w=float(qa[3])),
    )


def pose_stamped(p: ArrayLike, q: ArrayLike, t: float, frame_id: str = TABLE_FRAME) -> PoseStamped:
    """``geometry_msgs/PoseStamped`` at time ``t`` (s) in ``frame_id``."""
    return PoseStamped(header=Header(stamp=sec_to_stamp(t), frame_id=frame_id), pose=pose_msg(p, q))


def pose_arrays(pose: Pose) -> tuple[FloatArray, FloatArray]:
    """Position ``(3,)`` and quaternion ``(4,)`` xyzw of a ``geometry_msgs/Pose``."""
    a, b = pose.position, pose.orientation
    return np.array([a.x, a.y, a.z], dtype=float), np.array([b.x, b.y, b.z, b.w], dtype=float)


def point_array(p: Any) -> FloatArray:
    """``(3,)`` of a ``geometry_msgs/Point`` or ``Vector3``."""
    return np.array([p.x, p.y, p.z], dtype=float)


def path_msg(
    pos: ArrayLike, quat: ArrayLike, stamps: ArrayLike, frame_id: str = TABLE_FRAME
) -> Path:
    """``nav_msgs/Path`` of poses ``(N, 3)``, ``(N, 4)`` at ``stamps`` ``(N,)`` s."""
    pa = np.asarray(pos, dtype=float)
    qa = np.asarray(quat, dtype=float)
    ts = np.asarray(stamps, dtype=float)
    path = Path(header=Header(stamp=sec_to_stamp(ts[0]) if ts.size else Time(), frame_id=frame_id))
    path.poses = [pose_stamped(pa[i], qa[i], ts[i], frame_id) for i in range(pa.shape[0])]
    return path


@dataclass(frozen=True)
class PathArrays:
    """A ``nav_msgs/Path`` unpacked: stamps ``(N,)`` s, positions ``(N, 3)``, quats ``(N, 4)``."""

    stamps: FloatArray
    pos: FloatArray
    quat: FloatArray
    frames: tuple[str, ...]


def path_arrays(path: Path) -> PathArrays:
    """Unpack a path; each pose's frame is its own ``frame_id`` or else the path's."""
    n = len(path.poses)
    stamps = np.empty(n)
    pos = np.empty((n, 3))
    quat = np.empty((n, 4))
    frames = []
    for i, ps in enumerate(path.poses):
        stamps[i] = stamp_to_sec(ps.header.stamp)
        pos[i], quat[i] = pose_arrays(ps.pose)
        frames.append(ps.header.frame_id or path.header.frame_id)
    return PathArrays(stamps, pos, quat, tuple(frames))


# ---------------------------------------------------------------- pushes
def push_from_parameters(msg: PushParameters, *, still: float = STILL_S) -> StraightPush:
    """Straight push of a ``PushParameters`` message (direction normalised here).

    Raises
    ------
    ValidationError
        If the direction is zero, the length or duration not positive, or a value not finite.
    """
    start = point_array(msg.start)
    d = point_array(msg.direction)
    values = np.concatenate([start, d, [msg.length, msg.duration]])
    if not np.all(np.isfinite(values)):
        raise ValidationError(
            "push: start, direction, length and duration must be finite (NaN or inf given)"
        )
    norm = float(np.linalg.norm(d))
    if norm < 1e-9:
        raise ValidationError("push.direction: must be non-zero")
    if not msg.length > 0:
        raise ValidationError(f"push.length: must be > 0 m, got {msg.length}")
    if not msg.duration > 0:
        raise ValidationError(f"push.duration: must be > 0 s, got {msg.duration}")
    return StraightPush(start, start + msg.length * d / norm, float(msg.duration), still)


def push_parameters(
    start: ArrayLike, end: ArrayLike, duration: float, kind: str = "straight"
) -> PushParameters:
    """``PushParameters`` of a straight push from ``start`` to ``end`` (table frame, m)."""
    s = np.asarray(start, dtype=float)
    e = np.asarray(end, dtype=float)
    d = e - s
    length = float(np.linalg.norm(d))
    msg = PushParameters(kind=kind, length=length, duration=float(duration))
    msg.start = Point(x=float(s[0]), y=float(s[1]), z=float(s[2]))
    u = d / length if length > 0 else d
    msg.direction.x, msg.direction.y, msg.direction.z = (float(v) for v in u)
    return msg


# ---------------------------------------------------------------- episodes
def episode_msg(ep: Episode, *, episode_id: str, frame_id: str = TABLE_FRAME) -> PushEpisode:
    """``PushEpisode`` message of an episode (poses in ``frame_id``)."""
    msg = PushEpisode(
        episode_id=episode_id,
        object_id=ep.object_id,
        shape_json=ep.shape.to_json(),
        kind=ep.kind,
        params_json=json.dumps(ep.params, sort_keys=True),
        source=ep.source,
        frame_id=frame_id,
    )
    msg.stamps = [sec_to_stamp(t) for t in ep.stamps]
    msg.finger_poses = [
        pose_msg(ep.finger_pos[i], ep.finger_quat[i]) for i in range(ep.stamps.shape[0])
    ]
    msg.object_poses = [
        pose_msg(ep.object_pos[i], ep.object_quat[i]) for i in range(ep.stamps.shape[0])
    ]
    return msg


def episode_from_msg(msg: PushEpisode) -> Episode:
    """Validated :class:`Episode` of a ``PushEpisode`` message.

    Raises
    ------
    ValidationError
        If the frame is not ``table``, the JSON fields are malformed or the poses invalid.
    """
    if msg.frame_id not in (TABLE_FRAME, ""):
        raise ValidationError(f"episode.frame_id: '{msg.frame_id}', expected '{TABLE_FRAME}'")
    try:
        params = json.loads(msg.params_json) if msg.params_json else {}
    except json.JSONDecodeError as exc:
        raise ValidationError(f"episode.params_json: invalid JSON ({exc.msg})") from exc
    n = len(msg.stamps)
    if len(msg.finger_poses) != n or len(msg.object_poses) != n:
        raise ValidationError(
            f"episode: {n} stamps but {len(msg.finger_poses)} finger and {len(msg.object_poses)} object poses"
        )
    stamps = np.array([stamp_to_sec(s) for s in msg.stamps], dtype=float)
    fp = np.empty((n, 3))
    fq = np.empty((n, 4))
    op = np.empty((n, 3))
    oq = np.empty((n, 4))
    for i in range(n):
        fp[i], fq[i] = pose_arrays(msg.finger_poses[i])
        op[i], oq[i] = pose_arrays(msg.object_poses[i])
    return make_episode(
        stamps,
        fp,
        fq,
        op,
        oq,
        object_id=msg.object_id,
        shape=shape_from_json(msg.shape_json),
        kind=msg.kind or "unknown",
        params=params,
        source=msg.source,
    )


# ---------------------------------------------------------------- markers
def outline_markers(
    shape: Shape,
    pos: ArrayLike,
    quat: ArrayLike,
    *,
    stamp: Time,
    frame_id: str = TABLE_FRAME,
    ns: str = "prediction",
    every: int = 15,
    color: Sequence[float] = (0.1, 0.6, 1.0, 0.8),
) -> MarkerArray:
    """Object outlines (``shape.edges()``) at every ``every``-th pose and the last one.

    ``pos`` ``(N, 3)``, ``quat`` ``(N, 4)`` are object poses in ``frame_id``. One LINE_LIST
    marker per drawn pose, ids ``0..``; a first DELETEALL marker clears older ones.
    """
    pa = np.asarray(pos, dtype=float)
    qa = np.asarray(quat, dtype=float)
    idx = sorted(set(range(0, pa.shape[0], max(1, every))) | {pa.shape[0] - 1})
    edges = shape.edges().reshape(-1, 3)
    world = transform_points(pa[idx], qa[idx], edges)  # (len(idx), 2E, 3), table frame
    out = MarkerArray()
    out.markers.append(
        Marker(header=Header(stamp=stamp, frame_id=frame_id), ns=ns, action=Marker.DELETEALL)
    )
    rgba = ColorRGBA(r=float(color[0]), g=float(color[1]), b=float(color[2]), a=float(color[3]))
    for j in range(len(idx)):
        m = Marker(
            header=Header(stamp=stamp, frame_id=frame_id),
            ns=ns,
            id=j,
            type=Marker.LINE_LIST,
            action=Marker.ADD,
        )
        m.pose.orientation.w = 1.0
        m.scale.x = 0.002
        m.color = rgba
        m.points = [Point(x=float(v[0]), y=float(v[1]), z=float(v[2])) for v in world[j]]
        out.markers.append(m)
    return out


def candidate_markers(
    pos: ArrayLike,
    goal_error: ArrayLike | None,
    *,
    stamp: Time,
    frame_id: str = TABLE_FRAME,
    ns: str = "candidates",
) -> MarkerArray:
    """Predicted object paths of candidate pushes ``(N, T+1, 3)`` as LINE_STRIP markers (ids ``0..N-1``
    after a DELETEALL), coloured by ``goal_error`` ``(N,)`` from green (smallest) to red (largest);
    without errors all blue."""
    pa = np.asarray(pos, dtype=float)
    out = MarkerArray()
    out.markers.append(
        Marker(header=Header(stamp=stamp, frame_id=frame_id), ns=ns, action=Marker.DELETEALL)
    )
    if goal_error is not None:
        e = np.asarray(goal_error, dtype=float)
        span = float(e.max() - e.min())
        t = (e - e.min()) / span if span > 0 else np.zeros_like(e)
    for i in range(pa.shape[0]):
        m = Marker(
            header=Header(stamp=stamp, frame_id=frame_id),
            ns=ns,
            id=i,
            type=Marker.LINE_STRIP,
            action=Marker.ADD,
        )
        m.pose.orientation.w = 1.0
        m.scale.x = 0.003
        if goal_error is None:
            m.color = ColorRGBA(r=0.1, g=0.6, b=1.0, a=0.8)
        else:
            m.color = ColorRGBA(r=float(t[i]), g=float(1.0 - t[i]), b=0.0, a=0.9)
        m.points = [Point(x=float(v[0]), y=float(v[1]), z=float(v[2])) for v in pa[i]]
        out.markers.append(m)
    return out
