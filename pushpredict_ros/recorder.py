"""Node ``recorder``: cut the finger and object pose streams into push episodes.

Subscribes to the finger and object poses (topic names are parameters: the tracker's object
topic on the real rig, the fake rig's ground truth by default) and to the arm driver's
``/pushpredict/push_event``. Between a push's ``start`` and ``end`` events it keeps the samples;
at the end (once both streams have passed the end stamp, or after ``settle_timeout`` s) it
resamples them at ``rate`` Hz (15) onto ``t_start + k / rate``, publishes the episode
(PushEpisode, reliable) on ``/pushpredict/episodes`` and writes it to the dataset folder.

With ``object_pose_exact_topic`` set (the fake rig behind the tracker: the arm driver's
true object pose), that stream is resampled the same way into the episode's exact object
poses (``/pushpredict/object_pose_exact`` in the bag), so ``evaluate`` scores against it; a
push it does not cover is recorded with observed poses only (and a warning).  Empty (the
default, and on the real rig): observed poses only.

Dataset folder: one small MCAP bag per episode, ``episode_NNNNNN.mcap``, each written under a
temporary name and renamed when complete (:class:`pushpredict_data.bags.BagWriter`), so killing the
node never damages earlier episodes. The format is owned by :mod:`pushpredict_data.dataset`, whose
:func:`~pushpredict_data.dataset.read_dataset` reads such a folder (or one bag).
"""

from __future__ import annotations

import bisect
import json
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseStamped
from pushpredict_interfaces.msg import PushEpisode
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_msgs.msg import String

from pushpredict_core.episode import PUSH_KINDS, Episode, interpolate_poses, make_episode
from pushpredict_core.errors import PushPredictError, ValidationError
from pushpredict_core.push import RECORD_HZ
from pushpredict_core.shapes import Shape, default_shape, shape_from_dict
from pushpredict_data.bags import BagWriter
from pushpredict_data.dataset import episode_path, next_index
from pushpredict_ros import common as C
from pushpredict_ros.conversions import episode_msg, pose_arrays, stamp_to_sec
from pushpredict_ros.params import NodeConfig, check_number, declare_config, setting, watch_config

#: A stamp this much (s) before the newest one means the publisher restarted with an earlier
#: clock (e.g. a restarted fake arm, whose simulated clock had run ahead of the wall clock).
CLOCK_RESTART_S = 1.0


