"""The arm driver's push watchdog: stops a push whose backend fell silent.

It counts the seconds without a backend sample *while the driver process was running*. Its
checks run on a timer every ``period`` s. When a check comes late, the driver process (its
threads, the timer) was not scheduled in between. That can happen on an overloaded machine,
or when the process was stopped with SIGSTOP. The backend's next sample could not have been
handled in that gap either, so the gap is not held against the backend: the silence is
counted from the last on-time check. A backend that stays silent after the gap is still
stopped, ``timeout`` s after the driver ran again.

All times are ``time.monotonic()`` seconds. Pure Python, no ROS; the node owns the timer.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class PushWatchdog:
    """Silence counter for one push at a time.

    Call :meth:`start` when a push begins, :meth:`feed` on every backend sample and
    :meth:`check` from a timer every ``period`` s. :meth:`check` returns the reason to stop
    the arm, or ``""``. ``stalls`` lists the gaps (s) in which the driver itself was not
    scheduled. Each gap is the delay beyond ``period`` of a late check, counted if it is
    longer than ``stall_log`` s.
    """

    timeout: float
    period: float = 0.1
    stall_log: float = 0.5
    _fed: float = 0.0
    _checked: float = 0.0
    stalls: list[float] = field(default_factory=list)

    def start(self, now: float) -> None:
        """A push begins at ``now``: reset the counters."""
        self._fed = self._checked = now
        self.stalls = []

    def feed(self, now: float) -> None:
        """The backend delivered a sample at ``now``."""
        self._fed = now

    def check(self, now: float) -> str:
        """The stop reason if the backend was silent for more than ``timeout`` s, else ``""``."""
        late = now - self._checked - self.period
        self._checked = now
        if late > 0.0:
            # The driver was not scheduled for ``late`` s: do not count it as silence.
            self._fed = min(now, self._fed + late)
            if late > self.stall_log:
                self.stalls.append(late)
        silent = now - self._fed
        if silent <= self.timeout:
            return ""
        return f"watchdog: no state from the backend for more than {self.timeout:g} s"
