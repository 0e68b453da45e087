"""Pool workers die with their parent (rig_sim.workers.die_with_parent)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

PARENT = textwrap.dedent(
    """
    import multiprocessing as mp, os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from rig_sim.workers import die_with_parent

    def task(path):
        with open(path, "w") as f:
            f.write(str(os.getpid()))
        time.sleep(120)

    if __name__ == "__main__":
        init = die_with_parent if sys.argv[2] == "on" else None
        pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=init)
        pool.submit(task, sys.argv[1])
        time.sleep(120)
    """
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie waiting for its (new) parent counts as gone
        return f.read().split(")")[-1].split()[0] != "Z"


def _worker_after_parent_killed(tmp_path: Path, initializer: str, wait: float) -> tuple[int, bool]:
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    pid_file = tmp_path / f"worker-{initializer}.pid"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file), initializer], env=env)
    try:
        deadline = time.monotonic() + 60.0
        while not (pid_file.exists() and pid_file.read_text()):
            assert time.monotonic() < deadline, "the worker did not start"
            assert parent.poll() is None, "the parent exited early"
            time.sleep(0.05)
        worker = int(pid_file.read_text())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + wait
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.05)
        return worker, _alive(worker)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)


def test_workers_die_with_their_killed_parent(tmp_path: Path) -> None:
    """With the initializer a worker is gone within 10 s of a kill -9 of its parent; without it (the
    control, so the test can tell the two apart) the worker still runs 2 s after."""
    worker, alive = _worker_after_parent_killed(tmp_path, "off", 2.0)
    try:
        assert alive, "control: without the initializer the orphaned worker should still run"
    finally:
        if alive:
            os.kill(worker, signal.SIGKILL)
    _worker, alive = _worker_after_parent_killed(tmp_path, "on", 10.0)
    assert not alive


FORKED = textwrap.dedent(
    """
    import multiprocessing as mp, os, signal, sys, time
    from pushpredict_data.outputs import Terminated
    from rig_sim.workers import die_with_parent

    def raise_terminated(signum, frame):  # the CLI's handler, which a fork worker inherits
        raise Terminated()

    def killed_with_parent():  # "off": the inherited handlers stay; only, no worker outlives this script
        import ctypes
        ctypes.CDLL(None).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG

    def task(path):
        with open(path, "w") as f:
            f.write(str(os.getpid()))
        time.sleep(120)

    if __name__ == "__main__":
        signal.signal(signal.SIGTERM, raise_terminated)
        init = die_with_parent if sys.argv[2] == "on" else killed_with_parent
        with mp.get_context("fork").Pool(1, initializer=init) as pool:
            res = pool.apply_async(task, (sys.argv[1],))
            start = time.monotonic() + 30.0
            while not os.path.exists(sys.argv[1]) or not open(sys.argv[1]).read():
                if time.monotonic() > start:
                    print("the worker did not start", flush=True)
                    os._exit(3)
                time.sleep(0.05)
            worker = pool._pool[0]
            os.kill(worker.pid, signal.SIGTERM)
            deadline = time.monotonic() + 5.0
            while worker.exitcode is None and time.monotonic() < deadline:  # never a blocking wait
                time.sleep(0.05)
            code = worker.exitcode
            print(code, flush=True)
            os._exit(0)  # the workers (a hung one, or the pool's replacement) die with this process
    """
)


def _forked_worker_exitcode(tmp_path: Path, initializer: str) -> int | None:
    script = tmp_path / "forked.py"
    script.write_text(FORKED)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    r = subprocess.run([sys.executable, str(script), str(tmp_path / f"fork-{initializer}.pid"), initializer],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    code = r.stdout.split()[-1]
    return None if code == "None" else int(code)


def test_a_forked_pool_worker_dies_of_sigterm_at_once_despite_an_inherited_handler(tmp_path: Path) -> None:
    """With the initializer the worker ends by the signal itself (exit code -SIGTERM), running no Python
    code that could block on a lock inherited from the parent; without it the inherited handler raises
    in the worker (``Terminated``, a KeyboardInterrupt), which then leaves through Python's exit path
    (exit code 1) or hangs there (still running after 5 s: seen once in a clean-clone CI run, whose
    parent then blocked in ``Process.join``, as the hung smoke experiment's did)."""
    assert _forked_worker_exitcode(tmp_path, "on") == -signal.SIGTERM
    assert _forked_worker_exitcode(tmp_path, "off") in (1, None)

