"""The MCube scene of the ``physics`` baseline: the set-up's facts, physical sanity of a replay,
tuning recovers the friction that made the data, the scene's choice and its settings."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import rig_sim.predictor
from pushpredict_core.episode import Episode
from pushpredict_core.errors import ValidationError
from pushpredict_core.modelfile import load_model, save_model
from pushpredict_core.predictors.base import get_predictor_class, make_predictor
from pushpredict_core.shapes import Mesh
from rig_sim.dataset import simulate_pushes
from rig_sim.mcube import (
    MCUBE_MASS_KG,
    PUSHER_LENGTH_M,
    PUSHER_RADIUS_M,
    MCubePhysics,
    mcube_mass,
    replay_mcube,
    shrunk_hull,
)
from rig_sim.objects import mass_properties
from rig_sim.predictor import PhysicsPredictor, is_mcube, resolve_scene

ROOT = Path(__file__).resolve().parents[2]
BAG = ROOT / "bags" / "mit-abs-sample.mcap"
#: the sample's meshes and URDFs, as shipped with the repository (a copy of ../shared/data/mit-push/obj)
MIT_OBJ = ROOT / "tests" / "data" / "mit-push" / "obj"


@pytest.fixture(scope="module")
def mit() -> list[Episode]:
    from pushpredict_data.bags import read_episodes

    return read_episodes(BAG)


def _params(ep: Episode, **kw: float) -> MCubePhysics:
    return MCubePhysics(mass=mcube_mass(ep.object_id, ep.shape), **kw)


# ------------------------------------------------------------------ the set-up's facts
def test_the_masses_are_the_urdfs_ixx_and_the_pusher_is_tip_obj() -> None:
    """The URDFs' <mass> is a placeholder (the half thickness); ixx is the mass: with it, each
    mesh's uniform-density inertia about z is the URDF's iyy within 1 %, at a steel's density."""
    from pushpredict_data.mit_import import load_meshes

    meshes = load_meshes(MIT_OBJ)
    assert sorted(meshes) == sorted(MCUBE_MASS_KG)
    for name, mesh in meshes.items():
        urdf = (MIT_OBJ / f"{name}.urdf").read_text()
        link = urdf[urdf.index('<link name="link_object">'):]
        assert float(re.search(r'<mass value="([0-9.]+)"', link).group(1)) == 0.00635  # type: ignore[union-attr]
        tag = re.search(r'<inertia ixx="([0-9.]+)" ixy="0" ixz="0" iyy="([0-9.]+)"', link)
        assert tag is not None
        mass, izz = float(tag.group(1)), float(tag.group(2))
        assert MCUBE_MASS_KG[name] == mass == mcube_mass(name, mesh)
        assert mass_properties(mesh, mass).inertia[2, 2] == pytest.approx(izz, rel=0.01)
        assert 8000.0 < mass / mesh.volume < 8300.0
    tip = np.array([[float(x) for x in line.split()[1:4]] for line in (MIT_OBJ / "tip.obj").read_text().splitlines()
                    if line.startswith("v ")])
    assert np.ptp(tip[:, 1]) == pytest.approx(PUSHER_LENGTH_M)  # the rod's axis is the file's y
    assert np.hypot(tip[:, 0], tip[:, 2]).max() == pytest.approx(PUSHER_RADIUS_M, abs=1e-6)


def test_an_unknown_mesh_gets_the_objects_steel_density(mit: list[Episode]) -> None:
    ep = mit[0]
    assert isinstance(ep.shape, Mesh)
    other = Mesh(name="other", vertices=ep.shape.vertices, faces=ep.shape.faces)
    assert mcube_mass("other", other) == pytest.approx(8150.0 * other.volume)
    assert mcube_mass("x", ep.shape) == MCUBE_MASS_KG[ep.object_id]  # by the mesh's name


def test_shrunk_hull_moves_every_face_in_by_the_margin() -> None:
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    got = shrunk_hull(cube, 0.1)
    np.testing.assert_allclose(np.sort(np.abs(got), axis=0), np.full((8, 3), 0.9))
    with pytest.raises(ValidationError, match="thinner than twice the collision margin"):
        shrunk_hull(cube * 0.05, 0.1)


# ------------------------------------------------------------------ physical sanity
@pytest.mark.parametrize("index", [0, 21, 32])  # ellip1 fast, ellip3 off-centre, hex
def test_a_recorded_push_replays_with_physical_sanity(mit: list[Episode], index: int) -> None:
    """The pusher stays out of the object (at most ~1 mm inside, where the recording starts it),
    the object stays on the plane, and it moves about as recorded."""
    ep = mit[index]
    pen: list[float] = []
    pos, quat = replay_mcube(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], _params(ep),
                             rate_hz=15.0, pusher_radius=ep.params["finger_radius"], penetration=pen)
    assert len(pen) == len(pos) == len(ep.stamps) and max(pen) < 1e-3
    assert np.abs(pos[:, 2] - ep.object_pos[0, 2]).max() < 1e-4
    roll_pitch = Rotation.from_quat(quat).as_euler("xyz")[:, :2]
    assert np.abs(roll_pitch).max() < 2e-3
    moved, moved_sim = (np.linalg.norm(p[-1, :2] - p[0, :2]) for p in (ep.object_pos, pos))
    assert moved_sim == pytest.approx(moved, rel=0.35)


