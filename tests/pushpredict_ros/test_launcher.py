"""The launcher and the ROS environment helpers: config validation, dry run, log prefixes,
environment, restart after a crash, and bounded shutdown on SIGINT (with escalation)."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import pytest
import rclpy
import yaml
from rclpy.context import Context
from std_msgs.msg import String

from pushpredict_core.errors import ValidationError
from pushpredict_ros import launcher
from pushpredict_ros.ros_env import (
    ensure_local_discovery,
    per_run_domain_id,
    ros_environment,
)

CONFIG_DIR = Path(launcher.__file__).resolve().parent / "config"


# -- ros_env ---------------------------------------------------------------------------------
def test_per_run_domain_id_range_and_formula() -> None:
    ids = [per_run_domain_id(pid) for pid in range(0, 1000)]
    assert min(ids) == 1 and max(ids) == 101
    assert per_run_domain_id(0) == 1
    assert per_run_domain_id(100) == 101
    assert per_run_domain_id(101) == 1
    assert per_run_domain_id() == 1 + os.getpid() % 101


def test_ros_environment_explicit_inherited_and_default() -> None:
    base = {"HOME": "/h", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_DOMAIN_ID": "9"}
    env = ros_environment(5, base=base)
    assert env == {"HOME": "/h", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": "5"}
    assert base["ROS_DOMAIN_ID"] == "9"  # not modified
    assert ros_environment(base=base)["ROS_DOMAIN_ID"] == "9"
    assert ros_environment(base={})["ROS_DOMAIN_ID"] == str(per_run_domain_id())
    assert ros_environment(0, base={})["ROS_DOMAIN_ID"] == "0"


@pytest.mark.parametrize(
    ("domain", "base", "match"),
    [
        (102, {}, r"domain_id must be in 0\.\.101, got 102"),
        (-1, {}, r"domain_id must be in 0\.\.101, got -1"),
        (True, {}, r"domain_id must be an integer"),
        (None, {"ROS_DOMAIN_ID": "abc"}, r"ROS_DOMAIN_ID must be an integer in 0\.\.101"),
        (None, {"ROS_DOMAIN_ID": "250"}, r"ROS_DOMAIN_ID must be in 0\.\.101, got 250"),
    ],
)
def test_ros_environment_rejects_bad_domain(domain: Any, base: dict[str, str], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        ros_environment(domain, base=base)


def test_ensure_local_discovery(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    assert ensure_local_discovery() == per_run_domain_id()
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert os.environ["ROS_DOMAIN_ID"] == str(per_run_domain_id())
    monkeypatch.setenv("ROS_DOMAIN_ID", "33")
    assert ensure_local_discovery() == 33
    assert ensure_local_discovery(44) == 44
    assert os.environ["ROS_DOMAIN_ID"] == "44"


# -- config ----------------------------------------------------------------------------------
def test_fake_rig_config_lists_the_suite() -> None:
    config = launcher.load_config(CONFIG_DIR / "fake_rig.yaml")
    assert [n.name for n in config.nodes] == ["arm_driver", "recorder", "trainer", "predictor", "planner"]
    assert [n.module for n in config.nodes] == [
        "pushpredict_ros.arm_driver",
        "pushpredict_ros.recorder",
        "pushpredict_ros.trainer",
        "pushpredict_ros.predictor",
        "pushpredict_ros.planner",
    ]
    assert config.nodes[0].parameters == {"backend": "fake"}
    assert all(n.respawn for n in config.nodes)


def test_defaults() -> None:
    config = launcher.parse_config({"nodes": [{"name": "a", "module": "m"}]})
    node = config.nodes[0]
    assert (node.respawn, node.respawn_delay, node.max_restarts) == (True, 1.0, 5)
    assert config.domain_id is None
    assert launcher.node_command(node, "/p.yaml", python="py") == ["py", "-m", "m"]


def test_node_command_with_parameters_and_args() -> None:
    node = launcher.parse_config(
        {
            "nodes": [
                {
                    "name": "a",
                    "module": "pkg.mod",
                    "parameters": {"backend": "fake", "rate": 10.0, "ids": [1, 2]},
                    "args": ["--x"],
                    "ros_args": ["-r", "__node:=b"],
                }
            ]
        }
    ).nodes[0]
    cmd = launcher.node_command(node, "/p.yaml", python="py")
    assert cmd == ["py", "-m", "pkg.mod", "--x", "--ros-args", "--params-file", "/p.yaml", "-r",
                   "__node:=b"]
    assert yaml.safe_load(launcher.params_yaml(node)) == {
        "/**": {"ros__parameters": {"backend": "fake", "rate": 10.0, "ids": [1, 2]}}
    }


@pytest.mark.parametrize(
    ("raw", "match"),
    [
        ([1], r"top level must be a mapping"),
        ({"nodes": []}, r"'nodes' must be a non-empty list"),
        ({"nodez": [], "nodes": [{"name": "a", "module": "m"}]}, r"unknown key\(s\) \['nodez'\]"),
        ({"nodes": ["a"]}, r"nodes\[0\] must be a mapping"),
        ({"nodes": [{"name": "a b", "module": "m"}]}, r"nodes\[0\]\.name must be"),
        ({"nodes": [{"name": "a", "module": "m-x"}]}, r"node 'a': module must be a dotted"),
        ({"nodes": [{"name": "a", "module": "m", "respawn": "yes"}]}, r"respawn must be true"),
        ({"nodes": [{"name": "a", "module": "m", "respawn_delay": -1}]}, r"respawn_delay must"),
        ({"nodes": [{"name": "a", "module": "m", "max_restarts": 1.5}]}, r"max_restarts must"),
        ({"nodes": [{"name": "a", "module": "m", "parameters": [1]}]}, r"parameters must be"),
        ({"nodes": [{"name": "a", "module": "m", "args": "x"}]}, r"args must be a list"),
        ({"nodes": [{"name": "a", "module": "m", "env": [1]}]}, r"env must be a mapping"),
        ({"nodes": [{"name": "a", "module": "m", "respwn": True}]}, r"unknown key\(s\) \['respwn'"),
        (
            {"nodes": [{"name": "a", "module": "m"}, {"name": "a", "module": "n"}]},
            r"duplicate node name\(s\) \['a'\]",
        ),
        ({"domain_id": 300, "nodes": [{"name": "a", "module": "m"}]}, r"domain_id must be in"),
        ({"sigint_timeout": "x", "nodes": [{"name": "a", "module": "m"}]}, r"sigint_timeout"),
        (
            {"nodes": [{"name": "a", "module": "m", "respawn_delay": 1e308}]},
            r"respawn_delay must be a number in \[0, 3600\] s, got 1e\+308",
        ),
        ({"max_restarts": 10**12, "nodes": [{"name": "a", "module": "m"}]}, r"max_restarts must be an integer in"),
    ],
)
def test_parse_config_rejects(raw: object, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        launcher.parse_config(raw)


def test_load_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match=r"cannot read"):
        launcher.load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("nodes: [unclosed\n")
    with pytest.raises(ValidationError, match=r"not valid YAML"):
        launcher.load_config(bad)
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(ValidationError, match=r"a binary file, not YAML text"):
        launcher.load_config(binary)


def test_main_dry_run_prints_commands(capsys: pytest.CaptureFixture[str]) -> None:
    code = launcher.main([str(CONFIG_DIR / "fake_rig.yaml"), "--dry-run", "--domain-id", "23"])
    out = capsys.readouterr().out
    assert code == 0
    lines = out.splitlines()
    arm = [line for line in lines if line.startswith("[arm_driver] ROS_DOMAIN_ID")]
    assert arm == [
        "[arm_driver] ROS_DOMAIN_ID=23 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST "
        f"{sys.executable} -m pushpredict_ros.arm_driver --ros-args --params-file "
        "'<arm_driver.params.yaml>'"
    ]
    assert "[arm_driver]       backend: fake" in lines
    assert sum(line.endswith("-m pushpredict_ros.trainer") for line in lines) == 1


def test_main_reports_invalid_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("nodes: []\n")
    assert launcher.main([str(path)]) == 2
    assert "'nodes' must be a non-empty list" in capsys.readouterr().err
    args = [str(CONFIG_DIR / "fake_rig.yaml"), "--dry-run", "--domain-id", "999"]
    assert launcher.main(args) == 2
    assert "--domain-id must be in 0..101, got 999" in capsys.readouterr().err


# -- running processes -----------------------------------------------------------------------
class _Lines:
    """Collects a stream's lines in a background thread so tests can wait with a time out."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_for(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        for line in self.lines:
            if text in line:
                return line
        while (left := deadline - time.monotonic()) > 0:
            try:
                item = self._queue.get(timeout=left)
            except queue.Empty:
                break
            if item is None:
                break
            self.lines.append(item)
            if text in item:
                return item
        raise AssertionError(f"no line with {text!r} within {timeout} s; got {self.lines}")

    def rest(self, timeout: float = 5.0) -> list[str]:
        self._thread.join(timeout)
        while not self._queue.empty():
            line = self._queue.get()
            if line is not None:
                self.lines.append(line)
        return self.lines


