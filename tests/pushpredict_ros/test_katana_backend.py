"""KatanaArmBackend (backend ``katana`` of the arm driver) against the Katana emulator.

The ExecutePush path over TCP and a pseudo-terminal, through the ArmBackend interface the
arm driver uses and through the real ``arm_driver`` node and its action; every injected fault
must end in a reported error, a freeze sent to every motor (when the link is alive) and no hang.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from pushpredict_core.errors import ValidationError
from pushpredict_ros import common as C
from pushpredict_ros.arm_driver import ArmDriver
from pushpredict_ros.backends import backend_class, make_backend
from pushpredict_ros.backends.base import LimitError, Limits
from pushpredict_ros.backends.katana import KatanaArmBackend, line_knots
from pushpredict_ros.clients import SuiteClient
from pushpredict_ros.katana import protocol as P
from pushpredict_ros.katana.emulator import Fault, KatanaEmulator
from pushpredict_ros.katana.errors import (
    KatanaCalibrationError,
    KatanaConnectionError,
    KatanaError,
    KatanaMotorTimeoutError,
    KatanaProtocolError,
    KatanaReplyTimeoutError,
)
from pushpredict_ros.katana.kinematics import (
    JOINT_NAMES,
    KATANA_6M180_MOTORS,
    angles_to_counts,
    inverse_kinematics,
)
from pushpredict_ros.launcher import load_config

START = np.array([0.40, -0.08, 0.03])  # table frame = base frame (base at the origin)
END = np.array([0.40, 0.12, 0.03])
DURATION = 2.0
STILL = 0.2
PITCH = -1.0
BOUND = 10.0  # s: hard limit of any single call
FAULT_AFTER = 0.5  # s after the first spline start
CONFIG = Path(__file__).resolve().parents[2] / "pushpredict_ros" / "config"


def run_bounded(fn: Callable[[], Any], timeout: float = BOUND) -> tuple[Any, BaseException | None]:
    """Run ``fn`` in a thread; fail the test if it has not returned after ``timeout`` s."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:
            box["error"] = exc

    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(timeout)
    if th.is_alive():
        pytest.fail(f"call did not return within {timeout} s (hang)")
    return box.get("value"), box.get("error")


def counts_at(p: np.ndarray) -> tuple[int, ...]:
    """Emulator encoder counts with the finger-sphere centre at ``p`` (pitch PITCH)."""
    q = inverse_kinematics(p, PITCH)
    return (*(int(c) for c in angles_to_counts(q)), KATANA_6M180_MOTORS[5].encoder_offset)


@pytest.fixture
def make() -> Iterator[Callable[..., tuple[KatanaEmulator, KatanaArmBackend]]]:
    made: list[tuple[KatanaEmulator, KatanaArmBackend]] = []

    def factory(
        link: str = "tcp", *, at: np.ndarray = START, connect: bool = True, **emu_kw: Any
    ) -> tuple[KatanaEmulator, KatanaArmBackend]:
        emu_kw.setdefault("initial_counts", counts_at(at))
        emu = KatanaEmulator(**emu_kw)
        if link == "tcp":
            host, port = emu.serve_tcp()
            url = f"tcp://{host}:{port}"
        else:
            url = emu.serve_pty()
        backend = KatanaArmBackend(url=url, pitch=PITCH, env={})
        made.append((emu, backend))
        if connect:
            _, err = run_bounded(backend.connect)
            assert err is None, err
        return emu, backend

    yield factory
    for emu, backend in made:
        backend.close()
        emu.close()


def _off_line(p: np.ndarray) -> float:
    d = (END - START) / np.linalg.norm(END - START)
    v = p - START
    return float(np.linalg.norm(v - (v @ d) * d))


