"""Push datasets as rosbag2 (MCAP by default; sqlite3 bags are read too).

The schema is documented in ``docs/bags.md``; the topic names are
:mod:`pushpredict_data.names`'.  Written and read with the
pure-Python ``rosbags`` library, so no ROS installation is needed.

Topics
------
``/pushpredict/episode``      std_msgs/msg/String, JSON markers ``start`` / ``end``
``/pushpredict/finger_pose``  geometry_msgs/msg/PoseStamped, frame ``table``
``/pushpredict/object_pose``  geometry_msgs/msg/PoseStamped, frame ``table`` (observed)
``/pushpredict/object_pose_exact``  geometry_msgs/msg/PoseStamped, frame ``table``
                              (optional: exact poses of simulated data)
``/joint_states``             sensor_msgs/msg/JointState (optional)
``/camera/image_raw``         sensor_msgs/msg/Image, rgb8 (optional)
``/camera/camera_info``       sensor_msgs/msg/CameraInfo (optional)

Output files are written under a temporary name in the target's folder and
renamed when complete, so an interrupted write never leaves a half bag.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pushpredict_core.episode import Episode, interpolate_poses, make_episode
from pushpredict_core.errors import BagError, PushPredictError, ValidationError
from pushpredict_core.shapes import shape_from_dict
from pushpredict_data.names import (
    CAMERA_IMAGE,
    CAMERA_INFO,
    EPISODE_MARKER,
    FINGER_POSE,
    JOINT_STATES,
    OBJECT_POSE,
    OBJECT_POSE_EXACT,
    TABLE_FRAME,
)
from pushpredict_data.outputs import is_bag_folder

SCHEMA_VERSION = 1
EPISODE_GAP_S = 1.0

_TYPES = {
    EPISODE_MARKER: "std_msgs/msg/String",
    FINGER_POSE: "geometry_msgs/msg/PoseStamped",
    OBJECT_POSE: "geometry_msgs/msg/PoseStamped",
    OBJECT_POSE_EXACT: "geometry_msgs/msg/PoseStamped",
    JOINT_STATES: "sensor_msgs/msg/JointState",
    CAMERA_IMAGE: "sensor_msgs/msg/Image",
    CAMERA_INFO: "sensor_msgs/msg/CameraInfo",
}


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _ns(t: float) -> int:
    return round(t * 1e9)


def _time_msg(ts: Any, t: float) -> Any:
    ns = _ns(t)
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _to_sec(stamp: Any) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


class BagWriter:
    """Write episodes (and optional joint states and camera frames) to a bag.

    ``path`` ending in ``.mcap`` gives a single MCAP file; any other path gives
    a rosbag2 directory (MCAP storage, or sqlite3 with ``storage="sqlite3"``).
    The result appears at ``path`` only when :meth:`close` succeeds.

    Episodes whose stamps overlap earlier ones are shifted in bag time; the
    shift is stored in the start marker and undone when reading.
    """

    def __init__(self, path: str | Path, *, storage: str = "mcap", overwrite: bool = True) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise BagError(f"{self.path}: already exists")
        if not self.path.parent.exists():
            raise BagError(f"{self.path.parent}: output folder does not exist")
        if self.path.is_dir() and (self.path.suffix == ".mcap" or not is_bag_folder(self.path)):
            raise BagError(f"{self.path}: an existing folder that is not a bag; not replacing it")
        self._single = self.path.suffix == ".mcap" and storage == "mcap"
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._ts = _typestore()  # before the temporary folder: it can take a while on a busy machine
        tmp: Path | None = None
        try:  # a signal (SIGTERM -> exception) while the writer opens leaves no temporary folder behind
            tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=self.path.parent))
            self._tmpdir = tmp
            self._bagdir = tmp / (self.path.stem if self._single else self.path.name)
            self._writer = Writer(self._bagdir, version=9, storage_plugin=plugin)
            self._writer.open()
        except BaseException:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._conns: dict[str, Any] = {}
        self._next_free = -np.inf
        self._n_episodes = 0
        self._closed = False

    def _conn(self, topic: str) -> Any:
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, _TYPES[topic], typestore=self._ts)
        return self._conns[topic]

    def _write(self, topic: str, t: float, msg: Any) -> None:
        self._writer.write(self._conn(topic), _ns(t), self._ts.serialize_cdr(msg, _TYPES[topic]))

    def _pose_msg(self, t: float, p: NDArray[np.float64], q: NDArray[np.float64]) -> Any:
        T = self._ts.types
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        )
        header = T["std_msgs/msg/Header"](stamp=_time_msg(self._ts, t), frame_id=TABLE_FRAME)
        return T["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)

    def write_episode(self, ep: Episode) -> float:
        """Append one episode (its exact object poses too, if it has them); returns the time shift applied (s)."""
        shift = 0.0
        if ep.stamps[0] <= self._next_free:
            shift = float(self._next_free - ep.stamps[0] + EPISODE_GAP_S)
        idx = self._n_episodes
        String = self._ts.types["std_msgs/msg/String"]
        start = {
            "event": "start",
            "schema": SCHEMA_VERSION,
            "episode": idx,
            "object_id": ep.object_id,
            "shape": ep.shape.to_dict(),
            "kind": ep.kind,
            "params": ep.params,
            "source": ep.source,
            "frame_id": TABLE_FRAME,
            "steps": ep.n_steps,
            "time_shift": shift,
        }
        t0 = float(ep.stamps[0]) + shift
        self._write(EPISODE_MARKER, t0, String(data=json.dumps(start)))
        for k, t in enumerate(ep.stamps):
            ts = float(t) + shift
            self._write(FINGER_POSE, ts, self._pose_msg(ts, ep.finger_pos[k], ep.finger_quat[k]))
            self._write(OBJECT_POSE, ts, self._pose_msg(ts, ep.object_pos[k], ep.object_quat[k]))
            if ep.object_pos_exact is not None and ep.object_quat_exact is not None:
                msg = self._pose_msg(ts, ep.object_pos_exact[k], ep.object_quat_exact[k])
                self._write(OBJECT_POSE_EXACT, ts, msg)
        t1 = float(ep.stamps[-1]) + shift
        self._write(EPISODE_MARKER, t1, String(data=json.dumps({"event": "end", "episode": idx, "steps": ep.n_steps})))
        self._next_free = t1
        self._n_episodes += 1
        return shift

    def write_joint_state(
        self, t: float, names: Sequence[str], position: Sequence[float], velocity: Sequence[float] = ()
    ) -> None:
        T = self._ts.types
        header = T["std_msgs/msg/Header"](stamp=_time_msg(self._ts, t), frame_id="")
        msg = T["sensor_msgs/msg/JointState"](
            header=header,
            name=list(names),
            position=np.asarray(position, dtype=np.float64),
            velocity=np.asarray(velocity, dtype=np.float64),
            effort=np.zeros(0),
        )
        self._write(JOINT_STATES, t, msg)

    def write_image(self, t: float, rgb: NDArray[np.uint8], frame_id: str = "camera") -> None:
        T = self._ts.types
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValidationError("write_image: expected an (H, W, 3) uint8 RGB image")
        h, w = rgb.shape[:2]
        header = T["std_msgs/msg/Header"](stamp=_time_msg(self._ts, t), frame_id=frame_id)
        msg = T["sensor_msgs/msg/Image"](
            header=header,
            height=h,
            width=w,
            encoding="rgb8",
            is_bigendian=0,
            step=3 * w,
            data=np.ascontiguousarray(rgb).reshape(-1),
        )
        self._write(CAMERA_IMAGE, t, msg)

    def write_camera_info(
        self, t: float, k: NDArray[np.float64], width: int, height: int, frame_id: str = "camera"
    ) -> None:
        T = self._ts.types
        kk = np.asarray(k, dtype=np.float64).reshape(3, 3)
        p = np.zeros((3, 4))
        p[:, :3] = kk
        header = T["std_msgs/msg/Header"](stamp=_time_msg(self._ts, t), frame_id=frame_id)
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = T["sensor_msgs/msg/CameraInfo"](
            header=header,
            height=height,
            width=width,
            distortion_model="plumb_bob",
            d=np.zeros(5),
            k=kk.reshape(-1),
            r=np.eye(3).reshape(-1),
            p=p.reshape(-1),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )
        self._write(CAMERA_INFO, t, msg)

    def close(self) -> None:
        """Finish the bag and move it into place (atomic rename)."""
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        if self._single:
            src = self._bagdir / f"{self._bagdir.name}.mcap"
            os.replace(src, self.path)
        else:
            if self.path.is_dir() and not is_bag_folder(self.path):  # changed while writing
                shutil.rmtree(self._tmpdir, ignore_errors=True)
                raise BagError(f"{self.path}: no longer a bag folder; not replacing it")
            if self.path.exists():
                shutil.rmtree(self.path) if self.path.is_dir() else self.path.unlink()
            os.replace(self._bagdir, self.path)
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def abort(self) -> None:
        """Discard everything written so far."""
        if not self._closed:
            self._closed = True
            try:
                self._writer.close()
            except Exception:
                pass
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        if et is None:
            self.close()
        else:
            self.abort()


def write_episodes(path: str | Path, episodes: Iterable[Episode], *, storage: str = "mcap") -> int:
    """Write episodes to a new bag at ``path``; returns how many were written."""
    n = 0
    with BagWriter(path, storage=storage) as w:
        for ep in episodes:
            w.write_episode(ep)
            n += 1
    return n


# ---------------------------------------------------------------- reading
@dataclass
class _Partial:
    meta: dict[str, Any]
    finger: list[tuple[float, list[float]]] = field(default_factory=list)
    obj: list[tuple[float, list[float]]] = field(default_factory=list)
    exact: list[tuple[float, list[float]]] = field(default_factory=list)
    ended: bool = False


def _pose_row(msg: Any) -> list[float]:
    p, q = msg.pose.position, msg.pose.orientation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def _open_reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated classes
        raise BagError(f"{path}: not a readable rosbag2 bag ({type(exc).__name__}: {exc})") from exc
    return reader


def read_episodes(path: str | Path, *, known_objects: set[str] | None = None, min_steps: int = 2) -> list[Episode]:
    """Read all complete episodes of a bag, in order.

    Raises :class:`BagError` for a missing, malformed or truncated bag, a bag
    without the episode topic, or an episode without poses; validation errors
    of an episode's contents name the episode.  Episodes with samples on
    ``/pushpredict/object_pose_exact`` get exact object poses (at the episode's
    stamps); the others (real data, older bags) have none.
    """
    p = Path(path)
    reader = _open_reader(p)
    partial: dict[int, _Partial] = {}
    order: list[int] = []
    current: int | None = None
    try:
        topics = {c.topic for c in reader.connections}
        if EPISODE_MARKER not in topics:
            raise BagError(f"{p}: no '{EPISODE_MARKER}' topic: not a pushpredict dataset")
        wanted = (EPISODE_MARKER, FINGER_POSE, OBJECT_POSE, OBJECT_POSE_EXACT)
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == EPISODE_MARKER:
                try:
                    marker = json.loads(msg.data)
                    event, idx = marker["event"], int(marker["episode"])
                except (ValueError, KeyError, TypeError) as exc:
                    raise BagError(f"{p}: malformed episode marker {msg.data[:80]!r}") from exc
                if event == "start":
                    partial[idx] = _Partial(marker)
                    order.append(idx)
                    current = idx
                elif event == "end" and idx in partial:
                    partial[idx].ended = True
                    current = None
                continue
            if current is None:
                continue
            shift = float(partial[current].meta.get("time_shift", 0.0))
            row = (_to_sec(msg.header.stamp) - shift, _pose_row(msg))
            if msg.header.frame_id not in (TABLE_FRAME, ""):
                raise BagError(
                    f"{p}: episode {current}: pose in frame '{msg.header.frame_id}', expected '{TABLE_FRAME}'"
                )
            streams = {FINGER_POSE: partial[current].finger, OBJECT_POSE: partial[current].obj}
            streams.get(conn.topic, partial[current].exact).append(row)
    except BagError:
        raise
    except Exception as exc:
        raise BagError(f"{p}: truncated or corrupt bag ({type(exc).__name__}: {exc})") from exc
    finally:
        try:
            reader.close()
        except Exception:
            pass
    episodes = []
    for idx in order:
        part = partial[idx]
        if not part.ended:
            continue  # recording stopped mid-push: skip the incomplete episode
        episodes.append(_assemble(p, idx, part, known_objects, min_steps))
    return episodes


def _assemble(path: Path, idx: int, part: _Partial, known: set[str] | None, min_steps: int) -> Episode:
    meta = part.meta
    if not part.finger or not part.obj:
        raise BagError(f"{path}: episode {idx} has no finger or object poses")
    f = np.array([[t, *r] for t, r in part.finger], dtype=float)
    o = np.array([[t, *r] for t, r in part.obj], dtype=float)
    try:
        shape = shape_from_dict(meta["shape"])
        if f.shape == o.shape and np.array_equal(f[:, 0], o[:, 0]):
            stamps, op, oq = f[:, 0], o[:, 1:4], o[:, 4:8]
        else:
            # Unsynchronised streams: take the object at the finger stamps.
            lo, hi = max(f[0, 0], o[0, 0]), min(f[-1, 0], o[-1, 0])
            f = f[(f[:, 0] >= lo) & (f[:, 0] <= hi)]
            stamps = f[:, 0]
            op, oq = interpolate_poses(o[:, 0], o[:, 1:4], _unit(o[:, 4:8]), stamps)
        xp, xq = _exact_at(part, stamps)
        return make_episode(
            stamps,
            f[:, 1:4],
            _unit(f[:, 4:8]),
            op,
            _unit(oq),
            object_id=str(meta["object_id"]),
            shape=shape,
            kind=str(meta.get("kind", "unknown")),
            params=dict(meta.get("params", {})),
            source=str(meta.get("source", "")),
            min_steps=min_steps,
            object_pos_exact=xp,
            object_quat_exact=xq,
        )
    except (KeyError, TypeError) as exc:
        raise BagError(f"{path}: episode {idx}: incomplete metadata ({exc})") from exc
    except PushPredictError as exc:
        if known is not None and meta.get("object_id") not in known:
            raise
        raise type(exc)(f"{path}: episode {idx}: {exc}") from exc


def _exact_at(
    part: _Partial, stamps: NDArray[np.float64]
) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
    """The episode's exact object poses (N, 3), (N, 4) at ``stamps`` (N,), or (None, None) without any."""
    if not part.exact:
        return None, None
    x = np.array([[t, *r] for t, r in part.exact], dtype=float)
    if x.shape[0] == stamps.shape[0] and np.array_equal(x[:, 0], stamps):
        return x[:, 1:4], _unit(x[:, 4:8])
    if x.shape[0] < 2 or x[0, 0] > stamps[0] + 1e-9 or x[-1, 0] < stamps[-1] - 1e-9:
        raise ValidationError(
            f"exact object poses cover {x[0, 0]:.3f}..{x[-1, 0]:.3f} s, the episode {stamps[0]:.3f}..{stamps[-1]:.3f} s"
        )
    return interpolate_poses(x[:, 0], x[:, 1:4], _unit(x[:, 4:8]), stamps)


