"""A launch config run by ``pushpredict_ros.launcher`` in a subprocess, its output collected."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

from pushpredict_ros.ros_env import ros_environment

REPO = Path(__file__).resolve().parents[2]


class LaunchedSuite:
    """The launcher started on ``config`` (a YAML file) with ROS domain ``domain`` (loopback only).

    ``lines`` collects the launcher's merged stdout/stderr as it comes.
    """

    def __init__(self, config: Path, domain: int) -> None:
        env = ros_environment(domain)
        env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pushpredict_ros.launcher", str(config)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def pid(self, name: str) -> int:
        """Process id of the latest start of node ``name`` (from the launcher's log)."""
        pids = [int(m.group(1)) for line in self.lines if (m := re.search(rf"started {name} \(pid (\d+)\)", line))]
        return pids[-1]

    def stop(self) -> int:
        """SIGINT, as Ctrl-C would; the launcher's exit code (killed after 20 s)."""
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=20)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