def test_a_push_through_the_centre_moves_the_object_along_the_push(mit: list[Episode]) -> None:
    rect = next(e for e in mit if e.object_id == "rect1")
    half_z = rect.object_pos[0, 2]
    t = np.arange(31) / 15.0  # 2 s at 15 Hz: still, 30 mm along +x at 25 mm/s, still
    x = -0.045 - PUSHER_RADIUS_M - 0.0005 + 0.03 * np.clip((t - 0.4) / 1.2, 0.0, 1.0)
    finger = np.column_stack([x, np.zeros_like(x), np.full_like(x, half_z)])
    pos, quat = replay_mcube(rect.shape, finger, [0.0, 0.0, half_z], [0, 0, 0, 1], _params(rect), rate_hz=15.0)
    assert 0.025 < pos[-1, 0] < 0.031
    assert abs(pos[-1, 1]) < 5e-4
    assert abs(Rotation.from_quat(quat[-1]).as_euler("xyz")[2]) < 0.01
    assert np.all(np.diff(pos[:, 0]) > -1e-5)  # never backwards


# ------------------------------------------------------------------ tuning recovers the friction
def _as_if_recorded(ep: Episode, **kw: float) -> Episode:
    """``ep`` with the object motion the MCube scene makes with ``kw`` (the data of known friction),
    recorded in SE(2) as the MIT data are (height, no roll or pitch: the sim's are within 0.1 mm, 2 mrad)."""
    pos, quat = replay_mcube(ep.shape, ep.finger_pos, ep.object_pos[0], ep.object_quat[0], _params(ep, **kw),
                             rate_hz=15.0, pusher_radius=ep.params["finger_radius"])
    pos[:, 2] = ep.object_pos[0, 2]
    quat = Rotation.from_euler("z", Rotation.from_quat(quat).as_euler("xyz")[:, 2:]).as_quat()
    return replace(ep, object_pos=pos, object_quat=quat)


@pytest.mark.parametrize(("param", "other", "values"), [
    ("surface_friction", {"pusher_friction": 0.3}, (0.1, 0.35)),
    ("pusher_friction", {"surface_friction": 0.2}, (0.1, 0.6)),
])
def test_tuning_recovers_the_friction_that_made_the_data(
    mit: list[Episode], param: str, other: dict[str, float], values: tuple[float, float]
) -> None:
    pushes = [mit[14], mit[21]]  # a slow centred ellip3 push and a fast off-centre one
    grid = {"grid": "smoke", param: list(values), **{k: [v] for k, v in other.items()}, "tune_episodes": 2}
    for truth in values:
        data = [_as_if_recorded(ep, **other, **{param: truth}) for ep in pushes]
        m = make_predictor("physics", **grid).fit(data)
        assert isinstance(m, PhysicsPredictor)
        assert m.scene_ == "mcube" and m.grid_size_ == 2
        assert m.tuned_[param] == truth and m.tuning_score_ < 0.01


# ------------------------------------------------------------------ the scene: choice, model file, settings
def test_auto_picks_mcube_for_mit_pushes_and_a_setting_overrides_it(mit: list[Episode]) -> None:
    rig_push = simulate_pushes("box", "forward", 1, seed=5)
    assert is_mcube(mit) and not is_mcube(rig_push) and not is_mcube([])
    assert not is_mcube([replace(mit[0], source="my-lab:push-1")])  # planar, but not the MCube set-up
    assert resolve_scene("auto", mit) == "mcube" and resolve_scene("auto", rig_push) == "rig"
    assert resolve_scene("rig", mit) == "rig"
    m = make_predictor("physics", grid="smoke", scene="rig", tune_episodes=1).fit(mit[:1])
    assert isinstance(m, PhysicsPredictor)
    assert m.scene_ == "rig" and set(m.tuned_) == set(rig_sim.predictor.TUNE_PARAMS)


def test_an_mcube_model_file_records_its_scene_and_predicts_identically(mit: list[Episode], tmp_path: Path) -> None:
    m = make_predictor("physics", grid="smoke", tune_episodes=1).fit(mit[:2])
    assert isinstance(m, PhysicsPredictor)
    assert m.scene_ == "mcube" and set(m.tuned_) == set(rig_sim.predictor.MCUBE_TUNE_PARAMS)
    path = save_model(tmp_path / "physics-mcube.npz", m)
    m2, meta = load_model(path)
    assert isinstance(m2, PhysicsPredictor)
    assert meta["state"]["scene"] == "mcube" and m2.scene_ == "mcube" and m2.tuned_ == m.tuned_
    ep = mit[2]
    a = m.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0])
    b = m2.rollout(ep.finger_pos, ep.finger_quat, ep.object_pos[0], ep.object_quat[0])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    arrays, meta = m.get_state()
    with pytest.raises(ValidationError, match="physics: saved scene 'moon' unknown"):
        get_predictor_class("physics").from_state(arrays, {**meta, "state": {**meta["state"], "scene": "moon"}})


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"scen": "mcube"}, r"physics: unknown setting\(s\) \['scen'\]"),
        ({"scene": "moon"}, "physics: unknown scene 'moon'"),
        ({"scene": "rig", "surface_friction": [0.2]}, "surface_friction is a setting of the mcube scene"),
        ({"scene": "mcube", "lateral_friction": [0.2]}, "lateral_friction is a setting of the rig scene"),
        ({"surface_friction": [20.0]}, "surface_friction values must be at most 10"),
        ({"pusher_friction": []}, "empty tuning grid for pusher_friction"),
        ({"pusher_friction": 0.3}, "pusher_friction must be a list of numbers"),
    ],
)
def test_bad_scene_settings_are_refused(mit: list[Episode], settings: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        make_predictor("physics", **settings).fit(mit[:1])
