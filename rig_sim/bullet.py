"""The one place a PyBullet physics client is made: :func:`direct_client`.

``pybullet_utils``' ``BulletClient`` sets ``_client`` only after ``pybullet.connect`` returns. A
SIGTERM or Ctrl-C that lands while the engine starts raises in the constructor (the CLI turns
SIGTERM into :class:`~pushpredict_data.outputs.Terminated`), and the half-made object's
``__del__`` then asks for ``_client``, which ``__getattr__`` forwards to the ``pybullet`` module:
an ``AttributeError`` traceback on the user's terminal after the one clean line (CI, stop 24).
The subclass here knows ``_client = -1`` (not connected) until ``connect`` has returned, so a
half-made client is silent on its way out.

Holding the signals back with ``pthread_sigmask`` was tried and is not enough: the mask is per
thread, and in a process with other threads (tqdm's monitor, a pool's feeders) the kernel hands
the signal to one of them and Python still runs the handler in the main thread mid-constructor.
"""

from __future__ import annotations

from typing import Any

from rig_sim.quiet import c_stdout_silenced

with c_stdout_silenced():
    import pybullet
    from pybullet_utils.bullet_client import BulletClient


class _Client(BulletClient):  # type: ignore[misc]
    """``BulletClient`` whose ``_client`` is -1 (not connected) until ``connect`` has returned."""

    _client = -1


def direct_client() -> Any:
    """A new headless (``pybullet.DIRECT``) client with its own physics server."""
    with c_stdout_silenced():
        return _Client(connection_mode=pybullet.DIRECT)
