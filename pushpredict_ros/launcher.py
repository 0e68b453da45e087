"""Start, watch, restart and stop the processes of the node suite (no ``ros2 launch`` wheels).

A launch file is YAML::

    domain_id: 17            # optional; else ROS_DOMAIN_ID of the environment, else per run
    max_restarts: 5          # optional default for every node
    sigint_timeout: 5.0      # s to wait after SIGINT before SIGTERM
    sigterm_timeout: 2.0     # s to wait after SIGTERM before SIGKILL
    nodes:
      - name: arm_driver                 # label used as the "[name]" log prefix
        module: pushpredict_ros.arm_driver   # run as `python -m module`
        parameters: {backend: fake}      # written to a --params-file for all nodes ("/**")
        respawn: true                    # default true
        respawn_delay: 1.0               # s, default 1.0
        max_restarts: 5                  # default: the top-level value
        args: []                         # extra argv before --ros-args
        ros_args: []                     # extra argv after --ros-args
        env: {}                          # extra environment variables

Every child runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and one ``ROS_DOMAIN_ID``
(:mod:`pushpredict_ros.ros_env`), in its own process group, with its stdout/stderr lines
prefixed by ``[name]``. On SIGINT/SIGTERM the launcher sends SIGINT to every child, waits, then
SIGTERM, waits, then SIGKILL (a second Ctrl-C skips to the next stage).

Written by hand because launch/launch_ros are not available as pip wheels; it is a small
supervisor, not a reimplementation of ``ros2 launch``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import IO, Any

import yaml

from pushpredict_core.errors import ValidationError
from pushpredict_ros.ros_env import check_domain_id, ros_environment

#: Folder that holds the pushpredict packages; put on each child's PYTHONPATH so that
#: ``python -m pushpredict_ros.<node>`` works from any working directory.
_PACKAGE_ROOT = str(Path(__file__).resolve().parent.parent)

_TOP_KEYS = {"domain_id", "max_restarts", "sigint_timeout", "sigterm_timeout", "nodes"}
_NODE_KEYS = {
    "name",
    "module",
    "parameters",
    "respawn",
    "respawn_delay",
    "max_restarts",
    "args",
    "ros_args",
    "env",
}
_POLL_S = 0.05


@dataclass(frozen=True)
class NodeSpec:
    """One process of the suite, as read from a launch file."""

    name: str
    module: str
    parameters: Mapping[str, Any] = field(default_factory=dict)
    respawn: bool = True
    respawn_delay: float = 1.0
    max_restarts: int = 5
    args: tuple[str, ...] = ()
    ros_args: tuple[str, ...] = ()
    env: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class LaunchConfig:
    """A whole launch file: the nodes and the shutdown timeouts."""

    nodes: tuple[NodeSpec, ...]
    domain_id: int | None = None
    sigint_timeout: float = 5.0
    sigterm_timeout: float = 2.0


#: Upper bounds of the launch file's numbers (seconds, restarts).
MAX_SECONDS = 3600.0
MAX_RESTARTS = 10_000


def _number(value: object, where: str, *, minimum: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValidationError(f"{where} must be a number, got {value!r}")
    if not minimum <= float(value) <= MAX_SECONDS:
        raise ValidationError(
            f"{where} must be a number in [{minimum:g}, {MAX_SECONDS:g}] s, got {value!r}"
        )
    return float(value)


def _count(value: object, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_RESTARTS:
        raise ValidationError(
            f"{where} must be an integer in [0, {MAX_RESTARTS}], got {value!r}"
        )
    return value


def _strings(value: object, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str | int | float) for v in value):
        raise ValidationError(f"{where} must be a list of strings, got {value!r}")
    return tuple(str(v) for v in value)


def _node_from_dict(raw: object, index: int, default_restarts: int) -> NodeSpec:
    where = f"nodes[{index}]"
    if not isinstance(raw, dict):
        raise ValidationError(f"{where} must be a mapping, got {raw!r}")
    unknown = sorted(set(raw) - _NODE_KEYS)
    if unknown:
        raise ValidationError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(_NODE_KEYS)}")
    name = raw.get("name")
    if not isinstance(name, str) or not name or not name.replace("_", "").isalnum():
        raise ValidationError(f"{where}.name must be a non-empty identifier, got {name!r}")
    where = f"node {name!r}"
    module = raw.get("module")
    if not isinstance(module, str) or not all(p.isidentifier() for p in module.split(".")):
        raise ValidationError(f"{where}: module must be a dotted Python module, got {module!r}")
    parameters = raw.get("parameters") or {}
    if not isinstance(parameters, dict) or not all(isinstance(k, str) for k in parameters):
        raise ValidationError(f"{where}: parameters must be a mapping of names to values")
    respawn = raw.get("respawn", True)
    if not isinstance(respawn, bool):
        raise ValidationError(f"{where}: respawn must be true or false, got {respawn!r}")
    env = raw.get("env") or {}
    if not isinstance(env, dict) or not all(isinstance(k, str) for k in env):
        raise ValidationError(f"{where}: env must be a mapping of variable names to values")
    return NodeSpec(
        name=name,
        module=module,
        parameters=dict(parameters),
        respawn=respawn,
        respawn_delay=_number(raw.get("respawn_delay", 1.0), f"{where}: respawn_delay"),
        max_restarts=_count(raw.get("max_restarts", default_restarts), f"{where}: max_restarts"),
        args=_strings(raw.get("args", []), f"{where}: args"),
        ros_args=_strings(raw.get("ros_args", []), f"{where}: ros_args"),
        env={k: str(v) for k, v in env.items()},
    )


def parse_config(raw: object, *, source: str = "launch config") -> LaunchConfig:
    """Validate a launch config already loaded from YAML.

    Raises
    ------
    ValidationError
        If a key is unknown or a value has the wrong type; the message names the field.
    """
    if not isinstance(raw, dict):
        raise ValidationError(f"{source}: top level must be a mapping with a 'nodes' list")
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise ValidationError(f"{source}: unknown key(s) {unknown}; allowed: {sorted(_TOP_KEYS)}")
    nodes_raw = raw.get("nodes")
    if not isinstance(nodes_raw, list) or not nodes_raw:
        raise ValidationError(f"{source}: 'nodes' must be a non-empty list")
    default_restarts = _count(raw.get("max_restarts", 5), "max_restarts")
    nodes = tuple(_node_from_dict(n, i, default_restarts) for i, n in enumerate(nodes_raw))
    names = [n.name for n in nodes]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValidationError(f"{source}: duplicate node name(s) {duplicates}")
    domain = raw.get("domain_id")
    return LaunchConfig(
        nodes=nodes,
        domain_id=None if domain is None else check_domain_id(domain, field="domain_id"),
        sigint_timeout=_number(raw.get("sigint_timeout", 5.0), "sigint_timeout"),
        sigterm_timeout=_number(raw.get("sigterm_timeout", 2.0), "sigterm_timeout"),
    )


def load_config(path: str | os.PathLike[str]) -> LaunchConfig:
    """Read and validate a launch YAML file.

    Raises
    ------
    ValidationError
        If the file is missing, is not YAML, or does not validate.
    """
    from rig_sim.world import read_yaml_file  # size, binary and alias-bomb checks

    p = Path(path)
    raw = read_yaml_file(p, what="launch config")
    return parse_config(raw, source=f"launch config {str(p)!r}")


def params_yaml(spec: NodeSpec) -> str:
    """Return the ``--params-file`` text for ``spec`` (applies to every node of the process)."""
    return yaml.safe_dump({"/**": {"ros__parameters": dict(spec.parameters)}}, sort_keys=True)


def node_command(
    spec: NodeSpec, params_file: str | None, *, python: str = sys.executable
) -> list[str]:
    """Return the argv that starts ``spec`` (``python -m module ...``)."""
    cmd = [python, "-m", spec.module, *spec.args]
    ros_args: list[str] = []
    if params_file is not None and spec.parameters:
        ros_args += ["--params-file", params_file]
    ros_args += list(spec.ros_args)
    if ros_args:
        cmd += ["--ros-args", *ros_args]
    return cmd


def node_environment(spec: NodeSpec, config: LaunchConfig) -> dict[str, str]:
    """Return the child environment: ours + the node's ``env`` + local discovery + domain."""
    base = dict(os.environ)
    base.update(spec.env)
    path = base.get("PYTHONPATH", "")
    base["PYTHONPATH"] = _PACKAGE_ROOT + (os.pathsep + path if path else "")
    base.setdefault("PYTHONUNBUFFERED", "1")
    base.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "1")
    return ros_environment(config.domain_id, base=base)