@pytest.mark.parametrize("link", ["tcp", "pty"])
def test_push_runs_the_whole_path(link: str, make) -> None:
    # The arm rests 5 cm above the start: approach, still, line, still.
    emu, backend = make(link, at=START + np.array([0.0, 0.0, 0.05]))
    names, q, qd = backend.joint_state()
    assert names[:5] == list(JOINT_NAMES) and q.shape == qd.shape == (6,)
    np.testing.assert_allclose(backend.tip_pose()[0], START + np.array([0.0, 0.0, 0.05]), atol=1e-3)
    progress: list[float] = []
    t0 = time.monotonic()
    traj, err = run_bounded(
        lambda: backend.execute_line(
            START, END, DURATION, lambda p, s: progress.append(p), still=STILL
        )
    )
    elapsed = time.monotonic() - t0
    assert err is None, err
    assert traj.completed and traj.reason == ""
    assert DURATION + 2 * STILL < elapsed < DURATION + 2 * STILL + 4.0
    # approach samples first (progress < 0), then exactly one 0.0 (the push start), up to 1.0
    first = progress.index(0.0)
    assert first > 0 and all(p < 0 for p in progress[:first])
    assert progress.count(0.0) == 1 and progress[-1] == 1.0
    assert np.all(np.diff(progress[first:]) >= 0)
    tips = traj.tip_pos
    np.testing.assert_allclose(tips[0], START, atol=2e-3)
    np.testing.assert_allclose(tips[-1], END, atol=2e-3)
    assert max(_off_line(p) for p in tips) < 3e-3  # within 3 mm of the line throughout
    assert np.all(np.diff(traj.stamps) > 0)
    assert len(traj.samples) > 60  # read every 20 ms while moving
    assert emu.commands(P.CMD_SPLINE_START) and not emu.freeze_commands()


EXPECTED: dict[str, tuple[type[KatanaError], str]] = {
    "drop_replies": (KatanaReplyTimeoutError, "no complete reply.*after 3 retries"),
    "corrupt_crc": (KatanaProtocolError, "CRC mismatch.*after 3 retries"),
    "motor_timeout": (KatanaMotorTimeoutError, "motor 1 .*does not follow: tracking error"),
    "disconnect": (KatanaConnectionError, "closed|lost"),
}


@pytest.mark.parametrize("link", ["tcp", "pty"])
@pytest.mark.parametrize("kind", list(EXPECTED))
def test_fault_is_reported_within_1s_and_stops(link: str, kind: str, make) -> None:
    emu, backend = make(link, faults=(Fault(kind, FAULT_AFTER, motor=1),))
    traj, err = run_bounded(lambda: backend.execute_line(START, END, DURATION, None, still=STILL))
    raised_at = time.monotonic()
    cls, match = EXPECTED[kind]
    assert traj is None and isinstance(err, cls), repr(err)
    if kind == "corrupt_crc":
        assert not isinstance(err, KatanaReplyTimeoutError)
    assert re.search(match, str(err)), str(err)
    assert emu._first_start is not None
    fault_at = emu._first_start + FAULT_AFTER
    assert raised_at - fault_at < 1.0
    if kind == "disconnect":
        assert emu.disconnected.is_set()
    else:  # the link is alive: every motor got a freeze after the fault
        frozen = {r.payload[1] for r in emu.freeze_commands() if r.time >= fault_at}
        assert frozen == {1, 2, 3, 4, 5, 6}
    # no more motion afterwards, and the backend still answers (or reports the dead link)
    _, err2 = run_bounded(backend.sample, 3.0)
    assert err2 is None or isinstance(err2, KatanaError)


def test_stop_ends_the_push_with_a_freeze(make) -> None:
    emu, backend = make("tcp")
    threading.Timer(STILL + 0.5, backend.stop).start()
    t0 = time.monotonic()
    traj, err = run_bounded(lambda: backend.execute_line(START, END, DURATION, None, still=STILL))
    assert err is None and not traj.completed and traj.reason == "stopped"
    assert time.monotonic() - t0 < STILL + 0.5 + 0.5
    assert {r.payload[1] for r in emu.freeze_commands()} == {1, 2, 3, 4, 5, 6}
    # the tip stayed partway along the line
    y = backend.tip_pose()[0][1]
    assert START[1] + 0.005 < y < END[1] - 0.05
    # idle stop: freezes the arm again (best effort), never raises
    n = len(emu.freeze_commands())
    backend.stop()
    assert len(emu.freeze_commands()) == n + 6


