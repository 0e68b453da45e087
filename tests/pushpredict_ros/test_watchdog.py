"""The arm driver's push watchdog: a silent backend is stopped; a driver process that was not
scheduled (an overloaded machine, SIGSTOP) is not mistaken for a silent backend.

The landing CI of 2026-12-21 stopped a healthy fake push with "no state from the backend for
more than 2 s" while another test worker loaded both cores. The driver's timer and its push
thread share one process, so a gap in which neither ran was counted as backend silence.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
import yaml
from launched_suite import LaunchedSuite
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from std_msgs.msg import String

from pushpredict_ros.clients import SuiteClient
from pushpredict_ros.watchdog import PushWatchdog


def _run(dog: PushWatchdog, times: list[float], feeds: set[float] = frozenset()) -> list[str]:
    """Check at each time in ``times`` (s), feeding just before the checks listed in ``feeds``."""
    out = []
    for t in times:
        if t in feeds:
            dog.feed(t)
        out.append(dog.check(t))
    return out


def test_silent_backend_is_stopped_after_the_timeout() -> None:
    dog = PushWatchdog(timeout=2.0, period=0.1)
    dog.start(0.0)
    ticks = [round(0.1 * k, 10) for k in range(1, 31)]
    reasons = _run(dog, ticks)
    fired = [t for t, r in zip(ticks, reasons, strict=True) if r]
    assert fired[0] == pytest.approx(2.1)  # first check with more than 2 s of silence
    assert reasons[-1] == "watchdog: no state from the backend for more than 2 s"
    assert dog.stalls == []


def test_a_fed_push_never_fires() -> None:
    dog = PushWatchdog(timeout=0.3, period=0.1)
    dog.start(0.0)
    ticks = [round(0.1 * k, 10) for k in range(1, 101)]
    assert not any(_run(dog, ticks, feeds=set(ticks[::2])))


def test_time_the_driver_was_not_scheduled_is_not_silence() -> None:
    dog = PushWatchdog(timeout=2.0, period=0.1)
    dog.start(0.0)
    dog.feed(0.05)
    assert dog.check(0.1) == ""
    # the process does not run for 2.9 s: the next check comes at 3.0 instead of 0.2
    assert dog.check(3.0) == ""
    assert dog.stalls == [pytest.approx(2.8)]
    # the backend delivers again right after: no stop, ever
    dog.feed(3.01)
    assert dog.check(3.1) == ""


def test_backend_still_silent_after_a_stall_is_stopped_a_timeout_later() -> None:
    dog = PushWatchdog(timeout=2.0, period=0.1)
    dog.start(0.0)
    assert dog.check(0.1) == ""
    assert dog.check(3.0) == ""  # 2.8 s not scheduled; 0.2 s of silence counted
    after = [round(3.0 + 0.1 * k, 10) for k in range(1, 25)]
    fired = [t for t, r in zip(after, _run(dog, after), strict=True) if r]
    # silence counted: 0.2 s before the stall + time since 3.0 > 2.0  =>  first at 4.9
    assert fired[0] == pytest.approx(4.9)


def test_small_stalls_are_credited_but_not_listed() -> None:
    dog = PushWatchdog(timeout=1.05, period=0.1, stall_log=0.5)
    dog.start(0.0)
    # checks every 0.3 s, 0.2 s late each: only one period of each gap counts as silence
    ticks = [round(0.3 * k, 10) for k in range(1, 16)]
    reasons = _run(dog, ticks)
    assert dog.stalls == []  # 0.2 s late is below stall_log
    # brute force of the same rule: silence grows by min(gap, period) per check
    counted, prev, expect = 0.0, 0.0, []
    for t in ticks:
        counted += min(t - prev, dog.period)
        prev = t
        expect.append(counted > dog.timeout)
    assert [bool(r) for r in reasons] == expect
    assert expect.index(True) == 10  # 1.1 s counted at the 11th check, t = 3.3 s


class _BlockingPublisher:
    """Stands in for a publisher whose ``publish`` blocks ``block_s`` once, at call ``at``
    (as a DDS write can while a killed subscriber is still matched)."""

    def __init__(self, inner: Any, at: int, block_s: float) -> None:
        self.inner, self.at, self.block_s, self.calls = inner, at, block_s, 0

    def publish(self, msg: Any) -> None:
        self.calls += 1
        if self.calls == self.at:
            time.sleep(self.block_s)
        self.inner.publish(msg)


def test_a_publish_that_blocks_does_not_stop_the_push(rclpy_context: Context) -> None:
    """A finger-pose publish blocks 3 s (watchdog 2 s) in the middle of a real-time push: the
    push thread keeps reading the arm, the push completes, and every sample reaches a
    subscriber, in order, after the block."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.parameter import Parameter

    from pushpredict_ros import common as C
    from pushpredict_ros.arm_driver import ArmDriver

    driver = ArmDriver(
        context=rclpy_context,
        parameter_overrides=[
            Parameter("backend", value="fake"),
            Parameter("mode", value="finger"),
            Parameter("speed", value=1.0),
            Parameter("still_time", value=0.3),
            Parameter("episode_wait", value=0.0),
        ],
    )
    ex = MultiThreadedExecutor(num_threads=6, context=rclpy_context)
    ex.add_node(driver)
    threading.Thread(target=ex.spin, daemon=True).start()
    client = SuiteClient(context=rclpy_context, name="test_watchdog_client")
    stamps: list[float] = []
    events: dict[str, float] = {}
    client.node.create_subscription(
        PoseStamped,
        C.FINGER_POSE,
        lambda m: stamps.append(m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec),
        C.STATE_QOS,
    )

    def on_event(m: String) -> None:
        e = json.loads(m.data)
        events[e["event"]] = float(e["t"])

    client.node.create_subscription(String, C.PUSH_EVENT, on_event, C.EVENT_QOS)
    try:
        client.wait_for(services=("push", "reset"), timeout=20.0)
        pos, _quat = client.reset_object()
        start = np.array([pos[0] - 0.2, pos[1] + 0.25, 0.1])  # beside the object
        end = start + np.array([0.1, 0.0, 0.0])
        time.sleep(0.5)  # the subscription matched
        driver.pub_tip = _BlockingPublisher(driver.pub_tip, at=40, block_s=3.0)  # type: ignore[assignment]
        t = time.monotonic()
        res = client.push(start, end, 2.0)
        assert res.success, res.message
        assert time.monotonic() - t > 3.0  # the result waited for the queued samples
        assert driver.pub_tip.calls >= 40  # type: ignore[attr-defined]
        time.sleep(0.5)
        # every sample of the push (0.3 s rest, 2 s line, 0.3 s rest at 30 samples/s, and the
        # first) arrived, in order
        t0, t1 = events["start"], events["end"]
        push = np.array([t for t in stamps if t0 - 1e-6 <= t <= t1 + 1e-6])
        assert len(push) == round(2.6 * 30) + 1
        np.testing.assert_allclose(np.diff(push), 1.0 / 30.0, atol=1e-3)
    finally:
        client.close()
        ex.shutdown(timeout_sec=2)
        driver.close()
        driver.destroy_node()


