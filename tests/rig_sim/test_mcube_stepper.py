"""The MCube scene stepped one recording step at a time, and the hybrid on it (the MIT pushes)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.modelfile import load_model, save_model
from pushpredict_core.predictors.base import make_predictor as _make_predictor
from pushpredict_core.transforms import canonical_quat
from pushpredict_data.bags import read_episodes
from rig_sim.mcube import MCubePhysics, mcube_mass, replay_mcube
from rig_sim.mcube_stepper import MCubeStepEngine, mcube_substeps

MIT = Path(__file__).resolve().parents[2] / "bags" / "mit-abs-sample.mcap"
#: a one-point grid of the MCube scene, so that physics and the hybrid tune to the same engine
TUNING = {"grid": "smoke", "surface_friction": [0.2], "pusher_friction": [0.3], "tune_episodes": 2}
FAST = {"param": "quat", "m_max": 30, "bandwidths": "rule-of-thumb", "finger_radius": 0.0047}


def make_predictor(name: str, **settings: Any) -> Any:
    return _make_predictor(name, **settings)


@pytest.fixture(scope="module")
def mit() -> list[Episode]:
    """Two pushes of each of two MIT shapes (short pushes: 14-23 steps)."""
    eps = read_episodes(str(MIT))
    out: list[Episode] = []
    for shape in ("ellip1", "rect1"):
        out += [e for e in eps if e.object_id == shape and e.n_steps < 30][:3]
    return out


def _params(ep: Episode) -> MCubePhysics:
    return MCubePhysics(mass=mcube_mass(ep.object_id, ep.shape), surface_friction=0.2, pusher_friction=0.3)


def test_stepping_from_the_start_is_the_replay_bit_for_bit(mit: list[Episode]) -> None:
    zero = np.zeros(3)
    for ep in (mit[0], mit[3]):
        rp, rq = replay_mcube(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], _params(ep),
                              rate_hz=15.0, pusher_radius=0.0047)
        with MCubeStepEngine(ep.shape, _params(ep), rate_hz=15.0, pusher_radius=0.0047) as eng:
            eng.set_state(ep.object_pos[0], ep.object_quat[0], zero, zero, ep.finger_pos[0], zero)
            p0, q0, _l, _a = eng.get_state()
            steps = [eng.advance(ep.finger_pos[t], ep.finger_pos[t + 1]) for t in range(ep.n_steps)]
        np.testing.assert_array_equal(np.vstack([p0, *[s[0] for s in steps]]), rp)
        np.testing.assert_array_equal(np.vstack([q0, *[s[1] for s in steps]]), rq)
        assert np.linalg.norm(rp[-1, :2] - rp[0, :2]) > 2e-3  # the pusher moved the object


def test_set_state_places_the_object_and_the_pusher_pushes_it(mit: list[Episode]) -> None:
    """From a recorded mid-push state, one step moves the object in the pusher's direction (physical
    sanity); a pusher 10 cm away leaves the object where it was put (to solver noise)."""
    ep = mit[0]
    t = ep.n_steps // 2
    with MCubeStepEngine(ep.shape, _params(ep), rate_hz=15.0, pusher_radius=0.0047) as eng:
        zero = np.zeros(3)
        eng.set_state(ep.object_pos[t], ep.object_quat[t], zero, zero, ep.finger_pos[t], zero)
        p, q, _l, _a = eng.get_state()
        np.testing.assert_allclose(p, ep.object_pos[t], atol=1e-12)
        np.testing.assert_allclose(np.abs(np.sum(q * ep.object_quat[t])), 1.0, atol=1e-12)
        push = ep.finger_pos[t + 1] - ep.finger_pos[t]
        moved = eng.step_from(ep.object_pos[t], ep.object_quat[t], zero, zero, ep.finger_pos[t],
                              ep.finger_pos[t + 1])[0] - ep.object_pos[t]
        assert float(moved[:2] @ push[:2]) > 0.3 * float(push[:2] @ push[:2])
        away = ep.finger_pos[t] + np.array([0.0, 0.0, 0.1])
        still = eng.step_from(ep.object_pos[t], ep.object_quat[t], zero, zero, away, away + push)[0]
        assert np.linalg.norm(still - ep.object_pos[t]) < 1e-4


def test_rates_that_do_not_divide_the_physics_rate_are_refused() -> None:
    assert mcube_substeps(15.0) == 64 and mcube_substeps(30.0) == 32
    with pytest.raises(ValidationError, match="does not divide the physics rate 960 Hz"):
        mcube_substeps(7.0)
    with pytest.raises(ValidationError, match=r"rate_hz must be in \[0.1, 1000\] Hz"):
        mcube_substeps(float("nan"))


def test_the_hybrid_on_mit_pushes_steps_the_mcube_scene(mit: list[Episode], tmp_path: Path) -> None:
    """On the MIT pushes the hybrid's engine is the physics baseline's MCube scene: with no relevant
    training data the hybrid predicts what ``physics`` predicts, bit for bit; the scene is kept in the
    model file, and the loaded model predicts the same."""
    train, test = mit[:2] + mit[3:5], [mit[2], mit[5]]
    phys = make_predictor("physics", **TUNING).fit(train)
    hyb = make_predictor("HYBRID-KDEF-GA", **TUNING, **FAST, max_distance=1e-3).fit(train)
    assert phys.scene_ == "mcube" and hyb.engine_.scene == "mcube" and hyb.tuned_ == phys.tuned_
    for ep in test:
        args = (ep.finger_pos[None], ep.finger_quat[None], ep.object_pos[:1], ep.object_quat[:1])
        p, q, c = hyb.rollout(*args, rng=0)
        rp, rq, _c = phys.rollout(*args, rng=0)
        np.testing.assert_array_equal(p, rp)
        np.testing.assert_array_equal(q, canonical_quat(rq))
        assert np.all(c[0, 1:] == 0.0)
    path = save_model(tmp_path / "hyb.npz", hyb)
    again, _meta = load_model(path)
    assert again.engine_.scene == "mcube"  # type: ignore[attr-defined]
    ep = test[0]
    args = (ep.finger_pos[None], ep.finger_quat[None], ep.object_pos[:1], ep.object_quat[:1])
    np.testing.assert_array_equal(again.rollout(*args, rng=0)[0], hyb.rollout(*args, rng=0)[0])


def test_the_hybrid_with_relevant_data_moves_the_mcube_engines_object(
    mit: list[Episode], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Trained on the pushes it predicts, the hybrid corrects the MCube engine's proposals: the
    engine's object is put on corrected poses during the push, and the rollout leaves the engine's own."""
    calls = {"n": 0}
    real = MCubeStepEngine.set_object

    def counted(self: Any, *a: Any, **k: Any) -> Any:
        calls["n"] += 1
        return real(self, *a, **k)

    wrong = {**TUNING, "surface_friction": [0.6], "pusher_friction": [0.05]}
    phys = make_predictor("physics", **wrong).fit(mit)
    hyb = make_predictor("HYBRID-KDEF-GA", **wrong, **FAST).fit(mit)
    monkeypatch.setattr(MCubeStepEngine, "set_object", counted)
    ep = mit[0]
    args = (ep.finger_pos[None], ep.finger_quat[None], ep.object_pos[:1], ep.object_quat[:1])
    hp, _hq, hc = hyb.rollout(*args, rng=0)
    pp = phys.rollout(*args, rng=0)[0]
    assert calls["n"] > 1 and np.all(hc[0, 1:] > 0.0)  # corrected after steps, not only placed at the start
    assert np.max(np.linalg.norm(hp[0] - pp[0], axis=1)) > 1e-4


def test_a_bad_scene_in_the_model_file_is_refused(mit: list[Episode], tmp_path: Path) -> None:
    hyb = make_predictor("HYBRID-KDEF-GA", **TUNING, **FAST, max_distance=1e-3).fit(mit[:2])
    state = hyb._get_state()
    extra = state[1]
    extra["engine"]["scene"] = "moon"
    with pytest.raises(ValidationError, match="scene 'moon' in the model file unknown"):
        hyb._set_state(state[0], extra)
    extra["engine"]["scene"] = "rig"  # an mcube tuning read as the rig's: its parameters are missing
    with pytest.raises(ValidationError, match="tuned engine parameters missing"):
        hyb._set_state(state[0], extra)