def _start_launcher(
    tmp_path: Path, config: dict[str, Any], ros_env: dict[str, str]
) -> tuple[subprocess.Popen[str], _Lines, _Lines]:
    path = tmp_path / "launch.yaml"
    path.write_text(yaml.safe_dump(config))
    proc = subprocess.Popen(
        [sys.executable, "-m", "pushpredict_ros.launcher", str(path)],
        env=ros_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stderr is not None
    return proc, _Lines(proc.stdout), _Lines(proc.stderr)


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5.0)


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_prefixes_environment_and_parameters(tmp_path: Path, ros_env: dict[str, str]) -> None:
    ros_env = {**ros_env, "ROS_DOMAIN_ID": "3", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}
    config = {
        "domain_id": 57,
        "nodes": [
            {
                "name": "echo",
                "module": "pp_echo_env",
                "respawn": False,
                "parameters": {"backend": "fake"},
                "env": {"PP_EXTRA": "x y"},
            }
        ],
    }
    proc, out, err = _start_launcher(tmp_path, config, ros_env)
    try:
        assert proc.wait(timeout=20.0) == 0
    finally:
        _stop(proc)
    stdout, stderr = out.rest(), err.rest()
    assert "[echo] ROS_DOMAIN_ID=57" in stdout
    assert "[echo] ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in stdout
    assert "[echo] PP_EXTRA=x y" in stdout
    assert "[echo] params:     backend: fake" in stdout
    assert any(line.startswith("[echo] argv=--ros-args --params-file ") for line in stdout)
    assert "[echo] to-stderr" in stderr
    assert "to-stderr" not in "\n".join(stdout)
    assert "[launcher] echo exited with code 0" in stderr


