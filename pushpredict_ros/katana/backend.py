"""KatanaBackend: connect to a Katana (real or emulated), read joint states, execute joint
trajectories as streamed spline segments while monitoring them, and stop.

Guarantees
----------
* Every failure is raised as a :class:`~pushpredict_ros.katana.errors.KatanaError` subclass.
* No call blocks longer than its bound: a request waits at most ``reply_timeout`` per attempt
  and is retried ``retries`` times (KNI: 3), so a dead link is reported within
  ``(retries + 1) * reply_timeout`` (0.6 s by default) plus a 0.25 s best-effort stop.
* On any error while moving (protocol, link, firmware flag, motor time-out or crash) a freeze
  command is sent to every motor before the error is raised (best effort if the link is dead).

No ROS imports here; a ROS node wraps this class.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from pushpredict_ros.katana import protocol as P
from pushpredict_ros.katana.errors import (
    KatanaCalibrationError,
    KatanaConnectionError,
    KatanaError,
    KatanaFirmwareError,
    KatanaMotorCrashError,
    KatanaMotorTimeoutError,
    KatanaProtocolError,
    KatanaReplyTimeoutError,
    KatanaTrajectoryError,
)
from pushpredict_ros.katana.kinematics import (
    GRIPPER_JOINT_NAME,
    JOINT_NAMES,
    KATANA_6M180_MOTORS,
    N_ARM_JOINTS,
    N_MOTORS,
    KatanaGeometry,
    MotorConfig,
    angle_to_counts,
    counts_to_angles,
)
from pushpredict_ros.katana.safety import SafetyLimits, check_samples, check_start
from pushpredict_ros.katana.transport import Transport, open_transport


@dataclass(frozen=True)
class SplineSegment:
    """One cubic segment of all arm joints: q(tau) = a0 + a1 tau + a2 tau^2 + a3 tau^3.

    ``coeffs`` has shape (4, 5) (rad, rad/s, rad/s^2, rad/s^3); ``start``/``duration`` in s.
    """

    start: float
    duration: float
    coeffs: NDArray[np.float64]

    def evaluate(self, tau: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Positions, velocities, accelerations at local times ``tau`` (M,) -> (M, 5) each."""
        a0, a1, a2, a3 = self.coeffs
        t = tau[:, None]
        q = a0 + a1 * t + a2 * t**2 + a3 * t**3
        qd = a1 + 2 * a2 * t + 3 * a3 * t**2
        qdd = 2 * a2 + 6 * a3 * t
        return q, qd, qdd


