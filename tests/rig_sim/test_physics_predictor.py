"""The tuned physics-engine baseline: tuning recovers known parameters, round trips, bad settings."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, replace
from pathlib import Path

import numpy as np
import pytest

import rig_sim.predictor
from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.modelfile import load_model
from pushpredict_core.predictors.base import get_predictor_class, make_predictor
from rig_sim.dataset import simulate_pushes
from rig_sim.predictor import PhysicsPredictor, PhysicsTuning
from rig_sim.replay import replay
from rig_sim.world import ObjectPhysics, load_world


@pytest.fixture(scope="module")
def nominal_data() -> list[Episode]:
    """Finger paths of rig pushes, with object motion replayed at a known friction of 0.6."""
    eps = simulate_pushes("box", "forward", 3, seed=5, ground_truth=True)
    mass = load_world().object("box").nominal_mass
    phys = ObjectPhysics(
        mass=mass,
        lateral_friction=0.6,
        spinning_friction=0.005,
        rolling_friction=3e-4,
        restitution=0.1,
    )
    out = []
    for ep in eps:
        pos, quat = replay(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], phys)
        out.append(replace(ep, object_pos=pos, object_quat=quat))
    return out


def test_tuning_recovers_friction(nominal_data: list[Episode]) -> None:
    m = make_predictor("physics", grid="smoke", lateral_friction=[0.2, 0.6, 1.0]).fit(nominal_data[:2])
    assert m.tuned_["lateral_friction"] == 0.6
    assert m.tuning_score_ < 0.02
    ep = nominal_data[2]
    pos, _quat, conf = m.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0])
    np.testing.assert_allclose(pos[0], ep.object_pos, atol=2e-3)  # same physics, same path
    assert np.all(conf == 1.0)


def test_state_round_trip(nominal_data: list[Episode]) -> None:
    m = make_predictor("physics", grid="smoke").fit(nominal_data[:1])
    arrays, meta = m.get_state()
    m2 = get_predictor_class("physics").from_state(arrays, meta)
    assert m2.tuned_ == m.tuned_
    ep = nominal_data[1]
    a = m.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0])
    b = m2.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0])
    np.testing.assert_array_equal(a[0], b[0])


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"lateral_friction": []}, "empty tuning grid for lateral_friction"),
        ({"rolling_friction": [-1.0]}, "must be finite and >= 0"),
        ({"grid": "huge"}, "unknown grid 'huge'"),
        ({"restitution": [1.5]}, "restitution must be in"),
        ({"tune_episodes": 0}, "tune_episodes"),
        ({"tune_episodes": 1.5}, "physics: tune_episodes must be an integer >= 1, got 1.5"),
        ({"seed": -1}, "physics: seed must be an integer >= 0, got -1"),
        ({"lateral_friction": 0.5}, "physics: lateral_friction must be a list of numbers, got 0.5"),
        ({"spinning_friction": ["a"]}, "physics: spinning_friction must be a list of numbers"),
        ({"lateral_friction": [20.0]}, r"physics: lateral_friction values must be at most 10, got \(20.0,\)"),
        ({"grid": 3}, "physics: unknown grid 3"),
    ],
)
def test_bad_settings(nominal_data: list[Episode], settings: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        make_predictor("physics", **settings).fit(nominal_data[:1])
    arrays, meta = make_predictor("physics", grid="smoke").fit(nominal_data[:1]).get_state()
    with pytest.raises(ValidationError, match=match):  # and in a model file
        get_predictor_class("physics").from_state(arrays, {**meta, "settings": {**meta["settings"], **settings}})


# ------------------------------------------------------------------ settings interface
#: The settings interface as it was before the tuning settings got their one owner (PhysicsTuning),
#: captured from that code: experiment cells hash these dicts and model files store them.
SETTING_NAMES = ["grid", "lateral_friction", "spinning_friction", "rolling_friction", "restitution",
                 "tune_episodes", "rate_hz", "seed"]
DEFAULT_SETTINGS = {"grid": "quick", "lateral_friction": None, "spinning_friction": None, "rolling_friction": None,
                    "restitution": None, "tune_episodes": 8, "rate_hz": 15.0, "seed": 0}
CUSTOM = {"grid": "smoke", "lateral_friction": [0.3, 0.6], "spinning_friction": [0.01],
          "rolling_friction": [0.001], "restitution": [0.0], "tune_episodes": 1, "rate_hz": 15.0, "seed": 3}
MODELS = Path(__file__).parents[1] / "data" / "models"
#: The settings added with the MCube scene, after the old ones, and their defaults.
NEW_SETTINGS = {"scene": "auto", "surface_friction": None, "pusher_friction": None}


def test_the_flat_settings_interface_is_unchanged() -> None:
    """The old settings keep their names, order and defaults; the MCube scene's follow them."""
    names = [*SETTING_NAMES, *NEW_SETTINGS]
    assert get_predictor_class("physics").setting_names() == names
    default = make_predictor("physics").get_settings()
    assert default == {**DEFAULT_SETTINGS, **NEW_SETTINGS} and list(default) == names
    custom = make_predictor("physics", **CUSTOM).get_settings()
    assert custom == {**CUSTOM, **NEW_SETTINGS} and list(custom) == names