def test_unsafe_pushes_are_refused_before_anything_moves(make) -> None:
    emu, backend = make("tcp")
    with pytest.raises(LimitError, match=r"joint limits: IK: target out of reach"):
        backend.check_line([0.70, 0.0, 0.03], [0.75, 0.0, 0.03], 2.0)
    # 1.7 cm: inside the driver's box (z >= 0.016) but the sphere bottom is 2 mm above the table
    # (the approach down to it already breaks the limit)
    with pytest.raises(
        LimitError, match=r"katana safety \(approach\): refused: minimum finger height"
    ):
        backend.check_line([0.40, -0.08, 0.017], [0.40, 0.12, 0.017], 2.0)
    with pytest.raises(LimitError, match=r"katana safety \(line\): refused: joint acceleration"):
        backend.check_line(START, END, 0.9)
    with pytest.raises(LimitError, match="velocity: tip speed"):
        backend.check_line(START, END, 0.5)
    slow = KatanaArmBackend(
        url=backend.url, pitch=PITCH, limits=Limits(max_joint_speed=0.05), env={}
    )
    slow.katana = backend.katana  # same link; only the limits differ
    slow.katana.hook = slow._on_counts
    with pytest.raises(LimitError, match=r"joint velocity limit: j1 .* > 0\.0500"):
        slow.check_line(START, END, DURATION)
    backend.katana.hook = backend._on_counts
    with pytest.raises(LimitError, match="katana safety"):
        backend.execute_line(START, END, 0.9, None, still=STILL)
    assert not emu.commands("G") and not emu.commands(P.CMD_SPLINE_START)
    assert not emu.freeze_commands()


def test_dead_link_and_uncalibrated_arm_are_reported(make) -> None:
    emu, backend = make("tcp")
    emu.close()
    backend.katana._t().close()  # the link is gone
    with pytest.raises(LimitError, match="cannot read the arm position to plan the push"):
        backend.check_line(START, END, DURATION)
    _, err = run_bounded(backend.stop, 3.0)  # best effort, never raises
    assert err is None
    _, cold = make("tcp", connect=False, calibrated=False, initial_counts=None)
    with pytest.raises(KatanaCalibrationError, match=r"motor 1 status 0 \(off\)"):
        cold.connect()
    with pytest.raises(KatanaConnectionError, match="not connected"):
        cold.joint_state()


