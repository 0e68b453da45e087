"""Push sampling: cone, length, contact on the surface, uniform coverage, timing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import MOVE_S, RECORD_HZ, STILL_S, StraightPush, planned_finger_path
from pushpredict_core.shapes import Box, Polyflap
from rig_sim.protocol import (
    FORWARD_DIR,
    check_kind,
    finger_target,
    initial_yaw,
    record_times,
    sample_push,
)

R_TIP = 0.015


def _pushes(world, shape, kind, n, seed=0, yaw=0.0):
    rng = np.random.default_rng(seed)
    pos = np.array([0.4, 0.0, -shape.bounds()[0][2]])
    q = Rotation.from_euler("z", yaw).as_quat()
    return (
        pos,
        q,
        [
            sample_push(shape, pos, q, kind, world.protocol, R_TIP, np.zeros(2), rng)
            for _ in range(n)
        ],
    )


def test_horizontal_pushes_follow_the_paper(world):
    shape = Box()
    pos, q, pushes = _pushes(world, shape, "forward", 300)
    axis = np.array([1.0, 0.0, 0.0])  # base (0, 0) towards the object at x = 0.4
    for p in pushes:
        ang = math.degrees(math.acos(np.clip(p.direction @ axis, -1, 1)))
        assert ang <= 10.0 + 1e-9  # full cone angle 20 deg
        assert 0.20 - 1e-9 <= p.length <= 0.30 + 1e-9
        # first contact: the tip sphere touches the surface
        _, _, d = shape.closest_points(Rotation.from_quat(q).inv().apply(p.contact - pos)[None])
        assert d[0] == pytest.approx(R_TIP, abs=2e-5)
        # the start is free and the approach is 2-6 cm
        a = np.linalg.norm(p.contact - p.start)
        assert 0.02 - 1e-9 <= a <= 0.06 + 1e-9
        assert p.contact[2] >= world.protocol.min_contact_height


def test_every_region_seen_from_the_push_is_equally_likely(world):
    """With a zero cone, horizontal rays: contact heights and lateral offsets are uniform over the
    dilated silhouette of the box (finger centre from the lowest contact height to top + radius)."""
    from dataclasses import replace

    w0 = replace(world, protocol=replace(world.protocol, cone_deg=0.0))
    shape = Box()
    _, _, pushes = _pushes(w0, shape, "forward", 400, seed=1)
    z = np.array([p.contact[2] for p in pushes])
    lo, hi = world.protocol.min_contact_height, shape.size[2] + R_TIP
    assert stats.kstest((z - lo) / (hi - lo), "uniform").pvalue > 0.01
    y = np.array([p.contact[1] for p in pushes])
    half = shape.size[1] / 2 + R_TIP
    assert stats.kstest((y + half) / (2 * half), "uniform").pvalue > 0.01


def test_down_pushes_descend_and_stop_above_table(world):
    shape = Polyflap(fold_angle=math.radians(70))
    _, _, pushes = _pushes(world, shape, "down", 50, seed=2)
    for p in pushes:
        assert math.degrees(math.acos(-p.direction[2])) <= 10.0 + 1e-9
        assert p.end[2] == pytest.approx(R_TIP + world.protocol.down_clearance)


def test_initial_yaw_aligns_forward_direction(world):
    rng = np.random.default_rng(0)
    flap = Polyflap()
    for kind, sign in (("forward", 1.0), ("backward", -1.0)):
        yaw = initial_yaw(flap, kind, np.array([0.4, 0.0]), np.zeros(2), 0.0, rng)
        fwd = Rotation.from_euler("z", yaw).apply(FORWARD_DIR["polyflap"])
        np.testing.assert_allclose(fwd, [sign, 0.0, 0.0], atol=1e-12)


def test_timing_still_move_still(world):
    t = record_times(world.protocol)
    assert t.shape == (151,) and t[-1] == pytest.approx(10.0)
    _, _, (p,) = _pushes(world, Box(), "forward", 1)
    f = finger_target(p, t, world.protocol)
    np.testing.assert_array_equal(f[:16], np.repeat(p.start[None], 16, axis=0))
    np.testing.assert_allclose(f[-16:], np.repeat(p.end[None], 16, axis=0))
    speed = np.linalg.norm(np.diff(f[15:136], axis=0), axis=1) * 15.0
    np.testing.assert_allclose(speed, p.length / 8.0, rtol=1e-9)


def test_rig_finger_is_the_planned_path(world):
    """The rig moves the finger exactly as the predictor node plans it (one profile)."""
    cfg = world.protocol
    assert (cfg.record_hz, cfg.still, cfg.duration) == (RECORD_HZ, STILL_S, MOVE_S + 2 * STILL_S)
    _, _, (p,) = _pushes(world, Box(), "forward", 1)
    planned = planned_finger_path(StraightPush(p.start, p.end, cfg.duration - 2 * cfg.still, cfg.still), 150)
    np.testing.assert_array_equal(finger_target(p, record_times(cfg), cfg), planned)


def test_bad_kind_raises():
    with pytest.raises(ValidationError, match="push kind 'left' unknown"):
        check_kind("left")


def test_no_valid_line_raises(world):
    from dataclasses import replace

    cfg = replace(world.protocol, min_contact_height=1.0)  # above the box: no line qualifies
    with pytest.raises(ValidationError, match="no valid forward push line"):
        sample_push(
            Box(),
            np.array([0.4, 0, 0.075]),
            np.array([0, 0, 0, 1.0]),
            "forward",
            cfg,
            R_TIP,
            np.zeros(2),
            np.random.default_rng(0),
            max_tries=3,
        )