def test_the_tuning_settings_are_one_physics_tuning_object() -> None:
    m = make_predictor("physics", **CUSTOM)
    assert isinstance(m, PhysicsPredictor) and m.rate_hz == 15.0
    assert m.tuning == PhysicsTuning(**{k: v for k, v in CUSTOM.items() if k != "rate_hz"})
    assert make_predictor("physics").tuning == PhysicsTuning()
    assert m.tuning.check() is m.tuning
    assert m.tuning.search_grid() == {"lateral_friction": (0.3, 0.6), "spinning_friction": (0.01,),
                                      "rolling_friction": (0.001,), "restitution": (0.0,)}
    assert PhysicsTuning(grid="smoke").search_grid() == rig_sim.predictor.GRIDS["smoke"]
    with pytest.raises(FrozenInstanceError):
        m.tuning.grid = "full"  # type: ignore[misc]
    with pytest.raises(ValidationError, match=r"unknown setting\(s\) \['gird'\]"):
        PhysicsTuning.from_dict({"gird": "full"})
    with pytest.raises(ValidationError, match=r"physics: unknown setting\(s\) \['gird'\]"):
        make_predictor("physics", gird="full")
    assert PhysicsTuning.from_dict({"seed": 2}, base=PhysicsTuning(grid="full")) == PhysicsTuning(grid="full", seed=2)


def test_a_model_file_written_before_the_tuning_object_loads_and_predicts_identically() -> None:
    """tests/data/models/physics-v1.npz was written by the code before PhysicsTuning (see the README there)."""
    m, meta = load_model(MODELS / "physics-v1.npz")
    assert isinstance(m, PhysicsPredictor) and m.get_settings() == {**CUSTOM, **NEW_SETTINGS}
    assert meta["settings"] == CUSTOM and m.scene_ == "rig"  # a file from before the scenes: the rig's
    with np.load(MODELS / "physics-v1.expected.npz") as z:
        want = {k: z[k] for k in z.files}
    pos, quat, conf = m.rollout(want["finger_pos"], want["finger_quat"], want["object_pos0"], want["object_quat0"])
    np.testing.assert_array_equal(pos, want["pos"])
    np.testing.assert_array_equal(quat, want["quat"])
    np.testing.assert_array_equal(conf, want["conf"])


def test_tuning_replays_are_memoised_and_unchanged(
    nominal_data: list[Episode], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A second tuning on the same pushes replays nothing and chooses and scores the same;
    a memoised replay equals a fresh one."""
    calls = []
    real = rig_sim.predictor.replay

    def counting(*a, **k):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(rig_sim.predictor, "replay", counting)
    monkeypatch.setattr(rig_sim.predictor, "_REPLAYS", {})
    grid = {"grid": "smoke", "lateral_friction": [0.3, 0.6]}
    a = make_predictor("physics", **grid).fit(nominal_data[:2])
    assert len(calls) == 4  # 2 combos x 2 pushes
    b = make_predictor("physics", **grid).fit(nominal_data[1:2] + nominal_data[:1])
    assert len(calls) == 4  # all memoised
    assert b.tuned_["lateral_friction"] == a.tuned_["lateral_friction"] == 0.6
    c = make_predictor("physics", **grid).fit(nominal_data[:2])
    assert c.tuned_ == a.tuned_ and c.tuning_score_ == a.tuning_score_
    ep = nominal_data[0]
    phys = c._nominal(ep.object_id, c.tuned_)
    memo = rig_sim.predictor._memo_replay(ep, phys, c.rate_hz)
    fresh = real(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], phys, rate_hz=c.rate_hz)
    np.testing.assert_array_equal(memo[0], fresh[0])
    np.testing.assert_array_equal(memo[1], fresh[1])


def test_real_planar_pushes_replay_with_their_pusher_and_no_settling() -> None:
    """The MIT pushes: ellip3 pushes 14 and 15 start with the pusher touching the object; replayed
    with the rig's 15 mm finger and a settling phase the mesh 'did not settle within 7200 steps'."""
    from pathlib import Path

    from pushpredict.evaluation import evaluate
    from pushpredict_data.bags import read_episodes

    eps = read_episodes(Path(__file__).resolve().parents[2] / "bags" / "mit-abs-sample.mcap")
    ellip3 = [e for e in eps if e.object_id == "ellip3"]
    rect1 = [e for e in eps if e.object_id == "rect1"]
    assert rig_sim.predictor.is_planar(ellip3) and not rig_sim.predictor.is_planar(
        simulate_pushes("box", "forward", 1, seed=5)
    )
    m = make_predictor("physics", grid="smoke", tune_episodes=2).fit(ellip3[1:3])
    assert m.finger_radius_ == pytest.approx(0.0047) and m.settle_ is False
    res = evaluate(m, rect1[:2])  # another shape, as `pushpredict evaluate --allow-other-object`
    assert np.isfinite(res.E_av_norm) and res.E_av < 0.05
    m2 = get_predictor_class("physics").from_state(*m.get_state())
    assert m2.finger_radius_ == m.finger_radius_ and m2.settle_ is False