def test_restarts_crashed_node_up_to_limit(tmp_path: Path, ros_env: dict[str, str]) -> None:
    config = {
        "nodes": [
            {"name": "crasher", "module": "pp_crasher", "respawn_delay": 0.1, "max_restarts": 2}
        ]
    }
    proc, out, err = _start_launcher(tmp_path, config, ros_env)
    try:
        assert proc.wait(timeout=20.0) == 1
    finally:
        _stop(proc)
    stdout, stderr = out.rest(), err.rest()
    starts = [line for line in stdout if line.startswith("[crasher] start pid=")]
    assert len(starts) == 3
    assert len(set(starts)) == 3  # three different processes
    assert stderr.count("[crasher] crashing") == 3
    assert "[launcher] crasher exited with code 3; restart 1/2 in 0.1 s" in stderr
    assert "[launcher] crasher exited with code 3; restart 2/2 in 0.1 s" in stderr
    assert "[launcher] crasher exited with code 3 (restart limit reached)" in stderr


def test_sigint_stops_rclpy_node_cleanly(
    tmp_path: Path, ros_env: dict[str, str], rclpy_context: Context, ros_domain_id: int
) -> None:
    config = {
        "nodes": [
            {"name": "talker", "module": "pp_talker", "parameters": {"text": "from launcher"}},
            # Keeps crashing and restarting until the stop (the limit is never reached).
            {"name": "crasher", "module": "pp_crasher", "respawn_delay": 0.2, "max_restarts": 999},
        ]
    }
    proc, out, err = _start_launcher(tmp_path, config, ros_env)
    node = rclpy.create_node("pp_test_listener", context=rclpy_context)
    try:
        out.wait_for("[talker] ready", timeout=20.0)
        received: list[str] = []

        def on_message(msg: String) -> None:
            received.append(msg.data)

        node.create_subscription(String, "pp_chatter", on_message, 10)
        executor = rclpy.executors.SingleThreadedExecutor(context=rclpy_context)
        executor.add_node(node)
        deadline = time.monotonic() + 15.0
        while not received and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        executor.shutdown()
        # Same domain as this test (the launcher inherited it) and the parameter arrived.
        assert received and received[0] == "from launcher"

        out.wait_for("[crasher] start", timeout=10.0)
        start = time.monotonic()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=10.0)
        elapsed = time.monotonic() - start
    finally:
        node.destroy_node()
        _stop(proc)
    stdout, stderr = out.rest(), err.rest()
    assert code == 0
    assert elapsed < 5.0
    assert "[talker] clean shutdown" in stdout
    assert f"[launcher] ROS_DOMAIN_ID={ros_domain_id} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in (
        stderr
    )
    assert "[launcher] sending SIGINT to running nodes" in stderr
    assert "[launcher] sending SIGTERM to running nodes" not in stderr
    assert "[launcher] talker stopped with code 0" in stderr


def test_sigterm_escalates_to_sigkill_within_bound(
    tmp_path: Path, ros_env: dict[str, str]
) -> None:
    config = {
        "sigint_timeout": 0.3,
        "sigterm_timeout": 0.3,
        "nodes": [{"name": "stubborn", "module": "pp_stubborn"}],
    }
    proc, out, err = _start_launcher(tmp_path, config, ros_env)
    try:
        line = out.wait_for("[stubborn] ready pid=", timeout=20.0)
        pid = int(line.rsplit("=", 1)[1])
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=10.0)
        elapsed = time.monotonic() - start
    finally:
        _stop(proc)
    stderr = err.rest()
    assert code == 0
    assert elapsed < 3.0
    for sig in ("SIGINT", "SIGTERM", "SIGKILL"):
        assert f"[launcher] sending {sig} to running nodes" in stderr
    assert "[launcher] stubborn stopped with code -9" in stderr
    assert _gone(pid)
