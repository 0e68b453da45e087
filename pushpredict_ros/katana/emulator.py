"""A Katana controller emulator speaking :mod:`~pushpredict_ros.katana.protocol` on loopback
TCP or a pseudo-terminal, with simulated motors and fault injection.

Motors move toward their commanded position (a 'C' target or the current spline segment) at a
limited speed (counts/s). Every received request is recorded in :attr:`KatanaEmulator.received`
(also requests whose reply a fault drops), so tests can assert that a stop was sent.

Faults (:class:`Fault`) trigger ``after_start`` seconds after the first spline start
('G'+128 or 'H') and then stay active:

``drop_replies``   requests are processed but never answered;
``corrupt_crc``    replies carry a wrong CRC;
``motor_timeout``  motor ``motor`` (1-based slave id) stops following its commands;
``disconnect``     the link is closed at the next request (TCP: no more connections);
``firmware_error`` every request is answered with the error flag 192; the error message
                   (request ``[0, 0, 0, 193]``) is a motor time-out on ``motor``.

Run standalone::

    python -m pushpredict_ros.katana.emulator --tcp 127.0.0.1:5566
    python -m pushpredict_ros.katana.emulator --pty --fault motor_timeout:0.5:3
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import socket
import struct
import sys
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from pushpredict_ros.katana import protocol as P
from pushpredict_ros.katana.kinematics import KATANA_6M180_MOTORS, N_MOTORS, MotorConfig

FAULT_KINDS = ("drop_replies", "corrupt_crc", "motor_timeout", "disconnect", "firmware_error")
_DISCONNECT = object()


@dataclass(frozen=True)
class Fault:
    """A fault that starts ``after_start`` s after the first spline start and stays on."""

    kind: str
    after_start: float = 0.0
    motor: int = 1

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"Fault.kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if not 1 <= self.motor <= N_MOTORS:
            raise ValueError(f"Fault.motor must be a slave id 1..{N_MOTORS}, got {self.motor}")


@dataclass(frozen=True)
class ReceivedCommand:
    """One request as the emulator received it (``payload[0]`` is the command byte)."""

    time: float
    payload: bytes
    answered: bool


@dataclass
class _Segment:
    duration: float  # s
    splines: dict[int, tuple[int, int, int, int, int, int]]  # sid -> target, ticks, p0..p3
    start: float = -1.0


@dataclass
class _Motor:
    pos: float
    hold: float
    status: int
    vel: float = 0.0  # counts/s
    on: bool = True


def _poly(sp: tuple[int, int, int, int, int, int], u: float) -> float:
    target, ticks, p0, p1, p2, p3 = sp
    if u >= ticks:
        return float(target)
    return p0 + p1 / 64.0 * u + p2 / 1024.0 * u * u + p3 / 32768.0 * u**3


@dataclass
class KatanaEmulator:
    """Simulated Katana controller (6 motors, KNI protocol)."""

    motors_cfg: tuple[MotorConfig, ...] = KATANA_6M180_MOTORS
    faults: tuple[Fault, ...] = ()
    max_speed: float = 18000.0  # counts/s (KNI speed limit 180 counts / 10 ms)
    target_speed: float = 4000.0  # counts/s for 'C' target moves
    calibrated: bool = True
    initial_counts: tuple[int, ...] | None = None
    address: int = P.DEFAULT_ADDRESS
    received: list[ReceivedCommand] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._lock = threading.RLock()
        init = self.initial_counts
        if init is None:
            # A "ready" pose in the middle of every encoder range.
            init = tuple(sum(m.encoder_bounds) // 2 for m in self.motors_cfg)
        if not self.calibrated:
            init = (0,) * N_MOTORS
        self._m = [
            _Motor(
                pos=float(c),
                hold=float(c),
                status=P.MSF_DESPOS if self.calibrated else P.MSF_OFF,
                on=self.calibrated,
            )
            for c in init
        ]
        self._pending: dict[int, tuple[int, int, int, int, int, int]] = {}
        self._queue: list[_Segment] = []
        self._t = time.monotonic()
        self._first_start: float | None = None
        self._last_error_axis = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._pty_fds: list[int] = []
        self._listener: socket.socket | None = None
        self.disconnected = threading.Event()

    # ------------------------------------------------------------------ state & faults
    def _active(self, kind: str, now: float) -> Fault | None:
        if self._first_start is None:
            return None
        for f in self.faults:
            if f.kind == kind and now >= self._first_start + f.after_start:
                return f
        return None

    def _commanded(self, sid: int, now: float) -> float:
        m = self._m[sid - 1]
        for seg in self._queue:
            if seg.start <= now < seg.start + seg.duration and sid in seg.splines:
                return _poly(seg.splines[sid], (now - seg.start) * 100.0)
        return m.hold

    def _advance(self, now: float) -> None:
        """Integrate motor motion from the last update to ``now`` in 5 ms steps."""
        t = self._t
        if now - t > 5.0:
            t = now - 5.0
        while t < now:
            dt = min(0.005, now - t)
            t += dt
            # Retire finished segments; their final targets become the hold positions.
            while self._queue and t >= self._queue[0].start + self._queue[0].duration:
                seg = self._queue.pop(0)
                for sid, sp in seg.splines.items():
                    self._m[sid - 1].hold = float(sp[0])
                if self._queue:
                    self._queue[0].start = max(self._queue[0].start, seg.start + seg.duration)
            stuck = self._active("motor_timeout", t)
            for sid in range(1, N_MOTORS + 1):
                m = self._m[sid - 1]
                if not m.on or m.status == P.MSF_MOTCRASHED:
                    m.vel = 0.0
                    continue
                if stuck is not None and stuck.motor == sid:
                    m.vel = 0.0
                    m.status = P.MSF_MOVING
                    continue
                c = self._commanded(sid, t)
                in_spline = any(sid in s.splines for s in self._queue if s.start <= t)
                speed = self.max_speed if in_spline else self.target_speed
                step = max(-speed * dt, min(speed * dt, c - m.pos))
                m.pos += step
                m.vel = step / dt
                m.status = P.MSF_MOVING if (in_spline or abs(c - m.pos) > 1.0) else P.MSF_DESPOS
        self._t = now

    def counts(self) -> list[int]:
        """Current encoder positions of the 6 motors (rounded)."""
        with self._lock:
            self._advance(time.monotonic())
            return [round(m.pos) for m in self._m]

    def commands(self, command: int | str) -> list[ReceivedCommand]:
        """Received requests with the given command byte (e.g. ``'C'``)."""
        c = ord(command) if isinstance(command, str) else command
        with self._lock:
            return [r for r in self.received if r.payload and r.payload[0] == c]

    def freeze_commands(self) -> list[ReceivedCommand]:
        """Received 'C' requests with the freeze flag (the driver's stop)."""
        return [
            r for r in self.commands("C") if len(r.payload) >= 3 and r.payload[2] == P.MCF_FREEZE
        ]

    # ------------------------------------------------------------------ protocol
    def handle(self, payload: bytes) -> bytes | object | None:
        """Process one request payload; return the raw reply, None (no reply) or _DISCONNECT."""
        now = time.monotonic()
        with self._lock:
            self._advance(now)
            if self._active("disconnect", now):
                self.received.append(ReceivedCommand(now, bytes(payload), False))
                return _DISCONNECT
            reply = self._reply(payload, now)
            if self._active("firmware_error", now) is not None:
                f = self._active("firmware_error", now)
                assert f is not None
                self._last_error_axis = f.motor
                reply = bytes([P.ERROR_FLAG])
            drop = self._active("drop_replies", now) is not None
            self.received.append(ReceivedCommand(now, bytes(payload), not drop))
            if drop:
                return None
            raw = P.frame_reply(reply)
            if self._active("corrupt_crc", now) is not None:
                raw = raw[:-1] + bytes([raw[-1] ^ 0x5A])
            return raw

    def error_message(self) -> bytes:
        """Raw reply (57 bytes) to the error-message request ``[0, 0, 0, 193]``."""
        text = b"motor timeout"
        body = bytes([P.ERROR_FLAG + 1, ord("C"), 0xF6, self._last_error_axis]) + text
        return P.frame_reply(body.ljust(P.ERROR_REPLY_SIZE - 2, b"\0"))

    def _reply(self, p: bytes, now: float) -> bytes:
        cmd = p[0]
        size = P.COMMAND_SIZES.get(cmd, (0, 1))[1]
        echo = bytes([(cmd + 32) & 0xFF])

        def pad(body: bytes) -> bytes:
            return body.ljust(size, b"\0")[:size]

        if cmd == ord("B"):
            return echo + bytes([2, 17])
        if cmd == ord("Y"):
            return pad(echo + b"Katana 6M180 emulator (pushpredict)")
        if cmd in (ord("X"), ord("Z"), ord("E"), ord("I"), ord("M"), ord("T")):
            return pad(echo)
        if cmd == ord("V"):
            return pad(echo + bytes([1, 1, 0, 0, 0, 0]))
        if cmd == ord("A"):
            return pad(echo + b"\x01")
        if cmd == ord("S"):
            return pad(echo + p[1:])
        if cmd == ord("N"):
            if p[1] == P.N_POSITIONS:
                return pad(echo + struct.pack(">6h", *(round(m.pos) for m in self._m)))
            return pad(echo + bytes(m.status for m in self._m))
        if cmd == ord("D"):
            sid = p[1]
            if not 1 <= sid <= N_MOTORS:
                return pad(echo + b"\x00")
            m = self._m[sid - 1]
            vel = max(-32768, min(32767, round(m.vel / 100.0)))
            return echo + bytes([1, m.status]) + struct.pack(">hh", round(m.pos), vel) + b"\x00"
        if cmd == ord("C"):
            sid, flag, val = p[1], p[2], struct.unpack(">h", p[3:5])[0]
            if sid == 0 and flag == P.MCF_CLEAR_MOVEBUFFER:
                self._queue.clear()
                self._pending.clear()
                for m in self._m:
                    m.hold = m.pos
                return pad(echo + b"\x01")
            if sid > 128:
                m = self._m[sid - 129]
                m.pos = m.hold = float(val)
                m.on = flag != P.MCF_OFF
                m.status = P.MSF_DESPOS if m.on else P.MSF_OFF
                return pad(echo + b"\x01" + bytes([sid]))
            if not 1 <= sid <= N_MOTORS:
                return pad(echo + b"\x00")
            m = self._m[sid - 1]
            if flag == P.MCF_FREEZE:
                self._queue.clear()
                self._pending.clear()
                for other in self._m:
                    other.hold = other.pos
                m.hold = float(val)
            elif flag == P.MCF_OFF:
                m.on = False
                m.status = P.MSF_OFF
            else:
                m.on = True
                m.hold = float(val)
            return pad(echo + b"\x01" + bytes([sid]))
        if cmd == ord("G"):
            sid = p[1]
            vals = struct.unpack(">6h", p[2:14])
            if 1 <= sid <= N_MOTORS:
                self._pending[sid] = (vals[0], vals[1], vals[2], vals[3], vals[4], vals[5])
            return pad(echo + b"\x01")
        if cmd == P.CMD_SPLINE_START:
            if self._pending:
                self._commit(dict(self._pending), now)
                self._pending.clear()
            return pad(echo + b"\x01")
        if cmd == ord("H"):
            vals = struct.unpack(">36h", p[1:73])
            splines = {}
            for i in range(N_MOTORS):
                d, tgt, p0, p1, p2, p3 = vals[6 * i : 6 * i + 6]
                splines[i + 1] = (tgt, d, p0, p1, p2, p3)
            self._commit(splines, now)
            return pad(echo + b"\x01")
        return pad(echo)

    def _commit(self, splines: dict[int, tuple[int, int, int, int, int, int]], now: float) -> None:
        dur = max(sp[1] for sp in splines.values()) / 100.0
        start = now if not self._queue else self._queue[-1].start + self._queue[-1].duration
        self._queue.append(_Segment(duration=dur, splines=splines, start=max(start, now)))
        if self._first_start is None:
            self._first_start = now

    # ------------------------------------------------------------------ links
    def _serve_stream(
        self,
        read: Callable[[int, float], bytes | None],
        write: Callable[[bytes], None],
    ) -> bool:
        """Serve one connection; return False if a fault disconnected it."""

        def need(n: int) -> bytes | None:
            buf = b""
            while len(buf) < n:
                if self._stop.is_set():
                    return None
                chunk = read(n - len(buf), 0.05)
                if chunk is None:
                    return None
                buf += chunk
            return buf

        while not self._stop.is_set():
            b = need(1)
            if b is None:
                return True
            if b[0] == 0:
                rest = need(3)
                if rest is None:
                    return True
                if rest == bytes([0, 0, P.ERROR_FLAG + 1]):
                    with self._lock:
                        self.received.append(
                            ReceivedCommand(time.monotonic(), bytes([P.ERROR_FLAG + 1]), True)
                        )
                        msg = self.error_message()
                    write(msg)
                continue
            if b[0] != P.HEADER_START:
                continue  # resynchronise on the next header byte
            hdr = need(2)
            if hdr is None:
                return True
            body = need(hdr[1] + 2)
            if body is None:
                return True
            payload, crc = body[:-2], body[-2:]
            if hdr[0] != self.address or P.crc_bytes(payload) != crc or not payload:
                continue  # real-controller behaviour unknown: the emulator stays silent
            out = self.handle(payload)
            if out is _DISCONNECT:
                self.disconnected.set()
                return False
            if isinstance(out, bytes):
                write(out)
        return True

    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Listen on ``host:port`` (0 = any free port) in a thread; return the bound address."""
        lst = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        lst.bind((host, port))
        lst.listen(1)
        lst.settimeout(0.05)
        self._listener = lst

        def run() -> None:
            while not self._stop.is_set():
                try:
                    conn, _ = lst.accept()
                except TimeoutError:
                    continue
                except OSError:
                    return
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

                def read(n: int, timeout: float, c: socket.socket = conn) -> bytes | None:
                    r, _, _ = select.select([c], [], [], timeout)
                    if not r:
                        return b""
                    try:
                        data = c.recv(n)
                    except OSError:
                        return None
                    return data if data else None

                def write(data: bytes, c: socket.socket = conn) -> None:
                    try:
                        c.sendall(data)
                    except OSError:
                        pass

                keep = self._serve_stream(read, write)
                try:
                    conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                conn.close()
                if not keep:
                    lst.close()
                    return

        th = threading.Thread(target=run, name="katana-emulator-tcp", daemon=True)
        th.start()
        self._threads.append(th)
        addr = lst.getsockname()
        return str(addr[0]), int(addr[1])

    def serve_pty(self) -> str:
        """Serve on a new pseudo-terminal in a thread; return the slave device path."""
        master, slave = os.openpty()
        tty.setraw(slave)
        self._pty_fds = [master, slave]
        path = os.ttyname(slave)

        def read(n: int, timeout: float) -> bytes | None:
            try:
                r, _, _ = select.select([master], [], [], timeout)
                if not r:
                    return b""
                return os.read(master, n) or None
            except OSError:
                return None

        def write(data: bytes) -> None:
            try:
                os.write(master, data)
            except OSError:
                pass

        def run() -> None:
            self._serve_stream(read, write)
            self._close_pty()

        th = threading.Thread(target=run, name="katana-emulator-pty", daemon=True)
        th.start()
        self._threads.append(th)
        return path

    def _close_pty(self) -> None:
        fds, self._pty_fds = self._pty_fds, []
        for fd in fds:
            try:
                os.close(fd)
            except OSError:
                pass

    def close(self) -> None:
        """Stop serving and join the threads (bounded)."""
        self._stop.set()
        if self._listener is not None:
            try:
                self._listener.close()
            except OSError:
                pass
        for th in self._threads:
            th.join(timeout=1.0)
        self._close_pty()

    def __enter__(self) -> KatanaEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _parse_fault(text: str) -> Fault:
    parts = text.split(":")
    kind = parts[0]
    after = float(parts[1]) if len(parts) > 1 else 0.0
    motor = int(parts[2]) if len(parts) > 2 else 1
    return Fault(kind, after, motor)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: run an emulator until interrupted."""
    ap = argparse.ArgumentParser(prog="python -m pushpredict_ros.katana.emulator")
    link = ap.add_mutually_exclusive_group(required=True)
    link.add_argument("--tcp", metavar="HOST:PORT", help="listen on TCP, e.g. 127.0.0.1:5566")
    link.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    ap.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND[:AFTER_S[:MOTOR]]",
        help=f"inject a fault; KIND in {', '.join(FAULT_KINDS)}",
    )
    ap.add_argument("--uncalibrated", action="store_true", help="start with motors off")
    args = ap.parse_args(argv)
    try:
        faults = tuple(_parse_fault(f) for f in args.fault)
    except ValueError as exc:
        ap.error(str(exc))
    emu = KatanaEmulator(faults=faults, calibrated=not args.uncalibrated)
    if args.tcp:
        host, _, port = args.tcp.rpartition(":")
        if not host or not port.isdigit():
            ap.error("--tcp wants HOST:PORT")
        h, p = emu.serve_tcp(host, int(port))
        print(f"Katana emulator listening on tcp://{h}:{p}", flush=True)
    else:
        print(f"Katana emulator on serial device {emu.serve_pty()}", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        while not done.is_set() and not emu.disconnected.is_set():
            done.wait(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        emu.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