class _Output:
    """Writes whole lines from several threads, each prefixed with ``[name]``."""

    def __init__(self, out: IO[str], err: IO[str]) -> None:
        self._out = out
        self._err = err
        self._lock = threading.Lock()

    def line(self, name: str, text: str, *, error: bool = False) -> None:
        stream = self._err if error else self._out
        with self._lock:
            stream.write(f"[{name}] {text.rstrip(chr(10))}\n")
            stream.flush()

    def pump(self, name: str, pipe: IO[bytes], *, error: bool) -> threading.Thread:
        def run() -> None:
            with pipe:
                for raw in iter(pipe.readline, b""):
                    self.line(name, raw.decode("utf-8", errors="replace"), error=error)

        thread = threading.Thread(target=run, name=f"pump-{name}", daemon=True)
        thread.start()
        return thread


@dataclass
class _Running:
    spec: NodeSpec
    proc: subprocess.Popen[bytes] | None = None
    pumps: list[threading.Thread] = field(default_factory=list)
    restarts: int = 0
    restart_at: float | None = None
    done: bool = False
    failed: bool = False


class Launcher:
    """Supervises the processes of one :class:`LaunchConfig`.

    Parameters
    ----------
    config : LaunchConfig
        What to run.
    out, err : text streams
        Where prefixed child stdout / stderr lines and launcher messages go.
    python : str
        Interpreter that runs the node modules.
    """

    def __init__(
        self,
        config: LaunchConfig,
        *,
        out: IO[str] | None = None,
        err: IO[str] | None = None,
        python: str = sys.executable,
    ) -> None:
        self.config = config
        self.python = python
        self._output = _Output(out or sys.stdout, err or sys.stderr)
        self._nodes = [_Running(spec) for spec in config.nodes]
        self._stop = threading.Event()
        self._stop_requests = 0
        self._tmp: tempfile.TemporaryDirectory[str] | None = None

    # -- signals ---------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ask the launcher to shut everything down (thread- and signal-safe)."""
        self._stop_requests += 1
        self._stop.set()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.request_stop()

    # -- processes -------------------------------------------------------------------------
    def _log(self, text: str) -> None:
        self._output.line("launcher", text, error=True)

    def _params_file(self, spec: NodeSpec) -> str | None:
        if not spec.parameters:
            return None
        assert self._tmp is not None
        path = Path(self._tmp.name) / f"{spec.name}.params.yaml"
        if not path.exists():
            path.write_text(params_yaml(spec), encoding="utf-8")
        return str(path)

    def _start(self, node: _Running) -> None:
        spec = node.spec
        cmd = node_command(spec, self._params_file(spec), python=self.python)
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=node_environment(spec, self.config),
            # Own process group: a terminal's Ctrl-C reaches only the launcher, which then
            # stops the children in order; killpg also reaches their own children.
            process_group=0,
        )
        assert proc.stdout is not None and proc.stderr is not None
        node.proc = proc
        node.restart_at = None
        node.pumps = [
            self._output.pump(spec.name, proc.stdout, error=False),
            self._output.pump(spec.name, proc.stderr, error=True),
        ]
        self._log(f"started {spec.name} (pid {proc.pid}): {shlex.join(cmd)}")

    def _reap(self, node: _Running, now: float) -> None:
        assert node.proc is not None
        code = node.proc.returncode
        for pump in node.pumps:
            pump.join(timeout=1.0)
        node.proc = None
        spec = node.spec
        if self._stop.is_set():
            node.done = True
            return
        if spec.respawn and node.restarts < spec.max_restarts:
            node.restarts += 1
            node.restart_at = now + spec.respawn_delay
            self._log(
                f"{spec.name} exited with code {code}; restart {node.restarts}/"
                f"{spec.max_restarts} in {spec.respawn_delay:g} s"
            )
            return
        node.done = True
        node.failed = code != 0 or spec.respawn
        reason = " (restart limit reached)" if spec.respawn else ""
        self._log(f"{spec.name} exited with code {code}{reason}")

    def _signal_all(self, sig: signal.Signals) -> None:
        for node in self._nodes:
            if node.proc is not None and node.proc.poll() is None:
                try:
                    os.killpg(node.proc.pid, sig)
                except ProcessLookupError:
                    pass

    def _wait_all(self, timeout: float) -> bool:
        """Wait until every child exited or ``timeout`` s passed or Ctrl-C came again."""
        requests = self._stop_requests
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self._stop_requests == requests:
            if all(n.proc is None or n.proc.poll() is not None for n in self._nodes):
                return True
            time.sleep(_POLL_S)
        return all(n.proc is None or n.proc.poll() is not None for n in self._nodes)

    def _shutdown(self) -> None:
        stages = (
            (signal.SIGINT, self.config.sigint_timeout),
            (signal.SIGTERM, self.config.sigterm_timeout),
            (signal.SIGKILL, 5.0),
        )
        for sig, timeout in stages:
            if all(n.proc is None or n.proc.poll() is not None for n in self._nodes):
                break
            self._log(f"sending {sig.name} to running nodes")
            self._signal_all(sig)
            if self._wait_all(timeout):
                break
        now = time.monotonic()
        for node in self._nodes:
            if node.proc is not None:
                if node.proc.poll() is None:
                    self._log(f"{node.spec.name} (pid {node.proc.pid}) did not exit")
                    node.proc = None
                    continue
                self._log(f"{node.spec.name} stopped with code {node.proc.returncode}")
                self._reap(node, now)

    # -- main loop -------------------------------------------------------------------------
    def run(self) -> int:
        """Run until every node is done or a stop is requested; return an exit code.

        Returns
        -------
        int
            0 after a requested stop or when every node ended with code 0; 1 when a node
            failed for good (exit code != 0 without respawn, or restart limit reached).
        """
        handlers: dict[signal.Signals, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                handlers[signum] = signal.signal(signum, self._on_signal)
        self._tmp = tempfile.TemporaryDirectory(prefix="pushpredict-launch-")
        try:
            env = node_environment(self.config.nodes[0], self.config)
            self._log(
                f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']} "
                f"ROS_AUTOMATIC_DISCOVERY_RANGE={env['ROS_AUTOMATIC_DISCOVERY_RANGE']}"
            )
            for node in self._nodes:
                self._start(node)
            while not self._stop.is_set():
                now = time.monotonic()
                for node in self._nodes:
                    if node.proc is not None and node.proc.poll() is not None:
                        self._reap(node, now)
                    elif node.restart_at is not None and now >= node.restart_at:
                        self._start(node)
                if all(n.done for n in self._nodes):
                    break
                self._stop.wait(_POLL_S)
            if self._stop.is_set():
                self._shutdown()
            return 1 if any(n.failed for n in self._nodes) else 0
        finally:
            if any(n.proc is not None and n.proc.poll() is None for n in self._nodes):
                # Only after an unexpected error (e.g. a node could not be started).
                self._stop.set()
                self._shutdown()
            for signum, handler in handlers.items():
                signal.signal(signum, handler)
            self._tmp.cleanup()
            self._tmp = None


def dry_run(config: LaunchConfig, *, out: IO[str] | None = None) -> None:
    """Print the command, parameters and ROS environment of each node without starting any."""
    stream = out or sys.stdout
    for spec in config.nodes:
        env = node_environment(spec, config)
        params = f"<{spec.name}.params.yaml>" if spec.parameters else None
        ros = {k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
        stream.write(f"[{spec.name}] {' '.join(f'{k}={v}' for k, v in ros.items())} ")
        stream.write(shlex.join(node_command(spec, params)) + "\n")
        stream.write(
            f"[{spec.name}] respawn={str(spec.respawn).lower()} "
            f"respawn_delay={spec.respawn_delay:g} max_restarts={spec.max_restarts}\n"
        )
        if spec.parameters:
            for line in params_yaml(spec).splitlines():
                stream.write(f"[{spec.name}]   {line}\n")
    stream.flush()


def launch(config_path: str | os.PathLike[str], *, domain_id: int | None = None) -> int:
    """Run the nodes of a launch YAML file until they end or SIGINT/SIGTERM; return exit code.

    ``domain_id`` overrides the file's ``domain_id``.
    """
    config = load_config(config_path)
    if domain_id is not None:
        config = replace(config, domain_id=check_domain_id(domain_id, field="domain_id"))
    return Launcher(config).run()


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``pushpredict launch CONFIG.yaml [--dry-run] [--domain-id N]``."""
    parser = argparse.ArgumentParser(
        prog="pushpredict launch", description="Run the ROS 2 node suite of a launch YAML file."
    )
    parser.add_argument("config", help="launch YAML file (see pushpredict_ros/config/)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID override")
    args = parser.parse_args(argv)
    try:
        if args.dry_run:
            config = load_config(args.config)
            if args.domain_id is not None:
                domain = check_domain_id(args.domain_id, field="--domain-id")
                config = replace(config, domain_id=domain)
            dry_run(config)
            return 0
        return launch(args.config, domain_id=args.domain_id)
    except ValidationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
