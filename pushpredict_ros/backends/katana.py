"""Backend ``katana``: the real Katana arm (or its emulator) behind the ``arm_driver`` node.

An adapter of :class:`pushpredict_ros.katana.backend.KatanaBackend` (KNI protocol over TCP or
serial) to :class:`~pushpredict_ros.backends.base.ArmBackend`.

Frames: pushes come in the table frame (``z = 0`` on the table surface, m); the arm's base
frame ``katana_base_link`` sits at ``base_xyz`` in the table frame, turned by ``base_yaw`` about
z (default: at the table origin, as the rig_sim world's arm). The finger pose reported is the
finger-sphere centre with the table's orientation (the sphere is symmetric; same convention as
the ``fake`` backend's default ``tip_orientation="table"``).

A push (:meth:`ArmBackend.execute_line`) runs in four phases, all planned and checked before
anything moves (:meth:`KatanaArmBackend._check_joints`, called by ``check_line``):

1. *approach*: a minimum-jerk joint-space move from the current pose to the IK solution of the
   line start (skipped when already there); feedback progress runs from -1 towards 0 (below 0:
   before the push proper, so the driver's watchdog sees samples but no push starts);
2. *still* at the start for ``still`` s (progress 0.0 at its first sample: the push start);
3. the *line*: the finger-sphere centre on the straight line at the fixed approach ``pitch``,
   IK at knots every ``knot_dt`` s; constant speed except ``ramp_time`` s blends at both ends
   (a real arm cannot jump to speed); joint splines streamed by ``KatanaBackend``;
4. *still* at the end.

Every sample of the executed joint splines (10 ms) is checked with
:mod:`pushpredict_ros.katana.safety` (joint, joint velocity and acceleration limits, the
workspace box in the base frame, finger and link heights above the table) and the joint speed
limit ``Limits.max_joint_speed``; any breach refuses the push with the reason
(:class:`LimitError`), nothing is clipped. The approach is checked against the workspace box
enlarged to contain the pose it starts from (the arm may rest outside the box).

Faults: any protocol error, lost link, firmware error flag or motor time-out while moving
freezes every motor (``KatanaBackend``; best effort if the link is gone) and is raised as the
:class:`~pushpredict_ros.katana.errors.KatanaError` that caused it, within about 1 s (reply
time-out 0.15 s x 4 attempts + 0.25 s for the freeze). :meth:`stop` (stop service, action
cancel, the driver's watchdog) ends a motion at the next position reading (every
``poll_period`` = 20 ms) with a freeze.

Reconnection: a lost link (connection closed or reset, or no reply after the retries) is
closed; the next reading (the driver's idle state publishing, or a push's planning) opens it
again, at most once every ``reconnect_period`` s (1 s), and checks calibration as at start. So
after the emulator or a real arm's link drops and comes back, the driver serves pushes again
without a restart; until then pushes are refused with the link error.

Settings not passed to the constructor are read from environment variables (the ``arm_driver``
node does not declare Katana parameters; the launch YAML sets them with ``env:``):
``PUSHPREDICT_KATANA_URL``, ``PUSHPREDICT_KATANA_PITCH``, ``PUSHPREDICT_KATANA_BASE_XYZ``
(``x,y,z``), ``PUSHPREDICT_KATANA_BASE_YAW``, ``PUSHPREDICT_KATANA_REPLY_TIMEOUT``.
"""

from __future__ import annotations

import math
import os
import termios
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_ros.backends.base import (
    ArmBackend,
    FeedbackCallback,
    LimitError,
    Limits,
    MotionAborted,
    Sample,
    Trajectory,
)
from pushpredict_ros.katana.backend import KatanaBackend
from pushpredict_ros.katana.errors import (
    KatanaConnectionError,
    KatanaError,
    KatanaReplyTimeoutError,
    KinematicsError,
    SafetyError,
)
from pushpredict_ros.katana.kinematics import (
    KATANA_6M180_MOTORS,
    N_ARM_JOINTS,
    KatanaGeometry,
    counts_to_angles,
    forward_kinematics,
    inverse_kinematics,
)
from pushpredict_ros.katana.safety import SafetyLimits, check_samples

