"""Worker processes that do not outlive the process that started them.

A ``multiprocessing`` or ``concurrent.futures`` worker keeps running when its parent is killed
with SIGKILL (a CI timeout, ``kill -9``, the OOM killer): nothing tells it, and it computes on
until its task ends, holding cores and memory.  :func:`die_with_parent`, given as a pool's
``initializer``, asks Linux to send the worker SIGTERM when its parent dies
(``prctl(PR_SET_PDEATHSIG)``), and exits at once if the parent is already gone.  Elsewhere it
does nothing (the worker then lives as before).
"""

from __future__ import annotations

import ctypes
import os
import signal

#: prctl option: the signal a process gets when its parent dies (linux/prctl.h)
PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Pool initializer: SIGTERM this worker when its parent process dies (Linux; where libc has no
    ``prctl`` it does nothing)."""
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # no prctl: live as before
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)
