"""A SIGTERM while the engine starts: no half-made client raising on its way out (CI failure of
test_sigterm_during_simulate_leaves_no_temporary_folder, stop 24)."""

from __future__ import annotations

import gc
import os
import signal
import sys
from collections.abc import Iterator
from typing import Any

import pytest

from rig_sim import bullet
from rig_sim.bullet import direct_client


class _Stop(Exception):
    pass


@pytest.fixture
def unraisable() -> Iterator[list[Any]]:
    """Exceptions Python could only print ("Exception ignored in ... __del__")."""
    seen: list[Any] = []
    before = sys.unraisablehook
    sys.unraisablehook = seen.append
    try:
        yield seen
    finally:
        gc.collect()
        sys.unraisablehook = before


@pytest.fixture
def sigterm_raises() -> Iterator[None]:
    def handler(signum: int, frame: Any) -> None:
        raise _Stop

    before = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def _connect_after_sigterm(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make pybullet.connect send this process SIGTERM first: the signal lands mid-constructor."""
    real = bullet.pybullet.connect

    def connect(*args: Any, **kwargs: Any) -> int:
        os.kill(os.getpid(), signal.SIGTERM)
        return int(real(*args, **kwargs))

    monkeypatch.setattr(bullet.pybullet, "connect", connect)


def test_sigterm_while_connecting_leaves_nothing_raising_on_the_way_out(
    monkeypatch: pytest.MonkeyPatch, sigterm_raises: None, unraisable: list[Any]
) -> None:
    _connect_after_sigterm(monkeypatch)
    with pytest.raises(_Stop):
        direct_client()
    gc.collect()
    assert unraisable == []


def test_a_half_made_client_is_silent_on_its_way_out(
    monkeypatch: pytest.MonkeyPatch, unraisable: list[Any]
) -> None:
    def connect(*args: Any, **kwargs: Any) -> int:
        raise _Stop

    monkeypatch.setattr(bullet.pybullet, "connect", connect)
    with pytest.raises(_Stop):
        bullet._Client(connection_mode=bullet.pybullet.DIRECT)
    gc.collect()
    assert unraisable == []


def test_direct_client_runs_the_engine() -> None:
    c = direct_client()
    body = c.createMultiBody(baseMass=1.0, baseCollisionShapeIndex=c.createCollisionShape(c.GEOM_SPHERE, radius=0.1))
    c.setGravity(0, 0, -9.81)
    for _ in range(24):
        c.stepSimulation()
    z = c.getBasePositionAndOrientation(body)[0][2]
    # 24 steps of 1/240 s from rest: z = -g t^2 / 2 (semi-implicit Euler: t_k sums, within 5 %)
    t = 24 / 240.0
    assert z == pytest.approx(-0.5 * 9.81 * t * t, rel=0.05)
    c.disconnect()