FloatArray = NDArray[np.float64]
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
ENV_PREFIX = "PUSHPREDICT_KATANA_"
DEFAULT_URL = "tcp://192.168.1.1:5566"
DEFAULT_PITCH = -1.0


def _env(name: str, env: Mapping[str, str]) -> str | None:
    value = env.get(ENV_PREFIX + name, "").strip()
    return value or None


def _env_float(name: str, env: Mapping[str, str], default: float) -> float:
    raw = _env(name, env)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ValidationError(f"{ENV_PREFIX}{name}: expected a finite number, got {raw!r}")
    return value


def _env_vector(name: str, env: Mapping[str, str], default: tuple[float, ...]) -> FloatArray:
    raw = _env(name, env)
    if raw is None:
        return np.asarray(default, dtype=float)
    try:
        v = np.array([float(x) for x in raw.replace(",", " ").split()], dtype=float)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValidationError(f"{ENV_PREFIX}{name}: expected 'x,y,z' (3 finite numbers), got {raw!r}")
    return v


class _MonitoredKatana(KatanaBackend):
    """A KatanaBackend that hands every all-positions reading ('N' 3) to ``hook``.

    The hook runs in the thread that reads (during a trajectory: the monitoring loop, every
    ``poll_period``); it may raise to abort the trajectory, which makes ``KatanaBackend``
    freeze all motors before the exception propagates.
    """

    hook: Callable[[list[int]], None] | None = None

    def _comm(self, payload: bytes) -> bytes:
        # pyserial's reset_input_buffer raises termios.error (not OSError) once a serial link
        # or pseudo-terminal has hung up; SerialTransport.discard_input lets it through.
        try:
            return super()._comm(payload)
        except termios.error as exc:
            raise KatanaConnectionError(f"serial link to Katana lost: {exc}") from exc

    def _read_counts(self) -> list[int]:
        counts = super()._read_counts()
        hook = self.hook
        if hook is not None:
            hook(counts)
        return counts

    def read_counts(self) -> list[int]:
        """Encoder positions of the 6 motors (one 'N' 3 request)."""
        with self._lock:
            return self._read_counts()

    def freeze_best_effort(self) -> None:
        """Freeze every motor at its last read position; never raises (bounded, 0.25 s)."""
        self._emergency_stop()


@dataclass(frozen=True)
class PushPlan:
    """Joint trajectories of one push (base frame ``katana_base_link``).

    ``approach`` (times (N,), q (N, 5)) or None when the arm is already at the start;
    ``line`` (times (M,), q (M, 5)); ``q_from`` the pose (5,) the plan starts from;
    ``approach_limits`` the safety limits the approach was checked against.
    """

    key: tuple[float, ...]
    q_from: FloatArray
    approach: tuple[FloatArray, FloatArray] | None
    line: tuple[FloatArray, FloatArray]
    approach_limits: SafetyLimits


def line_knots(duration: float, ramp: float, knot_dt: float) -> tuple[FloatArray, FloatArray]:
    """Knot times ``(K,)`` and path fractions ``(K,)`` in [0, 1] of a line of ``duration`` s.

    Constant speed ``1 / (duration - ramp)`` with linear speed ramps of ``ramp`` s (capped at a
    third of the duration) at both ends, so the line starts and ends at rest.
    """
    ta = min(ramp, duration / 3.0)
    n = max(4, math.ceil(duration / knot_dt) + 1)
    t = np.linspace(0.0, duration, n)
    if ta <= 0:
        return t, t / duration
    v = 1.0 / (duration - ta)
    s = np.where(
        t < ta,
        0.5 * v * t**2 / ta,
        np.where(t > duration - ta, 1.0 - 0.5 * v * (duration - t) ** 2 / ta, v * (t - ta / 2)),
    )
    return t, np.clip(s, 0.0, 1.0)


