"""Step-wise engine stepping: against the whole-push replay of the physics baseline, bad inputs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from rig_sim.dataset import simulate_pushes
from rig_sim.replay import replay
from rig_sim.stepper import StepEngine, finite_difference_velocity, substeps
from rig_sim.world import ObjectPhysics, load_world


@pytest.fixture(scope="module")
def pushes() -> list[Episode]:
    return simulate_pushes("box", "forward", 2, seed=5, ground_truth=True)


def _physics(friction: float = 0.4) -> ObjectPhysics:
    return ObjectPhysics(mass=load_world().object("box").nominal_mass, lateral_friction=friction,
                         spinning_friction=0.01)


def test_carried_steps_are_the_whole_push_replay(pushes: list[Episode]) -> None:
    """Advancing one recording step at a time without touching the state is the replay, bit for bit."""
    phys = _physics()
    with StepEngine(pushes[0].shape, phys, rate_hz=15.0) as eng:
        for ep in pushes:  # the same client for both pushes (bodies reused)
            ref_p, ref_q = replay(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], phys, rate_hz=15.0)
            p, q = np.empty_like(ref_p), np.empty_like(ref_q)
            p[0], q[0] = eng.settle(ep.object_pos[0], ep.object_quat[0], ep.finger_pos[0])
            for t in range(ep.n_steps):
                p[t + 1], q[t + 1], _lin, _ang = eng.advance(ep.finger_pos[t], ep.finger_pos[t + 1])
            np.testing.assert_array_equal(p, ref_p)
            np.testing.assert_array_equal(q, ref_q)


def test_restarting_every_step_from_the_read_state_stays_within_8_mm_of_the_replay(pushes: list[Episode]) -> None:
    """Setting the state read after each step (pose and velocities; the finger teleported to A_t with
    the planned velocity) loses only the contact's warm start: measured 1.4-5.3 mm on rig pushes."""
    phys = _physics()
    ep = max(pushes, key=lambda e: float(np.linalg.norm(e.object_pos[-1] - e.object_pos[0])))
    ref_p, _ref_q = replay(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], phys, rate_hz=15.0)
    assert np.linalg.norm(ref_p[-1] - ref_p[0]) > 0.02  # the box moves
    with StepEngine(ep.shape, phys, rate_hz=15.0) as eng:
        p, q = eng.settle(ep.object_pos[0], ep.object_quat[0], ep.finger_pos[0])
        lin, ang = np.zeros(3), np.zeros(3)
        dev = 0.0
        for t in range(ep.n_steps):
            p, q, lin, ang = eng.step_from(p, q, lin, ang, ep.finger_pos[t], ep.finger_pos[t + 1])
            dev = max(dev, float(np.linalg.norm(p - ref_p[t + 1])))
    assert dev < 8e-3


def test_set_state_reads_back_and_friction_changes_in_place(pushes: list[Episode]) -> None:
    ep = pushes[0]
    with StepEngine(ep.shape, _physics(0.4), rate_hz=15.0) as eng:
        v = np.array([0.01, -0.02, 0.0])
        w = np.array([0.0, 0.0, 0.3])
        eng.set_state(ep.object_pos[0] + [0, 0, 0.01], ep.object_quat[0], v, w, ep.finger_pos[0], np.zeros(3))
        p, q, lin, ang = eng.get_state()
        np.testing.assert_allclose(p, ep.object_pos[0] + [0, 0, 0.01], atol=1e-9)
        np.testing.assert_allclose(np.abs(q @ ep.object_quat[0]), 1.0, atol=1e-9)
        np.testing.assert_allclose(lin, v, atol=1e-9)
        np.testing.assert_allclose(ang, w, atol=1e-9)
        eng.set_physics(_physics(0.9))
        assert eng.rig.client.getDynamicsInfo(eng.rig.obj.body, -1)[1] == pytest.approx(0.9)
        with pytest.raises(ValidationError, match="friction and restitution only"):
            eng.set_physics(replace(_physics(0.9), mass=1.0))


def test_finite_difference_velocity_of_a_known_motion() -> None:
    com = np.array([0.0, 0.0, 0.05])
    q1 = np.array([[0.0, 0.0, np.sin(0.05), np.cos(0.05)]])  # 0.1 rad about z
    lin, ang = finite_difference_velocity(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]),
                                          np.array([[0.01, 0.0, 0.0]]), q1, com, 0.1)
    np.testing.assert_allclose(ang, [[0.0, 0.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(lin, [[0.1, 0.0, 0.0]], atol=1e-12)  # the COM is on the rotation axis


@pytest.mark.parametrize(("rate", "match"), [(7.0, "does not divide"), (0.0, "must be in"),
                                             (float("nan"), "must be in"), (1e5, "must be in")])
def test_bad_rates(rate: float, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        substeps(rate, load_world())
