"""Worker processes that do not outlive the process that started them.

A ``multiprocessing`` or ``concurrent.futures`` worker keeps running when its parent is killed
with SIGKILL (a CI timeout, ``kill -9``, the OOM killer): nothing tells it, and it computes on
until its task ends, holding cores and memory.  :func:`die_with_parent`, given as a pool's
``initializer``, asks Linux to send the worker SIGTERM when its parent dies
(``prctl(PR_SET_PDEATHSIG)``), and exits at once if the parent is already gone.  Elsewhere it
does nothing (the worker then lives as before).

It also gives the worker the default actions for SIGTERM and ignores SIGINT.  A ``fork`` worker
inherits its parent's Python handlers: the CLI's SIGTERM handler raises, so a pool's
``terminate()`` (``Pool.__exit__`` calls it) made the worker run Python's exit path, and there it
could block for ever on a lock that a thread of the parent held at the fork (tqdm's lock is a
multiprocessing lock): found as a hung ``experiment all --profile smoke`` on 2026-12-25, its
parent waiting in ``terminate()`` for a worker stuck in a semaphore.  With the default action a
SIGTERM ends the worker at once; SIGINT (a Ctrl-C reaches the whole process group) is the
parent's to handle, which then terminates its pool.
"""

from __future__ import annotations

import ctypes
import os
import signal

#: prctl option: the signal a process gets when its parent dies (linux/prctl.h)
PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Pool initializer: SIGTERM ends this worker at once (default action; SIGINT ignored), and it is
    sent when the parent process dies (Linux; where libc has no ``prctl`` that part does nothing)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # no prctl: live as before
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)