def min_jerk_knots(
    q0: FloatArray, q1: FloatArray, vel: FloatArray, acc: FloatArray, knot_dt: float
) -> tuple[FloatArray, FloatArray]:
    """Knot times ``(K,)`` and joints ``(K, 5)`` of a minimum-jerk joint move ``q0 -> q1``.

    The duration makes the peak speed ``1.875 |dq| / T`` at most ``vel`` and the peak
    acceleration ``5.774 |dq| / T^2`` at most ``acc`` on every joint (at least 0.5 s).
    """
    dq = np.abs(q1 - q0)
    dur = max(0.5, float(np.max(1.875 * dq / vel)), float(np.max(np.sqrt(5.774 * dq / acc))))
    n = max(6, math.ceil(dur / knot_dt) + 1)
    t = np.linspace(0.0, dur, n)
    s = t / dur
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    return t, q0 + s[:, None] * (q1 - q0)


class KatanaArmBackend(ArmBackend):
    """The Katana arm as an ``arm_driver`` backend.

    Parameters (keyword-only; None = from the environment, see the module docstring)
    ----------
    url : ``tcp://HOST:PORT`` or a serial device (``/dev/ttyUSB0``, ``serial://...?baud=``).
    pitch : approach pitch of the finger along a push (rad, -pi/2 = pointing down).
    base_xyz : (3,) position of ``katana_base_link`` in the table frame (m).
    base_yaw : rotation of the base frame about the table's z (rad).
    reply_timeout : s per request attempt (KNI retries 3 times).
    sample_hz : position readings per s during the still phases (the trajectories are read
        every ``poll_period``).
    limits : Cartesian limits of the driver (table frame); ``max_joint_speed`` caps the
        Katana's joint velocity limits.
    safety : Katana safety limits (base frame); default :class:`SafetyLimits` with
        ``table_height = -base_z``.
    ramp_time : speed ramps at the ends of a line (s).
    knot_dt : IK knot spacing (s).
    approach_fraction : fraction of the velocity/acceleration limits used by the approach.
    katana_options : extra keyword arguments of :class:`KatanaBackend` (time-outs, tolerances).
    env : mapping read instead of ``os.environ`` (tests).
    """

    name = "katana"

    def __init__(
        self,
        *,
        url: str | None = None,
        pitch: float | None = None,
        base_xyz: ArrayLike | None = None,
        base_yaw: float | None = None,
        reply_timeout: float | None = None,
        sample_hz: float = 30.0,
        limits: Limits | None = None,
        safety: SafetyLimits | None = None,
        ramp_time: float = 0.4,
        knot_dt: float = 0.05,
        approach_fraction: float = 0.5,
        reconnect_period: float = 1.0,
        katana_options: Mapping[str, Any] | None = None,
        env: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(limits=limits)
        e = os.environ if env is None else env
        self.url = url if url is not None else (_env("URL", e) or DEFAULT_URL)
        self.pitch = float(pitch) if pitch is not None else _env_float("PITCH", e, DEFAULT_PITCH)
        self.base_xyz = (
            np.asarray(base_xyz, dtype=float)
            if base_xyz is not None
            else _env_vector("BASE_XYZ", e, (0.0, 0.0, 0.0))
        )
        self.base_yaw = (
            float(base_yaw) if base_yaw is not None else _env_float("BASE_YAW", e, 0.0)
        )
        rt = (
            float(reply_timeout)
            if reply_timeout is not None
            else _env_float("REPLY_TIMEOUT", e, 0.15)
        )
        checks = {
            "pitch": (self.pitch, -math.pi <= self.pitch <= math.pi),
            "reply_timeout": (rt, 0 < rt <= 5.0),
            "sample_hz": (sample_hz, math.isfinite(sample_hz) and sample_hz > 0),
            "ramp_time": (ramp_time, math.isfinite(ramp_time) and ramp_time >= 0),
            "knot_dt": (knot_dt, 0.01 <= knot_dt <= 1.0),
            "approach_fraction": (approach_fraction, 0 < approach_fraction <= 1),
            "reconnect_period": (reconnect_period, 0 <= reconnect_period <= 60),
        }
        for field_name, (value, ok) in checks.items():
            if not ok:
                raise ValidationError(f"katana backend {field_name}: invalid value {value!r}")
        if self.base_xyz.shape != (3,) or not np.all(np.isfinite(self.base_xyz)):
            raise ValidationError(f"katana backend base_xyz: expected 3 finite numbers, got {base_xyz!r}")
        if not math.isfinite(self.base_yaw):
            raise ValidationError(f"katana backend base_yaw: must be finite, got {self.base_yaw!r}")
        geometry = KatanaGeometry()
        base = safety or SafetyLimits(geometry=geometry, table_height=-float(self.base_xyz[2]))
        self.safety = replace(
            base,
            velocity_limit=tuple(
                min(v, self.limits.max_joint_speed) for v in base.velocity_limit
            ),
        )
        self.sample_hz = float(sample_hz)
        self.ramp_time = float(ramp_time)
        self.knot_dt = float(knot_dt)
        self.approach_fraction = float(approach_fraction)
        self.reconnect_period = float(reconnect_period)
        self._last_attempt = -math.inf
        self.reconnects = 0  # links opened again after a loss
        self._connected_once = False
        opts = dict(katana_options or {})
        opts.setdefault("reply_timeout", rt)
        # Tighter than KatanaBackend's defaults (0.05 rad for 0.3 s) so that a stalled motor is
        # reported within about 1 s at push speeds; raise them if a real arm lags more.
        opts.setdefault("tracking_tolerance", 0.03)
        opts.setdefault("tracking_timeout", 0.2)
        self.katana = _MonitoredKatana(self.url, geometry=geometry, limits=self.safety, **opts)
        self.katana.hook = self._on_counts
        c, s = math.cos(self.base_yaw), math.sin(self.base_yaw)
        self._rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # base -> table
        self._state_lock = threading.Lock()
        self._reading: tuple[float, FloatArray, FloatArray] | None = None  # t, q (6,), qd (6,)
        self._moving = False
        self._plan: PushPlan | None = None
        self._phase: tuple[str, float, float] = ("idle", 0.0, 1.0)  # name, t0 (monotonic), span
        self._feedback: FeedbackCallback | None = None
        self._traj: Trajectory | None = None

    # -- frames ----------------------------------------------------------------------------
    def to_base(self, p: ArrayLike) -> FloatArray:
        """Table-frame point(s) ``(..., 3)`` in the arm base frame."""
        return (np.asarray(p, dtype=float) - self.base_xyz) @ self._rot

    def to_table(self, p: ArrayLike) -> FloatArray:
        """Base-frame point(s) ``(..., 3)`` in the table frame."""
        return np.asarray(p, dtype=float) @ self._rot.T + self.base_xyz

    # -- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the link and refuse to run an arm that is not calibrated (KNI calibrates)."""
        self._last_attempt = time.monotonic()
        self.katana.connect()
        try:
            self.katana.check_calibration()
            self.katana.read_counts()
        except KatanaError:
            self.katana.close()
            raise
        self._connected_once = True

    def close(self) -> None:
        self.katana.close()

    @property
    def connected(self) -> bool:
        return self.katana.connected

    def _link_lost(self) -> None:
        """Close a link that failed, so that the next reading opens it again."""
        self.katana.close()
        with self._state_lock:
            self._reading = None  # positions of the lost link are not the arm's now

    def _ensure_link(self) -> None:
        """Reopen a lost link (at most every ``reconnect_period`` s); raise if still down."""
        if self.connected:
            return
        wait = self._last_attempt + self.reconnect_period - time.monotonic()
        if wait > 0:
            state = "lost" if self._connected_once else "not connected"
            raise KatanaConnectionError(
                f"katana: link to {self.url} {state}; next connection attempt in {wait:.1f} s"
            )
        again = self._connected_once
        self.connect()
        if again:
            self.reconnects += 1

    # -- state -----------------------------------------------------------------------------
    def _on_counts(self, counts: list[int]) -> None:
        """Every position reading: update the state, feed back a sample, honour stop()."""
        now = time.monotonic()
        t = self.now()
        q = counts_to_angles(np.asarray(counts, dtype=float), KATANA_6M180_MOTORS)
        with self._state_lock:
            prev = self._reading
            if prev is not None and 1e-4 < t - prev[0] < 0.5:
                qd = (q - prev[1]) / (t - prev[0])
            else:
                qd = np.zeros_like(q)
            self._reading = (t, q, qd)
        cb, traj = self._feedback, self._traj
        if cb is not None and traj is not None:
            name, t0, span = self._phase
            frac = min(1.0, max(0.0, (now - t0) / span))
            progress = min(frac - 1.0, -1e-3) if name == "approach" else frac
            if name == "still_start" and not traj.samples:
                progress = 0.0
            elif name != "approach":
                progress = max(progress, 1e-6)  # exactly 0.0 only once: the push start
            s = self._sample_from(t, q, qd)
            if name != "approach":
                traj.samples.append(s)
            cb(progress, s)
        if self._moving and self.stop_requested():
            raise MotionAborted("stopped")

    def _sample_from(self, t: float, q: FloatArray, qd: FloatArray) -> Sample:
        tip = self.to_table(forward_kinematics(q[:N_ARM_JOINTS], self.katana.geometry))
        return Sample(t, tip, IDENTITY.copy(), q.copy(), qd.copy())

    def _current(self) -> tuple[float, FloatArray, FloatArray]:
        """The latest reading; read now unless a motion is reading (then its latest)."""
        if not self._moving:
            self._ensure_link()
            try:
                self.katana.read_counts()
            except (KatanaConnectionError, KatanaReplyTimeoutError):
                self._link_lost()
                raise
        with self._state_lock:
            if self._reading is None:
                raise KatanaError("katana backend: no position reading yet (call connect())")
            return self._reading

    def joint_state(self) -> tuple[list[str], FloatArray, FloatArray]:
        from pushpredict_ros.katana.kinematics import GRIPPER_JOINT_NAME, JOINT_NAMES

        _t, q, qd = self._current()
        return [*JOINT_NAMES, GRIPPER_JOINT_NAME], q.copy(), qd.copy()

    def tip_pose(self) -> tuple[FloatArray, FloatArray]:
        _t, q, _qd = self._current()
        return self.to_table(forward_kinematics(q[:N_ARM_JOINTS])), IDENTITY.copy()

    def sample(self) -> Sample:
        """One reading as a :class:`Sample` (joint state and tip from the same reading)."""
        return self._sample_from(*self._current())

    # -- planning --------------------------------------------------------------------------
    def plan_push(self, q_now: ArrayLike, start: FloatArray, end: FloatArray, duration: float) -> PushPlan:
        """Plan approach and line from joints ``q_now`` (5+,) and check them; raise LimitError."""
        q0 = np.asarray(q_now, dtype=float)[:N_ARM_JOINTS]
        a, b = self.to_base(start), self.to_base(end)
        try:
            q_start = inverse_kinematics(a, self.pitch, seed=q0, geometry=self.katana.geometry)
            t_line, frac = line_knots(duration, self.ramp_time, self.knot_dt)
            q_line = np.empty((t_line.size, N_ARM_JOINTS))
            prev = q_start
            for i, f in enumerate(frac):
                prev = inverse_kinematics(
                    a + f * (b - a), self.pitch, seed=prev, geometry=self.katana.geometry
                )
                q_line[i] = prev
        except KinematicsError as exc:
            raise LimitError(f"joint limits: {exc}") from exc
        approach = None
        wide = self.safety
        if np.max(np.abs(q_start - q0)) > 0.005:
            vel = self.approach_fraction * np.asarray(self.safety.velocity_limit)
            acc = self.approach_fraction * np.asarray(self.safety.acceleration_limit)
            approach = min_jerk_knots(q0, q_start, vel, acc, self.knot_dt)
            tip0 = forward_kinematics(q0, self.katana.geometry)
            wide = replace(
                self.safety,
                workspace_min=tuple(np.minimum(self.safety.workspace_min, tip0 - 1e-6)),
                workspace_max=tuple(np.maximum(self.safety.workspace_max, tip0 + 1e-6)),
            )
            self._check("approach", approach, wide)
        self._check("line", (t_line, q_line), self.safety)
        key = (*map(float, start), *map(float, end), float(duration))
        return PushPlan(key, q0, approach, (t_line, q_line), wide)

    def _check(self, phase: str, traj: tuple[FloatArray, FloatArray], limits: SafetyLimits) -> None:
        from pushpredict_ros.katana.backend import plan_segments, sample_segments

        try:
            segs = plan_segments(*traj, segment_duration=self.katana.segment_duration)
            t, q, qd, qdd = sample_segments(segs)
            check_samples(q, qd=qd, qdd=qdd, t=t, limits=limits)
        except SafetyError as exc:
            raise LimitError(f"katana safety ({phase}): {exc}") from exc
        except KatanaError as exc:
            raise LimitError(f"katana plan ({phase}): {exc}") from exc

    def _check_joints(self, start: FloatArray, end: FloatArray, duration: float) -> None:
        try:
            _t, q, _qd = self._current()
        except KatanaError as exc:
            raise LimitError(f"katana: cannot read the arm position to plan the push: {exc}") from exc
        self._plan = self.plan_push(q, start, end, duration)

    # -- motion ----------------------------------------------------------------------------
    def stop(self) -> None:
        """Stop a motion at its next reading (freeze); when idle, freeze the arm (best effort)."""
        super().stop()
        if not self._moving:
            try:
                self.katana.stop()
            except KatanaError:
                pass  # link down: nothing can be sent; motions report their own errors

    def _hold(self, seconds: float) -> None:
        """Stay still for ``seconds``, reading positions at ``sample_hz``."""
        end = time.monotonic() + seconds
        period = 1.0 / self.sample_hz
        while True:
            self.katana.read_counts()
            left = end - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(period, left))

    def _execute(
        self,
        start: FloatArray,
        end: FloatArray,
        duration: float,
        still: float,
        feedback_cb: FeedbackCallback | None,
    ) -> Trajectory:
        plan = self._plan
        key = (*map(float, start), *map(float, end), float(duration))
        if plan is None or plan.key != key:
            self._check_joints(start, end, duration)
            plan = self._plan
            assert plan is not None
        traj = Trajectory()
        self._traj, self._feedback = traj, feedback_cb
        self._moving = True
        total = duration + 2.0 * still
        in_traj = False
        try:
            if plan.approach is not None:
                self._phase = ("approach", time.monotonic(), float(plan.approach[0][-1]))
                in_traj = True
                self.katana.limits = plan.approach_limits  # checked in plan_push
                try:
                    self.katana.execute_joint_trajectory(*plan.approach)
                finally:
                    self.katana.limits = self.safety
                in_traj = False
            t0 = time.monotonic()
            self._phase = ("still_start", t0, total)
            self._hold(still)
            self._phase = ("line", t0, total)
            in_traj = True
            self.katana.execute_joint_trajectory(*plan.line)
            in_traj = False
            self._phase = ("still_end", t0, total)
            self._hold(still)
            self._phase = ("done", t0 - total, total)  # progress 1.0
            self.katana.read_counts()
            traj.completed = True
            return traj
        except MotionAborted:
            self._moving = False  # no more aborts from the hook while freezing
            self.katana.freeze_best_effort()
            traj.reason = "stopped"
            return traj
        except KatanaError as exc:
            # KatanaBackend froze the motors if the error came from a trajectory (a second
            # freeze would only delay the report); errors of the still phases freeze here.
            self._moving = False
            if not in_traj:
                self.katana.freeze_best_effort()
            if isinstance(exc, (KatanaConnectionError, KatanaReplyTimeoutError)):
                self._link_lost()
            raise
        finally:
            self._moving = False
            self._plan = None
            self._feedback, self._traj = None, None
            self._phase = ("idle", 0.0, 1.0)