def _unit(q: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.linalg.norm(q, axis=1, keepdims=True)
    bad = ~np.isfinite(n[:, 0]) | (np.abs(n[:, 0] - 1.0) > 1e-3)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValidationError(f"orientation at sample {i} is not a unit quaternion (norm {n[i, 0]:.4g})")
    return np.where(np.abs(n - 1.0) > 1e-12, q / n, q)


def read_all(paths: Sequence[str | Path]) -> list[Episode]:
    """Episodes of several bags, concatenated."""
    eps: list[Episode] = []
    for p in paths:
        eps.extend(read_episodes(p))
    return eps


def bag_info(path: str | Path) -> dict[str, Any]:
    """Summary of a dataset: episodes, objects, kinds, sources, simulation engines, steps, rates, duration, topics.

    ``engines`` counts the simulated episodes per physics engine (``params["engine"]``;
    ``rig_sim`` episodes without it are PyBullet); real recordings are not counted there.
    """
    p = Path(path)
    eps = read_episodes(p)
    reader = _open_reader(p)
    try:
        topics = {c.topic: {"type": c.msgtype, "messages": c.msgcount} for c in reader.connections}
        duration = reader.duration * 1e-9
    finally:
        reader.close()
    steps = [e.n_steps for e in eps]
    rates = [e.n_steps / e.duration for e in eps if e.duration > 0]
    objects: dict[str, int] = {}
    kinds: dict[str, int] = {}
    sources: dict[str, int] = {}
    engines: dict[str, int] = {}
    for e in eps:
        objects[e.object_id] = objects.get(e.object_id, 0) + 1
        kinds[e.kind] = kinds.get(e.kind, 0) + 1
        sources[e.source] = sources.get(e.source, 0) + 1
        # simulated episodes name their physics engine; rig bags written before it was recorded are PyBullet
        engine = e.params.get("engine", "pybullet" if e.source == "rig_sim" else None)
        if engine is not None:
            engines[str(engine)] = engines.get(str(engine), 0) + 1
    return {
        "path": str(p),
        "episodes": len(eps),
        "objects": objects,
        "kinds": kinds,
        "exact_poses": sum(e.has_exact for e in eps),
        "sources": sources,
        "engines": engines,
        "steps": {
            "total": int(sum(steps)),
            "min": min(steps, default=0),
            "max": max(steps, default=0),
            "median": float(np.median(steps)) if steps else 0.0,
        },
        "rate_hz": {
            "min": min(rates, default=0.0),
            "max": max(rates, default=0.0),
            "median": float(np.median(rates)) if rates else 0.0,
        },
        "episode_duration_s": {"total": float(sum(e.duration for e in eps))},
        "duration_s": duration,
        "topics": topics,
    }