@dataclass
class _Stream:
    """Time-ordered pose samples of one topic (a bounded buffer)."""

    maxlen: int
    stamps: deque[float] = field(default_factory=deque)
    rows: deque[np.ndarray] = field(default_factory=deque)
    restarts: int = 0

    def add(self, t: float, row: np.ndarray) -> None:
        if self.stamps and t <= self.stamps[-1]:
            if self.stamps[-1] - t <= CLOCK_RESTART_S:
                return  # duplicate or out of order: keep the stream strictly increasing
            # the source's clock started again earlier: its new samples replace the old ones
            self.stamps.clear()
            self.rows.clear()
            self.restarts += 1
        self.stamps.append(t)
        self.rows.append(row)
        while len(self.stamps) > self.maxlen:
            self.stamps.popleft()
            self.rows.popleft()

    def latest(self) -> float:
        return self.stamps[-1] if self.stamps else -np.inf

    def window(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Samples covering ``[t0, t1]``: one before ``t0`` and one after ``t1`` included."""
        ts = list(self.stamps)
        i = max(0, bisect.bisect_right(ts, t0) - 1)
        j = min(len(ts), bisect.bisect_left(ts, t1) + 1)
        rows = list(self.rows)[i:j]
        return np.array(ts[i:j]), np.array(rows).reshape(-1, 7)


def cut_episode(
    finger: tuple[np.ndarray, np.ndarray],
    obj: tuple[np.ndarray, np.ndarray],
    t0: float,
    t1: float,
    rate: float,
    *,
    object_id: str,
    shape: Shape,
    kind: str,
    params: dict[str, Any],
    source: str,
    exact: tuple[np.ndarray, np.ndarray] | None = None,
) -> Episode:
    """Resample the finger and object samples onto ``t0 + k / rate`` within ``[t0, t1]``.

    ``finger``/``obj`` (and the optional ``exact`` object poses) are (stamps ``(N,)``, rows
    ``(N, 7)`` = xyz + quaternion xyzw) in the table frame. Raises :class:`ValidationError`
    if a stream does not cover ``[t0, t1]``.
    """
    n = int(np.floor((t1 - t0) * rate + 1e-6))
    grid = t0 + np.arange(n + 1) / rate
    out = []
    streams = [("finger", finger), ("object", obj)] + ([("exact object", exact)] if exact is not None else [])
    for name, (ts, rows) in streams:
        if ts.size < 2 or ts[0] > t0 + 0.5 / rate or ts[-1] < grid[-1] - 0.5 / rate:
            span = f"{ts[0]:.3f}..{ts[-1]:.3f}" if ts.size else "nothing"
            raise ValidationError(
                f"recorder: {name} poses cover {span}, the push {t0:.3f}..{t1:.3f} s"
            )
        g = np.clip(grid, ts[0], ts[-1])
        q = rows[:, 3:7] / np.linalg.norm(rows[:, 3:7], axis=1, keepdims=True)
        out.append(interpolate_poses(ts, rows[:, :3], q, g))
    (fp, fq), (op, oq) = out[:2]
    xp, xq = out[2] if exact is not None else (None, None)
    return make_episode(
        np.arange(n + 1) / rate,
        fp,
        fq,
        op,
        oq,
        object_id=object_id,
        shape=shape,
        kind=kind,
        params={**params, "rate_hz": rate, "t_start": t0},
        source=source,
        object_pos_exact=xp,
        object_quat_exact=xq,
    )


@dataclass(frozen=True)
class RecorderConfig(NodeConfig):
    """The recorder's parameters (``runtime`` ones may change while it runs)."""

    dataset_dir: str = setting("out/ros/dataset", "folder of episode_NNNNNN.mcap bags")
    rate: float = setting(RECORD_HZ, "Hz: episode sample rate")
    finger_pose_topic: str = setting(C.FINGER_POSE, "input topic, finger tip PoseStamped (table)")
    object_pose_topic: str = setting(
        C.OBJECT_POSE, "input topic, object PoseStamped (table): tracker or fake ground truth"
    )
    object_pose_exact_topic: str = setting(
        "", "optional input topic, the exact object PoseStamped (table) of a simulated rig; empty: none"
    )
    event_topic: str = setting(C.PUSH_EVENT, "input topic, the arm driver's push events")
    episode_topic: str = setting(C.EPISODES, "output topic, PushEpisode")
    object_id: str = setting("", "object id when the push event names none", runtime=True)
    kind: str = setting("unknown", "episode kind (forward, backward, down, real, unknown)", runtime=True)
    source: str = setting("ros", "episode source label", runtime=True)
    # > Fast DDS's default heartbeat period (3 s): a reliable sample lost at the end of a burst
    # (the last poses of a fast push) is repaired only after the next heartbeat, and the reader
    # delivers nothing newer until then (2 s refused such pushes on a loaded machine).
    settle_timeout: float = setting(5.0, "s to wait for both pose streams to pass a push's end", runtime=True)
    buffer_seconds: float = setting(300.0, "s of pose samples kept")

    def check(self) -> RecorderConfig:
        check_number("rate", self.rate, 0.0, 1000.0, lo_open=True)
        if self.kind not in PUSH_KINDS:
            raise ValidationError(f"kind: '{self.kind}' unknown (expected one of {PUSH_KINDS})")
        check_number("settle_timeout", self.settle_timeout, 0.0, 600.0, lo_open=True)
        check_number("buffer_seconds", self.buffer_seconds, 0.0, 3600.0, lo_open=True)
        if not self.dataset_dir:
            raise ValidationError("dataset_dir: must name a folder")
        return self


class Recorder(Node):
    """The recorder node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("recorder", **kwargs)
        self.config = declare_config(self, RecorderConfig)
        cfg = self.config
        watch_config(self, lambda: self.config, self._apply)
        self.folder = Path(cfg.dataset_dir)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._index = next_index(self.folder)
        maxlen = int(cfg.buffer_seconds * 400)
        self._finger = _Stream(maxlen)
        self._object = _Stream(maxlen)
        exact_topic = cfg.object_pose_exact_topic
        self._exact = _Stream(maxlen) if exact_topic else None
        self._lock = threading.Lock()
        self._open: dict[str, dict[str, Any]] = {}
        self._pending: list[dict[str, Any]] = []
        self.recorded = 0
        group = MutuallyExclusiveCallbackGroup()  # one group: buffers and events stay ordered
        self.create_subscription(
            PoseStamped,
            cfg.finger_pose_topic,
            lambda m: self._on_pose(self._finger, m),
            C.STATE_QOS,
            callback_group=group,
        )
        self.create_subscription(
            PoseStamped,
            cfg.object_pose_topic,
            lambda m: self._on_pose(self._object, m),
            C.STATE_QOS,
            callback_group=group,
        )
        if self._exact is not None:
            exact = self._exact
            self.create_subscription(
                PoseStamped, exact_topic, lambda m: self._on_pose(exact, m), C.STATE_QOS, callback_group=group
            )
        self.create_subscription(
            String, cfg.event_topic, self._on_event, C.EVENT_QOS, callback_group=group
        )
        self.pub = self.create_publisher(PushEpisode, cfg.episode_topic, C.EPISODE_QOS)
        self.create_timer(0.05, self._finish_ready, callback_group=group)
        self.get_logger().info(f"recording to {self.folder} (next episode {self._index})")

    def _apply(self, cfg: RecorderConfig) -> None:
        """A checked run-time change of the parameters (:func:`watch_config`)."""
        self.config = cfg

    # what a push is recorded as, read at each episode (they may change at run time)
    @property
    def rate(self) -> float:
        return self.config.rate

    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def object_id(self) -> str:
        return self.config.object_id

    @property
    def source(self) -> str:
        return self.config.source

    @property
    def settle_timeout(self) -> float:
        return self.config.settle_timeout

    def _on_pose(self, stream: _Stream, msg: PoseStamped) -> None:
        if msg.header.frame_id not in (C.TABLE_FRAME, ""):
            self.get_logger().warning(
                f"pose in frame '{msg.header.frame_id}' ignored (expected 'table')",
                throttle_duration_sec=5.0,
            )
            return
        p, q = pose_arrays(msg.pose)
        restarts = stream.restarts
        t = stamp_to_sec(msg.header.stamp)
        stream.add(t, np.concatenate([p, q]))
        if stream.restarts != restarts:
            self.get_logger().warning(
                f"pose stamps went back to {t:.3f} s (publisher restarted?): earlier samples dropped"
            )

    def _on_event(self, msg: String) -> None:
        try:
            ev = json.loads(msg.data)
            kind, push_id, t = ev["event"], str(ev["push_id"]), float(ev["t"])
        except (ValueError, KeyError, TypeError):
            self.get_logger().warning(f"malformed push event ignored: {msg.data[:80]!r}")
            return
        if kind == "start":
            self._open[push_id] = {**ev, "t_start": t}
        elif kind == "end":
            start = self._open.pop(push_id, None)
            if start is None:
                self.get_logger().warning(f"end of push {push_id} without its start: not recorded")
                return
            if not ev.get("completed", False):
                self.get_logger().info(
                    f"push {push_id} did not complete ({ev.get('reason', '')}): not recorded"
                )
                return
            self._pending.append(
                {**start, "t_end": t, "deadline": time.monotonic() + self.settle_timeout}
            )

    def _finish_ready(self) -> None:
        while self._pending:
            job = self._pending[0]
            streams = [self._finger, self._object] + ([self._exact] if self._exact is not None else [])
            ready = min(s.latest() for s in streams) >= job["t_end"]
            if not ready and time.monotonic() < job["deadline"]:
                return
            self._pending.pop(0)
            try:
                self._finish(job)
            except PushPredictError as exc:
                self.get_logger().error(f"push {job['push_id']}: not recorded: {exc}")

    def _shape(self, job: dict[str, Any]) -> tuple[str, Shape]:
        object_id = str(job.get("object_id") or self.object_id)
        if not object_id:
            raise ValidationError("no object id: set the recorder's object_id parameter")
        shape = job.get("shape")
        return object_id, (
            shape_from_dict(shape) if isinstance(shape, dict) else default_shape(object_id)
        )

    def _finish(self, job: dict[str, Any]) -> None:
        t0, t1 = float(job["t_start"]), float(job["t_end"])
        object_id, shape = self._shape(job)
        index = self._index
        params = {
            **dict(job.get("params") or {}),
            "episode_index": index,
            "push_id": job["push_id"],
        }
        def cut(exact: tuple[np.ndarray, np.ndarray] | None) -> Episode:
            return cut_episode(
                self._finger.window(t0, t1),
                self._object.window(t0, t1),
                t0,
                t1,
                self.rate,
                object_id=object_id,
                shape=shape,
                kind=self.kind,
                params=params,
                source=self.source,
                exact=exact,
            )

        ep = cut(None)  # raises if the observed streams do not cover the push
        if self._exact is not None:
            try:
                ep = cut(self._exact.window(t0, t1))
            except ValidationError as exc:
                self.get_logger().warning(f"push {job['push_id']}: recorded without exact poses: {exc}")
        path = episode_path(self.folder, index)
        with BagWriter(path) as w:
            w.write_episode(ep)
        self._index += 1
        self.recorded += 1
        self.pub.publish(episode_msg(ep, episode_id=str(job["push_id"])))
        self.get_logger().info(
            f"episode {index} ({ep.n_steps} steps, push {job['push_id']}) -> {path}"
        )


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``python -m pushpredict_ros.recorder [--ros-args ...]``."""
    return C.run_node(Recorder, argv, threads=2)


if __name__ == "__main__":
    raise SystemExit(main())
