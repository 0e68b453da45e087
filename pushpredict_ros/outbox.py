"""Publishing off the thread that reads the arm.

A DDS publish can block: on a reliable topic whose subscriber was killed, or while a restarted
subscriber is being discovered. If the arm driver published from its push thread, such a stall
would hold up the reading of the arm, and the watchdog would stop a healthy push. The
:class:`Outbox` runs the publishing calls on a thread of its own, in the order they were
queued. The idea is that of ``realtime_tools.RealtimePublisher`` for C++ controllers; unlike
it, nothing is dropped, because the recorder needs every sample and the push events in order
with them.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any


class Outbox:
    """An ordered queue of calls run by one daemon thread.

    ``on_error(text)`` receives one line for a call that raised; the thread goes on with the
    next call.
    """

    def __init__(self, name: str, on_error: Callable[[str], None]) -> None:
        self._calls: queue.SimpleQueue[tuple[Callable[..., Any], tuple[Any, ...]] | None] = (
            queue.SimpleQueue()
        )
        self._on_error = on_error
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, call: Callable[..., Any], *args: Any) -> None:
        """Queue ``call(*args)``; returns at once."""
        self._calls.put((call, args))

    def backlog(self) -> int:
        """Calls queued and not yet run (approximate)."""
        return self._calls.qsize()

    def flush(self, timeout: float) -> bool:
        """Wait until every call queued so far has run; False if ``timeout`` s passed first."""
        done = threading.Event()
        self._calls.put((done.set, ()))
        return done.wait(timeout)

    def close(self, timeout: float = 2.0) -> None:
        """Run what is queued (up to ``timeout`` s), then stop the thread."""
        self._calls.put(None)
        self._thread.join(timeout)

    def _run(self) -> None:
        while True:
            item = self._calls.get()
            if item is None:
                return
            call, args = item
            try:
                call(*args)
            except Exception as exc:  # a failed publish must not end the thread
                name = getattr(call, "__qualname__", repr(call))
                self._on_error(f"publishing: {name} failed: {type(exc).__name__}: {exc}")