class _DriverOnly(LaunchedSuite):
    def __init__(self, root: Path, domain: int) -> None:
        cfg = {
            "sigint_timeout": 5.0,
            "nodes": [
                {
                    "name": "arm_driver",
                    "module": "pushpredict_ros.arm_driver",
                    "parameters": {
                        "backend": "fake",
                        "mode": "finger",
                        "speed": 1.0,
                        "still_time": 0.5,
                        "episode_wait": 0.0,
                    },
                    "respawn": False,
                },
            ],
        }
        path = root / "driver.yaml"
        path.write_text(yaml.safe_dump(cfg))
        super().__init__(path, domain)


def test_driver_stopped_by_sigstop_mid_push_finishes_the_push(
    tmp_path: Path, ros_domain_id: int
) -> None:
    """The arm driver process is frozen (SIGSTOP) for 3 s, longer than its 2 s watchdog, in the
    middle of a real-time push; after SIGCONT the backend delivers again and the push ends
    normally, with a warning that the driver was not scheduled."""
    suite = _DriverOnly(tmp_path, ros_domain_id)
    context = Context()
    rclpy.init(context=context)
    client = SuiteClient(context=context, name="test_watchdog_client")
    try:
        client.wait_for(services=("push", "reset"), timeout=60.0)
        pos, _quat = client.reset_object()
        start = np.array([pos[0] - 0.2, pos[1] + 0.25, 0.1])  # beside the object: no contact
        end = start + np.array([0.1, 0.0, 0.0])
        result: dict[str, Any] = {}
        t = threading.Thread(target=lambda: result.update(res=client.push(start, end, 4.0)))
        t.start()
        time.sleep(2.0)  # inside the 0.5 s rest + 4 s line
        pid = suite.pid("arm_driver")
        os.kill(pid, signal.SIGSTOP)
        time.sleep(3.0)
        os.kill(pid, signal.SIGCONT)
        t.join(timeout=60)
        assert result["res"].success, result["res"].message
        assert any("was not scheduled for" in line for line in suite.lines), suite.lines[-20:]
    finally:
        client.close()
        context.try_shutdown()
        code = suite.stop()
        assert code == 0, "\n".join(suite.lines[-30:])