def test_settings_from_the_environment_and_their_errors() -> None:
    env = {
        "PUSHPREDICT_KATANA_URL": "tcp://127.0.0.1:15566",
        "PUSHPREDICT_KATANA_PITCH": "-0.9",
        "PUSHPREDICT_KATANA_BASE_XYZ": "0.1, -0.2, 0.05",
        "PUSHPREDICT_KATANA_BASE_YAW": "0.5",
        "PUSHPREDICT_KATANA_REPLY_TIMEOUT": "0.3",
    }
    b = KatanaArmBackend(env=env)
    assert b.url == "tcp://127.0.0.1:15566" and b.pitch == -0.9 and b.base_yaw == 0.5
    assert b.katana.reply_timeout == 0.3 and b.safety.table_height == pytest.approx(-0.05)
    p = np.array([0.3, 0.1, 0.2])
    np.testing.assert_allclose(b.to_table(b.to_base(p)), p, atol=1e-12)
    # yaw 0.5 about z: the table x axis is at -0.5 rad in the base frame
    d = b.to_base(np.array([1.1, -0.2, 0.05]))
    np.testing.assert_allclose(d, [np.cos(0.5), -np.sin(0.5), 0.0], atol=1e-12)
    assert KatanaArmBackend(env={}).url == "tcp://192.168.1.1:5566"
    assert KatanaArmBackend(url="/dev/ttyUSB0", env=env).url == "/dev/ttyUSB0"
    with pytest.raises(ValidationError, match="PUSHPREDICT_KATANA_PITCH: expected a finite"):
        KatanaArmBackend(env={"PUSHPREDICT_KATANA_PITCH": "down"})
    with pytest.raises(ValidationError, match="PUSHPREDICT_KATANA_BASE_XYZ: expected 'x,y,z'"):
        KatanaArmBackend(env={"PUSHPREDICT_KATANA_BASE_XYZ": "1,2"})
    with pytest.raises(ValidationError, match="katana backend reply_timeout: invalid"):
        KatanaArmBackend(reply_timeout=0.0, env={})
    with pytest.raises(ValidationError, match="katana backend sample_hz: invalid"):
        KatanaArmBackend(sample_hz=-1.0, env={})
    with pytest.raises(ValidationError, match="katana backend base_xyz: expected 3"):
        KatanaArmBackend(base_xyz=[0.0, 0.0], env={})
    # the registry and the arm driver's keyword settings
    assert backend_class("katana") is KatanaArmBackend
    made = make_backend("katana", sample_hz=20.0, limits=Limits(), env={})
    assert isinstance(made, KatanaArmBackend) and made.sample_hz == 20.0
    with pytest.raises(ValidationError, match=r"backend 'katana': unknown setting\(s\) \['object_id', 'speed'\]"):
        make_backend("katana", object_id="box", speed=1.0, sample_hz=20.0, env={})


def test_line_knots_profile() -> None:
    t, s = line_knots(2.0, 0.4, 0.05)
    assert t[0] == 0.0 and t[-1] == 2.0 and s[0] == 0.0 and s[-1] == pytest.approx(1.0)
    v = np.diff(s) / np.diff(t)
    mid = (t[1:] > 0.45) & (t[:-1] < 1.55)
    np.testing.assert_allclose(v[mid], 1.0 / 1.6, rtol=1e-9)  # constant speed in the middle
    assert np.all(np.diff(s) >= 0)
    t0, s0 = line_knots(1.0, 0.0, 0.1)
    np.testing.assert_allclose(s0, t0)  # no ramp: constant speed


def test_launch_configs_select_the_katana_backend() -> None:
    real = load_config(CONFIG / "katana.yaml")
    (arm,) = [n for n in real.nodes if n.name == "arm_driver"]
    assert arm.parameters["backend"] == "katana"
    assert arm.env["PUSHPREDICT_KATANA_URL"] == "tcp://192.168.1.1:5566"
    Limits(
        workspace_min=tuple(arm.parameters["workspace_min"]),
        workspace_max=tuple(arm.parameters["workspace_max"]),
        max_speed=arm.parameters["max_speed"],
        max_joint_speed=arm.parameters["max_joint_speed"],
    ).check()
    dry = load_config(CONFIG / "katana_emulator.yaml")
    by_name = {n.name: n for n in dry.nodes}
    emu, arm = by_name["katana_emulator"], by_name["arm_driver"]
    assert emu.module == "pushpredict_ros.katana.emulator"
    assert arm.env["PUSHPREDICT_KATANA_URL"] == "tcp://" + emu.args[emu.args.index("--tcp") + 1]