def plan_segments(
    times: ArrayLike, q: ArrayLike, *, segment_duration: float = 0.2
) -> list[SplineSegment]:
    """Turn knots into 10-ms-aligned cubic (Hermite) segments of a clamped cubic spline.

    Parameters
    ----------
    times : array, shape (N,)
        Strictly increasing knot times (s); shifted to start at 0.
    q : array, shape (N, 5)
        Joint angles (rad) at the knots.
    segment_duration : float
        Nominal segment length (s), rounded to 10 ms ticks; the last segment may be shorter.

    Returns
    -------
    segments : list of SplineSegment
        Consecutive segments covering [0, round(duration, 10 ms)], velocity zero at both ends.
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    qa = np.asarray(q, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise KatanaTrajectoryError(f"times must have at least 2 entries, got shape {t.shape}")
    if qa.shape != (t.size, N_ARM_JOINTS):
        raise KatanaTrajectoryError(f"q must have shape ({t.size}, 5), got {qa.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(qa))):
        raise KatanaTrajectoryError("times and q must be finite")
    if np.any(np.diff(t) <= 0):
        raise KatanaTrajectoryError("times must be strictly increasing")
    t = t - t[0]
    total_ticks = round(t[-1] * 100)
    if total_ticks < 1:
        raise KatanaTrajectoryError(f"trajectory duration {t[-1]:.4f} s is shorter than 10 ms")
    seg_ticks = max(1, round(segment_duration * 100))
    spline = CubicSpline(t, qa, bc_type="clamped", axis=0)
    bounds = [*range(0, total_ticks, seg_ticks), total_ticks]
    out = []
    for ta, tb in itertools.pairwise(bounds):
        a, b = ta / 100.0, tb / 100.0
        h = b - a
        pa, pb = spline(min(a, t[-1])), spline(min(b, t[-1]))
        va = spline(min(a, t[-1]), 1) if ta > 0 else np.zeros(N_ARM_JOINTS)
        vb = spline(min(b, t[-1]), 1) if tb < total_ticks else np.zeros(N_ARM_JOINTS)
        a2 = (3 * (pb - pa) - (2 * va + vb) * h) / h**2
        a3 = (2 * (pa - pb) + (va + vb) * h) / h**3
        out.append(SplineSegment(a, h, np.stack([pa, va, a2, a3])))
    return out


def sample_segments(
    segments: list[SplineSegment], dt: float = 0.01
) -> tuple[NDArray[np.float64], ...]:
    """Dense samples (t, q, qd, qdd) of consecutive segments, every ``dt`` s plus the ends."""
    ts, qs, qds, qdds = [], [], [], []
    for seg in segments:
        n = max(2, int(np.ceil(seg.duration / dt)) + 1)
        tau = np.linspace(0.0, seg.duration, n)
        q, qd, qdd = seg.evaluate(tau)
        ts.append(seg.start + tau)
        qs.append(q)
        qds.append(qd)
        qdds.append(qdd)
    return np.concatenate(ts), np.concatenate(qs), np.concatenate(qds), np.concatenate(qdds)


def _plan_at(segments: list[SplineSegment], t: float) -> NDArray[np.float64]:
    for seg in segments:
        if t < seg.start + seg.duration:
            q, _, _ = seg.evaluate(np.array([max(0.0, t - seg.start)]))
            return q[0]
    last = segments[-1]
    return last.evaluate(np.array([last.duration]))[0][0]


class KatanaBackend:
    """Driver of one Katana arm over the KNI serial protocol (TCP or serial link).

    Parameters
    ----------
    url : str
        ``tcp://192.168.1.1:5566`` (Katana 400/450 controller), or a serial device path
        ``/dev/ttyUSB0`` / ``serial:///dev/ttyS0?baud=57600`` (Katana 300).
    geometry, limits : optional
        Kinematic geometry and the safety limits every trajectory is checked against.
    reply_timeout : float
        Seconds to wait for a complete reply per attempt.
    retries : int
        Resends after a missing, short or corrupt reply (KNI uses 3).
    tracking_tolerance : float
        Largest tolerated |measured - planned| joint angle while moving (rad).
    tracking_timeout : float
        How long the tracking error may exceed the tolerance before a motor time-out (s).
    settle_timeout : float
        Time allowed after the planned end to reach the final position (s).
    final_tolerance : float
        Largest joint error at the end (rad).
    lookahead : float
        How far ahead of the execution time spline segments are sent (s).
    segment_duration : float
        Nominal spline segment length (s).
    poll_period : float
        Monitoring period while moving (s).
    """

    def __init__(
        self,
        url: str,
        *,
        geometry: KatanaGeometry | None = None,
        limits: SafetyLimits | None = None,
        motors: tuple[MotorConfig, ...] = KATANA_6M180_MOTORS,
        address: int = P.DEFAULT_ADDRESS,
        connect_timeout: float = 2.0,
        reply_timeout: float = 0.15,
        retries: int = P.NUMBER_OF_RETRIES,
        tracking_tolerance: float = 0.05,
        tracking_timeout: float = 0.3,
        settle_timeout: float = 0.5,
        final_tolerance: float = 0.01,
        lookahead: float = 0.5,
        segment_duration: float = 0.2,
        poll_period: float = 0.02,
        start_tolerance: float = 0.03,
    ) -> None:
        self.url = url
        self.geometry = geometry or KatanaGeometry()
        self.limits = limits or SafetyLimits(geometry=self.geometry)
        self.motors = motors
        self.address = address
        self.connect_timeout = connect_timeout
        self.reply_timeout = reply_timeout
        self.retries = retries
        self.tracking_tolerance = tracking_tolerance
        self.tracking_timeout = tracking_timeout
        self.settle_timeout = settle_timeout
        self.final_tolerance = final_tolerance
        self.lookahead = lookahead
        self.segment_duration = segment_duration
        self.poll_period = poll_period
        self.start_tolerance = start_tolerance
        self._transport: Transport | None = None
        self._lock = threading.RLock()
        self._last_counts: list[int] | None = None
        self.firmware: tuple[int, int] | None = None

    # ------------------------------------------------------------------ link
    def connect(self) -> None:
        """Open the link, check the echo and read the master firmware and positions."""
        with self._lock:
            if self._transport is not None:
                return
            self._transport = open_transport(self.url, connect_timeout=self.connect_timeout)
            try:
                echo = self._comm(P.cmd_echo())
                if echo[:1] != b"z":
                    raise KatanaProtocolError(f"echo 'Z' answered with {echo!r}, expected b'z'")
                fw = self._comm(P.cmd_master_firmware())
                self.firmware = (fw[1], fw[2])
                self._read_counts()
            except KatanaError:
                self.close()
                raise

    @property
    def connected(self) -> bool:
        """The link is open (it may still have failed since; a failed one is closed by callers)."""
        return self._transport is not None

    def close(self) -> None:
        """Close the link (does not move the arm); idempotent."""
        with self._lock:
            if self._transport is not None:
                try:
                    self._transport.close()
                finally:
                    self._transport = None

    def __enter__(self) -> KatanaBackend:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _t(self) -> Transport:
        if self._transport is None:
            raise KatanaConnectionError("KatanaBackend is not connected: call connect() first")
        return self._transport

    def _comm(self, payload: bytes) -> bytes:
        """Send one request and return the reply payload, with KNI's retries."""
        tr = self._t()
        cmd = payload[0]
        frame = P.frame_request(payload, self.address)
        size = P.reply_size(cmd)
        last: KatanaProtocolError | None = None
        for _ in range(self.retries + 1):
            tr.discard_input()
            tr.write(frame)
            deadline = time.monotonic() + self.reply_timeout
            try:
                first = tr.read_exact(1, deadline)
                if first[0] == P.ERROR_FLAG:
                    raw = first + tr.read_exact(2, deadline)
                    P.check_reply(raw, cmd)
                    self._raise_firmware_error(cmd)
                raw = first + tr.read_exact(size - 1, deadline)
                return P.check_reply(raw, cmd)
            except KatanaProtocolError as exc:  # incl. reply time-outs
                last = exc
        assert last is not None
        kind = (
            KatanaReplyTimeoutError
            if isinstance(last, KatanaReplyTimeoutError)
            else KatanaProtocolError
        )
        raise kind(
            f"command {P.command_name(cmd)}: {last.args[0]} "
            f"(after {self.retries} retries, reply timeout {self.reply_timeout} s)"
        ) from last

    def _raise_firmware_error(self, cmd: int) -> None:
        tr = self._t()
        text, code, axis, last_cmd = "unknown firmware error", 0, 0, cmd
        try:
            tr.write(P.ERROR_REQUEST)
            raw = tr.read_exact(P.ERROR_REPLY_SIZE, time.monotonic() + self.reply_timeout)
            last_cmd, code, axis, text = P.parse_error_reply(raw)
        except KatanaProtocolError:
            pass  # KNI also goes on without the message
        where = f" (axis {axis})" if axis else ""
        raise KatanaFirmwareError(
            f"Katana firmware error on command {P.command_name(last_cmd)}: {text}{where}, "
            f"code {code}",
            code=code,
            axis=axis,
            last_command=last_cmd,
        )

    # ------------------------------------------------------------------ reading
    def _read_counts(self) -> list[int]:
        counts = P.parse_all_positions(self._comm(P.cmd_all_positions()), N_MOTORS)
        self._last_counts = counts
        return counts

    def _read_status(self) -> list[int]:
        return P.parse_all_status(self._comm(P.cmd_all_status()), N_MOTORS)

    def check_calibration(self) -> None:
        """Raise KatanaCalibrationError unless every motor is on, valid and within its range.

        The driver never calibrates (that drives the arm into its mechanical stops); run KNI's
        calibration first (see docs/katana.md).
        """
        with self._lock:
            status = self._read_status()
            counts = self._read_counts()
        for i, s in enumerate(status):
            if s in (P.MSF_OFF, P.MSF_NOTVALID):
                why = "off" if s == P.MSF_OFF else "data not valid"
                raise KatanaCalibrationError(
                    f"motor {i + 1} status {s} ({why}): the arm is not calibrated / not switched on"
                )
            if s == P.MSF_MOTCRASHED:
                raise KatanaMotorCrashError(
                    f"motor {i + 1} is crashed (status 40); unblock it first"
                )
        for i, c in enumerate(counts):
            lo, hi = self.motors[i].encoder_bounds
            if not lo - 100 <= c <= hi + 100:
                raise KatanaCalibrationError(
                    f"motor {i + 1} encoder {c} outside its calibrated range [{lo}, {hi}]"
                )

    def joint_state(self) -> tuple[list[str], NDArray[np.float64], NDArray[np.float64]]:
        """Names, positions (rad) and velocities (rad/s) of the 5 arm joints and the gripper.

        Reads each motor with 'D' (position, velocity in counts per 10 ms, status).
        """
        pos = np.empty(N_MOTORS)
        vel = np.empty(N_MOTORS)
        counts = []
        with self._lock:
            for i in range(N_MOTORS):
                pvp = P.parse_pvp(self._comm(P.cmd_read_pvp(i + 1)))
                counts.append(pvp.position)
                vel[i] = pvp.velocity * 100.0 / self.motors[i].counts_per_rad
            self._last_counts = counts
        pos[:] = counts_to_angles(np.asarray(counts), self.motors)
        return [*JOINT_NAMES, GRIPPER_JOINT_NAME], pos, vel

    # ------------------------------------------------------------------ stopping
    def _send_freeze(self, counts: list[int]) -> None:
        tr = self._t()
        for sid in range(1, N_MOTORS + 1):
            tr.write(P.frame_request(P.cmd_freeze(sid, counts[sid - 1]), self.address))
        # Collect (and drop) the replies, bounded; no retries: this is the stop path.
        tr.read_available(N_MOTORS * P.reply_size(ord("C")), time.monotonic() + 0.25)

    def stop(self) -> None:
        """Freeze every motor at its current position ('C' sid MCF_FREEZE pos, as KNI)."""
        with self._lock:
            try:
                counts = self._read_counts()
            except KatanaProtocolError:
                if self._last_counts is None:
                    raise
                counts = self._last_counts
            self._send_freeze(counts)

    def _emergency_stop(self) -> None:
        """Best-effort freeze at the last known positions; never raises."""
        if self._transport is None or self._last_counts is None:
            return
        try:
            self._send_freeze(self._last_counts)
        except KatanaError:
            pass

    # ------------------------------------------------------------------ moving
    def plan(self, times: ArrayLike, q: ArrayLike) -> list[SplineSegment]:
        """Spline segments for a joint trajectory, checked against the safety limits."""
        segments = plan_segments(times, q, segment_duration=self.segment_duration)
        t, qs, qds, qdds = sample_segments(segments)
        check_samples(qs, qd=qds, qdd=qdds, t=t, limits=self.limits)
        return segments

    def _segment_commands(self, seg: SplineSegment) -> list[bytes]:
        ticks = round(seg.duration * 100)
        a0, a1, a2, a3 = seg.coeffs
        end = seg.evaluate(np.array([seg.duration]))[0][0]
        cmds = []
        for j in range(N_ARM_JOINTS):
            k = self.motors[j].counts_per_rad
            p0 = int(angle_to_counts(j, a0[j], self.motors))
            target = int(angle_to_counts(j, end[j], self.motors))
            p1 = round(64.0 * k * a1[j] / 100.0)
            p2 = round(1024.0 * k * a2[j] / 1.0e4)
            p3 = round(32768.0 * k * a3[j] / 1.0e6)
            cmds.append(P.cmd_spline(j + 1, target, ticks, p0, p1, p2, p3))
        return cmds

    def execute_joint_trajectory(self, times: ArrayLike, q: ArrayLike) -> None:
        """Execute a joint trajectory (blocking) and monitor it; stop on any error.

        Parameters
        ----------
        times : array, shape (N,)
            Strictly increasing knot times (s); execution starts now, at ``times[0]``.
        q : array, shape (N, 5)
            Arm joint angles (rad) at the knots; ``q[0]`` must be the current position.

        Raises
        ------
        SafetyError
            Before moving, if any limit would be broken or the start is not the current pose.
        KatanaMotorTimeoutError, KatanaMotorCrashError, KatanaProtocolError,
        KatanaConnectionError, KatanaFirmwareError
            While moving; all motors have been sent a freeze command.
        """
        segments = self.plan(times, q)
        with self._lock:
            counts = self._read_counts()
            current = counts_to_angles(np.asarray(counts[:N_ARM_JOINTS]), self.motors)
            check_start(np.asarray(q, dtype=float)[0], current, tolerance=self.start_tolerance)
            status = self._read_status()
            for i, s in enumerate(status[:N_ARM_JOINTS]):
                if s == P.MSF_MOTCRASHED:
                    raise KatanaMotorCrashError(
                        f"motor {i + 1} is crashed (status 40) before moving"
                    )
            try:
                self._stream_and_monitor(segments)
            except BaseException:
                self._emergency_stop()
                raise

    def _send_segment(self, seg: SplineSegment, more: bool) -> None:
        for cmd in self._segment_commands(seg):
            self._comm(cmd)
        self._comm(P.cmd_start_spline(more=more, exact=True))

    def _stream_and_monitor(self, segments: list[SplineSegment]) -> None:
        n = len(segments)
        total = segments[-1].start + segments[-1].duration
        self._send_segment(segments[0], more=n > 1)
        t0 = time.monotonic()
        sent = 1
        over_since: float | None = None
        final = _plan_at(segments, total)
        while True:
            el = time.monotonic() - t0
            while sent < n and segments[sent].start < el + self.lookahead:
                self._send_segment(segments[sent], more=sent < n - 1)
                sent += 1
            counts = self._read_counts()
            now = time.monotonic()
            el = now - t0
            meas = counts_to_angles(np.asarray(counts[:N_ARM_JOINTS]), self.motors)
            status = self._read_status()
            for i, s in enumerate(status[:N_ARM_JOINTS]):
                if s == P.MSF_MOTCRASHED:
                    raise KatanaMotorCrashError(
                        f"motor {i + 1} crashed (status 40) at t={el:.2f} s of the trajectory"
                    )
            err = np.abs(meas - _plan_at(segments, el))
            j = int(np.argmax(err))
            if el <= total:
                if err[j] > self.tracking_tolerance:
                    over_since = now if over_since is None else over_since
                    if now - over_since > self.tracking_timeout:
                        raise KatanaMotorTimeoutError(
                            f"motor {j + 1} ({JOINT_NAMES[j]}) does not follow: tracking error "
                            f"{err[j]:.4f} rad > {self.tracking_tolerance} rad for "
                            f"{now - over_since:.2f} s at t={el:.2f} s"
                        )
                else:
                    over_since = None
            else:
                ferr = np.abs(meas - final)
                jf = int(np.argmax(ferr))
                if ferr[jf] <= self.final_tolerance:
                    return
                if el > total + self.settle_timeout:
                    raise KatanaMotorTimeoutError(
                        f"motor {jf + 1} ({JOINT_NAMES[jf]}) did not reach its final position: "
                        f"error {ferr[jf]:.4f} rad > {self.final_tolerance} rad "
                        f"{el - total:.2f} s after the planned end"
                    )
            time.sleep(max(0.0, self.poll_period - (time.monotonic() - now)))