# -- through the arm_driver node and its ExecutePush action ----------------------------------
def test_arm_driver_makes_the_katana_backend_from_its_parameters(rclpy_context: Context) -> None:
    """``backend: katana`` and the katana_* parameters: the driver passes the backend only the
    settings it has (none of the fake backend's, which make_backend would refuse)."""
    emu = KatanaEmulator(initial_counts=counts_at(START))
    host, port = emu.serve_tcp()
    driver = None
    try:
        driver = ArmDriver(
            context=rclpy_context,
            parameter_overrides=[
                Parameter("backend", value="katana"),
                Parameter("katana_url", value=f"tcp://{host}:{port}"),
                Parameter("katana_pitch", value=PITCH),
                Parameter("katana_reply_timeout", value=2.0),
                Parameter("sample_rate", value=25.0),
                Parameter("max_speed", value=0.05),
            ],
        )
        b = driver.backend
        assert isinstance(b, KatanaArmBackend)
        assert (b.url, b.pitch, b.sample_hz, b.limits.max_speed) == (f"tcp://{host}:{port}", PITCH, 25.0, 0.05)
        np.testing.assert_allclose(b.tip_pose()[0], START, atol=1e-3)  # connected to the emulator
    finally:
        if driver is not None:
            driver.close()
            driver.destroy_node()
        emu.close()


@pytest.fixture
def driver_for(rclpy_context: Context) -> Iterator[Callable[[KatanaArmBackend], SuiteClient]]:
    started: list[tuple[ArmDriver, MultiThreadedExecutor, SuiteClient]] = []

    def start(backend: KatanaArmBackend) -> SuiteClient:
        driver = ArmDriver(
            backend=backend,
            context=rclpy_context,
            parameter_overrides=[
                Parameter("still_time", value=STILL),
                Parameter("episode_wait", value=0.1),
                Parameter("watchdog_timeout", value=1.0),
            ],
        )
        ex = MultiThreadedExecutor(num_threads=4, context=rclpy_context)
        ex.add_node(driver)
        threading.Thread(target=ex.spin, daemon=True).start()
        client = SuiteClient(context=rclpy_context, name=f"katana_client_{len(started)}")
        client.wait_for(services=("push", "stop"), timeout=10)
        started.append((driver, ex, client))
        return client

    yield start
    for driver, ex, client in started:
        client.close()
        ex.shutdown(timeout_sec=2)
        driver.close()
        driver.destroy_node()


def test_arm_driver_pushes_refuses_and_stops_over_a_pty(make, driver_for) -> None:
    emu, backend = make("pty")
    client = driver_for(backend)
    joints: list[JointState] = []
    client.node.create_subscription(JointState, C.JOINT_STATES, joints.append, C.STATE_QOS)
    res, err = run_bounded(lambda: client.push(START, END, DURATION, timeout=BOUND), BOUND + 2)
    assert err is None and res.success, (err, res and res.message)
    assert res.message.endswith("not recorded")
    assert joints and list(joints[-1].name[:5]) == list(JOINT_NAMES)
    np.testing.assert_allclose(backend.tip_pose()[0], END, atol=2e-3)
    res = client.push(END, START, 0.9, timeout=BOUND)
    assert not res.success and res.message.startswith("refused: katana safety (line)")
    threading.Timer(STILL + 0.6, client.stop).start()
    t0 = time.monotonic()
    res = client.push(END, START, DURATION, timeout=BOUND)
    assert not res.success and res.message == "stopped: stopped", res.message
    assert time.monotonic() - t0 < DURATION and emu.freeze_commands()


@pytest.mark.parametrize("kind", ["drop_replies", "motor_timeout", "disconnect", "corrupt_crc"])
def test_arm_driver_reports_faults_in_the_action_result(kind: str, make, driver_for) -> None:
    emu, backend = make("tcp", faults=(Fault(kind, FAULT_AFTER, motor=1),))
    client = driver_for(backend)
    res, err = run_bounded(lambda: client.push(START, END, DURATION, timeout=BOUND), BOUND + 2)
    assert err is None, err
    _cls, match = EXPECTED[kind]
    assert not res.success and res.message.startswith("failed: "), res.message
    assert re.search(match, res.message), res.message
    if kind != "disconnect":
        assert {r.payload[1] for r in emu.freeze_commands()} == {1, 2, 3, 4, 5, 6}
    # the node stays responsive
    assert client.stop(timeout=5.0)
